"""Neighbourhoods (contextual supports) of the Markov random field models.

A support says, for every pair of spectral planes ``(i, j)``, which offsets ``s = (s1, s2)``
(row, column) of plane ``j`` enter the model equation of plane ``i``. Offset ``s`` always
names the neighbour ``Y_{r⊕s}`` (MODEL.md), in every model.
"""
from __future__ import annotations

import json
import math
import operator
from collections.abc import Iterable, Mapping, Sequence

import torch

Offset = tuple[int, int]
Pair = tuple[int, int]
Term = tuple[int, int, Offset]

__all__ = ["Support", "in_half", "is_causal", "select_support"]

MAX_ORDER = 4096  # hierarchical order / nearest count: beyond it a support is a mistake (radius > 130)


def is_causal(s: Offset) -> bool:
    """True for offsets already visited in raster order (``s1 < 0``, or ``s1 == 0 and s2 < 0``)."""
    return s[0] < 0 or (s[0] == 0 and s[1] < 0)


def in_half(s: Offset) -> bool:
    """True for the symmetric half-plane representative (``s1 > 0``, or ``s1 == 0 and s2 > 0``)."""
    return s[0] > 0 or (s[0] == 0 and s[1] > 0)


def _ordered_offsets(radius: int) -> list[Offset]:
    """All non-zero offsets within ``radius``, hierarchical order: by squared length, then (s1, s2)."""
    offs = [(a, b) for a in range(-radius, radius + 1) for b in range(-radius, radius + 1) if (a, b) != (0, 0)]
    offs.sort(key=lambda s: (s[0] ** 2 + s[1] ** 2, s[0], s[1]))
    return offs


def _kind_filter(kind: str):
    if kind == "full":
        return lambda s: True
    if kind == "half":
        return in_half
    if kind == "causal":
        return is_causal
    raise ValueError(f"kind must be 'full', 'half' or 'causal', got {kind!r}")


class Support:
    """A neighbourhood: offsets per plane pair ``(i, j)``.

    Parameters
    ----------
    offsets : mapping
        ``{(i, j): [(s1, s2), ...]}``; plane ``i`` uses plane ``j`` at the listed offsets.
        ``(0, 0)`` is allowed only for ``i != j`` (a plane cannot predict itself).
    planes : int, optional
        Number of spectral planes ``d``; by default one more than the largest plane index.

    Examples
    --------
    >>> s = Support.hierarchical(1, planes=1)
    >>> s.offsets[(0, 0)]
    ((-1, 0), (0, -1), (0, 1), (1, 0))
    >>> Support.from_dict(s.to_dict()) == s
    True
    """

    def __init__(self, offsets: Mapping[Pair, Iterable[Sequence[int]]], planes: int | None = None):
        if not isinstance(offsets, Mapping):
            raise TypeError(f"offsets must be a mapping {{(i, j): [(s1, s2), ...]}}, got {type(offsets).__name__}")
        clean: dict[Pair, tuple[Offset, ...]] = {}
        for key, offs in offsets.items():
            if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, int) and k >= 0 for k in key)):
                raise ValueError(f"plane pair keys must be (i, j) with non-negative ints, got {key!r}")
            lst = []
            for s in offs:
                try:
                    if len(s) != 2:
                        raise TypeError
                    s = (operator.index(s[0]), operator.index(s[1]))  # 0.5 is not an offset: no truncation
                except TypeError:
                    raise ValueError(f"offset must be (s1, s2) with int components, got {s!r} for pair {key}") from None
                if s == (0, 0) and key[0] == key[1]:
                    raise ValueError(f"offset (0, 0) of plane {key[0]} on itself is not a neighbour")
                lst.append(s)
            if len(set(lst)) != len(lst):
                raise ValueError(f"duplicate offsets for pair {key}: {lst}")
            if lst:
                clean[key] = tuple(sorted(lst, key=lambda s: (s[0] ** 2 + s[1] ** 2, s[0], s[1])))
        top = max((max(k) for k in clean), default=-1) + 1
        if planes is None:
            planes = top
        if planes < top or planes < 1:
            raise ValueError(f"planes={planes} but the offsets name plane {top - 1}")
        self.planes = int(planes)
        self.offsets: dict[Pair, tuple[Offset, ...]] = dict(sorted(clean.items()))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def hierarchical(cls, order: int, planes: int = 3, cross: bool = True, kind: str = "full",
                     instantaneous: bool | str = "lower") -> Support:
        """Hierarchical neighbourhood of ``order`` (order 1: 4 nearest, 2: 8, 3: 12, ...).

        ``cross=True`` lets every plane use every other plane at the same offsets and at
        ``(0, 0)`` (3D model); ``cross=False`` gives independent planes. The ``(0, 0)`` cross
        terms: ``instantaneous="lower"`` (default) lets plane ``i`` use planes ``j < i`` only,
        a triangular (Cholesky-like) colour coupling that models any colour covariance and
        keeps a one-sided model one-sided; ``True`` uses every ``j != i`` (a simultaneous
        system: only ML fits it consistently, and it is poorly identified); ``False`` none.
        ``kind`` keeps the ``"full"`` neighbourhood, its symmetric ``"half"`` or its
        ``"causal"`` part (where ``(0, 0)`` cross terms are dropped: they are not in the past).

        A SAR on a ``"half"`` support is a one-sided (causal, in reversed raster order) model:
        ``Σ_t log|det Λ_t| = 0`` and least squares is its exact maximum likelihood. Non-causal
        SARs need a ``"full"`` support.
        """
        if not isinstance(order, int) or not 1 <= order <= MAX_ORDER:
            raise ValueError(f"order must be an int in [1, {MAX_ORDER}], got {order!r}")
        radius = math.isqrt(order * 4) + 2
        offs = _ordered_offsets(radius)
        lengths = sorted({a * a + b * b for a, b in offs})[:order]
        keep = _kind_filter(kind)
        spatial = [s for s in offs if s[0] ** 2 + s[1] ** 2 in lengths and keep(s)]
        return cls._with_cross(spatial, planes, cross, kind, instantaneous)

    @classmethod
    def nearest(cls, n: int, planes: int = 3, cross: bool = True, kind: str = "half",
                instantaneous: bool | str = "lower") -> Support:
        """The first ``n`` offsets of the hierarchical ordering within ``kind``, per plane pair.

        The paper's Table 1 setting "3 neighbours" is ``Support.nearest(3)`` (offsets (0, 1),
        (1, 0), (1, -1)), or ``Support.nearest(3, kind="causal")`` for a causal model.
        """
        if not isinstance(n, int) or not 1 <= n <= MAX_ORDER:
            raise ValueError(f"n must be an int in [1, {MAX_ORDER}], got {n!r}")
        keep = _kind_filter(kind)
        spatial = [s for s in _ordered_offsets(math.isqrt(n) + 3) if keep(s)][:n]
        return cls._with_cross(spatial, planes, cross, kind, instantaneous)

    @classmethod
    def _with_cross(cls, spatial: list[Offset], planes: int, cross: bool, kind: str,
                    instantaneous: bool | str = "lower") -> Support:
        if not isinstance(planes, int) or planes < 1:
            raise ValueError(f"planes must be a positive int, got {planes!r}")
        if instantaneous not in (True, False, "lower"):
            raise ValueError(f"instantaneous must be True, False or 'lower', got {instantaneous!r}")
        offsets: dict[Pair, list[Offset]] = {}
        for i in range(planes):
            for j in range(planes):
                if i == j:
                    offsets[(i, j)] = list(spatial)
                elif cross:
                    inst = kind != "causal" and (instantaneous is True or (instantaneous == "lower" and j < i))
                    offsets[(i, j)] = list(spatial) + ([(0, 0)] if inst else [])
        return cls(offsets, planes)

    @classmethod
    def from_correlation(cls, x: torch.Tensor, budget: int = 3, radius: int = 4, cross: bool = True,
                         kind: str = "full", threshold: float | None = None) -> Support:
        """Select offsets by spatial (cross-)correlation of the zero-mean planes of ``x``.

        For every plane pair the offsets within ``radius`` with the largest ``|ρ|`` are kept,
        at most ``budget`` per pair, and only those with ``|ρ| >= threshold`` when given.
        Correlations are estimated by FFT on the torus, averaged over the batch.

        Shape:
            x: ``(B, C, H, W)`` or ``(C, H, W)``.
        """
        if x.dim() == 3:
            x = x.unsqueeze(0)
        if x.dim() != 4:
            raise ValueError(f"x must be (B, C, H, W) or (C, H, W), got shape {tuple(x.shape)}")
        if not isinstance(budget, int) or budget < 1:
            raise ValueError(f"budget must be a positive int, got {budget!r}")
        if not isinstance(radius, int) or isinstance(radius, bool) or radius < 1:
            raise ValueError(f"radius must be a positive int, got {radius!r}")
        if threshold is not None and not 0 <= threshold <= 1:  # also refuses NaN
            raise ValueError(f"threshold must be in [0, 1] or None, got {threshold!r}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("from_correlation: x contains NaN/Inf values")
        _, C, H, W = x.shape
        if H <= 2 * radius or W <= 2 * radius:
            raise ValueError(f"image {H}x{W} too small for radius {radius}")
        y = x.to(torch.float64)
        y = y - y.mean(dim=(-2, -1), keepdim=True)
        std = y.pow(2).mean(dim=(-2, -1)).sqrt()  # (B, C)
        if (std <= 0).any():
            raise ValueError("from_correlation needs planes with non-zero variance")
        f = torch.fft.rfft2(y)
        # corr[i, j, s] = mean_r Y_i(r) Y_j(r + s): the DFT of Y_j(r+s) is exp(+iωs) Ỹ_j.
        cc = torch.fft.irfft2(f.conj().unsqueeze(2) * f.unsqueeze(1), s=(H, W)) / (H * W)
        cc = cc / (std.unsqueeze(2) * std.unsqueeze(1))[..., None, None]
        cc = cc.mean(0)  # (C, C, H, W)
        keep = _kind_filter(kind)
        cand = [s for s in _ordered_offsets(radius) if keep(s)]
        offsets: dict[Pair, list[Offset]] = {}
        for i in range(C):
            for j in range(C):
                if i != j and not cross:
                    continue
                pool = list(cand) + ([(0, 0)] if i != j and kind != "causal" else [])
                vals = [abs(float(cc[i, j, s[0] % H, s[1] % W])) for s in pool]
                order = sorted(range(len(pool)), key=lambda k: -vals[k])
                chosen = [pool[k] for k in order if threshold is None or vals[k] >= threshold][:budget]
                if chosen:
                    offsets[(i, j)] = chosen
        return cls(offsets, C)

    # ------------------------------------------------------------------ subsets
    def _filtered(self, keep) -> Support:
        return Support({k: [s for s in v if keep(s)] for k, v in self.offsets.items()}, self.planes)

    def causal(self) -> Support:
        """The causal part: offsets with ``s1 < 0`` or ``s1 == 0, s2 < 0`` (no ``(0, 0)`` terms)."""
        return self._filtered(is_causal)

    def symmetric_half(self) -> Support:
        """The symmetric-half representatives: ``s1 > 0`` or ``s1 == 0, s2 > 0``."""
        return self._filtered(in_half)

    def diagonal(self) -> Support:
        """Only the ``(i, i)`` pairs: independent planes."""
        return Support({k: v for k, v in self.offsets.items() if k[0] == k[1]}, self.planes)

    # ------------------------------------------------------------------ views
    @property
    def terms(self) -> list[Term]:
        """Flat list ``[(i, j, s), ...]`` in the order of the coefficient vector."""
        return [(i, j, s) for (i, j), offs in self.offsets.items() for s in offs]

    def terms_of(self, i: int) -> list[tuple[int, Offset]]:
        """The ``(j, s)`` regressors of plane ``i`` (in coefficient order)."""
        return [(j, s) for (a, j), offs in self.offsets.items() if a == i for s in offs]

    @property
    def num_terms(self) -> int:
        return sum(len(v) for v in self.offsets.values())

    @property
    def radius(self) -> int:
        """Largest ``|s1|`` or ``|s2|`` over all offsets."""
        return max((max(abs(a), abs(b)) for offs in self.offsets.values() for a, b in offs), default=0)

    def spatial_offsets(self) -> list[Offset]:
        """The distinct spatial offsets, hierarchical order."""
        out = {s for offs in self.offsets.values() for s in offs}
        return sorted(out, key=lambda s: (s[0] ** 2 + s[1] ** 2, s[0], s[1]))

    # ------------------------------------------------------------------ protocol
    def to_dict(self) -> dict:
        """JSON-serializable form: ``{"planes": d, "offsets": {"i,j": [[s1, s2], ...]}}``."""
        return {"planes": self.planes,
                "offsets": {f"{i},{j}": [list(s) for s in v] for (i, j), v in self.offsets.items()}}

    @classmethod
    def from_dict(cls, d: Mapping) -> Support:
        try:
            offs = {tuple(int(t) for t in k.split(",")): [tuple(s) for s in v] for k, v in d["offsets"].items()}
            return cls(offs, int(d["planes"]))
        except (KeyError, AttributeError, ValueError) as e:
            raise ValueError(f"not a serialized Support: {e}") from e

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, s: str) -> Support:
        return cls.from_dict(json.loads(s))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Support) and self.planes == other.planes and self.offsets == other.offsets

    def __hash__(self) -> int:
        return hash((self.planes, tuple(self.offsets.items())))

    def __len__(self) -> int:
        return self.num_terms

    def __repr__(self) -> str:
        pairs = ", ".join(f"({i},{j}): {list(v)}" for (i, j), v in self.offsets.items())
        return f"Support(planes={self.planes}, terms={self.num_terms}, {{{pairs}}})"


# ---------------------------------------------------------------------------- data-driven selection
def _pooled_autocovariance(x: torch.Tensor, periodize: bool = True, spectrum: torch.Tensor | None = None
                           ) -> torch.Tensor:
    """``Σ_i C_ii(u)`` of the centred (periodic components of the) planes, batch mean, ``(H, W)``.

    ``spectrum``: ``rfft2`` of the (periodic) planes ``x``, already computed (its DC is ignored)."""
    from .models.spectral import periodic_component

    if spectrum is None:
        y = x.to(torch.float64)
        y = y - y.mean(dim=(-2, -1), keepdim=True)
        if periodize:
            y = periodic_component(y)
        f = torch.fft.rfft2(y)
    else:
        f = spectrum
    r = torch.view_as_real(f)
    p = torch.mul(r[..., 0], r[..., 0]).addcmul_(r[..., 1], r[..., 1]).sum(1).mean(0)
    if spectrum is not None:
        p[0, 0] = 0  # centred
    return torch.fft.irfft2(p, s=x.shape[-2:]) / (x.shape[-2] * x.shape[-1])


def _ar_residual(acov: torch.Tensor, offs: list[Offset]) -> float:
    """Residual variance of the least-squares one-plane AR on ``offs`` from an autocovariance."""
    H, W = acov.shape
    o = torch.tensor(offs, dtype=torch.long)
    d = o[None, :, :] - o[:, None, :]
    G = acov[d[..., 0] % H, d[..., 1] % W]
    h = acov[o[:, 0] % H, o[:, 1] % W]
    G = G + 1e-12 * float(acov[0, 0]) * torch.eye(len(offs), dtype=G.dtype)
    try:
        a = torch.linalg.solve(G, h)
    except RuntimeError:
        return math.inf
    return max(float(acov[0, 0] - h @ a), 1e-300)


def select_support(x: torch.Tensor, kind: str = "half", planes: int | None = None, cross: bool = True,
                   instantaneous: bool | str = "lower", max_offsets: int = 24, radius: int | None = None,
                   max_bytes: int | None = None, peaks: int = 8, periodize: bool = True,
                   spectrum: torch.Tensor | None = None) -> Support:
    """A neighbourhood chosen from the data: BIC order selection plus long-lag correlation peaks.

    1. The pooled autocovariance ``Σ_i C_ii(u)`` of the planes' periodic components (no border
       jumps) is computed once by FFT.
    2. Local order: the first ``n`` offsets of the hierarchical ordering within ``kind``, with
       ``n`` minimising the BIC ``N log σ̂²(n) + k n log N`` of a one-plane least-squares AR on
       that autocovariance (``k`` = parameters per offset and plane: the number of planes for
       a ``cross`` support, else 1).
    3. Periodic structure: the ``peaks`` largest local maxima of the autocorrelation beyond
       the local neighbourhood (within ``radius``, correlation above 0.1) are tried in turn,
       each kept if it lowers the BIC: a texture with a period keeps that period's lag.
       Default radius: a quarter of the smaller side, at most 32.

    At most ``max_offsets`` offsets per plane pair, and, with ``max_bytes``, no more than the
    model's stored size allows (float32 coefficients plus this support's JSON).
    ``periodize=False``: ``x`` is already periodic (a torus sample, or a periodic component);
    ``spectrum``: then its ``rfft2``, where the caller has it (complex ``(B, C, H, W // 2 + 1)``).

    Shape:
        x: ``(B, C, H, W)`` or ``(C, H, W)``.

    Examples
    --------
    >>> g = torch.Generator().manual_seed(0)
    >>> r = torch.arange(64.0)
    >>> x = torch.rand(1, 1, 64, 64, generator=g) + torch.cos(r * 2 * math.pi / 8) + torch.cos(r * 2 * math.pi / 16)[:, None]
    >>> (0, 8) in select_support(x, planes=1).offsets[(0, 0)]  # a period of the cosines
    True
    """
    if x.dim() == 3:
        x = x.unsqueeze(0)
    if x.dim() != 4:
        raise ValueError(f"x must be (B, C, H, W) or (C, H, W), got shape {tuple(x.shape)}")
    keep = _kind_filter(kind)
    B, C, H, W = x.shape
    planes = C if planes is None else planes
    if planes != C:
        raise ValueError(f"planes={planes} but x has {C} channels")
    if not isinstance(max_offsets, int) or max_offsets < 1:
        raise ValueError(f"max_offsets must be a positive int, got {max_offsets!r}")
    R = min(min(H, W) // 4, 32) if radius is None else int(radius)
    if R < 1:
        raise ValueError(f"image {H}x{W} is too small to select a support")
    if spectrum is not None and (periodize or spectrum.shape != (B, C, H, W // 2 + 1)):
        raise ValueError(f"spectrum {tuple(spectrum.shape)} must be the rfft2 of the periodic planes "
                         f"{(B, C, H, W)} (periodize=False)")
    acov = _pooled_autocovariance(x, periodize, spectrum)
    if not float(acov[0, 0]) > 0:
        raise ValueError("select_support: the planes are constant (zero variance), nothing to select from")
    N = H * W * B
    k = planes if cross and planes > 1 else 1

    def bic(offs):
        return N * math.log(_ar_residual(acov, offs)) + k * len(offs) * math.log(N)

    pairs = planes * planes if cross else planes
    inst = 0 if not cross or kind == "causal" or instantaneous is False else \
        (planes * (planes - 1) // (2 if instantaneous == "lower" else 1))
    base = len(Support._with_cross([(0, 1)], planes, cross, kind, instantaneous).to_json()) - 6 * pairs

    def nbytes(offs):  # 4 bytes per coefficient + the JSON: the same as building the Support
        per = sum(len(str(a)) + len(str(b)) + 6 for a, b in offs)  # "[a, b], " per offset
        return 4 * (pairs * len(offs) + inst) + base + pairs * (per - 2)

    def fits(offs):
        return len(offs) <= max_offsets and (max_bytes is None or nbytes(offs) <= max_bytes)

    local = [s for s in _ordered_offsets(math.isqrt(max_offsets) + 3) if keep(s)]
    local = [s for s in local if max(abs(s[0]), abs(s[1])) <= R]
    best, best_bic = local[:1], bic(local[:1])
    n, cap = 1, max(1, max_offsets - min(peaks, max_offsets // 4))  # leave room for peaks
    while n < len(local):
        n = n + 1 if n < 6 else int(n * 1.25) + 1
        cand = local[:n]
        if n > cap or not fits(cand):
            break
        b = bic(cand)
        if b < best_bic:
            best, best_bic = cand, b
    # Long-lag peaks of the autocorrelation: strict local maxima over their 3×3 neighbours,
    # beyond the local neighbourhood and within the radius, in the kind's half (vectorised).
    rho = acov / acov[0, 0]
    reach = max(max(abs(s[0]), abs(s[1])) for s in best)
    u = torch.arange(-R, R + 1)
    u1, u2 = u[:, None].expand(-1, len(u)), u[None, :].expand(len(u), -1)
    # The lags within R + 1 (torus-wrapped), then each lag's largest of its 8 neighbours.
    v = torch.arange(-R - 1, R + 2)
    ext = rho[(v % H)[:, None], (v % W)[None, :]]
    n = 2 * R + 1
    nb = torch.stack([ext[1 + a:1 + a + n, 1 + b:1 + b + n] for a in (-1, 0, 1) for b in (-1, 0, 1)
                      if (a, b) != (0, 0)]).amax(0)
    win = ext[1:-1, 1:-1]
    ok = (win > nb) & (win >= 0.1) & (torch.maximum(u1.abs(), u2.abs()) > reach)
    if kind == "half":
        ok &= (u1 > 0) | ((u1 == 0) & (u2 > 0))
    elif kind == "causal":
        ok &= (u1 < 0) | ((u1 == 0) & (u2 < 0))
    vals = torch.where(ok, win, torch.full_like(win, -math.inf)).flatten()
    top = torch.topk(vals, min(peaks, int(ok.sum()))).indices.tolist() if bool(ok.any()) else []
    for i in top:
        cand = best + [(int(u1.flatten()[i]), int(u2.flatten()[i]))]
        if not fits(cand):
            break
        b = bic(cand)
        if b < best_bic:
            best, best_bic = cand, b
    out = Support._with_cross(list(best), planes, cross, kind, instantaneous)
    while max_bytes is not None and len(best) > 1 and 4 * out.num_terms + len(out.to_json()) > max_bytes:
        best = best[:-1]  # (the estimate above is exact; this only guards it)
        out = Support._with_cross(list(best), planes, cross, kind, instantaneous)
    return out
