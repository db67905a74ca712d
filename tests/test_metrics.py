"""Tests of torchbtf.metrics: texture distances and the fidelity report."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.color import lab_to_rgb, rgb_to_linear_rgb
from scipy.stats import wasserstein_distance

from torchbtf import metrics
from torchbtf.metrics import (
    FidelityReport,
    delta_e_mean,
    fidelity_report,
    histogram_w1,
    power_spectrum_distance,
    radial_power_spectrum,
    texture_distance,
)
from torchbtf.segment import to_lab


def _field(n: int, size: tuple[int, int], corr: float, gen: torch.Generator, amp: float = 0.12) -> torch.Tensor:
    """``n`` draws of a smooth stationary colour random field (sRGB in [0, 1]).

    White noise filtered by a Gaussian of correlation length ``corr`` pixels on the torus,
    unit variance per plane, planes mixed so they correlate, around a brown mean colour.
    """
    h, w = size
    noise = torch.randn(n, 3, h, w, generator=gen, dtype=torch.float64)
    fy = torch.fft.fftfreq(h, dtype=torch.float64)[:, None]
    fx = torch.fft.fftfreq(w, dtype=torch.float64)[None, :]
    filt = torch.exp(-(fy**2 + fx**2) * (corr * torch.pi) ** 2)
    f = torch.fft.ifft2(torch.fft.fft2(noise) * filt).real
    f = f / f.std(dim=(-2, -1), keepdim=True)
    mix = torch.tensor([[1.0, 0.3, 0.1], [0.3, 1.0, 0.3], [0.1, 0.3, 1.0]], dtype=torch.float64) / 1.4
    f = torch.einsum("ij,njhw->nihw", mix, f)
    mean = torch.tensor([0.5, 0.4, 0.3], dtype=torch.float64).view(1, 3, 1, 1)
    return (mean + amp * f).clamp(0, 1).float()


def _lab_patch(lab: tuple[float, float, float], size: int = 8, clip: bool = True) -> torch.Tensor:
    """A constant sRGB image of the given Lab colour."""
    return lab_to_rgb(torch.tensor(lab, dtype=torch.float64).view(3, 1, 1).expand(3, size, size), clip=clip)


# ----------------------------------------------------------------------------- distances


def test_same_texture_is_zero_independent_draws_small_different_fields_large() -> None:
    g = torch.Generator().manual_seed(0)
    a = _field(6, (64, 64), 3.0, g)
    same = _field(6, (64, 64), 3.0, g)  # independent draws of the same field
    rough = _field(6, (64, 64), 8.0, g)  # other correlation length
    faint = _field(6, (64, 64), 3.0, g, amp=0.06)  # half the contrast
    d0 = texture_distance(a, a)
    for k in ("spectrum_db", "histogram_w1", "delta_e"):
        assert d0[k].shape == (6,) and d0[k].abs().max().item() < 1e-6
    d_same = texture_distance(a, same)
    d_rough = texture_distance(a, rough)
    d_faint = texture_distance(a, faint)
    # Measured (seed 0): same field 1.3-2.2 dB, other correlation 14-17 dB, half contrast 5-7 dB.
    assert d_same["spectrum_db"].max().item() < 3.5
    assert d_rough["spectrum_db"].min().item() > 10.0
    assert d_faint["spectrum_db"].min().item() > 4.5
    assert d_faint["spectrum_db"].median().item() == pytest.approx(6.0, abs=1.0)  # 1/2 amplitude = 6 dB
    # Value distributions: same field W1 1-3 Lab units, half contrast about 4.
    assert d_same["histogram_w1"].median().item() < 2.5
    assert d_faint["histogram_w1"].min().item() > 3.5
    # Larger images have less sampling noise in the spectrum.
    big_a, big_b = _field(2, (256, 256), 3.0, g), _field(2, (256, 256), 3.0, g)
    assert power_spectrum_distance(big_a, big_b).max().item() < 1.0


def test_power_spectrum_sizes_may_differ_and_circular_shift_invariance() -> None:
    g = torch.Generator().manual_seed(1)
    a = _field(4, (64, 64), 3.0, g)
    b = _field(4, (128, 96), 3.0, g)  # the same field, other size and aspect
    assert power_spectrum_distance(a, b).max().item() < 3.5
    shifted = torch.roll(a, shifts=(5, 17), dims=(-2, -1))
    assert power_spectrum_distance(a, shifted, window="none").max().item() < 1e-9
    assert power_spectrum_distance(a, shifted, window="hann").max().item() < 3.5
    # White noise: a flat spectrum at the variance, whatever the size (a density).
    white = torch.randn(1, 3, 48, 80, generator=g, dtype=torch.float64)
    lab_var = 4.0  # the L channel of grey noise of std 2 Lab units
    grey = lab_to_rgb(torch.cat([50 + 2 * white[:, :1], torch.zeros_like(white[:, :2])], dim=1))
    prof = radial_power_spectrum(grey, 8, window="none")
    assert prof.shape == (1, 3, 8)
    # Each ring within 1.5 dB (the lowest ring holds only a few frequencies), all within 0.5.
    np.testing.assert_allclose(prof[0, 0].numpy(), 10 * np.log10(lab_var), atol=1.5)
    assert prof[0, 0].mean().item() == pytest.approx(10 * np.log10(lab_var), abs=0.5)
    assert prof[0, 1:].max().item() < -55.0  # a = b = 0: only the 1e-6 floor (-60 dB) and rounding


def test_periodic_border_treatment_ignores_non_periodic_borders() -> None:
    # A measured image is not periodic: a brightness ramp across it puts a seam at the
    # border that the plain periodogram sees as strong power along the axes.
    g = torch.Generator().manual_seed(11)
    a, b = _field(4, (64, 64), 3.0, g), _field(4, (64, 64), 3.0, g)
    measured = (a + torch.linspace(-0.08, 0.08, 64).view(1, 1, 1, 64)).clamp(0, 1)
    # Measured (seed 11): periodic 1.0-1.4 dB (as without the ramp), plain periodogram 15-17 dB.
    assert power_spectrum_distance(measured, b).max().item() < 2.5
    assert power_spectrum_distance(measured, b, window="hann").max().item() < 4.0
    assert power_spectrum_distance(measured, b, window="none").min().item() > 10.0


def test_histogram_w1_shift_and_exactness() -> None:
    # A constant L = 40 image against L = 50: W1 = 10 in L, 0 in a and b.
    a, b = _lab_patch((40.0, 0.0, 0.0)), _lab_patch((50.0, 0.0, 0.0), size=12)
    w = histogram_w1(a, b, per_channel=True)
    np.testing.assert_allclose(w.numpy(), [10.0, 0.0, 0.0], atol=2e-3)
    assert float(histogram_w1(a, b)) == pytest.approx(10.0 / 3, abs=1e-3)
    # A texture shifted by a constant in Lab (L + 7, b - 3) is W1 = (7, 0, 3) per channel.
    g = torch.Generator().manual_seed(2)
    lab = torch.stack([50 + 5 * torch.randn(16, 16, generator=g), 3 * torch.randn(16, 16, generator=g),
                       10 + 3 * torch.randn(16, 16, generator=g)]).double()
    x = lab_to_rgb(lab, clip=False)
    y = lab_to_rgb(lab + torch.tensor([7.0, 0.0, -3.0], dtype=torch.float64).view(3, 1, 1), clip=False)
    np.testing.assert_allclose(histogram_w1(x, y, per_channel=True).numpy(), [7.0, 0.0, 3.0], atol=1e-3)
    # Exact for different sample sizes: equals scipy's W1 of the Lab values.
    p = torch.rand(2, 3, 10, 13, generator=g)
    q = torch.rand(1, 3, 7, 9, generator=g) * 0.8
    ours = histogram_w1(p, q, per_channel=True)
    assert ours.shape == (2, 3)
    lp, lq = to_lab(p).double().flatten(-2), to_lab(q).double().flatten(-2)
    for i in range(2):
        for c in range(3):
            ref = wasserstein_distance(lp[i, c].numpy(), lq[0, c].numpy())
            assert ours[i, c].item() == pytest.approx(ref, rel=1e-5, abs=1e-5)


def test_delta_e_known_colours() -> None:
    a, b = _lab_patch((50.0, 0.0, 0.0)), _lab_patch((50.0, 3.0, 4.0))
    assert float(delta_e_mean(a, b)) == pytest.approx(5.0, abs=1e-3)
    # CIEDE2000 reference pairs (Sharma, Wu & Dalal 2005, table 1: pairs 1 and 17).
    p1 = _lab_patch((50.0, 2.6772, -79.7751), clip=False)
    q1 = _lab_patch((50.0, 0.0, -82.7485), clip=False)
    assert float(delta_e_mean(p1, q1, formula="ciede2000")) == pytest.approx(2.0425, abs=1e-3)
    p17, q17 = _lab_patch((50.0, 2.5, 0.0)), _lab_patch((73.0, 25.0, -18.0))
    assert float(delta_e_mean(p17, q17, formula="ciede2000")) == pytest.approx(27.1492, abs=1e-3)
    # The mean colour averages linear light: a black/white checkerboard looks like linear 0.5 grey.
    checker = ((torch.arange(8)[:, None] + torch.arange(8)[None, :]) % 2).float().expand(3, 8, 8)
    grey = torch.full((3, 8, 8), 0.5)
    assert float(delta_e_mean(checker, grey, linear=True)) < 1e-3
    srgb_grey = torch.full((3, 8, 8), 0.7353569)  # sRGB encoding of linear 0.5
    assert float(delta_e_mean(checker, srgb_grey)) < 1e-3


def test_linear_flag_matches_srgb_encoding() -> None:
    g = torch.Generator().manual_seed(3)
    a, b = _field(2, (32, 32), 2.0, g), _field(2, (32, 32), 4.0, g)
    lin_a, lin_b = rgb_to_linear_rgb(a), rgb_to_linear_rgb(b)
    d = texture_distance(a, b)
    d_lin = texture_distance(lin_a, lin_b, linear=True)
    for k in d:
        torch.testing.assert_close(d_lin[k], d[k], atol=1e-3, rtol=1e-3)
    # uint8 input is 8-bit sRGB.
    u8 = (a * 255).round().to(torch.uint8)
    torch.testing.assert_close(histogram_w1(u8, b), histogram_w1(u8.float() / 255, b))


def test_shapes_broadcasting_and_grey() -> None:
    g = torch.Generator().manual_seed(4)
    a = torch.rand(5, 3, 16, 16, generator=g)
    b = torch.rand(1, 3, 20, 16, generator=g)
    for fn in (power_spectrum_distance, histogram_w1):
        assert fn(a, b).shape == (5,)
        assert fn(a, b, per_channel=True).shape == (5, 3)
        assert fn(a[0], b[0]).shape == ()
        torch.testing.assert_close(fn(a, b)[2], fn(a[2], b[0]))
    assert delta_e_mean(a, b).shape == (5,) and delta_e_mean(a[0], b[0]).shape == ()
    grey = a[:, :1]
    assert histogram_w1(grey, b[:, :1], per_channel=True).shape == (5, 1)
    # Grey images compare on L only, which equals L of the equal-RGB colour.
    torch.testing.assert_close(
        histogram_w1(grey, b[:, :1]), histogram_w1(grey.expand(-1, 3, -1, -1), b[:, :1].expand(-1, 3, -1, -1), per_channel=True)[:, 0]
    )
    assert histogram_w1(a.double(), b.double()).dtype == torch.float64
    assert histogram_w1(a, b).dtype == torch.float32


def test_metric_errors() -> None:
    a = torch.rand(2, 3, 8, 8)
    with pytest.raises(TypeError, match="torch.Tensor"):
        histogram_w1(a.numpy(), a)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\) or \(C, H, W\)"):
        histogram_w1(a[None], a)
    with pytest.raises(ValueError, match="1 or 3 channels"):
        power_spectrum_distance(a[:, :2], a[:, :2])
    with pytest.raises(ValueError, match="same channels"):
        histogram_w1(a, a[:, :1])
    with pytest.raises(ValueError, match="batch sizes"):
        delta_e_mean(a, torch.rand(3, 3, 8, 8))
    bad = a.clone()
    bad[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN or infinite"):
        histogram_w1(bad, a)
    with pytest.raises(TypeError, match="uint8 or floating"):
        histogram_w1(a.long(), a)
    with pytest.raises(ValueError, match="n_bins"):
        power_spectrum_distance(a, a, n_bins=5)
    with pytest.raises(ValueError, match="window"):
        power_spectrum_distance(a, a, window="kaiser")
    with pytest.raises(ValueError, match="formula"):
        delta_e_mean(a, a, formula="cie94")
    with pytest.raises(ValueError, match="at least 2x2"):
        histogram_w1(a[..., :1], a[..., :1])


# ----------------------------------------------------------------------------- fidelity report


class _FakeBTF:
    """A BTF-like object: 3 views x 4 lights of independent draws of one field."""

    def __init__(self, images: torch.Tensor, encoding: str = "srgb") -> None:
        self.images = images
        self.shape = tuple(images.shape)
        self.encoding = encoding
        self.view_angles = torch.tensor([[0.0, 0.0], [30.0, 60.0], [60.0, 300.0]], dtype=torch.float64)
        self.light_angles = torch.tensor([[0.0, 0.0], [15.0, 0.0], [45.0, 90.0], [75.0, 345.0]], dtype=torch.float64)

    def get(self, v: int, l: int, linear: bool = True) -> torch.Tensor:
        assert linear is False  # the report must compare encoded values
        return self.images[v, l]


class _EchoModel:
    """Returns the measured image of the nearest pair: a perfect model."""

    def __init__(self, btf: _FakeBTF) -> None:
        self.btf = btf
        self.calls: list[tuple[float, float, float, float, tuple[int, int]]] = []

    def synthesize(self, theta_i, phi_i, theta_v, phi_v, size, generator=None):
        self.calls.append((theta_i, phi_i, theta_v, phi_v, size))
        v = int((self.btf.view_angles[:, 0] == theta_v).nonzero()[0])
        l = int((self.btf.light_angles[:, 0] == theta_i).nonzero()[0])
        return self.btf.images[v, l]


class _FieldModel:
    """Synthesizes a new draw of a field (correlation length ``corr``) at the requested size."""

    def __init__(self, corr: float) -> None:
        self.corr = corr

    def synthesize(self, theta_i, phi_i, theta_v, phi_v, size, generator=None):
        return _field(1, size, self.corr, generator)[0]


def test_fidelity_report_perfect_fake_and_wrong_models() -> None:
    g = torch.Generator().manual_seed(5)
    btf = _FakeBTF(_field(12, (48, 48), 3.0, g).view(3, 4, 3, 48, 48))
    echo = _EchoModel(btf)
    rep = fidelity_report(echo, btf, pairs=[(0, 1), (2, 3), (1, 0)])
    assert isinstance(rep, FidelityReport) and len(rep.rows) == 3 and rep.size == (48, 48)
    assert [(r.v, r.l) for r in rep.rows] == [(0, 1), (2, 3), (1, 0)]
    assert (rep.rows[1].theta_i, rep.rows[1].phi_i, rep.rows[1].theta_v, rep.rows[1].phi_v) == (75.0, 345.0, 60.0, 300.0)
    assert echo.calls[1] == (75.0, 345.0, 60.0, 300.0, (48, 48))
    for k in ("spectrum_db", "histogram_w1", "delta_e"):
        assert rep.median[k] == pytest.approx(0.0, abs=1e-6)
        assert rep.column(k).shape == (3,)
    # New draws of the right field at another size: small; of another field: large spectra.
    good = fidelity_report(_FieldModel(3.0), btf, size=(64, 64), generator=torch.Generator().manual_seed(0))
    bad = fidelity_report(_FieldModel(9.0), btf, size=(64, 64), generator=torch.Generator().manual_seed(0))
    assert len(good.rows) == 12  # n_pairs=16 > 12 pairs: all of them
    assert good.median["spectrum_db"] < 3.5
    assert bad.median["spectrum_db"] > 10.0
    assert good.median["spectrum_db"] == pytest.approx(float(good.column("spectrum_db").median()), abs=2.0)
    text = str(good)
    assert "median" in text and "spec[dB]" in text and len(text.splitlines()) == 12 + 3
    # Pairs drawn from the generator: reproducible, distinct, n_pairs of them.
    r1 = fidelity_report(echo, btf, n_pairs=5, generator=torch.Generator().manual_seed(7))
    r2 = fidelity_report(echo, btf, n_pairs=5, generator=torch.Generator().manual_seed(7))
    pairs = [(r.v, r.l) for r in r1.rows]
    assert pairs == [(r.v, r.l) for r in r2.rows] and len(set(pairs)) == 5


def test_fidelity_report_with_real_btf_container() -> None:
    data = pytest.importorskip("torchbtf.data")
    g = torch.Generator().manual_seed(6)
    imgs = (_field(4, (32, 32), 2.0, g) * 255).round().to(torch.uint8).view(2, 2, 3, 32, 32)
    a = data.sampling.ubo81()[:2]
    btf = data.BTF(imgs, a, a)

    class Echo:
        def synthesize(self, theta_i, phi_i, theta_v, phi_v, size, generator=None):
            v, l = btf.nearest(theta_i, phi_i, theta_v, phi_v)
            return btf.get(int(v), int(l), linear=False)

    rep = fidelity_report(Echo(), btf)
    assert len(rep.rows) == 4 and max(rep.median.values()) < 1e-6


def test_fidelity_report_errors() -> None:
    g = torch.Generator().manual_seed(8)
    btf = _FakeBTF(_field(12, (16, 16), 2.0, g).view(3, 4, 3, 16, 16))
    with pytest.raises(TypeError, match="synthesize"):
        fidelity_report(object(), btf)
    with pytest.raises(TypeError, match="missing"):
        fidelity_report(_FieldModel(2.0), object())
    with pytest.raises(ValueError, match="out of range"):
        fidelity_report(_FieldModel(2.0), btf, pairs=[(3, 0)])
    with pytest.raises(ValueError, match=r"\(P, 2\)"):
        fidelity_report(_FieldModel(2.0), btf, pairs=[[0, 1, 2]])
    with pytest.raises(TypeError, match="integer"):
        fidelity_report(_FieldModel(2.0), btf, pairs=[[0.0, 1.0]])
    with pytest.raises(ValueError, match="size"):
        fidelity_report(_FieldModel(2.0), btf, size=(16,))

    class WrongSize:
        def synthesize(self, theta_i, phi_i, theta_v, phi_v, size, generator=None):
            return torch.zeros(3, 8, 8)

    with pytest.raises(ValueError, match="must return"):
        fidelity_report(WrongSize(), btf, pairs=[(0, 0)])
    with pytest.raises(ValueError, match="n_pairs"):
        fidelity_report(_FieldModel(2.0), btf, n_pairs=0)


def test_module_exports() -> None:
    for name in metrics.__all__:
        assert hasattr(metrics, name)
