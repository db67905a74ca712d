"""The multispectral (3D) simultaneous autoregressive model: paper section 3, MODEL.md "3D SAR".

``Y_{r,i} = Σ_j Σ_{s ∈ I^{ij}} a_{s,i,j} Y_{r⊕s,j} + e_{r,i}`` on a torus, ``e_{r,i} ~ N(0, σ_i)``
independent. In the DFT domain (torch's convention) ``Λ_t Ỹ_t = ẽ_t`` with
``Λ_t[i, j] = δ_ij − Σ_s a_{s,i,j} exp(+i ω_st)``; synthesis is ``Ỹ_t = Λ_t^{-1} Σ^{1/2} ε̃_t``,
optionally times a radial band-limit factor ``M(|f|)`` (the MTF of a band-limited image and the
planes' coherence: a real ``C × C`` matrix per ring, :class:`SARParams` ``radial``, fitted by
:class:`SAREstimator` ``band_limit``).

Estimation:

- ``"ls"``: least squares (paper eq. 9). The normal equations only involve the (cross-)
  correlations ``C_jk(u) = mean_r Y_j(r) Y_k(r ⊕ u)`` at the lag differences of the support,
  computed either by direct shifted products (few lags) or by FFT (cost independent of the
  support size). Float64 inside.
- ``"ml"``: exact maximum likelihood on the torus: the profile log-likelihood
  ``Σ_t log|det Λ_t| − (N/2) Σ_i log σ̂_i(a) − (N d/2)(1 + log 2π)`` maximised by Newton's
  method with the analytic Hessian (Fourier sums of ``Λ^{-1}`` and of products of its
  entries at the support's lags) from the LS start, inside the stationary region
  (:mod:`torchbtf.models.region`); ``σ̂_i(a)`` is again a quadratic form of the
  correlations, so one step costs passes over the frequency grid, not over the image.
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import math
import warnings
import weakref
from typing import Any, ClassVar, NamedTuple

import torch
from torch import nn

from ..support import Support, select_support
from . import spectral as _spectral
from .base import (
    ConvergenceWarning,
    FactorParams,
    FilterCache,
    UnstableModelError,
    check_images,
    check_size,
    check_texture,
)
from .region import StationaryRegion, check_grid, min_abs
from .spectral import (
    DEFAULT_NOISE,
    MOISAN_ROUNDS,
    _half_spectrum_noise,
    _lift_lowest_ring,
    _moisan_gap_db,
    _moisan_view,
    check_noise_kind,
    fit_colour_band,
    kl_basis,
    kl_forward,
    kl_inverse,
    match_plane_power,
    optimal_smooth_share,
    periodic_component,
    plane_power,
)
from .spectral import half_weights as _half_weights

__all__ = [
    "RADIAL_NODES",
    "DrawFactor",
    "SAREstimator",
    "SARParams",
    "SARSynthesizer",
    "calibrate_variance",
    "correlations",
    "draw_factor",
    "fit_radial_gain",
    "radial_gain",
    "sar_det",
    "sar_filter",
    "sar_fit",
    "sar_information",
    "sar_loglik",
    "sar_region",
    "sar_standard_errors",
    "sar_synthesize",
    "sar_transfer",
]

# Natural textures are strongly low-pass: on an 800² lattice a 2D unit-root-like fit has
# |det Λ| ~ ω² ≈ 1e-5 near DC and is still a valid field. Below 1e-7 it is treated as singular.
DEFAULT_TOL = 1e-7
CHECK_GRID = (64, 64)
DEFAULT_SUPPORT_SIZE = 10  # offsets per plane pair of the fixed support (docs/pareto.md)
DEFAULT_SUPPORT_BYTES = 1300  # data-driven default: a 3-level model stays under 4 kB (docs/real_textures.md)
DEFAULT_MAX_OFFSETS = 32
# Radial band-limit gain: nodes at the centres of the 16 rings of metrics.power_spectrum_distance
# over (0, 0.5] cycles/pixel (size-independent, so an enlarged synthesis keeps the same MTF),
# plus one for the corners |f| > 0.5 (a fifth of the grid: their power counts in the variance).
RADIAL_RINGS = 16
RADIAL_NODES = tuple((k + 0.5) / (2 * RADIAL_RINGS) for k in range(RADIAL_RINGS + 1))
RADIAL_MAX_DB = 40.0
BAND_ROUNDS = 2
BAND_GRID = 96
# Crops of at most this many pixels are band-fitted on their own lattice (larger: at most
# BAND_GRID per side, the 256² fit's time). Measured on benchmarks/real_textures_heldout.py (crops
# of 80-128 px, SAR spec medians native / upsample2 / blur / JPEG): at most 96 per side 0.50 /
# 1.00 / 1.00 / 0.49 dB, their own lattice 0.37 / 0.88 / 0.99 / 0.36 (one with the aspect kept
# within 96² pixels: 0.59 / 1.02 / 1.00 / 0.62: the resolution, not the aspect); a 128² band grid
# at 256² costs 5-7 ms of a 46-52 ms fit.
BAND_AREA = 128 * 128


def band_grid(H: int, W: int) -> tuple[int, int]:
    """The band fits' grid for an ``H × W`` crop: its own lattice up to :data:`BAND_AREA` pixels,
    else at most :data:`BAND_GRID` per side (the SAR's, CAR's and GMRF's band fits and the Moisan
    rounds; the rounds scale a band-grid tile's gap to the crop's size)."""
    if H * W <= BAND_AREA:
        return (H, W)
    return (min(H, BAND_GRID), min(W, BAND_GRID))
# Share of the crop's smooth-part variance (Moisan) put into the lowest ring of the band fit; the
# rest the calibration spreads over every ring. None: per image, the share of least ring-dB cost
# (spectral.optimal_smooth_share). A fixed 0.5 (the earlier default, with a step-down to 0.25 / 0
# where the variance sat in few frequencies, a guard against a few draws' std scattering that the
# power-matched random-phase draws no longer need): SAR mean over the cases of
# benchmarks/real_textures.py / real_textures_heldout.py 1.32 / 1.49 dB; 0.5 without the
# step-down 1.08 / 1.33; the least-cost share 0.98 / 1.27 (docs/real_textures_heldout.md).
BAND_SMOOTH_SHARE: float | None = None
# A density that puts a plane's variance in fewer than this many effective frequencies (_spread)
# makes the std of a Gaussian (or not power-matched) draw scatter by about 1 / (2 sqrt(n)): the
# multiscale crossover avoids such candidates (multiscale.fit_blend_scaled).
BAND_MIN_SPREAD = 15.0
BAND_FORMS = ("matrix", "gains")
# The crop's Moisan spectrum as the colour matrix factor's target (fit_colour_band's
# ``moisan``): on since the rounds fit the tiles (spectral.MOISAN_VIEW "torus", in closed form:
# spectral.moisan_torus_density). Measured on benchmarks/real_textures.py, SAR medians native /
# upsample2 / blur / JPEG 0.53 / 0.74 / 1.06 / 0.49 → 0.52 / 0.64 / 0.87 / 0.49 dB (held out
# 0.51 / 1.07 / 1.28 / 0.54 → 0.51 / 1.04 / 1.27 / 0.54); the 96² colour fit 26 → 63 ms before
# the closed form, 150 ms with the lag sums. (With the crop view, earlier: native 0.87 → 0.98,
# JPEG 0.85 → 0.99, so it was off.) The per-component gains (grey crops) use it (MOISAN_ROUNDS).
COLOUR_MOISAN = True
# With stabilize, a fit whose density (σ² / |Λ|², before the band factor) is concentrated in far
# fewer frequencies than the periodic planes' periodogram (_spread, scaled to the image's size:
# below SPREAD_FRACTION of it) is shrunk until it is not. A shrink that stops at the region's
# edge (|det Λ| = 10 tol at a real frequency where a band-limited crop has no power, e.g. the
# Nyquist frequency of a 2x upsampled one) leaves a spectral line holding most of the variance:
# a draw's std then depends on the output size and on one Gaussian (chelsea upsample2 at 192²:
# 16-draw std 0.42x, spread 1.0 against the crop's 46-70, spectrum distance 32.8 dB). A smooth
# density's spread is about twice its periodogram's (whose powers are exponential), so 0.5 is a
# model 4x more concentrated than the data (benchmarks/real_textures.py, docs/real_textures.md).
# CAREstimator(stabilize=True) applies the same guard to the CAR's density.
SPREAD_FRACTION = 0.5
SPREAD_GRID = BAND_GRID  # the density's spread is measured on the band grid (scaled by the area)
# The stabilize shrink stops where min_t |det Λ_t| on the region's check grid is SHRINK_DET (not the
# validity tolerance's 10 tol = 1e-6): at the edge a zero of det Λ sits just off the frequencies of
# most grids, and the density's peak σ²/|det|² there made the variance depend on the output size
# (chelsea jpeg 192²: 1.24 / 9.3 / 3.5x the crop's at 192² / 384² / 768²; with 1e-3 1.01-1.02x).
# Median spectrum distance on the 8 real crops (4 versions, 192² / 96²): 0.69 / 0.96 / 1.50 / 0.92
# -> 0.69 / 0.81 / 1.46 / 0.77 and 0.87 / 0.91 / 1.33 / 0.85 -> 0.87 / 0.89 / 1.34 / 0.85 dB (1e-2:
# within 0.04 of 1e-3, shrinking further).
SHRINK_DET = 1e-3
# The largest lattice (per axis) on which the variance is calibrated: the crop's own up to it.
CALIBRATION_MAX = 256


# ---------------------------------------------------------------------------- params
@dataclasses.dataclass(frozen=True)
class SARParams(FactorParams):
    """Fitted SAR parameters, batched over images.

    Attributes
    ----------
    coef : Tensor ``(B, T)``
        Coefficients ``a_{s,i,j}`` in the order of ``support.terms``.
    sigma2 : Tensor ``(B, C)``
        Driving-noise variance of each plane (of the decorrelated planes for ``pca2d``).
    mean : Tensor ``(B, C)``
        Per-plane mean, added back after synthesis.
    support : Support
    basis : Tensor ``(B, C, C)`` or None
        KL basis of the ``pca2d`` variant (``Y = basis @ Z + mean``), None for ``3d``.
    shrink : Tensor ``(B,)`` or None
        Factor the coefficients were multiplied by to make the model valid (``stabilize=True``).
    loglik : Tensor ``(B,)`` or None
        Exact torus log-likelihood of the training image (``method="ml"``).
    radial : Tensor ``(B, K, C, C)``, ``(B, C, K)`` or None
        Band-limit factor ``M(|f|)``; the synthesis filter is ``M(|f|) Λ^{-1} Σ^{1/2}``: the
        isotropic optical/resampling MTF of a band-limited image (chroma subsampled apart from
        luminance) and the planes' coherence per ring, which a short SAR support cannot follow.
        ``(B, K, C, C)`` (what :class:`SAREstimator` fits for a colour-coupled support): a real
        ``C × C`` matrix at each frequency of :data:`RADIAL_NODES` (cycles/pixel), linear in
        between, held outside (as :class:`~torchbtf.models.car.CARParams` ``radial``; a support
        with colour coupling). ``(B, C, K)`` (one plane, a diagonal support, and files written
        before the matrix form): per colour component ``k`` a radial power gain [dB] at those
        frequencies (:func:`radial_gain`), ``M = U diag(sqrt g_k(|f|)) Uᵀ``. None: no factor.
    radial_basis : Tensor ``(B, C, C)`` or None
        The orthonormal colour basis ``U`` of gains ``radial (B, C, K)`` (columns: components;
        the KL basis of the training planes); None: the planes themselves (``M`` diagonal).
    spectral, method : str
    info : dict or None
        Estimator diagnostics (ML: ``converged``, ``iterations`` (Newton steps), ``grad_norm``,
        ``margin`` = ``min |det Λ|`` on ``check_grid``, ``local_max``, ``start_shrink``).
    """

    model: ClassVar[str] = "sar"
    coef: torch.Tensor
    sigma2: torch.Tensor
    mean: torch.Tensor
    support: Support
    basis: torch.Tensor | None = None
    shrink: torch.Tensor | None = None
    loglik: torch.Tensor | None = None
    radial: torch.Tensor | None = None
    radial_basis: torch.Tensor | None = None
    spectral: str = "3d"
    method: str = "ls"
    info: dict | None = None

    def __post_init__(self):
        if self.coef.dim() != 2 or self.coef.shape[1] != self.support.num_terms:
            raise ValueError(f"coef must be (B, {self.support.num_terms}), got {tuple(self.coef.shape)}")
        B = self.coef.shape[0]
        C = self.support.planes
        for name in ("sigma2", "mean"):
            t = getattr(self, name)
            if tuple(t.shape) != (B, C):
                raise ValueError(f"{name} must be ({B}, {C}), got {tuple(t.shape)}")
        self._check_finite()
        if (self.sigma2 <= 0).any():
            raise ValueError("sigma2 must be positive")
        if self.basis is not None and tuple(self.basis.shape) != (B, C, C):
            raise ValueError(f"basis must be ({B}, {C}, {C}), got {tuple(self.basis.shape)}")
        K = len(RADIAL_NODES)
        if self.radial is not None and self.radial.dim() == 4:  # the colour matrix form
            if tuple(self.radial.shape) != (B, K, C, C):
                raise ValueError(f"radial must be ({B}, {K}, {C}, {C}) or ({B}, {C}, {K}), got {tuple(self.radial.shape)}")
            if self.radial_basis is not None:
                raise ValueError("radial_basis goes with per-component gains radial (B, C, K), not with matrices")
            if _is_diagonal(self.support) and C > 1:
                raise ValueError("a matrix radial needs a support with colour coupling (a diagonal filter stays diagonal)")
        elif self.radial is not None and tuple(self.radial.shape) != (B, C, K):
            raise ValueError(f"radial must be ({B}, {K}, {C}, {C}) or ({B}, {C}, {K}), got {tuple(self.radial.shape)}")
        if self.radial_basis is not None:
            if self.radial is None or tuple(self.radial_basis.shape) != (B, C, C):
                raise ValueError(f"radial_basis must be ({B}, {C}, {C}) with radial, got {tuple(self.radial_basis.shape)}")
            if _is_diagonal(self.support):
                raise ValueError("radial_basis needs a support with colour coupling (a diagonal filter stays diagonal)")

    @property
    def channels(self) -> int:
        return self.support.planes

    def to_dict(self, b: int = 0) -> dict[str, Any]:
        """Plain floats of image ``b``: ``coef`` keyed ``(i, j, (s1, s2))``, ``sigma2``, ``mean``.

        Examples
        --------
        >>> p = SAREstimator(Support.nearest(1, planes=1))(torch.rand(1, 1, 16, 16))
        >>> list(p.to_dict()["coef"])
        [(0, 0, (0, 1))]
        """
        c = self.coef[b].tolist()
        out = {"coef": {(i, j, s): c[k] for k, (i, j, s) in enumerate(self.support.terms)},
               "sigma2": self.sigma2[b].tolist(), "mean": self.mean[b].tolist(),
               "spectral": self.spectral, "method": self.method}
        if self.basis is not None:
            out["basis"] = self.basis[b].tolist()
        if self.shrink is not None:
            out["shrink"] = float(self.shrink[b])
        if self.loglik is not None:
            out["loglik"] = float(self.loglik[b])
        if self.radial is not None:
            out["radial"] = self.radial[b].tolist()
        if self.radial_basis is not None:
            out["radial_basis"] = self.radial_basis[b].tolist()
        return out

    def transfer(self, size) -> torch.Tensor:
        """``Λ_t`` on the rfft half grid of ``size``: complex128 ``(B, C, C, H, W // 2 + 1)``."""
        return sar_transfer(self.coef, self.support, check_size(size))

    def stability(self, size=None) -> dict[str, torch.Tensor]:
        """``min_t |det Λ_t|`` and ``max_t cond(Λ_t)`` over the frequency grid of ``size``.

        The model is a valid random field on that lattice iff ``min_abs_det > 0``; below the
        estimators' ``tol`` it is treated as unstable. Default grid: 64×64.
        """
        lam = self.transfer(size or CHECK_GRID)
        m = lam.permute(0, 3, 4, 1, 2)  # (B, H, Wr, C, C)
        det = torch.linalg.det(m).abs()
        sv = torch.linalg.svdvals(m)
        cond = sv[..., 0] / sv[..., -1].clamp_min(1e-300)
        return {"min_abs_det": det.flatten(1).amin(1), "cond": cond.flatten(1).amax(1)}

    def spectral_density(self, size) -> torch.Tensor:
        """``S_t = Λ_t^{-1} Σ Λ_t^{-H}`` of the (centred) field, ``(B, C, C, H, W//2+1)`` complex128.

        ``E[Ỹ_t Ỹ_t^H] = H W S_t``. For ``pca2d`` it is rotated back: ``U S U^T``.
        """
        h, w = check_size(size)
        F = sar_filter(self, (h, w), torch.complex128)
        if F.dim() == 4:  # diagonal filter
            S = torch.diag_embed((F.abs() ** 2).permute(0, 2, 3, 1)).permute(0, 3, 4, 1, 2).to(torch.complex128)
        else:
            S = torch.einsum("bikhw,bjkhw->bijhw", F, F.conj())
        if self.basis is not None:
            U = self.basis.to(torch.complex128)
            S = torch.einsum("bik,bklhw,bjl->bijhw", U, S, U)
        return S


# ---------------------------------------------------------------------------- correlations
def _lag_window(support: Support) -> tuple[list[tuple[int, int]], int]:
    """The lag differences ``t - s`` over the target offset (0, 0) and every support offset."""
    offs = [(0, 0)] + support.spatial_offsets()
    lags = sorted({(t[0] - s[0], t[1] - s[1]) for s in offs for t in offs})
    R = max(max(abs(a), abs(b)) for a, b in lags)
    return lags, R


def correlations(y: torch.Tensor, support: Support, method: str = "auto") -> tuple[torch.Tensor, int]:
    """Torus (cross-)correlations ``C_jk(u) = mean_r y_j(r) y_k(r ⊕ u)`` on the lag window.

    Returns a dense ``(B, C, C, 2R + 1, 2R + 1)`` float64 tensor indexed by ``u + R`` (only
    the lags the support needs are filled on the direct path) and ``R``.
    ``method``: ``"direct"`` (shifted products), ``"fft"`` or ``"auto"`` (direct for at most 20 half-plane lags).

    Shape:
        y: zero-mean ``(B, C, H, W)``.
    """
    B, C, H, W = y.shape
    lags, R = _lag_window(support)
    half = [u for u in lags if u[0] > 0 or (u[0] == 0 and u[1] >= 0)]
    if method == "auto":
        # measured crossover (1 thread, 64² to 256², 3 planes): about 20 half-plane lags
        method = "direct" if len(half) <= 20 else "fft"
    n = 2 * R + 1
    if method == "fft":
        idx1 = torch.arange(-R, R + 1, device=y.device) % H
        idx2 = torch.arange(-R, R + 1, device=y.device) % W
        # Pairs j <= k only (C_kj(u) = C_jk(-u)), a few images at a time (the cross spectra of a
        # whole batch at 256² are ~100 MB: out of cache, several times slower per image).
        pairs = [(j, k) for j in range(C) for k in range(j, C)]
        jj = torch.tensor([j for j, _ in pairs], device=y.device)
        kk = torch.tensor([k for _, k in pairs], device=y.device)
        out = y.new_empty(B, C, C, n, n)
        step = max(1, (16 << 20) // (16 * len(pairs) * H * (W // 2 + 1)))
        for b0 in range(0, B, step):
            f = torch.fft.rfft2(y[b0:b0 + step])
            cc = torch.fft.irfft2(f[:, jj].conj() * f[:, kk], s=(H, W)) / (H * W)
            win = cc[..., idx1[:, None], idx2[None, :]]  # (b, P, n, n)
            out[b0:b0 + step, jj, kk] = win
            out[b0:b0 + step, kk, jj] = win.flip(-1, -2)
        return out, R
    if method != "direct":
        raise ValueError(f"correlation method must be 'auto', 'direct' or 'fft', got {method!r}")
    # Direct path without one copy per lag: lay y out in a (H + 2R) x (W + 2R) frame twice,
    # zero-padded (y0) and circularly padded (yp). In the flattened frames the product with
    # the neighbour at lag u is a dot product of two contiguous slices offset by u1·Wp + u2;
    # the zero border of y0 removes the terms that do not belong to the torus.
    Hp, Wp = H + 2 * R, W + 2 * R
    # One extra wrapped row at the bottom: the slice of the lag (R, u2 > 0) ends u2 past the
    # frame (those values only ever meet the zero side columns of a).
    yp = torch.nn.functional.pad(y, (R, R, R, R + 1), mode="circular").reshape(B, C, (Hp + 1) * Wp)
    a = torch.nn.functional.pad(y, (R, R)).reshape(B, C, H * Wp)  # rows of y, zero side columns
    start, stop = R * Wp, (R + H) * Wp  # where the rows of y sit in yp
    out = y.new_zeros(B, C, C, n, n)
    for u in half:
        off = u[0] * Wp + u[1]
        m = a @ yp[:, :, start + off:stop + off].transpose(1, 2) / (H * W)  # m[j, k] = C_jk(u)
        out[:, :, :, u[0] + R, u[1] + R] = m
        out[:, :, :, R - u[0], R - u[1]] = m.transpose(1, 2)  # C_jk(-u) = C_kj(u)
    return out, R


@functools.lru_cache(maxsize=64)  # data-driven supports differ per image: bounded
def _normal_index(support: Support, R: int, device) -> list[tuple[torch.Tensor, torch.Tensor, int]]:
    """Flat indices into the correlation tensor for each plane's ``G_i``, ``h_i`` and ``C_ii(0)``."""
    C = support.planes
    n = 2 * R + 1

    def flat(j, k, u):
        return ((j * C + k) * n + (u[0] + R)) * n + (u[1] + R)

    out = []
    for i in range(C):
        reg = support.terms_of(i)
        G = [[flat(ja, jb, (sb[0] - sa[0], sb[1] - sa[1])) for (jb, sb) in reg] for (ja, sa) in reg]
        h = [flat(i, ja, sa) for (ja, sa) in reg]
        out.append((torch.tensor(G, dtype=torch.long, device=device).reshape(len(reg), len(reg)),
                    torch.tensor(h, dtype=torch.long, device=device), flat(i, i, (0, 0))))
    return out


def _normal_equations(y: torch.Tensor, support: Support, method: str = "auto"):
    """Per plane: ``G_i (B, n_i, n_i)``, ``h_i (B, n_i)``, ``c0_i (B,)`` (means over pixels)."""
    cc, R = correlations(y, support, method)
    flat = cc.reshape(cc.shape[0], -1)
    return [(flat[:, G], flat[:, h], flat[:, c0]) for G, h, c0 in _normal_index(support, R, y.device)]


def _with_noise_floor(eqs, support: Support, floor: torch.Tensor):
    """Normal equations of the planes plus independent white noise of variance ``floor (B, C)``.

    White noise adds its variance to ``C_jj(0)`` only: to the diagonal entries of ``G_i`` whose
    regressor is plane ``j`` (at any offset) and to ``c0_i``; ``h_i`` is unchanged.
    """
    out = []
    for i, (G, h, c0) in enumerate(eqs):
        js = torch.tensor([j for j, _ in support.terms_of(i)], dtype=torch.long, device=G.device)
        out.append((G + torch.diag_embed(floor[:, js]), h, c0 + floor[:, i]))
    return out


def _plane_slices(support: Support) -> list[slice]:
    out, k = [], 0
    for i in range(support.planes):
        n = len(support.terms_of(i))
        out.append(slice(k, k + n))
        k += n
    return out


def _residual_variance(coef: torch.Tensor, eqs, slices) -> torch.Tensor:
    """``σ̂_i(a) = c0 − 2 a·h + aᵀ G a`` for every plane, ``(B, C)``."""
    cols = []
    for (G, h, c0), sl in zip(eqs, slices):
        a = coef[:, sl]
        cols.append(c0 - 2 * (a * h).sum(-1) + torch.einsum("bi,bij,bj->b", a, G, a))
    return torch.stack(cols, dim=1)


# ---------------------------------------------------------------------------- radial band-limit gain
def _radial_freq(size: tuple[int, int], device, rows: slice | None = None) -> torch.Tensor:
    """``|f|`` [cycles/pixel] on the rfft half grid of ``size`` (optionally a block of rows), float64."""
    H, W = size
    f1 = torch.fft.fftfreq(H, dtype=torch.float64, device=device)
    if rows is not None:
        f1 = f1[rows]
    f2 = torch.fft.rfftfreq(W, dtype=torch.float64, device=device)
    return torch.sqrt(f1[:, None] ** 2 + f2[None, :] ** 2)


def radial_gain(gain_db: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Power gain ``(*lead, *f.shape)`` of the radial factor ``gain_db (*lead, K)`` at frequencies ``f``.

    The dB values sit at :data:`RADIAL_NODES`, are interpolated linearly in ``f`` and held
    constant below the first and above the last node.

    Examples
    --------
    >>> g = radial_gain(torch.zeros(1, len(RADIAL_NODES)), torch.tensor([0.1, 0.6]))
    >>> g.tolist()
    [[1.0, 1.0]]
    """
    return _radial_power(gain_db, f, 1.0)


def _radial_interp(f: torch.Tensor) -> torch.Tensor:
    """The linear interpolation from :data:`RADIAL_NODES` to the frequencies ``f`` as a matrix ``(K, f.numel())``."""
    K = len(RADIAL_NODES)
    pos = ((f.to(torch.float64).flatten() * (2 * RADIAL_RINGS)) - 0.5).clamp(0, K - 1)
    # The hat functions max(0, 1 − |pos − k|): 1 − t at the node below, t at the one above (in
    # place: twice as fast as scattering the two weights).
    A = pos[None] - torch.arange(K, dtype=torch.float64, device=f.device)[:, None]
    return A.abs_().neg_().add_(1).clamp_min_(0)


def _radial_power(gain_db: torch.Tensor, f: torch.Tensor, p: float = 0.5) -> torch.Tensor:
    """``g^p`` of :func:`radial_gain` (``p = 0.5``: the amplitude), the interpolation as one matmul."""
    g = gain_db.to(torch.float64)
    v = g.reshape(-1, g.shape[-1]) @ _radial_interp(f)
    return torch.exp(v.mul_(p * math.log(10) / 10)).reshape(*g.shape[:-1], *f.shape)


def _abs2(x: torch.Tensor) -> torch.Tensor:
    """``|x|²`` of a complex tensor: one pass over its real view (twice as fast as ``x.real ** 2 + x.imag ** 2``)."""
    r = torch.view_as_real(x)
    return torch.mul(r[..., 0], r[..., 0]).addcmul_(r[..., 1], r[..., 1])


def _colour_matrix(radial: torch.Tensor, f: torch.Tensor, interp: torch.Tensor | None = None) -> torch.Tensor:
    """The matrix factor ``M (B, C, C, *f.shape)`` float64 of ``radial (B, K, C, C)`` at frequencies
    ``f``: the node matrices interpolated linearly in ``|f|`` (one matmul, :func:`_radial_interp`;
    ``interp``: that matrix, already built)."""
    B, K, C, _ = radial.shape
    R = radial.to(torch.float64).permute(0, 2, 3, 1).reshape(B * C * C, K)
    return (R @ (_radial_interp(f) if interp is None else interp)).reshape(B, C, C, *f.shape)


@functools.lru_cache(maxsize=8)
def _grid_interp(H: int, W: int, r0: int, r1: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``|f|`` on rows ``r0:r1`` of the rfft half grid of ``(H, W)`` and its :func:`_radial_interp`
    matrix (cached: the calibration lattices, at most 256², recur in every fit of a batch of crops)."""
    f = _radial_freq((H, W), device, slice(r0, r1))
    return f, _radial_interp(f)


def _radial_matrix(radial: torch.Tensor, basis: torch.Tensor | None, f: torch.Tensor):
    """The radial factor ``M`` at frequencies ``f``, for :func:`_apply_radial`.

    Matrices ``radial (B, K, C, C)``: ``M (B, C, C, *f)`` (:func:`_colour_matrix`). Gains
    ``radial (B, C, K)``, ``M = U diag(sqrt g) Uᵀ``: amplitudes ``sqrt g_k (B, C, *f)`` (``basis``
    None: ``M`` is diagonal), else the pair ``(U (B, C, C) float64, sqrt g (B, C, *f))``: ``M``
    is never formed (applying it as two real ``C × C`` products is several times cheaper than a
    per-frequency matrix product).
    """
    if radial.dim() == 4:
        return _colour_matrix(radial, f)
    amp = _radial_power(radial, f)
    if basis is None:
        return amp
    return basis.to(torch.float64), amp


def _radial_abs2(F: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """``|(M F)_ij|²`` for a complex ``F (B, C, C, h, w)`` and a real ``M`` of the same shape.

    The real and imaginary planes of ``M F`` are accumulated separately, each a plain strided
    multiply-add over ``(h, w)`` (twice as fast as :func:`_apply_radial` then :func:`_abs2`,
    whose complex-as-real view broadcasts ``M`` over an innermost pair).
    """
    X = torch.view_as_real(F)
    re, im = X[..., 0], X[..., 1]
    M = M.to(re.dtype)
    ore, oim = M[:, :, :1] * re[:, None, 0], M[:, :, :1] * im[:, None, 0]
    for k in range(1, F.shape[1]):
        ore.addcmul_(M[:, :, k:k + 1], re[:, None, k])
        oim.addcmul_(M[:, :, k:k + 1], im[:, None, k])
    return ore.mul_(ore).addcmul_(oim, oim)


def _rotate(U: torch.Tensor, F: torch.Tensor, transpose: bool = False) -> torch.Tensor:
    """``U F`` (or ``Uᵀ F``) for real ``U (B, C, C)`` and ``F (B, C, ...)`` (complex or real): one bmm."""
    B, C = F.shape[:2]
    X = torch.view_as_real(F.contiguous()) if F.is_complex() else F.contiguous()
    U = U.transpose(1, 2) if transpose else U
    Y = torch.bmm(U.to(X.dtype), X.reshape(B, C, -1)).reshape(X.shape)
    return torch.view_as_complex(Y) if F.is_complex() else Y


def _apply_radial(F: torch.Tensor, R) -> torch.Tensor:
    """``M F`` for a full filter ``F (B, C, C, h, w)`` and :func:`_radial_matrix` ``R``."""
    if isinstance(R, torch.Tensor) and R.dim() == F.dim():  # a full real M: (M F)_ij = Σ_k M_ik F_kj
        X = torch.view_as_real(F) if F.is_complex() else F[..., None]
        M = R.to(X.dtype)[..., None]
        out = M[:, :, :1] * X[:, None, 0]
        for k in range(1, F.shape[1]):
            out.addcmul_(M[:, :, k:k + 1], X[:, None, k])
        return torch.view_as_complex(out) if F.is_complex() else out[..., 0]
    if isinstance(R, torch.Tensor):  # diagonal M: scale row i
        return F * R[:, :, None].to(F.real.dtype)
    U, amp = R
    G = _rotate(U, F, transpose=True)
    G.mul_(amp[:, :, None].to(G.real.dtype))
    return _rotate(U, G)


def _rotated_inverse(coef: torch.Tensor, support: Support, size: tuple[int, int], basis: torch.Tensor | None = None,
                     scale: torch.Tensor | None = None, dilation: int = 1, grid=None, reduce=None,
                     block_bytes: int = 4 << 20):
    """``Uᵀ Λ^{-1} diag(scale)`` at ``dilation`` times the frequencies of the rfft half grid of ``size``.

    ``grid``: row and column indices of that half grid (default: all of it); ``basis`` ``U``
    (B, C, C) real (None: identity); ``scale (B, C)`` scales the columns (None: 1). For C ≤ 3
    the adjugate and the determinant are exact trigonometric polynomials (:func:`_adjugate_polys`)
    with ``Uᵀ`` and ``scale`` folded into their small coefficient windows, evaluated by two
    matmuls each (as :func:`sar_filter`): no elementwise 3 × 3 algebra on the grid.
    Returns complex128 ``(B, C, C, h, w)`` and ``det Λ (B, h, w)``.

    ``reduce(values, det, rows)``: evaluate in blocks of grid rows (``rows``: a slice of them,
    about ``block_bytes`` of values each, so the work stays in cache) and return the blocks'
    results concatenated along dim -2 instead.
    """
    H, W = size
    dev = coef.device
    if grid is None:
        t1 = torch.arange(H, dtype=torch.float64, device=dev)
        t2 = torch.arange(W // 2 + 1, dtype=torch.float64, device=dev)
    else:
        t1, t2 = (t.to(torch.float64) for t in grid)

    def phases(R, t, n):
        s = torch.arange(-R, R + 1, dtype=torch.float64, device=dev)
        return torch.exp(1j * 2 * math.pi * dilation * s[:, None] * t[None, :] / n)

    B, C = coef.shape[0], support.planes
    if C <= 3 and not _is_diagonal(support):
        adj, det_poly = _adjugate_polys(coef, support)
        n = det_poly.shape[-1]
        P = torch.stack([a for row in adj for a in row], 1).reshape(B, C, C, n, n)
        if scale is not None:
            P = P * scale.to(torch.float64)[:, None, :, None, None]
        if basis is not None:
            P = _rotate(basis.to(torch.float64), P, transpose=True)
        e1, e2 = phases(n // 2, t1, H), phases(n // 2, t2, W)
        P = P.reshape(B * C * C, n, n).to(torch.complex128) @ e2  # the column transform: once for all rows
        dp = det_poly.to(torch.complex128) @ e2

        def block(e1):
            det = e1.transpose(0, 1) @ dp
            vals = (e1.transpose(0, 1) @ P).reshape(B, C, C, e1.shape[1], t2.numel())
            return vals.mul_((1 / det)[:, None, None]), det
    else:
        K, R = _coef_kernel(coef.to(torch.float64), support)
        n = 2 * R + 1
        e1, e2 = phases(R, t1, H), phases(R, t2, W)
        Ke = K.to(torch.complex128).reshape(B * C * C, n, n) @ e2

        def block(e1):
            lam = -(e1.T @ Ke).reshape(B, C, C, e1.shape[1], t2.numel())
            lam.diagonal(dim1=1, dim2=2).add_(1)
            inv, det = _inverse(lam, None if scale is None else scale.to(torch.float64))
            if basis is not None:
                inv = _rotate(basis.to(torch.float64), inv, transpose=True)
            return inv, det

    if reduce is None:
        return block(e1)
    step = max(1, block_bytes // (16 * B * C * C * t2.numel()))
    return torch.cat([reduce(*block(e1[:, r0:r0 + step]), slice(r0, min(r0 + step, t1.numel())))
                      for r0 in range(0, t1.numel(), step)], dim=-2)


def _ring_index(f: torch.Tensor, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ring of each half-grid frequency (-1 at DC, 16 for the corners) and its weight (conjugate twins count twice)."""
    idx = (torch.ceil(f * (2 * RADIAL_RINGS)).long() - 1).clamp(max=RADIAL_RINGS)
    idx = torch.where(f > 0, idx, torch.full_like(idx, -1))
    w = _half_weights(W, f.device)
    return idx, w.expand_as(f)


def _ring_means(P: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean of ``P (B, h, w)`` per ring: ``(B, K)`` and the ring weights ``(K,)``."""
    ok = idx >= 0
    i, ww = idx[ok], w[ok]
    K = len(RADIAL_NODES)
    wsum = torch.zeros(K, dtype=torch.float64, device=P.device).index_add_(0, i, ww)
    sums = torch.zeros(P.shape[0], K, dtype=torch.float64, device=P.device)
    sums.index_add_(1, i, P[:, ok] * ww)
    return sums / wsum.clamp_min(1e-300), wsum


def _ring_target(z: torch.Tensor, extra: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Ring powers ``(B, K)`` of the periodogram of ``z (B, C, H, W)`` summed over planes, and the rings' weights.

    ``extra (B,)``: a variance added to the lowest ring (the smooth part of a crop that its
    periodic component lacks).
    """
    H, W = z.shape[-2:]
    P = _abs2(torch.fft.rfft2(z.to(torch.float64))).sum(1) / (H * W)
    ti, tw = _ring_index(_radial_freq((H, W), z.device), W)
    target, wt = _ring_means(P, ti, tw)
    if extra is not None:
        target = _lift_lowest_ring(target, wt, extra.to(torch.float64).clamp_min(0), H * W)
    return target, wt


@functools.lru_cache(maxsize=32)
def _radial_fit_setup(size: tuple[int, int], device):
    """Per model grid (cached): the index of each half-grid frequency's distinct ``|f|``, the
    column weights, the ring means over the distinct ``|f|`` as a matrix ``(K, R)``, the gain
    interpolation to them ``(K, R)`` and the rings' weights ``(K,)``."""
    f = _radial_freq(size, device)
    mi, mw = _ring_index(f, size[1])
    fu, inv = torch.unique(f.flatten(), return_inverse=True)
    ri = mi.flatten().new_empty(fu.numel()).scatter_(0, inv, mi.flatten())  # (one ring per |f|)
    K = len(RADIAL_NODES)
    msum = torch.zeros(K, dtype=torch.float64, device=device).index_add_(0, mi.flatten().clamp_min(0),
                                                                   mw.flatten() * (mi.flatten() >= 0))
    A = torch.zeros(K, fu.numel(), dtype=torch.float64, device=device)
    ok = ri >= 0
    A[ri[ok], ok.nonzero().flatten()] = 1.0
    A = A / msum.clamp_min(1e-300)[:, None]
    return inv, mw.flatten(), A, _radial_interp(fu), msum


def fit_radial_gain(model: torch.Tensor, model_size: tuple[int, int], z: torch.Tensor | None = None,
                    iters: int = 8, start: torch.Tensor | None = None, extra: torch.Tensor | None = None,
                    target: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """The radial gain [dB] ``(B, K)`` that makes the ring powers of ``model · g`` those of ``z``.

    ``model (B, h, w)``: the model's spectral density (summed over planes) on the rfft half grid
    of ``model_size``; ``z (B, C, H, W)``: the zero-mean (periodic) training planes, whose
    periodogram summed over planes is the target (or ``target``: :func:`_ring_target` of them,
    computed once); ``extra (B,)``: a variance added to the target's lowest ring.
    Rings are those of :func:`torchbtf.metrics.power_spectrum_distance` (cycles/pixel, so the
    two grids may differ) plus the corners ``|f| > 0.5``; fixed-point steps
    ``g ← g + dB(target) − dB(ring power of model · g)``, the gains being interpolated between
    ring centres (:func:`radial_gain`). Rings with no frequency (small images) take the nearest
    fitted node's value. Clamped to ±40 dB.
    """
    tgt, wt = _ring_target(z, extra) if target is None else target
    K = len(RADIAL_NODES)
    inv, mw, A, interp, msum = _radial_fit_setup(tuple(model_size), model.device)
    # The gain depends on |f| only: the model's weighted power summed over each distinct |f| first.
    mod = model.reshape(model.shape[0], -1).to(torch.float64) * mw
    mod = mod.new_zeros(mod.shape[0], A.shape[1]).index_add_(1, inv, mod)
    valid = (wt > 0) & (msum > 0)
    g = mod.new_zeros(mod.shape[0], K) if start is None else start.to(torch.float64).clone()
    tdb = 10 * torch.log10(tgt.clamp_min(1e-300))
    c = math.log(10) / 10
    for _ in range(iters):
        m = (mod * torch.exp((g @ interp).mul_(c))) @ A.T
        step = tdb - 10 * torch.log10(m.clamp_min(1e-300))
        g = (g + torch.where(valid, step, torch.zeros_like(step))).clamp(-RADIAL_MAX_DB, RADIAL_MAX_DB)
    if not bool(valid.all()):
        k = torch.arange(K, device=g.device)
        vk = k[valid]
        if vk.numel() == 0:
            return torch.zeros_like(g)
        near = vk[(k[:, None] - vk[None, :]).abs().argmin(1)]
        g = g[:, near]
    return g


# ---------------------------------------------------------------------------- transfer / filter
def _coef_kernel(coef: torch.Tensor, support: Support) -> tuple[torch.Tensor, int]:
    """Coefficients on a dense window: ``K[b, i, j, s1 + R, s2 + R] = a_{s,i,j}``."""
    R = max(support.radius, 0)
    n = 2 * R + 1
    C = support.planes
    K = coef.new_zeros(coef.shape[0], C * C * n * n)
    idx = [((i * C + j) * n + s[0] + R) * n + s[1] + R for i, j, s in support.terms]
    K[:, idx] = coef
    return K.reshape(-1, C, C, n, n), R


def _phases(n: int, R: int, dtype, device, rows: slice | None = None, real_half: bool = False) -> torch.Tensor:
    """``exp(+2πi s t / n)`` for ``s = -R..R`` (rows) and the frequencies ``t`` (columns)."""
    t = torch.arange(n // 2 + 1 if real_half else n, device=device, dtype=torch.float64)
    if rows is not None:
        t = t[rows]
    s = torch.arange(-R, R + 1, device=device, dtype=torch.float64)
    return torch.exp(1j * 2 * math.pi * s[:, None] * t[None, :] / n).to(dtype)


def sar_transfer(coef: torch.Tensor, support: Support, size: tuple[int, int], rows: slice | None = None) -> torch.Tensor:
    """``Λ_t = I − Σ_s A_s exp(+i ω_st)`` on the rfft half grid (optionally a block of rows).

    Shape:
        coef ``(B, T)`` → complex128 ``(B, C, C, H_rows, W // 2 + 1)``.
    """
    H, W = size
    K, R = _coef_kernel(coef.to(torch.float64), support)
    B, C, n = K.shape[0], support.planes, 2 * R + 1
    e1 = _phases(H, R, torch.complex128, coef.device, rows)  # (n, h)
    e2 = _phases(W, R, torch.complex128, coef.device, real_half=True)  # (n, w)
    # Separable: A[t1, t2] = Σ_u e1[u, t1] Σ_v K[u, v] e2[v, t2], two small batched matmuls.
    P = (-K).to(torch.complex128).reshape(B * C * C, n, n) @ e2  # (BCC, n, w), negated: Λ = I - A
    lam = (e1.transpose(0, 1) @ P).reshape(B, C, C, e1.shape[1], e2.shape[1])
    lam.diagonal(dim1=1, dim2=2).add_(1)
    return lam


def _inverse(lam: torch.Tensor, scale: torch.Tensor | None = None, out: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse and determinant of ``(B, C, C, ...)`` matrices; closed forms for C ≤ 3.

    With ``scale (B, C)`` the columns are scaled: ``inv[:, i, j] * scale[:, j]`` (the filter
    ``Λ^{-1} Σ^{1/2}``); with ``out`` each entry is written there directly (cast to its dtype),
    so no stacked float64 copy is made. Returns ``(inverse or out, det)``.
    """
    C = lam.shape[1]
    extra = lam.dim() - 3
    if C > 3:
        perm = lam.movedim(1, -1).movedim(1, -1)  # (B, ..., C, C)
        det = torch.linalg.det(perm)
        inv = torch.linalg.inv(perm).movedim(-1, 1).movedim(-1, 1)
        if scale is not None:
            inv = inv * scale.view(*scale.shape[:1], 1, C, *([1] * extra))
        if out is not None:
            out.copy_(inv)
            return out, det
        return inv, det
    m = [[lam[:, i, j] for j in range(C)] for i in range(C)]
    if C == 1:
        det = m[0][0]
        adj = [[torch.ones_like(det)]]
    elif C == 2:
        det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
        adj = [[m[1][1], -m[0][1]], [-m[1][0], m[0][0]]]
    else:
        def cof(a, b, c, d):
            return m[a[0]][a[1]] * m[b[0]][b[1]] - m[c[0]][c[1]] * m[d[0]][d[1]]

        c00 = cof((1, 1), (2, 2), (1, 2), (2, 1))
        c01 = cof((1, 2), (2, 0), (1, 0), (2, 2))
        c02 = cof((1, 0), (2, 1), (1, 1), (2, 0))
        det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02
        # adj[i][j] = cofactor[j][i]
        adj = [[c00, cof((0, 2), (2, 1), (0, 1), (2, 2)), cof((0, 1), (1, 2), (0, 2), (1, 1))],
               [c01, cof((0, 0), (2, 2), (0, 2), (2, 0)), cof((0, 2), (1, 0), (0, 0), (1, 2))],
               [c02, cof((0, 1), (2, 0), (0, 0), (2, 1)), cof((0, 0), (1, 1), (0, 1), (1, 0))]]
    r = 1 / det
    cols = [r if scale is None else r * scale[:, j].view(-1, *([1] * extra)) for j in range(C)]
    if out is None:
        out = torch.empty_like(lam)
    for i in range(C):
        for j in range(C):
            out[:, i, j].copy_(adj[i][j] * cols[j])
    return out, det


def _det(lam: torch.Tensor) -> torch.Tensor:
    """Determinant of ``(B, C, C, ...)`` matrices (closed forms for C ≤ 3)."""
    C = lam.shape[1]
    if C == 1:
        return lam[:, 0, 0]
    if C == 2:
        return lam[:, 0, 0] * lam[:, 1, 1] - lam[:, 0, 1] * lam[:, 1, 0]
    if C == 3:
        m = lam
        return (m[:, 0, 0] * (m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1])
                + m[:, 0, 1] * (m[:, 1, 2] * m[:, 2, 0] - m[:, 1, 0] * m[:, 2, 2])
                + m[:, 0, 2] * (m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0]))
    return torch.linalg.det(lam.movedim(1, -1).movedim(1, -1))


def _is_diagonal(support: Support) -> bool:
    return all(i == j for i, j in support.offsets)


def _polymul(P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Product of 2D trigonometric polynomials given by centred coefficient windows.

    ``P (B, p, p)``, ``Q (B, q, q)`` (odd sizes, offset 0 in the middle) → ``(B, p+q-1, p+q-1)``:
    the full 2D convolution of the coefficients, exact in float64.
    """
    B, p = P.shape[0], P.shape[-1]
    q = Q.shape[-1]
    out = torch.nn.functional.conv2d(P.reshape(1, B, p, p), Q.flip(-1, -2).reshape(B, 1, q, q),
                                     padding=q - 1, groups=B)
    return out.reshape(B, p + q - 1, p + q - 1)


def _pad_to(P: torch.Tensor, n: int) -> torch.Tensor:
    k = (n - P.shape[-1]) // 2
    return torch.nn.functional.pad(P, (k, k, k, k)) if k else P


_ADJ_MEMO: collections.OrderedDict = collections.OrderedDict()
_ADJ_MEMO_SIZE = 4  # the last few coefficient sets: a fit evaluates the same ones on 2-3 grids


def _adjugate_polys(coef: torch.Tensor, support: Support) -> tuple[list[list[torch.Tensor]], torch.Tensor]:
    """Coefficient windows of the adjugate entries and of ``det Λ`` (C ≤ 3), float64.

    ``Λ_ij(ω) = Σ_s L_ij[s] exp(+i ω·s)`` with ``L = δ_ij δ_s0 − a_{s,i,j}``; cofactors and the
    determinant are sums of products of these polynomials, i.e. of convolutions of the
    windows. All are padded to the determinant's window. The results for the last few
    (CPU) coefficient sets are kept (by value; callers never modify them).
    """
    key = None
    if coef.device.type == "cpu" and not coef.requires_grad and coef.numel() <= 1 << 14:
        key = (support, coef.dtype, tuple(coef.shape), coef.detach().contiguous().numpy().tobytes())
        hit = _ADJ_MEMO.get(key)
        if hit is not None:
            with contextlib.suppress(KeyError):  # (another thread may have dropped it meanwhile)
                _ADJ_MEMO.move_to_end(key)
            return hit
    out = _adjugate_polys_eval(coef, support)
    if key is not None:
        _ADJ_MEMO[key] = out
        while len(_ADJ_MEMO) > _ADJ_MEMO_SIZE:
            with contextlib.suppress(KeyError):
                _ADJ_MEMO.popitem(last=False)
    return out


def _adjugate_polys_eval(coef: torch.Tensor, support: Support) -> tuple[list[list[torch.Tensor]], torch.Tensor]:
    """:func:`_adjugate_polys` without the memo."""
    K, R = _coef_kernel(coef.to(torch.float64), support)
    C = support.planes
    L = -K
    L[:, range(C), range(C), R, R] += 1
    m = [[L[:, i, j] for j in range(C)] for i in range(C)]
    if C == 1:
        return [[_unit(m[0][0])]], m[0][0]
    if C == 2:
        det = _polymul(m[0][0], m[1][1]) - _polymul(m[0][1], m[1][0])
        adj = [[m[1][1], -m[0][1]], [-m[1][0], m[0][0]]]
    else:
        # adj[i][j] = cofactor[j][i] = m[a] m[b] - m[c] m[d]: all 18 products in one grouped conv.
        specs = [[((1, 1), (2, 2), (1, 2), (2, 1)), ((0, 2), (2, 1), (0, 1), (2, 2)), ((0, 1), (1, 2), (0, 2), (1, 1))],
                 [((1, 2), (2, 0), (1, 0), (2, 2)), ((0, 0), (2, 2), (0, 2), (2, 0)), ((0, 2), (1, 0), (0, 0), (1, 2))],
                 [((1, 0), (2, 1), (1, 1), (2, 0)), ((0, 1), (2, 0), (0, 0), (2, 1)), ((0, 0), (1, 1), (0, 1), (1, 0))]]
        flat = [sp for row in specs for sp in row]
        B = L.shape[0]
        left = torch.cat([m[sp[k][0]][sp[k][1]] for k in (0, 2) for sp in flat])
        right = torch.cat([m[sp[k][0]][sp[k][1]] for k in (1, 3) for sp in flat])
        prod = _polymul(left, right)
        prod = prod.reshape(2, 9, B, *prod.shape[-2:])
        cofs = prod[0] - prod[1]  # (9, B, ., .)
        adj = [[cofs[3 * i + j] for j in range(C)] for i in range(C)]
        # det = m00 c00 + m01 c01 + m02 c02 (c0j = adj[j][0])
        dp = _polymul(torch.cat([m[0][0], m[0][1], m[0][2]]), torch.cat([cofs[0], cofs[3], cofs[6]]))
        dp = dp.reshape(3, B, *dp.shape[-2:])
        det = dp[0] + dp[1] + dp[2]
    nd = det.shape[-1]
    return [[_pad_to(a, nd) for a in row] for row in adj], det


def _unit(like: torch.Tensor) -> torch.Tensor:
    out = torch.zeros_like(like)
    r = like.shape[-1] // 2
    out[:, r, r] = 1
    return out


def _evaluate(polys: torch.Tensor, e1: torch.Tensor, e2: torch.Tensor) -> torch.Tensor:
    """``Σ_uv P[u, v] e1[u, t1] e2[v, t2]`` for a stack ``(N, n, n)`` of real windows → ``(N, h, w)``."""
    return e1.transpose(0, 1) @ (polys.to(e1.dtype) @ e2)


def _filter_block_poly(stacked: torch.Tensor, det_poly: torch.Tensor, e1, e2, out: torch.Tensor,
                       amp: torch.Tensor | None = None) -> torch.Tensor:
    """Write ``M(ω) · adj(ω) · diag(sq) / det(ω)`` into ``out (B, C, C, h, w)``; returns ``det (B, h, w)``
    and the float64 values.

    ``stacked (B·C·C, n, n)``: the adjugate windows with ``Σ^{1/2}`` folded into column j;
    ``amp``: the radial factor :func:`_radial_matrix` (``M``; None: identity), applied in
    float64 before the one cast into ``out``.
    """
    det = _evaluate(det_poly, e1, e2)
    vals = _evaluate(stacked, e1, e2).reshape(out.shape)
    vals.mul_((1 / det)[:, None, None])
    if amp is not None:
        vals = _apply_radial(vals, amp)
    out.copy_(vals)  # (a multiply with a lower-precision out= is several times slower than this)
    return det, vals


def sar_filter(params: SARParams, size: tuple[int, int], dtype: torch.dtype = torch.complex128,
               tol: float = 0.0, row_block: int | None = None, factor: bool = False):
    """The synthesis filter ``F_t = Λ_t^{-1} Σ^{1/2}`` (times ``sqrt(g(|f|))``) on the rfft half grid.

    ``g``: the params' radial band-limit gain (:func:`radial_gain`), when they have one.

    Built in float64 in blocks of rows (bounded memory at 4096² and beyond) and stored as
    ``dtype``. For a diagonal support (``pca2d``) only the diagonal is kept:
    ``(B, C, H, W//2+1)``; otherwise ``(B, C, C, H, W//2+1)``.

    ``factor=True`` returns ``(F, draw factor)`` (:func:`draw_factor`, built from each block's
    float64 values before the cast; None for a diagonal or one-plane filter).

    Raises
    ------
    UnstableModelError
        if ``min_t |det Λ_t| < tol``.
    """
    H, W = size
    B, C = params.sigma2.shape
    sq = params.sigma2.to(torch.float64).sqrt()
    diag = _is_diagonal(params.support)
    Wr = W // 2 + 1
    if row_block is None:  # ~8 MB of float64 work per block: cache-friendly, memory bounded at any size
        row_block = max(8, (8 << 20) // (16 * C * C * Wr * B))
    shape = (B, C, H, Wr) if diag else (B, C, C, H, Wr)
    F = torch.empty(shape, dtype=dtype, device=params.coef.device)
    min_det = torch.full((B,), math.inf, dtype=torch.float64, device=params.coef.device)
    poly = not diag and C <= 3
    if poly:
        # Cofactors and det as exact trigonometric polynomials (small convolutions), evaluated
        # on the grid by two matmuls each: far less memory traffic than elementwise 3×3 algebra.
        adj, det_poly = _adjugate_polys(params.coef, params.support)
        # Σ^{1/2} scales column j: fold it into the (real) coefficient windows before evaluating.
        stacked = torch.stack([a * sq[:, j, None, None] for row in adj for j, a in enumerate(row)], 1)
        stacked = stacked.reshape(B * C * C, *det_poly.shape[-2:])
        Rd = det_poly.shape[-1] // 2
        e2 = _phases(W, Rd, torch.complex128, params.coef.device, real_half=True)
        e1_all = _phases(H, Rd, torch.complex128, params.coef.device)
    radial = params.radial
    fb = _FactorBuilder(B, C, H, W, dtype, params.coef.device) if factor and not diag and C > 1 else None
    for r0 in range(0, H, row_block):
        rows = slice(r0, min(H, r0 + row_block))
        amp = None if radial is None else _radial_matrix(radial, params.radial_basis,
                                                         _radial_freq((H, W), params.coef.device, rows))
        if poly:
            det, vals = _filter_block_poly(stacked, det_poly, e1_all[:, rows], e2, F[:, :, :, rows], amp)
            if fb is not None:
                fb.add(vals, rows)
            min_det = torch.minimum(min_det, det.abs().flatten(1).amin(1))
            continue
        lam = sar_transfer(params.coef, params.support, (H, W), rows)
        if diag:
            d = torch.diagonal(lam, dim1=1, dim2=2).movedim(-1, 1)  # (B, C, h, w)
            det_abs = d.abs().prod(1)
            num = sq[:, :, None, None] if amp is None else sq[:, :, None, None] * amp
            F[:, :, rows] = (num / d).to(dtype)
        else:
            _, det = _inverse(lam, sq, F[:, :, :, rows])
            if amp is not None:
                F[:, :, :, rows] = _apply_radial(F[:, :, :, rows], amp)
            if fb is not None:
                fb.add(F[:, :, :, rows], rows)
            det_abs = det.abs()
        min_det = torch.minimum(min_det, det_abs.flatten(1).amin(1))
    bad = min_det < tol
    if bad.any():
        raise UnstableModelError(
            f"SAR model is unstable at size {H}x{W}: min_t |det Λ_t| = {float(min_det.min()):.3g} "
            f"< tolerance {tol:g} (batch entries {bad.nonzero().flatten().tolist()}); "
            "refit with stabilize=True or a smaller support")
    if factor:
        return F, None if fb is None else fb.result()
    return F


def _complex_of(dtype: torch.dtype) -> torch.dtype:
    return torch.complex64 if dtype in (torch.float32, torch.float16, torch.bfloat16) else torch.complex128


class DrawFactor(NamedTuple):
    """A cheaper filter for *drawing* a colour-coupled field: ``U · (D ⊙ ε̂)`` per frequency.

    ``L = U D`` (``U`` unit lower triangular, ``D`` real positive diagonal) is the Cholesky
    factor of the field's cross-spectral density ``F F^H``. White complex Gaussian noise is
    invariant under a unitary map, so ``L ε̂`` and ``F ε̂`` are the same random field (for
    random-phase noise only their second moments agree: plane 0 of ``L ε̂`` has its power exactly): the
    draw costs one real scale and ``C (C - 1) / 2`` complex multiply-adds per frequency
    instead of ``C²`` complex multiply-adds (measured 0.19 → 0.11 ms at 256²×3, 1 thread). A given noise
    is *not* mapped to the same field as by ``F`` (which is the SAR recursion's response):
    explicit noise always goes through ``F``.

    Attributes
    ----------
    scale : torch.Tensor
        ``(B, C, H, W // 2 + 1, 2)`` real: ``D`` on the real and imaginary parts; on the CPU
        the sqrt 2 of the half spectrum's columns 0 and W/2 is folded in (``folded``).
    lower : tuple of torch.Tensor
        For ``j = C - 2 .. 0``: ``U[:, j+1:, j]``, complex ``(B, C - 1 - j, H, W // 2 + 1)``.
    folded : bool
        Whether ``scale`` holds the CPU half spectrum's sqrt 2 (see :func:`sar_synthesize`).
    dc : bool
        Whether the DC term is exact (False where ``F F^H`` is singular there only: then only a
        zero-mean draw, which replaces the DC term by the mean, may use the factor).
    """

    scale: torch.Tensor
    lower: tuple
    folded: bool
    dc: bool


def _cholesky_planes(vals: torch.Tensor):
    """Per-frequency Cholesky factor of ``S = F F^H`` for a block ``F (B, C, C, h, w)``.

    Written out per entry on float64 ``(B, h, w)`` planes (real arithmetic, vectorised over the
    frequencies; no batched tiny LAPACK calls). Returns the diagonal ``[L_jj]``, the entries
    ``{(i, j): (re, im)}`` of ``L`` below it, and a mask of singular pivots (set to 1 there,
    with the column below zeroed).
    """
    C = vals.shape[1]
    re, im = vals.real.to(torch.float64), vals.imag.to(torch.float64)  # contiguous copies

    def s_entry(i: int, j: int):
        a_re = torch.zeros_like(re[:, 0, 0])
        if i == j:
            for k in range(C):
                a_re.addcmul_(re[:, i, k], re[:, i, k]).addcmul_(im[:, i, k], im[:, i, k])
            return a_re, None
        a_im = torch.zeros_like(a_re)
        for k in range(C):
            a_re.addcmul_(re[:, i, k], re[:, j, k]).addcmul_(im[:, i, k], im[:, j, k])
            a_im.addcmul_(im[:, i, k], re[:, j, k]).addcmul_(re[:, i, k], im[:, j, k], value=-1)
        return a_re, a_im

    L: dict = {}
    D = []
    bad_any = torch.zeros_like(re[:, 0, 0], dtype=torch.bool)
    for j in range(C):
        sjj = s_entry(j, j)[0]
        d = sjj.clone()
        for k in range(j):
            d.sub_(L[j, k][0].square()).sub_(L[j, k][1].square())
        # A pivot at rounding level of the plane's power: singular there.
        bad = d <= 1e-12 * sjj.clamp_min(1e-300)
        if bool(bad.any()):
            bad_any |= bad
            d.masked_fill_(bad, 1.0)
        d = d.sqrt_()
        D.append(d)
        for i in range(j + 1, C):
            v_re, v_im = s_entry(i, j)
            for k in range(j):  # v -= L_ik conj(L_jk)
                (a, b), (c, e) = L[i, k], L[j, k]
                v_re.sub_(a * c).sub_(b * e)
                v_im.sub_(b * c).add_(a * e)
            v_re.div_(d).masked_fill_(bad, 0.0)
            v_im.div_(d).masked_fill_(bad, 0.0)
            L[i, j] = (v_re, v_im)
    return D, L, bad_any


class _FactorBuilder:
    """Assembles a :class:`DrawFactor` from blocks of rows (inside a filter's float64 block loop)."""

    def __init__(self, B: int, C: int, H: int, W: int, dtype: torch.dtype, device):
        Wr = W // 2 + 1
        self.W, self.C = W, C
        rdt = torch.empty((), dtype=dtype).real.dtype
        self.scale = torch.empty(B, C, H, Wr, 2, dtype=rdt, device=device)
        self.lower = tuple(torch.empty(B, C - 1 - j, H, Wr, dtype=dtype, device=device) for j in range(C - 2, -1, -1))
        self.ok, self.dc = True, True

    def add(self, vals: torch.Tensor, rows: slice) -> None:
        if not self.ok:
            return
        D, L, bad = _cholesky_planes(vals)
        if bool(bad.any()):
            at_dc = torch.zeros_like(bad)
            if rows.start == 0:
                at_dc[:, 0, 0] = True
            if bool((bad & ~at_dc).any()):  # singular away from DC: the filter draws instead
                self.ok = False
                return
            self.dc = False
        C = self.C
        for j in range(C):
            self.scale[:, j, rows] = D[j][..., None]
        for n, j in enumerate(range(C - 2, -1, -1)):
            for m, i in enumerate(range(j + 1, C)):
                self.lower[n][:, m, rows] = torch.complex(L[i, j][0] / D[j], L[i, j][1] / D[j])

    def result(self) -> DrawFactor | None:
        if not self.ok:
            return None
        folded = self.scale.device.type == "cpu"
        if folded:  # the CPU draw leaves columns 0 and W/2 (even W) unscaled: their sqrt 2 here
            Wr = self.scale.shape[-2]
            self.scale[..., :: Wr - 1 if self.W % 2 == 0 and Wr > 1 else Wr, :] *= math.sqrt(2)
        return DrawFactor(self.scale, self.lower, folded, self.dc)


def draw_factor(filt: torch.Tensor, W: int, row_block: int | None = None) -> DrawFactor | None:
    """The :class:`DrawFactor` of a colour filter ``(B, C, C, H, W // 2 + 1)``; None where it does not
    apply (one plane, a diagonal filter, or ``F F^H`` singular at a frequency other than DC:
    the filter itself is then used).

    The Cholesky factor is written out per entry, vectorised over the frequencies, in float64,
    in blocks of rows. (:func:`sar_filter` with ``factor=True`` builds it inside its own block
    loop, from the float64 values before their cast.)
    """
    if filt.dim() != 5 or filt.shape[1] < 2:
        return None
    B, C, _, H, Wr = filt.shape
    if Wr != W // 2 + 1:
        raise ValueError(f"filter has {Wr} columns, a width of {W} needs {W // 2 + 1}")
    if row_block is None:
        row_block = max(8, (8 << 20) // (16 * C * C * Wr * B))
    fb = _FactorBuilder(B, C, H, W, filt.dtype, filt.device)
    for r0 in range(0, H, row_block):
        rows = slice(r0, min(H, r0 + row_block))
        fb.add(filt[:, :, :, rows], rows)
    return fb.result()


def sar_synthesize(params: SARParams, size, generator: torch.Generator | None = None,
                   filt: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                   tol: float = DEFAULT_TOL, zero_mean: bool = True,
                   factor: DrawFactor | None = None, noise_kind: str = DEFAULT_NOISE,
                   power: torch.Tensor | None = None) -> torch.Tensor:
    """Draw one field per batch entry: ``Y = IDFT(F_t · DFT(ε)) + mean`` (functional core).

    ``zero_mean=True`` drops the DC noise term, so the field's spatial mean is exactly
    ``params.mean`` (for low-pass textures ``|det Λ_0|`` is tiny and the exact field's sample
    mean would wander by ``sqrt(S_0 / N)``); ``False`` draws the exact SAR field.

    ``noise_kind`` (drawn noise only, :func:`~torchbtf.models.spectral.white_spectrum`): ``"phase"`` (default) draws
    random-phase noise, so every draw's periodogram is the model's density on the output grid
    and a one-plane field's (or a diagonal model's planes') sample variance is the calibrated
    one exactly: no draw-to-draw scatter of the power (measured on 8 real textures at 96², median
    spectrum distance to the exemplar 0.87 → 0.65 dB native, with ``power``; docs/real_textures.md).
    ``"gaussian"``: the Gaussian field (the SAR model's own law), whose periodogram scatters
    as an exponential variable around the density at every frequency. ``power`` (random-phase
    draws of a colour filter, :func:`~torchbtf.models.spectral.plane_power` of ``filt``): each
    plane's draw is scaled to that power (:func:`~torchbtf.models.spectral.match_plane_power`;
    the colour coupling's cross terms otherwise leave a plane a few % off in one draw).

    Shape:
        returns ``(B, C, H, W)`` in ``params.dtype``; ``noise`` (optional) is the white unit
        noise ``ε`` of that shape; when not given its spectrum is drawn from ``generator``
        directly in the frequency domain (:func:`~torchbtf.models.spectral.white_spectrum`), saving the forward FFT.
        ``factor`` (optional, :func:`draw_factor` of ``filt``) draws the same random field
        more cheaply; it is used only for drawn noise.
    """
    H, W = check_size(size)
    B, C = params.sigma2.shape
    phase = check_noise_kind(noise_kind) == "phase"
    dtype = params.coef.dtype  # params.dtype, without the dataclass walk (per-sample path)
    if filt is None:
        filt = sar_filter(params, (H, W), _complex_of(dtype), tol)
    through_factor = noise is None and factor is not None and (factor.dc or zero_mean)
    if through_factor:
        e = _half_spectrum_noise((B, C, H, W), dtype, filt.device, generator, 1.0 / math.sqrt(2 * H * W),
                                 None if factor.folded else True, phase)
    elif noise is None:
        # Drawn at the scale that makes an unnormalised inverse FFT give the field:
        # sqrt(N / 2) (the spectrum of unit noise) times 1 / N (the inverse DFT). On the CPU the
        # inverse real FFT takes the Hermitian part of columns 0 and W/2 itself (tested), so
        # they are only rescaled, not symmetrised: the same field, a few small ops fewer.
        explicit = filt.device.type != "cpu"
        e = _half_spectrum_noise((B, C, H, W), dtype, filt.device, generator, 1.0 / math.sqrt(2 * H * W), explicit,
                                 phase)
    elif tuple(noise.shape) != (B, C, H, W):
        raise ValueError(f"noise must be ({B}, {C}, {H}, {W}), got {tuple(noise.shape)}")
    elif not bool(torch.isfinite(noise).all()):
        raise ValueError("noise contains NaN/Inf values")
    else:
        e = torch.fft.rfft2(noise.to(dtype), norm="forward")
    if through_factor:  # U · (D ⊙ ε̂) in place: the real scale, then column j of U, last first
        y = e
        torch.view_as_real(y).mul_(factor.scale)
        for j, u in zip(range(C - 2, -1, -1), factor.lower):
            y[:, j + 1:].addcmul_(u, y[:, j:j + 1])
    elif filt.dim() == 4:
        y = filt * e
    else:
        y = filt[:, :, 0] * e[:, 0:1]
        for j in range(1, C):
            y.addcmul_(filt[:, :, j], e[:, j:j + 1])
    if phase and power is not None and noise is None and params.basis is None and C > 1:
        match_plane_power(y, power / (H * W), W)  # (the half spectrum here is the DFT over N: norm="forward")
    # The mean enters as the DC term (a constant field), not as an extra pass over the output;
    # zero_mean drops the noise's DC term.
    mean = params.mean if params.basis is None else torch.zeros_like(params.mean)
    if zero_mean:
        y[..., 0, 0] = mean
    else:
        y[..., 0, 0] += mean
    z = torch.fft.irfft2(y, s=(H, W), norm="forward")
    if params.basis is not None:
        return kl_inverse(z, params.mean, params.basis)
    return z


# ---------------------------------------------------------------------------- stationary region
def _det_window(coef: torch.Tensor, support: Support) -> torch.Tensor | None:
    """``det Λ(ω)`` as a trigonometric polynomial: its centred coefficient window ``(B, n, n)``.

    Products of the entries' windows (small convolutions), exact in float64; None for a
    non-diagonal support with more than 3 planes (evaluated through the transfer instead).
    """
    K, R = _coef_kernel(coef.to(torch.float64), support)
    C = support.planes
    L = -K
    L[:, range(C), range(C), R, R] += 1
    if _is_diagonal(support):
        det = L[:, 0, 0]
        for i in range(1, C):
            det = _polymul(det, L[:, i, i])
        return det
    if C > 3:
        return None
    m = [[L[:, i, j] for j in range(C)] for i in range(C)]
    if C == 1:
        return m[0][0]
    if C == 2:
        return _polymul(m[0][0], m[1][1]) - _polymul(m[0][1], m[1][0])

    def cof(a, b, c, d):
        return _polymul(m[a[0]][a[1]], m[b[0]][b[1]]) - _polymul(m[c[0]][c[1]], m[d[0]][d[1]])

    return (_polymul(m[0][0], cof((1, 1), (2, 2), (1, 2), (2, 1))) + _polymul(m[0][1], cof((1, 2), (2, 0), (1, 0), (2, 2)))
            + _polymul(m[0][2], cof((1, 0), (2, 1), (1, 1), (2, 0))))


@functools.lru_cache(maxsize=32)
def _det_phases(H: int, W: int, R: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The phases :func:`sar_det` evaluates a determinant window with, cached per size."""
    return _phases(H, R, torch.complex128, device), _phases(W, R, torch.complex128, device, real_half=True)


def sar_det(coef: torch.Tensor, support: Support, size) -> torch.Tensor:
    """``det Λ_t`` on the rfft half grid of ``size``: complex128 ``(B, H, W // 2 + 1)``.

    Examples
    --------
    >>> sup = Support.hierarchical(1, planes=1)  # 4 neighbours, two-sided
    >>> float(sar_det(torch.full((1, 4), 0.2), sup, (8, 8))[0, 0, 0].real)  # 1 − 4·0.2 at ω = 0
    0.2
    """
    H, W = check_size(size)
    P = _det_window(coef, support)
    if P is None:
        return _det(sar_transfer(coef, support, (H, W)))
    return _evaluate(P, *_det_phases(H, W, P.shape[-1] // 2, coef.device))


def sar_region(support: Support, size, tol: float = DEFAULT_TOL) -> StationaryRegion:
    """The stationary region of SAR coefficients on ``support``, checked on ``size``'s grid.

    Use an oversampled grid (:func:`~torchbtf.models.region.check_grid` of the data's size),
    not the data's own: a zero of ``det Λ`` between the data's frequencies is no valid model.

    Examples
    --------
    >>> region = sar_region(Support.hierarchical(1, planes=1), (64, 64))
    >>> region.contains(torch.tensor([[0.2] * 4, [0.3] * 4])).tolist()  # Σ a < 1 is stationary
    [True, False]
    """
    size = check_size(size)
    C = support.planes
    # Λ is affine in the coefficients: det Λ is a polynomial of degree C along any line.
    window = (lambda c: _det_window(c, support)) if C <= 3 or _is_diagonal(support) else None

    def evaluate(P: torch.Tensor) -> torch.Tensor:
        return _evaluate(P, *_det_phases(*size, P.shape[-1] // 2, P.device))

    return StationaryRegion(lambda c: sar_det(c, support, size), tol, grid=size, layout="half", degree=C,
                            window=window, evaluate=evaluate)


# ---------------------------------------------------------------------------- estimation
def _loglik_terms(coef: torch.Tensor, support: Support, size: tuple[int, int], eqs, slices):
    """Profile log-likelihood per image, divided by N, and σ̂ (differentiable in ``coef``)."""
    H, W = size
    N = H * W
    lam = sar_transfer(coef, support, (H, W))
    if _is_diagonal(support):
        logdet = torch.diagonal(lam, dim1=1, dim2=2).abs().log().sum(-1)  # (B, h, w)
    else:
        logdet = _det(lam).abs().log()
    sum_logdet = (logdet * _half_weights(W, coef.device)).sum((-2, -1))
    s2 = _residual_variance(coef, eqs, slices)
    d = support.planes
    return sum_logdet / N - 0.5 * s2.clamp_min(1e-300).log().sum(-1) - 0.5 * d * (1 + math.log(2 * math.pi)), s2


@functools.lru_cache(maxsize=64)  # data-driven supports differ per image: bounded
def _derivative_index(support: Support, device):
    """Gather indices of the analytic gradient and Hessian of ``Σ_t log|det Λ_t|``.

    With ``M = Λ^{-1}`` and term k = ``(i_k, j_k, s_k)``:
    ``∂/∂a_k = −Σ_t Re[e^{iω·s_k} M_{j_k i_k}]`` and
    ``∂²/∂a_k∂a_l = −Σ_t Re[e^{iω·(s_k + s_l)} M_{j_k i_l} M_{j_l i_k}]``: Fourier sums of
    the entries of M and of products of two entries, at lags within ``2R``. Returns the entry
    pairs to multiply, the lag window radius and the index tensors.
    """
    C, R2 = support.planes, 2 * max(support.radius, 0)
    terms = support.terms
    diag = _is_diagonal(support)
    T = len(terms)
    need = set()
    zero = []  # (k, l) whose product is identically 0 (off-diagonal entries of a diagonal M)
    for k, (ik, jk, sk) in enumerate(terms):
        for m, (il, jl, sl) in enumerate(terms):
            if diag and not (jk == il and jl == ik):
                zero.append((k, m))
            else:
                need.add(jk * C + il)
                need.add(jl * C + ik)
    ents = sorted(need) or [0]
    # Products M_p M_q for p <= q in the entries used, grouped by p (contiguous slices of ents).
    pos = {e: n for n, e in enumerate(ents)}
    pairs: dict[tuple[int, int], int] = {}
    for n, p in enumerate(ents):
        for q in ents[n:]:
            pairs[(p, q)] = len(pairs)
    pair_pos = [(pos[p], pos[q]) for p, q in pairs]
    pidx = [[0] * T for _ in range(T)]
    for k, (ik, jk, sk) in enumerate(terms):
        for m, (il, jl, sl) in enumerate(terms):
            if not (diag and not (jk == il and jl == ik)):
                p, q = jk * C + il, jl * C + ik
                pidx[k][m] = pairs[(min(p, q), max(p, q))]
    lag = torch.tensor([s for _, _, s in terms], dtype=torch.long)
    u = lag[:, None, :] + lag[None, :, :] + R2  # (T, T, 2)
    out = {
        "R2": R2,
        "ents": torch.tensor(ents, dtype=torch.long, device=device), "npairs": len(pairs),
        "contiguous": ents == list(range(ents[0], ents[0] + len(ents))), "pos": pos,
        "pi": torch.tensor([a for a, _ in pair_pos], dtype=torch.long, device=device),
        "qi": torch.tensor([b for _, b in pair_pos], dtype=torch.long, device=device),
        "pidx": torch.tensor(pidx, dtype=torch.long, device=device),
        "u1": u[..., 0].to(device), "u2": u[..., 1].to(device),
        "zero": torch.tensor(zero, dtype=torch.long, device=device).reshape(-1, 2),
        "gent": torch.tensor([j * C + i for i, j, _ in terms], dtype=torch.long, device=device),
        "g1": (lag[:, 0] + R2).to(device), "g2": (lag[:, 1] + R2).to(device),
    }
    return out


def _lag_sums(A: torch.Tensor, Bm: torch.Tensor, e1: torch.Tensor, e2: torch.Tensor, block_bytes: int = 32 << 20
              ) -> torch.Tensor:
    """``e1 @ (A * Bm) @ e2`` over the frequency grid, in blocks of rows (bounded memory).

    Shape:
        ``A (B, 1 or P, H, Wr)``, ``Bm (B, P, H, Wr)`` → ``(B, P, n, n)``.
    """
    B, P, H, Wr = Bm.shape
    rb = max(1, block_bytes // (16 * B * P * Wr))
    out = None
    for r0 in range(0, H, rb):
        rows = slice(r0, min(H, r0 + rb))
        part = e1[:, rows] @ ((A[:, :, rows] * Bm[:, :, rows]) @ e2)
        out = part if out is None else out + part
    return out


def _inverse3(lam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_inverse` of ``(B, 3, 3, ...)`` matrices with every product written in place (ML's hot path)."""
    m = [[lam[:, i, j] for j in range(3)] for i in range(3)]

    def cof(a, b, c, d, out=None):
        v = torch.mul(m[a[0]][a[1]], m[b[0]][b[1]], out=out)
        return v.sub_(m[c[0]][c[1]] * m[d[0]][d[1]])

    out = torch.empty_like(lam)
    # adj[i][j] = cofactor[j][i], written straight into out
    idx = {(0, 0): ((1, 1), (2, 2), (1, 2), (2, 1)), (1, 0): ((1, 2), (2, 0), (1, 0), (2, 2)),
           (2, 0): ((1, 0), (2, 1), (1, 1), (2, 0)), (0, 1): ((0, 2), (2, 1), (0, 1), (2, 2)),
           (1, 1): ((0, 0), (2, 2), (0, 2), (2, 0)), (2, 1): ((0, 1), (2, 0), (0, 0), (2, 1)),
           (0, 2): ((0, 1), (1, 2), (0, 2), (1, 1)), (1, 2): ((0, 2), (1, 0), (0, 0), (1, 2)),
           (2, 2): ((0, 0), (1, 1), (0, 1), (1, 0))}
    for (i, j), args in idx.items():
        cof(*args, out=out[:, i, j])
    det = m[0][0] * out[:, 0, 0]
    det.add_(m[0][1] * out[:, 1, 0]).add_(m[0][2] * out[:, 2, 0])
    r = 1 / det
    out.mul_(r[:, None, None])
    return out, det


@functools.lru_cache(maxsize=32)
def _ml_phases(H: int, W: int, R: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``e1 (n, H)`` and the weighted ``e2 (Wr, n)`` (half-grid column weights, ``/ N``) of the lag sums, cached."""
    e1 = _phases(H, R, torch.complex128, device)
    e2 = (_phases(W, R, torch.complex128, device, real_half=True) * _half_weights(W, device)).transpose(0, 1)
    return e1, e2.contiguous() / (H * W)


def _logdet_hessian(E: torch.Tensor, ix: dict, size: tuple[int, int], f: int = 1) -> torch.Tensor:
    """Hessian of ``(1/N) Σ_t log|det Λ_t|`` from the entries ``E (B, nE, H, Wr)`` of ``Λ^{-1}``.

    ``f > 1``: the Fourier sums on every f-th frequency of each axis (``f`` divides H and
    W), the trapezoidal rule of the same integral on an ``(H/f) × (W/f)`` torus: for the
    smooth periodic integrand its error falls exponentially with the grid size
    (:func:`_adaptive_logdet_hessian` checks it).
    """
    H, W = size
    if f > 1:
        E = E[:, :, ::f, ::f]
        H, W = H // f, W // f
    e1, e2 = _ml_phases(H, W, ix["R2"], E.device)
    B, P = E.shape[0], ix["npairs"]
    Wr = E.shape[-1]
    # All products M_p M_q (p <= q) at once, in blocks of rows (bounded memory).
    rb = max(1, (32 << 20) // (16 * B * P * Wr))
    F2 = None
    for r0 in range(0, H, rb):
        Eb = E[:, :, r0:r0 + rb]
        prod = Eb[:, ix["pi"]]
        part = e1[:, r0:r0 + rb] @ (prod.mul_(Eb[:, ix["qi"]]) @ e2)
        F2 = part if F2 is None else F2 + part
    hess = -F2.real[:, ix["pidx"], ix["u1"], ix["u2"]]
    if ix["zero"].numel():
        hess[:, ix["zero"][:, 0], ix["zero"][:, 1]] = 0
    return hess


HESS_CHECK = 1e-5  # a subgrid log-det Hessian is used where it agrees with the next coarser one to this


def _adaptive_logdet_hessian(E: torch.Tensor, ix: dict, size: tuple[int, int], f: int) -> tuple[torch.Tensor, int]:
    """The log-det Hessian on the coarsest subgrid (factor ``≤ f``) that its own check accepts.

    A subgrid sum is accepted where it agrees with the sum on a grid half as fine to
    ``HESS_CHECK`` relative (max-norm): the trapezoidal error of an analytic periodic
    integrand falls like ``exp(−N d)``, so the finer one is then accurate to about
    ``HESS_CHECK²``. Near the stationary boundary (``det Λ`` close to 0 somewhere, a sharp
    integrand) this ends on the full grid, the exact Hessian. Returns the Hessian and its factor.
    """
    coarse = None
    while f > 1:
        fine = _logdet_hessian(E, ix, size, f)
        if coarse is None:
            coarse = _logdet_hessian(E, ix, size, 2 * f)
        scale = fine.abs().flatten(1).amax(1).clamp_min(1e-300)
        if bool(((fine - coarse).abs().flatten(1).amax(1) <= HESS_CHECK * scale).all()):
            return fine, f
        coarse, f = fine, f // 2
    return _logdet_hessian(E, ix, size, 1), 1


def _hessian_factor(size: tuple[int, int], min_n: int = 16) -> int:
    """Largest power of 2, ``f``, with ``2f`` dividing both sides and ``size / 2f ≥ min_n``."""
    f = 1
    while all(n % (4 * f) == 0 and n // (4 * f) >= min_n for n in size):
        f *= 2
    return f


def _loglik_derivatives(coef: torch.Tensor, support: Support, size: tuple[int, int], eqs, slices,
                        hessian: bool | int = True):
    """Per-pixel profile log-likelihood ``ℓ``, σ̂, the analytic gradient and Hessian of ``ℓ``.

    The log-determinant part is a few Fourier sums on the data grid (:func:`_derivative_index`),
    evaluated at the lags of the support only (two small matmuls per entry product, in blocks
    of rows); the σ̂ part is ``−½ Σ_i log σ̂_i`` of the quadratic forms ``σ̂_i(a)``.
    ``hessian``: True (exact), False (none), or an int ``f > 1``: the log-det part from the
    coarsest subgrid of factor ``≤ f`` that passes its check (:func:`_adaptive_logdet_hessian`;
    then a 5th value, the factor used, is returned).

    Shape:
        coef ``(B, T)`` → ``(B,)``, ``(B, C)``, ``(B, T)``, ``(B, T, T)`` (None without ``hessian``).
    """
    H, W = size
    N = H * W
    B = coef.shape[0]
    C = support.planes
    dev = coef.device
    lam = sar_transfer(coef, support, (H, W))
    M, det = _inverse3(lam) if C == 3 else _inverse(lam)
    w = _half_weights(W, dev)
    s2 = _residual_variance(coef, eqs, slices)
    logdet = 0.5 * (det.real * det.real + det.imag * det.imag).log()  # (no hypot per frequency)
    ll = ((logdet * w).sum((-2, -1)) / N - 0.5 * s2.clamp_min(1e-300).log().sum(-1)
          - 0.5 * C * (1 + math.log(2 * math.pi)))
    ix = _derivative_index(support, dev)
    ents = ix["ents"].tolist()
    e1, e2 = _ml_phases(H, W, ix["R2"], dev)
    Mf = M.reshape(B, C * C, H, -1)
    F1 = (e1 @ (Mf @ e2)).real  # (B, C², n, n): (1/N) Σ_t Re[e^{iω·u} M]
    g = -F1[:, ix["gent"], ix["g1"], ix["g2"]]
    hess, used = None, 1
    if hessian is not False:
        E = Mf[:, ents[0]:ents[0] + len(ents)] if ix["contiguous"] else Mf[:, ix["ents"]]
        if hessian is True or int(hessian) <= 1:
            hess = _logdet_hessian(E, ix, (H, W))
        else:
            hess, used = _adaptive_logdet_hessian(E, ix, (H, W), int(hessian))
    g = g.clone()
    for i, ((G, h, _), sl) in enumerate(zip(eqs, slices)):
        a = coef[:, sl]
        r = (G @ a.unsqueeze(-1)).squeeze(-1) - h  # ½ ∇σ̂_i
        s = s2[:, i, None]
        g[:, sl] -= r / s
        if hess is not None:
            hess[:, sl, sl] += -G / s[..., None] + 2 * r[:, :, None] * r[:, None, :] / (s[..., None] ** 2)
    if hessian is not True and hessian is not False:
        return ll, s2, g, hess, used
    return ll, s2, g, hess


ML_GTOL = 1e-6  # converged: max |∂ℓ/∂a| of the per-pixel log-likelihood below this


def _newton_direction(g: torch.Tensor, hess: torch.Tensor) -> torch.Tensor:
    """Ascent direction ``(−H)^{-1} g`` with the eigenvalues of ``−H`` made positive.

    Where the likelihood is not concave (far from the optimum) negative curvature is
    reflected (``|λ|``) and tiny curvature floored: a descent direction of ``−ℓ`` always, the
    exact Newton step near the optimum.
    """
    A = -0.5 * (hess + hess.transpose(1, 2))
    lam, V = torch.linalg.eigh(A)
    lam = lam.abs()
    lam = torch.maximum(lam, 1e-10 * lam.amax(1, keepdim=True).clamp_min(1e-300))
    return (V @ ((V.transpose(1, 2) @ g.unsqueeze(-1)).squeeze(-1) / lam).unsqueeze(-1)).squeeze(-1)


def _trial_loglik(coef: torch.Tensor, support: Support, size: tuple[int, int], eqs, slices) -> torch.Tensor:
    """Per-pixel profile log-likelihood ``(B,)`` alone (no derivatives): what a line search needs.

    ``det Λ`` on the data grid from its window (:func:`_det_window`: two small matmuls, no
    3×3 closed form over the grid) where the support has one.
    """
    P = _det_window(coef, support)
    if P is None:
        return _loglik_terms(coef, support, size, eqs, slices)[0]
    H, W = size
    e1, e2 = _det_phases(H, W, P.shape[-1] // 2, coef.device)
    det = _evaluate(P, e1, e2)
    logdet = 0.5 * ((det.real ** 2 + det.imag ** 2).log() * _half_weights(W, coef.device)).sum((-2, -1))
    s2 = _residual_variance(coef, eqs, slices)
    return (logdet / (H * W) - 0.5 * s2.clamp_min(1e-300).log().sum(-1)
            - 0.5 * support.planes * (1 + math.log(2 * math.pi)))


def _ml_newton(coef: torch.Tensor, support: Support, size, eqs, slices, region: StationaryRegion,
               max_iter: int, gtol: float = 1e-10):
    """Newton ascent of the profile likelihood that never leaves the stationary region.

    Each step is backtracked (halved) until it increases ℓ (Armijo) and the segment from the
    current iterate to the trial point stays in ``region`` (so every iterate is in the
    component of the start; :meth:`~torchbtf.models.region.StationaryRegion.step`, which
    certifies short steps from the margin alone). Stops at ``max |g| < gtol``, after
    ``max_iter`` steps, or when no step can increase ℓ any more (at the rounding level of ℓ,
    or at the region's edge). The log-det part of the Hessian comes from the coarsest
    subgrid of the data's frequencies whose own check accepts it
    (:func:`_adaptive_logdet_hessian`; the full grid near the boundary); the gradient and
    the likelihood are always exact.
    """
    a = coef.clone()
    fh = _hessian_factor(size)

    def derivatives(a, fh):
        if fh > 1:
            return _loglik_derivatives(a, support, size, eqs, slices, hessian=fh)
        return (*_loglik_derivatives(a, support, size, eqs, slices), 1)

    ll, s2, g, hess, fh = derivatives(a, fh)
    det_a = region.det(a)
    margin_a = min_abs(det_a)
    B = a.shape[0]
    stalled = torch.zeros(B, dtype=torch.bool, device=a.device)
    slow = torch.zeros(B, dtype=torch.long, device=a.device)
    it = 0
    slack = 64 * torch.finfo(torch.float64).eps
    while it < max_iter:
        active = (g.abs().amax(1) > gtol) & ~stalled
        if not active.any():
            break
        it += 1
        d = _newton_direction(g, hess)
        slope = (g * d).sum(1)
        t = torch.ones(B, dtype=torch.float64, device=a.device)
        done = ~active
        new, ll_new = a.clone(), ll.clone()
        det_new, margin_new = det_a.clone(), margin_a.clone()
        # Fraction to the boundary: one step may bring the margin down 10×, not to 0, so
        # the likelihood's own barrier (on the data grid) can turn the iterate away.
        thr = torch.clamp(0.1 * margin_a, min=region.tol)
        for _ in range(30):
            trial = a + t[:, None] * d
            ll_t = _trial_loglik(trial, support, size, eqs, slices)
            cand = torch.isfinite(ll_t) & (ll_t >= ll + 1e-4 * t * slope - slack * (ll.abs() + 1)) & ~done
            if bool(cand.any()):  # the region check only where the likelihood accepts
                ok, det_t, m_t = region.step(a[cand], trial[cand], thr[cand], det_start=det_a[cand],
                                             margin_start=margin_a[cand])
                idx = cand.nonzero().flatten()[ok]
                new[idx], ll_new[idx] = trial[idx], ll_t[idx]
                det_new[idx], margin_new[idx] = det_t[ok], m_t[ok]
                done[idx] = True
            if bool(done.all()):
                break
            t = torch.where(done, t, 0.5 * t)
        # No acceptable step, or three steps in a row that gain nothing: at the rounding level
        # of ℓ, or pressed against the region's edge.
        slow = torch.where(active & done & (ll_new - ll <= 1e-12 * (ll.abs() + 1)), slow + 1, torch.zeros_like(slow))
        stalled |= ~done | (slow >= 3)
        moved = active & done
        if not moved.any():
            break
        a = torch.where(moved[:, None], new, a)
        ll2, s22, g2, hess2, fh = derivatives(a, fh)
        ll, s2 = torch.where(moved, ll2, ll), torch.where(moved[:, None], s22, s2)
        g, hess = torch.where(moved[:, None], g2, g), torch.where(moved[:, None, None], hess2, hess)
        det_a, margin_a = det_new, margin_new
    return a, ll, s2, g, hess, it


def sar_fit(x: torch.Tensor, support: Support, method: str = "ls", max_iter: int = 100,
            correlation: str = "auto", mean: torch.Tensor | None = None,
            dtype: torch.dtype | None = None, noise_floor: torch.Tensor | None = None,
            tol: float = DEFAULT_TOL) -> dict[str, Any]:
    """Fit SAR coefficients to zero-mean planes ``x`` (functional core of :class:`SAREstimator`).

    ``noise_floor (B, C)``: a white-noise variance added to each plane's zero-lag correlation
    (a ridge on the normal equations: the fit of ``x`` plus independent noise of that
    variance), which keeps band-limited planes (octaves with no power) well-posed.

    ``"ml"`` maximises the exact torus likelihood by Newton's method with the analytic
    Hessian, inside the stationary region (:func:`sar_region`, checked on an oversampled grid
    with tolerance ``tol``): from the LS estimate, or, where that is outside, from it shrunk
    to 0.9 of the way to the region's boundary. Every step stays inside. The log-det part of
    the Hessian is summed on the coarsest subgrid of the data's frequencies that agrees with
    the next coarser one to ``HESS_CHECK`` (the full grid near the boundary); the likelihood
    and gradient are exact, and :func:`sar_information` always uses the full grid.
    ``max_iter`` bounds the Newton steps; a fit that stops without converging warns
    (:class:`ConvergenceWarning`).

    Returns a dict with ``coef (B, T)``, ``sigma2 (B, C)`` (float64) and, for ``"ml"``,
    ``loglik (B,)`` and ``info`` (``converged``, ``iterations``, ``grad_norm``, ``margin`` =
    ``min |det Λ|`` on the check grid, ``check_grid``, ``local_max`` = negative definite
    Hessian, ``start_shrink`` = factor applied to the LS start).
    """
    y = x.to(torch.float64)
    H, W = y.shape[-2:]
    eqs = _normal_equations(y, support, correlation)
    slices = _plane_slices(support)
    # Constant planes: C_ii(0), the variance, is below the input's resolution at its level.
    var = torch.stack([c0 for _, _, c0 in eqs], 1)
    check_texture(var, mean if mean is not None else torch.zeros_like(var), dtype or x.dtype)
    if noise_floor is not None:
        eqs = _with_noise_floor(eqs, support, noise_floor.to(torch.float64))
    coefs = []
    for i, (G, h, c0) in enumerate(eqs):
        try:
            a = torch.linalg.solve(G, h.unsqueeze(-1)).squeeze(-1)
        except RuntimeError as e:  # singular normal equations
            raise ValueError(f"singular normal equations for plane {i}: the neighbours are linearly dependent "
                             "(constant or degenerate plane?)") from e
        if not torch.isfinite(a).all():
            raise ValueError(f"non-finite LS solution for plane {i}: ill-conditioned normal equations")
        coefs.append(a)
    coef = torch.cat(coefs, dim=1)
    sigma2 = _residual_variance(coef, eqs, slices)
    out: dict[str, Any] = {"coef": coef, "sigma2": sigma2, "eqs": eqs}
    if method == "ls":
        return out
    if method != "ml":
        raise ValueError(f"method must be 'ls' or 'ml', got {method!r}")
    grid = check_grid((H, W), support.radius)
    region = sar_region(support, grid, tol)
    # The start needs a margin, not precision: LS shrunk on a grid of half the check grid's
    # size (a sixteenth of the work), then checked on the check grid itself.
    coarse = check_grid((H, W), support.radius, factor=0.5)
    c = (sar_region(support, coarse, tol) if coarse != grid else region).shrink_into(coef, samples=8, steps=8)
    c_max = torch.where(c < 1, 0.9 * c, torch.ones_like(c))
    if coarse != grid:
        bad = ~region.contains(coef * c_max[:, None], samples=8)
        if bool(bad.any()):  # (a zero the coarse grid missed): the fine grid's own shrink
            cf = region.shrink_into(coef[bad], samples=8, steps=8)
            c_max[bad] = torch.where(cf < 1, 0.9 * cf, torch.ones_like(cf))
    start = coef * c_max[:, None]
    a, ll, s2, g, hess, n_iter = _ml_newton(start, support, (H, W), eqs, slices, region, max_iter)
    gnorm = g.abs().amax(1)
    ok = torch.isfinite(ll) & (gnorm < ML_GTOL)
    margin = region.margin(a)
    if not bool(ok.all()):
        b = int((~ok).nonzero()[0])
        warnings.warn(f"SAR maximum likelihood stopped without converging after {n_iter} Newton steps "
                      f"(image {b}: max |gradient| {float(gnorm[b]):.3g} ≥ {ML_GTOL:g}, margin to the "
                      f"stationary boundary min |det Λ| = {float(margin[b]):.3g})", ConvergenceWarning, stacklevel=3)
    out.update(coef=a, sigma2=s2, loglik=ll * H * W,
               info={"converged": bool(ok.all()), "iterations": n_iter, "grad_norm": float(gnorm.max()),
                     "margin": [float(m) for m in margin], "check_grid": list(grid),
                     # strict local maximum: negative definite Hessian (not a saddle of a mirror symmetry)
                     "local_max": [bool(v) for v in (torch.linalg.eigvalsh(hess).amax(1) < 0)],
                     "start_shrink": [float(v) for v in c_max]})
    return out


def _centred(x: torch.Tensor, params: SARParams) -> torch.Tensor:
    y = check_images(x).to(torch.float64)
    if params.basis is not None:
        return kl_forward(y, params.mean, params.basis)
    return y - params.mean.to(torch.float64)[..., None, None]


def sar_loglik(x: torch.Tensor, params: SARParams) -> torch.Tensor:
    """Exact torus log-likelihood of ``x`` under ``params``' coefficients, profiled over σ.

    ``Σ_t log|det Λ_t| − (N/2) Σ_i log σ̂_i − (N d/2)(1 + log 2π)`` with ``σ̂_i`` the residual
    variance of ``x`` (MODEL.md). Shape: ``x (B, C, H, W)`` → ``(B,)`` float64.
    """
    y = _centred(x, params)
    H, W = y.shape[-2:]
    eqs = _normal_equations(y, params.support)
    ll, _ = _loglik_terms(params.coef.to(torch.float64), params.support, (H, W), eqs, _plane_slices(params.support))
    return ll * H * W


def sar_information(x: torch.Tensor, params: SARParams) -> torch.Tensor:
    """Observed information ``−N ∇²ℓ(a)`` of the coefficients at ``params`` (analytic Hessian).

    The matrix the ML Newton iteration uses; positive definite at a strict local maximum.
    Shape: ``x (B, C, H, W)`` → ``(B, T, T)`` float64.
    """
    y = _centred(x, params)
    H, W = y.shape[-2:]
    eqs = _normal_equations(y, params.support)
    *_, hess = _loglik_derivatives(params.coef.to(torch.float64), params.support, (H, W), eqs,
                                   _plane_slices(params.support))
    info = -hess * (H * W)
    return 0.5 * (info + info.transpose(1, 2))


def sar_standard_errors(x: torch.Tensor, params: SARParams) -> torch.Tensor:
    """Asymptotic standard errors of the ML coefficients from the observed information.

    ``sqrt(diag(I^{-1}))`` with ``I`` = :func:`sar_information`, the analytic Hessian the ML
    Newton iteration uses, per image. Where ``I`` is not positive definite (a direction of
    zero or negative curvature: e.g. ``a_s − a_{−s}`` of a mirror-symmetric fit, which the
    likelihood of a two-sided support cannot tell apart), the coefficients that load on that
    direction get ``inf``: they are not determined to first order. Shape: ``(B, T)`` float64.
    """
    info = sar_information(x, params)
    lam, V = torch.linalg.eigh(info)
    flat = lam <= 1e-12 * lam.abs().amax(1, keepdim=True)  # (B, T)
    var = (V * V / torch.where(flat, torch.ones_like(lam), lam)[:, None, :] * (~flat)[:, None, :]).sum(-1)
    undetermined = ((V.abs() > 1e-6) & flat[:, None, :]).any(-1)
    return torch.where(undetermined, torch.full_like(var, math.inf), var.sqrt())


def _check_positive(name: str, value, zero: bool = False, inf: bool = False) -> None:
    """A finite number > 0 (>= 0 with ``zero``; ``inf`` allowed with ``inf``): NaN would silently
    disable a check."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value) \
        and (inf or math.isfinite(value)) and (value >= 0 if zero else value > 0)
    if not ok:
        kind = "a number (inf allowed)" if inf else "a finite number"
        raise ValueError(f"{name} must be {kind} {'>= 0' if zero else '> 0'}, got {value!r}")


class SAREstimator(nn.Module):
    """Estimate 3D SAR parameters from an image batch.

    Parameters
    ----------
    support : Support, optional
        Default: chosen from the data (:func:`torchbtf.support.select_support`: BIC local
        order plus long-lag correlation peaks, one-sided, model at most ``support_bytes``;
        docs/real_textures.md). With ``support_bytes=None``:
        ``Support.nearest(10, planes=C, kind="half")``: 10 one-sided offsets per plane
        pair (LS is then exact ML). Chosen from the run-time/error front of
        ``benchmarks/pareto.py`` (docs/pareto.md): lower texture error than the paper's "3
        neighbours" (``Support.nearest(3)``, the Table 1 setting) on every sample measured, at
        the same fit and synthesis cost.
    method : {"ls", "ml"}
        Least squares (paper eq. 9) or exact maximum likelihood on the torus.
    spectral : {"3d", "pca2d"}
        ``"pca2d"``: KL-decorrelate the planes and fit independent 2D models (the support's
        diagonal pairs).
    stabilize : bool
        If the fit is outside the stationary region (:func:`sar_region`, checked on an
        oversampled grid of twice the image size, 64 to 512 per axis, DC included) or
        degenerate (its implied variance exceeds ``max_variance_ratio`` times the sample
        variance: near-unit-root LS fits of smooth, non-periodic bands), shrink the coefficients
        just enough (bisection on the factor, recorded in ``params.shrink``) instead of raising.
        The shrink stops at ``min |det Λ| = SHRINK_DET`` on that grid (a zero of det Λ just off
        the output grid's frequencies would make the variance depend on the output size). Also
        shrunk: a fit whose density is concentrated in far fewer frequencies than the periodic
        planes' periodogram (``SPREAD_FRACTION``: a spectral line where a band-limited crop has
        no power would hold most of the variance).
        The variance ratio is always reported in ``params.info["variance_ratio"]``.
    max_variance_ratio : float
        See ``stabilize``; default ``inf`` (no guard): with ``calibrate`` the variance is exact
        whatever the fit, and a shrink would only change the spectrum's shape.
    periodize : bool
        Fit the periodic component of each plane (Moisan's periodic + smooth decomposition,
        :func:`~torchbtf.models.spectral.periodic_component`) instead of the crop as it is:
        the torus correlations of a non-periodic crop see its border jumps as texture (power
        up to the Nyquist frequency that a band-limited image does not have; measured in
        docs/real_textures.md). Pass ``False`` for toroidal samples.
    calibrate : bool
        Set the driving-noise variances so that the implied variance of every plane (from the
        filter, on the fit lattice up to 256², DC excluded) equals the sample variance of the
        image exactly (:func:`calibrate_variance`); the residual is ``info["calibration_error"]``.
        Where no positive variances achieve it (the filter's colour coupling alone gives a plane
        more than its variance), ``stabilize=True`` shrinks the coefficients until they do
        (``params.shrink``, ``info["shrunk_to_calibrate"]``); otherwise an
        :class:`~torchbtf.UnstableModelError` names the image, the plane and the cause.
    noise_floor : float
        A white-noise variance, relative to each plane's variance, added to the normal
        equations (a ridge). Default 0: with the data-driven support, 1e-4 and 1e-3 gave median
        spectrum distances of 3.87 and 5.44 dB on the blurred crops of
        ``benchmarks/real_textures.py`` against 3.65 dB without (2.78 / 2.30 against 1.85 on JPEG).
        On top of the colour matrix band factor 0.01 and 0.03 helped some sets and hurt others
        (exemplar and held-out medians, docs/real_textures.md).
    support_bytes : int or None
        Byte budget of the data-driven default support (float32 coefficients plus its JSON);
        ``None``: the fixed default support.
    band_limit : bool
        Fit the radial band-limit factor ``params.radial`` (images of at least 16²), which models
        the optical or resampling MTF of band-limited images (and JPEG's chroma subsampling),
        whose steep fall a short support cannot follow, and the planes' coherence per ring.
        ``False``: the SAR alone. See ``band_form``.
    band_form : {"matrix", "gains"}
        ``"matrix"`` (default; colour images with a colour-coupled support): a real ``C × C``
        matrix at each of the 17 frequencies :data:`RADIAL_NODES` (the 16 rings of the spectrum
        metric and the corners), ``params.radial (B, K, C, C)``, whose ring cross-spectra match
        the periodic planes' real cross-periodogram
        (:func:`~torchbtf.models.spectral.fit_colour_band`, as the CAR's and GMRF's), then one
        amplitude per plane folded into its rows: the exact per-plane variance, always feasible
        (no shrink to calibrate). A share of the crop's smooth part goes into the lowest ring
        (``band_smooth_share``: ``info["band_smooth_share"]``). Median spectrum
        distance on ``benchmarks/real_textures.py`` and the held-out crop: docs/real_textures.md.
        153 floats per image (612 B). ``"gains"`` (and one plane or a diagonal support whatever
        the form): per colour component (the KL basis of the periodic planes,
        ``params.radial_basis``; the planes themselves for one plane or a diagonal support) a
        radial power gain at the 17 frequencies (:func:`fit_radial_gain`) alternated with the
        variance calibration of ``σ`` ``BAND_ROUNDS`` times on a grid of at most ``BAND_GRID``²;
        17 floats per plane plus the basis.
    band_smooth_share : float, optional
        Share of the crop's smooth-part variance (Moisan: what its periodic component lacks) that
        the band fit puts into the lowest ring; the calibration spreads the rest over every ring.
        Default ``BAND_SMOOTH_SHARE`` (``None``: per image, and per colour component for the
        gains, the share of least ring-dB cost,
        :func:`~torchbtf.models.spectral.optimal_smooth_share`; ``info["band_smooth_share"]``).
    band_moisan : bool or int
        For the per-component gains of a crop within the band grid: fit them so that the model's
        tiles of the crop's size (or its crops: :data:`~torchbtf.models.spectral.MOISAN_VIEW`), not
        its density, have the crop's Moisan ring powers
        (:func:`~torchbtf.models.spectral.moisan_crop_density`, ``MOISAN_ROUNDS`` rounds, or this
        many for an int; a blurred crop's Moisan spectrum is 2-4 dB above the material's at the
        highest rings). Default True; the coherent multiscale model's coarser levels take 1 round.
    tol : float
        Validity tolerance on ``min_t |det Λ_t|``.
    max_iter : int
        Newton steps for ``"ml"`` (it typically converges in 5–25; a fit that stops short
        warns with :class:`~torchbtf.models.ConvergenceWarning`).
    correlation : {"auto", "direct", "fft"}
        How the correlations of the normal equations are computed.

    Shape:
        ``forward(x)``: ``x (B, C, H, W)`` → :class:`SARParams` batched over B, in x's dtype.

    Examples
    --------
    >>> est = SAREstimator(Support.nearest(3, planes=3))
    >>> p = est(torch.rand(2, 3, 32, 32))
    >>> p.coef.shape, p.sigma2.shape
    (torch.Size([2, 30]), torch.Size([2, 3]))
    """

    def __init__(self, support: Support | None = None, method: str = "ls", spectral: str = "3d",
                 stabilize: bool = False, tol: float = DEFAULT_TOL, max_iter: int = 100,
                 correlation: str = "auto", max_variance_ratio: float = math.inf,
                 periodize: bool = True, calibrate: bool = True, noise_floor: float = 0.0,
                 support_bytes: int | None = DEFAULT_SUPPORT_BYTES, band_limit: bool = True,
                 band_form: str = "matrix", band_smooth_share: float | None = None, band_moisan: bool | int = True):
        super().__init__()
        if method not in ("ls", "ml"):
            raise ValueError(f"method must be 'ls' or 'ml', got {method!r}")
        if spectral not in ("3d", "pca2d"):
            raise ValueError(f"spectral must be '3d' or 'pca2d', got {spectral!r}")
        if support is not None and not isinstance(support, Support):
            raise TypeError(f"support must be a Support, got {type(support).__name__}")
        _check_positive("tol", tol, zero=True)
        _check_positive("max_variance_ratio", max_variance_ratio, inf=True)  # inf: no guard
        if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
            raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
        self.support, self.method, self.spectral = support, method, spectral
        self.stabilize, self.tol, self.max_iter, self.correlation = stabilize, float(tol), max_iter, correlation
        self.max_variance_ratio = float(max_variance_ratio)
        self.periodize, self.calibrate = bool(periodize), bool(calibrate)
        self.noise_floor = float(noise_floor)
        self.support_bytes = support_bytes
        self.band_limit = bool(band_limit)
        if band_form not in BAND_FORMS:
            raise ValueError(f"band_form must be one of {BAND_FORMS}, got {band_form!r}")
        self.band_form = band_form
        if band_smooth_share is not None and not 0 <= float(band_smooth_share) <= 1:
            raise ValueError(f"band_smooth_share must be in [0, 1] or None, got {band_smooth_share!r}")
        self.band_smooth_share = BAND_SMOOTH_SHARE if band_smooth_share is None else float(band_smooth_share)
        if isinstance(band_moisan, bool):
            band_moisan = MOISAN_ROUNDS if band_moisan else 0
        if not isinstance(band_moisan, int) or band_moisan < 0:
            raise ValueError(f"band_moisan must be a bool or a non-negative int (rounds), got {band_moisan!r}")
        self.band_moisan = band_moisan

    def _support_for(self, C: int, x: torch.Tensor | None = None, spectrum: torch.Tensor | None = None) -> Support:
        if self.support is None and x is not None and self.support_bytes:
            sup = select_support(x, kind="half", planes=C, cross=self.spectral == "3d",
                                 max_offsets=DEFAULT_MAX_OFFSETS, max_bytes=self.support_bytes,
                                 periodize=False, spectrum=spectrum)  # x: the periodic planes forward() fits
        else:
            sup = self.support or Support.nearest(DEFAULT_SUPPORT_SIZE, planes=C, kind="half")
        if sup.planes != C:
            raise ValueError(f"support is for {sup.planes} planes but the images have {C} channels")
        return sup.diagonal() if self.spectral == "pca2d" else sup

    def forward(self, x: torch.Tensor) -> SARParams:
        x = check_images(x)
        if self.support is None:
            self._support_for(x.shape[1])  # (only checks the plane count)
        y = x.to(torch.float64)
        mu = y.mean(dim=(-2, -1))
        if self.spectral == "pca2d":
            mean, basis = kl_basis(y)
            z = kl_forward(y, mean, basis)
        else:
            mean, basis = mu, None
            z = y - mean[..., None, None]
        target = z.pow(2).mean(dim=(-2, -1))  # per-plane sample variance: what calibration matches
        z_raw = z
        if self.periodize:  # the torus model must not see the crop's border jumps as texture
            z = periodic_component(z)
        zf = torch.fft.rfft2(z)  # the periodic planes' spectrum: the support's, the spread's and the band's
        support = self._support_for(x.shape[1], z if min(x.shape[-2:]) >= 16 and target.amin() > 0 else None, zf)
        x = check_images(x, min_size=2 * support.radius + 2)
        # Decorrelated (pca2d) planes have level 0: compare them with the colour level instead.
        level = mu if basis is None else mu.norm(dim=1, keepdim=True).expand_as(mu)
        floor = self.noise_floor * target if self.noise_floor > 0 else None
        fit = sar_fit(z, support, self.method, self.max_iter, self.correlation, mean=level, dtype=x.dtype,
                      noise_floor=floor)
        coef, sigma2 = fit["coef"], fit["sigma2"]
        shrink = torch.ones(coef.shape[0], dtype=torch.float64, device=coef.device)

        eqs, slices = fit["eqs"], _plane_slices(support)
        grid = (min(z.shape[-2], 128), min(z.shape[-1], 128))
        sample_var = torch.stack([c0 for _, _, c0 in eqs], 1)  # (B, C)
        region = sar_region(support, check_grid(z.shape[-2:], support.radius), self.tol)
        # ML never leaves the region (sar_fit checks every step on this grid); LS is checked here.
        inside = region.contains(coef) if "info" not in fit else torch.ones_like(shrink, dtype=torch.bool)
        component = inside
        if not inside.all():
            # Synthesis needs only a non-singular Λ (MODEL.md): an LS fit beyond the component of
            # 0 (a zero pair crossed on the way, winding numbers ≠ 0) whose det stays clear of 0 on
            # the oversampled grid and positive where it is real is kept as it is (a periodic
            # texture's spectral lines need det Λ near 0 there; shrinking it into the component
            # smears them, measured in tests/test_real_textures.py). Fits with det ≤ 0 at a real
            # frequency (coefficient sums past 1) are not.
            d = region.det(coef)
            clear = (d.abs().flatten(1).amin(1) >= 10 * self.tol) & region.real_points_positive(d) \
                if d.is_complex() else d.flatten(1).amin(1) >= 10 * self.tol
            inside = inside | clear
        if not inside.all() and not self.stabilize:
            b = int((~inside).nonzero()[0])
            raise UnstableModelError(
                f"fitted SAR model of image {b} is unstable: outside the stationary region (a zero of det Λ "
                f"between 0 and the fit on the {region.grid[0]}x{region.grid[1]} check grid; "
                f"min_t |det Λ_t| = {float(region.margin(coef[b:b + 1])):.3g}, tolerance {self.tol:g}); "
                "pass stabilize=True to shrink the coefficients")
        guard = math.isfinite(self.max_variance_ratio)
        ratio = _variance_ratio(coef, sigma2, support, grid, sample_var) if guard or not self.calibrate else None
        band = self.band_limit and min(z.shape[-2:]) >= 16
        # Colour planes coupled by the filter: a C × C matrix per ring (the planes' coherence too).
        colour = band and z.shape[1] > 1 and not _is_diagonal(support) and self.band_form == "matrix"
        bgrid = band_grid(*z.shape[-2:])  # the band fits' grid (ring powers: the crop's own up to 128²)
        inv_band = None  # Λ^{-1} on bgrid, where already computed for these coefficients
        if self.stabilize:
            bad = ~inside
            if guard:
                bad = bad | (ratio > self.max_variance_ratio).any(1)
            # The density's concentration against the data's (SPREAD_FRACTION; bisected to 2^-12).
            sgrid, min_spread = spread_floor(z, zf) if SPREAD_FRACTION > 0 else (None, None)

            def spread_ok(cb, s2, lo, power=None):
                return (_spread(_inverse_power(cb, support, sgrid) if power is None else power, s2, sgrid) >= lo).all(1)

            concentrated = torch.zeros_like(bad)
            if SPREAD_FRACTION > 0:
                if colour and sgrid == bgrid:  # Λ^{-1} on the band grid: the colour band fit's too
                    inv_band = _rotated_inverse(coef, support, bgrid)[0]
                concentrated = ~spread_ok(coef, sigma2, min_spread, None if inv_band is None else _abs2(inv_band))

            def accept_for(idx):
                sub = [(G[idx], h[idx], c0[idx]) for G, h, c0 in eqs]

                def accept(c):
                    cb = coef[idx] * c[:, None]
                    s2 = _residual_variance(cb, sub, slices)
                    ok = spread_ok(cb, s2, min_spread[idx]) if SPREAD_FRACTION > 0 else torch.ones_like(c, dtype=bool)
                    if guard:
                        ok = ok & (_variance_ratio(cb, s2, support, grid, sample_var[idx]) <= self.max_variance_ratio
                                   ).all(1)
                    return ok

                return accept

            # Fits in the component of 0 that fail only the spread: the whole segment 0 → coef is in
            # the region, so only the spread is bisected (no path walk).
            only = concentrated & ~bad & component
            bad = bad | concentrated
            if only.any():
                idx = only.nonzero().flatten()
                ok = accept_for(idx)
                shrink[idx] = _shrink_each(lambda c, ok=ok: ok(c).to(torch.float64), len(idx), 0.5, 12, coef.device)
            rest = bad & ~only
            if rest.any():
                idx = rest.nonzero().flatten()
                shrink[idx] = region.shrink(coef[idx], tol=max(10 * self.tol, SHRINK_DET), accept=accept_for(idx),
                                            accept_steps=None if guard else 12)
            if bad.any():
                coef = coef * shrink[:, None]
                inv_band = None  # (of the coefficients before the shrink)
                # σ̂ must be the residual variance of the shrunk coefficients.
                sigma2 = _residual_variance(coef, eqs, slices)
                if ratio is not None:
                    ratio = _variance_ratio(coef, sigma2, support, grid, sample_var)
                if "loglik" in fit:  # the stored likelihood is that of the returned (shrunk) model
                    H, W = z.shape[-2:]
                    fit["loglik"] = _loglik_terms(coef, support, (H, W), eqs, slices)[0] * H * W
                    fit["info"] = {**fit["info"], "shrunk_after_ml": True}
        info = dict(fit.get("info") or {})
        info["stationary_component"] = [bool(v) for v in component]
        radial = rbasis = power = None
        B, C = z.shape[:2]
        # The band factor's density and the calibration: on the crop's own lattice (up to
        # CALIBRATION_MAX), where the sample variance is measured. A density sampled on a coarser
        # lattice misses its peaks between that lattice's frequencies (a blurred 192² crop's
        # draws had 0.86x its std when calibrated on 128²).
        grid = (min(z.shape[-2], CALIBRATION_MAX), min(z.shape[-1], CALIBRATION_MAX))
        # The band factor and the calibration see the coefficients as stored: a near-unit-root
        # density moves with their rounding (hubble blur 192², float32: 0.97x the std otherwise).
        if x.dtype != torch.float64:
            coef = coef.to(x.dtype).to(coef.dtype)
            inv_band = None  # (of the unrounded coefficients)
        if band and C > 1 and not _is_diagonal(support) and not colour:
            rbasis = kl_basis(z)[1]  # colour components (luminance, chroma): their own band limits

        def comps(v):
            return v if rbasis is None else torch.einsum("bki,bkhw->bihw", rbasis, v)

        ring_target: list = []  # of the training planes: the same for every call

        def fit_band(coef, sigma2):
            if not ring_target:
                cz, cr = comps(z), comps(z_raw)
                extra = (cr.pow(2).mean((-2, -1)) - cz.pow(2).mean((-2, -1))).reshape(-1)  # the crop's smooth part
                t0, wt = _ring_target(cz.reshape(B * C, 1, *z.shape[-2:]))
                share = self.band_smooth_share
                if share is None:
                    share = optimal_smooth_share(t0, wt, extra, z.shape[-2] * z.shape[-1])
                    info["band_smooth_share"] = share.reshape(B, C).tolist()
                n = z.shape[-2] * z.shape[-1]
                ring_target.append((_lift_lowest_ring(t0, wt, share * extra.clamp_min(0), n), wt))
            tg = ring_target[0]
            # Uᵀ Λ^{-1} (the components' filters) and its |.|² on the coarse grid: the same in every round.
            if _is_diagonal(support):
                lam = sar_transfer(coef, support, bgrid)
                rot = None
                a2 = _abs2(torch.diag_embed(1 / torch.diagonal(lam, dim1=1, dim2=2)).permute(0, 3, 4, 1, 2))
            else:
                rot = _rotated_inverse(coef, support, bgrid, basis=rbasis)[0]
                a2 = _abs2(rot)

            def band_model(sigma2):
                return (a2 * sigma2.to(torch.float64)[:, None, :, None, None]).sum(2).reshape(B * C, bgrid[0], -1)

            g = fit_radial_gain(band_model(sigma2), bgrid, target=tg).reshape(B, C, -1)
            # The per-plane calibration that follows moves the band powers (the model's colour
            # cross-covariances): alternate the two a few times on the coarse grid.
            for _ in range(BAND_ROUNDS if self.calibrate else 0):
                pb = _inverse_power(coef, support, bgrid, radial=g, radial_basis=rbasis, rotated=rot)
                s2, e = calibrate_variance(coef, sigma2, support, bgrid, target, iters=0, radial=g, power=pb,
                                           radial_basis=rbasis)
                if float(e.abs().max()) > 1e-6:
                    break
                sigma2 = s2
                g = fit_radial_gain(band_model(sigma2), bgrid, target=tg, start=g.reshape(B * C, -1)
                                    ).reshape(B, C, -1)
            if self.band_moisan and (bgrid == tuple(z.shape[-2:]) or _spectral.MOISAN_VIEW == "torus"):
                g = moisan_rounds(coef, sigma2, g, band_model, tg, rot is None)
            return g, _inverse_power(coef, support, grid, radial=g, radial_basis=rbasis,
                                     rotated=rot if grid == bgrid else None)

        def moisan_rounds(coef, sigma2, g, band_model, tg, diag):
            # The crop's ring powers are those of its Moisan periodic component: the model's
            # crops should have them, not the model's density (spectral.moisan_crop_density).
            # Each round moves the target by the gap between the two and refits the gains.
            # The tile's own frequencies (the torus view), or the doubled grid (the crop view's covariance).
            gsize = bgrid if _spectral.MOISAN_VIEW == "torus" else (2 * bgrid[0], 2 * bgrid[1])
            if diag:
                lam = sar_transfer(coef, support, gsize)
                a2f = _abs2(torch.diag_embed(1 / torch.diagonal(lam, dim1=1, dim2=2)).permute(0, 3, 4, 1, 2))
            else:
                a2f = _abs2(_rotated_inverse(coef, support, gsize, basis=rbasis)[0])
            base = (a2f * sigma2.to(torch.float64)[:, None, :, None, None]).sum(2).reshape(B * C, gsize[0], -1)
            ff = _radial_freq(gsize, coef.device)
            ti, tw = _ring_index(_radial_freq(bgrid, coef.device), bgrid[1])
            t0, wt = tg
            for r in range(self.band_moisan):
                # (a crop larger than the band grid: a band-grid tile's gap scaled to its size)
                Sf, Kc = _moisan_view((base * radial_gain(g.reshape(B * C, -1), ff))[:, None, None], bgrid,
                                      size=z.shape[-2:])
                (Kk, rw), Sk = _ring_means(Kc[:, 0, 0].real, ti, tw), _ring_means(Sf[:, 0, 0], ti, tw)[0]
                if r == 0 and bool((_moisan_gap_db(Kk, Sk, rw > 0) < _spectral.MOISAN_MIN_GAP_DB).all()):
                    break  # nothing to correct (spectral.MOISAN_MIN_GAP_DB)
                add = Sk + t0 - Kk
                t = torch.where(add > 0.1 * t0, add, t0 * Sk / Kk.clamp_min(1e-300))
                g = fit_radial_gain(band_model(sigma2), bgrid, target=(t, wt), start=g.reshape(B * C, -1)
                                    ).reshape(B, C, -1)
            return g

        if colour:
            # Ring cross-spectra of M Λ^{-1} Σ^{1/2} matched to the periodic planes' (spectral.fit_colour_band).
            inv = _rotated_inverse(coef, support, bgrid)[0] if inv_band is None else inv_band
            sq = sigma2.to(torch.float64).sqrt()[:, None, :, None, None]
            fine = None  # the crop view's filter on the doubled grid (the torus view's is the band grid's)
            if COLOUR_MOISAN and _spectral.MOISAN_VIEW == "crop" and bgrid == tuple(z.shape[-2:]):
                fine = (_rotated_inverse(coef, support, (2 * bgrid[0], 2 * bgrid[1]))[0] * sq).permute(0, 3, 4, 1, 2)
            shares: list = []
            radial = fit_colour_band(z_raw, (inv * sq).permute(0, 3, 4, 1, 2), periodic=z, fine=fine, moisan=COLOUR_MOISAN, spectrum=zf,
                                     smooth_share=self.band_smooth_share, shares=shares)
            power = _inverse_power(coef, support, grid, radial=radial, rotated=inv if grid == bgrid else None)
            info["band_smooth_share"] = shares[0].tolist()
        elif band:
            radial, power = fit_band(coef, sigma2)
        if self.calibrate and colour:
            # One amplitude per plane folded into the factor's rows (D M): exact, always feasible, and
            # it keeps the fitted coherence (a σ per plane would move it through the colour coupling).
            K = _implied_gain(coef, support, grid, radial=radial, power=power)
            v = torch.einsum("bij,bj->bi", K, sigma2.to(torch.float64))
            d = torch.where(target > 0, (target / v.clamp_min(1e-300)).sqrt(), torch.ones_like(v))
            radial = radial * d[:, None, :, None]
            K = K * (d * d)[:, :, None]  # row i of M scaled by d_i: |(M Λ^{-1})_ij|² by d_i²
            err = torch.einsum("bij,bj->bi", K, sigma2.to(torch.float64)) / target.clamp_min(1e-300) - 1
            info["calibration_error"] = [float(e) for e in err.abs().amax(1)]
            ratio = 1 + err
        elif self.calibrate:
            # (no positive-σ fallback iterations where a shrink follows anyway)
            sigma2, err = calibrate_variance(coef, sigma2, support, grid, target, iters=0 if self.stabilize else 200,
                                             radial=radial, power=power, radial_basis=rbasis)
            failed = err.abs().amax(1) > 1e-6
            fb = failed.nonzero().flatten()
            if fb.numel() and not self.stabilize:
                b = int(fb[0])
                i = int(err[b].abs().argmax())
                raise UnstableModelError(
                    f"image {b} plane {i}: the variance cannot be calibrated: the fitted filter's "
                    f"coupling of the planes alone gives it {float(1 + err[b, i]):.3g}× its sample "
                    "variance (a near-singular colour coupling, typical of band-limited input); "
                    "pass stabilize=True to shrink the coefficients until it can")
            if fb.numel():
                # Each failed image's own bisection, all of them in one batch per step.
                coarse = (min(grid[0], 64), min(grid[1], 64))
                cf, tf = coef[fb], target[fb]
                rf = None if radial is None else radial[fb]
                uf = None if rbasis is None else rbasis[fb]

                def feasible(c, g=coarse, r=slice(None)):  # a positive exact σ exists
                    K = _implied_gain(cf[r] * c[:, None], support, g, poly=False,
                                      radial=None if rf is None else rf[r], radial_basis=None if uf is None else uf[r])
                    sol = torch.linalg.solve(K, tf[r].unsqueeze(-1)).squeeze(-1)
                    return (sol / tf[r]).amin(1)

                c = _shrink_each(feasible, fb.numel(), 1e-3, 8, coef.device)  # on a cheap 64² grid first
                redo = (feasible(c, grid) < 1e-3).nonzero().flatten()  # not enough on the fit grid: bisect there
                if redo.numel():
                    c[redo] = _shrink_each(lambda t: feasible(t, grid, redo), redo.numel(), 1e-3, 8, coef.device)
                shrink[fb] = shrink[fb] * c
                coef[fb] = (coef[fb] * c[:, None].to(coef.dtype)).to(x.dtype).to(coef.dtype)  # (as stored)
            if failed.any():
                sigma2 = _residual_variance(coef, eqs, slices).clamp_min(1e-300)
                s_ls, r_old = sigma2, radial
                if band:  # the shrunk filter's band limit
                    radial, power = fit_band(coef, sigma2)
                sigma2, err = calibrate_variance(coef, s_ls, support, grid, target, radial=radial, power=power,
                                                 radial_basis=rbasis)
                worse = err.abs().amax(1) > 1e-6
                if band and bool(worse.any()):  # the shrink was for the first fit's gain: keep that one
                    radial = torch.where(worse[:, None, None], r_old, radial)
                    sigma2, err = calibrate_variance(coef, s_ls, support, grid, target, radial=radial,
                                                     radial_basis=rbasis)
                info["shrunk_to_calibrate"] = failed.tolist()
            info["calibration_error"] = [float(e) for e in err.abs().amax(1)]
            ratio = 1 + err
        elif radial is not None:
            K = _implied_gain(coef, support, grid, radial=radial, power=power, radial_basis=rbasis)
            ratio = torch.einsum("bij,bj->bi", K, sigma2.to(torch.float64)) / sample_var.clamp_min(1e-300)
        info["variance_ratio"] = [float(r) for r in ratio.amax(1)]
        dt = x.dtype
        return SARParams(coef=coef.to(dt), sigma2=sigma2.to(dt), mean=mean.to(dt), support=support,
                         basis=None if basis is None else basis.to(dt),
                         shrink=shrink.to(dt), loglik=None if "loglik" not in fit else fit["loglik"].to(dt),
                         radial=None if radial is None else radial.to(dt),
                         radial_basis=None if rbasis is None else rbasis.to(dt), spectral=self.spectral, method=self.method, info=info)

    def extra_repr(self) -> str:
        return f"method={self.method!r}, spectral={self.spectral!r}, support={self.support!r}"


def _effective_frequencies(P: torch.Tensor, W: int) -> torch.Tensor:
    """``(Σ P)² / Σ P²`` of half-grid powers ``P (B, C, H, W // 2 + 1)`` of a ``W``-wide lattice, ``(B, C)``.

    DC excluded, conjugate twins counted once with their weight.
    """
    P = P * _half_weights(W, P.device)
    P[..., 0, 0] = 0
    return P.sum((-2, -1)) ** 2 / (P * P).sum((-2, -1)).clamp_min(1e-300)


def _data_spread(z: torch.Tensor, spectrum: torch.Tensor | None = None) -> torch.Tensor:
    """Effective number of half-plane frequencies of each plane's periodogram, ``(B, C)``
    (:func:`_effective_frequencies`); ``z (B, C, H, W)``: zero-mean (periodic) planes;
    ``spectrum``: their ``rfft2``, where already computed."""
    return _effective_frequencies(_abs2(torch.fft.rfft2(z.to(torch.float64)) if spectrum is None else spectrum),
                                  z.shape[-1])


def spread_floor(z: torch.Tensor, spectrum: torch.Tensor | None = None) -> tuple[tuple[int, int], torch.Tensor]:
    """The stabilize spread guard's grid and floor for the planes ``z`` (zero-mean, periodic).

    A density's spread on the returned grid (``SPREAD_GRID``, capped by ``z``'s size) must be at
    least the floor ``(B, C)``: ``SPREAD_FRACTION`` of the planes' periodogram spread, scaled by the
    two lattices' areas. Shared by the SAR and the CAR estimators. ``spectrum``: ``rfft2(z)``,
    where already computed.
    """
    H, W = z.shape[-2:]
    sgrid = (min(H, SPREAD_GRID), min(W, SPREAD_GRID))
    return sgrid, SPREAD_FRACTION * _data_spread(z, spectrum) * (sgrid[0] * sgrid[1]) / (H * W)


def _spread(power: torch.Tensor, sigma2: torch.Tensor, size) -> torch.Tensor:
    """Effective number of half-plane frequencies (:func:`_effective_frequencies`) of each plane's
    density ``P_i = Σ_j power_ij σ_j``, ``(B, C)``; ``power``: :func:`_inverse_power` on the rfft
    half grid of ``size``."""
    return _effective_frequencies(torch.einsum("bijhw,bj->bihw", power, sigma2.to(torch.float64)), size[1])


def _shrink_each(measure, n: int, tol: float, steps: int, device=None) -> torch.Tensor:
    """:func:`~torchbtf.models.base.shrink_to_valid` for ``n`` independent entries at once.

    ``measure(c)`` maps factors ``c (n,)`` to the entries' validity measures ``(n,)``; each
    entry's result is that of its own bisection (``1`` where ``measure(1) >= tol``).
    """
    one = torch.ones(n, dtype=torch.float64, device=device)
    whole = measure(one) >= tol
    lo, hi = torch.zeros_like(one), one.clone()
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ok = measure(mid) >= tol
        lo, hi = torch.where(ok, mid, lo), torch.where(ok, hi, mid)
    return torch.where(whole, one, lo)


def _variance_ratio(coef: torch.Tensor, sigma2: torch.Tensor, support: Support, size, sample_var: torch.Tensor
                    ) -> torch.Tensor:
    """Model-implied variance (DC excluded, on a ``size`` lattice) over the sample variance, ``(B, C)``.

    A consistent fit gives about 1; a degenerate near-unit-root fit (LS on a smooth,
    non-periodic band) gives hundreds: its synthesis would not look like the training image.
    """
    H, W = size
    lam = sar_transfer(coef, support, (H, W))
    if _is_diagonal(support):
        gain = 1 / torch.diagonal(lam, dim1=1, dim2=2).abs().pow(2).movedim(-1, 1)  # (B, C, h, w)
        S = gain * sigma2.to(torch.float64)[:, :, None, None]
    else:
        inv, _ = _inverse(lam)
        S = (inv.abs().pow(2) * sigma2.to(torch.float64)[:, None, :, None, None]).sum(2)  # (B, C, h, w)
    w = _half_weights(W, coef.device)
    S[..., 0, 0] = 0  # DC: the mean is a separate parameter (zero_mean synthesis)
    implied = (S * w).sum((-2, -1)) / (H * W)
    return implied / sample_var.clamp_min(1e-300)


def _implied_gain(coef: torch.Tensor, support: Support, size, poly: bool = True,
                  radial: torch.Tensor | None = None, power: torch.Tensor | None = None,
                  radial_basis: torch.Tensor | None = None) -> torch.Tensor:
    """``K[b, i, j] = (1/N) Σ_{t ≠ 0} g_t |(Λ_t^{-1})_{ij}|²`` on the ``size`` lattice, ``(B, C, C)``.

    The implied variance of plane ``i`` of a zero-mean synthesis at ``size`` is ``Σ_j K_ij σ_j``
    (the DC term is dropped: the mean is a separate parameter). With the radial factor
    (``radial``, ``radial_basis``: :class:`SARParams`) the entries are those of ``M_t Λ_t^{-1}``;
    ``power``: :func:`_inverse_power` of the same arguments, already computed.
    """
    H, W = size
    g = _inverse_power(coef, support, size, poly, radial, radial_basis) if power is None else power
    w = _half_weights(W, coef.device)
    # (the DC term subtracted, not zeroed: ``power`` is the caller's)
    return ((g @ w).sum(-1) - g[..., 0, 0] * w[0]) / (H * W)


def _inverse_power(coef: torch.Tensor, support: Support, size, poly: bool = True,
                   radial: torch.Tensor | None = None, radial_basis: torch.Tensor | None = None,
                   rotated: torch.Tensor | None = None) -> torch.Tensor:
    """``|(M_t Λ_t^{-1})_{ij}|²`` on the rfft half grid of ``size``: float64 ``(B, C, C, H, W // 2 + 1)``.

    ``M``: the radial factor of ``radial``/``radial_basis`` (:class:`SARParams`); identity if None.
    ``rotated``: ``Uᵀ Λ^{-1}`` of :func:`_rotated_inverse` on this grid, already computed (a
    non-diagonal support with ``radial``; ``Λ^{-1}`` for matrices ``radial``).
    """
    H, W = size
    if radial is not None and radial.dim() == 4:  # the colour matrix form: |(M Λ^{-1})_ij|², blocks of rows

        def finish_matrix(inv, det=None, rows=slice(None)):
            if H * W <= CALIBRATION_MAX ** 2:
                r0, r1, _ = rows.indices(H)
                f, A = _grid_interp(H, W, r0, r1, coef.device)
                return _radial_abs2(inv, _colour_matrix(radial, f, A))
            return _radial_abs2(inv, _colour_matrix(radial, _radial_freq((H, W), coef.device, rows)))

        if rotated is not None:
            return finish_matrix(rotated)
        return _rotated_inverse(coef, support, (H, W), reduce=finish_matrix)
    if radial is not None:
        if _is_diagonal(support):
            lam = sar_transfer(coef, support, (H, W))
            inv = torch.diag_embed(1 / torch.diagonal(lam, dim1=1, dim2=2)).permute(0, 3, 4, 1, 2)
            inv = _apply_radial(inv, _radial_matrix(radial, radial_basis, _radial_freq((H, W), coef.device)))
        else:  # M Λ^{-1} = U diag(sqrt g) (Uᵀ Λ^{-1}), Uᵀ folded into the adjugate's windows
            amp = _radial_power(radial, _radial_freq((H, W), coef.device))[:, :, None]  # (B, C, 1, h, w)

            def finish(inv, det=None, rows=slice(None)):
                inv = inv * amp[..., rows, :]
                return _abs2(inv if radial_basis is None else _rotate(radial_basis.to(torch.float64), inv))

            if rotated is not None:
                return finish(rotated)
            return _rotated_inverse(coef, support, (H, W), basis=radial_basis, reduce=finish)
        return inv.real ** 2 + inv.imag ** 2
    C = support.planes
    if poly and not _is_diagonal(support) and C <= 3:
        # Cofactors and det as exact trigonometric polynomials, evaluated by matmuls (sar_filter).
        adj, det_poly = _adjugate_polys(coef, support)
        B, Rd = coef.shape[0], det_poly.shape[-1] // 2
        e1 = _phases(H, Rd, torch.complex128, coef.device)
        e2 = _phases(W, Rd, torch.complex128, coef.device, real_half=True)
        det = _evaluate(det_poly, e1, e2)  # (B, H, Wr)
        vals = _evaluate(torch.stack([a for row in adj for a in row], 1).reshape(B * C * C, *det_poly.shape[-2:]),
                         e1, e2).reshape(B, C, C, H, -1)
        g = (vals.real ** 2 + vals.imag ** 2) / (det.real ** 2 + det.imag ** 2)[:, None, None]
    else:
        lam = sar_transfer(coef, support, (H, W))
        if _is_diagonal(support):
            d = 1 / torch.diagonal(lam, dim1=1, dim2=2).abs().pow(2)  # (B, h, w, C)
            g = torch.diag_embed(d).permute(0, 3, 4, 1, 2)  # (B, C, C, h, w)
        else:
            inv, _ = _inverse(lam)
            g = inv.abs().pow(2)
    return g


def calibrate_variance(coef: torch.Tensor, sigma2: torch.Tensor, support: Support, size,
                       target: torch.Tensor, iters: int = 200, radial: torch.Tensor | None = None,
                       power: torch.Tensor | None = None, radial_basis: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Driving-noise variances ``σ`` whose implied per-plane variance equals ``target`` exactly.

    The implied variance is linear in ``σ``: ``v = K σ`` (:func:`_implied_gain`, on the
    ``size`` lattice, DC excluded). ``σ = K^{-1} target`` when that is positive (always for a
    diagonal support, and for the usual triangular colour coupling); otherwise the positive
    ``σ`` closest to it, by multiplicative fixed-point updates from the LS ``σ`` (kept at
    ``≥ 1e-3`` of it; then the match is not exact and the error says by how much).
    ``radial``, ``radial_basis``: the params' radial factor (:class:`SARParams`), part of the filter;
    ``power``: :func:`_inverse_power` of ``coef`` on ``size`` when already computed.
    Returns ``(σ (B, C), relative error of the implied variance (B, C))``, float64.

    Shape:
        coef ``(B, T)``, sigma2 ``(B, C)``, target ``(B, C)``.
    """
    K = _implied_gain(coef.to(torch.float64), support, size, radial=radial, power=power, radial_basis=radial_basis)
    t = target.to(torch.float64)
    s = torch.linalg.solve(K, t.unsqueeze(-1)).squeeze(-1)
    bad = ~(s > 0).all(1)
    if bad.any():
        # No positive exact solution (the colour coupling alone gives a plane more than its
        # variance): σ ← σ · t / (K σ), which converges to the exact σ where one exists, kept
        # at ≥ 1e-3 of the LS σ; the remaining mismatch is returned as the error.
        s0 = sigma2.to(torch.float64)[bad].clamp_min(1e-300)
        sb = s0
        for _ in range(iters):
            sb = torch.maximum(sb * t[bad] / torch.einsum("bij,bj->bi", K[bad], sb), 1e-3 * s0)
        s[bad] = sb
    err = torch.einsum("bij,bj->bi", K, s) / t.clamp_min(1e-300) - 1
    return s, err


class SARSynthesizer(nn.Module):
    """Synthesize SAR fields of any size by FFT, caching the spectral filter.

    The filter ``Λ_t^{-1} Σ^{1/2}`` depends only on the parameters and the output size; it is
    kept in an LRU cache keyed by the parameter values, the size, the dtype and the device.

    Parameters
    ----------
    tol : float
        Singularity tolerance on ``min_t |det Λ_t|`` over the output lattice: below it
        synthesis raises :class:`~torchbtf.UnstableModelError`. It is 100× below the
        estimators' validity tolerance: margins are the estimator's job (``stabilize``), the
        synthesizer refuses only filters that are numerically singular at the requested size.
    cache_size : int
        Number of filters kept.
    zero_mean : bool
        Make the spatial mean exactly ``params.mean`` (drop the DC noise term); see
        :func:`sar_synthesize`.
    draw : {"filter", "cholesky"}
        How drawn noise becomes the field. ``"filter"`` (default): through the SAR filter
        itself. ``"cholesky"``: through the per-frequency Cholesky factor of the field's
        cross-spectral density (:class:`DrawFactor`), the same random field with a third fewer
        complex multiply-adds per sample, for a one-time factorisation when the filter is
        built (measured at 512²×3 against one noise + rfft2 + irfft2: warm 0.83× instead of
        0.92×, cold 6.1× instead of 4.3×; :class:`~torchbtf.data.TextureStream` uses it). A seed gives a different
        image under each; explicit ``noise`` always goes through the filter.
    noise_kind : {"phase", "gaussian"}
        The drawn white noise (:func:`sar_synthesize`): ``"phase"`` (default), random-phase
        noise, every draw with the model's power spectrum exactly; ``"gaussian"``, the Gaussian
        SAR field itself.
    match_power : bool
        Random-phase draws of a colour filter: scale each plane of every draw to its expected
        power (:func:`~torchbtf.models.spectral.match_plane_power`), so every draw has each
        plane's variance exactly (default). The scalar depends on the draw, which biases the
        expected spectrum per frequency slightly on small grids (measured on a 3-plane fit:
        +2.5-3 % per bin on average at 48², +0.1 % at 96²); ``False`` keeps the expected
        spectrum exact (what :class:`~torchbtf.data.TextureStream` uses) and leaves each plane's
        power a few % off per draw where it sits in few frequencies.

    Shape:
        ``forward(params, size=(H, W), generator=None)`` → ``(B, C, H, W)`` in params' dtype.

    Examples
    --------
    >>> est, syn = SAREstimator(Support.nearest(3, planes=3)), SARSynthesizer()
    >>> p = est(torch.rand(1, 3, 32, 32))
    >>> syn(p, (128, 96), generator=torch.Generator().manual_seed(0)).shape
    torch.Size([1, 3, 128, 96])
    """

    def __init__(self, tol: float = DEFAULT_TOL / 100, cache_size: int = 8, zero_mean: bool = True,
                 draw: str = "filter", noise_kind: str = DEFAULT_NOISE, match_power: bool = True):
        super().__init__()
        _check_positive("tol", tol, zero=True)
        if draw not in ("filter", "cholesky"):
            raise ValueError(f"draw must be 'filter' or 'cholesky', got {draw!r}")
        self.draw = draw
        self.noise_kind = check_noise_kind(noise_kind)
        self.match_power = bool(match_power)
        self.tol = float(tol)
        self.zero_mean = bool(zero_mean)
        self.cache_size = int(cache_size)
        self._cache = FilterCache()
        # id(params) -> (weakref to params, tensor versions, content key): a repeated query
        # with the same params object skips hashing the parameter values (a stream's per-sample
        # path); in-place edits of the tensors bump their versions and miss this shortcut.
        self._ids: dict = {}

    @staticmethod
    def _key(params: SARParams, size, dtype) -> tuple:
        radial = b"" if params.radial is None else params.radial.detach().cpu().numpy().tobytes() + (
            b"" if params.radial_basis is None else params.radial_basis.detach().cpu().numpy().tobytes())
        return (params.coef.detach().cpu().numpy().tobytes(), params.sigma2.detach().cpu().numpy().tobytes(),
                params.support, tuple(size), dtype, str(params.device), radial)

    def _content_key(self, params: SARParams, size, dtype) -> tuple:
        versions = (params.coef._version, params.sigma2._version,
                    None if params.radial is None else params.radial._version,
                    None if params.radial_basis is None else params.radial_basis._version)
        hit = self._ids.get(id(params))
        if hit is not None and hit[0]() is params and hit[1] == versions and hit[2][3:5] == (tuple(size), dtype):
            return hit[2]
        key = self._key(params, size, dtype)
        if len(self._ids) > 4 * max(self.cache_size, 8):
            self._ids.clear()
        try:
            self._ids[id(params)] = (weakref.ref(params), versions, key)
        except TypeError:  # params that take no weak reference: no shortcut
            pass
        return key

    def filter(self, params: SARParams, size) -> torch.Tensor:
        """The cached (or newly built) spectral filter for ``params`` at ``size``."""
        return self._entry(params, check_size(size))[0]

    def _entry(self, params: SARParams, size) -> tuple:
        """``(filter, its draw factor or None, its planes' power or None)``, cached together
        (the power for random-phase draws of a colour filter, :func:`sar_synthesize`)."""
        dtype = _complex_of(params.coef.dtype)
        key = self._content_key(params, size, dtype)

        def build():
            F, fac = sar_filter(params, size, dtype, self.tol, factor=True) if self.draw == "cholesky" else (
                sar_filter(params, size, dtype, self.tol), None)
            return F, fac, plane_power(F, size[1], rings=True) if F.dim() == 5 else None  # (one pass over F, at build)

        return self._cache.fetch(key, build, self.cache_size)

    def clear_cache(self) -> None:
        self._cache.clear()
        self._ids.clear()

    def forward(self, params: SARParams, size=(256, 256), generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        if not isinstance(params, SARParams):
            raise TypeError(f"expected SARParams, got {type(params).__name__}")
        size = check_size(size)
        F, factor, power = self._entry(params, size)
        power = power if self.match_power else None  # (gated here: the cache is keyed by the params only)
        return sar_synthesize(params, size, generator, filt=F, noise=noise, zero_mean=self.zero_mean, factor=factor,
                              noise_kind=self.noise_kind, power=power)
