"""Karhunen–Loève (PCA) decorrelation of spectral planes, for the 2D model variants.

MODEL.md "2D variants": decorrelate the d planes with the eigenvectors of the image's colour
covariance, fit d independent 2D models, synthesize, transform back.
"""
from __future__ import annotations

import math

import torch

__all__ = ["half_weights", "kl_basis", "kl_forward", "kl_inverse", "periodic_component", "periodic_spectrum"]


def kl_basis(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image plane means and orthonormal KL basis (eigenvectors of the colour covariance).

    Shape:
        x: ``(B, C, H, W)``; returns mean ``(B, C)`` and basis ``(B, C, C)`` (columns are
        eigenvectors, largest variance first), both float64.

    Examples
    --------
    >>> m, U = kl_basis(torch.rand(2, 3, 8, 8))
    >>> U.shape
    torch.Size([2, 3, 3])
    """
    y = x.to(torch.float64)
    mean = y.mean(dim=(-2, -1))
    z = (y - mean[..., None, None]).flatten(2)  # (B, C, N)
    cov = z @ z.transpose(1, 2) / z.shape[-1]
    _, evecs = torch.linalg.eigh(cov)
    evecs = evecs.flip(-1)
    # Fix the sign so the basis is deterministic: largest-magnitude entry of each column positive.
    idx = evecs.abs().argmax(dim=1, keepdim=True)
    sign = torch.sign(torch.gather(evecs, 1, idx))
    sign[sign == 0] = 1
    return mean, evecs * sign


def kl_forward(x: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Decorrelated planes ``Z = U^T (Y - mean)``, float64. Shape: ``(B, C, H, W)``."""
    y = x.to(torch.float64) - mean.to(torch.float64)[..., None, None]
    return torch.einsum("bcd,bchw->bdhw", basis.to(torch.float64), y)


def kl_inverse(z: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Back-transform ``Y = U Z + mean`` (in the dtype of ``z``). Shape: ``(B, C, H, W)``."""
    y = torch.einsum("bcd,bdhw->bchw", basis.to(z.dtype), z)
    return y + mean.to(z.dtype)[..., None, None]


def periodic_component(x: torch.Tensor) -> torch.Tensor:
    """Periodic part of Moisan's periodic + smooth decomposition over the last two dims, float64.

    A torus model fitted to a non-periodic crop sees the jumps across its borders as texture
    (a cross of spurious power up to the Nyquist frequency, which a band-limited image does not
    have). The smooth part solves a Poisson equation driven by those jumps; ``x − smooth``
    tiles without seams and keeps the texture. L. Moisan, J. Math. Imaging Vis. 39, 2011.

    Shape:
        ``(..., H, W) -> (..., H, W)``.

    Examples
    --------
    >>> x = torch.linspace(0, 1, 16).expand(16, 16)  # a ramp: all border jump, no texture
    >>> float(periodic_component(x).std()) < 0.1 * float(x.std())
    True
    """
    u = x.to(torch.float64)
    return u - torch.fft.irfft2(_smooth_spectrum(u), s=u.shape[-2:])


def periodic_spectrum(x: torch.Tensor) -> torch.Tensor:
    """``rfft2`` of :func:`periodic_component` ``(x)``, float64 → complex128 ``(..., H, W // 2 + 1)``.

    The smooth part's spectrum is subtracted from that of ``x``: one forward FFT, no inverse.
    """
    u = x.to(torch.float64)
    return torch.fft.rfft2(u) - _smooth_spectrum(u)


def _smooth_spectrum(u: torch.Tensor) -> torch.Tensor:
    """``rfft2`` of the smooth part of Moisan's decomposition of float64 ``u``."""
    h, w = u.shape[-2:]
    # The jump image v is zero but on the four borders (v[0] = a, v[-1] = -a, v[:, 0] = b,
    # v[:, -1] = -b), so its DFT is two outer products of 1-D DFTs: no 2-D forward FFT.
    a = torch.fft.rfft(u[..., -1, :] - u[..., 0, :])  # (..., w // 2 + 1)
    b = torch.fft.fft(u[..., :, -1] - u[..., :, 0])  # (..., h)
    q = 2 * math.pi * torch.arange(h, dtype=u.dtype, device=u.device) / h
    r = 2 * math.pi * torch.arange(w // 2 + 1, dtype=u.dtype, device=u.device) / w
    v_hat = (a.unsqueeze(-2) * (1 - torch.exp(1j * q)).unsqueeze(-1)
             + b.unsqueeze(-1) * (1 - torch.exp(1j * r)).unsqueeze(-2))
    denom = 2 * torch.cos(q)[:, None] + 2 * torch.cos(r)[None, :] - 4
    denom[0, 0] = 1.0  # the DC of the smooth part is free: 0
    s_hat = v_hat / denom
    s_hat[..., 0, 0] = 0
    return s_hat


def half_weights(W: int, device) -> torch.Tensor:
    """Multiplicity of each rfft column in the full grid (1 for the self-conjugate ones)."""
    w = torch.full((W // 2 + 1,), 2.0, dtype=torch.float64, device=device)
    w[0] = 1.0
    if W % 2 == 0:
        w[-1] = 1.0
    return w
