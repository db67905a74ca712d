"""Multiscale factor models: one factor model per pyramid level (paper section 2.2), two syntheses.

``mode="coherent"`` (default for SAR): one SAR per level of the **Gaussian** pyramid, and one
Gaussian field synthesized at the output size whose spectral density is, in every octave, that
of the level which resolves it. Level ``k`` is the texture blurred by the cascade
``T_k(ω) = Π_{m<k} w(2^m ω)`` of binomial filters and decimated by ``d = 2^k``, so its SAR
density ``S_k`` estimates the texture's own density as ``Ŝ_k(ω) = d² S_k(d ω) / |T_k(ω)|²``
(aliasing left out: below the crossover the blur has removed it). The estimates are blended
with a smooth partition of unity in log frequency: level ``k`` owns the radial frequencies
where its own (level-``k``) frequency is above ``crossover`` cycles per pixel, hands over to
level ``k + 1`` over the octave below, and the coarsest level keeps the rest. The levels are
coherent by construction (they describe one field, not a sum of independent bands), the result
is exact for a Gaussian texture wherever each level's SAR fits its level, and the synthesis is
one filter times white noise and one inverse FFT: the single-level cost (the filter, built
once per size, is cached). Above the crossover the filter *is* the finest level's SAR filter;
only the low-frequency box where coarser levels contribute gets the Cholesky factor of the
blended density. At fit time, per image, the crossover is chosen among :data:`CROSSOVERS` (0:
the finest level alone, i.e. ``levels=1``) with, by default (``calibrate=True``), one amplitude
per plane that gives every plane the training image's variance exactly: the candidate whose
so-scaled density best fits the image's ring spectrum among those whose variance is not held
by a handful of frequencies (:func:`fit_blend_scaled`). The levels fit their own band factors
(the finest is the single SAR). ``calibrate="octaves"`` adds per-octave gains that make the
model's power in every octave the training image's periodic component's (:func:`fit_blend`;
the default before the levels had band factors: worse on real textures since). Stored: the
levels' SAR params, the crossover, the amplitudes (and the octave gains).

``mode="independent"``: the paper's variant. One factor model per **Laplacian** level, each
band synthesized independently at its own size (level ``k`` at ``size / 2^k``) and the pyramid
collapsed. Neighbouring Laplacian bands overlap in frequency and are correlated in the
texture; drawn independently they add their powers instead of their amplitudes, so the
synthesis loses up to 3-4 dB where the bands overlap (``benchmarks/multiscale.py`` measures it).
Works with every factor model (SAR, CAR, GMRF).

``skip_levels=j`` drops the ``j`` finest levels and returns the texture at ``size / 2^j``: the
cheap version for small on-screen footprints.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from .models.base import (
    FactorModel,
    FactorParams,
    FilterCache,
    check_size,
    factor_model,
    params_from_state,
)
from .models.spectral import _moisan_view, half_weights
from .pyramid import collapse, gaussian_pyramid, laplacian_pyramid, level_sizes

__all__ = ["COARSE_OPTIONS", "CROSSOVERS", "MODES", "MultiscaleModel", "MultiscaleParams", "coherent_filter",
           "coherent_spectral_density", "fit_blend", "fit_blend_scaled", "octave_gain", "plane_scale",
           "select_crossover"]

MODES = ("coherent", "independent")
# Candidate crossovers [cycles per pixel of a level's own lattice], chosen per image at fit time
# (select_crossover); 0 = the finest level alone. benchmarks/multiscale.py measures them.
CROSSOVERS = (0.0, 1 / 32, 1 / 16, 1 / 8, 1 / 4)
# Coherent SAR pyramids: the finest level is the single SAR (its colour matrix band factor, the
# crop's Moisan spectrum as the grey gains' target); the coarser levels (COARSE_OPTIONS) fit
# per-component gains (268 B of params per colour level instead of the matrices' 640) with one
# Moisan round, on data-driven supports within 800 B: a colour 3-level model is then within
# 4 kB by construction (1300 + 640 + 2 x (800 + 268) + 16 = 4092 B; 3991 B at most measured on
# benchmarks/real_textures.py at 96² and 192²). Measured there (median spec dB, native /
# upsample2 / blur / JPEG) and on the BTF whole fit (benchmarks/speed.py, factor models), with
# 1000-B supports: 3 rounds 0.87 / 0.83 / 1.25 / 1.00 but 2.7 s; 1 round 0.87 / 0.91 / 1.42 / 1.02,
# 2.2 s (800 B: the same figures); none 0.95 / 0.91 / 1.47 / 0.87, 2.0 s; matrices on every level
# with 500-B supports 0.87 / 0.83 / 1.29 / 0.88 but 3.8 s (the 30-term supports' LS fits leave
# the stationary region: shrinks); the previous default (gains and octave gains on every level)
# 1.21 / 1.24 / 2.40 / 1.51, 2.1 s (docs/real_textures.md).
# Independent SAR pyramids with levels > 1 fit per-component band gains.
COARSE_OPTIONS = {"band_form": "gains", "support_bytes": 800, "band_moisan": 1}
# The crossover candidates compared through their tiles' expected Moisan spectrum (what the
# crop's is compared with; the finest level fits it, the density alone does not show it), not
# the blended density: benchmarks/real_textures.py ms3 medians native / upsample2 / blur / JPEG
# 0.51 / 0.65 / 1.13 / 0.54 → 0.51 / 0.63 / 0.87 / 0.76 dB (JPEG: immunohistochemistry 0.59 →
# 1.45, the criterion sums the planes and does not see its chroma), held out 0.55 / 1.03 /
# 1.38 / 0.54 → 0.51 / 0.99 / 1.32 / 0.54 (the band grid at 96).
BLEND_MOISAN = True
# A candidate with more coarse-level weight (a larger crossover; candidates in that order) is
# taken only where it fits the rings this much better than the finer one already chosen: the
# criterion sums the planes and sees no chroma, and near-ties went to the coarse levels
# (immunohistochemistry JPEG: 0.59 → 1.45 dB, crossover 1/4). Measured on
# benchmarks/real_textures.py, ms3 medians native / upsample2 / blur / JPEG 0.55 / 0.64 / 0.87 /
# 0.76 → 0.55 / 0.65 / 0.87 / 0.49 dB (0.05, 0.1 and 0.2 the same); held out unchanged (0.38 /
# 0.88 / 0.99 / 0.39).
BLEND_MARGIN_DB = 0.1


@dataclasses.dataclass(frozen=True)
class MultiscaleParams:
    """Per-level factor-model params (finest first), each batched over the same B.

    ``mode="coherent"``: the levels are Gaussian-pyramid levels (SAR), blended at
    ``crossover``; ``"independent"``: Laplacian levels (the paper's variant).
    """

    levels: tuple[FactorParams, ...]
    factor: str
    mode: str = "independent"
    crossover: torch.Tensor | None = None
    gains: torch.Tensor | None = None
    scale: torch.Tensor | None = None  # (B, C) per-plane amplitude of the coherent filter (fit_blend)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "coherent":
            if self.factor != "sar":
                raise ValueError(f"coherent multiscale params need the SAR factor model, got {self.factor!r}")
            c = self.crossover
            if not isinstance(c, torch.Tensor) or tuple(c.shape) != (self.levels[0].batch_size,):
                raise ValueError(f"coherent params need a crossover per batch entry, "
                                 f"shape ({self.levels[0].batch_size},), got {c!r}")
            if not bool(((c >= 0) & (c <= 0.25)).all()):
                raise ValueError(f"crossover must be in [0, 0.25] cycles per pixel, got {c.tolist()}")
            g = self.gains
            if g is not None and (g.dim() != 2 or g.shape[0] != c.shape[0] or g.shape[1] < 1
                                  or not bool(torch.isfinite(g).all())):
                raise ValueError(f"gains must be finite ({c.shape[0]}, octaves) dB, got "
                                 f"{tuple(g.shape) if isinstance(g, torch.Tensor) else g!r}")
            a = self.scale
            if a is not None and (tuple(a.shape) != (c.shape[0], self.levels[0].channels)
                                  or not bool((torch.isfinite(a) & (a > 0)).all())):
                raise ValueError(f"scale must be positive finite ({c.shape[0]}, {self.levels[0].channels}), got "
                                 f"{tuple(a.shape) if isinstance(a, torch.Tensor) else a!r}")

    @property
    def batch_size(self) -> int:
        return self.levels[0].batch_size

    def select(self, b) -> MultiscaleParams:
        idx = slice(b, b + 1) if isinstance(b, int) else b
        c, g, a = self.crossover, self.gains, self.scale
        return dataclasses.replace(self, levels=tuple(p.select(b) for p in self.levels),
                                   crossover=None if c is None else c[idx], gains=None if g is None else g[idx],
                                   scale=None if a is None else a[idx])

    def to(self, *args, **kwargs) -> MultiscaleParams:
        levels = tuple(p.to(*args, **kwargs) for p in self.levels)
        dev = levels[0].device  # a device move; crossover and gains stay float64
        c, g, a = self.crossover, self.gains, self.scale
        return dataclasses.replace(self, levels=levels, crossover=None if c is None else c.to(dev),
                                   gains=None if g is None else g.to(dev), scale=None if a is None else a.to(dev))

    def to_state(self, prefix: str = "") -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        tensors: dict[str, torch.Tensor] = {}
        metas = []
        for k, p in enumerate(self.levels):
            t, m = p.to_state(f"{prefix}level{k}.")
            tensors.update(t)
            metas.append(m)
        for name in ("crossover", "gains", "scale"):
            if getattr(self, name) is not None:
                tensors[f"{prefix}{name}"] = getattr(self, name).detach().cpu().to(torch.float64).contiguous()
        return tensors, {"factor": self.factor, "levels": metas, "mode": self.mode}

    @classmethod
    def from_state(cls, tensors: dict[str, torch.Tensor], meta: dict[str, Any], prefix: str = "") -> MultiscaleParams:
        levels = tuple(params_from_state(tensors, m, f"{prefix}level{k}.") for k, m in enumerate(meta["levels"]))
        # Files written before the coherent mode hold Laplacian levels: independent synthesis.
        return cls(levels, meta["factor"], meta.get("mode", "independent"), tensors.get(f"{prefix}crossover"),
                   tensors.get(f"{prefix}gains"), tensors.get(f"{prefix}scale"))  # older files: no scale


# ---------------------------------------------------------------------------- coherent synthesis
def _grid(size: tuple[int, int], device, fmax: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column indices of the rfft half grid of ``size`` (those with ``|f| <= fmax`` per axis)."""
    H, W = size
    t1 = torch.arange(H, device=device)
    t2 = torch.arange(W // 2 + 1, device=device)
    if fmax is not None:
        t1 = t1[torch.fft.fftfreq(H, device=device).abs() <= fmax + 1e-12]
        t2 = t2[torch.fft.rfftfreq(W, device=device) <= fmax + 1e-12]
    return t1, t2


def _dilated_density(p, size: tuple[int, int], d: int, grid, trace: bool = False, diagonal: bool = False
                     ) -> torch.Tensor:
    """``S(d ω)`` of SAR params ``p`` at the grid frequencies of ``size``: complex128 ``(B, C, C, h, w)``.

    ``S = Λ^{-1} Σ Λ^{-H}`` (rotated by the KL basis for ``pca2d``) evaluated at the frequencies
    of the ``size`` lattice multiplied by ``d``: the level's density seen from a lattice ``d``
    times finer. Exact for any size (no resampling of a coarse grid). ``trace``: only the real
    trace ``(B, h, w)``; ``diagonal``: only the real diagonal ``(B, C, h, w)``.
    """
    from .models.sar import (
        _abs2,
        _apply_radial,
        _colour_matrix,
        _radial_power,
        _rotate,
        _rotated_inverse,
    )

    rad = getattr(p, "radial", None)
    matrix = rad is not None and rad.dim() == 4  # a C × C matrix per ring (else per-component gains)
    U = None if rad is None or matrix else p.radial_basis
    f = _radial_frequency(size, grid)

    def finish(F, det, rows):
        if matrix:  # the level's band-limit factor, at its own frequency d f
            F = _apply_radial(F, _colour_matrix(rad, d * f[rows]))
        elif rad is not None:
            F.mul_(_radial_power(rad, d * f[rows])[:, :, None])
            if U is not None:
                F = _rotate(U.to(torch.float64), F)
        if p.basis is not None:
            F = _rotate(p.basis.to(torch.float64), F)
        if trace or diagonal:
            return _abs2(F).sum((1, 2) if trace else 2)
        return (F[:, :, None] * F[:, None].conj()).sum(3)  # F F^H

    # F = B M Λ^{-1} Σ^{1/2}; for gains M = U diag(sqrt g) Uᵀ: Uᵀ and Σ^{1/2} folded into the adjugate's
    # windows (sar._rotated_inverse), then one row scaling and real C × C products, in
    # cache-sized blocks of rows.
    return _rotated_inverse(p.coef, p.support, size, U, p.sigma2.to(torch.float64).sqrt(), d, grid, reduce=finish)


def _binomial_gain(size: tuple[int, int], d: int, grid) -> torch.Tensor:
    """``|T(ω)|²`` of the blur cascade down ``log2 d`` levels at the grid frequencies, float64 ``(h, w)``.

    The binomial kernel's response is ``w(ω) = ((1 + cos ω) / 2)²`` per axis.
    """
    H, W = size
    w1 = 2 * math.pi * grid[0].to(torch.float64) / H
    w2 = 2 * math.pi * grid[1].to(torch.float64) / W
    g1 = torch.ones_like(w1)
    g2 = torch.ones_like(w2)
    m = 1
    while m < d:
        g1 = g1 * ((1 + torch.cos(m * w1)) / 2) ** 2
        g2 = g2 * ((1 + torch.cos(m * w2)) / 2) ** 2
        m *= 2
    return (g1[:, None] * g2[None, :]) ** 2


def _radial_frequency(size: tuple[int, int], grid) -> torch.Tensor:
    H, W = size
    f1 = torch.fft.fftfreq(H, dtype=torch.float64, device=grid[0].device)[grid[0]]
    f2 = torch.fft.rfftfreq(W, dtype=torch.float64, device=grid[1].device)[grid[1]]
    return torch.sqrt(f1[:, None] ** 2 + f2[None, :] ** 2)


def _ramp(f: torch.Tensor, crossover: torch.Tensor) -> torch.Tensor:
    """0 below ``crossover / 2``, 1 above ``crossover``, smooth (cubic) in ``log2 f`` between.

    ``f (H, Wr)``, ``crossover (B,)`` → ``(B, H, Wr)``; a crossover of 0 gives 1 everywhere.
    """
    c = crossover.to(f)[:, None, None]
    u = (torch.log2(f.clamp_min(1e-300) / c.clamp_min(1e-300)) + 1).clamp(0, 1)
    return torch.where(c > 0, u * u * (3 - 2 * u), torch.ones_like(u))


def _level_densities(levels, size: tuple[int, int], grid, trace: bool = False, dilation: int = 1,
                     diagonal: bool = False) -> list[torch.Tensor]:
    """Each level's estimate ``d² S_k(d ω) / |T_k(ω)|²`` of the texture's density (``d = 2^k``).

    ``(B, C, C, H, Wr)`` complex128, its real trace ``(B, H, Wr)`` with ``trace`` or its real
    diagonal ``(B, C, H, Wr)`` with ``diagonal``. Where the
    blur cascade is below 1e-12 (near Nyquist, never weighted) the estimate is 0.
    """
    out = []
    for k, p in enumerate(levels):
        d = dilation * 2 ** k
        gain = _binomial_gain(size, d, grid)
        g = torch.where(gain > 1e-12, d * d / gain.clamp_min(1e-12), torch.zeros_like(gain))
        out.append(_dilated_density(p, size, d, grid, trace, diagonal).mul_(g))
    return out


def _weights(n_levels: int, size: tuple[int, int], crossover: torch.Tensor, grid, f: torch.Tensor | None = None
             ) -> list[torch.Tensor]:
    """The partition of unity ``ρ_k (B, h, w)`` at the grid frequencies (or at radial frequencies ``f``), finest first."""
    f = _radial_frequency(size, grid) if f is None else f
    rest = torch.ones(crossover.shape[0], *f.shape, dtype=torch.float64, device=f.device)
    out = []
    for k in range(n_levels):
        r = torch.ones_like(rest) if k == n_levels - 1 else _ramp(2 ** k * f, crossover)
        out.append(rest * r)
        rest = rest * (1 - r)
    return out


def coherent_spectral_density(levels, size, crossover, gains: torch.Tensor | None = None, dilation: int = 1,
                              diagonal: bool = False, densities: list[torch.Tensor] | None = None) -> torch.Tensor:
    """The blended spectral density of Gaussian-level SAR params (finest first) at ``size``.

    ``Σ_k ρ_k(ω) d_k² S_k(d_k ω) / |T_k(ω)|²`` with ``d_k = 2^k`` and the partition of unity
    ``ρ_k = r(d_k f) Π_{m<k} (1 - r(d_m f))`` (``r``: a cubic ramp over the octave below
    ``crossover``; the coarsest level's ``r ≡ 1``; crossover 0: the finest level alone).
    ``E[Ỹ_t Ỹ_t^H] = H W S_t``, as :meth:`SARParams.spectral_density`. With ``gains`` (per-octave
    dB, :func:`octave_gain`) the density is multiplied by their gain at ``f / dilation`` (the
    frequency of the finest level's lattice, for a lattice ``dilation`` times coarser).

    Shape:
        ``crossover (B,)`` (or a float); returns ``(B, C, C, H, W // 2 + 1)`` complex128 (with
        ``diagonal``: only the real diagonal ``(B, C, H, W // 2 + 1)``, a quarter of the work).
        ``densities``: the levels' :func:`_level_densities` at ``size`` (in that form) if
        already computed; they are not modified.
    """
    h, w = check_size(size)
    B = levels[0].batch_size
    c = torch.as_tensor(crossover, dtype=torch.float64, device=levels[0].coef.device).expand(B)
    grid = _grid((h, w), c.device)
    S = _blend(levels, (h, w), c, grid, diagonal, densities)
    if gains is not None:
        g = octave_gain(gains.to(S.device), _radial_frequency((h, w), grid) / dilation)
        S = S * (g[:, None] if diagonal else g[:, None, None])
    return S


def _blend(levels, size, crossover: torch.Tensor, grid, diagonal: bool = False,
           densities: list[torch.Tensor] | None = None) -> torch.Tensor:
    S = None
    fresh = densities is None
    dens = _level_densities(levels, size, grid, diagonal=diagonal) if fresh else densities
    for rho, Sk in zip(_weights(len(levels), size, crossover, grid), dens):
        r = rho[:, None] if diagonal else rho[:, None, None]
        Sk = Sk.mul_(r) if fresh else Sk * r  # in place on fresh ones: B·C²·H·Wr complex values
        S = Sk if S is None else S.add_(Sk)
    return S


def _octave_masks(size: tuple[int, int], grid) -> torch.Tensor:
    """Octaves ``(hi/2, hi]``, ``hi = 1/2, 1/4, ...`` down to ``2 / min side``, as weighted masks of the
    rfft half grid (columns with a conjugate twin count twice): ``(J, H, Wr)`` float64."""
    H, W = size
    f = _radial_frequency(size, grid)
    wcol = half_weights(W, f.device)
    out, hi = [], 0.5
    while hi > 2.0 / min(H, W):
        out.append(((f > hi / 2) & (f <= hi)).to(torch.float64) * wcol)
        hi /= 2
    if not out:
        out.append((f > 0).to(torch.float64) * wcol)
    return torch.stack(out)


def octave_gain(gains: torch.Tensor, f: torch.Tensor, _interp=None) -> torch.Tensor:
    """The power gain ``(B, h, w)`` of per-octave gains ``(B, J)`` [dB] at radial frequencies ``f (h, w)``.

    Gain ``j`` sits at the geometric centre ``2^(-1.5-j)`` of octave ``(2^(-2-j), 2^(-1-j)]``; in
    between, the dB values are interpolated linearly in ``log2 f``; outside, held constant.
    """
    A = _interp if _interp is not None else _gain_interp(f, gains.shape[1])
    v = gains.to(torch.float64) @ A  # the interpolation as one matmul
    return torch.exp(v.mul_(math.log(10) / 10)).reshape(gains.shape[0], *f.shape)


def _gain_interp(f: torch.Tensor, J: int) -> torch.Tensor:
    """The interpolation of :func:`octave_gain` as a matrix ``(J, f.numel())``."""
    pos = (-torch.log2(f.to(torch.float64).flatten().clamp_min(1e-300)) - 1.5).clamp(0, J - 1)
    lo = pos.floor().long().clamp(max=J - 1)
    hi = (lo + 1).clamp(max=J - 1)
    t = pos - lo
    col = torch.arange(pos.numel(), device=f.device)
    A = torch.zeros(J, pos.numel(), dtype=torch.float64, device=f.device)
    A.index_put_((lo, col), 1 - t, accumulate=True)
    return A.index_put_((hi, col), t, accumulate=True)


def fit_blend(levels, x: torch.Tensor, candidates=CROSSOVERS, calibrate: bool = True,
              densities: list[torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per image: the crossover (and, with ``calibrate``, the per-octave gains) that fit ``x``.

    ``calibrate``: per octave ``(2^-j-1, 2^-j]`` a gain [dB] makes the blended density's power in
    that octave (summed over planes) equal to ``x``'s (a few fixed-point steps, the gains being
    interpolated between octaves by :func:`octave_gain`). The crossover is the candidate whose
    (calibrated) density best fits ``x``'s periodogram by the RMS difference [dB] over the 16
    rings of :func:`torchbtf.metrics.power_spectrum_distance`. ``x``'s periodic component
    (Moisan) is used, so the borders of a crop add no spurious cross. Candidate 0 is the finest
    level alone.

    ``densities``: the levels' :func:`_level_densities` diagonals at ``x``'s size, if already
    computed (their plane sums are the traces used here).

    Shape:
        ``x (B, C, H, W)`` (the training image) → crossover ``(B,)``, gains ``(B, J)`` or None.
    """
    H, W = x.shape[-2:]
    B = x.shape[0]
    dev = levels[0].coef.device
    grid = _grid((H, W), dev)
    f, by_radius, radial, rings, target, P = _ring_setup(x, dev)
    octaves = by_radius(_octave_masks((H, W), grid), False)
    target_oct = radial(P, octaves)
    traces = (_level_densities(levels, (H, W), grid, trace=True) if densities is None
              else [d.sum(1) for d in densities])
    dens = [by_radius(d) for d in traces]
    best = torch.full((B,), math.inf, dtype=torch.float64, device=dev)
    choice = torch.zeros(B, dtype=torch.float64, device=dev)
    gains = torch.zeros(B, octaves.shape[0], dtype=torch.float64, device=dev)
    interp = _gain_interp(f, octaves.shape[0])
    for c in torch.as_tensor(candidates, dtype=torch.float64, device=dev):
        rho = _weights(len(levels), (H, W), c.expand(B), grid, f)
        model = sum(r * d for r, d in zip(rho, dens))
        g = torch.zeros_like(gains)
        if calibrate:
            for _ in range(6):
                g = g + _db(target_oct) - _db(radial(model * octave_gain(g, f, interp), octaves))
            model = model * octave_gain(g, f, interp)
        err = (_db(radial(model, rings)) - target).pow(2).mean(-1).sqrt()
        better = err < best - 1e-9
        best = torch.where(better, err, best)
        choice = torch.where(better, c, choice)
        gains = torch.where(better[:, None], g, gains)
    return choice, (gains if calibrate else None)


def _db(v: torch.Tensor) -> torch.Tensor:
    return 10 * torch.log10(v.clamp_min(1e-30))


def _metric_rings(f: torch.Tensor) -> list[torch.Tensor]:
    """The masks of :func:`torchbtf.metrics.power_spectrum_distance`'s 16 rings of ``|f|`` (in
    (0, 0.5] cycles per pixel) on a grid of radial frequencies ``f``."""
    return [(f > 0.5 * j / 16) & (f <= 0.5 * (j + 1) / 16) for j in range(16)]


def _ring_setup(x: torch.Tensor, dev):
    """The blend fits' ring machinery on ``x``'s half grid, by distinct ``|f|``.

    Weights, gains and masks depend on the frequency only through ``|f|``: every power is first
    averaged over the frequencies of one ``|f|`` (the masks summed), a few times fewer values.
    Returns ``f (1, R)``, ``by_radius(Q (..., H, Wr), mean=True) -> (..., 1, R)``,
    ``radial(Q (B, 1, R), masks) -> (B, n)`` (mean power per mask), the 16 rings of
    :func:`torchbtf.metrics.power_spectrum_distance` by radius, the target ring powers [dB] of
    ``x``'s periodic component summed over planes ``(B, nb)`` and that power by radius.
    """
    from .models.sar import _abs2
    from .models.spectral import periodic_spectrum

    H, W = x.shape[-2:]
    Y = periodic_spectrum(x.to(dev))
    Y[..., 0, 0] = 0  # the mean
    P = _abs2(Y).sum(1) / (H * W)  # (B, H, Wr)
    f = _radial_frequency((H, W), _grid((H, W), dev))
    wcol = half_weights(W, dev)
    rings = torch.stack([m for m in _metric_rings(f) if bool(m.any())]).to(torch.float64) * wcol  # (nb, H, Wr)
    f, inv = torch.unique(f.flatten(), return_inverse=True)
    f = f[None]  # (1, R): a "grid" of the distinct |f|
    wsum = f.new_zeros(f.shape).index_add_(-1, inv, wcol.expand(H, -1).flatten()[None])

    def by_radius(Q, mean=True):
        out = Q.new_zeros(*Q.shape[:-2], *f.shape).index_add_(-1, inv, (Q * wcol if mean else Q).flatten(-2)[..., None, :])
        return out / wsum if mean else out

    def radial(Q, masks):
        return torch.einsum("bhw,nhw->bn", Q, masks) / masks.sum((-2, -1))

    rings = by_radius(rings, False)
    P = by_radius(P)
    return f, by_radius, radial, rings, _db(radial(P, rings)), P


def _tile_moisan_gap(dens: list[torch.Tensor], size: tuple[int, int], L: int):
    """``gap(crossover (), amplitudes (B, C)) -> (B, n)``: per ring of :func:`_ring_setup`, the
    expected Moisan spectrum of a tile of ``size`` minus the blended density (planes summed, the
    amplitudes squared applied). Computed on a tile of the grid's even frequencies (halved while
    both sides stay even and at least 64, and every ring keeps a frequency: 256² → 64²), the gap
    scaled to ``size`` as the band fits' rounds scale it (spectral._moisan_view). ``dens``: the levels' diagonal
    densities ``(B, C, H, W // 2 + 1)``.
    """
    H, W = size
    dev = dens[0].device
    used = [j for j, m in enumerate(_metric_rings(_radial_frequency(size, _grid(size, dev)))) if bool(m.any())]
    sub = 1
    while H % (2 * sub) == 0 and W % (2 * sub) == 0 and min(H, W) // (2 * sub) >= 64:
        sub *= 2
    while True:
        hs, ws = H // sub, W // sub
        grid = _grid((hs, ws), dev)
        f = _radial_frequency((hs, ws), grid)
        rings = _metric_rings(f)
        kept = [rings[j] for j in used]
        if sub == 1 or all(bool(m.any()) for m in kept):
            break
        sub //= 2
    masks = torch.stack(kept).to(torch.float64) * half_weights(ws, dev)
    dsub = [d[..., ::sub, ::sub] for d in dens]

    def gap(c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        rho = _weights(L, (hs, ws), c.expand(a.shape[0]), grid)
        a2 = (a * a)[:, :, None, None]
        S = sum(r * (d * a2).sum(1) for r, d in zip(rho, dsub))  # (B, hs, ws // 2 + 1)
        S, K = _moisan_view(S, (hs, ws), "torus", size)
        return torch.einsum("bhw,nhw->bn", K - S, masks) / masks.sum((-2, -1))

    return gap


def fit_blend_scaled(levels, x: torch.Tensor, candidates=CROSSOVERS, densities: list[torch.Tensor] | None = None,
                     min_spread: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image: the crossover and the per-plane amplitudes (:func:`plane_scale`) that fit ``x``.

    Every candidate's blended density is first given ``x``'s per-plane variance exactly (the
    amplitudes of :func:`plane_scale`), then compared with ``x``'s periodic component over the
    16 rings as :func:`fit_blend` does. Candidates whose density would put some plane's variance
    in fewer than ``min_spread`` effective frequencies at ``x``'s size (``(Σ P)² / Σ P²``; default
    :data:`torchbtf.models.sar.BAND_MIN_SPREAD`: each draw's std then scatters by about
    ``1 / (2 sqrt(n))``) are taken only where none is spread enough, the most spread one.
    The levels fit their own bands (the single SAR's band factor, the crop's Moisan spectrum as
    its target), so no per-octave gains: measured on ``benchmarks/real_textures.py``, gains on
    top of them made the medians worse (docs/real_textures.md). With :data:`BLEND_MOISAN`
    (default) a candidate's ring powers are those of its tiles' expected Moisan spectrum
    (:func:`_tile_moisan_gap`), what the crop's periodic component is compared with; a later
    (coarser) candidate replaces the best one only where its error is :data:`BLEND_MARGIN_DB`
    lower.

    Shape:
        ``x (B, C, H, W)`` → crossover ``(B,)``, amplitudes ``(B, C)``.
    """
    from .models.sar import BAND_MIN_SPREAD

    H, W = x.shape[-2:]
    B = x.shape[0]
    dev = levels[0].coef.device
    min_spread = BAND_MIN_SPREAD if min_spread is None else float(min_spread)
    grid = _grid((H, W), dev)
    dens = _level_densities(levels, (H, W), grid, diagonal=True) if densities is None else densities
    f, by_radius, radial, rings, target, _ = _ring_setup(x, dev)
    # The weights depend on |f| only: every sum over the grid is one over the distinct |f| of
    # per-|f| sums, formed once (the spread's Σ P² through the levels' pairwise products).
    wcol = half_weights(W, dev).clone()
    dc = torch.ones_like(dens[0][0, 0])
    dc[0, 0] = 0  # (DC: the mean's)
    sums = [by_radius(d * (wcol * dc), False) for d in dens]  # Σ w d_k per |f|: (B, C, 1, R)
    means = [by_radius(d) for d in dens]
    L = len(dens)
    pairs = {(k, m): by_radius(dens[k] * dens[m] * (wcol * wcol * dc), False) for k in range(L) for m in range(k, L)}
    var = x.to(torch.float64).to(dev).var((-2, -1), correction=0)  # (B, C)
    tile = _tile_moisan_gap(dens, (H, W), L) if BLEND_MOISAN else None
    best = torch.full((B,), math.inf, dtype=torch.float64, device=dev)
    best_sp = torch.full((B,), -math.inf, dtype=torch.float64, device=dev)
    choice = torch.zeros(B, dtype=torch.float64, device=dev)
    scale = torch.ones(B, x.shape[1], dtype=torch.float64, device=dev)
    for c in torch.as_tensor(candidates, dtype=torch.float64, device=dev):
        rho = [r[:, None] for r in _weights(L, (H, W), c.expand(B), grid, f)]  # (B, 1, 1, R)
        total = sum((r * sm).sum((-2, -1)) for r, sm in zip(rho, sums))  # Σ_t w D: (B, C)
        square = sum((1 if k == m else 2) * (rho[k] * rho[m] * q).sum((-2, -1)) for (k, m), q in pairs.items())
        implied = total / (H * W)
        a, ok = _amplitudes(var, implied)
        spread = (total ** 2 / square.clamp_min(1e-300)).where(ok, torch.full_like(implied, math.inf)).amin(1)
        model = (sum(r * mn for r, mn in zip(rho, means)) * (a * a)[..., None, None]).sum(1)  # (B, 1, R)
        ring_power = radial(model, rings)
        if tile is not None:  # the expected Moisan spectrum of a tile of x's size (what x's is compared with)
            ring_power = ring_power + tile(c, a)
        err = (_db(ring_power) - target).pow(2).mean(-1).sqrt()
        spread_enough = spread >= min_spread
        # Spread enough beats not; then the smaller error (or, among the too concentrated, the more spread).
        better = torch.where(spread_enough, (best_sp < min_spread) | (err < best - BLEND_MARGIN_DB - 1e-9),
                             (best_sp < min_spread) & (spread > best_sp))
        best = torch.where(better, err, best)
        best_sp = torch.where(better, spread, best_sp)
        choice = torch.where(better, c, choice)
        scale = torch.where(better[:, None], a, scale)
    return choice, scale


def plane_scale(levels, x: torch.Tensor, crossover: torch.Tensor, gains: torch.Tensor | None,
                densities: list[torch.Tensor] | None = None) -> torch.Tensor:
    """Per-plane amplitudes ``(B, C)`` that make the coherent synthesis' variance of every plane,
    at ``x``'s size, equal to ``x``'s sample variance exactly.

    The implied variance of plane ``i`` is ``(1/N) Σ_{t ≠ 0} S_ii(t)`` of the blended density
    (:func:`coherent_spectral_density`, with the octave gains) on ``x``'s lattice (what
    ``sample`` at that size draws; DC is the mean's). The octave gains match the periodic
    component's octave powers summed over planes; this adds the crop's smooth part that the
    periodic component lacks, spread over all frequencies (placing it in the lowest octave, as
    the single-level SAR places half of it in its lowest ring, concentrates the variance in a
    few frequencies: the std of 4 draws of coffee fell to 0.86×, docs/real_textures.md), and
    the per-plane balance. Planes with no variance keep 1. ``densities``: as :func:`fit_blend`'s.
    """
    H, W = x.shape[-2:]
    d = coherent_spectral_density(levels, (H, W), crossover, gains, diagonal=True,
                                  densities=densities)  # (B, C, H, Wr)
    wcol = half_weights(W, d.device).clone()
    d = d * wcol
    d[..., 0, 0] = 0
    implied = d.sum((-2, -1)) / (H * W)
    return _amplitudes(x.to(torch.float64).to(d.device).var((-2, -1), correction=0), implied)[0]


def _amplitudes(target: torch.Tensor, implied: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-plane amplitudes ``sqrt(target / implied)`` (1 where either is 0) and where they apply, ``(B, C)``."""
    ok = (target > 0) & (implied > 0)
    return torch.where(ok, (target / implied.clamp_min(1e-300)).sqrt(), torch.ones_like(implied)), ok


def select_crossover(levels, x: torch.Tensor, candidates=CROSSOVERS) -> torch.Tensor:
    """The crossover of :func:`fit_blend` without calibration: ``(B,)``."""
    return fit_blend(levels, x, candidates, calibrate=False)[0]


def _cholesky(S: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor of Hermitian PSD ``(B, C, C, ...)`` matrices, closed form per entry.

    Diagonal entries are clamped at a tiny fraction of the trace (a PSD matrix that rounding
    made slightly indefinite gets a near-zero, not a NaN, pivot).
    """
    C = S.shape[1]
    L = torch.zeros_like(S)
    tiny = 1e-14 * torch.diagonal(S, dim1=1, dim2=2).real.sum(-1).clamp_min(1e-300)
    for j in range(C):
        v = S[:, j, j].real - sum((L[:, j, k].abs() ** 2 for k in range(j)), torch.zeros_like(tiny))
        L[:, j, j] = v.clamp_min(0).add(tiny).sqrt()
        for i in range(j + 1, C):
            acc = S[:, i, j] - sum((L[:, i, k] * L[:, j, k].conj() for k in range(j)), torch.zeros_like(S[:, i, j]))
            L[:, i, j] = acc / L[:, j, j]
    return L


def coherent_filter(levels, size, crossover, dtype: torch.dtype = torch.complex128, tol: float = 0.0,
                    gains: torch.Tensor | None = None, dilation: int = 1, scale: torch.Tensor | None = None
                    ) -> torch.Tensor:
    """A synthesis filter ``F_t`` with ``F_t F_t^H = S_t`` of :func:`coherent_spectral_density`.

    Above the crossover the finest level owns the density: there ``F`` is its SAR filter
    ``Λ^{-1} Σ^{1/2}`` (what ``levels=1`` uses). Only the low-frequency box ``|f| <= crossover``
    per axis, where coarser levels contribute, gets the Cholesky factor of the blended density
    (a Gaussian field's distribution depends only on ``F F^H``, frequency by frequency). The
    DC entry is left to the mean (``sar_synthesize`` drops its noise). ``gains``, ``dilation``: as
    :func:`coherent_spectral_density` (the filter is scaled by the gain's square root).
    ``scale (B, C)``: per-plane amplitudes, ``F → diag(scale) F`` (the density ``D S D``).

    Shape:
        ``(B, C, C, H, W // 2 + 1)`` in ``dtype``.
    """
    from .models.sar import sar_filter

    h, w = check_size(size)
    p0 = levels[0]
    B, C = p0.sigma2.shape
    c = torch.as_tensor(crossover, dtype=torch.float64, device=p0.coef.device).expand(B)
    F = sar_filter(p0, (h, w), dtype, tol)
    if F.dim() == 4:  # a diagonal filter (C = 1, or pca2d's KL planes, rotated back to colour)
        U = torch.eye(C, dtype=F.dtype, device=F.device).expand(B, C, C) if p0.basis is None else p0.basis.to(F.dtype)
        F = U[..., None, None] * F[:, None]
    cmax = float(c.max())
    if cmax > 0 and len(levels) > 1:
        _blend_box(F, levels, (h, w), c, cmax)
    if gains is not None:
        amp = octave_gain(gains.to(c.device), _radial_frequency((h, w), _grid((h, w), c.device)) / dilation).sqrt()
        F.mul_(amp.to(F.real.dtype)[:, None, None])
    if scale is not None:
        F.mul_(scale.to(c.device).to(F.real.dtype)[:, :, None, None, None])
    return F


def _blend_box(F: torch.Tensor, levels, size, c: torch.Tensor, cmax: float) -> None:
    """Overwrite ``F`` in the box ``|f| <= cmax`` by the Cholesky factor of the blended density."""
    h, w = size
    C = F.shape[1]
    grid = _grid((h, w), c.device, cmax)
    # Level 0 on the box: from the filter already built. Level k >= 1 is weighted only below
    # cmax / 2^(k-1) per axis: evaluated on that sub-box alone.
    rho = _weights(len(levels), (h, w), c, grid)
    F0 = F[:, :, :, grid[0][:, None], grid[1][None, :]].to(torch.complex128)
    S = rho[0][:, None, None] * torch.einsum("bikhw,bjkhw->bijhw", F0, F0.conj())
    f1 = torch.fft.fftfreq(h, dtype=torch.float64, device=c.device)[grid[0]].abs()
    f2 = torch.fft.rfftfreq(w, dtype=torch.float64, device=c.device)[grid[1]]
    for k in range(1, len(levels)):
        lim = cmax / 2 ** (k - 1) + 1e-12
        r1, r2 = (f1 <= lim).nonzero().flatten(), (f2 <= lim).nonzero().flatten()
        sub = (grid[0][r1], grid[1][r2])
        Sk = _level_densities(levels[k:k + 1], (h, w), sub, dilation=2 ** k)[0]
        S[:, :, :, r1[:, None], r2[None, :]] += rho[k][:, r1[:, None], r2[None, :]][:, None, None] * Sk
    if int(grid[0][0]) == 0 and int(grid[1][0]) == 0:
        S[..., 0, 0] = torch.eye(C, dtype=S.dtype, device=S.device)  # DC: the mean's, noise dropped
    F[:, :, :, grid[0][:, None], grid[1][None, :]] = _cholesky(S).to(F.dtype)


class MultiscaleModel:
    """Fit and sample a pyramid of factor models.

    Parameters
    ----------
    levels : int
        Pyramid levels (``1``: the single-level factor model).
    factor : {"sar", "car", "gmrf"}
    synthesizer_options : dict, optional
        Passed to each level's synthesizer (e.g. ``{"cache_size": 64}`` for SAR; for the
        coherent mode ``cache_size`` sizes its own filter cache).
    mode : {"coherent", "independent"}, optional
        ``"coherent"``: Gaussian-pyramid SAR levels blended into one field (module docstring;
        SAR only, the default for it); ``"independent"``: the paper's independently synthesized
        Laplacian levels (the default for CAR and GMRF). With ``levels=1`` the coherent mode is
        the single SAR with the per-octave calibration, the independent mode the plain SAR.
    crossover : float, optional
        Coherent mode: a level hands over to the next coarser one below this frequency of its
        own lattice (cycles per pixel, in [0, 0.25]; 0: the finest level alone). Default: chosen
        per image at fit time among :data:`CROSSOVERS` (:func:`fit_blend`).
    calibrate : bool or "octaves"
        Coherent mode. ``True`` (default): one amplitude per plane that makes each plane's
        variance at the training size exactly the image's, the crossover chosen with it
        (:func:`fit_blend_scaled`). ``"octaves"``: first per-octave gains that give the synthesis
        the training image's periodic power in every octave (:func:`fit_blend`; one number per
        octave and image), then the amplitudes (:func:`plane_scale`): the default before the
        levels fitted their own colour and Moisan band factors (worse on real textures with them,
        docs/real_textures.md). ``False``: neither.
    **options
        Passed to each level's estimator (support, method, stabilize, ...). Coherent SAR: the
        finest level is fitted as the single SAR; the coarser ones take :data:`COARSE_OPTIONS`
        (per-component band gains, one Moisan round, supports within 800 B: the model within
        4 kB) under these options. Independent SAR pyramids with ``levels > 1`` fit per-component
        band gains (``band_form="gains"``) unless told otherwise.

    Shape:
        ``fit(x (B, C, H, W)) -> MultiscaleParams``; ``sample(params, (H, W)) -> (B, C, H, W)``.

    Examples
    --------
    >>> m = MultiscaleModel(levels=2, factor="sar", stabilize=True)
    >>> p = m.fit(torch.rand(2, 3, 32, 32))
    >>> m.sample(p, (48, 40), generator=torch.Generator().manual_seed(0)).shape
    torch.Size([2, 3, 48, 40])
    """

    def __init__(self, levels: int = 3, factor: str = "sar", synthesizer_options: dict | None = None,
                 mode: str | None = None, crossover: float | None = None, calibrate: bool = True, **options):
        if not isinstance(levels, int) or levels < 1:
            raise ValueError(f"levels must be a positive int, got {levels!r}")
        if mode is None:
            mode = "coherent" if factor == "sar" else "independent"
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "coherent" and factor != "sar":
            raise ValueError(f"mode='coherent' needs the SAR factor model's spectral density, got factor={factor!r}; "
                             "use mode='independent'")
        if crossover is not None and not 0 <= float(crossover) <= 0.25:
            raise ValueError(f"crossover must be in [0, 0.25] cycles per pixel, got {crossover!r}")
        self.levels = levels
        self.factor = factor
        self.mode = mode
        self.crossover = None if crossover is None else float(crossover)
        if calibrate not in (True, False, "octaves"):
            raise ValueError(f"calibrate must be True, False or 'octaves', got {calibrate!r}")
        self.calibrate = calibrate
        if factor == "sar" and mode == "independent" and levels > 1:  # (4 kB: the comment after CROSSOVERS)
            options = {"band_form": "gains", **options}
        coarse = options
        if factor == "sar" and mode == "coherent":
            coarse = {**COARSE_OPTIONS, **options}
            if "support" in options:
                coarse.pop("support_bytes", None)
        self.models: list[FactorModel] = [factor_model(factor, synthesizer_options, **(coarse if k else options))
                                          for k in range(levels)]
        self.cache_size = int((synthesizer_options or {}).get("cache_size", 8))
        self._cache = FilterCache()

    def fit(self, x: torch.Tensor) -> MultiscaleParams:
        if self.mode == "independent":
            bands = laplacian_pyramid(x, self.levels)
            return MultiscaleParams(tuple(m.fit(b) for m, b in zip(self.models, bands)), self.factor, self.mode)
        bands = gaussian_pyramid(x, self.levels)
        levels = tuple(m.fit(b) for m, b in zip(self.models, bands))
        cands = CROSSOVERS if self.crossover is None else (self.crossover,)
        # The levels' density diagonals at x's size, once: the blend fit uses their traces, the
        # plane scale their blend.
        H, W = x.shape[-2:]
        dens = _level_densities(levels, (H, W), _grid((H, W), levels[0].coef.device), diagonal=True)
        if self.calibrate is True:
            c, a = fit_blend_scaled(levels, x, cands, densities=dens)
            return MultiscaleParams(levels, self.factor, self.mode, c, None, a)
        c, g = fit_blend(levels, x, cands, bool(self.calibrate), densities=dens)
        a = plane_scale(levels, x, c, g, densities=dens) if self.calibrate else None
        return MultiscaleParams(levels, self.factor, self.mode, c, g, a)

    def _check(self, params: MultiscaleParams, skip_levels: int) -> None:
        if not isinstance(params, MultiscaleParams):
            raise TypeError(f"expected MultiscaleParams, got {type(params).__name__}")
        if len(params.levels) != self.levels:
            raise ValueError(f"params have {len(params.levels)} levels, the model {self.levels}")
        if params.factor != self.factor:
            raise ValueError(f"params are for factor {params.factor!r}, the model {self.factor!r}")
        if not 0 <= skip_levels < self.levels:
            raise ValueError(f"skip_levels must be in [0, {self.levels}), got {skip_levels}")

    def filter(self, params: MultiscaleParams, size, skip_levels: int = 0) -> torch.Tensor:
        """The cached coherent synthesis filter of ``params`` at ``size / 2^skip_levels``."""
        return self._filter_entry(params, size, skip_levels)[0]

    def _filter_entry(self, params: MultiscaleParams, size, skip_levels: int = 0) -> tuple:
        """``(filter, its planes' power or None)``, cached together (the power for the random-phase
        draws of a colour filter: :func:`~torchbtf.models.sar.sar_synthesize`)."""
        from .models.sar import _complex_of
        from .models.spectral import plane_power

        levels = params.levels[skip_levels:]
        dtype = _complex_of(levels[0].dtype)
        g = params.gains
        key = (tuple(p.coef.detach().cpu().numpy().tobytes() + p.sigma2.detach().cpu().numpy().tobytes()
                     for p in levels), levels[0].support, tuple(size), params.crossover.cpu().numpy().tobytes(),
               None if g is None else g.cpu().numpy().tobytes(),
               None if params.scale is None else params.scale.cpu().numpy().tobytes(), skip_levels, dtype,
               str(levels[0].device))
        syn = self.models[skip_levels].synthesizer

        def build():
            F = coherent_filter(levels, size, params.crossover, dtype, syn.tol, params.gains, 2 ** skip_levels,
                                params.scale)
            return F, plane_power(F, size[1], rings=True) if F.dim() == 5 else None

        F, power = self._cache.fetch(key, build, self.cache_size)
        # (gated here, as SARSynthesizer's: the cache is keyed by the params only; sar_synthesize
        # uses it for random-phase draws only)
        return F, power if getattr(syn, "match_power", True) else None

    def sample_bands(self, params: MultiscaleParams, size, generator: torch.Generator | None = None,
                     skip_levels: int = 0) -> list[torch.Tensor]:
        """Synthesized Laplacian bands of levels ``skip_levels ..`` at their sizes (finest first).

        Independent mode: the independently drawn bands; coherent mode: the Laplacian pyramid
        of the one synthesized field.
        """
        h, w = check_size(size)
        self._check(params, skip_levels)
        if params.mode == "coherent":
            return laplacian_pyramid(self.sample(params, (h, w), generator, skip_levels), self.levels - skip_levels)
        sizes = level_sizes((h, w), self.levels)
        return [self.models[k].sample(params.levels[k], sizes[k], generator=generator)
                for k in range(skip_levels, self.levels)]

    def sample(self, params: MultiscaleParams, size, generator: torch.Generator | None = None,
               skip_levels: int = 0) -> torch.Tensor:
        """The synthesized texture: ``(B, C, ceil(H / 2^j), ceil(W / 2^j))`` for ``j = skip_levels``."""
        h, w = check_size(size)
        self._check(params, skip_levels)
        if params.mode == "independent":
            return collapse(self.sample_bands(params, (h, w), generator, skip_levels))
        from .models.sar import sar_synthesize

        out = level_sizes((h, w), self.levels)[skip_levels]
        p = params.levels[skip_levels]
        if p.basis is not None:  # the blended filter acts on the colour planes themselves
            p = dataclasses.replace(p, basis=None)
        F, power = self._filter_entry(params, out, skip_levels)
        return sar_synthesize(p, out, generator, filt=F, noise_kind=self.models[skip_levels].synthesizer.noise_kind,
                              power=power)

    def clear_cache(self) -> None:
        self._cache.clear()
        for m in self.models:
            if hasattr(m.synthesizer, "clear_cache"):
                m.synthesizer.clear_cache()
