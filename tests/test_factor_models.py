"""One interface across the factor models: SAR, CAR and GMRF."""
import json

import pytest
import torch

from torchbtf.models.base import FactorParams, factor_model, params_from_state
from torchbtf.support import Support, in_half, is_causal

MODELS = {"sar": {"stabilize": True}, "car": {}, "gmrf": {"stabilize": True}}


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _image(B=2, size=32, seed=0, dtype=torch.float64):
    # A smooth colour texture with correlated planes (valid for every model with stabilize).
    g = _gen(seed)
    base = torch.randn(B, 1, size, size, generator=g, dtype=dtype)
    k = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]], dtype=dtype) / 16
    sm = torch.nn.functional.conv2d(torch.nn.functional.pad(base, (1, 1, 1, 1), mode="circular"), k[None, None])
    return 0.5 + 0.2 * sm * torch.tensor([1.0, 0.8, 0.6], dtype=dtype)[:, None, None] + \
        0.05 * torch.rand(B, 3, size, size, generator=g, dtype=dtype)


@pytest.mark.parametrize("name", list(MODELS))
def test_fit_and_sample(name):
    fm = factor_model(name, **MODELS[name])
    x = _image()
    p = fm.fit(x)
    assert isinstance(p, FactorParams) and p.model == name and p.batch_size == 2
    a = fm.sample(p, (40, 24), generator=_gen(1))
    b = fm.sample(p, (40, 24), generator=_gen(1))
    assert a.shape == (2, 3, 40, 24) and a.dtype == torch.float64 and torch.equal(a, b)
    # float32 in, float32 out.
    p32 = fm.fit(x.float())
    assert p32.dtype == torch.float32
    assert fm.sample(p32, (16, 16), generator=_gen(2)).dtype == torch.float32
    torch.testing.assert_close(p32.coef.double(), p.coef, atol=1e-4, rtol=0)


@pytest.mark.parametrize("name", list(MODELS))
def test_batched_fit_equals_single_fits(name):
    # With a given support (a data-driven default is chosen from the whole batch).
    fm = factor_model(name, support_bytes=None, **MODELS[name])
    x = _image(B=3, seed=3)
    p = fm.fit(x)
    for b in range(3):
        q = fm.fit(x[b:b + 1])
        # 1e-10: a stabilizing shrink's secant steps (region.shrink) land anywhere within its
        # precision (2^-30 / 16 ≈ 6e-11 for the GMRF) and batched determinants round differently.
        torch.testing.assert_close(p.select(b).coef, q.coef, atol=1e-10, rtol=0)
    cat = type(p).cat([p.select(0), p.select(1), p.select(2)])
    assert torch.equal(cat.coef, p.coef)


@pytest.mark.parametrize("name", list(MODELS))
def test_save_load_round_trip(name):
    fm = factor_model(name, **MODELS[name])
    p = fm.fit(_image(seed=4))
    tensors, meta = p.to_state(prefix="lvl0.")
    json.dumps(meta)  # metadata is JSON
    q = params_from_state(tensors, meta, prefix="lvl0.")
    assert type(q) is type(p) and q.support == p.support
    for k, v in p._tensor_fields().items():
        assert torch.equal(v, q._tensor_fields()[k]), k
    assert torch.equal(fm.sample(p, (20, 20), generator=_gen(5)), fm.sample(q, (20, 20), generator=_gen(5)))


@pytest.mark.parametrize("name", list(MODELS))
def test_to_dict_and_stability(name):
    fm = factor_model(name, **MODELS[name])
    p = fm.fit(_image(seed=6))
    d = p.to_dict(1)
    assert set(d) >= {"coef", "sigma2", "mean"}
    keys = list(d["coef"])
    assert len(keys) == p.support.num_terms
    for i, j, s in keys:
        assert isinstance(i, int) and isinstance(j, int) and len(s) == 2
        # offset s names the neighbour at r ⊕ s: CAR looks into the past, the others list a half
        assert is_causal(s) if name == "car" else (in_half(s) or s == (0, 0))
    assert all(isinstance(v, float) for v in d["coef"].values())
    assert d["coef"][keys[0]] == float(p.coef[1, 0])
    if name == "car":
        assert (0, 0, (0, -1)) in d["coef"] and len(d["noise_cov"]) == 3
    st = p.stability()
    assert st["min_abs_det"].shape == (2,) and st["cond"].shape == (2,)
    assert bool((st["min_abs_det"] > 0).all())
    if name == "gmrf":
        assert torch.equal(st["min_denominator"], st["min_abs_det"])


def test_unknown_model():
    with pytest.raises(ValueError, match="unknown factor model"):
        factor_model("mrf")


@pytest.mark.parametrize("name", list(MODELS))
def test_wrong_params_type(name):
    fm = factor_model(name, **MODELS[name])
    other = factor_model("car" if name != "car" else "sar", **MODELS.get("car" if name != "car" else "sar"))
    p = other.fit(_image(B=1, seed=7))
    with pytest.raises(TypeError):
        fm.sample(p, (8, 8))


def test_default_supports():
    # SAR and CAR: chosen from the data (select_support, docs/real_textures.md); without that,
    # CAR and GMRF: the paper's "3 neighbours"; SAR: 10 one-sided offsets per plane pair, the
    # choice of benchmarks/pareto.py (docs/pareto.md).
    from torchbtf.support import select_support

    x = _image(B=1, seed=8)
    fit = {name: factor_model(name, **MODELS[name]).fit(x) for name in MODELS}
    assert fit["sar"].support == select_support(x, kind="half", max_offsets=32, max_bytes=1300)
    assert fit["car"].support == select_support(x, kind="causal", max_offsets=8, radius=4, max_bytes=1400)
    fit = {name: factor_model(name, support_bytes=None, **MODELS[name]).fit(x) for name in MODELS}
    assert fit["sar"].support == Support.nearest(10, planes=3, kind="half")
    assert fit["car"].support == Support.nearest(3, planes=3, kind="causal")
    assert fit["gmrf"].support == Support.nearest(3, planes=3, kind="half").diagonal()
    assert fit["car"].support.spatial_offsets() == [(-1, 0), (0, -1), (-1, -1)]
    assert fit["gmrf"].support.spatial_offsets() == [(0, 1), (1, 0), (1, -1)]


@pytest.mark.parametrize("name", ["sar", "car", "gmrf"])
def test_one_constant_plane_rule_for_every_model(name):
    """Constant = variation below the input dtype's resolution (models.base.check_texture), the
    same for SAR, CAR and GMRF: contrast 1e-9 is texture in float64, a 1e-9 ripple on a float32
    0.5 is rounded away (constant)."""
    g = torch.Generator().manual_seed(0)
    noise = torch.rand(1, 3, 24, 24, generator=g, dtype=torch.float64)
    fm = factor_model(name, stabilize=True)
    p = fm.fit(0.5 + 1e-9 * noise)
    assert torch.isfinite(p.coef).all()
    with pytest.raises(ValueError, match="constant"):
        fm.fit((0.5 + 1e-9 * noise).float())


def test_moisan_crop_density_is_the_expected_crop_periodogram():
    # Two coupled channels on a 2H × 2W torus (its covariance exactly), H × W crops: the
    # formula against 40000 Monte Carlo crops, and far from the crops' plain periodogram.
    import math

    from torchbtf.models.spectral import moisan_crop_density, periodic_component

    H, W = 10, 9
    f1, f2 = torch.fft.fftfreq(2 * H, dtype=torch.float64), torch.fft.fftfreq(2 * W, dtype=torch.float64)
    fr = torch.sqrt(f1[:, None] ** 2 + f2[None, :] ** 2)
    h1, h2 = 1 / (0.003 + fr ** 2) ** 0.75, 0.5 / (0.01 + fr ** 2) ** 0.5
    shift = torch.exp(-2j * math.pi * (2 * f1[:, None] + f2[None, :]))  # a lagged coupling
    A = torch.zeros(2, 2, 2 * H, 2 * W, dtype=torch.complex128)
    A[0, 0], A[1, 0], A[1, 1] = h1, 0.6 * h1 * shift, 0.7 * h2
    S = torch.einsum("ikhw,jkhw->ijhw", A, A.conj())
    K = moisan_crop_density(torch.fft.ifft2(S).real, H, W)
    n = 40000
    e = torch.fft.fft2(torch.randn(n, 2, 2 * H, 2 * W, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    y = torch.fft.ifft2(torch.einsum("ikhw,nkhw->nihw", A, e)).real[..., 3:3 + H, 5:5 + W]
    P = torch.fft.fft2(periodic_component(y))
    emp = torch.einsum("nihw,njhw->ijhw", P, P.conj()) / n / (H * W)
    scale = torch.sqrt(K[0, 0].real * K[1, 1].real)
    err = ((emp - K).abs() / scale)[..., 1:, :]  # (DC: the mean, no smooth part)
    assert float(err.median()) < 2 / math.sqrt(n) and float(err.max()) < 8 / math.sqrt(n)
    Pc = torch.fft.fft2(y)
    plain = torch.einsum("nihw,njhw->ijhw", Pc, Pc.conj()) / n / (H * W)
    assert float(((plain - K).abs() / scale).max()) > 1.0
    with pytest.raises(ValueError, match="needs covariance lags"):
        moisan_crop_density(torch.zeros(1, 1, 2 * H - 2, 2 * W), H, W)


def test_band_fit_matches_a_blurred_crops_moisan_spectrum(monkeypatch):
    # A grey blurred crop: with the correction rounds the model's crops have the crop's Moisan
    # ring powers at the high rings (spectral.moisan_crop_density); without, they are 2-4 dB above.
    # (The crop view of the rounds, spectral.MOISAN_VIEW = "crop"; the default fits the tiles.)
    from torchbtf.models import sar, spectral
    from torchbtf.models.spectral import moisan_crop_density, periodic_component
    from torchbtf.textures import real_texture

    monkeypatch.setattr(spectral, "MOISAN_VIEW", "crop")

    x = real_texture("grass", "blur", 64, crop=0, dtype=torch.float64)
    z = periodic_component(x - x.mean())
    ti, tw = sar._ring_index(sar._radial_freq((64, 64), x.device), 64)
    target = sar._ring_means(torch.fft.rfft2(z[:, 0]).abs() ** 2 / 64 ** 2, ti, tw)[0]
    gaps = {}
    for rounds in (0, 3):
        monkeypatch.setattr(sar, "MOISAN_ROUNDS", rounds)
        p = sar.SAREstimator(stabilize=True)(x)
        F = sar.sar_filter(p, (128, 128)).reshape(1, -1, 128, 65)[:, 0]
        cov = torch.fft.irfft2(F.abs() ** 2, s=(128, 128))[:, None, None]
        K = moisan_crop_density(cov, 64, 64)[:, 0, 0, :, :33].real
        gaps[rounds] = (10 * torch.log10(sar._ring_means(K, ti, tw)[0] / target)).abs()[0, 8:16]
    assert float(gaps[0].max()) > 1.5 and float(gaps[3].max()) < 0.5 * float(gaps[0].max())


def test_gmrf_colour_band_fit_matches_a_blurred_crops_moisan_spectrum(monkeypatch):
    # A colour blurred crop (gmrf.COLOUR_MOISAN): the central crops of a 4x larger synthesis have
    # the crop's Moisan ring powers at the high rings, per colour plane (mean gap 0.66 dB over
    # rings 8-16, 16 draws); with the factor fitted to the Moisan spectrum itself, 2.7 dB above.
    # (The crop view of the rounds, spectral.MOISAN_VIEW = "crop"; the default fits the tiles.)
    from torchbtf.models import gmrf, sar, spectral
    from torchbtf.models.spectral import periodic_component
    from torchbtf.textures import real_texture

    monkeypatch.setattr(spectral, "MOISAN_VIEW", "crop")

    x = real_texture("immunohistochemistry", "blur", 64, crop=0, dtype=torch.float64)
    ti, tw = sar._ring_index(sar._radial_freq((64, 64), x.device), 64)

    def rings(z):
        P = torch.fft.rfft2(periodic_component(z - z.mean((-2, -1), keepdim=True))).abs() ** 2 / 64 ** 2
        return sar._ring_means(P.reshape(-1, 64, 33), ti, tw)[0].reshape(*P.shape[:2], -1)

    target = rings(x)
    gaps = {}
    for on in (False, True):
        monkeypatch.setattr(gmrf, "COLOUR_MOISAN", on)
        p = gmrf.GMRFEstimator(stabilize=True)(x)
        ys = torch.cat([gmrf.GMRFSynthesizer()(p, (256, 256), generator=torch.Generator().manual_seed(s))
                        [..., 96:160, 96:160] for s in range(16)])
        gaps[on] = (10 * torch.log10(rings(ys).mean(0, keepdim=True) / target)).abs()[0, :, 8:16]
    assert float(gaps[False].mean()) > 1.5 and float(gaps[True].mean()) < 0.4 * float(gaps[False].mean()), gaps


@pytest.mark.parametrize("name", ["immunohistochemistry", "hubble_deep_field"])
def test_sar_colour_band_fit_matches_a_blurred_crops_moisan_spectrum_with_its_tiles(name, monkeypatch,
                                                                                     moisan_ring_gap):
    # A colour blurred crop (sar.COLOUR_MOISAN, the torus view): the SAR's tiles have the crop's
    # Moisan ring powers at the high rings. Measured on 64² crops, 8 draws: mean gap over rings
    # 8-16 immunohistochemistry 2.96 -> 1.36 dB, hubble 1.29 -> 0.09; spectrum distance 1.57 ->
    # 1.05 and 1.92 -> 1.77 dB.
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.models import sar
    from torchbtf.textures import real_texture

    x = real_texture(name, "blur", 64, dtype=torch.float64)
    gap, dist = {}, {}
    for on in (False, True):
        monkeypatch.setattr(sar, "COLOUR_MOISAN", on)
        p = sar.SAREstimator(stabilize=True)(x)
        ys = torch.cat([sar.SARSynthesizer()(p, (64, 64), generator=torch.Generator().manual_seed(s))
                        for s in range(8)])
        gap[on] = moisan_ring_gap(ys, x)
        dist[on] = float(power_spectrum_distance(ys.clamp(0, 1), x.expand_as(ys)).mean())
    assert gap[False] > 1.0 and gap[True] < 0.5 * gap[False], gap
    assert dist[True] < dist[False] - 0.1, dist


def test_a_crop_larger_than_the_band_grid_gets_the_moisan_rounds(moisan_ring_gap):
    # A 128² blurred grey crop (the band grid is 96²): the rounds match its tiles' Moisan ring powers
    # with a band-grid tile's gap scaled to the crop's size (they were skipped above the band grid).
    # Measured, 4 draws: mean gap over rings 8-16 1.86 -> 0.17 dB, spectrum distance 1.37 -> 0.34 dB.
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.models import sar
    from torchbtf.textures import real_texture

    x = real_texture("grass", "blur", 128, dtype=torch.float64)
    gap, dist = {}, {}
    for rounds in (False, True):
        p = sar.SAREstimator(stabilize=True, band_moisan=rounds)(x)
        ys = torch.cat([sar.SARSynthesizer()(p, (128, 128), generator=torch.Generator().manual_seed(s))
                        for s in range(4)])
        gap[rounds] = moisan_ring_gap(ys, x)
        dist[rounds] = float(power_spectrum_distance(ys.clamp(0, 1), x.expand_as(ys)).mean())
    assert gap[False] > 1.2 and gap[True] < 0.3 * gap[False], gap
    assert dist[True] < 0.5 * dist[False], dist
