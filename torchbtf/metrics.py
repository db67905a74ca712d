"""Texture-statistics distances for random-field syntheses, and a model fidelity report.

A synthesized random field is never pixel-equal to the measured image, so the distances
compare statistics: the radially averaged power spectrum (second-order, translation
invariant), the value distributions (first-order) and the mean colour, all in CIE Lab.

Inputs are image tensors ``(B, C, H, W)`` or ``(C, H, W)`` with C = 3 (RGB) or 1 (grey),
sRGB-encoded in [0, 1] by default (uint8 is read as 8-bit sRGB), or linear RGB with
``linear=True``. The two arguments may differ in size (H, W) and broadcast over the batch
(equal B, or one of them B = 1). Results have shape ``(B,)`` (``()`` for two single images),
or ``(B, C')`` per Lab channel with ``per_channel=True``.

Example
-------
>>> import torch
>>> from torchbtf import metrics
>>> g = torch.Generator().manual_seed(0)
>>> a = torch.rand(3, 32, 32, generator=g)
>>> d = metrics.texture_distance(a, a)
>>> sorted(d), [round(float(v), 6) for v in d.values()]
(['delta_e', 'histogram_w1', 'spectrum_db'], [0.0, 0.0, 0.0])
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field
from typing import Any

import torch
from kornia.color import linear_rgb_to_rgb, rgb_to_lab, rgb_to_linear_rgb

from torchbtf.segment import to_lab

__all__ = [
    "FidelityReport",
    "FidelityRow",
    "delta_e_mean",
    "fidelity_report",
    "histogram_w1",
    "power_spectrum_distance",
    "radial_power_spectrum",
    "texture_distance",
]

# Floor of the power spectrum in Lab units^2 (a standard deviation of 1e-3 Lab units): keeps
# the log finite for flat images without affecting any visible texture.
_POWER_FLOOR = 1e-6
_WINDOWS = ("periodic", "hann", "none")


# --------------------------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------------------------


def _batch(x: Any, name: str) -> tuple[torch.Tensor, bool]:
    """(B, C, H, W) view of x and whether x was a single (C, H, W) image."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() not in (3, 4):
        raise ValueError(f"{name} must be (B, C, H, W) or (C, H, W), got shape {tuple(x.shape)}")
    if x.shape[-3] not in (1, 3):
        raise ValueError(f"{name} must have 1 or 3 channels, got shape {tuple(x.shape)}")
    if x.shape[-1] < 2 or x.shape[-2] < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got shape {tuple(x.shape)}")
    if x.dtype != torch.uint8 and not x.is_floating_point():
        raise TypeError(f"{name} must be uint8 or floating point, got dtype {x.dtype}")
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    single = x.dim() == 3
    return (x.unsqueeze(0) if single else x), single


def _pair(a: Any, b: Any) -> tuple[torch.Tensor, torch.Tensor, bool]:
    a4, sa = _batch(a, "a")
    b4, sb = _batch(b, "b")
    if a4.shape[1] != b4.shape[1]:
        raise ValueError(f"a and b must have the same channels, got {tuple(a4.shape)} and {tuple(b4.shape)}")
    if a4.shape[0] != b4.shape[0] and 1 not in (a4.shape[0], b4.shape[0]):
        raise ValueError(f"batch sizes must match or be 1, got {a4.shape[0]} and {b4.shape[0]}")
    if a4.device != b4.device:
        raise ValueError(f"a and b are on different devices: {a4.device} and {b4.device}")
    return a4, b4, sa and sb


def _lab64(x: torch.Tensor, linear: bool) -> torch.Tensor:
    """Lab in float64 (statistics below are sums over many pixels)."""
    return to_lab(x, linear=linear).double()


def _finish(d: torch.Tensor, per_channel: bool, single: bool, dtype: torch.dtype) -> torch.Tensor:
    out = d if per_channel else d.mean(dim=-1)
    out = out.to(dtype)
    return out[0] if single else out


def _out_dtype(a: torch.Tensor, b: torch.Tensor) -> torch.dtype:
    for x in (a, b):
        if x.is_floating_point():
            return torch.float64 if x.dtype == torch.float64 else torch.float32
    return torch.float32


# --------------------------------------------------------------------------------------------
# Power spectrum
# --------------------------------------------------------------------------------------------


def _periodic_component(u: torch.Tensor) -> torch.Tensor:
    """Periodic part of Moisan's periodic + smooth decomposition, over the last two dims.

    The smooth part s solves a Poisson equation driven by the jumps across the image
    borders; ``u - s`` tiles without seams, so its spectrum has no cross artefact from the
    borders. s is smooth (its energy sits at the lowest frequencies) and small for a field
    that is already periodic. L. Moisan, "Periodic plus smooth image decomposition",
    J. Math. Imaging Vis. 39, 2011.
    """
    h, w = u.shape[-2:]
    v = torch.zeros_like(u)
    row_jump = u[..., -1, :] - u[..., 0, :]
    col_jump = u[..., :, -1] - u[..., :, 0]
    v[..., 0, :] += row_jump
    v[..., -1, :] -= row_jump
    v[..., :, 0] += col_jump
    v[..., :, -1] -= col_jump
    q = torch.arange(h, dtype=u.dtype, device=u.device).view(h, 1)
    r = torch.arange(w, dtype=u.dtype, device=u.device).view(1, w)
    denom = 2 * torch.cos(2 * math.pi * q / h) + 2 * torch.cos(2 * math.pi * r / w) - 4
    denom[0, 0] = 1.0  # the DC of s is free; set to 0 below
    s_hat = torch.fft.fft2(v) / denom
    s_hat[..., 0, 0] = 0
    return u - torch.fft.ifft2(s_hat).real


def radial_power_spectrum(
    images: torch.Tensor, n_bins: int, *, linear: bool = False, window: str = "periodic"
) -> torch.Tensor:
    """Radially averaged power spectrum of each Lab channel, in dB.

    Per channel: remove the border discontinuities (``window="periodic"``, default: the
    periodic component of Moisan's periodic + smooth decomposition, so the non-periodic
    borders of a measured image add no spurious cross to the spectrum, with less variance
    than a window; ``"hann"``: a separable Hann window; ``"none"``: the plain periodogram,
    which alone is exactly invariant to circular shifts), subtract the mean,
    take ``|fft2|^2 / sum(window^2)`` (a density: white noise of variance s^2 gives s^2 at
    every frequency, whatever the image size), and average it over ``n_bins`` rings of
    equal width of the radial frequency ``|f|`` in (0, 0.5] cycles per pixel (the DC term and
    the corners beyond the Nyquist circle are left out). Returned as
    ``10 log10(power + 1e-6)``.

    Parameters
    ----------
    images : torch.Tensor
        ``(B, C, H, W)`` or ``(C, H, W)``; encoding as in the module docstring.
    n_bins : int
        Number of rings; at most ``min(H, W) // 2`` so that no ring is empty.
    linear : bool
        Images are linear RGB.
    window : {"periodic", "hann", "none"}
        Border treatment (default "periodic", see above).

    Returns
    -------
    torch.Tensor
        float64 ``(B, C', n_bins)`` (``(C', n_bins)`` for one image), C' = 3 Lab channels
        (1 for grey).

    Shape:
        ``(B, C, H, W) -> (B, C', n_bins)``.

    Example
    -------
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> radial_power_spectrum(torch.rand(2, 3, 32, 32, generator=g), 8).shape
    torch.Size([2, 3, 8])
    """
    x, single = _batch(images, "images")
    h, w = x.shape[-2:]
    if not isinstance(n_bins, int) or isinstance(n_bins, bool) or not 1 <= n_bins <= min(h, w) // 2:
        raise ValueError(f"n_bins must be an int in [1, {min(h, w) // 2}] for {h}x{w} images, got {n_bins!r}")
    if window not in _WINDOWS:
        raise ValueError(f"window must be one of {_WINDOWS}, got {window!r}")
    lab = _lab64(x, linear)
    dev = lab.device
    if window == "periodic":
        lab = _periodic_component(lab)
    if window == "hann":
        win = torch.outer(
            torch.hann_window(h, periodic=False, dtype=torch.float64, device=dev),
            torch.hann_window(w, periodic=False, dtype=torch.float64, device=dev),
        )
        if h < 3 or w < 3:  # a 2-point Hann window is all zeros
            win = torch.ones(h, w, dtype=torch.float64, device=dev)
    else:
        win = torch.ones(h, w, dtype=torch.float64, device=dev)
    mean = (lab * win).sum(dim=(-2, -1), keepdim=True) / win.sum()
    spec = torch.fft.fft2((lab - mean) * win)
    power = (spec.real**2 + spec.imag**2) / (win**2).sum()
    fy = torch.fft.fftfreq(h, dtype=torch.float64, device=dev)
    fx = torch.fft.fftfreq(w, dtype=torch.float64, device=dev)
    radius = torch.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2).flatten()
    keep = (radius > 0) & (radius <= 0.5)
    ring = (torch.ceil(radius[keep] / 0.5 * n_bins) - 1).long().clamp_(0, n_bins - 1)
    flat = power.flatten(-2)[..., keep]
    sums = flat.new_zeros(*flat.shape[:-1], n_bins).index_add_(-1, ring, flat)
    counts = torch.bincount(ring, minlength=n_bins).to(sums.dtype)
    profile = 10.0 * torch.log10(sums / counts + _POWER_FLOOR)
    return profile[0] if single else profile


def power_spectrum_distance(
    a: torch.Tensor,
    b: torch.Tensor,
    *,
    linear: bool = False,
    n_bins: int | None = None,
    window: str = "periodic",
    per_channel: bool = False,
) -> torch.Tensor:
    """RMS difference of the radially averaged log power spectra, per Lab channel, in dB.

    Both images are reduced to :func:`radial_power_spectrum` profiles on the same normalised
    frequency rings, so the distance does not depend on where a texture is cropped (it
    compares spectra, not pixels; exactly invariant to circular shifts with
    ``window="none"``) and the sizes may differ.
    0 for the same image; for two independent draws of one random field it is the
    periodogram's sampling noise (measured: 1-2 dB for 64x64 smooth Gaussian fields); a
    different correlation structure or contrast gives more (half the amplitude: 6 dB).

    Parameters
    ----------
    a, b : torch.Tensor
        ``(B, C, H, W)`` or ``(C, H, W)``.
    linear : bool
        Images are linear RGB.
    n_bins : int or None
        Rings; default ``min(16, min side // 4)`` over both images (at least 1).
    window : {"periodic", "hann", "none"}
        Border treatment before the FFT (see :func:`radial_power_spectrum`).
    per_channel : bool
        Return the L, a, b distances separately instead of their mean.

    Returns
    -------
    torch.Tensor
        ``(B,)`` or ``(B, C')`` with ``per_channel``; ``()`` / ``(C',)`` for two single images.

    Shape:
        ``(B, C, H, W), (B, C, H', W') -> (B,)``.

    Example
    -------
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.rand(3, 64, 64, generator=g)
    >>> float(power_spectrum_distance(x, x))
    0.0
    """
    a4, b4, single = _pair(a, b)
    side = min(*a4.shape[-2:], *b4.shape[-2:])
    if n_bins is None:
        n_bins = max(1, min(16, side // 4))
    pa = radial_power_spectrum(a4, n_bins, linear=linear, window=window)
    pb = radial_power_spectrum(b4, n_bins, linear=linear, window=window)
    d = torch.sqrt(((pa - pb) ** 2).mean(dim=-1))
    return _finish(d, per_channel, single, _out_dtype(a4, b4))


# --------------------------------------------------------------------------------------------
# Value distributions
# --------------------------------------------------------------------------------------------


def histogram_w1(
    a: torch.Tensor, b: torch.Tensor, *, linear: bool = False, per_channel: bool = False
) -> torch.Tensor:
    """Wasserstein-1 distance between the pixel-value distributions of each Lab channel.

    Exact for the two empirical distributions: ``W1 = integral_0^1 |Qa(q) - Qb(q)| dq``
    with Qa, Qb the (piecewise constant) quantile functions, i.e. the sorted values, integrated
    over the union of both sets of breakpoints (so images of different sizes compare
    exactly). In Lab units: an image shifted by a constant ``c`` in L has distance ``|c|``
    in L. Independent of pixel positions.

    Parameters
    ----------
    a, b : torch.Tensor
        ``(B, C, H, W)`` or ``(C, H, W)``.
    linear : bool
        Images are linear RGB.
    per_channel : bool
        Return the L, a, b distances separately instead of their mean.

    Returns
    -------
    torch.Tensor
        ``(B,)`` or ``(B, C')``; ``()`` / ``(C',)`` for two single images.

    Shape:
        ``(B, C, H, W), (B, C, H', W') -> (B,)``.

    Example
    -------
    >>> import torch
    >>> from kornia.color import lab_to_rgb
    >>> grey = lambda L: lab_to_rgb(torch.tensor([L, 0.0, 0.0]).view(3, 1, 1).expand(3, 8, 8))
    >>> round(float(histogram_w1(grey(40.0), grey(50.0), per_channel=True)[0]), 3)
    10.0
    """
    a4, b4, single = _pair(a, b)
    sa = _lab64(a4, linear).flatten(-2).sort(dim=-1).values  # (Ba, C', Na)
    sb = _lab64(b4, linear).flatten(-2).sort(dim=-1).values
    na, nb = sa.shape[-1], sb.shape[-1]
    dev = sa.device
    if na == nb:
        d = (sa - sb).abs().mean(dim=-1)
    else:
        # Breakpoints of both quantile functions; on each interval both are constant.
        levels = torch.cat(
            [
                torch.arange(1, na + 1, dtype=torch.float64, device=dev) / na,
                torch.arange(1, nb + 1, dtype=torch.float64, device=dev) / nb,
            ]
        ).sort().values
        width = torch.diff(levels, prepend=levels.new_zeros(1))
        mid = levels - 0.5 * width
        ia = torch.floor(mid * na).long().clamp_(0, na - 1)
        ib = torch.floor(mid * nb).long().clamp_(0, nb - 1)
        d = ((sa[..., ia] - sb[..., ib]).abs() * width).sum(dim=-1)
    return _finish(d, per_channel, single, _out_dtype(a4, b4))


# --------------------------------------------------------------------------------------------
# Mean colour
# --------------------------------------------------------------------------------------------


def _mean_lab(x: torch.Tensor, linear: bool) -> torch.Tensor:
    """Lab of the mean *linear* colour of each image (what the texture looks like from afar)."""
    v = x.float() / 255.0 if x.dtype == torch.uint8 else x.double()
    grey = v.shape[1] == 1
    if grey:
        v = v.expand(-1, 3, -1, -1)
    lin = v.clamp(min=0.0) if linear else rgb_to_linear_rgb(v.double())
    mean = lin.double().mean(dim=(-2, -1), keepdim=True)
    lab = rgb_to_lab(linear_rgb_to_rgb(mean)).flatten(1)  # (B, 3)
    return lab


def delta_e_mean(
    a: torch.Tensor, b: torch.Tensor, *, linear: bool = False, formula: str = "cie76"
) -> torch.Tensor:
    """CIELAB colour difference ΔE between the mean colours of the images.

    The mean colour is the mean of the *linear* RGB values (the colour of the texture seen
    from afar), converted to Lab (D65). ``formula="cie76"`` (default) is the Euclidean
    distance in Lab; ``"ciede2000"`` uses scikit-image's ``deltaE_ciede2000``. About 1 is
    a just-noticeable difference; 2.3 is a common JND estimate for CIE76.

    Parameters
    ----------
    a, b : torch.Tensor
        ``(B, C, H, W)`` or ``(C, H, W)``.
    linear : bool
        Images are linear RGB.
    formula : {"cie76", "ciede2000"}
        The ΔE formula.

    Returns
    -------
    torch.Tensor
        ``(B,)``; ``()`` for two single images.

    Shape:
        ``(B, C, H, W), (B, C, H', W') -> (B,)``.

    Example
    -------
    >>> import torch
    >>> from kornia.color import lab_to_rgb
    >>> patch = lambda *lab: lab_to_rgb(torch.tensor(lab).view(3, 1, 1).expand(3, 4, 4))
    >>> round(float(delta_e_mean(patch(50.0, 0.0, 0.0), patch(50.0, 3.0, 4.0))), 2)
    5.0
    """
    if formula not in ("cie76", "ciede2000"):
        raise ValueError(f"formula must be 'cie76' or 'ciede2000', got {formula!r}")
    a4, b4, single = _pair(a, b)
    la, lb = torch.broadcast_tensors(_mean_lab(a4, linear), _mean_lab(b4, linear))
    if formula == "cie76":
        d = torch.linalg.vector_norm(la - lb, dim=-1)
    else:
        from skimage.color import deltaE_ciede2000

        d = torch.as_tensor(
            deltaE_ciede2000(la.cpu().numpy(), lb.cpu().numpy(), channel_axis=-1), device=la.device
        )
    d = d.to(_out_dtype(a4, b4))
    return d[0] if single else d


def texture_distance(
    a: torch.Tensor, b: torch.Tensor, *, linear: bool = False, n_bins: int | None = None
) -> dict[str, torch.Tensor]:
    """All three distances at once.

    Returns
    -------
    dict
        ``{"spectrum_db": power_spectrum_distance, "histogram_w1": histogram_w1,
        "delta_e": delta_e_mean}``, each ``(B,)`` (``()`` for two single images).

    Shape:
        ``(B, C, H, W), (B, C, H', W') -> {name: (B,)}``.

    Example
    -------
    >>> import torch
    >>> d = texture_distance(torch.zeros(2, 3, 16, 16), torch.zeros(2, 3, 16, 16))
    >>> {k: v.tolist() for k, v in d.items()}
    {'spectrum_db': [0.0, 0.0], 'histogram_w1': [0.0, 0.0], 'delta_e': [0.0, 0.0]}
    """
    return {
        "spectrum_db": power_spectrum_distance(a, b, linear=linear, n_bins=n_bins),
        "histogram_w1": histogram_w1(a, b, linear=linear),
        "delta_e": delta_e_mean(a, b, linear=linear),
    }


# --------------------------------------------------------------------------------------------
# Fidelity report
# --------------------------------------------------------------------------------------------

_METRICS = ("spectrum_db", "histogram_w1", "delta_e")


@dataclass(frozen=True)
class FidelityRow:
    """One measured (view, light) pair compared with the model's synthesis."""

    v: int
    l: int  # light index (the BTF's name for it)
    theta_i: float
    phi_i: float
    theta_v: float
    phi_v: float
    spectrum_db: float
    histogram_w1: float
    delta_e: float


@dataclass(frozen=True)
class FidelityReport:
    """Result of :func:`fidelity_report`.

    Attributes
    ----------
    rows : tuple of FidelityRow
        One row per compared pair, in the order of ``pairs``.
    median : dict
        Median over the rows of each distance (``spectrum_db``, ``histogram_w1``, ``delta_e``).
    size : tuple of int
        The synthesis size (H, W).
    """

    rows: tuple[FidelityRow, ...]
    median: dict[str, float] = field(default_factory=dict)
    size: tuple[int, int] = (0, 0)

    def column(self, name: str) -> torch.Tensor:
        """float64 ``(P,)`` values of one distance over the rows."""
        if name not in _METRICS:
            raise ValueError(f"unknown metric {name!r}; one of {_METRICS}")
        return torch.tensor([getattr(r, name) for r in self.rows], dtype=torch.float64)

    def __str__(self) -> str:
        head = f"{'v':>4} {'l':>4} {'th_i':>6} {'ph_i':>6} {'th_v':>6} {'ph_v':>6} {'spec[dB]':>9} {'W1[Lab]':>8} {'dE':>7}"
        lines = [f"fidelity report: {len(self.rows)} pairs, synthesis {self.size[0]}x{self.size[1]}", head]
        for r in self.rows:
            lines.append(
                f"{r.v:>4} {r.l:>4} {r.theta_i:>6.1f} {r.phi_i:>6.1f} {r.theta_v:>6.1f} {r.phi_v:>6.1f} "
                f"{r.spectrum_db:>9.3f} {r.histogram_w1:>8.3f} {r.delta_e:>7.3f}"
            )
        m = self.median
        lines.append(
            f"{'median':>39} {m.get('spectrum_db', math.nan):>9.3f} "
            f"{m.get('histogram_w1', math.nan):>8.3f} {m.get('delta_e', math.nan):>7.3f}"
        )
        return "\n".join(lines)


def _pairs_tensor(pairs: Any, num_v: int, num_l: int) -> torch.Tensor:
    p = torch.as_tensor(pairs)
    if p.dim() == 1 and p.numel() == 2:
        p = p.view(1, 2)
    if p.dim() != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"pairs must be (P, 2) [v, l] indices with P >= 1, got shape {tuple(p.shape)}")
    if p.is_floating_point() or p.dtype == torch.bool:
        raise TypeError(f"pairs must be integer indices, got dtype {p.dtype}")
    p = p.long().cpu()
    bad = (p[:, 0] < 0) | (p[:, 0] >= num_v) | (p[:, 1] < 0) | (p[:, 1] >= num_l)
    if bad.any():
        raise ValueError(f"pairs out of range for {num_v} views x {num_l} lights: {p[bad].tolist()}")
    return p


def fidelity_report(
    model: Any,
    btf: Any,
    pairs: Any = None,
    size: tuple[int, int] | None = None,
    generator: torch.Generator | None = None,
    *,
    n_pairs: int = 16,
    n_bins: int | None = None,
) -> FidelityReport:
    """Compare measured BTF images with the model's syntheses for the same directions.

    For each pair, ``model.synthesize(theta_i, phi_i, theta_v, phi_v, size=size,
    generator=generator)`` (angles of ``btf.light_angles[l]`` and ``btf.view_angles[v]``, in
    degrees, as floats) must return a ``(C, H, W)`` image in the BTF's float encoding (sRGB
    in [0, 1] for an sRGB BTF, linear for a linear one); it is compared with
    ``btf.get(v, l, linear=False)`` by :func:`texture_distance`.

    Parameters
    ----------
    model : object
        Anything with the ``synthesize`` method above.
    btf : BTF
        The measurement.
    pairs : (P, 2) int tensor or sequence of (v, l), optional
        The pairs to compare. Default: ``n_pairs`` distinct pairs drawn with ``generator``
        (all pairs if the BTF has fewer).
    size : (H, W), optional
        Synthesis size; default the BTF's image size. The distances do not need equal sizes.
    generator : torch.Generator or None
        For drawing pairs and passed on to every synthesis.
    n_pairs : int
        Number of pairs drawn when ``pairs`` is None (default 16).
    n_bins : int or None
        Rings of the spectrum distance (see :func:`power_spectrum_distance`).

    Returns
    -------
    FidelityReport
        Per-pair rows, medians, and a printable table (``print(report)``).

    Shape:
        BTF ``(V, L, C, H, W)``, pairs ``(P, 2)`` -> ``P`` rows.

    Example
    -------
    >>> import torch
    >>> class Flat:  # stand-in model: a constant mid-grey image
    ...     def synthesize(self, theta_i, phi_i, theta_v, phi_v, size, generator=None):
    ...         return torch.full((3, *size), 0.5)
    >>> class Tiny:  # stand-in BTF: 1 view x 2 lights of mid grey
    ...     shape = (1, 2, 3, 8, 8); encoding = "srgb"
    ...     view_angles = torch.zeros(1, 2, dtype=torch.float64)
    ...     light_angles = torch.tensor([[0.0, 0.0], [45.0, 90.0]], dtype=torch.float64)
    ...     def get(self, v, l, linear=True):
    ...         return torch.full((3, 8, 8), 0.5)
    >>> report = fidelity_report(Flat(), Tiny())
    >>> len(report.rows), report.median["delta_e"]
    (2, 0.0)
    """
    synth = getattr(model, "synthesize", None)
    if not callable(synth):
        raise TypeError(f"model must have a callable synthesize(...), got {type(model).__name__}")
    for attr in ("shape", "get", "view_angles", "light_angles"):
        if not hasattr(btf, attr):
            raise TypeError(f"btf must be a BTF (missing {attr!r}), got {type(btf).__name__}")
    num_v, num_l, _, height, width = (int(s) for s in btf.shape)
    encoding = getattr(btf, "encoding", "srgb")
    if encoding not in ("srgb", "linear"):
        raise ValueError(f"BTF encoding must be 'srgb' or 'linear', got {encoding!r}")
    if size is None:
        size = (height, width)
    try:
        if isinstance(size, (str, bytes)) or len(size) != 2 or any(isinstance(s, bool) for s in size):
            raise TypeError
        size = (operator.index(size[0]), operator.index(size[1]))
    except TypeError:
        raise ValueError(f"size must be (H, W) ints >= 2, got {size!r}") from None
    if min(size) < 2:
        raise ValueError(f"size must be (H, W) ints >= 2, got {size!r}")
    if pairs is None:
        if not isinstance(n_pairs, int) or isinstance(n_pairs, bool) or n_pairs < 1:
            raise ValueError(f"n_pairs must be a positive int, got {n_pairs!r}")
        total = num_v * num_l
        device = generator.device if generator is not None else "cpu"
        flat = torch.randperm(total, generator=generator, device=device)[: min(n_pairs, total)].cpu().sort().values
        p = torch.stack([flat // num_l, flat % num_l], dim=1)
    else:
        p = _pairs_tensor(pairs, num_v, num_l)

    measured, synthesized = [], []
    for v, l in p.tolist():  # one model call per pair: a small sample, not per-pixel work
        th_i, ph_i = (float(x) for x in btf.light_angles[l])
        th_v, ph_v = (float(x) for x in btf.view_angles[v])
        img = synth(th_i, ph_i, th_v, ph_v, size=size, generator=generator)
        ref = btf.get(v, l, linear=False)
        if not isinstance(img, torch.Tensor) or img.dim() != 3 or tuple(img.shape[-2:]) != size:
            shape = tuple(img.shape) if isinstance(img, torch.Tensor) else type(img).__name__
            raise ValueError(f"model.synthesize must return a (C, {size[0]}, {size[1]}) tensor, got {shape}")
        if img.shape[0] != ref.shape[0]:
            raise ValueError(f"synthesis has {img.shape[0]} channels, the BTF {ref.shape[0]}")
        measured.append(ref)
        synthesized.append(img.to(ref.device))
    d = texture_distance(
        torch.stack(measured), torch.stack(synthesized), linear=encoding == "linear", n_bins=n_bins
    )
    vals = {k: d[k].double().cpu() for k in _METRICS}
    rows = []
    for i, (v, l) in enumerate(p.tolist()):
        th_i, ph_i = (float(x) for x in btf.light_angles[l])
        th_v, ph_v = (float(x) for x in btf.view_angles[v])
        rows.append(FidelityRow(v, l, th_i, ph_i, th_v, ph_v, *(float(vals[k][i]) for k in _METRICS)))
    # torch.median of an even count takes the lower middle; use the usual mean of the two.
    median = {k: float(vals[k].quantile(0.5)) for k in _METRICS}
    return FidelityReport(rows=tuple(rows), median=median, size=size)
