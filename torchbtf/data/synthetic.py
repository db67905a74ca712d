"""A physically based synthetic BTF with known ground truth.

A periodic height field (a leather/stone-like cell relief, a fractal random field and optional
Gaussian bumps) carries an albedo texture and a reflectance model (Lambertian plus a GGX
specular lobe). Every (view, light) image is rendered with cast shadows (a per-light shadow
map ray-marched over the height field) and parallax/occlusion for oblique views (each
rectified pixel shows the surface point where the camera ray through it first meets the
relief). It is the library's default BTF when no measured one is at hand.

Frame and units follow ``docs/CONVENTIONS.md``: x = image column (right), y = up the image
(decreasing row), z = out of the surface; heights in pixels; ``p = dh/dcol``,
``q = -dh/drow``, ``n ∝ (-p, -q, 1)``. Gradients are spectral (exact on the torus), so
Frankot-Chellappa integration of ``truth.normals`` gives back ``truth.height`` (up to its mean).

Photometric ground truth: with ``shadows=False, specular=0`` and ``encoding="linear"``, every
image of a view at theta_v = 0 (or of every view when ``parallax=False``) is exactly
``albedo * max(0, n · l)`` per pixel with ``truth.normals`` and ``truth.albedo``.

Appearance groups (for segmentation tests): ``groups=G`` renders each (view, light) pair with
one of G distinct materials (own albedo hue, specular strength and roughness on the same
relief); ``truth.groups`` is the ``(V, L)`` label table that clustering should recover. See
:func:`synthetic_btf_groups`.

Example
-------
>>> from torchbtf.data import synthetic_btf, sampling
>>> btf, truth = synthetic_btf(sampling.ubo81()[:10], size=32, seed=1)
>>> btf.shape, truth.normals.shape
((10, 10, 3, 32, 32), torch.Size([3, 32, 32]))
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from . import sampling as _sampling
from .btf import BTF, linear_to_srgb, srgb_to_linear

__all__ = [
    "SyntheticTruth",
    "height_gradients",
    "normals_from_height",
    "parallax_coordinates",
    "render_btf",
    "synthetic_albedo",
    "synthetic_btf",
    "synthetic_btf_groups",
    "synthetic_height",
]


@dataclass(frozen=True)
class SyntheticTruth:
    """Ground truth of a synthetic BTF (float32, CONVENTIONS.md frame and units).

    Attributes
    ----------
    height : torch.Tensor
        ``(H, W)`` heights in pixels, zero mean.
    normals : torch.Tensor
        ``(3, H, W)`` unit normals ``(nx, ny, nz)`` of ``height``.
    albedo : torch.Tensor
        ``(C, H, W)`` linear diffuse albedo (of group 0 when there are groups).
    specular : float
        Specular strength of group 0 (0 = Lambertian).
    roughness : float
        GGX roughness of group 0 (alpha = roughness**2).
    view_angles, light_angles : torch.Tensor
        ``(V, 2)`` / ``(L, 2)`` float64 degrees of the rendering.
    groups : torch.Tensor or None
        ``(V, L)`` LongTensor, material group of every pair (None without groups).
    group_albedo : torch.Tensor or None
        ``(G, C, H, W)`` albedo of each group.
    group_specular, group_roughness : torch.Tensor or None
        ``(G,)`` float32 per-group specular strength and roughness.
    params : dict
        The generation settings (seed, relief, shadows, ...).
    """

    height: torch.Tensor
    normals: torch.Tensor
    albedo: torch.Tensor
    specular: float
    roughness: float
    view_angles: torch.Tensor
    light_angles: torch.Tensor
    groups: torch.Tensor | None = None
    group_albedo: torch.Tensor | None = None
    group_specular: torch.Tensor | None = None
    group_roughness: torch.Tensor | None = None
    params: dict = field(default_factory=dict)

    @property
    def num_groups(self) -> int:
        """Number of appearance groups (1 without groups)."""
        return 1 if self.group_albedo is None else int(self.group_albedo.shape[0])

    def shading(self, light_angles: torch.Tensor | None = None) -> torch.Tensor:
        """Lambertian ground truth ``albedo * max(0, n · l)``: ``(L, C, H, W)`` float32.

        This is what a ``shadows=False, specular=0, encoding="linear"`` rendering shows at a
        theta_v = 0 view (and at every view with ``parallax=False``).
        """
        la = self.light_angles if light_angles is None else torch.as_tensor(light_angles, dtype=torch.float64)
        lv = _sampling.to_vectors(la).to(device=self.normals.device, dtype=torch.float32)
        cos = torch.einsum("lk,khw->lhw", lv, self.normals).clamp(min=0.0)
        return self.albedo.unsqueeze(0) * cos.unsqueeze(1)


# --------------------------------------------------------------------------- spectral tools
def _freqs(h: int, w: int, device: torch.device, zero_nyquist: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Angular frequencies along rows and columns.

    For derivatives the Nyquist bin is zeroed (its derivative is not real); filters need the
    true frequency there (``zero_nyquist=False``), or they would pass a checkerboard.
    """
    fr = 2 * math.pi * torch.fft.fftfreq(h, device=device, dtype=torch.float64)
    fc = 2 * math.pi * torch.fft.fftfreq(w, device=device, dtype=torch.float64)
    if zero_nyquist and h % 2 == 0:
        fr[h // 2] = 0.0
    if zero_nyquist and w % 2 == 0:
        fc[w // 2] = 0.0
    return fr.view(-1, 1), fc.view(1, -1)


def height_gradients(height: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Spectral gradients ``p = dh/dcol`` and ``q = dh/dy = -dh/drow`` of a periodic height field.

    Parameters
    ----------
    height : torch.Tensor
        ``(H, W)`` heights in pixels.

    Returns
    -------
    (p, q) : tuple of torch.Tensor
        ``(H, W)`` each, float64 computation, returned in the dtype of ``height``.

    Shape:
        ``(H, W) -> (H, W), (H, W)``.

    Example
    -------
    >>> x = torch.arange(16, dtype=torch.float64)
    >>> h = torch.sin(2 * math.pi * x / 16).expand(16, 16)
    >>> p, q = height_gradients(h)
    >>> round(float(p[0, 0]), 6), round(float(q.abs().max()), 6)
    (0.392699, 0.0)
    """
    if height.ndim != 2:
        raise ValueError(f"height must have shape (H, W), got {tuple(height.shape)}")
    dtype = height.dtype if height.is_floating_point() else torch.float32
    H, W = height.shape
    fr, fc = _freqs(H, W, height.device)
    Z = torch.fft.fft2(height.to(torch.float64))
    p = torch.fft.ifft2(1j * fc * Z).real
    q = -torch.fft.ifft2(1j * fr * Z).real
    return p.to(dtype), q.to(dtype)


def normals_from_height(height: torch.Tensor) -> torch.Tensor:
    """Unit normals ``n ∝ (-p, -q, 1)`` of a periodic height field (spectral gradients).

    Parameters
    ----------
    height : torch.Tensor
        ``(H, W)`` heights in pixels.

    Returns
    -------
    torch.Tensor
        ``(3, H, W)`` normals ``(nx, ny, nz)``, dtype of ``height`` (float32 for integers).

    Shape:
        ``(H, W) -> (3, H, W)``.

    Example
    -------
    >>> normals_from_height(torch.zeros(4, 4))[:, 0, 0].tolist()
    [0.0, 0.0, 1.0]
    """
    p, q = height_gradients(height)
    # "+ 0.0" turns the -0.0 of flat regions into 0.0.
    n = torch.stack([-p.double() + 0.0, -q.double() + 0.0, torch.ones_like(p, dtype=torch.float64)])
    n = n / torch.linalg.vector_norm(n, dim=0, keepdim=True)
    return n.to(p.dtype)


def _lowpass(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Periodic Gaussian blur (in the Fourier domain) of an ``(H, W)`` float64 field."""
    if sigma <= 0:
        return x
    H, W = x.shape
    fr, fc = _freqs(H, W, x.device, zero_nyquist=False)
    g = torch.exp(-0.5 * sigma**2 * (fr**2 + fc**2))
    return torch.fft.ifft2(torch.fft.fft2(x) * g).real


def _fractal_noise(h: int, w: int, beta: float, cutoff: float, gen: torch.Generator) -> torch.Tensor:
    """Zero-mean unit-variance periodic random field with spectrum ~ (f^2 + f0^2)^(-beta/2)."""
    white = torch.randn(h, w, generator=gen, dtype=torch.float64)
    fr, fc = _freqs(h, w, torch.device("cpu"), zero_nyquist=False)
    f2 = (fr**2 + fc**2) / (2 * math.pi) ** 2
    amp = (f2 + (1.0 / cutoff) ** 2) ** (-beta / 4)
    x = torch.fft.ifft2(torch.fft.fft2(white) * amp).real
    x = x - x.mean()
    return x / x.std().clamp(min=1e-12)


def _cells(h: int, w: int, cell_size: float, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Periodic Worley cells: ``(F2 - F1)`` border distance and the cell id of every pixel."""
    n = max(2, round(h * w / cell_size**2))
    pts = torch.rand(n, 2, generator=gen, dtype=torch.float64).numpy() * np.array([h, w])
    pts = np.minimum(pts, np.array([h, w]) - 1e-9)  # cKDTree's box is half-open
    tree = cKDTree(pts, boxsize=[h, w])  # periodic topology: a torus, as every model here
    rr, cc = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    d, idx = tree.query(np.stack([rr.ravel(), cc.ravel()], 1), k=2)
    border = torch.from_numpy((d[:, 1] - d[:, 0]).reshape(h, w))
    ids = torch.from_numpy(idx[:, 0].reshape(h, w).astype(np.int64))
    return border, ids


def _size_hw(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, bool):
        raise TypeError("size must be an int or (H, W)")
    if isinstance(size, int):
        hw = (size, size)
    else:
        hw = tuple(int(s) for s in size)
        if len(hw) != 2:
            raise ValueError(f"size must be an int or (H, W), got {size!r}")
    if min(hw) < 4:
        raise ValueError(f"size must be at least 4 pixels, got {hw}")
    return hw  # type: ignore[return-value]


def _generator(seed: int, generator: torch.Generator | None) -> torch.Generator:
    if generator is not None:
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        return generator
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {seed!r}")
    return torch.Generator().manual_seed(seed)


def synthetic_height(
    size: int | Sequence[int] = 64,
    seed: int = 0,
    *,
    relief: float = 4.0,
    cell_size: float = 11.0,
    groove: float = 2.5,
    noise: float = 0.25,
    bumps: int = 0,
    bump_radius: float = 5.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A periodic leather/stone-like height field in pixels.

    Raised rounded cells separated by grooves (periodic Worley cells), plus a fractal random
    field and optional Gaussian bumps, band-limited, zero mean, scaled to peak-to-peak
    ``relief`` pixels.

    Parameters
    ----------
    size : int or (H, W)
        Field size in pixels.
    seed : int
        Seed used when ``generator`` is None.
    relief : float
        Peak-to-peak height in pixels (0 = flat).
    cell_size : float
        Mean cell diameter in pixels (0 = no cells).
    groove : float
        Width of the grooves between cells in pixels.
    noise : float
        Weight of the fractal random field relative to the cells (fine grain).
    bumps : int
        Number of extra Gaussian bumps of radius ``bump_radius``.
    generator : torch.Generator, optional
        Random source (CPU); overrides ``seed``.

    Returns
    -------
    torch.Tensor
        ``(H, W)`` float64 heights.

    Shape:
        output ``(H, W)``.

    Example
    -------
    >>> h = synthetic_height(32, seed=3, relief=2.0)
    >>> round(float(h.max() - h.min()), 6), abs(float(h.mean())) < 1e-12
    (2.0, True)
    """
    H, W = _size_hw(size)
    gen = _generator(seed, generator)
    if relief < 0 or not math.isfinite(relief):
        raise ValueError(f"relief must be finite and >= 0, got {relief}")
    if relief == 0:
        return torch.zeros(H, W, dtype=torch.float64)
    h = torch.zeros(H, W, dtype=torch.float64)
    if cell_size > 0:
        border, ids = _cells(H, W, cell_size, gen)
        t = (border / max(groove, 1e-6)).clamp(0.0, 1.0)
        dome = t * t * (3 - 2 * t)  # smoothstep: rounded cell tops, V-shaped grooves
        level = torch.rand(int(ids.max()) + 1, generator=gen, dtype=torch.float64)
        h = h + dome * (0.75 + 0.5 * level[ids])  # cells of slightly different heights
    if noise > 0:
        h = h + noise * _fractal_noise(H, W, beta=3.0, cutoff=max(H, W) / 4, gen=gen)
    if bumps > 0:
        c = torch.rand(bumps, 2, generator=gen, dtype=torch.float64) * torch.tensor([H, W])
        rr = torch.arange(H, dtype=torch.float64).view(1, -1, 1)
        cc = torch.arange(W, dtype=torch.float64).view(1, 1, -1)
        dr = (rr - c[:, 0].view(-1, 1, 1) + H / 2) % H - H / 2  # torus distances
        dc = (cc - c[:, 1].view(-1, 1, 1) + W / 2) % W - W / 2
        h = h + torch.exp(-(dr**2 + dc**2) / (2 * bump_radius**2)).sum(0)
    h = _lowpass(h, 0.8)  # band-limit so spectral normals are smooth and shading is stable
    h = h - h.mean()
    ptp = float(h.max() - h.min())
    if ptp < 1e-12:
        return torch.zeros(H, W, dtype=torch.float64)
    return h * (relief / ptp)


def synthetic_albedo(
    height: torch.Tensor,
    seed: int = 0,
    *,
    channels: int = 3,
    color: Sequence[float] | None = None,
    variation: float = 0.25,
    cell_size: float = 11.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A coloured linear albedo texture matching a height field (darker grooves, mottled cells).

    Parameters
    ----------
    height : torch.Tensor
        ``(H, W)`` heights (the grooves are its low parts).
    seed : int
        Seed used when ``generator`` is None.
    channels : int
        Number of spectral planes C.
    color : sequence of float, optional
        Mean linear albedo per channel (length C); default a leather brown for C = 3, grey
        levels otherwise.
    variation : float
        Relative strength of the texture's mottling.
    cell_size : float
        Scale in pixels of the mottling.
    generator : torch.Generator, optional
        Random source (CPU); overrides ``seed``.

    Returns
    -------
    torch.Tensor
        ``(C, H, W)`` float64 albedo in ``[0.01, 0.95]``.

    Shape:
        ``(H, W) -> (C, H, W)``.

    Example
    -------
    >>> a = synthetic_albedo(synthetic_height(16), channels=3)
    >>> a.shape, bool(a.min() > 0)
    (torch.Size([3, 16, 16]), True)
    """
    if height.ndim != 2:
        raise ValueError(f"height must have shape (H, W), got {tuple(height.shape)}")
    if isinstance(channels, bool) or not isinstance(channels, int) or channels < 1:
        raise ValueError(f"channels must be a positive int, got {channels!r}")
    gen = _generator(seed, generator)
    H, W = height.shape
    h = height.detach().to("cpu", torch.float64)
    if color is None:
        color = [0.33, 0.14, 0.06] if channels == 3 else [0.25] * channels
    col = torch.as_tensor(color, dtype=torch.float64)
    if col.shape != (channels,):
        raise ValueError(f"color must have {channels} values, got shape {tuple(col.shape)}")
    # Mottling: a smooth field shared by all channels plus a weaker per-channel one (hue shifts).
    shared = _lowpass(_fractal_noise(H, W, 2.5, max(H, W) / 2, gen), cell_size / 6)
    shared = shared / shared.std().clamp(min=1e-12)
    per = torch.stack([_fractal_noise(H, W, 2.0, cell_size, gen) for _ in range(channels)])
    fine = torch.randn(H, W, generator=gen, dtype=torch.float64)
    # Dirt in the grooves: low parts are darker, as in worn leather or stone.
    rng = float(h.max() - h.min())
    low = ((h.max() - h) / rng) if rng > 1e-12 else torch.zeros_like(h)
    shade = 1.0 - 0.45 * low**2
    tex = (1 + variation * shared) * shade * (1 + 0.04 * fine)
    a = col.view(-1, 1, 1) * tex.unsqueeze(0) * (1 + 0.3 * variation * per)
    return a.clamp(0.01, 0.95)


# --------------------------------------------------------------------------- rendering
def _sample(field: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """Bilinear periodic lookup of ``field (K, H, W)`` at float ``rows, cols`` (same shape S) -> ``(K, *S)``."""
    K, H, W = field.shape
    # Wrap the coordinates onto the torus and pad the field by one texel (circularly), so
    # grid_sample's bilinear kernel never needs a neighbour outside the padded field.
    padded = torch.cat([field, field[:, :1]], dim=1)
    padded = torch.cat([padded, padded[:, :, :1]], dim=2).unsqueeze(0)
    r = torch.remainder(rows, H)
    c = torch.remainder(cols, W)
    grid = torch.stack([c * (2.0 / W) - 1.0, r * (2.0 / H) - 1.0], dim=-1).reshape(1, 1, -1, 2)
    out = torch.nn.functional.grid_sample(padded.to(grid.dtype), grid, mode="bilinear",
                                          padding_mode="border", align_corners=True)
    return out.reshape(K, *rows.shape).to(field.dtype)


def parallax_coordinates(
    height: torch.Tensor, theta_v: float, phi_v: float, *, step: float = 0.5, refine: int = 3
) -> tuple[torch.Tensor, torch.Tensor]:
    """Texel coordinates seen by each rectified pixel of an oblique orthographic view.

    The rectified image lies in the plane z = 0 (the height field's mean). The camera ray
    through pixel ``(r, c)`` runs along the view vector; it is marched down from the top of
    the relief until it first passes below the surface, then refined by secant steps.

    Parameters
    ----------
    height : torch.Tensor
        ``(H, W)`` float heights in pixels (periodic).
    theta_v, phi_v : float
        View direction in degrees.
    step : float
        Horizontal march step in pixels.
    refine : int
        Secant refinement iterations.

    Returns
    -------
    (rows, cols) : tuple of torch.Tensor
        ``(H, W)`` float texel coordinates (not wrapped) in the dtype of ``height``.

    Shape:
        ``(H, W) -> (H, W), (H, W)``.

    Example
    -------
    >>> r, c = parallax_coordinates(torch.zeros(8, 8), 60.0, 0.0)
    >>> float((c - torch.arange(8.0)).abs().max())
    0.0
    """
    if height.ndim != 2:
        raise ValueError(f"height must have shape (H, W), got {tuple(height.shape)}")
    rr, cc = _parallax_batch(height, [float(theta_v)], [float(phi_v)], step=step, refine=refine)
    return rr[0], cc[0]


def _parallax_batch(height: torch.Tensor, thetas: Sequence[float], phis: Sequence[float],
                    step: float = 0.5, refine: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`parallax_coordinates` for B views at once: ``(B, H, W)`` rows and cols."""
    H, W = height.shape
    B = len(thetas)
    dtype = height.dtype
    dev = height.device
    rows0 = torch.arange(H, dtype=dtype, device=dev).view(1, -1, 1).expand(B, H, W)
    cols0 = torch.arange(W, dtype=dtype, device=dev).view(1, 1, -1).expand(B, H, W)
    hmax, hmin = float(height.max()), float(height.min())
    tans = [math.tan(math.radians(min(t, 89.0))) for t in thetas]
    if max(tans) < 1e-9 or hmax - hmin < 1e-12:
        return rows0.clone(), cols0.clone()
    # Moving up by dz moves the ray towards the camera by dz*tan(theta) horizontally:
    # +x is +col, +y is -row.
    dcol = torch.tensor([t * math.cos(math.radians(p)) for t, p in zip(tans, phis)], dtype=dtype, device=dev)
    drow = torch.tensor([-t * math.sin(math.radians(p)) for t, p in zip(tans, phis)], dtype=dtype, device=dev)
    dcol, drow = dcol.view(B, 1, 1), drow.view(B, 1, 1)
    field3 = height.unsqueeze(0)
    n = max(2, math.ceil((hmax - hmin) * max(tans) / step) + 1)
    z = torch.linspace(hmax, hmin, n, dtype=dtype, device=dev).view(-1, 1, 1, 1)
    d = z - _sample(field3, rows0 + z * drow, cols0 + z * dcol)[0]  # (n, B, H, W), >= 0 above
    below = d <= 0
    below[-1] = True  # z = hmin is never above the surface
    k = below.to(torch.uint8).argmax(dim=0)  # first crossing from the camera side
    k0 = (k - 1).clamp(min=0)
    za = z.view(-1)[k0]
    zb = z.view(-1)[k]
    da = d.gather(0, k0.unsqueeze(0))[0]
    db = d.gather(0, k.unsqueeze(0))[0]
    zm = za
    for _ in range(refine + 1):
        denom = da - db
        safe = denom.abs() > 1e-12
        t = torch.where(safe, da / torch.where(safe, denom, torch.ones_like(denom)), torch.zeros_like(da))
        zm = za + t.clamp(0, 1) * (zb - za)
        dm = zm - _sample(field3, rows0 + zm * drow, cols0 + zm * dcol)[0]
        above = dm > 0
        za = torch.where(above, zm, za)
        da = torch.where(above, dm, da)
        zb = torch.where(above, zb, zm)
        db = torch.where(above, db, dm)
    return rows0 + zm * drow, cols0 + zm * dcol


def _shadow_maps(height: torch.Tensor, lights: torch.Tensor, step: float = 0.5,
                 softness: float = 0.25, bias: float = 0.05) -> torch.Tensor:
    """Visibility ``(L, H, W)`` in [0, 1] of every texel towards every light (ray-marched)."""
    H, W = height.shape
    L = lights.shape[0]
    dtype, dev = height.dtype, height.device
    vis = torch.ones(L, H, W, dtype=dtype, device=dev)
    hmax, hmin = float(height.max()), float(height.min())
    if hmax - hmin < 1e-12:
        return vis
    rows0 = torch.arange(H, dtype=dtype, device=dev).view(1, -1, 1)
    cols0 = torch.arange(W, dtype=dtype, device=dev).view(1, 1, -1)
    field3 = height.unsqueeze(0)
    for j in range(L):
        theta, phi = float(lights[j, 0]), float(lights[j, 1])
        if theta < 1e-6:
            continue
        if theta >= 90.0:
            vis[j] = 0.0
            continue
        tan_t = math.tan(math.radians(theta))
        n = math.ceil((hmax - hmin) * tan_t / step)
        if n < 1:
            continue
        s = torch.arange(1, n + 1, dtype=dtype, device=dev).view(-1, 1, 1) * step
        rr = rows0 - s * math.sin(math.radians(phi))
        cc = cols0 + s * math.cos(math.radians(phi))
        excess = _sample(field3, rr.expand(n, H, W), cc.expand(n, H, W))[0] - (height.unsqueeze(0) + s / tan_t)
        # A small bias keeps bilinear interpolation error from shadowing lit convex texels.
        vis[j] = (1 - (excess.amax(0) - bias) / softness).clamp(0.0, 1.0)
    return vis


def _ggx(n_dot_h: torch.Tensor, n_dot_l: torch.Tensor, n_dot_v: torch.Tensor,
         rough: torch.Tensor) -> torch.Tensor:
    """GGX lobe ``pi * D * G / (4 n·v)``, normalised so ``specular`` compares with an albedo."""
    a2 = (rough**2) ** 2
    denom = n_dot_h**2 * (a2 - 1) + 1
    D = a2 / (math.pi * denom**2)
    k = rough**2 / 2
    G = (n_dot_l / (n_dot_l * (1 - k) + k)) * (n_dot_v / (n_dot_v * (1 - k) + k))
    return math.pi * D * G / (4 * n_dot_v.clamp(min=1e-3))


def render_btf(
    height: torch.Tensor,
    albedo: torch.Tensor,
    views: torch.Tensor,
    lights: torch.Tensor,
    *,
    specular: float | torch.Tensor = 0.15,
    roughness: float | torch.Tensor = 0.45,
    shadows: bool = True,
    parallax: bool = True,
    groups: torch.Tensor | None = None,
    encoding: str = "srgb",
    exposure: float = 1.0,
    dtype: torch.dtype = torch.float32,
    normals: torch.Tensor | None = None,
) -> torch.Tensor:
    """Render every (view, light) image of a height field with an albedo texture.

    Parameters
    ----------
    height : torch.Tensor
        ``(H, W)`` periodic heights in pixels; rendering runs on its device.
    albedo : torch.Tensor
        ``(C, H, W)`` linear albedo, or ``(G, C, H, W)`` one per material group.
    views, lights : torch.Tensor
        ``(V, 2)`` and ``(L, 2)`` (theta, phi) degrees.
    specular, roughness : float or torch.Tensor
        Specular strength and GGX roughness; ``(G,)`` tensors with groups.
    shadows : bool
        Cast shadows from the relief.
    parallax : bool
        Parallax and occlusion for oblique views (False: every view sees texel (r, c) at (r, c)).
    groups : torch.Tensor, optional
        ``(V, L)`` material group index of every pair (needs a ``(G, C, H, W)`` albedo).
    encoding : {"srgb", "linear"}
        Output: uint8 sRGB, or linear float (``dtype``).
    exposure : float
        Multiplies the linear radiance before encoding.
    dtype : torch.dtype
        float16 or float32 for linear output.
    normals : torch.Tensor, optional
        ``(3, H, W)`` normals to shade with (default: :func:`normals_from_height`).

    Returns
    -------
    torch.Tensor
        ``(V, L, C, H, W)`` uint8 (sRGB) or float (linear).

    Shape:
        ``(H, W), (C, H, W), (V, 2), (L, 2) -> (V, L, C, H, W)``.

    Example
    -------
    >>> a = _sampling.ubo81()[:4]
    >>> img = render_btf(torch.zeros(8, 8), torch.full((3, 8, 8), 0.5), a, a, encoding="linear",
    ...                  specular=0.0)
    >>> round(float(img[0, 1, 0, 0, 0]), 6)  # 0.5 * cos(15 degrees)
    0.482963
    """
    if height.ndim != 2:
        raise ValueError(f"height must have shape (H, W), got {tuple(height.shape)}")
    if encoding not in ("srgb", "linear"):
        raise ValueError(f"encoding must be 'srgb' or 'linear', got {encoding!r}")
    if dtype not in (torch.float16, torch.float32):
        raise TypeError(f"dtype must be float16 or float32, got {dtype}")
    H, W = height.shape
    dev = height.device
    work = torch.float32  # rendering precision: plenty for 8-bit or half output
    views = torch.as_tensor(views, dtype=torch.float64)
    lights = torch.as_tensor(lights, dtype=torch.float64)
    for name, a in (("views", views), ("lights", lights)):
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"{name} must have shape (N, 2), got {tuple(a.shape)}")
    V, L = views.shape[0], lights.shape[0]
    alb = albedo.to(dev, work)
    if alb.ndim == 3:
        alb = alb.unsqueeze(0)
    if alb.ndim != 4 or alb.shape[-2:] != (H, W):
        raise ValueError(f"albedo must be (C, H, W) or (G, C, H, W) with H, W = {H, W}; got {tuple(albedo.shape)}")
    G, C = alb.shape[:2]
    spec = torch.as_tensor(specular, dtype=work, device=dev).reshape(-1).expand(G).clone()
    rough = torch.as_tensor(roughness, dtype=work, device=dev).reshape(-1).expand(G).clone()
    if bool((spec < 0).any()) or bool(((rough <= 0) | (rough > 1)).any()):
        raise ValueError(f"need specular >= 0 and 0 < roughness <= 1, got {spec.tolist()}, {rough.tolist()}")
    if groups is None:
        if G != 1:
            raise ValueError("a (G, C, H, W) albedo needs a (V, L) groups table")
        groups = torch.zeros(V, L, dtype=torch.long)
    groups = torch.as_tensor(groups).to(dev, torch.long)
    if groups.shape != (V, L) or bool(((groups < 0) | (groups >= G)).any()):
        raise ValueError(f"groups must be (V, L) = {(V, L)} with values in [0, {G}), got {tuple(groups.shape)}")

    h = height.to(dev, work)
    nrm = (normals_from_height(height.to(torch.float64)) if normals is None else normals).to(dev, work)
    if nrm.shape != (3, H, W):
        raise ValueError(f"normals must have shape (3, {H}, {W}), got {tuple(nrm.shape)}")
    lv = _sampling.to_vectors(lights).to(dev, work)  # (L, 3)
    vis = _shadow_maps(h, lights) if shadows else None
    has_spec = bool((spec > 0).any())

    parts = [nrm, alb.reshape(G * C, H, W)] + ([vis] if vis is not None else [])
    stack = torch.cat(parts, dim=0)
    out_dtype = torch.uint8 if encoding == "srgb" else dtype
    out = torch.empty(V, L, C, H, W, dtype=out_dtype, device=dev)
    vvecs = _sampling.to_vectors(views).to(dev, work)  # (V, 3)
    # Several views per step: fewer, larger tensor ops (thread start-up dominates small ones).
    per_view = L * C * H * W
    chunk = max(1, min(V, 6_000_000 // max(per_view, 1)))
    for v0 in range(0, V, chunk):
        vi = list(range(v0, min(V, v0 + chunk)))
        B = len(vi)
        straight = [not parallax or math.sin(math.radians(float(views[v, 0]))) <= 1e-9 for v in vi]
        # Texels seen straight keep their exact values (ground truth); others are looked up
        # where the view ray meets the relief.
        n_s = nrm.unsqueeze(0).expand(B, 3, H, W)
        a_s = alb.unsqueeze(0).expand(B, G, C, H, W)
        vis_s = vis.unsqueeze(0).expand(B, L, H, W) if vis is not None else None
        oblique = [b for b in range(B) if not straight[b]]
        if oblique:
            rr, cc = _parallax_batch(h, [float(views[vi[b], 0]) for b in oblique],
                                     [float(views[vi[b], 1]) for b in oblique])
            st = _sample(stack, rr, cc).transpose(0, 1)  # (B', K, H, W): one lookup for all maps
            n_o = st[:, :3] / torch.linalg.vector_norm(st[:, :3], dim=1, keepdim=True).clamp(min=1e-12)
            idx = torch.tensor(oblique, device=dev)
            n_s = n_s.clone()
            n_s[idx] = n_o
            a_s = a_s.clone()
            a_s[idx] = st[:, 3:3 + G * C].reshape(-1, G, C, H, W)
            if vis_s is not None:
                vis_s = vis_s.clone()
                vis_s[idx] = st[:, 3 + G * C:]
        cos_l = torch.einsum("lk,bkhw->blhw", lv, n_s).clamp(min=0.0)  # (B, L, H, W)
        g = groups[vi]  # (B, L)
        rad = a_s[torch.arange(B, device=dev).view(-1, 1), g] * cos_l.unsqueeze(2)  # (B, L, C, H, W)
        if has_spec:
            vv = vvecs[vi]  # (B, 3)
            hv = lv.unsqueeze(0) + vv.unsqueeze(1)
            hv = hv / torch.linalg.vector_norm(hv, dim=-1, keepdim=True).clamp(min=1e-12)
            n_dot_h = torch.einsum("blk,bkhw->blhw", hv, n_s).clamp(min=0.0)
            n_dot_v = torch.einsum("bk,bkhw->bhw", vv, n_s).clamp(min=0.0).unsqueeze(1)
            lobe = _ggx(n_dot_h, cos_l, n_dot_v, rough[g].view(B, L, 1, 1))
            rad = rad + (spec[g].view(B, L, 1, 1) * lobe * cos_l).unsqueeze(2)
        if vis_s is not None:
            rad = rad * vis_s.unsqueeze(2)
        if exposure != 1.0:
            rad = rad * exposure
        if encoding == "srgb":
            out[v0:v0 + B] = torch.round(linear_to_srgb(rad) * 255.0).to(torch.uint8)
        else:
            out[v0:v0 + B] = rad.to(dtype)
    return out


def _group_materials(G: int, base_color: torch.Tensor, specular: float, roughness: float,
                     gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Distinct materials: hues spread around the colour wheel, specular and roughness spread."""
    C = base_color.shape[0]
    lum = float(base_color.mean())
    colors, specs, roughs = [], [], []
    for g in range(G):
        if g == 0:
            col = base_color
        elif C == 3:
            hue = (0.06 + g / G) % 1.0
            rgb = colorsys.hsv_to_rgb(hue, 0.7, 0.75)
            col = srgb_to_linear(torch.tensor(rgb, dtype=torch.float64))
        else:
            col = (base_color * (0.4 + 1.2 * torch.rand(C, generator=gen, dtype=torch.float64))).clamp(0.02, 0.9)
        colors.append(col if C != 3 or g == 0 else col * (max(lum, 0.05) / float(col.mean())) ** 0.5)
        if g == 0:  # group 0 is the default material
            specs.append(specular)
            roughs.append(roughness)
        else:
            specs.append(specular * (0.25 + 2.0 * (g - 1) / max(G - 2, 1)))
            roughs.append(min(1.0, max(0.15, roughness * (0.5 + 1.0 * ((g * 7) % G) / max(G - 1, 1)))))
    return torch.stack(colors), torch.tensor(specs, dtype=torch.float32), torch.tensor(roughs, dtype=torch.float32)


def synthetic_btf(
    sampling: torch.Tensor | None = None,
    size: int | Sequence[int] = 64,
    seed: int = 0,
    *,
    views: torch.Tensor | None = None,
    lights: torch.Tensor | None = None,
    channels: int = 3,
    encoding: str = "srgb",
    shadows: bool = True,
    specular: float = 0.15,
    roughness: float = 0.45,
    parallax: bool = True,
    relief: float = 4.0,
    cell_size: float = 11.0,
    noise: float = 0.25,
    bumps: int = 0,
    color: Sequence[float] | None = None,
    height: torch.Tensor | None = None,
    albedo: torch.Tensor | None = None,
    groups: int | torch.Tensor | None = None,
    exposure: float = 1.0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> tuple[BTF, SyntheticTruth]:
    """Render a synthetic BTF of a leather/stone-like material and return its ground truth.

    Parameters
    ----------
    sampling : torch.Tensor, optional
        ``(N, 2)`` (theta, phi) degrees used for both views and lights (default ``ubo81()``).
    size : int or (H, W)
        Image size.
    seed : int
        Makes everything deterministic (used when ``generator`` is None).
    views, lights : torch.Tensor, optional
        Separate ``(V, 2)`` / ``(L, 2)`` samplings (override ``sampling``).
    channels : int
        Spectral planes C.
    encoding : {"srgb", "linear"}
        uint8 sRGB images, or linear float (``dtype``) HDR images.
    shadows, parallax : bool
        Cast shadows; parallax/occlusion for oblique views.
    specular, roughness : float
        Strength (0 = Lambertian) and GGX roughness of the specular lobe.
    relief, cell_size, noise, bumps : float, float, float, int
        Height field settings (see :func:`synthetic_height`); ``relief=0`` is a flat surface.
    color : sequence of float, optional
        Mean linear albedo per channel.
    height : torch.Tensor, optional
        Your own ``(H, W)`` height field in pixels (periodic); overrides the generated one.
    albedo : torch.Tensor, optional
        Your own ``(C, H, W)`` linear albedo; overrides the generated one.
    groups : int or torch.Tensor, optional
        Appearance groups: an int G assigns every (view, light) pair at random (balanced) to one
        of G materials; a ``(V, L)`` LongTensor gives the assignment.
    exposure : float
        Linear radiance multiplier before encoding.
    dtype : torch.dtype
        float32 or float16 for linear output.
    device : torch.device or str, optional
        Where to render and keep the images (default CPU).
    generator : torch.Generator, optional
        CPU random source; overrides ``seed``.

    Returns
    -------
    (btf, truth) : tuple of BTF and SyntheticTruth

    Shape:
        btf ``(V, L, C, H, W)``; truth.height ``(H, W)``, normals ``(3, H, W)``, albedo ``(C, H, W)``.

    Example
    -------
    >>> btf, truth = synthetic_btf(_sampling.ubo81()[:5], size=16, encoding="linear",
    ...                            shadows=False, specular=0.0)
    >>> bool(torch.allclose(btf.view_stack(0), truth.shading(), atol=1e-6))
    True
    """
    gen = _generator(seed, generator)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if encoding not in ("srgb", "linear"):
        raise ValueError(f"encoding must be 'srgb' or 'linear', got {encoding!r}")
    base = _sampling.ubo81() if sampling is None else sampling
    va = torch.as_tensor(base if views is None else views, dtype=torch.float64).cpu()
    la = torch.as_tensor(base if lights is None else lights, dtype=torch.float64).cpu()
    for name, a in (("views", va), ("lights", la)):
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
            raise ValueError(f"{name} sampling must have shape (N, 2) with N >= 1, got {tuple(a.shape)}")
        if bool(((a[:, 0] < 0) | (a[:, 0] >= 90)).any()):
            raise ValueError(f"{name} sampling: theta must lie in [0, 90) degrees")
    if height is not None:
        if height.ndim != 2:
            raise ValueError(f"height must have shape (H, W), got {tuple(height.shape)}")
        h = height.detach().to("cpu", torch.float64)
        H, W = h.shape
    else:
        H, W = _size_hw(size)
        h = synthetic_height((H, W), relief=relief, cell_size=cell_size, noise=noise, bumps=bumps, generator=gen)
    if albedo is not None:
        if albedo.ndim != 3 or albedo.shape[-2:] != (H, W):
            raise ValueError(f"albedo must have shape (C, {H}, {W}), got {tuple(albedo.shape)}")
        alb = albedo.detach().to("cpu", torch.float64)
        channels = alb.shape[0]
    else:
        alb = synthetic_albedo(h, channels=channels, color=color, cell_size=cell_size, generator=gen)
    V, L = va.shape[0], la.shape[0]

    group_table = None
    g_alb = g_spec = g_rough = None
    if groups is not None:
        if isinstance(groups, torch.Tensor):
            group_table = groups.to(torch.long).cpu()
            if group_table.shape != (V, L) or bool((group_table < 0).any()):
                raise ValueError(f"groups table must be a non-negative (V, L) = {(V, L)} tensor, "
                                 f"got {tuple(group_table.shape)}")
            G = int(group_table.max()) + 1
        else:
            if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1:
                raise ValueError(f"groups must be a positive int or a (V, L) tensor, got {groups!r}")
            G = groups
            if G > V * L:
                raise ValueError(f"groups={G} exceeds the {V * L} (view, light) pairs")
            perm = torch.randperm(V * L, generator=gen)
            group_table = torch.empty(V * L, dtype=torch.long)
            group_table[perm] = torch.arange(V * L) % G  # balanced, random assignment
            group_table = group_table.view(V, L)
        mean_col = alb.mean(dim=(1, 2))
        cols, g_spec, g_rough = _group_materials(G, mean_col, specular, roughness, gen)
        pattern = alb / mean_col.view(-1, 1, 1).clamp(min=1e-6)
        g_alb = (cols.view(G, -1, 1, 1) * pattern.unsqueeze(0)).clamp(0.01, 0.95)
        g_alb[0] = alb

    normals = normals_from_height(h)
    imgs = render_btf(
        h.to(dev), (alb if g_alb is None else g_alb).to(dev), va, la,
        specular=specular if g_spec is None else g_spec,
        roughness=roughness if g_rough is None else g_rough,
        shadows=shadows, parallax=parallax, groups=group_table, encoding=encoding,
        exposure=exposure, dtype=dtype, normals=normals.to(dev),
    )
    btf = BTF(imgs, va, la, encoding, meta={"layout": "synthetic", "seed": seed})
    f32 = {"device": dev, "dtype": torch.float32}
    truth = SyntheticTruth(
        height=h.to(**f32),
        normals=normals.to(**f32),
        albedo=alb.to(**f32),
        specular=float(specular if g_spec is None else g_spec[0]),
        roughness=float(roughness if g_rough is None else g_rough[0]),
        view_angles=va.to(dev),
        light_angles=la.to(dev),
        groups=None if group_table is None else group_table.to(dev),
        group_albedo=None if g_alb is None else g_alb.to(**f32),
        group_specular=None if g_spec is None else g_spec.to(dev),
        group_roughness=None if g_rough is None else g_rough.to(dev),
        params={"seed": seed, "size": (H, W), "channels": channels, "encoding": encoding, "shadows": shadows,
                "specular": specular, "roughness": roughness, "parallax": parallax, "relief": relief,
                "cell_size": cell_size, "noise": noise, "bumps": bumps, "exposure": exposure,
                "custom_height": height is not None, "custom_albedo": albedo is not None},
    )
    return btf, truth


def synthetic_btf_groups(
    num_groups: int = 4,
    sampling: torch.Tensor | None = None,
    size: int | Sequence[int] = 64,
    seed: int = 0,
    **kwargs: Any,
) -> tuple[BTF, SyntheticTruth]:
    """A synthetic BTF whose (view, light) pairs fall into ``num_groups`` known appearance groups.

    Each pair is rendered (balanced, at random by ``seed``) with one of ``num_groups``
    materials on the same relief: group 0 is the default material, the others have their own
    albedo hue, specular strength and roughness. ``truth.groups`` (``(V, L)``) is the answer a
    clustering of the BTF images (e.g. Lab cumulative histograms + K-means) should recover, up
    to a relabelling. Other keyword arguments go to :func:`synthetic_btf`.

    Shape:
        btf ``(V, L, C, H, W)``; truth.groups ``(V, L)``.

    Example
    -------
    >>> btf, truth = synthetic_btf_groups(3, _sampling.ubo81()[:6], size=16)
    >>> sorted(torch.bincount(truth.groups.flatten()).tolist())
    [12, 12, 12]
    """
    return synthetic_btf(sampling, size, seed, groups=num_groups, **kwargs)
