"""Numerical stability under stress (issue 8, part 2): every factor model and the pyramid.

Expected everywhere: a clear error (ValueError, UnstableModelError) or a documented graceful
result, never a silent NaN/Inf, never a crash. Validity is checked against an independent
numpy evaluation of the definitions in MODEL.md (not the library's own closed forms).
The full report with timings is ``benchmarks/stress.py``.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from torchbtf import (
    SAREstimator,
    SARParams,
    SARSynthesizer,
    Support,
    UnstableModelError,
    collapse,
    laplacian_pyramid,
)
from torchbtf.models import ConvergenceWarning
from torchbtf.models.car import CAREstimator, CARParams, CARSynthesizer
from torchbtf.models.gmrf import GMRFEstimator, GMRFParams, GMRFSynthesizer
from torchbtf.textures import builtin_texture

# The "sar-ml" stress fits stop at max_iter=20 on purpose: their ConvergenceWarning is expected.
pytestmark = pytest.mark.filterwarnings("ignore::torchbtf.models.base.ConvergenceWarning")
SETTINGS = {"deadline": None, "database": None, "suppress_health_check": [HealthCheck.too_slow]}
SYNTH = {"sar": SARSynthesizer, "car": CARSynthesizer, "gmrf": GMRFSynthesizer}
F64 = torch.float64


@pytest.fixture(scope="module")
def wood():
    return builtin_texture(size=32, dtype=F64)


def estimator(name: str):
    return {"sar": lambda: SAREstimator(Support.nearest(3, planes=3), stabilize=True),
            "sar-pca2d": lambda: SAREstimator(Support.nearest(3, planes=3), spectral="pca2d", stabilize=True),
            "sar-ml": lambda: SAREstimator(Support.hierarchical(1, planes=3, instantaneous=False), method="ml",
                                           stabilize=True, max_iter=20),
            "car": lambda: CAREstimator(stabilize=True),
            "gmrf": lambda: GMRFEstimator(stabilize=True)}[name]()


def one_plane(model: str, coef, offsets, sigma2: float = 1.0, dtype=F64):
    sup = Support({(0, 0): offsets}, planes=1)
    c = torch.tensor([list(coef)], dtype=dtype)
    one, zero = torch.full((1, 1), sigma2, dtype=dtype), torch.zeros(1, 1, dtype=dtype)
    if model == "sar":
        return SARParams(coef=c, sigma2=one, mean=zero, support=sup)
    if model == "car":
        return CARParams(coef=c, noise_cov=one[:, :, None], mean=zero, support=sup)
    return GMRFParams(coef=c, sigma2=one, mean=zero, support=sup)


def finite_params(p) -> bool:
    return all(bool(torch.isfinite(v).all()) for v in p._tensor_fields().values())


# ---------------------------------------------------------------------------- independent validity
def np_sar_min_det(coef: np.ndarray, support: Support, size) -> float:
    """min_t |det Λ_t|, Λ_t = I − Σ_s A_s exp(+i ω_t·s), on the full H×W grid (numpy)."""
    H, W = size
    C = support.planes
    w1 = 2 * np.pi * np.arange(H)[:, None] / H
    w2 = 2 * np.pi * np.arange(W)[None, :] / W
    lam = np.zeros((H, W, C, C), dtype=complex)
    lam[..., range(C), range(C)] = 1
    for a, (i, j, s) in zip(coef, support.terms):
        lam[..., i, j] -= a * np.exp(1j * (w1 * s[0] + w2 * s[1]))
    return float(np.abs(np.linalg.det(lam)).min())


def np_gmrf_min_den(coef: np.ndarray, offsets, size) -> float:
    H, W = size
    w1 = 2 * np.pi * np.arange(H)[:, None] / H
    w2 = 2 * np.pi * np.arange(W)[None, :] / W
    den = 1 - 2 * sum(a * np.cos(w1 * s[0] + w2 * s[1]) for a, s in zip(coef, offsets))
    return float(den.min())


# ---------------------------------------------------------------------------- property tests
@settings(max_examples=40, **SETTINGS)
@given(h=st.integers(1, 40), w=st.integers(1, 40), levels=st.integers(1, 5), channels=st.integers(1, 3),
       exponent=st.integers(-30, 30), dtype=st.sampled_from([torch.float32, torch.float64]), seed=st.integers(0, 2 ** 16))
def test_collapse_of_decompose_is_the_identity(h, w, levels, channels, exponent, dtype, seed):
    x = torch.randn(2, channels, h, w, generator=torch.Generator().manual_seed(seed), dtype=dtype) * 10.0 ** exponent
    if levels > 1 and min(h, w) < 2 ** (levels - 1):
        with pytest.raises(ValueError, match="too small"):
            laplacian_pyramid(x, levels)
        return
    bands = laplacian_pyramid(x, levels)
    assert len(bands) == levels and all(bool(torch.isfinite(b).all()) for b in bands)
    y = collapse(bands)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    assert y.shape == x.shape and y.dtype == dtype
    assert float((y - x).abs().max()) <= tol * float(x.abs().max())


@settings(max_examples=50, **SETTINGS)
@given(coef=st.lists(st.floats(-1.2, 1.2), min_size=3, max_size=3), h=st.integers(1, 24), w=st.integers(1, 24),
       dtype=st.sampled_from([torch.float32, torch.float64]))
def test_sar_one_plane_valid_iff_nonsingular(coef, h, w, dtype):
    """Every valid SAR gives a real, finite field; every singular one UnstableModelError."""
    sup = Support({(0, 0): [(0, 1), (1, 0), (1, 1)]}, planes=1)
    p = SARParams(coef=torch.tensor([coef], dtype=dtype), sigma2=torch.ones(1, 1, dtype=dtype),
                  mean=torch.full((1, 1), 0.5, dtype=dtype), support=sup)
    # The reference sees the coefficients as the model holds them (float32 rounding can move a
    # sum of exactly 1 off the singular point: [1/3] * 3 has det 1 - 3·fl32(1/3) = -3e-8).
    m = np_sar_min_det(p.coef[0].double().numpy(), sup, (h, w))
    syn = SARSynthesizer()
    try:
        y = syn(p, (h, w), generator=torch.Generator().manual_seed(0))
    except UnstableModelError:
        assert m < 2 * syn.tol, f"valid model (min|det| = {m:.3g}) rejected"
        return
    assert m > 0.5 * syn.tol, f"singular model (min|det| = {m:.3g}) synthesized"
    assert y.shape == (1, 1, h, w) and y.dtype == dtype and not y.is_complex()
    assert bool(torch.isfinite(y).all())


@settings(max_examples=30, **SETTINGS)
@given(coef=st.lists(st.floats(-0.6, 0.6), min_size=48, max_size=48), seed=st.integers(0, 100))
def test_sar_three_planes_valid_iff_nonsingular(coef, seed):
    sup = Support.nearest(3, planes=3)
    coef = coef[:sup.num_terms]
    g = torch.Generator().manual_seed(seed)
    p = SARParams(coef=torch.tensor([coef], dtype=F64), sigma2=torch.rand(1, 3, generator=g, dtype=F64) + 0.1,
                  mean=torch.zeros(1, 3, dtype=F64), support=sup)
    size = (10, 12)
    m = np_sar_min_det(np.array(coef), sup, size)
    syn = SARSynthesizer()
    try:
        y = syn(p, size, generator=torch.Generator().manual_seed(seed))
    except UnstableModelError:
        assert m < 2 * syn.tol
        return
    assert m > 0.5 * syn.tol and bool(torch.isfinite(y).all())


@settings(max_examples=40, **SETTINGS)
@given(a=st.floats(-1.3, 1.3), b=st.floats(-1.3, 1.3), size=st.tuples(st.integers(1, 16), st.integers(1, 16)))
def test_car_stable_iff_inside_the_stability_region(a, b, size):
    """Y_r = a Y_{r-(0,1)} + b Y_{r-(1,0)} + e is stable iff |a| + |b| < 1 (2-D causal filter)."""
    p = one_plane("car", [a, b], [(0, -1), (-1, 0)])
    row = float(p.coef[0, p.support.terms.index((0, 0, (0, -1)))])
    assume(abs(row) != 1.0)  # an exact within-row unit root: test_car_exact_unit_root_is_unstable
    r = abs(a) + abs(b)
    try:
        y = CARSynthesizer()(p, size, generator=torch.Generator().manual_seed(1))
    except UnstableModelError:
        assert r > 1 - 1e-3, f"stable model |a|+|b| = {r} rejected"
        return
    assert r < 1 + 1e-3, f"unstable model |a|+|b| = {r} synthesized"
    assert y.shape == (1, 1, *size) and bool(torch.isfinite(y).all())


@settings(max_examples=40, **SETTINGS)
@given(a=st.floats(-0.6, 0.6), b=st.floats(-0.6, 0.6), size=st.tuples(st.integers(1, 16), st.integers(1, 16)))
def test_gmrf_valid_iff_positive_denominator(a, b, size):
    offs = [(0, 1), (1, 0)]
    p = one_plane("gmrf", [a, b], offs)
    m = np_gmrf_min_den(np.array([a, b]), offs, size)
    syn = GMRFSynthesizer()
    try:
        y = syn(p, size, generator=torch.Generator().manual_seed(2))
    except UnstableModelError:
        assert m < 2 * syn.tol
        return
    assert m > 0.5 * syn.tol and bool(torch.isfinite(y).all())


@settings(max_examples=40, **SETTINGS)
@given(model=st.sampled_from(["sar", "car", "gmrf"]), field=st.sampled_from(["coef", "sigma2", "mean", "shape"]),
       bad=st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0]))
def test_invalid_params_raise_at_construction(model, field, bad):
    """Non-finite coefficients, non-positive or non-finite variances, wrong shapes: ValueError."""
    offs = [(0, -1)] if model == "car" else [(0, 1)]
    good = {"coef": torch.tensor([[0.2]], dtype=F64), "var": torch.ones(1, 1, dtype=F64),
            "mean": torch.zeros(1, 1, dtype=F64)}
    if field == "coef":
        if math.isfinite(bad):
            return  # any finite coefficient is a params object; its validity is checked at synthesis
        good["coef"] = torch.tensor([[bad]], dtype=F64)
    elif field == "sigma2":
        good["var"] = torch.tensor([[bad]], dtype=F64)
    elif field == "shape":
        good["coef"] = torch.zeros(1, 2, dtype=F64)
    else:
        return  # mean and basis: test_non_finite_mean_is_rejected
    sup = Support({(0, 0): offs}, planes=1)
    with pytest.raises(ValueError):
        if model == "sar":
            SARParams(coef=good["coef"], sigma2=good["var"], mean=good["mean"], support=sup)
        elif model == "gmrf":
            GMRFParams(coef=good["coef"], sigma2=good["var"], mean=good["mean"], support=sup)
        else:
            CARParams(coef=good["coef"], noise_cov=good["var"][:, :, None], mean=good["mean"], support=sup)


STRESS_KINDS = ["texture", "constant", "near-constant", "scaled", "low-variance-plane", "saturated-8bit",
                "collinear", "nan", "inf"]


def stress_image(kind: str, exponent: int, size: int, dtype, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = builtin_texture(size=64, dtype=F64)[..., :size, :size]
    noise = torch.rand(1, 3, size, size, generator=g, dtype=F64)
    if kind == "texture":
        x = base
    elif kind == "constant":
        x = torch.full_like(base, 0.25)
    elif kind == "near-constant":
        x = 0.5 + 10.0 ** (exponent / 3 - 3) * noise  # contrast 1e-13 .. 1e7
    elif kind == "scaled":
        x = base * 10.0 ** exponent
    elif kind == "low-variance-plane":
        x = torch.cat([base[:, :2], 0.5 + 1e-4 * noise[:, 2:]], 1)
    elif kind == "saturated-8bit":
        x = (base * (1 + (exponent % 4) / 5)).clamp(0, 1).mul(255).round().div(255)  # 0 .. ~100% of R at 255
    elif kind == "collinear":
        x = base[:, :1].expand(-1, 3, -1, -1).contiguous()
    else:
        x = base.clone()
        x[0, seed % 3, seed % size, (seed // 3) % size] = math.nan if kind == "nan" else math.inf
    return x.to(dtype)


@settings(max_examples=50, **SETTINGS)
@given(kind=st.sampled_from(STRESS_KINDS), model=st.sampled_from(["sar", "sar-pca2d", "car", "gmrf"]),
       exponent=st.integers(-30, 30), size=st.integers(4, 24), dtype=st.sampled_from([torch.float32, torch.float64]),
       seed=st.integers(0, 1000))
def test_estimators_under_stress_fail_clearly_or_give_finite_models(kind, model, exponent, size, dtype, seed):
    x = stress_image(kind, exponent, size, dtype, seed)
    try:
        p = estimator(model)(x)
    except ValueError as e:  # UnstableModelError included: a clear error with a message
        assert str(e)
        if kind in ("nan", "inf"):
            assert "NaN/Inf" in str(e)
        if kind == "constant":
            assert "constant" in str(e)
        return
    assert kind not in ("nan", "inf", "constant"), f"{kind} input accepted"
    assert finite_params(p), "estimator returned non-finite params"
    y = SYNTH[model.split("-")[0]]()(p, (9, 11), generator=torch.Generator().manual_seed(0))
    assert y.dtype == dtype and bool(torch.isfinite(y).all()), "finite params gave a non-finite synthesis"


@pytest.mark.parametrize("kind", ["texture", "near-constant", "low-variance-plane", "saturated-8bit", "nan"])
def test_ml_estimator_under_stress(kind):
    x = stress_image(kind, 0, 16, F64, 3)
    try:
        with warnings.catch_warnings():
            # 36 terms on 16² pixels: ML may stop at its 20 steps (it says so); the result must
            # still be a finite, valid model.
            warnings.simplefilter("ignore", ConvergenceWarning)
            p = estimator("sar-ml")(x)
    except ValueError as e:
        assert kind == "nan" and "NaN/Inf" in str(e)
        return
    assert kind != "nan" and finite_params(p) and torch.isfinite(p.loglik).all()
    assert bool(torch.isfinite(SARSynthesizer()(p, (8, 8))).all())


# ---------------------------------------------------------------------------- targeted cases
@pytest.mark.parametrize("model", ["sar", "car", "gmrf"])
@pytest.mark.parametrize("eps,ok", [(1e-3, True), (1e-12, False), (0.0, False)])
def test_near_unstable_parameters(model, eps, ok):
    """det Λ → 0: finite (and large) fields down to the tolerance, UnstableModelError below it."""
    if model == "sar":
        p = one_plane("sar", [1 - eps], [(0, 1)])
    elif model == "car":
        p = one_plane("car", [1 - eps], [(0, -1)])
    else:
        p = one_plane("gmrf", [0.5 - eps / 2], [(0, 1)])
    st_ = p.stability()
    m = float(st_.get("min_abs_det", st_.get("min_denominator"))[0])
    assert m == pytest.approx(eps, abs=1e-12)
    syn = SYNTH[model]()
    if ok:
        y = syn(p, (64, 64), generator=torch.Generator().manual_seed(0))
        assert bool(torch.isfinite(y).all()) and float(y.std()) > 1.0  # near-unit-root: large variance
    else:
        with pytest.raises(UnstableModelError, match="unstable|invalid"):
            syn(p, (64, 64), generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("model,coef,offs", [("car", [1.5], [(0, -1)]), ("gmrf", [0.75], [(0, 1)])])
def test_beyond_the_boundary_raises(model, coef, offs):
    with pytest.raises(UnstableModelError):
        SYNTH[model]()(one_plane(model, coef, offs), (16, 16))


@pytest.mark.parametrize("a", [1.0, -1.0])
def test_car_exact_unit_root_is_unstable(a):
    """M0(ω2) = I − Σ_{s1=0} A_s e^{iω2 s2} is singular for an exact within-row unit root."""
    with pytest.raises(UnstableModelError):
        CARSynthesizer()(one_plane("car", [a, 0.0], [(0, -1), (-1, 0)]), (8, 8))


def test_sar_beyond_unit_coefficient_is_a_valid_torus_field():
    """Documented: SAR validity is det Λ_t ≠ 0 on the lattice (MODEL.md); |a| > 1 one-sided is valid."""
    p = one_plane("sar", [1.5], [(0, 1)])
    assert float(p.stability()["min_abs_det"][0]) == pytest.approx(0.5)
    assert bool(torch.isfinite(SARSynthesizer()(p, (16, 16))).all())


@pytest.mark.parametrize("name", ["sar", "sar-pca2d", "car", "gmrf"])
def test_degenerate_images_raise_clear_errors(name, wood):
    with pytest.raises(ValueError, match="constant"):
        estimator(name)(torch.full((1, 3, 16, 16), 0.7, dtype=F64))
    x = wood.clone()
    x[0, 1, 2, 3] = math.nan
    with pytest.raises(ValueError, match="NaN/Inf"):
        estimator(name)(x)
    x[0, 1, 2, 3] = -math.inf
    with pytest.raises(ValueError, match="NaN/Inf"):
        estimator(name)(x.float())
    sat = wood.clone()
    sat[:, 2] = 1.0  # one saturated plane
    with pytest.raises(ValueError, match="plane 2 is constant"):
        estimator(name)(sat)
    with pytest.raises(ValueError, match="smaller than the minimum"):
        estimator(name)(wood[..., :3, :3])


def test_collinear_planes():
    """Identical R, G, B: the 3D SAR's normal equations are singular and the KL (pca2d) planes
    beyond the first are constant (clear errors, either); CAR and GMRF handle the rank-deficient
    colour distribution."""
    x = builtin_texture(size=32, dtype=F64)[:, :1].expand(-1, 3, -1, -1).contiguous()
    with pytest.raises(ValueError, match="singular normal equations|constant"):
        estimator("sar")(x)
    for name in ("sar-pca2d", "car", "gmrf"):
        try:
            p = estimator(name)(x)
        except ValueError as e:
            assert name == "sar-pca2d" and "constant" in str(e)
            continue
        y = SYNTH[name.split("-")[0]]()(p, (16, 16), generator=torch.Generator().manual_seed(0))
        assert finite_params(p) and bool(torch.isfinite(y).all())
        # The synthesis keeps the planes (nearly) identical.
        r = torch.corrcoef(y[0].flatten(1))
        assert float(r.min()) > 0.99, (name, r)


@pytest.mark.parametrize("name", ["sar", "sar-pca2d", "gmrf"])
@pytest.mark.parametrize("scale", [1e-30, 1e-6, 1e30])
def test_fits_are_scale_equivariant(name, scale, wood):
    """x → s·x: the same coefficients, variances × s² (the estimators normalise in float64)."""
    p1, ps = estimator(name)(wood), estimator(name)(wood * scale)
    torch.testing.assert_close(ps.coef, p1.coef, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(ps.sigma2 / scale ** 2, p1.sigma2, rtol=1e-6, atol=0)


@pytest.mark.parametrize("scale", [1e-3, 1e-6])
def test_car_fit_is_scale_equivariant(scale, wood):
    p1, ps = estimator("car")(wood), estimator("car")(wood * scale)
    torch.testing.assert_close(ps.coef, p1.coef, rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(ps.noise_cov / scale ** 2, p1.noise_cov, rtol=1e-3, atol=0)


def test_float32_overflow_of_variance_is_a_clear_error(wood):
    """A float32 image with values ~1e30 is finite, but its variance (~1e60) is not a float32."""
    for name in ("sar", "car", "gmrf"):
        with pytest.raises(ValueError):
            estimator(name)((wood * 1e30).float())


@pytest.mark.parametrize("name", ["sar", "car", "gmrf"])
def test_float32_against_float64_fits(name, wood):
    p64, p32 = estimator(name)(wood), estimator(name)(wood.float())
    assert p32.coef.dtype == torch.float32
    torch.testing.assert_close(p32.coef.double(), p64.coef, rtol=0, atol=1e-5)


@pytest.mark.parametrize("eps", [1e-2, 1e-4, 1e-6])
def test_float32_synthesis_error_grows_like_one_over_min_det(eps):
    """Same params and noise in float32 and float64: relative RMS error ≲ 1e-8 / min|det Λ|
    (measured ≈ 1.5e-8 / eps): near-unstable models need float64 (documented graceful degradation)."""
    p = one_plane("sar", [1 - eps], [(0, 1)])
    noise = torch.randn(1, 1, 128, 128, generator=torch.Generator().manual_seed(0), dtype=F64)
    y64 = SARSynthesizer()(p, (128, 128), noise=noise)
    y32 = SARSynthesizer()(p.to(torch.float32), (128, 128), noise=noise.float())
    assert y32.dtype == torch.float32 and bool(torch.isfinite(y32).all())
    rel = float((y32.double() - y64).pow(2).mean().sqrt() / y64.std())
    assert rel < 1e-7 / eps


def test_float32_against_float64_synthesis_of_a_fitted_texture(wood):
    p = estimator("sar")(wood)
    noise = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(0), dtype=F64)
    y64 = SARSynthesizer()(p, (64, 64), noise=noise)
    y32 = SARSynthesizer()(p.to(torch.float32), (64, 64), noise=noise.float())
    assert float((y32.double() - y64).pow(2).mean().sqrt() / y64.std()) < 1e-4


@pytest.mark.parametrize("model", ["sar", "car", "gmrf"])
@pytest.mark.parametrize("size", [(1, 1), (1, 7), (2, 3), (8, 8)])
def test_tiny_outputs(model, size):
    offs = [(0, -1)] if model == "car" else [(0, 1)]
    p = one_plane(model, [0.3], offs)
    y = SYNTH[model]()(p, size, generator=torch.Generator().manual_seed(0))
    assert y.shape == (1, 1, *size) and bool(torch.isfinite(y).all())


@pytest.mark.parametrize("name", ["sar", "sar-pca2d", "car", "gmrf"])
def test_tiny_8x8_inputs(name, wood):
    p = estimator(name)(wood[..., :8, :8])
    y = SYNTH[name.split("-")[0]]()(p, (64, 64), generator=torch.Generator().manual_seed(0))
    assert finite_params(p) and bool(torch.isfinite(y).all())


def test_large_output_4096():
    """4096² × 1 plane float32 from a 64² fit (enlargement): finite, the mean kept, the spread
    of the training texture (within 20%)."""
    x = builtin_texture(size=64)[:, :1]
    p = SAREstimator(Support.nearest(3, planes=1), stabilize=True)(x)
    y = SARSynthesizer(cache_size=0)(p, (4096, 4096), generator=torch.Generator().manual_seed(0))
    assert y.shape == (1, 1, 4096, 4096) and y.dtype == torch.float32
    assert bool(torch.isfinite(y).all())
    assert float(y.mean()) == pytest.approx(float(x.mean()), abs=1e-4)
    assert 0.2 < float(y.std()) / float(x.std()) < 5


def test_stabilized_fit_is_valid_at_every_output_size():
    """The estimator checks validity on a 64² grid; an enlarged lattice samples frequencies near
    DC where |det Λ| is smaller (wood: 2.4e-6 on 64², 6.4e-8 on 8192²). The synthesizer's
    singularity tolerance (100× below the estimator's) must leave room for that."""
    x = builtin_texture(size=64)
    p = SAREstimator(Support.nearest(3, planes=3), stabilize=True)(x)
    # Near-DC block of the 8192² lattice (where the minimum is), numpy, from the definition.
    n, k = 8192, 48
    t = np.r_[0:k, n - k:n]
    w1, w2 = 2 * np.pi * t[:, None] / n, 2 * np.pi * t[None, :] / n
    lam = np.zeros((2 * k, 2 * k, 3, 3), dtype=complex)
    lam[..., range(3), range(3)] = 1
    for a, (i, j, s) in zip(p.coef[0].double().numpy(), p.support.terms):
        lam[..., i, j] -= a * np.exp(1j * (w1 * s[0] + w2 * s[1]))
    assert float(np.abs(np.linalg.det(lam)).min()) >= SARSynthesizer().tol


@pytest.mark.parametrize("model", ["sar", "car", "gmrf"])
@pytest.mark.parametrize("field", ["mean", "basis"])
def test_non_finite_mean_is_rejected(model, field):
    offs = [(0, -1)] if model == "car" else [(0, 1)]
    nan = torch.full((1, 1), math.nan, dtype=F64)
    kw = {"coef": torch.tensor([[0.2]], dtype=F64), "mean": nan if field == "mean" else torch.zeros(1, 1, dtype=F64),
          "support": Support({(0, 0): offs}, planes=1)}
    if field == "basis":
        kw["basis"] = torch.full((1, 1, 1), math.inf, dtype=F64)
    cls = {"sar": SARParams, "car": CARParams, "gmrf": GMRFParams}[model]
    var = {"noise_cov": torch.ones(1, 1, 1, dtype=F64)} if model == "car" else {"sigma2": torch.ones(1, 1, dtype=F64)}
    with pytest.raises(ValueError):
        cls(**kw, **var)


def test_car_non_positive_definite_noise_cov_is_a_value_error():
    with pytest.raises(ValueError):
        p = one_plane("car", [0.2], [(0, -1)], sigma2=-1.0)
        CARSynthesizer()(p, (4, 4))


def test_pyramid_rejects_non_finite_input():
    x = torch.rand(1, 1, 8, 8)
    x[0, 0, 3, 3] = math.nan
    with pytest.raises(ValueError, match="NaN|finite"):
        laplacian_pyramid(x, 2)
