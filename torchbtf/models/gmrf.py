"""The Gaussian Markov random field (symmetric, non-causal) factor model, MODEL.md "GMRF".

Per decorrelated plane (the ``pca2d`` variant, MODEL.md "2D variants")::

    Y_r = Σ_{s ∈ half} a_s (Y_{r⊕s} + Y_{r⊖s}) + e_r,    E[e_r e_{r⊕s}] = −σ² a_s,

a conditional (Besag) autoregression: ``E[Y_r | rest]`` is the linear predictor and ``e_r`` is
orthogonal to every other pixel, so the least-squares / pseudo-likelihood estimate
(Kashyap–Chellappa) ``â = (Σ Q Q^T)^{-1} Σ Q Y_r`` with ``Q_r = [Y_{r⊕s} + Y_{r⊖s}]_s`` is
consistent. The spectral density is ``S(ω) = σ² / (1 − 2 Σ_s a_s cos(ω·s))``; the model is
valid iff the denominator is positive at every frequency, and synthesis on a torus is
``Y = IFFT(sqrt(S) · FFT(white noise))``.

Why no 3D (multispectral) variant: a multispectral GMRF needs a Hermitian positive-definite
matrix precision ``P(ω) = Σ^{-1}(I − Σ_s A_s e^{iω·s})`` at every frequency, which ties the
coefficients of different planes together (``A_{s,ij}/σ_i² = A_{−s,ji}/σ_j²``). The per-plane
LS estimate does not satisfy these constraints, so its fitted "3D GMRF" is in general not a
random field at all; a constrained estimator is outside this module. The KL-decorrelated 2D
variant is valid by construction (independent planes, each checked on its own), and is the
only one offered: ``spectral="3d"`` raises.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import torch
from torch import nn

from ..support import Support, in_half, select_support
from . import spectral as _spectral
from .base import (
    FactorParams,
    UnstableModelError,
    check_images,
    check_size,
    check_texture,
)
from .region import StationaryRegion
from .spectral import (
    DEFAULT_NOISE,
    _radial_filter,
    check_noise_kind,
    fit_colour_band,
    half_weights,
    kl_basis,
    kl_forward,
    kl_inverse,
    match_plane_power,
    plane_power,
    white_spectrum,
)

__all__ = [
    "GMRFEstimator",
    "GMRFParams",
    "GMRFSynthesizer",
    "calibrate_sigma2",
    "gmrf_denominator",
    "gmrf_fit",
    "gmrf_synthesize",
]

DEFAULT_TOL = 1e-4
# The colour crops' band fit targets their Moisan spectrum too (_fit_band; measured there).
COLOUR_MOISAN = True
CHECK_GRID = (128, 128)


def _check_support(support: Support) -> None:
    if support.num_terms == 0:
        raise ValueError("a GMRF support needs at least one term")
    cross = [k for k in support.offsets if k[0] != k[1]]
    if cross:
        raise ValueError(f"the GMRF is fitted per decorrelated plane: the support must be diagonal, "
                         f"got cross pairs {cross[:3]} (use support.diagonal())")
    bad = [(i, j, s) for i, j, s in support.terms if not in_half(s)]
    if bad:
        raise ValueError(f"a GMRF support lists the symmetric half (s1 > 0, or s1 == 0 and s2 > 0), "
                         f"each s standing for ±s; offending terms {bad[:4]}")


def _plane_terms(support: Support) -> list[list[int]]:
    """Per plane, the indices of its terms in ``support.terms``."""
    return [[k for k, (i, _, _) in enumerate(support.terms) if i == p] for p in range(support.planes)]


def gmrf_denominator(coef: torch.Tensor, support: Support, size, real_half: bool = True) -> torch.Tensor:
    """``1 − 2 Σ_s a_s cos(ω·s)`` per plane on the frequency grid of ``size``, float64.

    Shape:
        coef ``(B, T)`` → ``(B, C, H, W // 2 + 1)`` (``real_half``) or ``(B, C, H, W)``.
    """
    H, W = check_size(size)
    dev = coef.device
    w1 = 2 * math.pi * torch.arange(H, dtype=torch.float64, device=dev) / H
    w2 = 2 * math.pi * torch.arange(W // 2 + 1 if real_half else W, dtype=torch.float64, device=dev) / W
    terms = support.terms
    s = torch.tensor([t[2] for t in terms], dtype=torch.float64, device=dev)
    cos = torch.cos(s[:, 0, None, None] * w1[:, None] + s[:, 1, None, None] * w2[None, :])  # (T, H, Wr)
    onehot = torch.zeros(len(terms), support.planes, dtype=torch.float64, device=dev)
    onehot[torch.arange(len(terms)), torch.tensor([t[0] for t in terms])] = 1.0
    phi = torch.einsum("bt,tc,thw->bchw", coef.to(torch.float64), onehot, cos)
    return 1.0 - 2.0 * phi


def gmrf_region(support: Support, tol: float = DEFAULT_TOL) -> StationaryRegion:
    """The GMRF's valid region: ``1 − 2 Σ_s a_s cos(ω·s) > 0`` at every frequency.

    The same check as the SAR and CAR regions (:class:`~torchbtf.models.region.StationaryRegion`),
    with the real denominator as the determinant: positive on the component of 0 (where it
    is 1), so the component is the convex set of valid GMRFs. Affine in a shrink factor,
    hence exact along rays. Grid: ``max(128, 64·radius)`` square (φ's curvature grows like
    ``|s|²``, so no output grid finds a minimum below tolerance between its points).
    """
    n = max(CHECK_GRID[0], 64 * support.radius)

    def along(coef: torch.Tensor):
        phi = 1.0 - gmrf_denominator(coef, support, (n, n))
        return lambda c: 1.0 - c.to(phi.dtype).view(-1, 1, 1, 1) * phi

    return StationaryRegion(lambda c: gmrf_denominator(c, support, (n, n)), tol, det_along=along, grid=(n, n))


def _check_texture(G: torch.Tensor, n: int, mean: torch.Tensor, basis: torch.Tensor, dtype: torch.dtype) -> None:
    """Raise ValueError for a constant plane (variance 0 up to rounding): nothing to model.

    The KL-plane variances are ``G[..., 0, 0] / n``; the colour-plane variances follow as
    ``var_i = Σ_k U_ik² var_k``.
    """
    var = torch.einsum("bik,bk->bi", basis.to(torch.float64) ** 2, G[:, :, 0, 0] / n)
    check_texture(var, mean, dtype)


@dataclasses.dataclass(frozen=True)
class GMRFParams(FactorParams):
    """Fitted GMRF parameters, batched over images.

    Attributes
    ----------
    coef : Tensor ``(B, T)``
        Coefficients ``a_s`` of each (decorrelated) plane, ``support.terms`` order; the
        offset ``s`` of a term stands for the pair ``±s``.
    sigma2 : Tensor ``(B, C)``
        Conditional variance ``σ²`` of each plane.
    mean : Tensor ``(B, C)``
        Per-plane colour mean, added back after synthesis.
    support : Support
        Diagonal, symmetric-half support.
    basis : Tensor ``(B, C, C)`` or None
        KL basis (``Y = basis @ Z + mean``).
    shrink : Tensor ``(B,)`` or None
        Factor the coefficients were multiplied by to make the model valid.
    spectral : str
        ``"pca2d"``.
    radial : Tensor ``(B, K, C, C)`` or None
        Colour band-limit factor: the KL planes are ``M(|f|) Z`` with a real ``C × C`` matrix ``M``
        at each of the fixed frequencies :data:`torchbtf.models.sar.RADIAL_NODES` (cycles/pixel),
        interpolated in ``|f|`` (as :class:`torchbtf.models.car.CARParams` ``radial``): the MTF of
        a band-limited image, which a 3-neighbour GMRF cannot follow, and the planes' coherence
        per ring, which independent planes lack. None: no factor (files written before it).

    Examples
    --------
    >>> p = GMRFEstimator(Support.nearest(1, planes=1, cross=False))(torch.rand(1, 1, 16, 16))
    >>> list(p.to_dict()["coef"])
    [(0, 0, (0, 1))]
    """

    model: ClassVar[str] = "gmrf"
    coef: torch.Tensor
    sigma2: torch.Tensor
    mean: torch.Tensor
    support: Support
    basis: torch.Tensor | None = None
    shrink: torch.Tensor | None = None
    spectral: str = "pca2d"
    radial: torch.Tensor | None = None

    def __post_init__(self):
        _check_support(self.support)
        if self.coef.dim() != 2 or self.coef.shape[1] != self.support.num_terms:
            raise ValueError(f"coef must be (B, {self.support.num_terms}), got {tuple(self.coef.shape)}")
        B, C = self.coef.shape[0], self.support.planes
        for name in ("sigma2", "mean"):
            t = getattr(self, name)
            if tuple(t.shape) != (B, C):
                raise ValueError(f"{name} must be ({B}, {C}), got {tuple(t.shape)}")
        self._check_finite()
        if (self.sigma2 <= 0).any():
            raise ValueError("sigma2 must be positive")
        if self.basis is not None and tuple(self.basis.shape) != (B, C, C):
            raise ValueError(f"basis must be ({B}, {C}, {C}), got {tuple(self.basis.shape)}")
        if self.spectral != "pca2d":
            raise ValueError(f"GMRF params support spectral='pca2d' only, got {self.spectral!r}")
        if self.radial is not None:
            from .sar import RADIAL_NODES

            if tuple(self.radial.shape) != (B, len(RADIAL_NODES), C, C):
                raise ValueError(f"radial must be ({B}, {len(RADIAL_NODES)}, {C}, {C}), got {tuple(self.radial.shape)}")

    @property
    def channels(self) -> int:
        return self.support.planes

    def to_dict(self, b: int = 0) -> dict[str, Any]:
        """Plain floats of image ``b``: ``coef`` keyed ``(i, j, (s1, s2))``, ``sigma2``, ``mean``."""
        c = self.coef[b].tolist()
        out = {"coef": {(i, j, s): c[k] for k, (i, j, s) in enumerate(self.support.terms)},
               "sigma2": self.sigma2[b].tolist(), "mean": self.mean[b].tolist(), "spectral": self.spectral}
        if self.basis is not None:
            out["basis"] = self.basis[b].tolist()
        if self.shrink is not None:
            out["shrink"] = float(self.shrink[b])
        return out

    def denominator(self, size) -> torch.Tensor:
        """``1 − 2 Σ_s a_s cos(ω·s)`` on the rfft half grid of ``size``: ``(B, C, H, W//2+1)``."""
        return gmrf_denominator(self.coef, self.support, size)

    def stability(self, size=None) -> dict[str, torch.Tensor]:
        """``min_denominator`` (also as ``min_abs_det``) and ``cond`` = max/min denominator.

        The denominator over ``σ²`` is the eigenvalue spectrum of the circulant precision
        matrix, so ``cond`` is its condition number. Valid iff ``min_denominator > 0``.
        Default grid: 128×128. Each ``(B,)`` float64.
        """
        den = self.denominator(size or CHECK_GRID).flatten(1)
        mn = den.amin(1)
        cond = torch.where(mn > 0, den.amax(1) / mn.clamp_min(1e-300), torch.full_like(mn, math.inf))
        return {"min_denominator": mn, "min_abs_det": mn, "cond": cond}

    def spectral_density(self, size) -> torch.Tensor:
        """Power spectral density of each KL plane, ``(B, C, H, W//2+1)`` float64: ``σ² / denominator``,
        and with the band-limit factor ``M`` the diagonal of ``M diag(σ² / denominator) Mᵀ``."""
        S = self.sigma2.to(torch.float64)[..., None, None] / self.denominator(size)
        M = _band_matrix(self.radial, size)
        return S if M is None else torch.einsum("bhwij,bjhw->bihw", M ** 2, S)


def _band_matrix(radial: torch.Tensor | None, size) -> torch.Tensor | None:
    """The colour band-limit factor ``M (B, H, W//2+1, C, C)`` on the rfft half grid of ``size`` (or None)."""
    return _radial_filter(radial, tuple(size), half=True)


# ---------------------------------------------------------------------------- estimation
def _gram(x: torch.Tensor, support: Support, mean: torch.Tensor | None = None, basis: torch.Tensor | None = None,
          block: int = 64) -> tuple[torch.Tensor, list[tuple[int, int]], int]:
    """Per plane Gram matrix of ``[Y_r, Q_r(s) for s]`` over the pixels with ``r ± s`` inside.

    ``Y = basis^T (x − mean)`` (KL planes) or ``x − mean`` (or ``x``), formed in float64
    block by block of rows so the shifted sums stay in cache.

    Returns ``(B, C, 1 + k, 1 + k)`` float64 (sums, not means), the k spatial offsets and the
    number of pixels used.
    """
    B, C, H, W = x.shape
    offs = support.spatial_offsets()
    R1 = max(abs(s1) for s1, _ in offs)
    R2 = max(abs(s2) for _, s2 in offs)
    h, w = H - 2 * R1, W - 2 * R2
    if h < 1 or w < 1:
        raise ValueError(f"image {H}x{W} is too small for the support (radius {support.radius})")
    k = 1 + len(offs)
    G = torch.zeros(B * C, k, k, dtype=torch.float64, device=x.device)
    mu = None if mean is None else mean.to(torch.float64)[..., None, None]
    Ut = None if basis is None else basis.to(torch.float64).transpose(1, 2)
    for r0 in range(R1, H - R1, block):
        r1 = min(H - R1, r0 + block)
        nb = r1 - r0
        y = x[:, :, r0 - R1:r1 + R1].to(torch.float64)
        if mu is not None:
            y = y - mu
        if Ut is not None:
            y = torch.einsum("bdc,bchw->bdhw", Ut, y)
        D = y.new_empty(B, C, k, nb, w)
        D[:, :, 0] = y[:, :, R1:R1 + nb, R2:W - R2]
        for q, (s1, s2) in enumerate(offs):
            torch.add(y[:, :, R1 + s1:R1 + s1 + nb, R2 + s2:W - R2 + s2],
                      y[:, :, R1 - s1:R1 - s1 + nb, R2 - s2:W - R2 - s2], out=D[:, :, 1 + q])
        Df = D.reshape(B * C, k, nb * w)
        G.baddbmm_(Df, Df.transpose(1, 2))
    return G.reshape(B, C, k, k), offs, h * w


def gmrf_fit(z: torch.Tensor, support: Support) -> dict[str, Any]:
    """Least-squares / pseudo-likelihood GMRF estimate of zero-mean, decorrelated planes.

    Only pixels whose whole symmetric neighbourhood lies inside the image are used (no torus).
    Functional core of :class:`GMRFEstimator`.

    Shape:
        z ``(B, C, H, W)``; returns ``coef (B, T)``, ``sigma2 (B, C)`` float64, the Gram
        matrices and the pixel count (to re-evaluate ``σ²`` for other coefficients).
    """
    _check_support(support)
    G, offs, n = _gram(z, support)
    return _fit_from_gram(G, offs, n, support)


def _fit_from_gram(G: torch.Tensor, offs, n: int, support: Support) -> dict[str, Any]:
    B = G.shape[0]
    pos = {s: 1 + k for k, s in enumerate(offs)}
    coef = G.new_zeros(B, support.num_terms)
    for i, idx in enumerate(_plane_terms(support)):
        if not idx:
            continue
        cols = torch.tensor([pos[support.terms[k][2]] for k in idx], device=G.device)
        A = G[:, i].index_select(1, cols).index_select(2, cols)
        rhs = G[:, i, cols, 0]
        try:
            sol = torch.linalg.solve(A, rhs.unsqueeze(-1)).squeeze(-1)
        except RuntimeError as e:  # exactly singular: e.g. a decorrelated plane that is all zero
            raise ValueError(f"singular normal equations for GMRF plane {i}: the neighbour sums are "
                             "linearly dependent (constant, collinear or degenerate planes?)") from e
        if not torch.isfinite(sol).all():
            raise ValueError(f"non-finite GMRF estimate for plane {i}: ill-conditioned normal equations")
        coef[:, idx] = sol
    return {"coef": coef, "sigma2": _residual_variance(coef, support, G, offs, n), "gram": G, "n": n}


def _residual_variance(coef: torch.Tensor, support: Support, G: torch.Tensor, offs, n: int) -> torch.Tensor:
    """``mean_r (Y_r − aᵀQ_r)²`` per plane from the Gram matrices, ``(B, C)``."""
    B, C = G.shape[:2]
    pos = {s: 1 + k for k, s in enumerate(offs)}
    full = G.new_zeros(B, C, G.shape[-1])
    full[:, :, 0] = 1.0
    for k, (i, _, s) in enumerate(support.terms):
        full[:, i, pos[s]] = -coef[:, k]
    return torch.einsum("bci,bcij,bcj->bc", full, G, full) / n


def _kl_variances(x: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Sample variance of each KL plane over the whole image, ``(B, C)`` float64."""
    y = x.to(torch.float64) - mean.to(torch.float64)[..., None, None]
    cov = torch.einsum("bchw,bdhw->bcd", y, y) / (x.shape[-2] * x.shape[-1])
    return torch.einsum("bci,bcd,bdi->bi", basis.to(torch.float64), cov, basis.to(torch.float64))


def calibrate_sigma2(coef: torch.Tensor, support: Support, size, target: torch.Tensor,
                     sigma2: torch.Tensor | None = None) -> torch.Tensor:
    """``σ²`` per plane whose implied variance ``σ² (1/N) Σ_{t ≠ 0} 1 / denominator_t`` (on the
    ``size`` lattice, DC excluded) equals ``target`` exactly; planes with ``target == 0`` keep
    ``sigma2`` when given. Shape: ``(B, C)`` float64.

    The pseudo-likelihood ``σ̂²`` is the conditional variance, which fixes the field variance
    only for a well-specified model; a shrunk (stabilized) fit has the shape of the shrunk
    model and the conditional variance of the unshrunk one (measured on real textures:
    0.06–0.7× the sample variance, docs/real_textures.md). With the band-limit factor the
    estimator scales the factor instead (``_colour_scale``).
    """
    H, W = check_size(size)
    den = gmrf_denominator(coef, support, (H, W))  # (B, C, H, W//2+1)
    w = half_weights(W, coef.device)
    g = w / den
    g[..., 0, 0] = 0
    gain = g.sum((-2, -1)) / (H * W)
    out = target.to(torch.float64) / gain
    if sigma2 is not None:  # a plane with no variance to match (rank-deficient colours) keeps its σ²
        out = torch.where(target > 0, out, sigma2.to(torch.float64))
    return out


class GMRFEstimator(nn.Module):
    """Estimate GMRF parameters (least squares / pseudo-likelihood) from an image batch.

    Parameters
    ----------
    support : Support, optional
        Symmetric-half support; only its diagonal ``(i, i)`` pairs are used (they must be
        all it has). Default ``Support.nearest(3, planes=C, cross=False, kind="half")``:
        offsets ``(0, 1), (1, 0), (1, 1)``, each standing for ``±s`` (the paper's "3 neighbours").
    spectral : {"pca2d"}
        KL-decorrelate the planes and fit one 2D GMRF per plane (module docstring: why no 3D).
    stabilize : bool
        If the fit is invalid (min denominator ``< tol`` on a 128×128 grid, finer for
        supports of radius > 2), shrink the
        coefficients just enough (to ``10·tol``) instead of raising.
    tol : float
        Validity tolerance on ``min_ω (1 − 2 Σ a_s cos ω·s)``.
    support_bytes : int or None
        With no ``support``: choose one from the data (:func:`torchbtf.support.select_support`,
        at most 12 offsets within radius 8, model at most this many bytes). Default None: the
        fixed default above (measured: no better on docs/real_textures.md).
    calibrate : bool
        Set ``σ²`` so that the implied variance of every KL plane (on the fit lattice up to 128²,
        DC excluded) equals its sample variance exactly (:func:`calibrate_sigma2`); with the
        band-limit factor (which correlates the KL planes) one amplitude per colour plane folded
        into the factor makes every colour plane's exact instead.
    band_limit : bool
        Fit the colour band-limit factor ``params.radial`` (images of at least 16²; default): a
        matrix per ring of :func:`torchbtf.metrics.power_spectrum_distance` (and the corners)
        that makes the model's ring cross-spectra of the KL planes those of their periodic
        components (:func:`torchbtf.models.spectral.fit_colour_band`, as the CAR's), before the
        variance calibration. A 3-neighbour GMRF's density is nearly flat; a blurred or
        upsampled image loses 30-90 dB towards Nyquist (measured without it: 7-21 dB median
        spectrum distance, docs/real_textures.md). For crops within the 96² band grid the fit
        targets the crop's Moisan spectrum (the model's tiles of the crop's size have it, not its
        density: :func:`torchbtf.models.spectral.moisan_crop_density`,
        :data:`~torchbtf.models.spectral.MOISAN_VIEW`), grey and colour.

    Shape:
        ``forward(x)``: ``x (B, C, H, W)`` → :class:`GMRFParams` batched over B, in x's dtype.

    Examples
    --------
    >>> p = GMRFEstimator(stabilize=True)(torch.rand(2, 3, 32, 32))
    >>> p.coef.shape, p.sigma2.shape
    (torch.Size([2, 9]), torch.Size([2, 3]))
    """

    def __init__(self, support: Support | None = None, spectral: str = "pca2d", stabilize: bool = False,
                 tol: float = DEFAULT_TOL, calibrate: bool = True,
                 support_bytes: int | None = None, band_limit: bool = True):
        super().__init__()
        if spectral != "pca2d":
            raise ValueError(f"GMRF supports spectral='pca2d' only (a per-plane LS fit of a 3D GMRF is "
                             f"not a valid random field; see torchbtf.models.gmrf), got {spectral!r}")
        if support is not None:
            if not isinstance(support, Support):
                raise TypeError(f"support must be a Support, got {type(support).__name__}")
            _check_support(support)
        self.support, self.spectral, self.stabilize, self.tol = support, spectral, stabilize, float(tol)
        self.calibrate = bool(calibrate)
        self.support_bytes = support_bytes
        self.band_limit = bool(band_limit)

    def _support_for(self, C: int, x: torch.Tensor | None = None) -> Support:
        if self.support is None and x is not None and self.support_bytes and min(x.shape[-2:]) >= 16:
            x = check_images(x)  # NaN/Inf: the usual error, before the selection sees them
            # Opt-in data-driven support (torchbtf.support.select_support): its one-sided AR proxy
            # is not a GMRF's order (a 3-neighbour GMRF is an infinite AR), so it is not the default.
            sup = select_support(x, kind="half", planes=C, cross=False, max_offsets=12, radius=8,
                                 max_bytes=self.support_bytes)
            return sup.diagonal() if getattr(self, "spectral", "pca2d") == "pca2d" else sup
        sup = self.support or Support.nearest(3, planes=C, cross=False, kind="half")
        if sup.planes != C:
            raise ValueError(f"support is for {sup.planes} planes but the images have {C} channels")
        return sup

    def forward(self, x: torch.Tensor) -> GMRFParams:
        support = self._support_for(x.shape[-3] if x.dim() >= 3 else 0, x if isinstance(x, torch.Tensor) and x.dim() == 4 else None)
        x = check_images(x, min_size=2 * support.radius + 2)
        dt = x.dtype
        x = x.to(torch.float64)  # once: every step below works in float64
        mean, basis = kl_basis(x)
        planes = kl_forward(x, mean, basis)  # the KL planes, once (the Gram and the band fit)
        G, offs, n = _gram(planes, support)
        _check_texture(G, n, mean, basis, dt)
        fit = _fit_from_gram(G, offs, n, support)
        coef, sigma2 = fit["coef"], fit["sigma2"]
        if (sigma2 <= 0).any():
            raise ValueError("a decorrelated plane is perfectly predicted by its neighbours (σ² = 0): "
                             "degenerate image (e.g. a rank-deficient colour distribution)")
        shrink = torch.ones(coef.shape[0], dtype=torch.float64, device=coef.device)

        region = gmrf_region(support, self.tol)
        bad = ~region.contains(coef)
        if bad.any():
            if not self.stabilize:
                b = int(bad.nonzero()[0])
                m = float(gmrf_denominator(coef[b:b + 1], support, region.grid).amin())
                raise UnstableModelError(
                    f"fitted GMRF of image {b} is invalid: min_ω (1 − 2 Σ a_s cos ω·s) = {m:.3g} "
                    f"< tolerance {self.tol:g}; pass stabilize=True to shrink the coefficients")
            idx = bad.nonzero().flatten()
            shrink[idx] = region.shrink(coef[idx], tol=10 * self.tol, steps=30)
            coef = coef * shrink[:, None]
            # σ² must be the residual variance of the shrunk coefficients.
            G, offs = fit["gram"], support.spatial_offsets()
            sigma2 = _residual_variance(coef, support, G, offs, fit["n"])
        radial = None
        if getattr(self, "band_limit", False) and min(x.shape[-2:]) >= 16:
            radial = _fit_band(planes, coef, sigma2, support)
        if self.calibrate:
            grid = (min(x.shape[-2], CHECK_GRID[0]), min(x.shape[-1], CHECK_GRID[1]))
            if radial is None:
                sigma2 = calibrate_sigma2(coef, support, grid, _kl_variances(x, mean, basis), sigma2)
            else:  # the factor correlates the KL planes: the colour planes' variances, folded into it
                radial = _colour_scale(radial, coef, sigma2, support, basis, grid, x.var((-2, -1), correction=0))
        return GMRFParams(coef=coef.to(dt), sigma2=sigma2.to(dt), mean=mean.to(dt), support=support,
                          basis=basis.to(dt), shrink=shrink.to(dt), spectral=self.spectral,
                          radial=None if radial is None else radial.to(dt))

    def extra_repr(self) -> str:
        return f"spectral={self.spectral!r}, stabilize={self.stabilize}, tol={self.tol:g}, support={self.support!r}"


def _fit_band(raw: torch.Tensor, coef: torch.Tensor, sigma2: torch.Tensor, support: Support) -> torch.Tensor:
    """The colour band-limit factor ``(B, K, C, C)`` of the KL planes ``raw`` (``GMRFEstimator(band_limit)``)."""
    from .sar import band_grid

    H, W = raw.shape[-2:]
    bgrid = band_grid(H, W)

    def filt(size):
        den = gmrf_denominator(coef, support, size)
        return torch.diag_embed((sigma2.to(torch.float64)[..., None, None] / den).sqrt().permute(0, 2, 3, 1))

    # The crop's Moisan spectrum as the target (spectral.moisan_crop_density), grey and colour
    # crops within the band grid (unlike the SAR's colour matrices, sar.COLOUR_MOISAN). Colour
    # too, measured on benchmarks/real_textures.py: median spec 0.80 / 1.05 / 1.24 / 0.81 ->
    # 0.81 / 0.99 / 1.12 / 0.81 dB, spec⊂ blur 0.99 -> 0.62; held out 2.69 / 2.48 / 2.38 / 2.41 ->
    # 2.84 / 2.41 / 2.33 / 2.43 (the colour crops: 8 of 16 better, 7 worse); fit at 96² 33 -> 84 ms.
    # (crops larger than the band grid: the torus view only, fit_colour_band)
    moisan = (bgrid == (H, W) or _spectral.MOISAN_VIEW == "torus") and (raw.shape[1] == 1 or COLOUR_MOISAN)
    # (the doubled grid's filter for the crop view only; the torus view's is the band grid's)
    fine = filt((2 * H, 2 * W)).to(torch.complex128) if moisan and _spectral.MOISAN_VIEW == "crop" else None
    return fit_colour_band(raw, filt(bgrid).to(torch.complex128), fine=fine, moisan=moisan)


def _colour_scale(radial: torch.Tensor, coef: torch.Tensor, sigma2: torch.Tensor, support: Support, basis: torch.Tensor,
                  size, target: torch.Tensor) -> torch.Tensor:
    """``radial`` with one amplitude per *colour* plane folded in (``M → Uᵀ D U M``) so that every
    colour plane's implied variance (on the ``size`` lattice, DC excluded) is ``target`` exactly."""
    H, W = size
    S = sigma2.to(torch.float64)[..., None, None] / gmrf_denominator(coef, support, (H, W)) * half_weights(W, coef.device)
    S[..., 0, 0] = 0
    U = basis.to(torch.float64)
    UM = torch.einsum("bci,bhwij->bhwcj", U, _band_matrix(radial, (H, W)))
    implied = torch.einsum("bhwcj,bjhw->bc", UM ** 2, S) / (H * W)
    d = torch.where(target > 0, (target / implied.clamp_min(1e-300)).sqrt(), torch.ones_like(implied))
    return torch.einsum("bci,bc,bcj,bkjl->bkil", U, d, U, radial.to(torch.float64))


# ---------------------------------------------------------------------------- synthesis
def gmrf_synthesize(params: GMRFParams, size, generator: torch.Generator | None = None,
                    tol: float = DEFAULT_TOL / 10, noise: torch.Tensor | None = None,
                    noise_kind: str = DEFAULT_NOISE, match_power: bool = True) -> torch.Tensor:
    """Draw one GMRF field per batch entry on the ``H × W`` torus by FFT (functional core).

    ``Y = IFFT(sqrt(S) · FFT(ε)) `` per decorrelated plane (the DC term dropped: the field's mean
    is ``params.mean``), then the KL back-transform.

    ``noise_kind`` (drawn noise only): ``"phase"`` (default) random-phase noise
    (:func:`~torchbtf.models.spectral.white_spectrum`: every draw has the model's power spectrum),
    ``"gaussian"`` the Gaussian field (``rfft2`` of ``randn``). ``match_power`` (random phases,
    colour): each colour plane of a draw scaled to its expected power, as
    :class:`~torchbtf.models.sar.SARSynthesizer`'s ``match_power`` (the KL planes' mixing
    otherwise leaves a plane a few % off in one draw).

    Shape:
        returns ``(B, C, H, W)`` in ``params.dtype``; ``noise`` (optional) is the white unit
        noise ``ε`` of that shape, drawn from ``generator`` when not given.

    Raises
    ------
    UnstableModelError
        if the denominator is below ``tol`` at a frequency of the ``H × W`` grid.
    """
    H, W = check_size(size)
    B, C = params.sigma2.shape
    dt, dev = params.dtype, params.device
    den = gmrf_denominator(params.coef, params.support, (H, W))
    mn = den.flatten(1).amin(1)
    if (mn < tol).any():
        b = int((mn < tol).nonzero()[0])
        raise UnstableModelError(
            f"GMRF params of batch entry {b} are invalid at size {H}x{W}: min_ω (1 − 2 Σ a_s cos ω·s) = "
            f"{float(mn[b]):.3g} < tolerance {tol:g}")
    filt = (params.sigma2.to(torch.float64)[..., None, None] / den).sqrt().to(dt)
    phase = check_noise_kind(noise_kind) == "phase" and noise is None
    if phase:
        Z = white_spectrum((B, C, H, W), dt, dev, generator, kind="phase") * filt
    else:
        if noise is None:
            noise = torch.randn(B, C, H, W, generator=generator, dtype=dt, device=dev)
        elif tuple(noise.shape) != (B, C, H, W):
            raise ValueError(f"noise must be ({B}, {C}, {H}, {W}), got {tuple(noise.shape)}")
        Z = torch.fft.rfft2(noise.to(dt)) * filt
    Z[..., 0, 0] = 0  # DC: the mean's (what the calibration excludes); a near-unit-root fit's DC gain is huge
    M = _band_matrix(params.radial, (H, W))
    if M is not None:  # the colour band-limit factor mixes the KL planes per frequency
        Z = torch.einsum("bhwij,bjhw->bihw", M.to(Z.real.dtype).to(Z.dtype), Z)
    if match_power and phase and C > 1 and (M is not None or params.basis is not None):
        # Random phases: each colour plane of the draw scaled to its expected power (as the SAR's,
        # spectral.match_plane_power), in the colour planes themselves: their filter is U M diag(filt).
        F = filt.to(torch.float64)[:, None]  # (B, 1, C, h, w)
        if M is not None:
            F = M.to(torch.float64).permute(0, 3, 4, 1, 2) * F
        if params.basis is not None:
            U = params.basis.to(torch.float64)
            F = torch.einsum("bcd,bdkhw->bckhw", U, F) if F.shape[1] > 1 else U[..., None, None] * F
            Z = torch.einsum("bcd,bdhw->bchw", U.to(Z.real.dtype).to(Z.dtype), Z)
        match_plane_power(Z, plane_power(F, W, rings=True) * (H * W), W)  # (|Z|² of unit noise: N per frequency)
        return torch.fft.irfft2(Z, s=(H, W)) + params.mean.to(dt)[..., None, None]
    z = torch.fft.irfft2(Z, s=(H, W))
    if params.basis is not None:
        return kl_inverse(z, params.mean, params.basis)
    return z + params.mean.to(dt)[..., None, None]


class GMRFSynthesizer(nn.Module):
    """Synthesize GMRF fields of any size by FFT on the torus.

    Parameters
    ----------
    tol : float
        Validity tolerance on the spectral denominator at the output grid's frequencies.
    noise_kind : {"phase", "gaussian"}
        The drawn white noise (:func:`gmrf_synthesize`); ``"phase"`` by default.
    match_power : bool
        Random-phase colour draws: each plane scaled to its expected power (:func:`gmrf_synthesize`).

    Shape:
        ``forward(params, size=(H, W), generator=None)`` → ``(B, C, H, W)`` in params' dtype.

    Examples
    --------
    >>> p = GMRFEstimator(stabilize=True)(torch.rand(1, 3, 32, 32))
    >>> GMRFSynthesizer()(p, (64, 48), generator=torch.Generator().manual_seed(0)).shape
    torch.Size([1, 3, 64, 48])
    """

    def __init__(self, tol: float = DEFAULT_TOL / 10, noise_kind: str = DEFAULT_NOISE, match_power: bool = True):
        super().__init__()
        self.tol = float(tol)
        self.noise_kind = check_noise_kind(noise_kind)
        self.match_power = bool(match_power)

    def forward(self, params: GMRFParams, size=(256, 256), generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        if not isinstance(params, GMRFParams):
            raise TypeError(f"expected GMRFParams, got {type(params).__name__}")
        return gmrf_synthesize(params, size, generator, self.tol, noise, self.noise_kind, self.match_power)

    def extra_repr(self) -> str:
        return f"tol={self.tol:g}, noise_kind={self.noise_kind!r}"
