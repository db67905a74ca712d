"""Karhunen–Loève (PCA) decorrelation of spectral planes, for the 2D model variants.

MODEL.md "2D variants": decorrelate the d planes with the eigenvectors of the image's colour
covariance, fit d independent 2D models, synthesize, transform back.
"""
from __future__ import annotations

import torch

__all__ = ["kl_basis", "kl_forward", "kl_inverse"]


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
