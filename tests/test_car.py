"""3D CAR: estimator, wavefront recursion, synthesizer, stability."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from torchbtf.models.base import UnstableModelError
from torchbtf.models.car import (
    CAREstimator,
    CARParams,
    CARSynthesizer,
    car_fit,
    car_recursion,
    car_spectral_filter,
    car_spectral_power,
    car_synthesis_method,
    car_synthesize,
    car_window_power,
    car_window_variance,
    wavefront_slope,
)
from torchbtf.support import Support

F64 = torch.float64


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _naive(coef, support, noise):
    """Pixel-by-pixel raster recursion with zeros outside the rectangle (reference)."""
    H, W = noise.shape[-2:]
    y = torch.zeros_like(noise)
    for r1 in range(H):
        for r2 in range(W):
            v = noise[:, :, r1, r2].clone()
            for k, (i, j, s) in enumerate(support.terms):
                a, b = r1 + s[0], r2 + s[1]
                if 0 <= a < H and 0 <= b < W:
                    v[:, i] += coef[:, k] * y[:, j, a, b]
            y[:, :, r1, r2] = v
    return y


def _known_params(B=1, dtype=F64):
    """A stable 3D CAR with cross-plane terms on the paper's 3-neighbour causal support."""
    sup = Support.nearest(3, planes=3, kind="causal")
    g = torch.Generator().manual_seed(5)
    coef = 0.06 * torch.randn(sup.num_terms, generator=g, dtype=F64)
    for k, (i, j, s) in enumerate(sup.terms):
        if i == j:
            coef[k] = {(-1, 0): 0.45, (0, -1): 0.4, (-1, -1): -0.2}[s]
    A = torch.randn(3, 3, generator=g, dtype=F64)
    cov = 0.02 * (A @ A.T + 3 * torch.eye(3, dtype=F64))
    p = CARParams(coef=coef.expand(B, -1).clone(), noise_cov=cov.expand(B, 3, 3).clone(),
                  mean=torch.tensor([[0.5, 0.4, 0.3]], dtype=F64).expand(B, 3).clone(), support=sup)
    return p.to(dtype)


@pytest.mark.parametrize("support", [Support.nearest(3, planes=3, kind="causal"),
                                     Support.hierarchical(2, planes=2, kind="causal"),
                                     Support({(0, 0): [(0, -2), (-1, 2)], (1, 0): [(-2, -1)], (1, 1): [(0, -1)]})])
@pytest.mark.parametrize("B", [1, 2])
def test_recursion_equals_naive_loop(support, B):
    g = _gen(1)
    coef = 0.2 * torch.randn(B, support.num_terms, generator=g, dtype=F64)
    noise = torch.randn(B, support.planes, 8, 9, generator=g, dtype=F64)
    fast = car_recursion(coef, support, noise)
    torch.testing.assert_close(fast, _naive(coef, support, noise), rtol=0, atol=1e-12)


def test_wavefront_slope():
    assert wavefront_slope([(-1, 0), (0, -1), (-1, -1)]) == 1
    assert wavefront_slope([(0, -1)]) == 0
    assert wavefront_slope([(-1, 1), (0, -1)]) == 2
    assert wavefront_slope([(-1, -3)]) == 0
    with pytest.raises(ValueError, match="not causal"):
        wavefront_slope([(1, 0)])


def test_estimate_is_the_exact_regression():
    """With a negligible prior the estimate is the multivariate least-squares regression of
    Y_r on X_r over the valid pixels: compare with numpy lstsq on an explicit design matrix."""
    sup = Support.nearest(3, planes=3, kind="causal")
    x = torch.rand(2, 3, 20, 17, generator=_gen(2), dtype=F64)
    z = x - x.mean((-2, -1), keepdim=True)
    fit = car_fit(z, sup, prior=0.0)
    offs = sup.spatial_offsets()
    for b in range(2):
        zn = z[b].numpy()
        rows, ys = [], []
        for r1 in range(1, 20):
            for r2 in range(1, 17):
                rows.append(np.concatenate([zn[:, r1 + s1, r2 + s2] for s1, s2 in offs]))
                ys.append(zn[:, r1, r2])
        X, Y = np.array(rows), np.array(ys)
        G, *_ = np.linalg.lstsq(X, Y, rcond=None)  # (3η, 3): Y ≈ X G
        want = [G[offs.index(s) * 3 + j, i] for i, j, s in sup.terms]
        np.testing.assert_allclose(fit["coef"][b].numpy(), want, rtol=0, atol=1e-10)
        res = Y - X @ G
        np.testing.assert_allclose(fit["noise_cov"][b].numpy() * fit["beta"], res.T @ res, rtol=1e-9, atol=1e-12)
    assert fit["beta"] == 2.0 + 19 * 16 - 1


def test_recovers_known_parameters():
    """The Bayesian estimate of a causal AR is the conditional ML estimate, consistent and
    asymptotically normal with covariance Σ_ii [V_x^{-1}]_jj; every coefficient must be within
    5 standard errors (two-sided p ≈ 6e-7 per coefficient, fixed seed)."""
    p = _known_params(B=4)
    y = car_synthesize(p, (128, 128), generator=_gen(3))
    est = CAREstimator(prior=1e-8)(y)
    sup = p.support
    z = y - y.mean((-2, -1), keepdim=True)
    offs = sup.spatial_offsets()
    views = [z[:, :, 1 + s1:128 + s1, 1 + s2:128 + s2] for s1, s2 in offs]
    X = torch.stack(views, 1).reshape(4, 3 * len(offs), -1)
    Vx_inv = torch.linalg.inv(X @ X.transpose(1, 2))
    se = torch.stack([(p.noise_cov[:, i, i] * Vx_inv[:, offs.index(s) * 3 + j, offs.index(s) * 3 + j]).sqrt()
                      for i, j, s in sup.terms], 1)
    err = (est.coef - p.coef).abs()
    assert float(se.max()) < 0.02  # the check is tight: a few hundredths at most
    assert bool((err < 5 * se).all()), float((err / se).max())
    # Noise covariance: se(Σ_ij) ≈ sqrt((Σ_ii Σ_jj + Σ_ij²) / n).
    n = 127 * 127
    S = p.noise_cov
    se_cov = ((S.diagonal(dim1=1, dim2=2)[:, :, None] * S.diagonal(dim1=1, dim2=2)[:, None, :] + S ** 2) / n).sqrt()
    assert bool(((est.noise_cov - S).abs() < 5 * se_cov).all())
    torch.testing.assert_close(est.mean, p.mean, atol=0.05, rtol=0)
    assert est.spectral == "3d" and est.basis is None and bool((est.shrink == 1).all())


def test_determinism_and_enlargement():
    p = _known_params()
    syn = CARSynthesizer()
    a = syn(p, (70, 50), generator=_gen(7))
    b = syn(p, (70, 50), generator=_gen(7))
    c = syn(p, (70, 50), generator=_gen(8))
    assert a.shape == (1, 3, 70, 50) and a.dtype == F64
    assert torch.equal(a, b) and not torch.allclose(a, c)
    # Enlargement: fit on 48², synthesize 300×260; the marginal variances of the large field
    # match the model's stationary variances (spectral density) — measured spread over seeds
    # is ~3 %, the tolerance 15 %.
    small = syn(p, (48, 48), generator=_gen(9))
    q = CAREstimator()(small)
    big = syn(q, (300, 260), generator=_gen(10))
    assert big.shape == (1, 3, 300, 260) and torch.isfinite(big).all()
    S = q.spectral_density((256, 256)).real.mean((1, 2)).diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(big.var((-2, -1)), S, rtol=0.15, atol=0)


def test_stationary_statistics_match_model():
    """The discarded start-up margin makes the output stationary: the lag-1 autocovariances
    of a synthesized field match the model's (inverse DFT of the spectral density)."""
    p = _known_params(B=2)
    y = car_synthesize(p, (192, 192), generator=_gen(11))
    z = y - p.mean[..., None, None]
    S = p.spectral_density((192, 192))  # (B, H, W, C, C)
    acf = torch.fft.ifft2(S.permute(0, 3, 4, 1, 2)).real  # acf[i, j, u] = E[Y_i(r) Y_j(r+u)]
    for u in [(0, 0), (1, 0), (0, 1)]:
        emp = (z * torch.roll(z, shifts=(-u[0], -u[1]), dims=(-2, -1))).mean((-2, -1))
        want = acf[:, torch.arange(3), torch.arange(3), u[0], u[1]]
        torch.testing.assert_close(emp, want, rtol=0.1, atol=0.0)


def test_pca2d_variant():
    p = _known_params()
    y = car_synthesize(p, (96, 96), generator=_gen(12))
    q = CAREstimator(spectral="pca2d")(y.float())
    assert q.dtype == torch.float32 and q.spectral == "pca2d"
    assert all(i == j for i, j, _ in q.support.terms) and q.coef.shape == (1, 9)
    torch.testing.assert_close(q.basis[0].T @ q.basis[0], torch.eye(3), atol=1e-5, rtol=0)
    assert float((q.noise_cov - torch.diag_embed(q.sigma2)).abs().max()) == 0.0
    out = CARSynthesizer()(q, (128, 128), generator=_gen(13))
    assert out.shape == (1, 3, 128, 128) and out.dtype == torch.float32
    # Colour covariance of the synthesis vs the training image (tolerance: twice the measured
    # spread over seeds, ~10 %).
    def ccov(v):
        f = v[0].reshape(3, -1).double()
        f = f - f.mean(1, keepdim=True)
        return f @ f.T / f.shape[1]
    torch.testing.assert_close(ccov(out), ccov(y), atol=0.2 * float(ccov(y).diagonal().max()), rtol=0)


def test_stability_measures():
    sup = Support({(0, 0): [(0, -1)]})
    p = CARParams(coef=torch.tensor([[0.5]], dtype=F64), noise_cov=torch.ones(1, 1, 1, dtype=F64),
                  mean=torch.zeros(1, 1, dtype=F64), support=sup)
    st = p.stability()
    # |1 − 0.5 e^{iω}| is smallest at ω = 0; the row AR's root gives spectral radius 0.5.
    torch.testing.assert_close(st["min_abs_det"], torch.tensor([0.5], dtype=F64))
    torch.testing.assert_close(st["spectral_radius"], torch.tensor([0.5], dtype=F64))
    torch.testing.assert_close(st["cond"], torch.tensor([1.0], dtype=F64))  # a 1×1 B_t: cond 1
    sup2 = Support({(0, 0): [(-1, 0)]})
    p2 = CARParams(coef=torch.tensor([[0.7]], dtype=F64), noise_cov=torch.ones(1, 1, 1, dtype=F64),
                   mean=torch.zeros(1, 1, dtype=F64), support=sup2)
    torch.testing.assert_close(p2.stability()["spectral_radius"], torch.tensor([0.7], dtype=F64))


def _params1(coef, s=(0, -1)):
    return CARParams(coef=torch.tensor([[coef]], dtype=F64), noise_cov=torch.ones(1, 1, 1, dtype=F64),
                     mean=torch.zeros(1, 1, dtype=F64), support=Support({(0, 0): [s]}))


def test_invalid_params_raise():
    # Explosive AR: |det| on the torus is fine (≥ 0.5) but the recursion diverges.
    with pytest.raises(UnstableModelError, match="spectral radius"):
        CARSynthesizer()(_params1(1.5), (16, 16))
    # Unit root: det B_t = 0 at ω = 0.
    with pytest.raises(UnstableModelError, match="det"):
        CARSynthesizer()(_params1(1.0), (16, 16))
    # The divergence guard of the recursion itself.
    with pytest.raises(UnstableModelError, match="diverges"):
        car_recursion(torch.tensor([[1.5]]), Support({(0, 0): [(0, -1)]}), torch.randn(1, 1, 4, 400), guard=1e3)
    with pytest.raises(TypeError):
        CARSynthesizer()("not params", (8, 8))


def test_unstable_fit_raises_or_shrinks():
    # A random walk along rows and columns: the fit is near the unit root, so a strict
    # tolerance rejects it; stabilize=True shrinks just enough.
    x = torch.randn(1, 1, 64, 64, generator=_gen(14), dtype=F64).cumsum(-1).cumsum(-2)
    sup = Support.nearest(3, planes=1, kind="causal")
    # The fit is the integrated process y_r ≈ y_(r-(0,1)) + y_(r-(1,0)) − y_(r-(1,1)): a unit root.
    with pytest.raises(UnstableModelError, match=r"spectral radius 0\.99|spectral radius 1"):
        CAREstimator(sup)(x)
    # A valid but nearly singular fit (the shrunk one below) still fails a strict tolerance.
    with pytest.raises(UnstableModelError, match="tolerance 0.9"):
        CAREstimator(sup, tol=0.9)(torch.randn(1, 1, 64, 64, generator=_gen(16), dtype=F64).cumsum(-1))
    p = CAREstimator(sup, tol=0.02, stabilize=True)(x)
    c = float(p.shrink[0])
    assert 0 < c < 1
    m = float(p.stability()["min_abs_det"][0])
    assert 0.2 <= m < 0.2 + 1e-6  # shrunk to 10·tol, on the valid side of the bisection
    out = CARSynthesizer()(p, (32, 32), generator=_gen(15))
    assert torch.isfinite(out).all()


def test_bad_input():
    est = CAREstimator()
    with pytest.raises(ValueError, match="NaN"):
        x = torch.rand(1, 3, 16, 16)
        x[0, 1, 3, 3] = math.nan
        est(x)
    with pytest.raises(ValueError, match="constant"):
        x = torch.rand(1, 3, 16, 16)
        x[0, 2] = 0.25
        est(x)
    with pytest.raises(ValueError, match="smaller than"):
        est(torch.rand(1, 3, 2, 16))
    with pytest.raises(TypeError):
        est(torch.ones(1, 3, 16, 16, dtype=torch.int64))
    with pytest.raises(ValueError, match="channels"):
        CAREstimator(Support.nearest(3, planes=2, kind="causal"))(torch.rand(1, 3, 16, 16))
    with pytest.raises(ValueError, match="causal"):
        CAREstimator(Support.nearest(3, planes=3, kind="half"))
    with pytest.raises(ValueError, match="spectral"):
        CAREstimator(spectral="4d")
    with pytest.raises(ValueError, match="beta0"):
        CAREstimator(beta0=0.5)
    with pytest.raises(ValueError, match="size"):
        CARSynthesizer()(_params1(0.3), (0, 4))


def test_prior_matrix_and_beta0():
    """A float prior v means V0 = v·ḡ·I (ḡ: mean Gram diagonal); β0 only rescales Σ̂ = λ / (β0 + n − 1)."""
    from torchbtf.models.car import car_gram

    x = torch.rand(1, 3, 24, 24, generator=_gen(17), dtype=F64)
    sup = Support.nearest(3, planes=3, kind="causal")
    a = CAREstimator(sup, prior=0.5, calibrate=False)(x)  # the Bayesian Σ̂ as it is
    G, _ = car_gram(x - x.mean((-2, -1), keepdim=True), sup)
    gbar = float(torch.diagonal(G[0]).mean())
    b = CAREstimator(sup, prior=0.5 * gbar * torch.eye(12, dtype=F64))(x)
    torch.testing.assert_close(a.coef, b.coef, rtol=0, atol=1e-14)
    c = CAREstimator(sup, prior=0.5, beta0=11.0, calibrate=False)(x)
    n = 23 * 23  # valid pixels: one row on top and one column on the left are lost
    torch.testing.assert_close(c.noise_cov * (11.0 + n - 1), a.noise_cov * (2.0 + n - 1), rtol=1e-12, atol=0)
    # The prior is a ridge: a huge one shrinks the coefficients towards zero.
    big = CAREstimator(sup, prior=1e6)(x)
    assert float(big.coef.abs().max()) < 1e-3 < float(a.coef.abs().max())
    with pytest.raises(ValueError, match="prior V0"):
        CAREstimator(sup, prior=torch.eye(5, dtype=F64))(x)


def test_stabilized_fit_is_accepted_by_the_synthesizer_after_float32_rounding():
    """Regression: a stabilized coarse level (8x8, shrunk) used to sit at spectral radius ~1 - 1e-7,
    which float32 storage pushed over the synthesizer's limit. Stabilization now keeps a margin."""
    from torchbtf import MultiscaleModel
    from torchbtf.data import sampling, synthetic_btf

    btf, _ = synthetic_btf(sampling=sampling.hemisphere([0, 30, 60], [1, 6, 8]), size=64, seed=0)
    x = btf.get(0, 3, linear=False)[None]
    m = MultiscaleModel(levels=4, factor="car", support=Support.nearest(6, planes=3, kind="causal"), stabilize=True)
    p = m.fit(x)
    assert float(p.levels[-1].shrink) < 1.0
    assert float(p.levels[-1].stability()["spectral_radius"]) < 0.999 + 1e-6
    y = m.sample(p, (64, 64), generator=torch.Generator().manual_seed(0))
    assert y.shape == (1, 3, 64, 64) and torch.isfinite(y).all()


# ---------------------------------------------------------------------------- near-unit-root fits
def test_band_limited_crops_synthesize_with_calibrated_variance():
    """Upsampled and blurred photographs give near-unit-root CAR fits (recursion spectral radius
    near 1): the recursion from a 32-px margin gave 0.63-0.75x the std (its start-up transient
    decays as ρ^32). Method "auto" draws them from the stationary spectrum on the torus, for
    which the estimator calibrated the variance: the std of 16 draws is within 5 % (measured
    spread 1-2 %)."""
    from torchbtf.models.car import car_synthesis_method
    from torchbtf.textures import real_texture

    for name, deg in [("gravel", "upsample2"), ("hubble_deep_field", "blur")]:
        x = real_texture(name, deg, 64)
        p = CAREstimator(stabilize=True)(x)
        assert bool(car_synthesis_method(p.coef, p.support).all())
        ys = torch.cat([car_synthesize(p, (64, 64), generator=_gen(s)) for s in range(16)])
        ratio = ys.std((-2, -1)).mean(0) / x.std((-2, -1))[0]
        torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=0.05, rtol=0)


def test_calibration_targets_the_whole_crops_variance_and_phase_draws_have_it_exactly():
    """The variance target is the crop's sample variance over every pixel. It was the Gram
    matrix's interior (the pixels whose causal neighbourhood is inside the crop): on a blurred
    64² brick crop that interior has 0.88x the crop's variance, and every draw had 0.94x its std.
    A spectral draw of random-phase noise (the default) has the calibrated variance in every
    draw; Gaussian draws scatter around it."""
    from torchbtf.models.car import car_gram, car_synthesis_method
    from torchbtf.textures import real_texture

    x = real_texture("brick", "blur", 64, dtype=F64)
    p = CAREstimator(stabilize=True)(x)
    assert bool(car_synthesis_method(p.coef, p.support).all())
    G, n = car_gram(x, p.support, p.mean, p.basis)
    assert float(G[0, 0, 0] / n / x.var(unbiased=False)) < 0.9  # the interior's: not the crop's
    ys = torch.cat([CARSynthesizer()(p, (64, 64), generator=_gen(s)) for s in range(4)])
    ratio = ys.std((-2, -1)) / x.std((-2, -1))
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=1e-6, rtol=0)
    yg = torch.cat([CARSynthesizer(noise_kind="gaussian")(p, (64, 64), generator=_gen(s)) for s in range(16)])
    rg = yg.std((-2, -1)).flatten() / x.std()
    assert float(rg.std()) > 0.02 and abs(float(rg.square().mean()) - 1) < 0.15
    with pytest.raises(ValueError, match="noise_kind"):
        CARSynthesizer(noise_kind="white")


def test_spectral_method_has_the_model_covariance():
    """method="spectral" is the torus CAR: its variance and lag-1 covariances are the model's
    (density sampled on the output grid); "auto" keeps the recursion for a fit whose transient
    dies out in the margin."""
    from torchbtf.models.car import car_synthesis_method

    p = _known_params(B=2)
    assert not bool(car_synthesis_method(p.coef, p.support).any())
    y = car_synthesize(p, (192, 192), generator=_gen(21), method="spectral")
    z = y - p.mean[..., None, None]
    S = p.spectral_density((192, 192))
    S[:, 0, 0] = 0  # DC is the mean's
    acf = torch.fft.ifft2(S.permute(0, 3, 4, 1, 2)).real
    for u in [(0, 0), (1, 0), (0, 1)]:
        emp = (z * torch.roll(z, shifts=(-u[0], -u[1]), dims=(-2, -1))).mean((-2, -1))
        want = acf[:, torch.arange(3), torch.arange(3), u[0], u[1]]
        torch.testing.assert_close(emp, want, rtol=0.1, atol=0.0)
    assert torch.allclose(z.mean((-2, -1)), torch.zeros(2, 3, dtype=F64), atol=1e-12)
    with pytest.raises(ValueError, match="method"):
        car_synthesize(p, (8, 8), method="fft")
    with pytest.raises(ValueError, match="method"):
        CARSynthesizer(method="fft")


def test_synthesizer_caches_the_spectral_filter_and_draws_the_same_fields():
    # The synthesizer's cached filter: the functional core's field, bit for bit, and the cache
    # is keyed by the parameter values (an edited copy gets its own filter) and bounded.
    p = _known_params(B=2)
    syn = CARSynthesizer(method="spectral", cache_size=2)
    for size in ((32, 24), (32, 24), (17, 20)):
        a = syn(p, size, generator=_gen(3))
        assert torch.equal(a, car_synthesize(p, size, generator=_gen(3), method="spectral"))
    assert len(syn._cache) == 2
    q = dataclasses.replace(p, noise_cov=2 * p.noise_cov)
    b = syn(q, (32, 24), generator=_gen(3))
    assert torch.equal(b, car_synthesize(q, (32, 24), generator=_gen(3), method="spectral"))
    assert not torch.equal(b, syn(p, (32, 24), generator=_gen(3))) and len(syn._cache) == 2
    syn.clear_cache()
    assert not syn._cache


def test_band_limit_factor():
    """The colour band-limit factor (params.radial: a C×C matrix per ring) takes a blurred crop's
    spectrum distance from 10-18 dB (docs/real_textures.md, before) under 3 dB; its variance
    stays calibrated, both by the spectral draw and by the (filtered) recursion, and it
    round-trips through the state dict. On a colour crop whose planes' coherence the CAR's
    coupling misses (immunohistochemistry 64²: L/a/b 0.96 / 3.21 / 3.57 dB with per-component
    gains, measured) the ring matrices match the cross-spectra (1.00 / 0.86 / 1.03): every Lab
    channel within 1.5 dB."""
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.textures import real_texture

    x = real_texture("hubble_deep_field", "blur", 64)
    p = CAREstimator(stabilize=True)(x)
    q = CAREstimator(stabilize=True, band_limit=False)(x)
    assert p.radial.shape == (1, 17, 3, 3) and q.radial is None
    ys = torch.cat([car_synthesize(p, (64, 64), generator=_gen(s)) for s in range(4)])
    zs = torch.cat([car_synthesize(q, (64, 64), generator=_gen(s)) for s in range(4)])
    with_f = float(power_spectrum_distance(ys.clamp(0, 1), x.expand_as(ys)).mean())
    without = float(power_spectrum_distance(zs.clamp(0, 1), x.expand_as(zs)).mean())
    assert with_f < 3.0 and without > 3 * with_f, (with_f, without)
    tensors, meta = p.to_state()
    back = CARParams.from_state(tensors, meta)
    assert torch.equal(back.radial, p.radial)
    # The recursion with the factor (applied by FFT on the rectangle with margins on all sides):
    # a well-behaved native fit, its variance against the factored density on a large grid.
    n = real_texture("gravel", "native", 64)
    r = CAREstimator(stabilize=True)(n)
    assert r.radial is not None
    big = torch.cat([car_synthesize(r, (128, 128), generator=_gen(40 + s), method="recursion") for s in range(4)])
    S = r.spectral_density((256, 256)).real.mean((1, 2)).diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(big.var((-2, -1)).mean(0, keepdim=True), S, rtol=0.1, atol=0)
    with pytest.raises(ValueError, match="radial"):
        CARParams(coef=p.coef, noise_cov=p.noise_cov, mean=p.mean, support=p.support, radial=p.radial[:, :5])
    c = real_texture("immunohistochemistry", "native", 64)
    pc = CAREstimator(stabilize=True)(c)
    ys = torch.cat([car_synthesize(pc, (64, 64), generator=_gen(50 + s)) for s in range(4)])
    per = power_spectrum_distance(ys.clamp(0, 1), c.expand_as(ys), per_channel=True).mean(0)
    assert float(per.max()) < 1.5, per


@pytest.mark.parametrize("size,window", [((40, 40), None), ((41, 37), None), ((64, 50), (40, 40)), ((63, 63), (40, 40))])
def test_noise_calibration_on_the_half_grid_is_the_full_grid_sum(size, window):
    # calibrate_noise_cov sums Re(F_ij conj F_ik) over the rfft half grid with twin weights:
    # the full grid's sum (F_{-t} = conj F_t), checked against the plain full-grid formula.
    from torchbtf.models.car import _det_inv, _fejer, calibrate_noise_cov, car_transfer
    from torchbtf.models.spectral import _radial_filter

    x = torch.rand(2, 3, 40, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    sup = Support.nearest(3, planes=3, kind="causal")
    p = CAREstimator(sup, stabilize=True)(x)
    coef, cov, radial = p.coef, p.noise_cov, p.radial
    H, W = size
    _, inv = _det_inv(car_transfer(coef, sup, (H, W)))
    inv = _radial_filter(radial, (H, W)).to(inv.dtype) @ inv
    if window is None:
        wt = torch.ones(H, W, dtype=torch.float64)
        wt[0, 0] = 0
    else:
        wt = 1 - _fejer(window[0], H, "cpu")[:, None] * _fejer(window[1], W, "cpu")[None, :]
    M = torch.einsum("bhwij,bhwik,hw->bijk", inv, inv.conj(), wt.to(inv.dtype)).real / (H * W)
    ref = torch.einsum("bijk,bjk->bi", M, cov)
    err = calibrate_noise_cov(coef, cov, sup, size, torch.ones(2, 3, dtype=torch.float64), iters=0,
                              window=window, radial=radial)[1]
    torch.testing.assert_close(1 + err, ref, atol=1e-14, rtol=1e-13)



@pytest.mark.parametrize("name", ["grass", "immunohistochemistry"])
def test_spectral_draws_fit_the_crops_moisan_spectrum_with_their_tiles(name, monkeypatch, moisan_ring_gap):
    # A blurred crop's CAR fit is drawn by its spectrum (a seamless tile). Its band factor is
    # fitted so that those tiles have the crop's Moisan ring powers (car.BAND_MOISAN): measured on
    # 64² crops, 8 draws, the high rings' mean gap grass 3.19 -> 1.36 dB, immunohistochemistry
    # 2.78 -> 1.14, the spectrum distance 2.35 -> 1.23 and 1.36 -> 0.91 dB.
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.models import car
    from torchbtf.models.car import car_synthesis_method
    from torchbtf.textures import real_texture

    x = real_texture(name, "blur", 64, dtype=F64)
    gap, dist = {}, {}
    for on in (False, True):
        monkeypatch.setattr(car, "BAND_MOISAN", on)
        p = CAREstimator(stabilize=True)(x)
        assert bool(car_synthesis_method(p.coef, p.support).all())
        ys = torch.cat([CARSynthesizer()(p, (64, 64), generator=_gen(s)) for s in range(8)])
        gap[on] = moisan_ring_gap(ys, x)
        dist[on] = float(power_spectrum_distance(ys.clamp(0, 1), x.expand_as(ys)).mean())
    assert gap[False] > 2.0 and gap[True] < 0.6 * gap[False], gap
    assert dist[True] < dist[False] - 0.3, dist


def _std_ratios(p, x, n, kind="phase"):
    """Per draw and plane, the std of ``n`` draws of ``p`` at ``x``'s size over ``x``'s: ``(n, C)``."""
    ys = torch.cat([CARSynthesizer(noise_kind=kind)(p, x.shape[-2:], generator=_gen(s)) for s in range(n)])
    return ys.std((-2, -1)) / x.std((-2, -1))


def test_spectral_colour_draws_are_matched_to_their_power_per_ring():
    # A colour filter mixes the planes' random-phase noises; one draw's cross terms left a plane a
    # few % off where its power sits in few frequencies (blurred coffee, 96²: 4-draw std 0.90x).
    # Each plane of a draw now has the filter's ring powers, so its calibrated variance, exactly.
    from torchbtf.textures import real_texture

    x = real_texture("coffee", "blur", 64, dtype=F64)
    p = CAREstimator(stabilize=True)(x)
    assert bool(car_synthesis_method(p.coef, p.support).all()) and x.shape[1] == 3
    ratio = _std_ratios(p, x, 4)
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=1e-6, rtol=0)
    assert car_spectral_power(car_spectral_filter(p, (64, 64)), 64).shape == (1, 3, 17)
    # Without the match (Gaussian noise through the same filter) the draws scatter.
    assert float((_std_ratios(p, x, 4, "gaussian") - 1).abs().max()) > 0.02


def test_recursion_draws_have_the_windows_expected_ring_powers():
    # A native colour crop is drawn by the causal recursion (Gaussian noise in the pixel domain):
    # on a shaded 64² coffee crop each draw's std scattered by 12 % per plane (8 draws, measured).
    # With noise_kind="phase" (default) each plane of the window is matched to the window's
    # expected ring powers (car_window_power: the density through the window's Fejér kernels),
    # whose sum is the variance the estimator calibrated: every draw has the crop's std. (One
    # scalar per plane instead moved every ring with the lowest one's luck: CAR medians on
    # benchmarks/real_textures.py native / JPEG 0.63 / 0.59 -> 0.72 / 0.69 dB; per ring 0.65 / 0.60.)
    from torchbtf.textures import real_texture

    x = real_texture("coffee", "native", 64, dtype=F64)
    p = CAREstimator(stabilize=True)(x)
    assert not bool(car_synthesis_method(p.coef, p.support).any())
    P = car_window_power(p, (64, 64))
    assert P.shape == (1, 3, 17)
    var = car_window_variance(p, (64, 64))
    torch.testing.assert_close(P.sum(-1) / 64 ** 4, var, rtol=2e-3, atol=0)
    torch.testing.assert_close(var, x.var((-2, -1), correction=0), rtol=1e-9, atol=0)
    ratio = _std_ratios(p, x, 4)
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=2e-3, rtol=0)
    assert float(ratio.std(0).max()) < 1e-9  # the same in every draw
    assert float(_std_ratios(p, x, 8, "gaussian").std(0).min()) > 0.05
    # At another size: that window's expected variance, not the crop's.
    big = car_synthesize(p, (96, 80), generator=_gen(9))
    torch.testing.assert_close(big.var((-2, -1), correction=0), car_window_variance(p, (96, 80)).to(big.dtype),
                               rtol=2e-3, atol=0)
