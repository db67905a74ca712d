"""SAR model: an independent sparse generator, parameter recovery, synthesis statistics, errors."""
import dataclasses
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchbtf import (
    SAREstimator,
    SARParams,
    SARSynthesizer,
    Support,
    UnstableModelError,
    sar_standard_errors,
)
from torchbtf.models import ConvergenceWarning, params_from_state
from torchbtf.models.region import check_grid
from torchbtf.models.sar import sar_fit, sar_information, sar_loglik, sar_region


def noncausal_support():
    # Non-causal (offsets on both sides) and identifiable: no offset together with its mirror image.
    return Support({(i, j): [(0, 1), (1, 0), (0, -1)] if i == j else [(0, 1), (1, 0)]
                    for i in range(3) for j in range(3)}, 3)


def true_params(support, dtype=torch.float64):
    c = torch.zeros(1, support.num_terms, dtype=torch.float64)
    for k, (i, j, s) in enumerate(support.terms):
        c[0, k] = {(0, 1): 0.25, (0, -1): 0.1, (1, 0): 0.2}[s] if i == j else (0.03 if s[0] == 0 else -0.02)
    return SARParams(coef=c, sigma2=torch.tensor([[1.0, 2.0, 0.5]]), mean=torch.tensor([[0.5, 0.2, 0.1]]),
                     support=support).to(dtype)


def sparse_psi(params, H, W):
    """Ψ of eq. (4)-(7) as a scipy sparse matrix: (ΨY)_i(r) = Y_i(r) − Σ a_{s,i,j} Y_j(r ⊕ s)."""
    C = params.support.planes
    idx = np.arange(C * H * W).reshape(C, H, W)
    rows, cols, vals = [np.arange(C * H * W)], [np.arange(C * H * W)], [np.ones(C * H * W)]
    coef = params.coef[0].double().numpy()
    for k, (i, j, s) in enumerate(params.support.terms):
        rows.append(idx[i].ravel())
        cols.append(np.roll(idx[j], shift=(-s[0], -s[1]), axis=(0, 1)).ravel())  # index of Y_j(r + s)
        vals.append(np.full(H * W, -coef[k]))
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(C * H * W,) * 2)


def test_fft_synthesis_equals_sparse_solve_with_the_same_noise():
    p = true_params(noncausal_support())
    H, W = 12, 10
    noise = torch.randn(1, 3, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    y_fft = SARSynthesizer(zero_mean=False)(p, (H, W), noise=noise)
    rhs = (noise[0] * p.sigma2[0].sqrt()[:, None, None]).numpy().ravel()
    y_sp = spla.spsolve(sparse_psi(p, H, W), rhs).reshape(3, H, W) + p.mean[0].numpy()[:, None, None]
    assert np.abs(y_fft[0].numpy() - y_sp).max() < 1e-10


def test_independent_generator_statistics_match_the_spectral_density():
    # Monte Carlo with the sparse generator (independent of the FFT path) against the
    # autocovariance implied by S_t = Λ^-1 Σ Λ^-H (MODEL.md).
    p = true_params(noncausal_support())
    H = W = 8
    lu = spla.splu(sparse_psi(p, H, W))
    rng = np.random.default_rng(0)
    n = 4000
    e = rng.standard_normal((3 * H * W, n)) * np.repeat(p.sigma2[0].sqrt().numpy(), H * W)[:, None]
    ys = lu.solve(e).reshape(3, H, W, n)
    S = p.spectral_density((H, W))  # (1, 3, 3, H, W//2+1)
    acov = torch.fft.irfft2(S[0], s=(H, W)).numpy()  # acov[i, j, u] = E[Y_i(r) Y_j(r - u)]... check both lags
    for i, j, u in [(0, 0, (0, 0)), (1, 1, (0, 0)), (0, 0, (0, 1)), (0, 1, (0, 0)), (1, 2, (1, 0)), (2, 0, (0, 1))]:
        emp = np.mean(ys[i] * np.roll(ys[j], shift=(-u[0], -u[1]), axis=(0, 1)))  # E[Y_i(r) Y_j(r+u)]
        theo = acov[i, j, (-u[0]) % H, (-u[1]) % W]
        se = np.std(ys[i] * np.roll(ys[j], shift=(-u[0], -u[1]), axis=(0, 1))) / np.sqrt(n * H * W / 4)
        assert abs(emp - theo) < 5 * se + 1e-3, (i, j, u, emp, theo, se)


def test_ml_recovers_known_coefficients_within_3_standard_errors():
    # Standard errors: the inverse observed information (autograd Hessian of the exact torus
    # log-likelihood at the estimate), sar_standard_errors.
    sup = noncausal_support()
    p = true_params(sup)
    x = SARSynthesizer()(p, (256, 256), generator=torch.Generator().manual_seed(2))
    ml = SAREstimator(sup, method="ml", periodize=False)(x)  # a torus field: no border to remove
    assert ml.info["converged"]
    se = sar_standard_errors(x, ml)
    z = ((ml.coef - p.coef) / se).abs()
    assert float(z.max()) < 3.5 and float(z.mean()) < 1.5  # 21 coefficients: max of |N(0,1)| rarely > 3.5
    assert float(se.max()) < 0.02
    assert torch.allclose(ml.sigma2, p.sigma2, rtol=0.03)
    # The LS bias for a non-causal model: shown (many standard errors) and bounded.
    ls = SAREstimator(sup, method="ls")(x)
    bias = (ls.coef - p.coef).abs()
    assert float((bias / se).max()) > 10
    assert float(bias.max()) < 0.3
    # ML's log-likelihood is the maximum: above LS's and the truth's, and equal to sar_loglik's value.
    assert float(sar_loglik(x, ml)) == pytest.approx(float(ml.loglik), rel=1e-10)
    assert float(ml.loglik) > float(sar_loglik(x, ls)) + 100
    assert float(ml.loglik) > float(sar_loglik(x, p))


def test_ls_is_exact_ml_for_a_half_support():
    # On a one-sided support with triangular colour coupling (instantaneous="lower", the default)
    # Σ_t log|det Λ_t| = 0, so LS maximises the likelihood (and is consistent).
    sup = Support.nearest(3, planes=3)
    assert (1, 0) in sup.offsets and (0, 0) in sup.offsets[(1, 0)] and (0, 0) not in sup.offsets[(0, 1)]
    c = torch.zeros(1, sup.num_terms, dtype=torch.float64)
    for k, (i, j, s) in enumerate(sup.terms):
        c[0, k] = {(0, 1): 0.3, (1, 0): 0.25, (1, -1): -0.1}[s] if i == j else (0.5 if s == (0, 0) else 0.02)
    p = SARParams(c, torch.ones(1, 3, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), sup)
    x = SARSynthesizer()(p, (128, 128), generator=torch.Generator().manual_seed(5))
    ls = SAREstimator(sup)(x)
    ml = SAREstimator(sup, method="ml")(x)
    assert float((ls.coef - ml.coef).abs().max()) < 1e-6
    se = sar_standard_errors(x, ml)
    assert float(((ls.coef - c) / se).abs().max()) < 4


def test_synthesis_is_real_with_the_right_mean_variance_and_determinism():
    p = true_params(noncausal_support())
    syn = SARSynthesizer()
    y = syn(p, (512, 512), generator=torch.Generator().manual_seed(0))
    assert y.dtype == torch.float64 and not torch.is_complex(y) and torch.isfinite(y).all()
    S = p.spectral_density((512, 512))
    var = torch.fft.irfft2(S[0].diagonal(dim1=0, dim2=1).movedim(-1, 0), s=(512, 512))[:, 0, 0]
    emp_var = y[0].var(dim=(-2, -1))
    assert torch.allclose(emp_var, var, rtol=0.05)
    assert torch.allclose(y[0].mean(dim=(-2, -1)), p.mean[0], atol=1e-12)  # zero_mean: exact
    exact = SARSynthesizer(zero_mean=False)(p, (512, 512), generator=torch.Generator().manual_seed(0))
    assert 0 < float((exact.mean((-2, -1)) - p.mean).abs().max()) < 0.05
    y2 = syn(p, (512, 512), generator=torch.Generator().manual_seed(0))
    assert torch.equal(y, y2)
    y3 = syn(p, (512, 512), generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(y, y3)


def test_enlargement_fit_small_synthesize_large_and_float32():
    p = true_params(noncausal_support())
    x = SARSynthesizer()(p, (64, 64), generator=torch.Generator().manual_seed(0)).float()
    est = SAREstimator(noncausal_support(), method="ml")  # ML: LS is biased for this non-causal model
    q = est(x)
    assert q.coef.dtype == torch.float32
    big = SARSynthesizer()(q, (2048, 1536), generator=torch.Generator().manual_seed(0))
    assert big.shape == (1, 3, 2048, 1536) and big.dtype == torch.float32
    assert torch.isfinite(big).all()
    # The enlarged field has the small field's colour statistics (mean within 0.1, std within 15 %).
    assert torch.allclose(big.mean((-2, -1)), x.mean((-2, -1)), atol=0.1)
    assert torch.allclose(big.std(dim=(-2, -1)), x.std(dim=(-2, -1)), rtol=0.15)


def test_batched_fit_equals_individual_fits():
    p = true_params(noncausal_support())
    x = torch.cat([SARSynthesizer()(p, (64, 64), generator=torch.Generator().manual_seed(s)) for s in range(3)])
    est = SAREstimator(noncausal_support())
    both = est(x)
    for b in range(3):
        one = est(x[b:b + 1])
        assert torch.allclose(both.coef[b], one.coef[0], atol=1e-12)
    assert both.select(1).coef.shape == (1, noncausal_support().num_terms)


def test_direct_and_fft_correlations_agree():
    x = torch.rand(2, 3, 40, 36, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    sup = Support.hierarchical(3, planes=3)
    a = SAREstimator(sup, correlation="direct")(x)
    b = SAREstimator(sup, correlation="fft")(x)
    assert torch.allclose(a.coef, b.coef, atol=1e-10) and torch.allclose(a.sigma2, b.sigma2, atol=1e-12)
    # And LS equals a plain regression on explicit shifted copies.
    sup1 = Support.nearest(2, planes=3)
    p = SAREstimator(sup1, periodize=False, calibrate=False)(x[:1])  # plain torus LS
    y = x[0] - x[0].mean((-2, -1), keepdim=True)
    for i in range(3):
        X = torch.stack([torch.roll(y[j], (-s[0], -s[1]), (0, 1)).flatten() for j, s in sup1.terms_of(i)], 1)
        sol = torch.linalg.lstsq(X, y[i].flatten()).solution
        k0 = sum(len(sup1.terms_of(k)) for k in range(i))
        assert torch.allclose(p.coef[0, k0:k0 + len(sol)], sol, atol=1e-10)


def test_pca2d_variant_reproduces_colour_covariance():
    p = true_params(noncausal_support())
    x = SARSynthesizer()(p, (128, 128), generator=torch.Generator().manual_seed(0))
    q = SAREstimator(Support.nearest(4, planes=3), spectral="pca2d")(x)  # half support: LS = ML
    assert q.spectral == "pca2d" and q.basis.shape == (1, 3, 3)
    assert all(i == j for i, j in q.support.offsets)
    y = SARSynthesizer()(q, (512, 512), generator=torch.Generator().manual_seed(1))
    cx = torch.cov(x[0].flatten(1))
    cy = torch.cov(y[0].flatten(1))
    assert float((cx - cy).abs().max() / cx.abs().max()) < 0.15


def test_stability_check_raises_and_stabilize_shrinks():
    sup = Support.nearest(2, planes=1)  # (0, 1), (1, 0)
    bad = SARParams(torch.tensor([[0.5, 0.5]]), torch.ones(1, 1), torch.zeros(1, 1), sup)
    st = bad.stability((32, 32))
    assert float(st["min_abs_det"]) < 1e-12  # Λ at ω = 0 is 1 − 0.5 − 0.5 = 0
    with pytest.raises(UnstableModelError, match=r"min_t \|det Λ_t\| = .* < tolerance"):
        SARSynthesizer()(bad, (32, 32))
    # A near-unit-root field (cumulative sums) fits an unstable LS model; stabilize shrinks it.
    g = torch.Generator().manual_seed(0)
    e = torch.randn(1, 1, 64, 64, generator=g, dtype=torch.float64)
    walk = e.cumsum(-1).cumsum(-2)
    est = SAREstimator(sup, tol=1e-2)
    try:
        est(walk)
        raised = False
    except UnstableModelError:
        raised = True
    assert raised
    q = SAREstimator(sup, tol=1e-2, stabilize=True)(walk)
    assert float(q.shrink) < 1.0
    assert float(q.stability()["min_abs_det"]) >= 1e-2
    SARSynthesizer(tol=1e-2)(q, (64, 64), generator=g)  # valid now


def test_filter_cache_is_used():
    p = true_params(noncausal_support()).to(torch.float32)
    syn = SARSynthesizer(cache_size=2)
    f1 = syn.filter(p, (64, 64))
    assert syn.filter(p, (64, 64)) is f1
    syn.filter(p, (32, 32))
    syn.filter(p, (16, 16))
    assert len(syn._cache) == 2 and syn.filter(p, (64, 64)) is not f1


def test_filter_cache_sees_in_place_edits_and_equal_params():
    p = true_params(noncausal_support())
    syn = SARSynthesizer()
    f1 = syn.filter(p, (16, 16))
    # Equal values in another object: the same cached filter (keyed by content).
    q = dataclasses.replace(p, coef=p.coef.clone())
    assert syn.filter(q, (16, 16)) is f1
    # An in-place edit of the tensors is a different model: a new filter.
    p.coef.mul_(0.5)
    f2 = syn.filter(p, (16, 16))
    assert f2 is not f1 and not torch.allclose(f2, f1)
    torch.testing.assert_close(f2, SARSynthesizer().filter(p, (16, 16)))


@pytest.mark.parametrize("kind", ["gaussian", "phase"])
@pytest.mark.parametrize("size", [(8, 8), (6, 7), (5, 4)])
def test_cpu_inverse_real_fft_takes_the_hermitian_part_of_columns_0_and_half(size, kind):
    """sar_synthesize relies on it on the CPU (it only rescales those columns of the noise)."""
    from torchbtf.models.spectral import _half_spectrum_noise, white_spectrum

    H, W = size
    g = torch.Generator().manual_seed(0)
    a = _half_spectrum_noise((3, 2, H, W), torch.float64, "cpu", g, 1.0, explicit=False, phase=kind == "phase")
    g.manual_seed(0)
    b = white_spectrum((3, 2, H, W), torch.float64, generator=g, std=1.0, kind=kind)
    torch.testing.assert_close(torch.fft.irfft2(a, s=size), torch.fft.irfft2(b, s=size), atol=1e-12, rtol=0)


def test_synthesis_is_reproducible_and_matches_the_explicit_noise_path():
    p = true_params(noncausal_support()).to(torch.float32)
    syn = SARSynthesizer()
    a = syn(p, (32, 24), generator=torch.Generator().manual_seed(5))
    b = syn(p, (32, 24), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    # Given noise: the field is IDFT(F · DFT(noise)) + mean, the DC noise term dropped.
    noise = torch.randn(1, 3, 32, 24, generator=torch.Generator().manual_seed(6))
    y = syn(p, (32, 24), noise=noise)
    spec = torch.fft.rfft2(noise.double())
    spec[..., 0, 0] = 0
    filt = syn.filter(p.to(torch.float64), (32, 24))
    ref = torch.fft.irfft2(torch.einsum("bijhw,bjhw->bihw", filt, spec), s=(32, 24)) + p.mean.double()[..., None, None]
    torch.testing.assert_close(y.double(), ref, atol=1e-4, rtol=0)


def _factor_matrix(fac, C):
    """``L = U D`` of a :class:`DrawFactor` as ``(B, C, C, H, Wr)``, the folded sqrt 2 kept."""
    D = torch.view_as_complex(fac.scale.contiguous()).real.to(torch.complex128)
    B, _, H, Wr = D.shape
    U = torch.zeros(B, C, C, H, Wr, dtype=torch.complex128)
    U[:, range(C), range(C)] = 1
    for j, u in zip(range(C - 2, -1, -1), fac.lower):
        U[:, j + 1:, j] = u.to(torch.complex128)
    return U * D[:, None]


@pytest.mark.parametrize("kind", ["gaussian", "phase"])
@pytest.mark.parametrize("W", [24, 23])
def test_draw_factor_has_the_filters_density_and_the_draw_is_that_factor(W, kind):
    from torchbtf.models.sar import draw_factor
    from torchbtf.models.spectral import _half_spectrum_noise

    H = 32
    phase = kind == "phase"
    p = true_params(noncausal_support())
    syn = SARSynthesizer(draw="cholesky", noise_kind=kind, match_power=False)
    F = syn.filter(p, (H, W))
    fac = draw_factor(F, W)
    fused = syn._entry(p, (H, W))[1]  # built inside the filter's block loop: the same factor
    torch.testing.assert_close(fused.scale, fac.scale, atol=1e-12, rtol=1e-12)
    for a, b in zip(fused.lower, fac.lower):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
    assert fac is not None and fac.folded and fac.dc
    L = _factor_matrix(fac, 3)
    L[..., :: (W // 2 if W % 2 == 0 else W)] /= math.sqrt(2)  # the CPU draw's folded sqrt 2
    S = torch.einsum("bikhw,bjkhw->bijhw", F, F.conj())
    torch.testing.assert_close(torch.einsum("bikhw,bjkhw->bijhw", L, L.conj()), S, atol=1e-12 * float(S.abs().max()),
                               rtol=0)
    # The synthesizer's draw is irfft2(L · noise): the same half-spectrum noise as the filter path.
    y = syn(p, (H, W), generator=torch.Generator().manual_seed(3))
    e = _half_spectrum_noise((1, 3, H, W), torch.float64, "cpu", torch.Generator().manual_seed(3),
                             1 / math.sqrt(2 * H * W), explicit=False, phase=phase)
    z = torch.einsum("bijhw,bjhw->bihw", L, e)
    z[..., 0, 0] = p.mean
    torch.testing.assert_close(y, torch.fft.irfft2(z, s=(H, W), norm="forward"), atol=1e-12, rtol=0)
    # float32 params: float32 noise, the same factor to float32 rounding.
    y32 = SARSynthesizer(draw="cholesky", noise_kind=kind, match_power=False)(p.to(torch.float32), (H, W),
                                                           generator=torch.Generator().manual_seed(3))
    e = _half_spectrum_noise((1, 3, H, W), torch.float32, "cpu", torch.Generator().manual_seed(3),
                             1 / math.sqrt(2 * H * W), explicit=False, phase=phase)
    z = torch.einsum("bijhw,bjhw->bihw", L, e.to(torch.complex128))
    z[..., 0, 0] = p.mean
    ref = torch.fft.irfft2(z, s=(H, W), norm="forward")
    torch.testing.assert_close(y32.double(), ref, atol=1e-5 * float(ref.std()), rtol=0)


def test_draw_factor_falls_back_to_the_filter_where_the_density_is_singular():
    from torchbtf.models.sar import draw_factor

    F = torch.randn(2, 3, 3, 8, 5, dtype=torch.complex128, generator=torch.Generator().manual_seed(0))
    assert draw_factor(F, 8) is not None and draw_factor(F, 9) is not None
    G = F.clone()
    G[:, 2] = G[:, 1]  # two planes the same field: F F^H singular everywhere
    assert draw_factor(G, 8) is None
    G = F.clone()
    G[..., 0, 0] = 0  # singular at DC only: usable for zero-mean draws
    fac = draw_factor(G, 8)
    assert fac is not None and not fac.dc
    assert draw_factor(F[:, :1, :1], 8) is None  # one plane: the filter is already a scale
    with pytest.raises(ValueError, match="columns"):
        draw_factor(F, 12)
    with pytest.raises(ValueError, match="draw must be"):
        SARSynthesizer(draw="lu")


def test_params_protocol():
    p = SAREstimator(Support.nearest(3, planes=3))(torch.rand(2, 3, 32, 32, dtype=torch.float64))
    d = p.to_dict(1)
    assert (1, 0, (0, 0)) in d["coef"] and (2, 2, (1, -1)) in d["coef"] and len(d["coef"]) == 30
    assert d["coef"][(0, 0, (0, 1))] == pytest.approx(float(p.coef[1, 0]))
    tensors, meta = p.to_state()
    q = params_from_state(tensors, meta)
    assert torch.equal(q.coef, p.coef) and q.support == p.support and q.method == "ls"
    assert p.to(torch.float32).coef.dtype == torch.float32
    with pytest.raises(ValueError, match="coef must be"):
        SARParams(torch.zeros(1, 3), torch.ones(1, 3), torch.zeros(1, 3), Support.nearest(3, planes=3))


@pytest.mark.parametrize("bad,exc,msg", [
    (torch.full((1, 3, 16, 16), float("nan")), ValueError, "NaN/Inf"),
    (torch.ones(1, 3, 16, 16), ValueError, "constant"),
    (torch.rand(1, 3, 3, 3), ValueError, "smaller than"),
    (torch.rand(16, 16), ValueError, r"\(B, C, H, W\)"),
    (torch.ones(1, 3, 16, 16, dtype=torch.int64), TypeError, "floating"),
    (torch.rand(1, 2, 16, 16), ValueError, "3 planes"),
])
def test_bad_input_errors(bad, exc, msg):
    with pytest.raises(exc, match=msg):
        SAREstimator(Support.nearest(3, planes=3))(bad)


def test_bad_options():
    with pytest.raises(ValueError, match="method"):
        SAREstimator(method="bayes")
    with pytest.raises(ValueError, match="spectral"):
        SAREstimator(spectral="4d")
    with pytest.raises(TypeError, match="SARParams"):
        SARSynthesizer()("not params", (8, 8))
    p = true_params(noncausal_support())
    with pytest.raises(ValueError, match="size"):
        SARSynthesizer()(p, (0, 8))


def test_white_spectrum_has_the_distribution_of_the_fft_of_white_noise():
    from torchbtf.models.spectral import white_spectrum

    H, W, n = 6, 8, 20000
    e = white_spectrum((n, 1, H, W), torch.float64, generator=torch.Generator().manual_seed(0))
    x = torch.fft.irfft2(e, s=(H, W))  # real white noise iff e is a valid rfft2 of it
    assert torch.allclose(torch.fft.rfft2(x), e, atol=1e-10)  # Hermitian where it must be
    cov = torch.cov(x.reshape(n, H * W).T)
    assert float((cov - torch.eye(H * W, dtype=torch.float64)).abs().max()) < 0.05  # 5 σ of 0.007
    e_odd = white_spectrum((n, 1, 5, 7), torch.float64, generator=torch.Generator().manual_seed(1))
    x_odd = torch.fft.irfft2(e_odd, s=(5, 7))
    assert float((torch.cov(x_odd.reshape(n, 35).T) - torch.eye(35, dtype=torch.float64)).abs().max()) < 0.05


def test_random_phase_white_spectrum_is_white_and_has_the_root_mean_modulus():
    from torchbtf.models.spectral import white_spectrum

    for H, W in ((6, 8), (5, 7)):
        n = 20000
        g = torch.Generator().manual_seed(0)
        e = white_spectrum((n, 1, H, W), torch.float64, generator=g, kind="phase")
        # Every entry at the root mean power sqrt(N) of rfft2(randn): a flat periodogram in each draw.
        torch.testing.assert_close(e.abs(), torch.full(e.shape, math.sqrt(H * W), dtype=torch.float64))
        x = torch.fft.irfft2(e, s=(H, W))
        assert torch.allclose(torch.fft.rfft2(x), e, atol=1e-10)  # a valid (Hermitian) real spectrum
        assert float(((x ** 2).mean((-2, -1)) - 1).abs().max()) < 1e-12  # unit variance in every draw
        cov = torch.cov(x.reshape(n, H * W).T)
        assert float((cov - torch.eye(H * W, dtype=torch.float64)).abs().max()) < 0.05  # white (5 σ)
        # Uniform phases: the interior entries' mean phase factor vanishes (5 σ of 1 / sqrt(2n)).
        inner = e[..., 1:(W - 1) // 2 + 1] / math.sqrt(H * W)
        assert float(inner.mean(0).abs().max()) < 5 / math.sqrt(2 * n)
        assert float((inner ** 2).mean(0).abs().max()) < 5 / math.sqrt(2 * n)  # circular: E e^{2iθ} = 0
        again = white_spectrum((n, 1, H, W), torch.float64, generator=torch.Generator().manual_seed(0), kind="phase")
        assert torch.equal(e, again)  # same seed, same noise
    with pytest.raises(ValueError, match="noise_kind must be one of"):
        white_spectrum((1, 1, 4, 4), torch.float64, kind="uniform")
    with pytest.raises(ValueError, match="noise_kind must be one of.*'pink'"):
        SARSynthesizer(noise_kind="pink")


@pytest.mark.parametrize("support", [
    Support.nearest(3, planes=3, kind="causal"),
    Support.nearest(6, planes=3, kind="full"),
    Support({(0, 0): [(1, 1), (2, 2)], (1, 1): [(0, 1)], (1, 0): [(0, 0), (2, 2)]}, 2),
])
def test_direct_correlations_at_the_frame_corner(support):
    """Regression: lags (R, u2 > 0) read past the padded frame on the direct path (crash)."""
    C = support.planes
    x = torch.rand(1, C, 20, 18, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    a = SAREstimator(support, correlation="direct", stabilize=True)(x)
    b = SAREstimator(support, correlation="fft", stabilize=True)(x)
    assert torch.allclose(a.coef, b.coef, atol=1e-10) and torch.allclose(a.sigma2, b.sigma2, atol=1e-12)


def test_loglik_describes_the_returned_model_after_a_shrink():
    sup = noncausal_support()
    x = SARSynthesizer()(true_params(sup), (64, 64), generator=torch.Generator().manual_seed(0))
    p = SAREstimator(sup, method="ml", stabilize=True, max_variance_ratio=0.3, periodize=False)(x)  # forces a shrink
    assert float(p.shrink) < 1 and p.info["shrunk_after_ml"]
    assert float(p.loglik) == pytest.approx(float(sar_loglik(x, p)), rel=1e-9)


# ---------------------------------------------------------------------------- exact ML (Newton, stationary region)
def _isotropic(lam, n, seeds):
    """Isotropic 4-neighbour SAR fields (a = λ/4 at (0, ±1), (±1, 0)) by a sparse CG solve.

    Ψ is symmetric positive definite for this model, so conjugate gradients solve Ψ y = e to
    rounding in a few hundred sparse products: independent of the library's FFT synthesis.
    """
    sup = Support.hierarchical(1, planes=1)
    coef = torch.full((1, 4), lam / 4, dtype=torch.float64)
    psi = sparse_psi(SARParams(coef, torch.ones(1, 1), torch.zeros(1, 1), sup), n, n)
    out = []
    for seed in seeds:
        e = np.random.default_rng(seed).standard_normal(n * n)
        y, info = spla.cg(psi, e, rtol=1e-13, atol=0, maxiter=5000)
        assert info == 0 and np.abs(psi @ y - e).max() < 1e-9
        out.append(torch.from_numpy(y.reshape(1, 1, n, n)))
    return sup, coef, out


# Fields generated on the torus: the exact likelihood is compared, so no periodic-component
# preprocessing and no variance calibration (both change the fitted numbers).
TORUS = {"periodize": False, "calibrate": False}


@pytest.mark.parametrize("lam", [0.5, 0.8, 0.95])
@pytest.mark.parametrize("n", [128, 256])
def test_ml_isotropic_sar_against_a_sparse_solve(lam, n):
    sup, coef, fields = _isotropic(lam, n, seeds=[10 * n + 1, 10 * n + 2])
    truth = SARParams(coef, torch.ones(1, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64), sup)
    # The likelihood of a 4-neighbour SAR depends on a_s and a_{-s} only through |Λ|²: the
    # symmetric sums (horizontal, vertical) are what it determines; their SEs are contrasts
    # of the inverse observed information.
    pairs = [[k for k, (_, _, s) in enumerate(sup.terms) if s[1] == 0],
             [k for k, (_, _, s) in enumerate(sup.terms) if s[0] == 0]]
    for x in fields:
        ls = SAREstimator(sup, stabilize=True, **TORUS)(x)
        ml = SAREstimator(sup, method="ml", **TORUS)(x)
        info = ml.info
        assert info["converged"] and info["iterations"] <= 20 and info["grad_norm"] < 1e-6
        assert info["margin"][0] > 0 and info["check_grid"] == [2 * n, 2 * n]
        cov = torch.linalg.inv(sar_information(x, ml)[0])
        for ks in pairs:
            c = torch.zeros(4, dtype=torch.float64)
            c[ks] = 1.0
            est, se = float(c @ ml.coef[0]), float((c @ cov @ c).sqrt())
            assert abs(est - lam / 2) < 3 * se, (lam, n, est, se)
        assert float(sar_loglik(x, ml)) >= float(sar_loglik(x, truth))
        assert float(sar_loglik(x, ml)) >= float(sar_loglik(x, ls))
        # Inside the stationary region: a valid field on any lattice.
        assert bool(sar_region(sup, (4 * n, 4 * n)).contains(ml.coef))


def test_ml_starts_inside_when_the_ls_fit_lies_beyond_a_zero():
    # The case: λ = 0.8 on 128², LS's coefficient sum is above 1 (outside the region).
    sup, _, (x,) = _isotropic(0.8, 128, seeds=[3])
    z = x - x.mean()
    ls = sar_fit(z, sup)["coef"]
    assert float(ls.sum()) > 1.0
    region = sar_region(sup, check_grid((128, 128)))
    assert not bool(region.contains(ls))
    with pytest.raises(UnstableModelError, match="outside the stationary region"):
        SAREstimator(sup, **TORUS)(x)
    ml = SAREstimator(sup, method="ml", **TORUS)(x)
    assert ml.info["start_shrink"][0] < 1 and ml.info["converged"]
    assert abs(float(ml.coef.sum()) - 0.8) < 0.03 and bool(region.contains(ml.coef))


def _two_sided_support():
    # Two-sided spatial offsets and one-way colour coupling: plane i uses planes j < i (also
    # at (0, 0)), never j > i.
    offs = {}
    for i in range(3):
        offs[(i, i)] = [(0, 1), (1, 0), (0, -1), (1, -1)]
        for j in range(i):
            offs[(i, j)] = [(0, 0), (0, 1), (1, 0), (0, -1)]
    return Support(offs, 3)


def _two_sided_truth(sup):
    c = torch.zeros(1, sup.num_terms, dtype=torch.float64)
    for k, (i, j, s) in enumerate(sup.terms):
        if i == j:
            c[0, k] = {(0, 1): 0.3, (1, 0): 0.25, (0, -1): 0.1, (1, -1): -0.05}[s]
        else:
            c[0, k] = {(0, 0): 0.5, (0, 1): 0.04, (1, 0): -0.03, (0, -1): 0.02}[s]
    return SARParams(c, torch.tensor([[1.0, 2.0, 0.5]], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), sup)


def test_ml_3d_two_sided_one_way_colour_coupling_against_a_sparse_solve():
    sup = _two_sided_support()
    p = _two_sided_truth(sup)
    n = 128
    lu = spla.splu(sparse_psi(p, n, n))
    zs = []
    for seed in range(3):
        e = np.random.default_rng(100 + seed).standard_normal(3 * n * n) * np.repeat(p.sigma2[0].sqrt().numpy(), n * n)
        x = torch.from_numpy(lu.solve(e).reshape(1, 3, n, n))
        ml = SAREstimator(sup, method="ml", **TORUS)(x)
        assert ml.info["converged"] and ml.info["iterations"] <= 20 and ml.info["local_max"] == [True]
        z = ((ml.coef - p.coef) / sar_standard_errors(x, ml)).abs()
        assert float(z.max()) <= 4.0, z
        zs.append(z)
        assert float(ml.loglik) >= float(sar_loglik(x, p))
    assert float(torch.cat(zs).mean()) <= 1.2


def test_ml_warns_when_it_stops_without_converging():
    sup, _, (x,) = _isotropic(0.8, 64, seeds=[4])
    with pytest.warns(ConvergenceWarning, match="without converging"):
        ml = SAREstimator(sup, method="ml", max_iter=1, **TORUS)(x)
    assert not ml.info["converged"] and ml.info["iterations"] == 1


def test_standard_errors_are_infinite_where_the_information_is_singular():
    # A mirror-symmetric fit of a 4-neighbour SAR: a_s − a_{-s} has (near) zero curvature and
    # may have negative curvature; sar_standard_errors never returns 0 for it.
    sup, _, (x,) = _isotropic(0.5, 64, seeds=[5])
    ml = SAREstimator(sup, method="ml", **TORUS)(x)
    se = sar_standard_errors(x, ml)
    lam = torch.linalg.eigvalsh(sar_information(x, ml)[0])
    assert bool((se > 0).all())
    if float(lam.min()) <= 0:
        assert bool(torch.isinf(se).all()) and ml.info["local_max"] == [False]


def test_ml_subgrid_hessian_is_checked_and_the_full_grid_near_the_boundary():
    # The Newton iteration sums the log-det Hessian on a frequency subgrid only where it agrees
    # with the next coarser one; the result is then the full grid's to far below that check.
    from torchbtf.models.sar import (
        _loglik_derivatives,
        _normal_equations,
        _plane_slices,
    )
    sup = Support.hierarchical(1, planes=3, kind="full")
    x = torch.randn(1, 3, 128, 128, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    eqs, sl = _normal_equations(x, sup), _plane_slices(sup)
    benign = torch.zeros(1, sup.num_terms, dtype=torch.float64)
    benign[0, [k for k, (i, j, s) in enumerate(sup.terms) if i == j]] = 0.1
    for coef, coarse in ((benign, True), (benign * 2.49, False)):  # Σ a → 0.996: det Λ(0) = 0.004
        exact = _loglik_derivatives(coef, sup, (128, 128), eqs, sl)[3]
        *_, hess, f = _loglik_derivatives(coef, sup, (128, 128), eqs, sl, hessian=4)
        assert (f > 1) == coarse
        assert float((hess - exact).abs().max() / exact.abs().max()) < 1e-9


@pytest.mark.parametrize("support", [Support.nearest(3, planes=3), Support.nearest(2, planes=2).diagonal(),
                                     Support.nearest(4, planes=3, kind="half")])
def test_fast_filter_algebra_equals_the_plain_formulas(support):
    """The speed paths (adjugate polynomials with Uᵀ and Σ^{1/2} folded in, the band-limit factor
    as two real C×C products, the periodic spectrum without an inverse FFT) against dense algebra."""
    from torchbtf.metrics import _periodic_component
    from torchbtf.models.sar import (
        _apply_radial,
        _radial_freq,
        _radial_matrix,
        _rotated_inverse,
        radial_gain,
        sar_transfer,
    )
    from torchbtf.models.spectral import kl_basis, periodic_spectrum

    g = torch.Generator().manual_seed(0)
    B, C = 2, support.planes
    coef = 0.15 * torch.randn(B, len(support.terms), generator=g, dtype=torch.float64)
    U = kl_basis(torch.rand(B, C, 8, 8, generator=g))[1]
    scale = torch.rand(B, C, generator=g, dtype=torch.float64) + 0.5
    size = (12, 10)
    for d in (1, 2):
        # Λ_ij(d ω) = δ_ij − Σ_s a_{s,i,j} exp(+i d ω·s), term by term
        w1 = 2 * math.pi * d * torch.arange(size[0], dtype=torch.float64)[:, None] / size[0]
        w2 = 2 * math.pi * d * torch.arange(size[1] // 2 + 1, dtype=torch.float64)[None, :] / size[1]
        lam = torch.eye(C, dtype=torch.complex128)[None, :, :, None, None].repeat(B, 1, 1, *w1.shape[:1], w2.shape[1])
        for k, (i, j, (s1, s2)) in enumerate(support.terms):
            lam[:, i, j] -= coef[:, k, None, None] * torch.exp(1j * (w1 * s1 + w2 * s2))
        if d == 1:
            assert torch.allclose(lam, sar_transfer(coef, support, size), atol=1e-12)
        ref = torch.linalg.inv(lam.permute(0, 3, 4, 1, 2)).permute(0, 3, 4, 1, 2) * scale[:, None, :, None, None]
        ref = torch.einsum("bki,bkjhw->bijhw", U.to(ref.dtype), ref)
        got, det = _rotated_inverse(coef, support, size, basis=U, scale=scale, dilation=d)
        assert torch.allclose(got, ref, rtol=1e-10, atol=1e-12)
        assert torch.allclose(det, torch.linalg.det(lam.permute(0, 3, 4, 1, 2)), rtol=1e-10, atol=1e-12)
    F = torch.randn(B, C, C, *size, dtype=torch.complex128, generator=g)
    radial = torch.randn(B, C, 17, generator=g, dtype=torch.float64)
    f = _radial_freq((size[0], 2 * (size[1] - 1)), None)
    amp = radial_gain(radial, f).sqrt()
    M = torch.einsum("bik,bkhw,bjk->bijhw", U, amp, U)
    assert torch.allclose(_apply_radial(F, _radial_matrix(radial, U, f)),
                          torch.einsum("bikhw,bkjhw->bijhw", M.to(F.dtype), F), rtol=1e-12, atol=1e-12)
    x = torch.rand(B, C, 9, 14, generator=g, dtype=torch.float64)
    assert torch.allclose(periodic_spectrum(x), torch.fft.rfft2(_periodic_component(x)), rtol=1e-10, atol=1e-10)


def test_radial_interpolation_matrix_is_np_interp_of_each_node():
    from torchbtf.models.sar import RADIAL_NODES, _radial_freq, _radial_interp

    f = _radial_freq((20, 13), "cpu")
    A = _radial_interp(f)
    for k in range(len(RADIAL_NODES)):
        e = np.zeros(len(RADIAL_NODES))
        e[k] = 1
        ref = np.interp(f.flatten().numpy(), np.array(RADIAL_NODES), e)  # constant beyond the end nodes
        assert np.allclose(A[k].numpy(), ref, atol=1e-15)


def test_adjugate_memo_is_by_value_and_implied_gain_leaves_the_power_alone():
    from torchbtf.models.sar import (
        _adjugate_polys,
        _adjugate_polys_eval,
        _implied_gain,
        _inverse_power,
    )

    sup = Support.nearest(4, planes=3, kind="half")
    g = torch.Generator().manual_seed(0)
    coef = 0.05 * torch.randn(2, sup.num_terms, generator=g, dtype=torch.float64)
    first = _adjugate_polys(coef, sup)
    assert _adjugate_polys(coef, sup) is first  # the memo
    coef.mul_(1.5)  # in place: a new value, a new entry
    adj, det = _adjugate_polys(coef, sup)
    adj0, det0 = _adjugate_polys_eval(coef, sup)
    assert torch.equal(det, det0) and all(torch.equal(a, b) for r, r0 in zip(adj, adj0) for a, b in zip(r, r0))
    assert not torch.equal(det, first[1])
    P = _inverse_power(coef, sup, (16, 16))
    kept = P.clone()
    K = _implied_gain(coef, sup, (16, 16), power=P)
    assert torch.equal(P, kept)
    assert torch.allclose(K, _implied_gain(coef, sup, (16, 16)), rtol=1e-13, atol=0)
