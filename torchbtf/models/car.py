"""The multispectral (3D) causal autoregressive model (Haindl's BTF-CAR), MODEL.md "3D CAR".

``Y_r = γ X_r + e_r`` with ``Y_r ∈ R^d``, ``X_r`` the stacked vectors ``Y_{r⊕s}`` over a causal
support (offsets already visited in raster order: ``s1 < 0`` or ``s1 = 0, s2 < 0``) and
``e_r ~ N(0, Σ)`` with a full covariance. Written with one ``d×d`` matrix per offset,
``Y_r = Σ_s A_s Y_{r⊕s} + e_r``; ``A_s[i, j]`` is the coefficient ``(i, j, s)`` of the support.

Estimation is the analytical Bayesian (normal-Wishart) estimate: no iteration, no torus
(only pixels whose whole support lies inside the image). Synthesis is the causal recursion,
vectorised along wavefronts: with an integer ``w`` such that ``w·s1 + s2 < 0`` for every
offset, all pixels with the same ``t = w·r1 + r2`` depend only on earlier wavefronts. In the
skewed coordinates ``(t, r1)`` every neighbour is a fixed shift ``(w·s1 + s2, s1)``, so a
wavefront step reads plain slices of one buffer: about ``w·H + W`` small batched matmuls.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import torch
from torch import nn

from ..support import Support, is_causal, select_support
from .base import (
    FactorParams,
    FilterCache,
    UnstableModelError,
    check_images,
    check_size,
    check_texture,
)
from .region import StationaryRegion
from .spectral import (
    DEFAULT_NOISE,
    _radial_filter,
    _ring_sums,
    check_noise_kind,
    crop_density,
    fit_colour_band,
    half_weights,
    kl_basis,
    kl_inverse,
    match_plane_power,
    periodic_component,
    plane_power,
    white_spectrum,
)

__all__ = [
    "CAREstimator",
    "CARParams",
    "CARSynthesizer",
    "calibrate_noise_cov",
    "car_fit",
    "car_recursion",
    "car_spectral_filter",
    "car_spectral_power",
    "car_synthesis_method",
    "car_synthesize",
    "car_transfer",
    "car_window_power",
    "car_window_variance",
    "fit_colour_band",
    "wavefront_slope",
]

DEFAULT_TOL = 1e-4
DEFAULT_PRIOR = 1e-6
DEFAULT_BETA0 = 2.0
CHECK_GRID = (128, 128)
DEFAULT_MARGIN = 32
# The recursion from zeros is used when its start-up transient (amplitude ~ ρ^margin, ρ the
# recursion's spectral radius) has died out to this within the discarded margin; otherwise (a
# near-unit-root fit: band-limited input) the field is drawn from the exact stationary spectrum
# on the output torus (car_synthesize, method "auto").
BURN_IN_TOL = 1e-2
SYNTHESIS_METHODS = ("auto", "recursion", "spectral")
# The band factor of a fit drawn by the spectrum (a seamless tile) matches the crop's Moisan
# spectrum with its tiles' (spectral.moisan_torus_density); the recursion's (crops) fits the
# periodic planes' periodogram.
BAND_MOISAN = True
# The recursion's windows matched to their expected ring powers (noise_kind "phase") up to this
# many pixels: above, every ring has thousands of frequencies (and the covariance grid would be
# twice the window's per side).
WINDOW_MATCH_MAX = 256 * 256


# ---------------------------------------------------------------------------- helpers
def _check_causal(support: Support) -> None:
    bad = [(i, j, s) for i, j, s in support.terms if not is_causal(s)]
    if bad:
        raise ValueError(f"a CAR support must be causal (s1 < 0, or s1 == 0 and s2 < 0); offending terms {bad[:4]}")
    if support.num_terms == 0:
        raise ValueError("a CAR support needs at least one term")


def _layout(support: Support) -> tuple[list[tuple[int, int]], list[int]]:
    """Spatial offsets of ``X_r`` and, per support term, its column in ``γ`` (``k·d + j``)."""
    offs = support.spatial_offsets()
    pos = {s: k for k, s in enumerate(offs)}
    d = support.planes
    return offs, [pos[s] * d + j for i, j, s in support.terms]


def _gamma(coef: torch.Tensor, support: Support) -> torch.Tensor:
    """Dense ``γ (B, d, η·d)`` from the flat coefficients (zeros where the support has no term)."""
    offs, cols = _layout(support)
    d = support.planes
    B = coef.shape[0]
    g = coef.new_zeros(B, d * len(offs) * d)
    rows = [i for i, j, s in support.terms]
    g[:, [r * len(offs) * d + c for r, c in zip(rows, cols)]] = coef
    return g.reshape(B, d, len(offs) * d)


def wavefront_slope(offsets) -> int:
    """Smallest ``w >= 0`` with ``w·s1 + s2 < 0`` for every causal offset ``s``."""
    w = 0
    for s1, s2 in offsets:
        if s1 < 0:
            w = max(w, math.floor(s2 / -s1) + 1)
        elif not (s1 == 0 and s2 < 0):
            raise ValueError(f"offset {(s1, s2)} is not causal")
    return w


def car_transfer(coef: torch.Tensor, support: Support, size, half: bool = False) -> torch.Tensor:
    """``B_t = I − Σ_s A_s exp(+i ω_st)`` on the full frequency grid of ``size``.

    ``half``: only the ``W // 2 + 1`` columns of the rfft half grid.

    Shape:
        coef ``(B, T)`` → complex128 ``(B, H, W, d, d)`` (``(B, H, W // 2 + 1, d, d)`` with ``half``).
    """
    H, W = check_size(size)
    offs, _ = _layout(support)
    d = support.planes
    g = _gamma(coef.to(torch.float64), support).reshape(-1, d, len(offs), d).to(torch.complex128)
    w1 = 2 * math.pi * torch.arange(H, dtype=torch.float64, device=coef.device) / H
    w2 = 2 * math.pi * torch.arange(W // 2 + 1 if half else W, dtype=torch.float64, device=coef.device) / W
    s = torch.tensor(offs, dtype=torch.float64, device=coef.device)
    ph = torch.exp(1j * (s[:, 0, None, None] * w1[:, None] + s[:, 1, None, None] * w2[None, :]))  # (η, H, W)
    A = torch.einsum("bikj,khw->bhwij", g, ph)
    return torch.eye(d, dtype=torch.complex128, device=coef.device) - A


def _spectral_radius(coef: torch.Tensor, support: Support, n_freq: int = 16) -> torch.Tensor:
    """Largest spectral radius of the recursion's companion matrices, ``(B,)``.

    The causal (non-symmetric half-plane) recursion is stable iff (a) the within-row filter
    ``I − Σ_{s1=0} A_s z^{s2}`` is a stable 1-D AR and (b) for every column frequency ``ω2``
    the row-to-row AR ``M0(ω2)^{-1} Σ_{s1=−k} A_s e^{iω2 s2}`` is stable; both are spectral
    radii of companion matrices below 1. (b) is evaluated on ``n_freq`` frequencies; a
    non-zero ``det B_t`` on the full grid keeps the roots from crossing in between.
    """
    offs, _ = _layout(support)
    d = support.planes
    g = _gamma(coef.to(torch.float64), support).reshape(-1, d, len(offs), d)  # (B, i, k, j)
    B = g.shape[0]
    dev = coef.device
    eye = torch.eye(d, dtype=torch.float64, device=dev)

    def companion(blocks: list[torch.Tensor]) -> torch.Tensor:
        K = len(blocks)
        top = torch.cat(blocks, dim=-1)  # (..., d, K d)
        if K == 1:
            return top
        lead = top.shape[:-2]
        low = torch.cat([torch.eye(d * (K - 1), dtype=top.dtype, device=dev).expand(*lead, -1, -1),
                         top.new_zeros(*lead, d * (K - 1), d)], dim=-1)
        return torch.cat([top, low], dim=-2)

    radius = torch.zeros(B, dtype=torch.float64, device=dev)
    row = {-s2: k for k, (s1, s2) in enumerate(offs) if s1 == 0}
    if row:
        K = max(row)
        blocks = [g[:, :, row[m], :] if m in row else g.new_zeros(B, d, d) for m in range(1, K + 1)]
        radius = torch.maximum(radius, torch.linalg.eigvals(companion(blocks)).abs().amax(-1))
    up = [k for k, (s1, s2) in enumerate(offs) if s1 < 0]
    if up:
        w2 = 2 * math.pi * torch.arange(n_freq, dtype=torch.float64, device=dev) / n_freq
        gc = g.to(torch.complex128)
        ph = torch.exp(1j * torch.tensor([s2 for s1, s2 in offs], dtype=torch.float64, device=dev)[:, None] * w2)
        M0 = eye.to(torch.complex128).expand(B, n_freq, d, d).clone()
        for k, (s1, s2) in enumerate(offs):
            if s1 == 0:
                M0 = M0 - gc[:, None, :, k, :] * ph[k][None, :, None, None]
        K = max(-offs[k][0] for k in up)
        blocks = []
        for m in range(1, K + 1):
            blk = gc.new_zeros(B, n_freq, d, d)
            for k in up:
                if offs[k][0] == -m:
                    blk = blk + gc[:, None, :, k, :] * ph[k][None, :, None, None]
            sol, info = torch.linalg.solve_ex(M0, blk)
            singular = (info > 0).any(-1)  # (B,): the in-row recursion has a unit-circle root
            blocks.append(torch.where(singular[:, None, None, None], torch.zeros_like(sol), sol))
        rad = torch.linalg.eigvals(companion(blocks)).abs().amax(-1).amax(-1)
        radius = torch.maximum(radius, torch.where(singular, torch.full_like(rad, math.inf), rad))
    return radius


def _det_inv(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Determinant and inverse of ``(..., d, d)`` matrices; closed forms for d ≤ 3.

    Batched LAPACK calls on thousands of 3×3 matrices cost far more than these few
    elementwise products.
    """
    d = m.shape[-1]
    if d == 1:
        det = m[..., 0, 0]
        return det, (1 / det)[..., None, None]
    if d == 2:
        a, b, c, e = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
        det = a * e - b * c
        adj = torch.stack([torch.stack([e, -b], -1), torch.stack([-c, a], -1)], -2)
        return det, adj / det[..., None, None]
    if d == 3:
        # On contiguous planes (one copy in, one out): elementwise products of strided 3×3
        # entries cost 2.5x more (measured at 512²).
        P = m.movedim(-1, 0).movedim(-1, 0).contiguous()  # P[j, i] = m[..., i, j]

        def c(i, j):  # cofactor (i, j)
            r = [k for k in range(3) if k != i]
            q = [k for k in range(3) if k != j]
            v = P[q[0], r[0]] * P[q[1], r[1]] - P[q[1], r[0]] * P[q[0], r[1]]
            return v if (i + j) % 2 == 0 else -v
        cof = [[c(i, j) for j in range(3)] for i in range(3)]
        det = P[0, 0] * cof[0][0] + P[1, 0] * cof[0][1] + P[2, 0] * cof[0][2]
        out = P.new_empty(P.shape)  # out[j, i] = inv[..., i, j] = cof[j][i] / det
        for i in range(3):
            for j in range(3):
                torch.div(cof[j][i], det, out=out[j, i])
        return det, out.movedim(0, -1).movedim(0, -1).contiguous()
    return torch.linalg.det(m), torch.linalg.inv(m)


def _char_poly(A: torch.Tensor) -> list[torch.Tensor]:
    """Coefficients ``p_k`` of ``det(I − c·A) = Σ_k p_k c^k`` for ``(..., d, d)`` matrices.

    Closed forms (trace, principal minors, determinant) for d ≤ 3, from the eigenvalues
    otherwise. With them the determinant of any shrunk model ``c·A`` on the whole frequency
    grid is a few elementwise products, so shrinking into the region (:meth:`StationaryRegion.shrink`) is cheap.
    """
    d = A.shape[-1]
    one = torch.ones_like(A[..., 0, 0])
    if d == 1:
        return [one, -A[..., 0, 0]]
    if d == 2:
        det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
        return [one, -(A[..., 0, 0] + A[..., 1, 1]), det]
    if d == 3:
        tr = A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]
        e2 = sum(A[..., i, i] * A[..., j, j] - A[..., i, j] * A[..., j, i] for i, j in ((0, 1), (0, 2), (1, 2)))
        det = (A[..., 0, 0] * (A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1])
               - A[..., 0, 1] * (A[..., 1, 0] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 0])
               + A[..., 0, 2] * (A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0]))
        return [one, -tr, e2, -det]
    lam = torch.linalg.eigvals(A)
    p = [one] + [torch.zeros_like(one) for _ in range(d)]
    for k in range(d):  # multiply by (1 − c λ_k)
        for m in range(k + 1, 0, -1):
            p[m] = p[m] - lam[..., k] * p[m - 1]
    return p


def _det_grid(coef: torch.Tensor, support: Support, size=CHECK_GRID):
    """``c ↦ min_t |det(I − c Σ_s A_s e^{iω_st})|`` per batch entry, ``(B,)``."""
    Bt = car_transfer(coef, support, size)
    A = torch.eye(support.planes, dtype=Bt.dtype, device=Bt.device) - Bt
    p = _char_poly(A)

    def at(c: float) -> torch.Tensor:
        v = p[-1]
        for q in reversed(p[:-1]):  # Horner
            v = v * c + q
        return v.abs().flatten(1).amin(1)
    return at


def _validity(coef: torch.Tensor, support: Support, size=CHECK_GRID) -> tuple[torch.Tensor, torch.Tensor]:
    """``min_t |det B_t|`` on the grid of ``size`` and the recursion's spectral radius, each ``(B,)``."""
    return _det_grid(coef, support, size)(1.0), _spectral_radius(coef, support)


def _fejer(n: int, L: int, device) -> torch.Tensor:
    """``|Σ_{k<n} e^{iωk}|² / n²`` at the ``L`` frequencies ``ω = 2π t / L``."""
    w = 2 * math.pi * torch.arange(L, dtype=torch.float64, device=device) / L
    num, den = torch.sin(n * w / 2), n * torch.sin(w / 2)
    return torch.where(den.abs() > 1e-12, (num / den.where(den.abs() > 1e-12, torch.ones_like(den))) ** 2,
                       torch.ones_like(w))


def calibrate_noise_cov(coef: torch.Tensor, cov: torch.Tensor, support: Support, size,
                        target: torch.Tensor, iters: int = 30, window=None, radial: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale the noise covariance, ``Σ → D Σ D`` with ``D`` diagonal positive, so that the
    implied variance of every plane equals ``target``.

    The implied covariance is ``(1/N) Σ_{t ≠ 0} B_t^{-1} Σ B_t^{-H}`` on the ``size`` lattice
    (DC excluded: the mean is a separate parameter); with ``window=(h, w)`` it is the expected
    sample covariance of an ``h × w`` window of the stationary field, ``(1/N) Σ_t (1 − F_h F_w)
    B_t^{-1} Σ B_t^{-H}`` (Fejér factors ``F``; ``size`` a finer grid), what a recursion from a
    long margin gives. It is quadratic in ``D``; ``D`` is found
    by the fixed-point ``D_i ← D_i sqrt(target_i / implied_i)`` (exact for a diagonal ``Σ``
    in one step; the colour correlations of ``Σ`` are kept). Returns ``(Σ, relative error of
    the implied variance (B, C))``, float64. ``radial``: the band-limit factor
    (:class:`CARParams`), ``B_t^{-1} → M_t B_t^{-1}``.

    Shape:
        coef ``(B, T)``, cov ``(B, C, C)``, target ``(B, C)``.
    """
    H, W = check_size(size)
    Wr = W // 2 + 1
    # On the rfft half grid: F_{-t} = conj F_t (real coefficients, a radial M), so each term
    # Re(F_ij conj F_ik) of the full-grid sum is its twin's; the column weights count twins.
    _, inv = _det_inv(car_transfer(coef, support, (H, W), half=True))  # (B, H, Wr, C, C)
    Mr = _radial_filter(radial, (H, W), half=True)
    if Mr is not None:
        inv = Mr.to(inv.dtype) @ inv
    if window is None:
        wt = torch.ones(H, Wr, dtype=torch.float64, device=coef.device)
        wt[0, 0] = 0  # DC excluded
    else:  # the expected sample variance of an h×w window of the stationary field
        wt = 1 - _fejer(window[0], H, coef.device)[:, None] * _fejer(window[1], W, coef.device)[None, :Wr]
    wt = wt * half_weights(W, coef.device)[None, :]
    # M[b, i, j, k] = (1/N) Σ_t wt_t Re(F_ij conj(F_ik)): implied_i = Σ_jk M_ijk Σ_jk. Per (b, i)
    # the Gram matrix of the rows' real and imaginary parts over the grid, weighted: one bmm.
    B, C = inv.shape[0], inv.shape[-1]
    X = torch.view_as_real(inv.transpose(-1, -2).contiguous())  # (B, H, Wr, C_k, C_i, 2)
    X = X.permute(0, 4, 1, 2, 5, 3).reshape(B * C, -1, C)  # (B·C_i, H·Wr·2, C_j)
    wx = X * wt.repeat_interleave(2, -1).reshape(1, -1, 1).to(X.dtype)
    M = (wx.transpose(1, 2) @ X).reshape(B, C, C, C) / (H * W)
    S = cov.to(torch.float64)
    t = target.to(torch.float64)

    def implied(S):
        return torch.einsum("bijk,bjk->bi", M, S)

    for _ in range(iters):
        d = torch.where(t > 0, (t / implied(S).clamp_min(1e-300)).sqrt(), torch.ones_like(t))
        S = d[:, :, None] * S * d[:, None, :]
        if float((d - 1).abs().max()) < 1e-13:
            break
    return S, implied(S) / t.clamp_min(1e-300) - 1


RADIUS_MARGIN = 0.999


def _region(support: Support, size=CHECK_GRID, tol: float = DEFAULT_TOL) -> StationaryRegion:
    """The stationary region of CAR coefficients: ``det B_t ≠ 0`` on the component of 0.

    Checked on the full ``size`` grid (with winding numbers); along rays from 0 the
    determinant is the characteristic polynomial in the shrink factor (:func:`_char_poly`).
    The recursion's own condition (spectral radius, :func:`_spectral_radius`) is separate.
    """
    def det(coef: torch.Tensor) -> torch.Tensor:
        Bt = car_transfer(coef, support, size)
        return _det_inv(Bt)[0]

    def along(coef: torch.Tensor):
        Bt = car_transfer(coef, support, size)
        p = _char_poly(torch.eye(support.planes, dtype=Bt.dtype, device=Bt.device) - Bt)

        def at(c: torch.Tensor) -> torch.Tensor:
            c = c.to(torch.float64).view(-1, *[1] * (p[0].dim() - 1))
            v = p[-1]
            for q in reversed(p[:-1]):  # Horner
                v = v * c + q
            return v
        return at

    return StationaryRegion(det, tol, det_along=along, grid=tuple(size), layout="full")


def _density_spread(coef: torch.Tensor, cov: torch.Tensor, support: Support, size) -> torch.Tensor:
    """:func:`torchbtf.models.sar._spread` of the density ``B_t^{-1} Σ B_t^{-H}`` (before the band
    factor) on the rfft half grid of ``size``, ``(B, C)``: its diagonal is ``Σ_j |(B_t^{-1} Σ^{1/2})_ij|²``."""
    from .sar import _abs2, _spread

    _, inv = _det_inv(car_transfer(coef, support, size, half=True))
    L = torch.linalg.cholesky(cov.to(torch.float64)).to(inv.dtype)
    power = _abs2(inv @ L[:, None, None]).permute(0, 3, 4, 1, 2)  # (B, C, C, H, W // 2 + 1)
    return _spread(power, torch.ones_like(cov[..., 0], dtype=torch.float64), size)


def _recursion_ok(coef: torch.Tensor, support: Support):
    """``c (B,) ↦`` whether the recursion of ``c · coef`` is safely stable: spectral radius
    below ``RADIUS_MARGIN`` (a margin below 1, so that float32 rounding of the stored
    coefficients cannot push a stabilized fit over the synthesizer's limit of 1)."""
    return lambda c: _spectral_radius(coef * c.to(coef.dtype)[:, None], support) < RADIUS_MARGIN


def _check_texture(G: torch.Tensor, n: int, mean: torch.Tensor, basis: torch.Tensor | None,
                   dtype: torch.dtype) -> None:
    """Raise ValueError for a constant plane (variance 0 up to rounding): nothing to model.

    The plane variances come for free from the diagonal of the Gram matrix (the first C
    entries are ``Σ_r Y_r²`` of the centred, possibly KL-rotated, planes).
    """
    C = mean.shape[1]
    var = torch.diagonal(G, dim1=1, dim2=2)[:, :C] / n
    if basis is not None:  # back to the colour planes: var_i = Σ_k U_ik² var_k
        var = torch.einsum("bik,bk->bi", basis.to(torch.float64) ** 2, var)
    check_texture(var, mean, dtype)


# ---------------------------------------------------------------------------- params
@dataclasses.dataclass(frozen=True)
class CARParams(FactorParams):
    """Fitted CAR parameters, batched over images.

    Attributes
    ----------
    coef : Tensor ``(B, T)``
        Coefficients ``A_s[i, j]`` in the order of ``support.terms`` (causal offsets).
    noise_cov : Tensor ``(B, C, C)``
        Full covariance ``Σ`` of the driving noise (diagonal for ``pca2d``: independent planes).
    mean : Tensor ``(B, C)``
        Per-plane mean, added back after synthesis.
    support : Support
    basis : Tensor ``(B, C, C)`` or None
        KL basis of the ``pca2d`` variant (``Y = basis @ Z + mean``), None for ``3d``.
    shrink : Tensor ``(B,)`` or None
        Factor the coefficients were multiplied by to make the model valid.
    spectral : str
        ``"3d"`` or ``"pca2d"``.
    beta : float or None
        Posterior degrees of freedom ``β = β0 + n − 1`` of the Bayesian estimate.
    radial : Tensor ``(B, K, C, C)`` or None
        Colour band-limit factor: the field is ``M(|f|) Y`` with a real ``C × C`` matrix ``M`` at
        each of the :data:`torchbtf.models.sar.RADIAL_NODES` (cycles/pixel; the 16 rings of
        :func:`torchbtf.metrics.power_spectrum_distance` and the corners), interpolated in
        ``|f|`` (:func:`_radial_filter`; on the KL planes for ``pca2d``): the MTF of a
        band-limited image and the colour coherence per ring, which the CAR's own colour
        coupling does not follow. None: no factor.

    Examples
    --------
    >>> p = CAREstimator(Support.nearest(1, planes=1, kind="causal"))(torch.rand(1, 1, 16, 16))
    >>> list(p.to_dict()["coef"])
    [(0, 0, (-1, 0))]
    """

    model: ClassVar[str] = "car"
    coef: torch.Tensor
    noise_cov: torch.Tensor
    mean: torch.Tensor
    support: Support
    basis: torch.Tensor | None = None
    shrink: torch.Tensor | None = None
    spectral: str = "3d"
    beta: float | None = None
    radial: torch.Tensor | None = None

    def __post_init__(self):
        _check_causal(self.support)
        if self.coef.dim() != 2 or self.coef.shape[1] != self.support.num_terms:
            raise ValueError(f"coef must be (B, {self.support.num_terms}), got {tuple(self.coef.shape)}")
        B, C = self.coef.shape[0], self.support.planes
        if tuple(self.noise_cov.shape) != (B, C, C):
            raise ValueError(f"noise_cov must be ({B}, {C}, {C}), got {tuple(self.noise_cov.shape)}")
        if tuple(self.mean.shape) != (B, C):
            raise ValueError(f"mean must be ({B}, {C}), got {tuple(self.mean.shape)}")
        self._check_finite()
        # The recursion draws e_r = chol(Σ) ε_r: Σ must be symmetric positive definite.
        if not torch.allclose(self.noise_cov, self.noise_cov.transpose(1, 2), rtol=1e-5, atol=1e-12):
            raise ValueError("noise_cov must be symmetric")
        if bool((torch.linalg.cholesky_ex(self.noise_cov.to(torch.float64)).info > 0).any()):
            raise ValueError("noise_cov must be positive definite")
        if self.basis is not None and tuple(self.basis.shape) != (B, C, C):
            raise ValueError(f"basis must be ({B}, {C}, {C}), got {tuple(self.basis.shape)}")
        if self.spectral not in ("3d", "pca2d"):
            raise ValueError(f"spectral must be '3d' or 'pca2d', got {self.spectral!r}")
        if self.radial is not None:
            from .sar import RADIAL_NODES

            if tuple(self.radial.shape) != (B, len(RADIAL_NODES), C, C):
                raise ValueError(f"radial must be ({B}, {len(RADIAL_NODES)}, {C}, {C}), got {tuple(self.radial.shape)}")

    @property
    def channels(self) -> int:
        return self.support.planes

    @property
    def sigma2(self) -> torch.Tensor:
        """Per-plane noise variances, the diagonal of ``noise_cov`` ``(B, C)``."""
        return torch.diagonal(self.noise_cov, dim1=1, dim2=2)

    def to_dict(self, b: int = 0) -> dict[str, Any]:
        """Plain floats of image ``b``: ``coef`` keyed ``(i, j, (s1, s2))``, ``sigma2``, ``noise_cov``, ``mean``."""
        c = self.coef[b].tolist()
        out = {"coef": {(i, j, s): c[k] for k, (i, j, s) in enumerate(self.support.terms)},
               "sigma2": self.sigma2[b].tolist(), "noise_cov": self.noise_cov[b].tolist(),
               "mean": self.mean[b].tolist(), "spectral": self.spectral}
        if self.basis is not None:
            out["basis"] = self.basis[b].tolist()
        if self.shrink is not None:
            out["shrink"] = float(self.shrink[b])
        return out

    def transfer(self, size) -> torch.Tensor:
        """``B_t = I − Σ_s A_s exp(+i ω_st)`` on the full grid of ``size``: ``(B, H, W, C, C)`` complex128."""
        return car_transfer(self.coef, self.support, size)

    def stability(self, size=None) -> dict[str, torch.Tensor]:
        """``min_abs_det``, ``cond`` (of ``B_t`` on the grid of ``size``, default 128×128) and
        ``spectral_radius`` of the causal recursion (stable iff < 1), each ``(B,)`` float64."""
        m = self.transfer(size or CHECK_GRID)
        det, rad = _validity(self.coef, self.support, size or CHECK_GRID)
        sv = torch.linalg.svdvals(m)
        cond = (sv[..., 0] / sv[..., -1].clamp_min(1e-300)).flatten(1).amax(1)
        return {"min_abs_det": det, "cond": cond, "spectral_radius": rad}

    def spectral_density(self, size) -> torch.Tensor:
        """``S_t = B_t^{-1} Σ B_t^{-H}`` (rotated back by the KL basis for ``pca2d``), ``(B, H, W, C, C)``."""
        _, inv = _det_inv(self.transfer(size))
        Mr = _radial_filter(self.radial, check_size(size))
        if Mr is not None:
            inv = Mr.to(inv.dtype) @ inv
        S = inv @ self.noise_cov.to(torch.complex128)[:, None, None] @ inv.conj().transpose(-1, -2)
        if self.basis is not None:
            U = self.basis.to(torch.complex128)[:, None, None]
            S = U @ S @ U.transpose(-1, -2)
        return S


# ---------------------------------------------------------------------------- estimation
def _margins(offs) -> tuple[int, int, int, int]:
    """Rows above/below and columns left/right that the offsets reach out of a pixel."""
    return (max(0, max(-s1 for s1, _ in offs)), max(0, max(s1 for s1, _ in offs)),
            max(0, max(-s2 for _, s2 in offs)), max(0, max(s2 for _, s2 in offs)))


def car_gram(x: torch.Tensor, support: Support, mean: torch.Tensor | None = None,
             basis: torch.Tensor | None = None, block: int = 64) -> tuple[torch.Tensor, int]:
    """``Σ_r [Y_r; X_r][Y_r; X_r]^T`` over the pixels whose whole support is inside the image.

    ``Y = basis^T (x − mean)`` (KL planes) or ``x − mean``, formed in float64 block by block of
    rows, so the stacked shifted copies stay in cache instead of one 12-plane copy of the
    whole image. ``X_r`` stacks ``Y_{r⊕s}`` over ``support.spatial_offsets()`` (plane fastest).

    Shape:
        x ``(B, C, H, W)``; mean ``(B, C)``; basis ``(B, C, C)``; returns float64
        ``(B, C(1+η), C(1+η))`` and the number n of pixels used.
    """
    B, C, H, W = x.shape
    offs = support.spatial_offsets()
    top, bot, left, right = _margins(offs)
    h, w = H - top - bot, W - left - right
    if h < 1 or w < 1:
        raise ValueError(f"image {H}x{W} is too small for the support (radius {support.radius})")
    m = (1 + len(offs)) * C
    V = torch.zeros(B, m, m, dtype=torch.float64, device=x.device)
    mu = None if mean is None else mean.to(torch.float64)[..., None, None]
    Ut = None if basis is None else basis.to(torch.float64).transpose(1, 2)
    for r0 in range(top, H - bot, block):
        r1 = min(H - bot, r0 + block)
        yb = x[:, :, r0 - top:r1 + bot].to(torch.float64)
        if mu is not None:
            yb = yb - mu
        if Ut is not None:
            yb = torch.einsum("bdc,bchw->bdhw", Ut, yb)
        nb = r1 - r0
        views = [yb[:, :, top + s1:top + s1 + nb, left + s2:W - right + s2] for s1, s2 in [(0, 0)] + offs]
        D = torch.stack(views, dim=1).reshape(B, m, nb * w)
        V.baddbmm_(D, D.transpose(1, 2))
    return V, h * w


def _with_prior(V: torch.Tensor, prior) -> torch.Tensor:
    m = V.shape[-1]
    if isinstance(prior, torch.Tensor):
        if tuple(prior.shape) != (m, m):
            raise ValueError(f"prior V0 must be ({m}, {m}), got {tuple(prior.shape)}")
        return V + prior.to(V)
    # Relative ridge: v times the mean diagonal of the Gram matrix, so the estimate is
    # equivariant to the image scale (an absolute v·I would dominate dark, low-contrast images).
    level = torch.diagonal(V, dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)  # (B,)
    return V + float(prior) * level[:, None, None] * torch.eye(m, dtype=V.dtype, device=V.device)


def _lambda(V: torch.Tensor, coef: torch.Tensor, support: Support) -> torch.Tensor:
    """``λ = [I, −γ] V [I, −γ]^T`` (symmetrised), ``(B, C, C)``."""
    B, C = V.shape[0], support.planes
    P = torch.cat([torch.eye(C, dtype=V.dtype, device=V.device).expand(B, C, C), -_gamma(coef, support)], dim=2)
    lam = P @ V @ P.transpose(1, 2)
    return 0.5 * (lam + lam.transpose(1, 2))


def _solve(V: torch.Tensor, support: Support) -> torch.Tensor:
    """Per plane ``γ̂_i = V_x^{-1} V_xy`` on that plane's regressors; ``(B, T)`` in terms order."""
    B, C = V.shape[0], support.planes
    _, cols = _layout(support)
    Vxy, Vx = V[:, C:, :C], V[:, C:, C:]
    coef = V.new_zeros(B, support.num_terms)
    k = 0
    for i in range(C):
        idx = [cols[t] for t, (a, _, _) in enumerate(support.terms) if a == i]
        n_i = len(idx)
        if n_i:
            sel = torch.tensor(idx, device=V.device)
            G = Vx.index_select(1, sel).index_select(2, sel)
            rhs = Vxy.index_select(1, sel)[:, :, i]
            sol = torch.linalg.solve(G, rhs.unsqueeze(-1)).squeeze(-1)
            if not torch.isfinite(sol).all():
                raise ValueError(f"non-finite CAR estimate for plane {i}: ill-conditioned normal equations")
            coef[:, k:k + n_i] = sol
        k += n_i
    return coef


def car_fit(z: torch.Tensor, support: Support, prior: float | torch.Tensor = DEFAULT_PRIOR,
            beta0: float = DEFAULT_BETA0) -> dict[str, Any]:
    """Analytical Bayesian CAR estimate from zero-mean planes (functional core of :class:`CAREstimator`).

    ``V = Σ_r [Y_r; X_r][Y_r; X_r]^T + V0`` over the pixels whose whole support is inside the
    image (no torus); per plane ``γ̂_i = V_x^{-1} V_xy`` restricted to that plane's regressors
    (for a support where every plane uses every plane at every offset this is the joint
    estimate ``γ̂^T = V_x^{-1} V_xy``); ``Σ̂ = λ / β`` with ``λ = [I, −γ̂] V [I, −γ̂]^T`` (equal to
    ``V_y − V_xy^T V_x^{-1} V_xy`` in the joint case) and ``β = β0 + n − 1``.

    Shape:
        z ``(B, C, H, W)``; returns ``coef (B, T)``, ``noise_cov (B, C, C)`` float64, ``beta``
        and ``V`` (prior included).
    """
    G, n = car_gram(z, support)
    return _fit_from_gram(G, n, support, prior, beta0)


def _fit_from_gram(G: torch.Tensor, n: int, support: Support, prior, beta0: float) -> dict[str, Any]:
    V = _with_prior(G, prior)
    coef = _solve(V, support)
    beta = float(beta0) + n - 1
    return {"coef": coef, "noise_cov": _lambda(V, coef, support) / beta, "beta": beta, "V": V}


class CAREstimator(nn.Module):
    """Estimate 3D CAR parameters (analytical Bayesian estimate) from an image batch.

    Parameters
    ----------
    support : Support, optional
        Causal support. Default: chosen from the data (:func:`torchbtf.support.select_support`,
        causal, at most 8 offsets within radius 4, model at most ``support_bytes``); with
        ``support_bytes=None``, ``Support.nearest(3, planes=C, kind="causal")``: offsets
        ``(-1, 0), (0, -1), (-1, -1)``, every plane on every plane (the paper's "3 neighbours").
    prior : float or Tensor
        The normal-Wishart prior ``V0``: a float ``v`` means ``v·ḡ·I`` with ``ḡ`` the mean
        diagonal entry of ``Σ_r [Y; X][Y; X]^T`` (default ``1e-6``: a weak ridge that keeps
        ``V_x`` invertible, relative so that the estimate is equivariant to the image scale),
        or a full ``(C(1+η), C(1+η))`` matrix (absolute).
    beta0 : float
        Prior degrees of freedom ``β0 > 1`` (default 2); ``Σ̂ = λ / (β0 + n − 1)``.
    spectral : {"3d", "pca2d"}
        ``"pca2d"``: KL-decorrelate the planes and fit independent 2D models (the support's
        diagonal pairs; independent noise).
    stabilize : bool
        If the fit is invalid (``min |det B_t| < tol`` on a 128×128 grid, or a diverging
        recursion), shrink the coefficients just enough (to ``10·tol``) instead of raising.
        Also shrunk, as the SAR's (:data:`torchbtf.models.sar.SPREAD_FRACTION`): a fit whose
        density is concentrated in far fewer frequencies than the crop's periodogram (a
        near-unit-root line at a real frequency would hold most of the variance).
    tol : float
        Validity tolerance on ``min_t |det B_t|``.
    calibrate : bool
        Scale ``Σ̂`` (:func:`calibrate_noise_cov`) so that the implied variance of every plane
        (on the fit lattice up to 128², DC excluded) equals its sample variance: the Bayesian
        ``Σ̂`` is the one-step prediction error, which gives the right field variance only for
        a well-specified model (measured on real textures: 0.25–1.2×, docs/real_textures.md).
        The implied variance is that of the synthesis ``CARSynthesizer(method="auto")`` will
        use for the fit (:func:`car_synthesis_method`): the stationary field seen through an
        ``H × W`` window (Fejér-weighted density on a grid up to 4× finer) for the recursion,
        the density sampled on the ``H × W`` torus for the spectral draw.

    Shape:
        ``forward(x)``: ``x (B, C, H, W)`` → :class:`CARParams` batched over B, in x's dtype.

    Examples
    --------
    >>> p = CAREstimator(Support.nearest(3, planes=3, kind="causal"))(torch.rand(2, 3, 32, 32))
    >>> p.coef.shape, p.noise_cov.shape
    (torch.Size([2, 27]), torch.Size([2, 3, 3]))
    """

    def __init__(self, support: Support | None = None, prior: float | torch.Tensor = DEFAULT_PRIOR,
                 beta0: float = DEFAULT_BETA0, spectral: str = "3d", stabilize: bool = False,
                 tol: float = DEFAULT_TOL, calibrate: bool = True,
                 support_bytes: int | None = 1400, band_limit: bool = True):
        super().__init__()
        if spectral not in ("3d", "pca2d"):
            raise ValueError(f"spectral must be '3d' or 'pca2d', got {spectral!r}")
        if support is not None:
            if not isinstance(support, Support):
                raise TypeError(f"support must be a Support, got {type(support).__name__}")
            _check_causal(support)
        if not beta0 > 1:
            raise ValueError(f"beta0 must be > 1, got {beta0!r}")
        if not isinstance(prior, torch.Tensor) and not float(prior) >= 0:
            raise ValueError(f"prior must be a non-negative float or a matrix, got {prior!r}")
        self.support, self.prior, self.beta0 = support, prior, float(beta0)
        self.spectral, self.stabilize, self.tol = spectral, stabilize, float(tol)
        self.calibrate = bool(calibrate)
        self.support_bytes = support_bytes
        self.band_limit = bool(band_limit)

    def _support_for(self, C: int, x: torch.Tensor | None = None) -> Support:
        if self.support is None and x is not None and self.support_bytes and min(x.shape[-2:]) >= 16:
            x = check_images(x)  # NaN/Inf: the usual error, before the selection sees them
            # Data-driven default (torchbtf.support.select_support), radius bounded (see __init__).
            sup = select_support(x, kind="causal", planes=C, cross=self.spectral == "3d", max_offsets=8, radius=4,
                                 max_bytes=self.support_bytes)
            return sup.diagonal() if getattr(self, "spectral", "pca2d") == "pca2d" else sup
        sup = self.support or Support.nearest(3, planes=C, kind="causal")
        if sup.planes != C:
            raise ValueError(f"support is for {sup.planes} planes but the images have {C} channels")
        if self.spectral == "pca2d":
            sup = sup.diagonal()
            _check_causal(sup)
        return sup

    def forward(self, x: torch.Tensor) -> CARParams:
        support = self._support_for(x.shape[-3] if x.dim() >= 3 else 0, x if isinstance(x, torch.Tensor) and x.dim() == 4 else None)
        x = check_images(x, min_size=2 * support.radius + 2)
        if self.spectral == "pca2d":
            mean, basis = kl_basis(x)
        else:
            mean, basis = x.mean(dim=(-2, -1), dtype=torch.float64), None
        G, n = car_gram(x, support, mean, basis)
        _check_texture(G, n, mean, basis, x.dtype)
        fit = _fit_from_gram(G, n, support, self.prior, self.beta0)
        coef, cov = fit["coef"], fit["noise_cov"]
        if self.spectral == "pca2d":
            cov = torch.diag_embed(torch.diagonal(cov, dim1=1, dim2=2))  # independent 2D models
        shrink = torch.ones(coef.shape[0], dtype=torch.float64, device=coef.device)
        region = _region(support, tol=self.tol)
        rad = _spectral_radius(coef, support)
        bad = ~region.contains(coef) | (rad >= RADIUS_MARGIN)
        # With stabilize, SAR's spread guard (sar.SPREAD_FRACTION): a near-unit-root fit whose
        # density is far more concentrated than the crop's periodogram (a spectral line, where the
        # recursion's radius bound stopped the shrink, holding most of the variance) is shrunk on.
        from . import sar

        min_spread = None
        concentrated = torch.zeros_like(bad)
        if self.stabilize and sar.SPREAD_FRACTION > 0:
            sgrid, min_spread = sar.spread_floor(periodic_component(_model_planes(x, basis)))

            def spread_ratio(cb, j):  # worst plane's spread over its floor, with Σ̂ the residual's of cb
                cv = _lambda(fit["V"][j], cb, support) / fit["beta"]
                if self.spectral == "pca2d":
                    cv = torch.diag_embed(torch.diagonal(cv, dim1=1, dim2=2))
                return (_density_spread(cb, cv, support, sgrid) / min_spread[j]).amin(1)

            ok = (~bad).nonzero().flatten()
            if len(ok):
                concentrated[ok] = spread_ratio(coef[ok], ok) < 1
        region_bad, bad = bad, bad | concentrated
        if bad.any():
            if not self.stabilize:
                b = int(bad.nonzero()[0])
                if float(rad[b]) >= RADIUS_MARGIN:
                    what = f"the causal recursion diverges: spectral radius {float(rad[b]):.6g} (must be < 1)"
                else:
                    what = (f"outside the stationary region: min_t |det B_t| = {float(region.margin(coef[b:b + 1])):.3g} "
                            f"on the way from 0 (tolerance {self.tol:g})")
                raise UnstableModelError(f"fitted CAR model of image {b} is unstable: {what}; "
                                         "pass stabilize=True to shrink the coefficients")
            idx = bad.nonzero().flatten()
            rb = region_bad.nonzero().flatten()  # (the others are in the region: only the spread binds)
            if len(rb):
                shrink[rb] = region.shrink(coef[rb], tol=10 * self.tol, steps=24, accept=_recursion_ok(coef[rb], support))
            if min_spread is not None:  # below that, the spread guard's factor (bisected to 2^-12, as SAR's)
                j = idx[spread_ratio(coef[idx] * shrink[idx, None], idx) < 1]
                if len(j):
                    base = coef[j] * shrink[j, None]
                    shrink[j] = shrink[j] * sar._shrink_each(lambda c: spread_ratio(base * c[:, None], j), len(j),
                                                             1.0, 12, coef.device)
            coef = coef * shrink[:, None]
            # Σ̂ must be the residual covariance of the shrunk coefficients.
            cov = _lambda(fit["V"], coef, support) / fit["beta"]
            if self.spectral == "pca2d":
                cov = torch.diag_embed(torch.diagonal(cov, dim1=1, dim2=2))
        h, w = x.shape[-2:]
        # The crop's sample variances of the (KL) planes: over every pixel, not only the Gram
        # matrix's interior (a blurred 64² brick crop's interior has 0.88x the crop's variance).
        target = _model_planes(x, basis).square().mean((-2, -1))
        grid = (max(h, min(4 * h, 256)), max(w, min(4 * w, 256)))
        # Exact for the synthesis that method "auto" will use: the recursion's stationary field
        # seen through an h×w window, or the spectral draw on the h×w torus (DC excluded).
        spec = car_synthesis_method(coef.to(x.dtype).to(torch.float64), support)  # as stored
        rec = ~spec

        def calib(cov, radial):
            cov = cov.clone()
            for sel, size, win in ((rec, grid, (h, w)), (spec, (h, w), None)):
                if bool(sel.any()):
                    cov[sel] = calibrate_noise_cov(coef[sel], cov[sel], support, size, target[sel], window=win,
                                                   radial=None if radial is None else radial[sel])[0]
            return cov

        radial = None
        if getattr(self, "band_limit", False) and min(h, w) >= 16:
            radial = _fit_band(x, mean, basis, coef, cov, support, spec if BAND_MOISAN else None)
        if self.calibrate and radial is None:
            cov = calib(cov, None)
        elif self.calibrate:
            # With the factor, one amplitude per plane folded into its rows (D M): exact, always
            # feasible, and it keeps the fitted ring cross-spectra's coherence (a D Σ D on the noise
            # would move it through the CAR's coupling).
            err = torch.zeros_like(target)
            for sel, size, win in ((rec, grid, (h, w)), (spec, (h, w), None)):
                if bool(sel.any()):
                    err[sel] = calibrate_noise_cov(coef[sel], cov[sel], support, size, target[sel], iters=0,
                                                   window=win, radial=radial[sel])[1]
            d = torch.where(target > 0, (1 + err).clamp_min(1e-300).rsqrt(), torch.ones_like(err))
            radial = d[:, None, :, None] * radial
        dt = x.dtype
        return CARParams(coef=coef.to(dt), noise_cov=cov.to(dt), mean=mean.to(dt), support=support,
                         basis=None if basis is None else basis.to(dt), shrink=shrink.to(dt),
                         spectral=self.spectral, beta=fit["beta"], radial=None if radial is None else radial.to(dt))

    def extra_repr(self) -> str:
        return f"spectral={self.spectral!r}, stabilize={self.stabilize}, tol={self.tol:g}, support={self.support!r}"


def _model_planes(x: torch.Tensor, basis: torch.Tensor | None) -> torch.Tensor:
    """The zero-mean planes the CAR models, float64: colour planes (``3d``) or KL components (``pca2d``)."""
    raw = x.to(torch.float64) - x.to(torch.float64).mean((-2, -1), keepdim=True)
    if basis is not None:
        raw = torch.einsum("bck,bchw->bkhw", basis.to(torch.float64), raw)
    return raw


def _fit_band(x: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor | None, coef: torch.Tensor,
              cov: torch.Tensor, support: Support, moisan: torch.Tensor | None = None) -> torch.Tensor:
    """The CAR's colour band-limit factor (:func:`fit_colour_band`) ``(B, K, C, C)``, on the colour
    planes (``3d``) or the KL planes (``pca2d``).

    ``moisan (B,)`` bool: the images whose factor is fitted so that the model's *tiles* have the
    crop's Moisan spectrum (``fit_colour_band(moisan=True, view="torus")``): those drawn by the
    spectrum (:func:`car_synthesis_method`), whose output is a seamless tile."""
    from .sar import RADIAL_NODES, band_grid

    H, W = x.shape[-2:]
    raw = _model_planes(x, basis)
    _, inv = _det_inv(car_transfer(coef, support, band_grid(H, W), half=True))
    Fm = inv @ torch.linalg.cholesky(cov.to(torch.float64)).to(inv.dtype)[:, None, None]
    if moisan is None:
        return fit_colour_band(raw, Fm)
    out = raw.new_empty(raw.shape[0], len(RADIAL_NODES), raw.shape[1], raw.shape[1])
    if bool(moisan.any()):
        out[moisan] = fit_colour_band(raw[moisan], Fm[moisan], moisan=True, view="torus")
    if not bool(moisan.all()):  # the recursion's (crops): the periodic planes' periodogram
        out[~moisan] = fit_colour_band(raw[~moisan], Fm[~moisan])
    return out


# ---------------------------------------------------------------------------- synthesis
def car_recursion(coef: torch.Tensor, support: Support, noise: torch.Tensor,
                  guard: float | None = None) -> torch.Tensor:
    """Run ``Y_r = Σ_s A_s Y_{r⊕s} + e_r`` in raster order on a rectangle, zero outside it.

    Vectorised along wavefronts ``t = w·r1 + r2`` (:func:`wavefront_slope`): the field is kept
    in skewed coordinates ``Z[t, r1]``, where every neighbour is a constant shift, so each of
    the ``w·(H − 1) + W`` steps is one gather of a small strided window and one matmul.

    Parameters
    ----------
    coef : Tensor ``(B, T)``
        Coefficients in ``support.terms`` order.
    support : Support
        Causal support.
    noise : Tensor ``(B, C, H, W)``
        The driving noise ``e`` (already coloured by ``Σ^{1/2}``).
    guard : float, optional
        Raise :class:`UnstableModelError` if any ``|Y|`` exceeds it (divergence guard; checked
        on every 256th wavefront and on the result).

    Shape:
        returns ``(B, C, H, W)`` in noise's dtype.

    Examples
    --------
    >>> sup = Support.nearest(3, planes=1, kind="causal")
    >>> y = car_recursion(torch.tensor([[0.3, 0.3, -0.1]]), sup, torch.randn(1, 1, 8, 8))
    >>> y.shape
    torch.Size([1, 1, 8, 8])
    """
    B, C, H, W = noise.shape
    dt, dev = noise.dtype, noise.device
    offs, _ = _layout(support)
    w = wavefront_slope(offs)
    d = support.planes
    if C != d:
        raise ValueError(f"noise has {C} planes but the support has {d}")
    g = _gamma(coef.to(dt), support).reshape(B, d, len(offs), d)  # (B, i, k, j)
    T = w * (H - 1) + W
    delta = [w * s1 + s2 for s1, s2 in offs]  # wavefront shift of each neighbour (< 0)
    pt = -min(delta)
    pr = max(abs(s1) for s1, _ in offs)
    Hp = H + 2 * pr
    Z = torch.zeros(pt + T, B, Hp, C, dtype=dt, device=dev)
    # Every neighbour of the pixels of wavefront t lies in the window of wavefronts
    # t + δmin .. t + δmax and r1 shifts amin .. amax: one strided view (n, G, K·C) of Z reads
    # them all, flattened to (n, G·K·C) and multiplied by the matching (zero-padded) layout of
    # γ — one matmul per step whatever the support.
    dmin, dmax = min(delta), max(delta)
    amin, amax = min(s1 for s1, _ in offs), max(s1 for s1, _ in offs)
    G, K = dmax - dmin + 1, amax - amin + 1
    blk = g.new_zeros(B, G, K, d, d)  # (B, δ, shift, j, i)
    for k, (s1, _) in enumerate(offs):
        blk[:, delta[k] - dmin, s1 - amin] = g[:, :, k, :].transpose(1, 2)
    blk = blk.reshape(B, G * K * d, d)
    sT, sB = B * Hp * C, Hp * C
    # The image pixels inside the skewed buffer: Y[b, c, r1, r2] = Z[pt + w r1 + r2, b, pr + r1, c].
    # The noise is written there first, so a step only adds γ X to its wavefront (entries
    # outside the rectangle stay zero: the boundary condition).
    image = Z.as_strided((B, C, H, W), (sB, 1, w * sT + C, sT), pt * sT + pr * C)
    image.copy_(noise)
    single = B == 1
    blk0 = blk[0]
    GKC = G * K * C
    check = 256
    for t in range(T):
        # Rows r1 of wavefront t that are inside the rectangle: 0 <= t − w r1 < W.
        lo = 0 if w == 0 else max(0, -((W - 1 - t) // w))
        hi = H if w == 0 else min(H, t // w + 1)
        n = hi - lo
        o_out = (pt + t) * sT + (pr + lo) * C
        o_x = (pt + t + dmin) * sT + (pr + lo + amin) * C
        # Views by as_strided on the flat storage: cheaper per step than multi-dim indexing;
        # 2-D addmm has less per-call overhead than baddbmm.
        if single:
            out = Z.as_strided((n, C), (C, 1), o_out)
            out.addmm_(Z.as_strided((n, G, K * C), (C, sT, 1), o_x).reshape(n, GKC), blk0)
        else:
            out = Z.as_strided((B, n, C), (sB, C, 1), o_out)
            out.baddbmm_(Z.as_strided((B, n, G, K * C), (sB, C, sT, 1), o_x).reshape(B, n, GKC), blk)
        if guard is not None and t % check == check - 1:
            _guard(out, guard)  # early exit on a diverging recursion; the output is checked below
    out = image.contiguous()
    if guard is not None:
        _guard(out, guard)
    return out


def _guard(z: torch.Tensor, limit: float) -> None:
    lo, hi = torch.aminmax(z)
    m = max(-float(lo), float(hi))
    if not math.isfinite(m) or m > limit:
        raise UnstableModelError(f"the CAR recursion diverges: |Y| reached {float(m):.3g} > guard {limit:.3g}")


def _stationary_std(params: CARParams) -> torch.Tensor:
    """Largest marginal standard deviation of the (KL) planes before the band-limit factor (what
    the recursion itself produces), from the spectral density on a 32² grid."""
    _, inv = _det_inv(car_transfer(params.coef, params.support, (32, 32)))
    S = inv @ params.noise_cov.to(torch.complex128)[:, None, None] @ inv.conj().transpose(-1, -2)
    return torch.diagonal(S.real.mean((1, 2)), dim1=-2, dim2=-1).amax().clamp_min(0).sqrt()


def car_synthesis_method(coef: torch.Tensor, support: Support, margin: int = DEFAULT_MARGIN,
                         radius: torch.Tensor | None = None) -> torch.Tensor:
    """Per batch entry, whether ``method="auto"`` synthesizes by the spectrum (True) or the recursion.

    The recursion from zeros is stationary to within its start-up transient, whose amplitude
    after the ``margin`` discarded rows decays as ``ρ^margin`` (``ρ``: the recursion's spectral
    radius, :func:`_spectral_radius`). Where that is above :data:`BURN_IN_TOL` (``ρ`` above
    0.866 for the default margin of 32: near-unit-root fits of band-limited images, whose
    recursion would give 0.6–0.8× the stationary std, docs/real_textures.md) the field is drawn
    from the exact stationary spectral density on the output torus instead. Shape: ``(B,)`` bool.
    """
    rad = _spectral_radius(coef, support) if radius is None else radius
    return rad.to(torch.float64).clamp(0, 1) ** margin > BURN_IN_TOL


def car_spectral_filter(params: CARParams, size: tuple[int, int]) -> torch.Tensor:
    """``M_t B_t^{-1} Σ^{1/2}`` on the rfft half grid of ``size``: the spectral draw's filter.

    Shape: complex128 ``(B, H, W // 2 + 1, C, C)``.
    """
    H, W = size
    _, inv = _det_inv(car_transfer(params.coef, params.support, (H, W), half=True))  # (B, H, Wr, C, C)
    Mr = _radial_filter(params.radial, (H, W), half=True)
    if Mr is not None:
        inv = Mr.to(inv.dtype) @ inv
    L = torch.linalg.cholesky(params.noise_cov.to(torch.float64)).to(torch.complex128)
    return inv @ L[:, None, None]


def car_spectral_power(F: torch.Tensor, W: int) -> torch.Tensor:
    """Each plane's expected power per ring (:func:`plane_power` ``rings=True``) of a draw through
    the spectral filter ``F (B, H, W // 2 + 1, C, C)`` (:func:`car_spectral_filter`): ``(B, C, K)``."""
    return plane_power(F.permute(0, 3, 4, 1, 2), W, rings=True)


def _car_spectral(params: CARParams, size: tuple[int, int], generator: torch.Generator | None,
                  F: torch.Tensor | None = None, noise_kind: str = DEFAULT_NOISE,
                  power: torch.Tensor | None = None) -> torch.Tensor:
    """The torus CAR ``B Y = e`` on ``size`` by FFT: ``Ŷ_t = B_t^{-1} Σ^{1/2} ε̂_t``, DC dropped (the mean's).

    Its covariance is the model's spectral density sampled on the output grid, exactly (what
    :func:`calibrate_noise_cov` with ``window=None`` calibrates). ``F``: its
    :func:`car_spectral_filter` if already built (a synthesizer's cache), ``power`` its
    :func:`car_spectral_power`. Random-phase draws of several planes are matched to that power
    per plane and ring (:func:`match_plane_power`, as the SAR's): the colour coupling's cross
    terms otherwise leave a plane's draw a few % off (blurred coffee: 4-draw std 0.90×).
    Shape: ``(B, C, H, W)`` (KL planes for ``pca2d``), in ``params.dtype``.
    """
    H, W = size
    B, C = params.mean.shape
    dt, dev = params.dtype, params.device
    if F is None:
        F = car_spectral_filter(params, (H, W))
    if noise_kind == "phase":  # random-phase noise: every draw has the spectrum exactly
        E = white_spectrum((B, C, H, W), torch.float64, dev, generator, kind="phase")
    else:
        eps = torch.randn(B, C, H, W, generator=generator, dtype=dt, device=dev)
        E = torch.fft.rfft2(eps.to(torch.float64))
    Y = torch.einsum("bhwij,bjhw->bihw", F, E)
    if noise_kind == "phase" and C > 1 and params.basis is None:
        match_plane_power(Y, (car_spectral_power(F, W) if power is None else power) * (H * W), W)
    Y[..., 0, 0] = 0
    return torch.fft.irfft2(Y, s=(H, W)).to(dt)


def car_window_variance(params: CARParams, size) -> torch.Tensor:
    """The expected sample variance of each (KL) plane of an ``H × W`` window of the recursion's
    stationary field around its own mean, band factor included (:func:`calibrate_noise_cov`'s
    ``window``: what :class:`CAREstimator` calibrates at the fit's size), float64 ``(B, C)``."""
    H, W = check_size(size)
    grid = (max(H, min(4 * H, 256)), max(W, min(4 * W, 256)))
    ones = torch.ones(params.mean.shape, dtype=torch.float64, device=params.device)
    radial = None if params.radial is None else params.radial.to(torch.float64)
    err = calibrate_noise_cov(params.coef.to(torch.float64), params.noise_cov.to(torch.float64), params.support,
                              grid, ones, iters=0, window=(H, W), radial=radial)[1]
    return 1 + err


def car_window_power(params: CARParams, size) -> torch.Tensor:
    """Each (KL) plane's expected power per ring (``|Ẑ|²`` of the unnormalised DFT, the rings of
    :func:`plane_power`) of an ``H × W`` window of the recursion's stationary field, its mean
    removed: the density, band factor included, convolved with the window's Fejér kernels
    (:func:`crop_density`, from the covariance on a grid of at least twice the window's).
    Float64 ``(B, C, K)``; its sum is ``H W`` times :func:`car_window_variance` (to the grids'
    difference)."""
    H, W = check_size(size)
    grid = (max(2 * H, min(4 * H, 256)), max(2 * W, min(4 * W, 256)))
    F = car_spectral_filter(params, grid)  # (B, G1, G2 // 2 + 1, C, C)
    S = torch.view_as_real(F).square().sum((-2, -1)).permute(0, 3, 1, 2)  # (B, C, G1, G2 // 2 + 1)
    K = crop_density(torch.fft.irfft2(S, s=grid), H, W)[..., : W // 2 + 1]
    return _ring_sums(K, W) * (H * W)


def car_synthesize(params: CARParams, size, generator: torch.Generator | None = None,
                   margin: int = DEFAULT_MARGIN, tol: float = DEFAULT_TOL / 10, guard: float = 1e3,
                   method: str = "auto", spectral_filter=None, noise_kind: str = DEFAULT_NOISE,
                   window_power=None) -> torch.Tensor:
    """Draw one CAR field per batch entry (functional core).

    ``method="recursion"``: the causal recursion runs on ``(H + margin) × (W + 2·margin)`` from
    zeros and the start-up margin (top, left, right) is discarded, so the output is (close to)
    stationary; the output's sample mean is set to ``params.mean`` (as the torus draws': the
    calibrated variance is the window's around its own mean). ``"spectral"``: the exact stationary spectrum on the ``H × W`` torus by FFT
    (a periodic tile; ``B_t^{-1} Σ^{1/2}`` times white noise). ``"auto"`` (default): the
    recursion where its start-up transient dies out within the margin, the spectrum otherwise
    (:func:`car_synthesis_method`; :class:`CAREstimator` calibrates each fit's variance for the
    method ``"auto"`` will use). ``spectral_filter``: a callable returning the spectral draw's
    :func:`car_spectral_filter` at ``size`` and its :func:`car_spectral_power` (a synthesizer's cache), used where a batch is drawn
    spectrally as a whole. ``noise_kind``: the spectral draw's white noise, ``"phase"`` (default,
    random-phase noise: the draw has the model's spectrum on the torus exactly, each colour plane
    matched to its ring powers) or ``"gaussian"``; the recursion always draws Gaussian noise (its
    input is in the pixel domain), and with ``"phase"`` each plane of its window is matched to
    the window's expected ring powers (:func:`car_window_power`; ``window_power``: a callable
    returning them, a synthesizer's cache; windows up to :data:`WINDOW_MATCH_MAX` pixels), so
    every draw has the window's expected variance.

    Shape:
        returns ``(B, C, H, W)`` in ``params.dtype``.

    Raises
    ------
    UnstableModelError
        if ``min |det B_t| < tol``, the recursion's spectral radius is ≥ 1, or the recursion
        exceeds ``guard`` stationary standard deviations.
    """
    H, W = check_size(size)
    if not isinstance(margin, int) or margin < 0:
        raise ValueError(f"margin must be a non-negative int, got {margin!r}")
    if method not in SYNTHESIS_METHODS:
        raise ValueError(f"method must be one of {SYNTHESIS_METHODS}, got {method!r}")
    check_noise_kind(noise_kind)
    # A 64² grid (a subgrid of the estimator's 128² check grid, so a stabilized fit passes).
    det, rad = _validity(params.coef, params.support, (64, 64))
    if (det < tol).any() or (rad >= 1).any():
        b = int(((det < tol) | (rad >= 1)).nonzero()[0])
        raise UnstableModelError(
            f"CAR params of batch entry {b} are invalid: min_t |det B_t| = {float(det[b]):.3g} "
            f"(tolerance {tol:g}), recursion spectral radius {float(rad[b]):.4g} (must be < 1)")
    dt, dev = params.dtype, params.device
    B, C = params.mean.shape
    spectral = torch.full((B,), method == "spectral", dtype=torch.bool, device=dev) if method != "auto" \
        else car_synthesis_method(params.coef, params.support, margin, rad).to(dev)
    if bool(spectral.all()):
        F, P = (None, None) if spectral_filter is None else spectral_filter()
        z = _car_spectral(params, (H, W), generator, F, noise_kind, P)
    else:
        # With a band-limit factor the recursion also runs a bottom margin: the factor is applied by
        # FFT on the whole rectangle, whose wrap-around then stays in the discarded margins.
        bottom = margin if params.radial is not None else 0
        He, We = H + margin + bottom, W + 2 * margin
        L = torch.linalg.cholesky(params.noise_cov.to(torch.float64)).to(dt)
        eps = torch.randn(B, He, We, C, generator=generator, dtype=dt, device=dev)
        e = (eps @ L.transpose(1, 2)[:, None]).permute(0, 3, 1, 2)
        limit = guard * float(_stationary_std(params))
        z = car_recursion(params.coef, params.support, e, guard=limit)
        Mr = _radial_filter(params.radial, (He, We), half=True)
        if Mr is not None:
            Z = torch.einsum("bhwij,bjhw->bihw", Mr.to(torch.complex128), torch.fft.rfft2(z.to(torch.float64)))
            z = torch.fft.irfft2(Z, s=(He, We)).to(dt)
        # The window's own mean is the model's (the variance is calibrated around it, Fejér); its
        # random offset, which the band factor's lowest ring amplifies, is not texture.
        z = z[:, :, margin:margin + H, margin:margin + W]
        z = z - z.mean((-2, -1), keepdim=True)
        if noise_kind == "phase" and H * W <= WINDOW_MATCH_MAX:
            # Each plane of the window at its expected ring powers (the pixel-domain noise's draw
            # leaves its variance 10-15 % off per draw on a shaded 64² colour crop): as the
            # spectral draws' match, per ring, so a lucky lowest ring moves no other.
            P = car_window_power(params, (H, W)) if window_power is None else window_power()
            Z = torch.fft.rfft2(z.to(torch.float64))
            match_plane_power(Z, P.to(Z.device), W)
            z = torch.fft.irfft2(Z, s=(H, W)).to(dt)
        if bool(spectral.any()):  # a mixed batch: the near-unit-root entries from their spectrum
            z = torch.where(spectral[:, None, None, None],
                            _car_spectral(params, (H, W), generator, noise_kind=noise_kind), z)
    if params.basis is not None:
        return kl_inverse(z, params.mean, params.basis)
    return z + params.mean.to(dt)[..., None, None]


class CARSynthesizer(nn.Module):
    """Synthesize CAR fields of any size: the wavefront-vectorised causal recursion, or the
    stationary spectrum on the torus (:func:`car_synthesize`'s ``method``), whose filters are
    kept in an LRU cache keyed by the parameter values and the size (``cache_size``).

    Parameters
    ----------
    margin : int
        Start-up margin (rows on top, columns left and right) synthesized and discarded.
    tol : float
        Validity tolerance on ``min_t |det B_t|`` (below it synthesis raises).
    guard : float
        Divergence guard, in stationary standard deviations.
    method : {"auto", "recursion", "spectral"}
        See :func:`car_synthesize`.
    cache_size : int
        Spectral filters kept (a warm 512²×3 draw: 22 ms instead of 130).
    noise_kind : {"phase", "gaussian"}
        The spectral draw's white noise (:func:`car_synthesize`); ``"phase"`` by default.

    Shape:
        ``forward(params, size=(H, W), generator=None)`` → ``(B, C, H, W)`` in params' dtype.

    Examples
    --------
    >>> p = CAREstimator()(torch.rand(1, 3, 32, 32))
    >>> CARSynthesizer()(p, (64, 48), generator=torch.Generator().manual_seed(0)).shape
    torch.Size([1, 3, 64, 48])
    """

    def __init__(self, margin: int = DEFAULT_MARGIN, tol: float = DEFAULT_TOL / 10, guard: float = 1e3,
                 method: str = "auto", cache_size: int = 8, noise_kind: str = DEFAULT_NOISE):
        super().__init__()
        if method not in SYNTHESIS_METHODS:
            raise ValueError(f"method must be one of {SYNTHESIS_METHODS}, got {method!r}")
        self.noise_kind = check_noise_kind(noise_kind)
        self.margin, self.tol, self.guard, self.method = margin, float(tol), float(guard), method
        self.cache_size = int(cache_size)
        self._cache = FilterCache()  # the spectral draws' filters

    @staticmethod
    def _key(params: CARParams, size) -> tuple:
        """The cache key of what depends on the field's density at ``size``: the coefficients,
        the noise covariance and the band factor (by value)."""
        return tuple(None if t is None else t.detach().cpu().numpy().tobytes()
                     for t in (params.coef, params.noise_cov, params.radial)) + (
            params.support, tuple(size), params.dtype, str(params.device))

    def _spectral_filter(self, params: CARParams, size) -> tuple[torch.Tensor, torch.Tensor]:
        def build():
            F = car_spectral_filter(params, tuple(size))
            return F, car_spectral_power(F, size[1])

        return self._cache.fetch(self._key(params, size), build, self.cache_size)

    def _window_power(self, params: CARParams, size) -> torch.Tensor:
        return self._cache.fetch(("window",) + self._key(params, size), lambda: car_window_power(params, tuple(size)),
                                 self.cache_size)

    def clear_cache(self) -> None:
        self._cache.clear()

    def forward(self, params: CARParams, size=(256, 256), generator: torch.Generator | None = None) -> torch.Tensor:
        if not isinstance(params, CARParams):
            raise TypeError(f"expected CARParams, got {type(params).__name__}")
        size = check_size(size)
        return car_synthesize(params, size, generator, self.margin, self.tol, self.guard, self.method,
                              spectral_filter=lambda: self._spectral_filter(params, size), noise_kind=self.noise_kind,
                              window_power=lambda: self._window_power(params, size))

    def extra_repr(self) -> str:
        return f"margin={self.margin}, tol={self.tol:g}, method={self.method!r}, noise_kind={self.noise_kind!r}"
