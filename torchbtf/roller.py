"""The image roller (Haindl & Hatka): a double-toroidal patch that tiles without visible seams.

:class:`Roller` finds, in a stack of registered images (range map plus BTF textures), the window
whose opposite edges match best, cuts the two overlaps by minimum-error boundaries, and repeats the
resulting tile to any size. The same patch and the same cuts apply to every channel and every image
of a stack (or of another stack of the same height and width), so a range map and its textures
stay registered.

The construction, for a patch of ``h x w`` pixels and an overlap of ``o`` pixels:

1. Window search. A window of ``(h + o) x (w + o)`` pixels at ``(r0, c0)`` has a column overlap
   (its first ``o`` columns against the ``o`` columns that follow column ``w``) and a row overlap
   (first ``o`` rows against the ``o`` rows that follow row ``h``). Its *overlap error* is the
   mean squared difference of both overlaps over all standardised planes (each plane of the stack
   scaled to zero mean and unit variance, so a range map counts as much as an image), divided by 2:
   about ``1 - correlation``, 0 for a perfect match, about 1 for unrelated content. Every position
   and every patch size in the search range is scored with integral images (one per candidate
   width and height); large images are searched on a box-filtered coarse copy first, then refined
   at full resolution around the coarse optimum.
2. Column seam. In the column overlap, a minimum-error path (dynamic programming, one column per
   row, steps of at most one pixel, closed over the ``h`` rows so that it also wraps vertically)
   separates the pixels taken from the window's continuation (left of the path, which continue
   the previous tile) from those of the window's own first columns (right of the path).
3. Row seam. The same for the row overlap of the column-seamed ``(h + o) x w`` strip, with a path
   closed over the ``w`` columns.

The tile is then periodic in both directions ("double toroidal"): with hard cuts (``feather=0``,
the default) every pixel of the tiled output is a pixel of the input, and two neighbouring output
pixels are neighbours in the input except across the two cut paths. Everything reduces to two
``(h, w)`` index maps into the input (``source_rows``, ``source_cols``), so tiling any stack is a
single gather. ``feather > 0`` replaces each hard cut by a linear cross-fade of that many pixels
centred on the minimum-error path (the DP then minimises the mean mismatch over the fade band);
a tile pixel is then a weighted sum of up to 4 input pixels (``sources``, ``weights``). Fading
hides the jump of a poor match, but blends two unrelated textures into a locally smoother band:
on textures without a good match, the seam ratio drops below 1 (blur) instead of rising above 1.

Seam quality (:meth:`Roller.seam_statistic`, :func:`seam_ratio`): the mean squared gradient across
seams (neighbour pairs that are not neighbours in the input), divided by the mean squared gradient
of the same direction between true neighbours (the interior). 1 means the seams are as smooth as
the texture itself. :func:`boundary_gradient_ratio` is the same statistic on a fixed grid of tile
boundaries, for any tiled image.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = ["Roller", "boundary_gradient_ratio", "cyclic_min_path", "seam_ratio"]


def _as_stack(stack: torch.Tensor, name: str = "stack") -> tuple[torch.Tensor, bool]:
    """``(N, C, H, W)`` view of a stack; ``(C, H, W)`` is promoted. Returns (stack, was_3d)."""
    if not isinstance(stack, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(stack).__name__}")
    if stack.dim() == 3:
        return stack.unsqueeze(0), True
    if stack.dim() != 4:
        raise ValueError(f"{name} must have shape (N, C, H, W) or (C, H, W), got {tuple(stack.shape)}")
    if stack.numel() == 0:
        raise ValueError(f"{name} is empty: {tuple(stack.shape)}")
    return stack, False


def _standardise(stack: torch.Tensor) -> torch.Tensor:
    """``(K, H, W)`` float32 planes with zero mean and unit variance (constant planes stay 0)."""
    x = stack.reshape(-1, *stack.shape[-2:]).to(torch.float32)
    x = x - x.mean(dim=(1, 2), keepdim=True)
    std = x.std(dim=(1, 2), keepdim=True)
    return x / torch.where(std > 0, std, torch.ones_like(std))


def _integral(d: torch.Tensor) -> torch.Tensor:
    """Zero-padded 2D cumulative sum (float64) over the last two dims: ``S[..., i, j] = sum d[..., :i, :j]``."""
    s = d.to(torch.float64).cumsum(-2).cumsum(-1)
    return F.pad(s, (1, 0, 1, 0))


def cyclic_min_path(err: torch.Tensor) -> torch.Tensor:
    """Minimum-cost closed path through an ``(n, m)`` cost strip, one column per row.

    The path visits one column per row, moves by at most one column between consecutive rows,
    and is closed: its last and first columns also differ by at most one (so the seam wraps on a
    torus of ``n`` rows). Exact: one dynamic programme per start column, all run at once.

    Parameters
    ----------
    err : torch.Tensor
        ``(n, m)`` non-negative costs.

    Returns
    -------
    torch.Tensor
        ``(n,)`` long column indices in ``[0, m)``.

    Shape:
        ``(n, m) -> (n,)``.

    Example
    -------
    >>> e = torch.ones(4, 3); e[:, 1] = 0
    >>> cyclic_min_path(e).tolist()
    [1, 1, 1, 1]
    """
    if not isinstance(err, torch.Tensor) or err.dim() != 2 or min(err.shape) < 1:
        raise ValueError(f"err must be a non-empty (n, m) tensor, got {getattr(err, 'shape', err)}")
    n, m = err.shape
    e = err.to(torch.float64)
    inf = torch.tensor(math.inf, dtype=torch.float64, device=e.device)
    cost = torch.full((m, m), math.inf, dtype=torch.float64, device=e.device)  # [start, column]
    idx = torch.arange(m, device=e.device)
    cost[idx, idx] = e[0]
    back = torch.zeros((n, m, m), dtype=torch.int8, device=e.device)
    pad = inf.expand(m, 1)
    for i in range(1, n):
        cand = torch.stack([torch.cat([pad, cost[:, :-1]], 1), cost, torch.cat([cost[:, 1:], pad], 1)])
        best, arg = cand.min(dim=0)
        back[i] = (arg - 1).to(torch.int8)  # -1: came from the left column, 0: same, +1: right
        cost = best + e[i][None, :]
    closed = (idx[None, :] - idx[:, None]).abs() <= 1
    flat = torch.where(closed, cost, inf).argmin()
    start, col = int(flat // m), int(flat % m)
    path = torch.empty(n, dtype=torch.long)
    for i in range(n - 1, -1, -1):
        path[i] = col
        col += int(back[i, start, col])
    return path.to(e.device)


def _band_cost(err: torch.Tensor, feather: int) -> torch.Tensor:
    """Cost of putting the seam before column ``c`` of an ``(n, o)`` strip with a ramp of ``feather`` px.

    Hard cut: the mismatch of the first pixel after the seam. Feathered: the mean mismatch over
    the blended pixels ``c - feather/2 .. c + feather/2 - 1``; positions whose ramp would leave the
    strip are forbidden (infinite cost).
    """
    if feather == 0:
        return err
    o = err.shape[1]
    half = feather // 2
    cs = torch.nn.functional.pad(err.cumsum(1), (1, 0))
    c = torch.arange(o, device=err.device)
    lo, hi = (c - half).clamp(0, o), (c - half + feather).clamp(0, o)
    cost = (cs[:, hi] - cs[:, lo]) / feather
    ok = (c - half >= 0) & (c - half + feather <= o)
    return torch.where(ok[None, :], cost, torch.full_like(cost, math.inf))


def _ramp(cut: torch.Tensor, length: int, o: int, feather: int) -> torch.Tensor:
    """``(n, length)`` weight of the continuation strip: 1 before the seam, 0 after, linear ramp between."""
    j = torch.arange(length, device=cut.device, dtype=torch.float64)[None, :]
    c = cut.to(torch.float64)[:, None]
    if feather == 0:
        a = (j < c).to(torch.float64)
    else:
        half = feather // 2
        # Ramp over the pixels c - half .. c - half + feather - 1 (inside the overlap, by _band_cost).
        a = ((c - half + feather - 0.5 - j) / feather).clamp(0.0, 1.0)
    return torch.where(j < o, a, torch.zeros_like(a))


def _grad_pairs(x: torch.Tensor):
    """Squared differences of right and down neighbours, averaged over planes: ``(H, W-1), (H-1, W)``."""
    gx = (x[..., :, 1:] - x[..., :, :-1]).pow(2).reshape(-1, x.shape[-2], x.shape[-1] - 1).mean(0)
    gy = (x[..., 1:, :] - x[..., :-1, :]).pow(2).reshape(-1, x.shape[-2] - 1, x.shape[-1]).mean(0)
    return gx, gy


def _ratio(gx, gy, seam_x, seam_y) -> float:
    """Mean over seam pairs of ``g^2 / interior mean of the same direction``."""
    parts, count = [], 0
    for g, s in ((gx, seam_x), (gy, seam_y)):
        if bool(s.any()):
            inner = g[~s]
            if inner.numel() == 0:
                raise ValueError("no interior neighbour pairs to compare the seams with")
            ref = inner.mean().clamp_min(1e-300)
            parts.append((g[s] / ref).sum())
            count += int(s.sum())
    if count == 0:
        raise ValueError("the image has no seam pairs")
    return float(torch.stack(parts).sum() / count)


def seam_ratio(
    image: torch.Tensor, source_rows: torch.Tensor, source_cols: torch.Tensor, input_size: Sequence[int],
    wrap: bool = False, pure: torch.Tensor | None = None,
) -> float:
    """Seam gradient energy over interior gradient energy, from the source index maps.

    A pair of horizontally (vertically) neighbouring output pixels is a *seam pair* unless their
    sources are horizontal (vertical) neighbours in the input, modulo the input size if ``wrap``.
    The statistic is the mean, over seam pairs, of the squared difference (averaged over planes)
    divided by the mean squared difference of interior pairs of the same direction.

    Parameters
    ----------
    image : torch.Tensor
        ``(..., H, W)`` output values (e.g. standardised planes).
    source_rows, source_cols : torch.Tensor
        ``(H, W)`` long: the input pixel each output pixel was copied from.
    input_size : (int, int)
        Height and width of the input.
    wrap : bool
        The input is toroidal (neighbours wrap around its edges).
    pure : torch.Tensor, optional
        ``(H, W)`` bool, False for output pixels blended from several inputs (feathered seams):
        every pair touching one is a seam pair.

    Returns
    -------
    float

    Shape:
        ``image (..., H, W)``, ``source_rows / source_cols (H, W)``.

    Example
    -------
    >>> r, c = torch.meshgrid(torch.arange(8) % 4, torch.arange(8) % 4, indexing="ij")
    >>> img = torch.sin(r + 2.0 * c).to(torch.float32)
    >>> round(seam_ratio(img, r, c, (4, 4), wrap=True), 6)  # periodic input: no seam pairs at all
    Traceback (most recent call last):
    ...
    ValueError: the image has no seam pairs
    """
    hi, wi = int(input_size[0]), int(input_size[1])
    if source_rows.shape != image.shape[-2:] or source_cols.shape != image.shape[-2:]:
        raise ValueError(
            f"index maps {tuple(source_rows.shape)} / {tuple(source_cols.shape)} do not match the image "
            f"{tuple(image.shape[-2:])}"
        )
    sr, sc = source_rows, source_cols

    def nxt(a, n):
        return (a + 1) % n if wrap else a + 1

    seam_x = ~((sr[:, 1:] == sr[:, :-1]) & (sc[:, 1:] == nxt(sc[:, :-1], wi)))
    seam_y = ~((sc[1:, :] == sc[:-1, :]) & (sr[1:, :] == nxt(sr[:-1, :], hi)))
    if pure is not None:
        if pure.shape != image.shape[-2:]:
            raise ValueError(f"pure {tuple(pure.shape)} does not match the image {tuple(image.shape[-2:])}")
        seam_x = seam_x | ~(pure[:, 1:] & pure[:, :-1])
        seam_y = seam_y | ~(pure[1:, :] & pure[:-1, :])
    gx, gy = _grad_pairs(image.to(torch.float64))
    return _ratio(gx, gy, seam_x, seam_y)


def boundary_gradient_ratio(image: torch.Tensor, period: Sequence[int]) -> float:
    """Gradient energy across a fixed grid of tile boundaries over that of the interior.

    Boundaries lie between columns ``k * period[1] - 1`` and ``k * period[1]`` (and the same for
    rows); every other neighbour pair is interior. Same normalisation as :func:`seam_ratio`.
    Use it on any tiled image, e.g. naive repetition of a non-periodic texture (large ratio) or
    the roller's output with ``period = (h, w)`` of its tile.

    Parameters
    ----------
    image : torch.Tensor
        ``(..., H, W)`` values.
    period : (int, int)
        Tile height and width.

    Returns
    -------
    float

    Shape:
        ``(..., H, W)``.

    Example
    -------
    >>> t = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> boundary_gradient_ratio(t.repeat(1, 2, 2), (16, 16)) > 0
    True
    """
    if not isinstance(image, torch.Tensor) or image.dim() < 2:
        raise ValueError(f"image must be a tensor (..., H, W), got {getattr(image, 'shape', image)}")
    ph, pw = int(period[0]), int(period[1])
    if ph < 1 or pw < 1:
        raise ValueError(f"period must be positive, got {period}")
    h, w = image.shape[-2:]
    cols = torch.arange(1, w, device=image.device)
    rows = torch.arange(1, h, device=image.device)
    seam_x = (cols % pw == 0)[None, :].expand(h, w - 1)
    seam_y = (rows % ph == 0)[:, None].expand(h - 1, w)
    gx, gy = _grad_pairs(image.to(torch.float64))
    return _ratio(gx, gy, seam_x, seam_y)


class Roller:
    """Find a double-toroidal patch in a stack and tile it to any size (module docstring).

    Parameters
    ----------
    overlap : float or int
        Overlap width: a fraction of ``min(H, W)`` when a float in ``(0, 0.5)``, else pixels
        (``>= 1``). Default 0.125.
    min_size : float or (int, int)
        Smallest patch: a fraction of ``(H, W)`` (float) or pixels ``(h, w)``. Default 0.5.
    max_size : (int, int), optional
        Largest patch in pixels; default the largest window that fits (``H - o``, ``W - o``; with
        ``wrap``, ``H`` and ``W``).
    feather : float or int
        Width of the cross-fade across each cut: a fraction of the overlap (float in ``[0, 1]``) or
        pixels (int); default 0, a hard minimum-error cut.
    wrap : bool
        The input is itself toroidal (e.g. a synthetic sample): windows may wrap around its edges.
    coarse_max : int
        Images larger than this (largest side) are searched first at a box-filtered resolution of
        about this size, then refined at full resolution.
    max_candidates : int
        At most this many patch heights (and widths) are scored at the coarse level; the rest of
        the range is reached by the full-resolution refinement around the best one.

    Attributes (after :meth:`fit`)
    ------------------------------
    box : (int, int, int, int)
        ``(r0, c0, h, w)``: window origin and tile size.
    overlap_px : int
        Overlap width in pixels.
    error : float
        Overlap error of the chosen window (about ``1 - correlation`` of the overlaps).
    cut_cols : torch.Tensor
        ``(h,)`` the column seam: in row ``i`` of the tile, columns ``< cut_cols[i]`` come from the
        window's continuation (columns ``w ..``).
    cut_rows : torch.Tensor
        ``(w,)`` the row seam, likewise for rows.
    mask_cols : torch.Tensor
        ``(h, o)`` bool, True where the tile's first ``o`` columns come from the continuation.
    mask_rows : torch.Tensor
        ``(o, w)`` bool, likewise for the first ``o`` rows.
    source_rows, source_cols : torch.Tensor
        ``(h, w)`` long: the input pixel each tile pixel is copied from (the dominant one when
        feathered).
    sources, weights : (torch.Tensor, torch.Tensor), torch.Tensor
        ``(S, h, w)`` source rows and columns and ``(S, h, w)`` weights (sum 1) of every tile pixel,
        ``S <= 4``.
    pure : torch.Tensor
        ``(h, w)`` bool, True where a tile pixel is a single input pixel.
    feather_px : int
        Cross-fade width in pixels.
    input_size : (int, int)
        ``(H, W)`` of the fitted stack.

    Shape:
        ``fit(stack (N, C, H, W) or (C, H, W))``; ``tile(size) -> (N, C, size_h, size_w)`` (or
        ``(C, ...)``).

    Example
    -------
    >>> g = torch.Generator().manual_seed(0)
    >>> r, c = torch.meshgrid(torch.arange(64.), torch.arange(80.), indexing="ij")
    >>> tex = torch.sin(2 * math.pi * (r / 21 + c / 17))[None] + 0.01 * torch.randn(1, 64, 80, generator=g)
    >>> roll = Roller(overlap=8).fit(tex)
    >>> roll.tile((101, 203)).shape
    torch.Size([1, 101, 203])
    >>> roll.error < 0.05
    True
    """

    def __init__(
        self,
        overlap: float = 0.125,
        min_size: float | Sequence[int] = 0.5,
        max_size: Sequence[int] | None = None,
        *,
        feather: float = 0,
        wrap: bool = False,
        coarse_max: int = 192,
        max_candidates: int = 48,
    ) -> None:
        if isinstance(overlap, bool) or not isinstance(overlap, (int, float)):
            raise TypeError(f"overlap must be a float fraction or an int of pixels, got {overlap!r}")
        if isinstance(overlap, float) and not 0.0 < overlap < 0.5:
            raise ValueError(f"a fractional overlap must be in (0, 0.5), got {overlap}")
        if isinstance(overlap, int) and overlap < 1:
            raise ValueError(f"overlap in pixels must be >= 1, got {overlap}")
        if isinstance(min_size, float):
            if not 0.0 < min_size <= 1.0:
                raise ValueError(f"a fractional min_size must be in (0, 1], got {min_size}")
        elif len(min_size) != 2 or min(int(v) for v in min_size) < 2:
            raise ValueError(f"min_size must be a fraction or (h, w) pixels >= 2, got {min_size}")
        if max_size is not None and (len(max_size) != 2 or min(int(v) for v in max_size) < 2):
            raise ValueError(f"max_size must be (h, w) pixels >= 2, got {max_size}")
        if isinstance(feather, bool) or not isinstance(feather, (int, float)):
            raise TypeError(f"feather must be a float fraction of the overlap or an int of pixels, got {feather!r}")
        if (isinstance(feather, float) and not 0.0 <= feather <= 1.0) or (isinstance(feather, int) and feather < 0):
            raise ValueError(f"feather must be a fraction in [0, 1] or pixels >= 0, got {feather}")
        if coarse_max < 16 or max_candidates < 2:
            raise ValueError(f"need coarse_max >= 16 and max_candidates >= 2, got {coarse_max}, {max_candidates}")
        self.overlap = overlap
        self.min_size = min_size
        self.max_size = max_size
        self.feather = feather
        self.wrap = bool(wrap)
        self.coarse_max = int(coarse_max)
        self.max_candidates = int(max_candidates)
        self._stack: torch.Tensor | None = None

    # ------------------------------------------------------------------ fitting
    def _ranges(self, hh: int, ww: int) -> tuple[int, tuple[int, int], tuple[int, int]]:
        o = round(self.overlap * min(hh, ww)) if isinstance(self.overlap, float) else int(self.overlap)
        o = max(o, 1)
        if isinstance(self.min_size, float):
            lo = (max(2, math.ceil(self.min_size * hh)), max(2, math.ceil(self.min_size * ww)))
        else:
            lo = (int(self.min_size[0]), int(self.min_size[1]))
        cap = (hh, ww) if self.wrap else (hh - o, ww - o)
        hi = cap if self.max_size is None else (min(cap[0], int(self.max_size[0])), min(cap[1], int(self.max_size[1])))
        lo = (min(lo[0], hi[0]), min(lo[1], hi[1]))
        if o > lo[0] or o > lo[1]:
            raise ValueError(f"overlap {o} px is larger than the smallest patch {lo}; lower overlap or raise min_size")
        if hi[0] < 2 or hi[1] < 2:
            raise ValueError(f"input {hh}x{ww} is too small for an overlap of {o} px")
        return o, (lo[0], hi[0]), (lo[1], hi[1])

    def fit(self, stack: torch.Tensor) -> Roller:
        """Choose the patch and the seams for ``stack`` (all its images and channels jointly).

        Parameters
        ----------
        stack : torch.Tensor
            ``(N, C, H, W)`` or ``(C, H, W)`` registered images (e.g. the range map and a few
            BTF images; fit on a subset and :meth:`tile` every other image with the same result).

        Returns
        -------
        Roller
            ``self``, with the attributes listed in the class docstring.

        Shape:
            ``(N, C, H, W)`` or ``(C, H, W)``.
        """
        x, _ = _as_stack(stack)
        if not x.is_floating_point():
            x = x.to(torch.float32)
        if not torch.isfinite(x).all():
            raise ValueError("stack contains NaN/Inf values")
        hh, ww = x.shape[-2:]
        if min(hh, ww) < 4:
            raise ValueError(f"stack must be at least 4x4, got {hh}x{ww}")
        o, hr, wr = self._ranges(hh, ww)
        feats = _standardise(x)

        # Coarse search on a box-filtered copy, then refinement at full resolution.
        f = max(1, math.ceil(max(hh, ww) / self.coarse_max))
        if f > 1:
            coarse = F.avg_pool2d(feats[None], f)[0]
            oc = max(1, round(o / f))
            hrc = (math.ceil(hr[0] / f), max(math.ceil(hr[0] / f), hr[1] // f))
            wrc = (math.ceil(wr[0] / f), max(math.ceil(wr[0] / f), wr[1] // f))
            if not self.wrap:
                hrc = (min(hrc[0], coarse.shape[1] - oc), min(hrc[1], coarse.shape[1] - oc))
                wrc = (min(wrc[0], coarse.shape[2] - oc), min(wrc[1], coarse.shape[2] - oc))
        else:
            coarse, oc, hrc, wrc = feats, o, hr, wr
        sh = max(1, math.ceil((hrc[1] - hrc[0] + 1) / self.max_candidates))
        sw = max(1, math.ceil((wrc[1] - wrc[0] + 1) / self.max_candidates))
        hs = list(range(hrc[0], hrc[1] + 1, sh))
        ws = list(range(wrc[0], wrc[1] + 1, sw))
        hc, wc = coarse.shape[1:]
        r0, c0, h, w, err = _search(coarse, oc, hs, ws, (0, hc - 1), (0, wc - 1), self.wrap)
        if f > 1 or sh > 1 or sw > 1:
            rad_h, rad_w = f * sh, f * sw
            hs = [v for v in range(f * h - rad_h, f * h + rad_h + 1) if hr[0] <= v <= hr[1]]
            ws = [v for v in range(f * w - rad_w, f * w + rad_w + 1) if wr[0] <= v <= wr[1]]
            rr = (max(0, f * r0 - f), min(hh - 1, f * r0 + f))
            cr = (max(0, f * c0 - f), min(ww - 1, f * c0 + f))
            r0, c0, h, w, err = _search(feats, o, hs, ws, rr, cr, self.wrap)

        b = round(self.feather * o) if isinstance(self.feather, float) else int(self.feather)
        if b > o:
            raise ValueError(f"feather {b} px is wider than the overlap {o} px")
        self.overlap_px = o
        self.feather_px = b
        self.box = (r0, c0, h, w)
        self.error = err
        self.input_size = (hh, ww)
        self._cut(feats)
        self._stack = stack
        return self

    def _cut(self, feats: torch.Tensor) -> None:
        """Seams of the chosen window (steps 2 and 3 of the module docstring) and the source maps."""
        r0, c0, h, w = self.box
        o, b = self.overlap_px, self.feather_px
        hh, ww = self.input_size
        dev = feats.device
        rows = torch.arange(r0, r0 + h + o, device=dev)
        cols = torch.arange(c0, c0 + w + o, device=dev)
        if self.wrap:
            rows, cols = rows % hh, cols % ww
        win = feats[:, rows][:, :, cols].to(torch.float64)  # (K, h+o, w+o)

        # Column seam, closed over h rows: rows i < o of the strip come back as rows h + i.
        e = (win[:, :, :o] - win[:, :, w:w + o]).pow(2).mean(0)  # (h+o, o)
        e_cyc = e[:h].clone()
        e_cyc[:o] += e[h:h + o]
        cut_c = cyclic_min_path(_band_cost(e_cyc, b))  # (h,)
        alpha = _ramp(cut_c[torch.arange(h + o, device=dev) % h], w, o, b)  # (h+o, w) weight of col j + w
        j = torch.arange(w, device=dev).expand(h + o, w)
        x_cols = torch.stack([j, torch.where(j < o, j + w, j)])  # (2, h+o, w): window columns mixed in the strip
        x_wts = torch.stack([1 - alpha, alpha])
        strip = (win[:, :, :w] * x_wts[0] + torch.cat([win[:, :, w:], win[:, :, :w - o]], 2) * x_wts[1])

        # Row seam, closed over the w columns of the (already periodic) strip.
        e2 = (strip[:, :o, :] - strip[:, h:h + o, :]).pow(2).mean(0)  # (o, w)
        cut_r = cyclic_min_path(_band_cost(e2.T.contiguous(), b))  # (w,)
        beta = _ramp(cut_r, h, o, b).T  # (h, w) weight of strip row i + h
        i = torch.arange(h, device=dev)[:, None].expand(h, w)
        src_r, src_c, wts = [], [], []
        for rr, wr in ((i, 1 - beta), (torch.where(i < o, i + h, i), beta)):
            for s in range(2):
                src_r.append(rr)
                src_c.append(torch.gather(x_cols[s], 0, rr))
                wts.append(wr * torch.gather(x_wts[s], 0, rr))
        src_r, src_c, wts = (torch.stack(t) for t in (src_r, src_c, wts))  # (4, h, w)
        src_r, src_c = r0 + src_r, c0 + src_c
        if self.wrap:
            src_r, src_c = src_r % hh, src_c % ww
        keep = wts.reshape(4, -1).amax(1) > 0  # drop sources no pixel uses (hard cuts: 2 of 4)
        self.cut_cols, self.cut_rows = cut_c, cut_r
        self.mask_cols = alpha[:h, :o] > 0.5
        self.mask_rows = beta[:o, :] > 0.5
        self.sources = (src_r[keep], src_c[keep])
        self.weights = wts[keep].to(torch.float32)
        dom = wts.argmax(0, keepdim=True)
        self.source_rows = torch.gather(src_r, 0, dom)[0]
        self.source_cols = torch.gather(src_c, 0, dom)[0]
        self.pure = wts.amax(0) >= 1 - 1e-12

    # ------------------------------------------------------------------ tiling
    def _check_fitted(self) -> None:
        if not hasattr(self, "source_rows"):
            raise RuntimeError("Roller is not fitted: call fit(stack) first")

    def _tile_index(self, size, offset) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(size, int):
            size = (size, size)
        if len(size) != 2:
            raise ValueError(f"size must be an int or (height, width), got {size}")
        sh, sw = (int(v) for v in size)
        if sh < 1 or sw < 1:
            raise ValueError(f"size must be positive, got {size}")
        _, _, h, w = self.box
        dev = self.source_rows.device
        ri = (torch.arange(sh, device=dev) + int(offset[0])) % h
        ci = (torch.arange(sw, device=dev) + int(offset[1])) % w
        return ri[:, None], ci[None, :]

    def indices(self, size: int | Sequence[int], offset: Sequence[int] = (0, 0)) -> tuple[torch.Tensor, torch.Tensor]:
        """Input pixel ``(rows, cols)``, each ``(size_h, size_w)``, that dominates each output pixel.

        With ``feather=0`` every output pixel is exactly that input pixel. ``offset`` shifts the
        output on the tile's torus (``out[i, j] = tile[(i + dr) % h, (j + dc) % w]``).

        Shape:
            ``-> (size_h, size_w), (size_h, size_w)``.
        """
        self._check_fitted()
        ri, ci = self._tile_index(size, offset)
        return self.source_rows[ri, ci], self.source_cols[ri, ci]

    def tile(
        self, size: int | Sequence[int], stack: torch.Tensor | None = None, offset: Sequence[int] = (0, 0)
    ) -> torch.Tensor:
        """Enlarge a stack to ``size`` by repeating the fitted tile (any size, not only multiples).

        Parameters
        ----------
        size : int or (int, int)
            Output height and width.
        stack : torch.Tensor, optional
            ``(N, C, H, W)`` or ``(C, H, W)`` with the fitted ``H x W``; default the fitted stack.
            Integer stacks (e.g. uint8 sRGB) are blended in float32 and rounded back.
        offset : (int, int)
            Phase of the tiling on the tile's torus.

        Returns
        -------
        torch.Tensor
            ``(N, C, size_h, size_w)`` (or ``(C, ...)`` for a 3-D stack), dtype of ``stack``.

        Shape:
            ``(N, C, H, W) -> (N, C, size_h, size_w)``.

        Example
        -------
        >>> x = torch.rand(2, 3, 40, 40, generator=torch.Generator().manual_seed(1))
        >>> Roller(overlap=6).fit(x).tile((57, 91)).shape
        torch.Size([2, 3, 57, 91])
        """
        self._check_fitted()
        src = self._stack if stack is None else stack
        x, was3 = _as_stack(src)
        if tuple(x.shape[-2:]) != self.input_size:
            raise ValueError(f"stack is {tuple(x.shape[-2:])}, the roller was fitted on {self.input_size}")
        ri, ci = self._tile_index(size, offset)
        dev = x.device
        if self.pure.all():
            out = x[..., self.source_rows.to(dev)[ri, ci], self.source_cols.to(dev)[ri, ci]]
        else:
            # Feathered seams: a weighted sum of the (at most 4) sources of every pixel.
            acc_dtype = x.dtype if x.is_floating_point() and x.dtype != torch.float16 else torch.float32
            out = torch.zeros(*x.shape[:-2], ri.shape[0], ci.shape[1], dtype=acc_dtype, device=dev)
            srow, scol = self.sources
            for k in range(self.weights.shape[0]):
                wk = self.weights[k].to(dev, acc_dtype)[ri, ci]
                out += wk * x[..., srow[k].to(dev)[ri, ci], scol[k].to(dev)[ri, ci]].to(acc_dtype)
            if not x.is_floating_point():
                info = torch.iinfo(x.dtype)
                out = out.round_().clamp_(info.min, info.max)
            out = out.to(x.dtype)
        return out[0] if was3 else out

    def seam_statistic(self, size: int | Sequence[int] | None = None, stack: torch.Tensor | None = None) -> float:
        """Seam-to-interior gradient energy ratio (:func:`seam_ratio`) of a tiled output.

        Parameters
        ----------
        size : int or (int, int), optional
            Output size; default two tiles by two tiles plus one pixel (every seam kind present).
        stack : torch.Tensor, optional
            Stack to tile (default the fitted one); planes are standardised as in the fit.

        Returns
        -------
        float
            About 1 for invisible seams, larger for visible ones.
        """
        self._check_fitted()
        _, _, h, w = self.box
        if size is None:
            size = (2 * h + 1, 2 * w + 1)
        src = self._stack if stack is None else stack
        x, _ = _as_stack(src)
        if not x.is_floating_point():
            x = x.to(torch.float32)
        out = self.tile(size, _standardise(x).reshape(x.shape))
        ri, ci = self._tile_index(size, (0, 0))
        sr, sc = self.indices(size)
        return seam_ratio(out, sr, sc, self.input_size, self.wrap, pure=self.pure[ri, ci])

    def __repr__(self) -> str:
        fitted = f", box={self.box}, error={self.error:.4g}" if hasattr(self, "box") else ""
        return f"Roller(overlap={self.overlap!r}, min_size={self.min_size!r}, wrap={self.wrap}{fitted})"


def _search(
    feats: torch.Tensor, o: int, hs: list[int], ws: list[int], r_range: tuple[int, int],
    c_range: tuple[int, int], wrap: bool,
) -> tuple[int, int, int, int, float]:
    """Best window ``(r0, c0, h, w, error)`` over sizes ``hs x ws`` and origins in the ranges.

    Overlap errors of all windows come from integral images of the squared differences between
    the image and its shift by each candidate width (column overlap) or height (row overlap).
    """
    k, hh, ww = feats.shape
    if not hs or not ws:
        raise ValueError("no patch size in the search range")
    hmax, wmax = max(hs), max(ws)
    r_lo, r_hi = r_range
    c_lo, c_hi = c_range
    if not wrap:
        r_hi, c_hi = min(r_hi, hh - min(hs) - o), min(c_hi, ww - min(ws) - o)
    else:
        r_hi, c_hi = min(r_hi, hh - 1), min(c_hi, ww - 1)
    if r_hi < r_lo or c_hi < c_lo:
        raise ValueError("no window position in the search range")
    # Crop (wrapping if toroidal) the region every candidate window lies in.
    rows = torch.arange(r_lo, r_hi + hmax + o, device=feats.device)
    cols = torch.arange(c_lo, c_hi + wmax + o, device=feats.device)
    if wrap:
        rows, cols = rows % hh, cols % ww
    else:
        rows, cols = rows[rows < hh], cols[cols < ww]
    reg = feats[:, rows][:, :, cols]
    nr, nc = reg.shape[1:]
    pr = torch.arange(0, r_hi - r_lo + 1, device=feats.device)  # origins, region coordinates
    pc = torch.arange(0, c_hi - c_lo + 1, device=feats.device)
    hs_t = torch.tensor(hs, device=feats.device)

    # Row-overlap integral images for every height, padded to a common shape: (nh, nr+1, nc+1).
    sr = torch.zeros(len(hs), nr + 1, nc + 1, dtype=torch.float64, device=feats.device)
    for a, h in enumerate(hs):
        if h < nr:
            d = (reg[:, : nr - h] - reg[:, h:]).pow(2).sum(0)
            sr[a, : nr - h + 1] = _integral(d)
    best = (math.inf, 0, 0, 0, 0)
    hb = hs_t[:, None, None]
    r_a = pr[None, :, None]
    c_a = pc[None, None, :]
    for w in ws:
        if w >= nc:
            continue
        sc = _integral((reg[:, :, : nc - w] - reg[:, :, w:]).pow(2).sum(0))  # (nr+1, nc-w+1)
        # Validity: the window (h+o) x (w+o) must fit in the region.
        ok = (r_a + hb + o <= nr) & (c_a + w + o <= nc)
        rb = (r_a + hb + o).clamp(max=nr)
        cb = (c_a + o).clamp(max=nc - w)
        ca = c_a.clamp(max=nc - w)
        box_c = sc[rb, cb] - sc[r_a, cb] - sc[rb, ca] + sc[r_a, ca]
        a_idx = torch.arange(len(hs), device=feats.device)[:, None, None]
        rr = (r_a + o).clamp(max=nr)
        cc = (c_a + w + o).clamp(max=nc)
        box_r = sr[a_idx, rr, cc] - sr[a_idx, r_a, cc] - sr[a_idx, rr, c_a] + sr[a_idx, r_a, c_a]
        err = (box_c / ((hb + o) * o) + box_r / (o * (w + o))) / (4.0 * k)
        err = torch.where(ok, err, torch.full_like(err, math.inf))
        flat = int(err.argmin())
        val = float(err.reshape(-1)[flat])
        if val < best[0]:
            a, rem = divmod(flat, err.shape[1] * err.shape[2])
            ri, ci = divmod(rem, err.shape[2])
            best = (val, r_lo + ri, c_lo + ci, hs[a], w)
    if not math.isfinite(best[0]):
        raise ValueError("no window of the requested sizes fits the input")
    err, r0, c0, h, w = best
    return r0, c0, h, w, err
