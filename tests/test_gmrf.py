"""GMRF: pseudo-likelihood estimate, FFT synthesis, validity."""
import math

import pytest
import torch

from torchbtf.models.base import UnstableModelError
from torchbtf.models.gmrf import (
    GMRFEstimator,
    GMRFParams,
    GMRFSynthesizer,
    gmrf_denominator,
    gmrf_fit,
    gmrf_synthesize,
)
from torchbtf.support import Support
from torchbtf.textures import builtin_texture

F64 = torch.float64
SUP1 = Support.nearest(3, planes=1, cross=False, kind="half")  # (0, 1), (1, 0), (1, -1)
A_TRUE = torch.tensor([0.2, 0.15, 0.06], dtype=F64)
SIG2 = 0.7


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _dense_precision(a, offsets, H, W, sigma2):
    """Precision matrix (I − Σ_s a_s (P_s + P_s^T)) / σ² of the GMRF on an H×W torus, built
    pixel by pixel (independent of the FFT code)."""
    N = H * W
    Q = torch.eye(N, dtype=F64)
    for r1 in range(H):
        for r2 in range(W):
            p = r1 * W + r2
            for k, (s1, s2) in enumerate(offsets):
                for sign in (1, -1):
                    q = ((r1 + sign * s1) % H) * W + (r2 + sign * s2) % W
                    Q[p, q] -= a[k]
    return Q / sigma2


def _torus_fields(n, H=12, W=12, seed=0):
    Q = _dense_precision(A_TRUE, [s for _, _, s in SUP1.terms], H, W, SIG2)
    L = torch.linalg.cholesky(torch.linalg.inv(Q))
    eps = torch.randn(H * W, n, generator=_gen(seed), dtype=F64)
    return (L @ eps).T.reshape(n, 1, H, W), Q


def test_recovers_parameters_of_dense_cholesky_fields():
    """Fields drawn with a dense covariance + Cholesky on a 12×12 torus (no FFT). The
    pseudo-likelihood estimate is consistent (the conditional residual is orthogonal to every
    other pixel); pooling the normal equations of 3000 fields, the estimate must lie within
    4 standard errors, the standard errors measured from 15 independent groups of fields."""
    y, _ = _torus_fields(3000, seed=1)
    fit = gmrf_fit(y, SUP1)  # known zero mean: the functional core, no mean subtraction
    G = fit["gram"][:, 0]  # (n, 4, 4)

    def est(Gs):
        tot = Gs.sum(0)
        a = torch.linalg.solve(tot[1:, 1:], tot[1:, 0])
        full = torch.cat([torch.ones(1, dtype=F64), -a])
        return torch.cat([a, (full @ tot @ full / (fit["n"] * Gs.shape[0])).reshape(1)])

    theta = est(G)
    groups = torch.stack([est(g) for g in G.chunk(15)])
    se = groups.std(0) / math.sqrt(15)
    truth = torch.cat([A_TRUE, torch.tensor([SIG2], dtype=F64)])
    assert float(se[:3].max()) < 0.005  # a tight check
    assert bool(((theta - truth).abs() < 4 * se).all()), ((theta - truth) / se).tolist()


def test_fft_synthesis_has_the_dense_covariance():
    """The FFT synthesizer's covariance (inverse DFT of S(ω)) equals the dense inverse
    precision on the torus: exact, 1e-10."""
    _, Q = _torus_fields(1)
    C = torch.linalg.inv(Q)
    p = GMRFParams(coef=A_TRUE[None], sigma2=torch.tensor([[SIG2]], dtype=F64), mean=torch.zeros(1, 1, dtype=F64),
                   support=SUP1)
    acf = torch.fft.irfft2(p.spectral_density((12, 12))[0, 0], s=(12, 12))
    torch.testing.assert_close(acf.reshape(-1), C[0], rtol=0, atol=1e-10)
    # And the synthesizer's filter realises it: the impulse-like check via the noise argument.
    # Its DC term is dropped (the mean is params.mean): the covariance less the DC mode's S_0 / N.
    noise = torch.zeros(1, 1, 12, 12, dtype=F64)
    noise[0, 0, 0, 0] = 1.0
    h = gmrf_synthesize(p, (12, 12), noise=noise)[0, 0]  # the filter's impulse response
    circ = torch.stack([torch.roll(h, shifts=(i, j), dims=(0, 1)).reshape(-1) for i in range(12) for j in range(12)])
    s0 = float(p.spectral_density((12, 12))[0, 0, 0, 0])
    torch.testing.assert_close(circ @ circ.T, C - s0 / 144, rtol=0, atol=1e-10)


def test_estimator_round_trip_pca2d():
    """Estimate from FFT-synthesized 3-plane fields with a known KL basis: coefficients within
    0.03 (4× the spread measured over seeds, ~0.007 at 192²)."""
    sup = Support.nearest(3, planes=3, cross=False, kind="half")
    coef = torch.tensor([[0.2, 0.15, 0.06, 0.1, 0.25, -0.05, 0.3, 0.1, 0.05]], dtype=F64)
    U = torch.linalg.qr(torch.randn(3, 3, generator=_gen(3), dtype=F64))[0]
    p = GMRFParams(coef=coef.expand(3, -1), sigma2=torch.tensor([[1.0, 0.3, 0.08]], dtype=F64).expand(3, -1),
                   mean=torch.tensor([[0.5, 0.4, 0.3]], dtype=F64).expand(3, -1), support=sup,
                   basis=U.expand(3, 3, 3))
    y = GMRFSynthesizer()(p, (192, 192), generator=_gen(4))
    q = GMRFEstimator()(y)
    assert q.support == sup and q.spectral == "pca2d" and bool((q.shrink == 1).all())
    # KL planes are identified up to sign; the eigenvalues are well separated here.
    assert float((q.basis.abs() - U.abs()).abs().max()) < 0.05
    torch.testing.assert_close(q.coef, p.coef, atol=0.03, rtol=0)
    torch.testing.assert_close(q.sigma2, p.sigma2, rtol=0.08, atol=0)
    torch.testing.assert_close(q.mean, p.mean, atol=0.05, rtol=0)


def test_denominator_and_stability():
    p = GMRFParams(coef=A_TRUE[None], sigma2=torch.ones(1, 1, dtype=F64), mean=torch.zeros(1, 1, dtype=F64),
                   support=SUP1)
    den = gmrf_denominator(p.coef, SUP1, (8, 8), real_half=False)[0, 0]
    w1, w2 = 2 * math.pi * 3 / 8, 2 * math.pi * 5 / 8
    want = 1 - 2 * sum(float(a) * math.cos(w1 * s[0] + w2 * s[1]) for a, (_, _, s) in zip(A_TRUE, SUP1.terms))
    assert abs(want - (1 - 2 * (0.2 * math.cos(w2) + 0.15 * math.cos(w1) + 0.06 * math.cos(w1 - w2)))) < 1e-12
    assert abs(float(den[3, 5]) - want) < 1e-12
    st = p.stability()
    # At ω = 0 the denominator is 1 − 2 Σ a = 0.18 and it is the minimum.
    assert abs(float(st["min_denominator"][0]) - 0.18) < 1e-12
    assert torch.equal(st["min_abs_det"], st["min_denominator"])
    assert abs(float(st["cond"][0]) - float(den.max()) / 0.18) < 0.05


def test_determinism_and_enlargement():
    x = torch.rand(1, 3, 40, 40, generator=_gen(5))
    p = GMRFEstimator(stabilize=True)(x)
    syn = GMRFSynthesizer()
    a = syn(p, (256, 200), generator=_gen(6))
    b = syn(p, (256, 200), generator=_gen(6))
    c = syn(p, (256, 200), generator=_gen(7))
    assert a.shape == (1, 3, 256, 200) and a.dtype == torch.float32
    assert torch.equal(a, b) and not torch.allclose(a, c)
    # The colour mean is put back (tolerance: 5× the standard error of a 256×200 mean).
    torch.testing.assert_close(a.mean((-2, -1)), p.mean, atol=0.02, rtol=0)


def test_invalid_fit_raises_or_shrinks():
    # A smooth field (strong low-pass): the LS fit sits close to the validity boundary.
    x = torch.randn(1, 1, 64, 64, generator=_gen(8), dtype=F64).cumsum(-1).cumsum(-2)
    with pytest.raises(UnstableModelError, match="tolerance 0.05"):
        GMRFEstimator(SUP1, tol=0.05)(x)
    p = GMRFEstimator(SUP1, tol=0.05, stabilize=True)(x)
    c = float(p.shrink[0])
    assert 0 < c < 1
    m = float(p.stability()["min_denominator"][0])
    assert 0.5 <= m < 0.5 + 1e-6
    assert torch.isfinite(GMRFSynthesizer()(p, (32, 32), generator=_gen(9))).all()


def test_invalid_params_raise():
    bad = GMRFParams(coef=torch.tensor([[0.3, 0.3, 0.1]], dtype=F64), sigma2=torch.ones(1, 1, dtype=F64),
                     mean=torch.zeros(1, 1, dtype=F64), support=SUP1)
    assert float(bad.stability()["min_denominator"][0]) < 0
    with pytest.raises(UnstableModelError, match="invalid"):
        GMRFSynthesizer()(bad, (16, 16))
    with pytest.raises(ValueError, match="sigma2"):
        GMRFParams(coef=A_TRUE[None], sigma2=torch.zeros(1, 1, dtype=F64), mean=torch.zeros(1, 1, dtype=F64),
                   support=SUP1)
    with pytest.raises(TypeError):
        GMRFSynthesizer()("params", (8, 8))


def test_bad_input_and_options():
    est = GMRFEstimator()
    x = torch.rand(1, 3, 16, 16)
    x[0, 0, 2, 2] = math.inf
    with pytest.raises(ValueError, match="NaN/Inf"):
        est(x)
    x = torch.rand(1, 3, 16, 16)
    x[0, 1] = 0.5
    with pytest.raises(ValueError, match="constant"):
        est(x)
    with pytest.raises(ValueError, match="smaller than"):
        est(torch.rand(1, 3, 3, 16))
    with pytest.raises(ValueError, match="pca2d"):
        GMRFEstimator(spectral="3d")
    with pytest.raises(ValueError, match="diagonal"):
        GMRFEstimator(Support.nearest(3, planes=3, kind="half"))
    with pytest.raises(ValueError, match="symmetric half"):
        GMRFEstimator(Support.nearest(3, planes=3, cross=False, kind="causal"))
    with pytest.raises(ValueError, match="channels"):
        GMRFEstimator(Support.nearest(3, planes=1, cross=False))(torch.rand(1, 3, 16, 16))


def test_collinear_planes_give_a_clear_error():
    # Three identical planes: after the KL decorrelation two planes are exactly zero and their
    # normal equations singular (found by test_stress's hypothesis search as a raw LinAlgError).
    x = builtin_texture(size=64, dtype=torch.float64)[..., :14, :14]
    x = x[:, :1].expand(-1, 3, -1, -1).contiguous().float()
    with pytest.raises(ValueError, match="plane"):
        GMRFEstimator()(x)


def test_band_limit_factor_on_a_blurred_photograph():
    """A blurred photograph loses 30-90 dB towards Nyquist, which a 3-neighbour GMRF cannot
    follow (median spectrum distance 21 dB on docs/real_textures.md's blurred crops); the colour
    band-limit factor (a matrix per ring on the KL planes) brings this crop's distance under
    3 dB and keeps the calibrated variance exact (implied = sample variance of every colour
    plane) and the std of 16 draws within 5 %; old params (no factor) still synthesize and
    round-trip."""
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.models.gmrf import _band_matrix
    from torchbtf.models.spectral import half_weights
    from torchbtf.textures import real_texture

    x = real_texture("hubble_deep_field", "blur", 64)
    p = GMRFEstimator(stabilize=True)(x)
    q = GMRFEstimator(stabilize=True, band_limit=False)(x)
    assert p.radial.shape == (1, 17, 3, 3) and q.radial is None
    S = p.sigma2[..., None, None] / p.denominator((64, 64)) * half_weights(64, x.device)  # (B, C, H, Wr)
    S[..., 0, 0] = 0
    UM = torch.einsum("bci,bhwij->bhwcj", p.basis, _band_matrix(p.radial, (64, 64)))
    implied = torch.einsum("bhwcj,bjhw->bc", UM ** 2, S) / 64 ** 2
    torch.testing.assert_close(implied, x.var((-2, -1), correction=0), rtol=1e-9, atol=0)
    ys = torch.cat([gmrf_synthesize(p, (64, 64), torch.Generator().manual_seed(s)) for s in range(16)])
    ratio = ys.std((-2, -1)).mean(0) / x.std((-2, -1))[0]
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=0.05, rtol=0)
    with_f = float(power_spectrum_distance(ys.clamp(0, 1), x.expand_as(ys)).mean())
    zs = torch.cat([gmrf_synthesize(q, (64, 64), torch.Generator().manual_seed(s)) for s in range(4)])
    without = float(power_spectrum_distance(zs.clamp(0, 1), x.expand_as(zs)).mean())
    assert with_f < 3.0 and without > 3 * with_f, (with_f, without)
    tensors, meta = p.to_state()
    assert torch.equal(GMRFParams.from_state(tensors, meta).radial, p.radial)
    with pytest.raises(ValueError, match="radial"):
        GMRFParams(coef=p.coef, sigma2=p.sigma2, mean=p.mean, support=p.support, basis=p.basis,
                   radial=p.radial[:, :5])


def test_random_phase_draws_have_the_models_spectrum_in_every_draw():
    """The default noise is random-phase (spectral.white_spectrum(kind="phase")): each draw's
    periodogram is the model's density on the output grid (DC dropped), so a grey field has the
    calibrated variance in every draw; "gaussian" draws the Gaussian field, whose periodogram
    scatters around it (an exponential variable per frequency)."""
    from torchbtf.textures import real_texture

    x = real_texture("grass", "blur", 48, dtype=F64)
    p = GMRFEstimator(stabilize=True)(x)
    S = p.spectral_density((40, 56))[0, 0]  # (the rfft half grid)
    S[0, 0] = 0
    for s in range(3):
        y = GMRFSynthesizer()(p, (40, 56), generator=torch.Generator().manual_seed(s))
        P = torch.fft.rfft2(y[0, 0] - p.mean[0, 0]).abs().square() / (40 * 56)
        torch.testing.assert_close(P, S, rtol=1e-8, atol=1e-12 * float(S.max()))
        # At the crop's size: its variance (calibrated there), in every draw.
        y = GMRFSynthesizer()(p, (48, 48), generator=torch.Generator().manual_seed(s))
        torch.testing.assert_close(y.var(unbiased=False), x.var(unbiased=False), rtol=1e-8, atol=0)
    g = GMRFSynthesizer(noise_kind="gaussian")(p, (40, 56), generator=torch.Generator().manual_seed(0))
    P = torch.fft.rfft2(g[0, 0] - p.mean[0, 0]).abs().square() / (40 * 56)
    ratio = (P / S.clamp_min(1e-300))[S > 0]
    assert 0.7 < float(ratio.std()) < 1.3  # an exponential variable's std is its mean, 1
    with pytest.raises(ValueError, match="noise_kind"):
        gmrf_synthesize(p, (8, 8), noise_kind="poisson")


def test_colour_random_phase_draws_have_each_planes_variance():
    """GMRF's KL planes are mixed by the colour band factor and the KL basis: with random
    phases each colour plane of a draw is scaled to its expected power (match_power, default),
    so every draw has each plane's calibrated variance at the crop's size; without it a few %
    off on a blurred coffee crop (variance in few frequencies)."""
    from torchbtf.textures import real_texture

    x = real_texture("coffee", "blur", 64, dtype=F64)
    p = GMRFEstimator(stabilize=True)(x)
    sx = x.std((-2, -1)).flatten()
    for match, check in ((True, lambda r: float((r - 1).abs().max()) < 1e-6), (False, lambda r: float((r - 1).abs().max()) > 0.01)):
        syn = GMRFSynthesizer(match_power=match)
        r = torch.stack([syn(p, (64, 64), generator=torch.Generator().manual_seed(s)).std((-2, -1)).flatten()
                         for s in range(4)]) / sx
        assert check(r), (match, r)
    y = GMRFSynthesizer()(p, (64, 64), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(y.mean((-2, -1)), p.mean, rtol=0, atol=1e-12)
