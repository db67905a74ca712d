"""SAR band-limit factor (params.radial): MTF recovery, calibration, storage, enlargement."""
import math

import pytest
import torch

from torchbtf import SAREstimator, SARParams, SARSynthesizer, Support
from torchbtf.models import params_from_state
from torchbtf.models.sar import (
    RADIAL_NODES,
    _radial_freq,
    _ring_index,
    _ring_means,
    fit_radial_gain,
    radial_gain,
)
from torchbtf.models.spectral import half_weights
from torchbtf.textures import real_texture

F0 = 0.15  # MTF power gain exp(-(f / F0)^2): -31 dB at 0.4 cycles/pixel


def mtf(f):
    return torch.exp(-(f / F0) ** 2)


def band_limited_noise(n=128, planes=1, seed=0):
    """White Gaussian noise through the isotropic MTF above (a periodic field)."""
    g = torch.Generator().manual_seed(seed)
    e = torch.randn(1, planes, n, n, generator=g, dtype=torch.float64)
    amp = mtf(_radial_freq((n, n), "cpu")).sqrt()
    return torch.fft.irfft2(torch.fft.rfft2(e) * amp, s=(n, n))


def ring_db(S, size):
    i, w = _ring_index(_radial_freq(size, "cpu"), size[1])
    return 10 * torch.log10(_ring_means(S, i, w)[0])


def test_fitted_gain_recovers_a_known_mtf():
    # Flat model density (white noise of unit variance) and a field through a known MTF: the
    # gains at the ring centres are the MTF's, in dB, within the periodogram's sampling noise.
    n = 128
    z = band_limited_noise(n)
    g = fit_radial_gain(torch.ones(1, n, n // 2 + 1, dtype=torch.float64), (n, n), z)
    nodes = torch.tensor(RADIAL_NODES[:13])  # up to 0.39 cycles/pixel (MTF above -30 dB)
    err = g[0, :13] - 10 * torch.log10(mtf(nodes))
    # The gain fits this realisation: each node errs by its ring's periodogram noise, about
    # 4.3 dB / sqrt(bins) (the lowest ring holds ~25 independent bins). Measured: 0.91 / 0.39 dB.
    assert err.abs().max() < 1.5, err
    assert err.abs().mean() < 0.6, err
    # The interpolated gain between the nodes too (linear in f of dB: a Gaussian is smooth).
    f = torch.linspace(0.02, 0.38, 50, dtype=torch.float64)
    assert (10 * torch.log10(radial_gain(g, f)[0] / mtf(f))).abs().max() < 1.5


def test_band_limited_field_model_density_follows_the_mtf():
    # End to end: a 1-offset SAR cannot follow the steep fall; with the factor the model's ring
    # powers follow the true density (the MTF) within 1 dB up to 0.39 cycles/pixel.
    n = 128
    x = 0.5 + 0.1 * band_limited_noise(n).to(torch.float32)
    true = ring_db(0.01 * mtf(_radial_freq((n, n), "cpu"))[None], (n, n))[0, :13]
    errs = {}
    for band in (False, True):
        p = SAREstimator(Support.nearest(1, planes=1), stabilize=True, band_limit=band)(x)
        assert (p.radial is not None) == band
        S = p.spectral_density((n, n))[:, 0, 0].real
        errs[band] = (ring_db(S, (n, n))[0, :13] - true).abs().max()
    assert errs[True] < 1.0, errs  # measured 0.55 dB
    assert errs[False] > 5.0, errs  # the SAR alone: measured 17 dB off at the band edge


def test_band_limited_synthesis_keeps_the_variance_per_plane():
    x = real_texture("immunohistochemistry", "blur", size=64)
    for form in ("matrix", "gains"):
        p = SAREstimator(stabilize=True, band_form=form)(x)
        if form == "matrix":  # the default: a C × C matrix per ring, no basis
            assert p.radial.shape == (1, len(RADIAL_NODES), 3, 3) and p.radial_basis is None
        else:
            assert p.radial.shape == (1, 3, len(RADIAL_NODES)) and p.radial_basis.shape == (1, 3, 3)
        assert p.info["calibration_error"][0] < 1e-9
        # The filter's per-plane variance (DC excluded) is the crop's, exactly.
        F = SARSynthesizer().filter(p.to(torch.float64), (64, 64))
        P = (F.abs() ** 2).sum(2) * half_weights(64, F.device)
        P[..., 0, 0] = 0
        torch.testing.assert_close(P.sum((-2, -1)) / 64 ** 2, x.double().var((-2, -1), correction=0), rtol=1e-9, atol=0)
        syn = SARSynthesizer()
        y = torch.cat([syn(p, (64, 64), generator=torch.Generator().manual_seed(s)) for s in range(8)])
        ratio = y.std(dim=(-2, -1)).mean(0) / x.std(dim=(-2, -1))[0]
        assert ((ratio > 0.85) & (ratio < 1.15)).all(), (form, ratio)


def test_colour_matrix_factor_follows_the_planes_cross_spectra():
    # The matrix factor matches each ring's real cross-periodogram of the periodic planes (their
    # coherence, which per-component gains in one fixed basis cannot), the lowest ring apart (it
    # also holds a share of the crop's smooth part).
    from torchbtf.models.sar import _ring_index
    from torchbtf.models.spectral import periodic_component

    x = real_texture("immunohistochemistry", "native", size=96).double()
    z = periodic_component(x - x.mean((-2, -1), keepdim=True))
    Z = torch.fft.rfft2(z)
    f = _radial_freq((96, 96), "cpu")
    idx, w = _ring_index(f, 96)

    def rings(S):  # (1, C, C, h, w) -> (C, C, K) ring means, rings 1..12
        return torch.stack([torch.stack([_ring_means(S[:, i, j].real, idx, w)[0][0, 1:13] for j in range(3)])
                            for i in range(3)])

    def coherence(S):  # the three off-diagonal pairs, (3, K)
        return torch.stack([S[i, j] / (S[i, i] * S[j, j]).sqrt() for i, j in ((0, 1), (0, 2), (1, 2))])

    coh_t = coherence(rings(torch.einsum("bihw,bjhw->bijhw", Z, Z.conj()) / 96 ** 2))
    errs = {}
    for form in ("matrix", "gains"):
        p = SAREstimator(stabilize=True, band_form=form)(x.float())
        errs[form] = float((coherence(rings(p.spectral_density((96, 96)))) - coh_t).abs().max())
    # Largest coherence error over rings 1-12 and the three pairs, measured: 0.0007 / 0.038.
    assert errs["matrix"] < 0.005, errs
    assert errs["gains"] > 0.02, errs


def test_radial_factor_round_trip_batch_device_and_old_files():
    x = torch.cat([real_texture("brick", "upsample2", size=48), real_texture("gravel", "blur", size=48)])
    p = SAREstimator(stabilize=True)(x)
    assert p.radial.shape == (2, 1, len(RADIAL_NODES)) and p.radial_basis is None  # grey: planes themselves
    tensors, meta = p.to_state()
    q = params_from_state(tensors, meta)
    assert torch.equal(q.radial, p.radial)
    syn = SARSynthesizer()
    assert torch.equal(syn.filter(q, (32, 32)), syn.filter(p, (32, 32)))
    one = p.select(1)
    assert torch.equal(one.radial, p.radial[1:2])
    assert torch.equal(SARParams.cat([p.select(0), one]).radial, p.radial)
    assert p.to(torch.float64).radial.dtype == torch.float64
    # A file written before the factor existed: no radial tensor, loads as the SAR alone.
    old = {k: v for k, v in tensors.items() if k != "radial"}
    r = params_from_state(old, meta)
    assert r.radial is None
    assert not torch.equal(syn.filter(r, (32, 32)), syn.filter(p, (32, 32)))  # (the cache key tells them apart)
    with pytest.raises(ValueError, match="radial must be"):
        SARParams(coef=p.coef, sigma2=p.sigma2, mean=p.mean, support=p.support, radial=p.radial[:, :, :3])


def test_colour_factor_filter_and_enlargement_are_consistent():
    # The factor depends on |f| in cycles/pixel only: the 2x larger lattice's density at the
    # shared frequencies is the same, and the filter reproduces the density exactly.
    x = real_texture("chelsea", "jpeg", size=48)
    p = SAREstimator(stabilize=True)(x)
    S1, S2 = p.spectral_density((48, 48)), p.spectral_density((96, 96))
    assert torch.allclose(S2[..., ::2, ::2], S1, rtol=1e-9, atol=1e-15)
    F = SARSynthesizer().filter(p.to(torch.float64), (48, 48))
    assert torch.allclose(torch.einsum("bikhw,bjkhw->bijhw", F, F.conj()), S1, rtol=1e-9, atol=1e-15)
    y = SARSynthesizer()(p, (96, 96), generator=torch.Generator().manual_seed(0))
    assert y.shape == (1, 3, 96, 96) and math.isfinite(float(y.std()))


def test_files_with_per_component_gains_load_and_synthesize_as_before():
    # The format before the colour matrix: radial (B, C, K) gains in dB with radial_basis U.
    # Such a state loads as it is and its filter is still M Λ^{-1} Σ^{1/2}, M = U diag(sqrt g) Uᵀ
    # (dense reference); a single-level and a 2-level coherent model of them synthesize.
    from torchbtf import MultiscaleModel
    from torchbtf.models.sar import sar_transfer

    x = real_texture("chelsea", "jpeg", size=32)
    p = SAREstimator(stabilize=True, band_form="gains")(x)
    assert p.radial.shape == (1, 3, len(RADIAL_NODES)) and p.radial_basis.shape == (1, 3, 3)
    tensors, meta = p.to_state()
    q = params_from_state({k: v.to(torch.float32) for k, v in tensors.items()}, meta)
    assert q.radial.shape == (1, 3, len(RADIAL_NODES)) and torch.equal(q.radial_basis, p.radial_basis.float())
    size = (24, 20)
    d = q.to(torch.float64)
    lam = sar_transfer(d.coef, d.support, size).permute(0, 3, 4, 1, 2)
    inv = torch.linalg.inv(lam) * d.sigma2.sqrt()[:, None, None, None, :]
    amp = radial_gain(d.radial, _radial_freq(size, "cpu")).sqrt()  # (1, C, h, w)
    U = d.radial_basis[:, None, None]
    M = U @ torch.diag_embed(amp.permute(0, 2, 3, 1)).to(torch.float64) @ U.transpose(-1, -2)
    ref = (M.to(inv.dtype) @ inv).permute(0, 3, 4, 1, 2)
    F = SARSynthesizer().filter(d, size)
    torch.testing.assert_close(F, ref, rtol=1e-10, atol=1e-13)
    y = SARSynthesizer()(q, size, generator=torch.Generator().manual_seed(0))
    assert y.shape == (1, 3, *size) and math.isfinite(float(y.std()))
    m = MultiscaleModel(levels=2, stabilize=True, band_form="gains")
    mp = m.fit(x)
    assert all(lv.radial.dim() == 3 for lv in mp.levels)
    assert math.isfinite(float(m.sample(mp, (40, 40), generator=torch.Generator().manual_seed(0)).std()))
