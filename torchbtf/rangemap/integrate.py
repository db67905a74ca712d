"""Normal integration: heights from a normal field (Frankot–Chellappa), and back.

Axis convention (docs/CONVENTIONS.md, shared with the synthetic BTF and the renderer):
x = image column (to the right), y = up the image = decreasing row, z = out of the surface.
A height field ``h[row, col]`` is in pixel units; ``p = dh/dx = dh/dcol``,
``q = dh/dy = -dh/drow``, and ``n ∝ (-p, -q, 1)``, so ``p = -nx / nz`` and ``q = -ny / nz``.

Frankot–Chellappa projects the gradient field ``(p, q)`` onto the integrable fields in the
Fourier domain. With the torch DFT, ``d/dcol -> i wc`` and ``d/drow -> i wr``
(``wc = 2 pi kc / W``, ``wr = 2 pi kr / H``, signed frequencies), so ``p~ = i wc Z~`` and
``q~ = -i wr Z~``; the least-squares solution is

    ``Z~ = (-i wc p~ + i wr q~) / (wc^2 + wr^2)``,  ``Z~(0, 0) = 0`` (zero-mean heights).

``periodic=True`` treats the image as a torus (right for toroidal synthetic surfaces and for
tiles made by the roller). ``periodic=False`` integrates the even (mirror) extension of the
height field — ``p`` is odd and ``q`` even under a left-right mirror, and the other way round
under an up-down mirror — on the doubled ``2H x 2W`` torus, then crops: the Poisson solution
with Neumann borders, with no wrap-around between opposite edges.
"""
from __future__ import annotations

import math

import torch

__all__ = ["height_to_normals", "integrate_gradients", "integrate_normals", "normals_to_gradients"]


def _check_normals(normals: torch.Tensor) -> None:
    if not isinstance(normals, torch.Tensor):
        raise TypeError(f"normals must be a torch.Tensor, got {type(normals).__name__}")
    if normals.dim() != 3 or normals.shape[0] != 3:
        raise ValueError(f"normals must have shape (3, H, W), got {tuple(normals.shape)}")
    if not normals.is_floating_point():
        raise TypeError(f"normals must be floating, got {normals.dtype}")
    if normals.shape[1] < 2 or normals.shape[2] < 2:
        raise ValueError(f"normals must be at least 2x2, got {tuple(normals.shape[1:])}")
    if not torch.isfinite(normals).all():
        raise ValueError("normals contains NaN/Inf values")


def normals_to_gradients(normals: torch.Tensor, min_nz: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface gradients ``p = -nx / nz``, ``q = -ny / nz`` of a normal field.

    ``nz`` is clamped to at least ``min_nz`` (slopes up to ``1 / min_nz``, default 20, i.e.
    about 87 degrees) so that grazing or flipped normals cannot blow up the integration.

    Parameters
    ----------
    normals : torch.Tensor
        ``(3, H, W)`` normals (need not be unit length).
    min_nz : float
        Lower clamp of ``nz`` (after normalisation), in ``(0, 1]``.

    Returns
    -------
    (torch.Tensor, torch.Tensor)
        ``p (H, W)`` (d height / d column) and ``q (H, W)`` (d height / d y, y up the image).

    Shape:
        ``(3, H, W) -> (H, W), (H, W)``.

    Example
    -------
    >>> n = torch.zeros(3, 2, 2); n[0] = -0.6; n[2] = 0.8
    >>> p, q = normals_to_gradients(n)
    >>> float(p[0, 0]), abs(float(q[0, 0]))
    (0.75, 0.0)
    """
    _check_normals(normals)
    if not 0.0 < min_nz <= 1.0:
        raise ValueError(f"min_nz must be in (0, 1], got {min_nz}")
    n = normals / normals.norm(dim=0, keepdim=True).clamp_min(1e-12)
    nz = n[2].clamp_min(min_nz)
    return -n[0] / nz, -n[1] / nz


def _fc_torus(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Frankot–Chellappa on the torus, float64 in, float64 zero-mean heights out."""
    wr, wc = _freqs(*p.shape, p.device)
    pt, qt = torch.fft.fft2(p), torch.fft.fft2(q)
    denom = wr * wr + wc * wc
    # Bins with no derivative (the mean, and Nyquist-only bins) carry no height information.
    empty = denom == 0
    zt = (-1j * wc * pt + 1j * wr * qt) / torch.where(empty, torch.ones_like(denom), denom)
    zt = torch.where(empty, torch.zeros_like(zt), zt)
    return torch.fft.ifft2(zt).real


def _freqs(h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Angular frequencies ``(H, 1)`` along rows and ``(1, W)`` along columns, Nyquist zeroed.

    The Nyquist bin of an even length has no real-valued derivative (its sign is ambiguous), so
    differentiation and integration both drop it.
    """
    wr = 2 * math.pi * torch.fft.fftfreq(h, dtype=torch.float64, device=device)
    wc = 2 * math.pi * torch.fft.fftfreq(w, dtype=torch.float64, device=device)
    if h % 2 == 0:
        wr[h // 2] = 0.0
    if w % 2 == 0:
        wc[w // 2] = 0.0
    return wr[:, None], wc[None, :]


def integrate_gradients(p: torch.Tensor, q: torch.Tensor, periodic: bool = True) -> torch.Tensor:
    """Least-squares heights from gradients ``p = dh/dcol``, ``q = -dh/drow`` (Frankot–Chellappa).

    Parameters
    ----------
    p, q : torch.Tensor
        ``(H, W)`` gradient fields in the CONVENTIONS.md frame.
    periodic : bool
        Torus (True) or mirror extension (False), see the module docstring.

    Returns
    -------
    torch.Tensor
        ``(H, W)`` zero-mean heights in pixel units, dtype of ``p``.

    Shape:
        ``(H, W), (H, W) -> (H, W)``.

    Example
    -------
    >>> import math
    >>> c = torch.arange(16, dtype=torch.float64)
    >>> h = torch.sin(2 * math.pi * c / 16).expand(8, 16)
    >>> p = (2 * math.pi / 16) * torch.cos(2 * math.pi * c / 16).expand(8, 16)
    >>> bool(torch.allclose(integrate_gradients(p, torch.zeros(8, 16, dtype=torch.float64)), h, atol=1e-9))
    True
    """
    for name, t in (("p", p), ("q", q)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 2 or not t.is_floating_point():
            raise ValueError(f"{name} must be a floating (H, W) tensor, got {tuple(t.shape)} {t.dtype}")
    if p.shape != q.shape:
        raise ValueError(f"p and q differ in shape: {tuple(p.shape)} vs {tuple(q.shape)}")
    pd, qd = p.to(torch.float64), q.to(torch.float64)
    if periodic:
        z = _fc_torus(pd, qd)
    else:
        h, w = p.shape
        # Even extension of h: columns mirrored -> p odd, q even; rows mirrored -> p even, q odd.
        pe = torch.cat([torch.cat([pd, -pd.flip(1)], 1), torch.cat([pd.flip(0), -pd.flip(0).flip(1)], 1)], 0)
        qe = torch.cat([torch.cat([qd, qd.flip(1)], 1), torch.cat([-qd.flip(0), -qd.flip(0).flip(1)], 1)], 0)
        z = _fc_torus(pe, qe)[:h, :w]
        z = z - z.mean()
    return z.to(p.dtype)


def integrate_normals(normals: torch.Tensor, periodic: bool = True, *, min_nz: float = 0.05) -> torch.Tensor:
    """Height field (pixel units, zero mean) from a normal field by Frankot–Chellappa.

    Parameters
    ----------
    normals : torch.Tensor
        ``(3, H, W)`` normals ``(nx, ny, nz)`` in the CONVENTIONS.md frame.
    periodic : bool
        True: integrate on the torus. False: mirror extension (Neumann borders), for images whose
        opposite edges do not match.
    min_nz : float
        Clamp of ``nz`` when forming gradients (:func:`normals_to_gradients`).

    Returns
    -------
    torch.Tensor
        ``(H, W)`` heights, dtype of ``normals``.

    Shape:
        ``(3, H, W) -> (H, W)``.

    Example
    -------
    >>> h = torch.randn(32, 32, dtype=torch.float64)
    >>> h = torch.fft.ifft2(torch.fft.fft2(h) * (torch.fft.fftfreq(32)[:, None] ** 2
    ...     + torch.fft.fftfreq(32) ** 2 < 0.01)).real  # smooth periodic surface
    >>> z = integrate_normals(height_to_normals(h, spectral=True))
    >>> bool(torch.allclose(z, h - h.mean(), atol=1e-8))
    True
    """
    p, q = normals_to_gradients(normals, min_nz=min_nz)
    return integrate_gradients(p, q, periodic=periodic)


def height_to_normals(height: torch.Tensor, periodic: bool = True, *, spectral: bool = False) -> torch.Tensor:
    """Unit normals ``(3, H, W)`` of a height field (pixel units), the inverse of integration.

    Parameters
    ----------
    height : torch.Tensor
        ``(H, W)`` floating heights.
    periodic : bool
        Wrap-around (torus) differences; otherwise one-sided differences at the borders
        (``torch.gradient``). Ignored when ``spectral``.
    spectral : bool
        Exact derivatives of the band-limited periodic interpolant (FFT), the exact inverse of
        :func:`integrate_normals` on the torus; default central differences.

    Returns
    -------
    torch.Tensor
        ``(3, H, W)`` unit normals ``∝ (-p, -q, 1)``, dtype of ``height``.

    Shape:
        ``(H, W) -> (3, H, W)``.

    Example
    -------
    >>> n = height_to_normals(torch.zeros(4, 4))
    >>> n[:, 0, 0].abs().tolist()
    [0.0, 0.0, 1.0]
    """
    if not isinstance(height, torch.Tensor):
        raise TypeError(f"height must be a torch.Tensor, got {type(height).__name__}")
    if height.dim() != 2 or not height.is_floating_point():
        raise ValueError(f"height must be a floating (H, W) tensor, got {tuple(height.shape)} {height.dtype}")
    if height.shape[0] < 2 or height.shape[1] < 2:
        raise ValueError(f"height must be at least 2x2, got {tuple(height.shape)}")
    z = height.to(torch.float64)
    if spectral:
        wr, wc = _freqs(*z.shape, z.device)
        zt = torch.fft.fft2(z)
        d_col = torch.fft.ifft2(1j * wc * zt).real
        d_row = torch.fft.ifft2(1j * wr * zt).real
    elif periodic:
        d_col = 0.5 * (z.roll(-1, 1) - z.roll(1, 1))
        d_row = 0.5 * (z.roll(-1, 0) - z.roll(1, 0))
    else:
        d_row, d_col = torch.gradient(z)
    p, q = d_col, -d_row
    n = torch.stack([-p, -q, torch.ones_like(p)])
    return (n / n.norm(dim=0, keepdim=True)).to(height.dtype)
