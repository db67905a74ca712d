"""Factor models on real and band-limited textures: calibrated variance, kept periods, clear errors."""
import math

import pytest
import torch

from torchbtf import (
    CAREstimator,
    CARSynthesizer,
    GMRFEstimator,
    GMRFSynthesizer,
    SAREstimator,
    SARSynthesizer,
    Support,
    UnstableModelError,
)
from torchbtf.support import select_support
from torchbtf.textures import real_texture


def _std_ratio(est, syn, x, seeds=8):
    p = est(x)
    ys = torch.cat([syn(p, x.shape[-2:], generator=torch.Generator().manual_seed(s)) for s in range(seeds)])
    return (ys.std(dim=(-2, -1)).mean(0) / x.std(dim=(-2, -1))[0]), p


@pytest.mark.parametrize("deg", ["upsample2", "blur"])
def test_band_limited_inputs_synthesize_with_calibrated_variance(deg):
    # The implied variance is computed from the filter and matched exactly; what is left is the
    # sampling noise of the synthesized std over seeds (gravel: broad spectrum, many d.o.f.).
    x = real_texture("gravel", deg, size=64)
    r, p = _std_ratio(SAREstimator(stabilize=True), SARSynthesizer(), x)
    assert p.info["calibration_error"][0] < 1e-9
    assert float((r - 1).abs().max()) < 0.05, r
    r, _ = _std_ratio(GMRFEstimator(stabilize=True), GMRFSynthesizer(), x)
    assert float((r - 1).abs().max()) < 0.05, r


def test_periodic_field_keeps_its_spectral_peak():
    # Two cosines (periods 8 along columns, 12 along rows) plus AR(1)-like noise.
    g = torch.Generator().manual_seed(0)
    n = 96
    e = torch.randn(1, 1, n, n, generator=g, dtype=torch.float64)
    k = torch.tensor([[0.25, 0.5, 0.25]], dtype=torch.float64)
    noise = torch.nn.functional.conv2d(torch.nn.functional.pad(e, (1, 1, 0, 0), mode="circular"), k[None, None])
    r = torch.arange(n, dtype=torch.float64)
    x = 0.5 + 0.1 * noise + 0.2 * torch.cos(2 * math.pi * r / 8) + 0.2 * torch.cos(2 * math.pi * r / 12)[:, None]
    sup = select_support(x, kind="half", planes=1)
    assert (0, 8) in sup.offsets[(0, 0)] or (12, 0) in sup.offsets[(0, 0)]  # a period's lag kept
    p = SAREstimator(stabilize=True)(x)
    y = SARSynthesizer()(p, (n, n), generator=torch.Generator().manual_seed(1))

    def peak(z):
        f = torch.fft.rfft2(z - z.mean()).abs()[0, 0]
        f[0, 0] = 0
        t1, t2 = divmod(int(f.argmax()), f.shape[-1])
        return (min(t1, n - t1) if t2 == 0 else t1), t2  # (t1, 0) and (-t1, 0) are one frequency

    # The strongest frequency bin of the exemplar (a cosine) is the synthesis' strongest too.
    assert peak(y) == peak(x)
    # The default fixed support (10 nearest offsets) does not reach the period.
    q = SAREstimator(stabilize=True, support_bytes=None)(x)
    assert max(abs(a) for s in q.support.offsets[(0, 0)] for a in s) < 8


def test_ill_posed_input_names_the_plane_and_the_cause():
    # A colour plane that is (up to rounding) a smooth function of another: with per-component
    # band gains (or none) its variance cannot be reached by the fitted filter's colour coupling
    # with any positive noise.
    x = real_texture("coffee", "blur", size=96)
    for opts in ({"band_form": "gains"}, {"band_limit": False}):
        with pytest.raises(UnstableModelError, match=r"image 0 plane \d: the variance cannot be calibrated"):
            SAREstimator(**opts)(x)
        p = SAREstimator(stabilize=True, **opts)(x)  # documented shrink instead
        assert float(p.shrink) < 1 and p.info["shrunk_to_calibrate"] == [True]
        assert p.info["calibration_error"][0] < 1e-9
    # The default colour matrix factor calibrates each plane by one amplitude in its rows: always
    # feasible, no shrink.
    p = SAREstimator()(x)
    assert float(p.shrink) == 1 and "shrunk_to_calibrate" not in p.info
    assert p.info["calibration_error"][0] < 1e-9


def test_selected_support_stays_within_its_byte_budget():
    x = real_texture("immunohistochemistry", "native", size=64)
    sup = select_support(x, max_bytes=1300)
    assert 4 * sup.num_terms + len(sup.to_json()) <= 1300
    assert sup == select_support(x, max_bytes=1300)  # deterministic
    with pytest.raises(ValueError, match="constant"):
        select_support(torch.full((1, 3, 32, 32), 0.5))
    assert isinstance(sup, Support)


def test_a_shrink_to_the_region_edge_leaves_no_spectral_line(monkeypatch):
    # A 2x upsampled crop has no power at the Nyquist frequency; the LS fit crosses a unit root
    # there and a shrink that stopped at the region's edge (|det Λ| = 10 tol) left a line holding
    # most of the variance: 16-draw std 0.42x and a spectral spread of 1 frequency. The spread
    # guard (sar.SPREAD_FRACTION) shrinks on until the density is not far more concentrated than
    # the crop's periodogram.
    from torchbtf.models import sar

    x = real_texture("chelsea", "upsample2", size=192)

    def fit_and_draw():  # Gaussian draws: a line shows as their scatter (random-phase draws have its power)
        r, p = _std_ratio(SAREstimator(stabilize=True), SARSynthesizer(noise_kind="gaussian"), x, seeds=16)
        n = sar._spread(sar._inverse_power(p.coef.double(), p.support, (192, 192)), p.sigma2, (192, 192))
        return r, p, n

    r, p, n = fit_and_draw()
    z = sar.periodic_component(x - x.mean((-2, -1), keepdim=True))
    assert float(p.shrink[0]) < 1
    assert float((n / sar._data_spread(z)).min()) > 0.25, n
    assert float((r - 1).abs().max()) < 0.1, r
    monkeypatch.setattr(sar, "SPREAD_FRACTION", 0.0)  # the guards off: the line is back
    monkeypatch.setattr(sar, "SHRINK_DET", 1e-6)
    r, p, n = fit_and_draw()
    # (calibrated on the 192² lattice, the line's Gaussian draws have a Rayleigh amplitude: their
    # mean std is sqrt(π)/2 = 0.89x of the variance's root; 0.42x when calibrated on 128²)
    assert float(n.max()) < 2 and float(r.min()) < 0.9, (n, r)


def test_the_shrunk_fits_variance_does_not_depend_on_the_output_size(monkeypatch):
    # chelsea jpeg at 192²: the LS fit leaves the stationary region; a shrink to |det Λ| = 1e-6 on
    # the check grid left a zero of det Λ just off most grids' frequencies: the density's variance
    # (exact on the calibration grid) was 1.24 / 9.3x the crop's at 192² / 384². The shrink stops
    # at sar.SHRINK_DET = 1e-3 instead.
    from torchbtf.models import sar
    from torchbtf.models.spectral import half_weights

    x = real_texture("chelsea", "jpeg", size=192)
    target = (x - x.mean((-2, -1), keepdim=True)).pow(2).mean((-2, -1)).flatten()

    def variance(p, n):
        F = sar.sar_filter(p, (n, n), torch.complex128, 0.0)
        P = (F.abs() ** 2).sum(2) * half_weights(n, F.device)
        P[..., 0, 0] = 0
        return P.sum((-2, -1)).flatten() / (n * n) / target

    p = SAREstimator(stabilize=True)(x)
    assert float(p.shrink[0]) < 1
    for n in (192, 384):
        assert float((variance(p, n) - 1).abs().max()) < 0.05, (n, variance(p, n))
    monkeypatch.setattr(sar, "SHRINK_DET", 1e-6)
    assert float(variance(SAREstimator(stabilize=True)(x), 384).max()) > 2


def test_a_near_unit_root_car_fit_leaves_no_spectral_line(monkeypatch):
    # The Bayesian CAR fit of a 2x upsampled grass crop has a recursion spectral radius 1.0006 and
    # det B_t near 0 at the low frequency (6, 11)/192; the radius guard's shrink (to 0.999) kept a
    # line there holding 93% of the variance (spread 1.1 frequencies against the crop's 215): the
    # draws' std scattered with cv 0.30 over seeds. The SAR's spread guard (sar.SPREAD_FRACTION)
    # shrinks on until the density is not far more concentrated than the crop's periodogram.
    from torchbtf.models import car, sar

    x = real_texture("grass", "upsample2", size=192, dtype=torch.float32)

    def fit_and_draw():
        p = CAREstimator(stabilize=True)(x)
        # Gaussian draws: a line shows as their scatter (random-phase draws have its power exactly).
        syn = CARSynthesizer(noise_kind="gaussian")
        ys = torch.cat([syn(p, (192, 192), generator=torch.Generator().manual_seed(s)) for s in range(8)])
        r = ys.double().std(dim=(-2, -1))[:, 0] / x.double().std()
        n = car._density_spread(p.coef.double(), p.noise_cov.double(), p.support, (192, 192))
        return r, p, n

    r, p, n = fit_and_draw()
    z = sar.periodic_component(x - x.mean((-2, -1), keepdim=True))
    assert float(p.shrink[0]) < 0.995
    assert float((n / sar._data_spread(z)).min()) > 0.25, n
    assert float(r.std() / r.mean()) < 0.1 and abs(float(r.mean()) - 1) < 0.1, r
    monkeypatch.setattr(sar, "SPREAD_FRACTION", 0.0)  # the guard off: the line is back
    r, p, n = fit_and_draw()
    assert float(n.max()) < 2 and float(r.std() / r.mean()) > 0.2, (n, r)


def test_random_phase_draws_have_the_calibrated_variance_in_every_draw():
    # The synthesizers' default noise is random-phase (spectral.white_spectrum(kind="phase")):
    # each draw's periodogram is the model's density, so a grey crop's fit (SAR, and ms3 whose
    # finest level it is) draws the crop's variance exactly in every draw at the crop's size.
    # Gaussian draws of the same fits scatter: a blurred crop's power sits in few frequencies.
    from torchbtf import MultiscaleModel, factor_model

    x = real_texture("gravel", "blur", 64, dtype=torch.float64)
    for model in (factor_model("sar", stabilize=True), MultiscaleModel(levels=3, factor="sar", stabilize=True)):
        p = model.fit(x)
        r = torch.stack([model.sample(p, (64, 64), generator=torch.Generator().manual_seed(s)).std() for s in range(6)])
        torch.testing.assert_close(r / x.std(), torch.ones(6, dtype=torch.float64), atol=1e-6, rtol=0)
    gauss = factor_model("sar", synthesizer_options={"noise_kind": "gaussian"}, stabilize=True)
    p = gauss.fit(x)
    r = torch.stack([gauss.sample(p, (64, 64), generator=torch.Generator().manual_seed(s)).std() for s in range(6)])
    assert float((r / x.std() - 1).abs().max()) > 0.03


def test_a_crop_above_128_is_calibrated_on_its_own_lattice(monkeypatch):
    # The variance was calibrated on a 128² lattice for larger crops; a blurred 192² hubble crop's
    # density has peaks between that lattice's frequencies and its draws at the crop's size had
    # 0.86-0.90x the crop's std (4 draws; 0.88-0.91x over 32). It is now calibrated on the
    # crop's own lattice (up to sar.CALIBRATION_MAX).
    from torchbtf.models import sar

    x = real_texture("hubble_deep_field", "blur", size=192, dtype=torch.float32)

    def ratio():
        r, _ = _std_ratio(SAREstimator(stabilize=True), SARSynthesizer(), x, seeds=4)
        return r

    r = ratio()
    assert float((r - 1).abs().max()) < 0.05, r
    monkeypatch.setattr(sar, "CALIBRATION_MAX", 128)
    assert float(ratio().min()) < 0.9


def test_colour_random_phase_draws_have_each_planes_variance_in_every_draw(monkeypatch):
    # A colour filter mixes the planes' noises: with random phases the cross terms of one draw
    # left a plane of a blurred coffee crop (variance in few frequencies) at 0.89x the std over
    # 4 draws. Each plane's draw is scaled to its expected power (spectral.match_plane_power):
    # the SAR's and ms3's draws have each plane's variance exactly.
    from torchbtf import MultiscaleModel, factor_model
    from torchbtf.models import sar

    x = real_texture("coffee", "blur", 96, dtype=torch.float32)
    sx = x.double().std((-2, -1)).flatten()
    for model in (factor_model("sar", stabilize=True), MultiscaleModel(levels=3, factor="sar", stabilize=True)):
        p = model.fit(x)
        r = torch.stack([model.sample(p, (96, 96), generator=torch.Generator().manual_seed(s)).double().std((-2, -1))
                         .flatten() for s in range(4)]) / sx
        torch.testing.assert_close(r, torch.ones_like(r), atol=1e-4, rtol=0)
    monkeypatch.setattr(sar, "plane_power", lambda F, W, rings=False: None)  # without the match: a few % off per draw
    model = factor_model("sar", stabilize=True)
    p = model.fit(x)
    r = torch.stack([model.sample(p, (96, 96), generator=torch.Generator().manual_seed(s)).double().std((-2, -1))
                     .flatten() for s in range(4)]) / sx
    assert float((r - 1).abs().max()) > 0.05


def _shaded_cheek():
    # A crop that is not one of benchmarks/real_textures.py's: chelsea's cheek, 72x90, JPEG 60.
    # Shaded: its std is 1.3-1.4x its Moisan periodic component's (the smooth part).
    import io

    import numpy as np
    import skimage.data
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(skimage.data.chelsea()[192:280, 32:138]).save(buf, format="JPEG", quality=60)
    img = np.asarray(Image.open(io.BytesIO(buf.getvalue())))[8:80, 8:98]
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].float() / 255


def test_a_shaded_crops_smooth_part_goes_to_the_lowest_ring_and_each_draw_keeps_its_rings(monkeypatch):
    # The crop's variance is matched; its smooth part is put where it costs the least ring-dB
    # (spectral.optimal_smooth_share: here nearly all in the lowest ring) and every random-phase
    # draw keeps each plane's ring powers (match_plane_power per ring). Measured: 0.90 dB to the
    # exemplar; the earlier default (half of it there, one scalar per plane and draw) 1.13 dB;
    # nearly all there with one scalar per plane 1.92 dB (a draw's scatter in the lowest ring
    # moved its other rings); none of it there (all spread by the calibration) 3.24 dB.
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.models import sar

    x = _shaded_cheek()

    def spec(est):
        p, syn = est(x), SARSynthesizer()
        ys = [syn(p, x.shape[-2:], generator=torch.Generator().manual_seed(s)) for s in range(4)]
        r = torch.stack([y.double().std((-2, -1)) for y in ys]).mean(0) / x.double().std((-2, -1))
        assert float((r - 1).abs().max()) < 0.02, r
        return float(torch.stack([power_spectrum_distance(y.clamp(0, 1), x) for y in ys]).mean()), p

    d, p = spec(SAREstimator(stabilize=True))
    assert min(p.info["band_smooth_share"]) > 0.8
    assert d < 1.2, d
    assert spec(SAREstimator(stabilize=True, band_smooth_share=0.0))[0] > d + 1.0
    per_plane = sar.plane_power
    monkeypatch.setattr(sar, "plane_power", lambda F, W, rings=False: per_plane(F, W))  # one scalar per plane
    assert spec(SAREstimator(stabilize=True))[0] > d + 0.3
