"""Direction samplings of the hemisphere and conversions between angles and unit vectors.

Angles are ``(theta, phi)`` pairs in degrees (theta from the surface normal, phi azimuth) and
unit vectors follow ``docs/CONVENTIONS.md``: ``(sin θ cos φ, sin θ sin φ, cos θ)`` in the
surface frame x = image column (right), y = up the image, z = out of the surface.

Example
-------
>>> from torchbtf.data import sampling
>>> a = sampling.ubo81()
>>> a.shape
torch.Size([81, 2])
>>> v = sampling.to_vectors(a)
>>> bool(torch.allclose(sampling.from_vectors(v), a))
True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "angular_distance",
    "from_vectors",
    "hemisphere",
    "nearest_direction",
    "to_vectors",
    "ubo81",
    "ubo151",
]

# (inclination in degrees, number of azimuths) of the two Bonn samplings.
_UBO81 = ((0.0, 1), (15.0, 6), (30.0, 12), (45.0, 18), (60.0, 20), (75.0, 24))
_UBO151 = (
    (0.0, 1), (11.0, 6), (23.5, 12), (30.0, 12), (37.5, 12),
    (45.0, 18), (52.5, 18), (60.0, 24), (67.5, 24), (75.0, 24),
)


def hemisphere(
    thetas: Sequence[float], counts: Sequence[int], *, device: torch.device | str | None = None
) -> torch.Tensor:
    """Rings of directions: ``counts[k]`` azimuths evenly spaced from 0 on inclination ``thetas[k]``.

    Parameters
    ----------
    thetas : sequence of float
        Inclinations in degrees, each in ``[0, 90]``.
    counts : sequence of int
        Number of azimuths per ring (``>= 1``); azimuths are ``360 * j / counts[k]``.
    device : torch.device or str, optional
        Device of the result.

    Returns
    -------
    torch.Tensor
        ``(sum(counts), 2)`` float64 ``(theta, phi)`` degrees, ring by ring, phi increasing.

    Shape:
        output ``(N, 2)``.

    Example
    -------
    >>> hemisphere([0, 45], [1, 4])[:, 1].tolist()
    [0.0, 0.0, 90.0, 180.0, 270.0]
    """
    if len(thetas) != len(counts):
        raise ValueError(f"thetas and counts differ in length: {len(thetas)} vs {len(counts)}")
    rows = []
    for theta, n in zip(thetas, counts):
        if not 0.0 <= float(theta) <= 90.0:
            raise ValueError(f"inclination {theta} is outside [0, 90] degrees")
        if int(n) < 1:
            raise ValueError(f"ring at theta={theta} needs at least one azimuth, got {n}")
        phi = torch.arange(int(n), dtype=torch.float64, device=device) * (360.0 / int(n))
        rows.append(torch.stack([torch.full_like(phi, float(theta)), phi], dim=1))
    if not rows:
        return torch.zeros(0, 2, dtype=torch.float64, device=device)
    return torch.cat(rows, dim=0)


def ubo81(device: torch.device | str | None = None) -> torch.Tensor:
    """The 81 directions of the Bonn UBO2003 / ATRIUM / UTIA measurements.

    theta = 0, 15, 30, 45, 60, 75 degrees with 1, 6, 12, 18, 20, 24 azimuths from 0.

    Returns
    -------
    torch.Tensor
        ``(81, 2)`` float64 ``(theta, phi)`` degrees.

    Shape:
        output ``(81, 2)``.

    Example
    -------
    >>> ubo81()[:3].tolist()
    [[0.0, 0.0], [15.0, 0.0], [15.0, 60.0]]
    """
    return hemisphere([t for t, _ in _UBO81], [n for _, n in _UBO81], device=device)


def ubo151(device: torch.device | str | None = None) -> torch.Tensor:
    """The 151 directions of Bonn UBO2014.

    theta = 0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75 degrees with
    1, 6, 12, 12, 12, 18, 18, 24, 24, 24 azimuths from 0.

    Returns
    -------
    torch.Tensor
        ``(151, 2)`` float64 ``(theta, phi)`` degrees.

    Shape:
        output ``(151, 2)``.

    Example
    -------
    >>> ubo151().shape
    torch.Size([151, 2])
    """
    return hemisphere([t for t, _ in _UBO151], [n for _, n in _UBO151], device=device)


def _check_last(x: torch.Tensor, n: int, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.to(torch.float64)
    return x


def to_vectors(angles: torch.Tensor) -> torch.Tensor:
    """Unit vectors ``(sin θ cos φ, sin θ sin φ, cos θ)`` of ``(theta, phi)`` degree pairs.

    Parameters
    ----------
    angles : torch.Tensor
        ``(..., 2)`` angles in degrees (any float dtype; integers become float64).

    Returns
    -------
    torch.Tensor
        ``(..., 3)`` unit vectors in the dtype of ``angles``.

    Shape:
        ``(..., 2) -> (..., 3)``.

    Example
    -------
    >>> to_vectors(torch.tensor([[90.0, 90.0]], dtype=torch.float64)).round(decimals=6).tolist()
    [[0.0, 1.0, 0.0]]
    """
    angles = _check_last(angles, 2, "angles")
    t = torch.deg2rad(angles[..., 0])
    p = torch.deg2rad(angles[..., 1])
    st = torch.sin(t)
    return torch.stack([st * torch.cos(p), st * torch.sin(p), torch.cos(t)], dim=-1)


def from_vectors(vecs: torch.Tensor) -> torch.Tensor:
    """``(theta, phi)`` degrees of direction vectors (normalised first), phi in ``[0, 360)``.

    The azimuth of a vector along the normal (theta = 0) is reported as 0.

    Parameters
    ----------
    vecs : torch.Tensor
        ``(..., 3)`` non-zero vectors.

    Returns
    -------
    torch.Tensor
        ``(..., 2)`` angles in degrees, dtype of ``vecs``.

    Shape:
        ``(..., 3) -> (..., 2)``.

    Example
    -------
    >>> from_vectors(torch.tensor([[0.0, -1.0, 1.0]], dtype=torch.float64)).tolist()
    [[45.0, 270.0]]
    """
    vecs = _check_last(vecs, 3, "vecs")
    norm = torch.linalg.vector_norm(vecs, dim=-1)
    if bool((norm == 0).any()):
        raise ValueError("from_vectors got a zero vector")
    u = vecs / norm.unsqueeze(-1)
    rho = torch.hypot(u[..., 0], u[..., 1])
    theta = torch.rad2deg(torch.atan2(rho, u[..., 2]))
    phi = torch.rad2deg(torch.atan2(u[..., 1], u[..., 0])) % 360.0
    # Near the pole the azimuth is rounding noise; report 0 as the samplings do.
    phi = torch.where(rho < 1e-12, torch.zeros_like(phi), phi)
    # (-tiny) % 360 can round to exactly 360.
    phi = torch.where(phi >= 360.0, phi - 360.0, phi)
    return torch.stack([theta, phi], dim=-1)


def angular_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Great-circle distance in degrees between ``(theta, phi)`` directions (broadcasting).

    Parameters
    ----------
    a, b : torch.Tensor
        ``(..., 2)`` angles in degrees, broadcastable against each other.

    Returns
    -------
    torch.Tensor
        ``(...)`` distances in ``[0, 180]`` degrees.

    Shape:
        ``(..., 2), (..., 2) -> (...)``.

    Example
    -------
    >>> round(float(angular_distance(torch.tensor([0.0, 0.0]), torch.tensor([30.0, 123.0]))), 6)
    30.0
    """
    a = _check_last(a, 2, "a")
    b = _check_last(b, 2, "b")
    out_dtype = torch.promote_types(a.dtype, b.dtype)
    # float64 inside: float32 would put ~1e-6 degree noise on exact answers.
    va, vb = to_vectors(a.double()), to_vectors(b.to(device=a.device, dtype=torch.float64))
    # atan2 of |cross| and dot is accurate at small and large angles alike.
    cross = torch.linalg.vector_norm(torch.linalg.cross(*torch.broadcast_tensors(va, vb), dim=-1), dim=-1)
    dot = (va * vb).sum(-1)
    return torch.rad2deg(torch.atan2(cross, dot)).to(out_dtype)


def nearest_direction(query: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """Index of the candidate direction nearest (on the sphere) to each query direction.

    Parameters
    ----------
    query : torch.Tensor
        ``(N, 2)`` or ``(2,)`` angles in degrees.
    candidates : torch.Tensor
        ``(M, 2)`` angles in degrees.

    Returns
    -------
    torch.Tensor
        LongTensor ``(N,)`` (or a 0-d tensor for a ``(2,)`` query).

    Shape:
        ``(N, 2), (M, 2) -> (N,)``.

    Example
    -------
    >>> int(nearest_direction(torch.tensor([14.0, 2.0]), ubo81()))
    1
    """
    query = _check_last(query, 2, "query")
    candidates = _check_last(candidates, 2, "candidates")
    if candidates.ndim != 2 or candidates.shape[0] == 0:
        raise ValueError(f"candidates must have shape (M, 2) with M >= 1, got {tuple(candidates.shape)}")
    q = to_vectors(query.to(torch.float64))
    c = to_vectors(candidates.to(device=query.device, dtype=torch.float64))
    # Largest cosine = smallest great-circle distance.
    return (q @ c.T).argmax(dim=-1)
