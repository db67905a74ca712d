"""Shared spectral helpers of the factor models: the band fit's congruence root and its inputs."""
import pytest
import torch

from torchbtf.models.spectral import (
    _congruence_root,
    _moisan_covariance,
    _sym_sqrt,
    fit_colour_band,
    match_plane_power,
    moisan_crop_density,
    moisan_torus_density,
    optimal_smooth_share,
    periodic_component,
    plane_power,
)
from torchbtf.textures import real_texture

F64 = torch.float64


def _spd(n, C, g, ridge):
    A = torch.randn(n, C, C, generator=g, dtype=F64)
    return A @ A.transpose(-1, -2) + ridge * torch.eye(C, dtype=F64)


def test_congruence_root_solves_x_s_x_equals_t():
    g = torch.Generator().manual_seed(0)
    S, T = _spd(40, 3, g, 0.05), _spd(40, 3, g, 0.0)
    X = _congruence_root(S, T)
    assert torch.allclose(X, X.transpose(-1, -2), atol=1e-12)
    assert float(torch.linalg.eigvalsh(X).min()) > -1e-12
    assert float((X @ S @ X - T).abs().max() / T.abs().max()) < 1e-10
    # the two-square-roots form of the same matrix
    Sh, Si = _sym_sqrt(S, both=True)
    assert float((X - Si @ _sym_sqrt(Sh @ T @ Sh) @ Si).abs().max() / X.abs().max()) < 1e-10


def test_congruence_root_of_a_rank_one_target_keeps_its_rank():
    # identical colour planes: every ring's target is rank one; X S X must be too (no blow-up
    # in the null directions, the failure of the T^{1/2} (T^{1/2} S T^{1/2})^{-1/2} T^{1/2} form)
    g = torch.Generator().manual_seed(1)
    v = torch.randn(17, 3, 1, generator=g, dtype=F64)
    T, S = v @ v.transpose(-1, -2), _spd(17, 3, g, 0.1)
    X = _congruence_root(S, T)
    assert float((X @ S @ X - T).abs().max() / T.abs().max()) < 1e-8
    assert float(X.abs().max()) < 1e3


def test_congruence_root_falls_back_where_s_is_singular():
    g = torch.Generator().manual_seed(2)
    S, T = _spd(4, 3, g, 0.1), _spd(4, 3, g, 0.1)
    S[1] = torch.zeros(3, 3, dtype=F64)  # Cholesky fails: the floored two-roots form
    X = _congruence_root(S, T)
    assert bool(torch.isfinite(X).all())
    Sh, Si = _sym_sqrt(S[1:2], both=True)
    assert torch.allclose(X[1:2], Si @ _sym_sqrt(Sh @ T[1:2] @ Sh) @ Si)
    ok = [0, 2, 3]
    assert float((X[ok] @ S[ok] @ X[ok] - T[ok]).abs().max()) < 1e-10


def test_colour_band_fit_takes_the_periodic_spectrum_given():
    x = real_texture("coffee", "blur", 48, dtype=F64)
    raw = x - x.mean((-2, -1), keepdim=True)
    per = periodic_component(raw)
    Fm = torch.eye(3, dtype=torch.complex128).expand(1, 48, 25, 3, 3) * 0.1
    a = fit_colour_band(raw, Fm, periodic=per)
    b = fit_colour_band(raw, Fm, periodic=per, spectrum=torch.fft.rfft2(per))
    assert torch.allclose(a, b, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="rfft2 of the periodic planes"):
        fit_colour_band(raw, Fm, periodic=per, spectrum=torch.fft.rfft2(per)[..., :-1])
    with pytest.raises(ValueError, match="rfft2 of the periodic planes"):
        fit_colour_band(raw, Fm, spectrum=torch.fft.rfft2(per))


def _share_cost(P, w, E, n, t):
    # The ring-dB cost written out: the lowest ring gets t E, the calibration scales all by u.
    v = P * w / n
    V = v.sum()
    u = (V + E) / (V + t * E)
    d0 = 10 * torch.log10(u * (v[0] + t * E) / v[0])
    return float(d0 ** 2 + 15 * (10 * torch.log10(u)) ** 2)


def test_optimal_smooth_share_minimises_the_ring_cost():
    g = torch.Generator().manual_seed(3)
    w = torch.arange(1, 18, dtype=F64) * 6
    n = 96 * 96
    for _ in range(20):
        P = torch.rand(1, 17, generator=g, dtype=F64) ** 4 * 10 ** (4 * torch.rand(1, generator=g, dtype=F64))
        P[0, 0] *= 30 * float(torch.rand(1, generator=g))
        E = float((P * w / n).sum()) * float(torch.rand(1, generator=g)) * 3
        t = float(optimal_smooth_share(P, w, torch.tensor([E], dtype=F64), n))
        best = min(_share_cost(P[0], w, E, n, k / 200) for k in range(201))
        assert _share_cost(P[0], w, E, n, t) <= best + 0.02 * max(best, 1e-3)
    # no smooth part: nothing to place (every share costs 0; the first)
    assert float(optimal_smooth_share(torch.ones(2, 17, dtype=F64), w, torch.zeros(2, dtype=F64), n).max()) == 0.0


def _rings_full(field):
    # The ring powers of a real field from its full 2-D DFT, binned as the band fit's rings are.
    H, W = field.shape[-2:]
    P = torch.fft.fft2(field.to(F64)).abs() ** 2
    f = torch.sqrt(torch.fft.fftfreq(H, dtype=F64)[:, None] ** 2 + torch.fft.fftfreq(W, dtype=F64)[None] ** 2)
    ring = (torch.ceil(f * 32).long() - 1).clamp(max=16).flatten()
    keep = f.flatten() > 0
    flat = P.flatten(-2)[..., keep]
    return flat.new_zeros(*flat.shape[:-1], 17).index_add_(-1, ring[keep], flat)


@pytest.mark.parametrize("size", [(24, 30), (25, 19)])
def test_match_plane_power_per_ring_gives_each_ring_its_power(size):
    H, W = size
    g = torch.Generator().manual_seed(1)
    # (a real field's filter: Hermitian in the self-conjugate columns, as every model's is)
    filt = torch.fft.rfft2(torch.randn(2, 3, 3, H, W, generator=g, dtype=F64))
    want = plane_power(filt, W, rings=True)
    assert want.shape == (2, 3, 17)
    # per ring, plane_power sums |F|² over the full grid: its ring sums add up to the total
    torch.testing.assert_close(want.sum(-1), plane_power(filt, W))
    noise = torch.fft.rfft2(torch.randn(2, 3, H, W, generator=g, dtype=F64))
    noise = noise / noise.abs()
    y = torch.einsum("bijhw,bjhw->bihw", filt, noise)
    y[..., 0, 0] = 0
    N2 = (H * W) ** 2  # (the full DFT of the field: N times the half spectrum)
    full = want > 0  # (a ring with no frequency on a small grid: nothing in it, nothing to scale)
    assert int((~full).all(0).all(0).sum()) <= 1  # ring 0 (|f| <= 1/32) is empty below 32 pixels
    before = _rings_full(torch.fft.irfft2(y, s=(H, W), norm="forward"))
    assert float((before[full] / (want[full] * N2) - 1).abs().max()) > 0.05  # the cross terms of one draw
    match_plane_power(y, want, W)
    got = _rings_full(torch.fft.irfft2(y, s=(H, W), norm="forward"))
    torch.testing.assert_close(got, want * N2, rtol=1e-9, atol=1e-12)


def test_moisan_covariance_of_the_torus_view_is_the_tiles():
    # The expected Moisan spectrum of a torus tile (the "torus" view) against Monte Carlo tiles
    # drawn from the same density, and against the crop view's, which differs.
    H = W = 12
    f = torch.sqrt(torch.fft.fftfreq(2 * H, dtype=F64)[:, None] ** 2 + torch.fft.rfftfreq(2 * W, dtype=F64)[None] ** 2)
    Sf = 1.0 / (0.002 + f ** 2)  # a steep, low-pass density on the doubled grid
    K = moisan_crop_density(_moisan_covariance(Sf, (H, W), "torus")[None, None], H, W)[0, 0].real
    Kc = moisan_crop_density(_moisan_covariance(Sf, (H, W), "crop")[None, None], H, W)[0, 0].real
    g = torch.Generator().manual_seed(0)
    n = 4000
    e = torch.fft.fft2(torch.randn(n, H, W, generator=g, dtype=F64))
    dens = torch.fft.irfft2(Sf[::2, ::2], s=(H, W))
    dens = torch.fft.fft2(dens).real.clamp_min(0)  # the tile's density at its own frequencies
    tiles = torch.fft.ifft2(e * dens.sqrt()).real
    P = (torch.fft.fft2(periodic_component(tiles[:, None]))[:, 0].abs() ** 2).mean(0) / (H * W)
    rel = (P[1:, 1:] / K[1:, 1:] - 1).abs()
    assert float(rel.mean()) < 0.05, float(rel.mean())
    assert float((Kc[1:, 1:] / K[1:, 1:] - 1).abs().mean()) > 0.02
    with pytest.raises(ValueError, match="view must be one of"):
        _moisan_covariance(Sf, (H, W), "wrap")


@pytest.mark.parametrize("H,W", [(12, 12), (9, 14), (10, 7)])
def test_moisan_torus_density_is_the_lag_sum_of_the_tiles_covariance(H, W):
    # The closed form (local in frequency: the border jumps are sums of one row or column of the
    # tile's DFT) against moisan_crop_density of the tile's covariance repeated 2 x 2 (the general
    # lag sums of the torus view), for the cross-spectra of a real 3-plane field, odd and even sizes.
    g = torch.Generator().manual_seed(H * W)
    C = 3
    h = torch.zeros(C, C, 2 * H, 2 * W, dtype=F64)
    h[..., :5, :5] = torch.randn(C, C, 5, 5, generator=g, dtype=F64)
    F = torch.fft.rfft2(h).permute(2, 3, 0, 1) + 0.3 * torch.eye(C, dtype=F64)
    Sf = (F @ F.conj().transpose(-1, -2)).permute(2, 3, 0, 1)  # (C, C, 2H, W + 1)
    want = moisan_crop_density(_moisan_covariance(Sf, (H, W), "torus"), H, W)[..., : W // 2 + 1]
    got = moisan_torus_density(Sf[..., ::2, ::2], W)
    scale = float(want.abs().max())
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12 * scale)
    # The real part from the real part alone (what the band fits' rings use), and one plane.
    torch.testing.assert_close(moisan_torus_density(Sf[..., ::2, ::2].real, W), want.real, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(moisan_torus_density(Sf[0, 0, ::2, ::2].real, W), want[0, 0].real, rtol=0,
                               atol=1e-12 * scale)
    assert float((got - Sf[..., ::2, ::2]).abs().max()) > 1e-3 * scale  # not the density itself
    with pytest.raises(ValueError, match="columns"):
        moisan_torus_density(Sf[..., ::2, :], W)


@pytest.mark.parametrize("size", [(256, 256), (128, 128), (96, 128)])
def test_a_larger_tiles_moisan_gap_is_the_band_grids_scaled(size):
    # The band fits take a crop larger than the band grid's Moisan gap from a band-grid tile,
    # scaled by sqrt(hw / HW) (the border terms are 1/H, 1/W times means over the frequencies):
    # within 0.35 dB of the exact gap, ring by ring, on a blurred density whose gap reaches 22 dB.
    from torchbtf.models import sar

    def rings_db(H, W):
        f = torch.sqrt(torch.fft.fftfreq(H, dtype=F64)[:, None] ** 2 + torch.fft.rfftfreq(W, dtype=F64)[None] ** 2)
        S = torch.exp(-(2 * torch.pi * f * 1.5) ** 2) / (0.001 + f ** 2) + 1e-5
        ti, tw = sar._ring_index(sar._radial_freq((H, W), "cpu"), W)
        return sar._ring_means(S[None], ti, tw)[0][0], sar._ring_means(moisan_torus_density(S, W)[None], ti, tw)[0][0]

    H, W = size
    S, K = rings_db(H, W)
    s, k = rings_db(min(H, 96), min(W, 96))
    exact = 10 * torch.log10(K[:16] / S[:16])
    scaled = 10 * torch.log10(1 + ((k - s) / s)[:16] * (min(H, 96) * min(W, 96) / (H * W)) ** 0.5)
    assert float(exact.max()) > 15
    assert float((exact - scaled).abs().max()) < 0.35, (exact - scaled)


@pytest.mark.parametrize("size", [(512, 512), (1024, 1024), (512, 600)])
def test_on_large_grids_only_the_rings_with_few_frequencies_are_matched(size, monkeypatch):
    # Above MATCH_RING_MAX frequencies a ring keeps the draw's power (scatter below 0.07 dB);
    # the rings below are matched in their low-frequency blocks, exactly as the full-grid match.
    from torchbtf.models import spectral

    H, W = size
    g = torch.Generator().manual_seed(H + W)
    y = torch.randn(2, 3, H, W // 2 + 1, dtype=torch.complex128, generator=g)
    want = torch.rand(2, 3, 17, dtype=F64, generator=g) * 1e5 + 1
    k = spectral._match_blocks(H, W, "cpu")[0]
    assert 1 <= k < 16
    a = match_plane_power(y.clone(), want, W)
    before = spectral._ring_sums(torch.view_as_real(y).square().sum(-1), W)
    got = spectral._ring_sums(torch.view_as_real(a).square().sum(-1), W)
    torch.testing.assert_close(got[..., :k], want[..., :k], rtol=1e-12, atol=0)
    torch.testing.assert_close(got[..., k:], before[..., k:], rtol=1e-12, atol=0)
    # The same field as the full-grid match told to keep those rings' power.
    monkeypatch.setattr(spectral, "MATCH_RING_MAX", 10 ** 12)
    spectral._match_blocks.cache_clear()
    keep = want.clone()
    keep[..., k:] = before[..., k:]
    torch.testing.assert_close(a, match_plane_power(y.clone(), keep, W), rtol=0, atol=1e-12)
    spectral._match_blocks.cache_clear()
    monkeypatch.undo()
    spectral._match_blocks.cache_clear()
    assert spectral._match_blocks(256, 256, "cpu") is None  # every ring matched up to 256²
