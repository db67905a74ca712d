"""The stationary region of a factor model: where its coefficients define a valid random field.

A SAR (or CAR) model with coefficients ``a`` is a stationary field iff its symbol
``Λ_a(ω) = I − Σ_s A_s exp(+i ω·s)`` is non-singular at every frequency; a GMRF iff its
spectral denominator ``1 − 2 Σ_s a_s cos(ω·s)`` is positive everywhere. The estimators use
the *stationary region*: the connected component of ``{a : det Λ_a(ω) ≠ 0 for all ω}`` that
contains ``a = 0`` (white noise, ``det = 1``). A fit that lies beyond a zero of ``det Λ`` (the
LS bias of a two-sided support can put it there) can have a finite likelihood on the data's
frequency grid and still be no field of the model.

Membership is decided along segments. Along ``a + c (b − a)``, ``c ∈ [0, 1]``, the determinant
at each frequency is a continuous curve that starts at a known non-zero value; ``b`` lies in
the component of ``a`` iff the curve never passes through 0. :meth:`StationaryRegion.segment`
samples it at ``K`` values of ``c`` on an *oversampled* frequency grid (:func:`check_grid`:
finer than the data's grid, so zeros between the data's frequencies are seen) and accepts the
segment iff, at every frequency, the chord between consecutive samples stays ``tol`` away from
0 (between close samples the determinant moves along a nearly straight line; where it is
affine in ``c``, e.g. one plane or the GMRF denominator, the test is exact in ``c``); a chord
that passes close to 0 is refined by halving the interval (a near miss, or a crossing).
A start is checked on the
segment from ``0``; an optimiser step on the segment from the current iterate, so that every
iterate stays in the component of ``0``, not only in the star-shaped part of it.

The margin to the boundary reported by the estimators is ``min_ω |det Λ(ω)|`` on the check
grid (:meth:`StationaryRegion.margin`).
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = ["StationaryRegion", "check_grid", "min_abs"]


def _abs2(d: torch.Tensor) -> torch.Tensor:
    """``|d|²`` elementwise (for complex input several times faster than ``abs()``, a hypot)."""
    return d.real * d.real + d.imag * d.imag if d.is_complex() else d * d


def min_abs(d: torch.Tensor) -> torch.Tensor:
    """``min |d|`` over all but the first dim, ``(B,)`` float64 (from ``|d|²``: no hypot per element)."""
    if d.is_complex():
        return _abs2(d).flatten(1).amin(1).sqrt().to(torch.float64)
    return d.abs().flatten(1).amin(1).to(torch.float64)


# Elements per batch chunk of the grid-wide passes of the winding test (cache-sized).
_CHUNK = 1 << 17


def check_grid(size: tuple[int, int] | None = None, radius: int = 1, factor: int = 2,
               min_n: int = 64, max_n: int = 512) -> tuple[int, int]:
    """The oversampled frequency grid on which membership of the region is checked.

    Each axis gets ``factor`` times the data's length (so the data's own frequencies are part
    of the grid), at least ``min_n`` and ``16·radius`` points (the determinant is a
    trigonometric polynomial whose wiggles scale with the support radius), at most ``max_n``
    (or ``16·radius`` if larger): beyond that the grid is far denser than the polynomial's
    wiggles.

    Examples
    --------
    >>> check_grid((100, 40))
    (200, 80)
    >>> check_grid((800, 800))
    (512, 512)
    """
    lo = max(min_n, 16 * max(radius, 1))
    hi = max(max_n, lo)
    if size is None:
        return lo, lo
    return tuple(int(min(hi, max(lo, factor * int(n)))) for n in size)  # type: ignore[return-value]


def _turns(v: torch.Tensor, dim: int, wrap: bool, both: bool = False) -> tuple[torch.Tensor, ...]:
    """Quadrant turns of the polygons ``v[0] → v[1] → …`` along ``dim`` (``wrap``: closed by ``v[n − 1] → v[0]``).

    Returns ``(turns, resolved)`` reduced over ``dim``: the sum of the steps' quadrant changes
    (±1 each, anticlockwise positive; quadrants half-open, ``Re ≥ 0, Im ≥ 0`` the first) and
    whether every step turns by less than π/2 (``Re(v[k + 1] conj v[k]) > 0``). A step of less
    than π/2 crosses at most one axis, so on a closed, resolved polygon the turns are 4 times its
    winding number about 0 (the steps' phase angles summed over 2π), from compares and int8
    arithmetic only (no atan2). ``both``: also the turns of the conjugated, reversed polygon
    ``conj v[n − 1] → … → conj v[0]`` (the half layout's second half row):
    ``(turns, mirrored turns, resolved)``.
    """
    n = v.shape[dim]
    a, b = v.real, v.imag
    if wrap:
        dot = torch.mul(a, torch.roll(a, -1, dim)).addcmul_(b, torch.roll(b, -1, dim))
    else:
        dot = torch.mul(a.narrow(dim, 0, n - 1), a.narrow(dim, 1, n - 1))
        dot.addcmul_(b.narrow(dim, 0, n - 1), b.narrow(dim, 1, n - 1))
    resolved = (dot > 0).all(dim)
    re_neg = a < 0

    def turns(im_low):  # quadrant 0..3 anticlockwise, then the wrapped steps (q1 − q0 + 1) mod 4 − 1
        q = im_low.to(torch.int8) * 2 + (re_neg ^ im_low).to(torch.int8)
        q1 = torch.roll(q, -1, dim) if wrap else q.narrow(dim, 1, n - 1)
        q0 = q if wrap else q.narrow(dim, 0, n - 1)
        return ((q1 - q0 + 1) & 3).sum(dim) - q0.shape[dim]

    if both:  # conj v: Im < 0 where Im v > 0; the reversed polygon's steps are the negated ones
        return turns(b < 0), -turns(b > 0), resolved
    return turns(b < 0), resolved


class StationaryRegion:
    """Membership, margin and shrinking for one model's stationary region.

    Parameters
    ----------
    det : callable
        ``coef (B, T) -> (B, ...)``: the determinant of the model's symbol (complex or real)
        at every frequency of the check grid, for a batch of coefficient vectors. ``det(0)``
        must be 1 (or at least non-zero): ``a = 0`` is the white-noise model.
    tol : float
        Smallest ``|det|`` accepted on a path into the region.
    det_along : callable, optional
        ``coef -> (c (B,) -> det(c · coef))``: a closed form along rays from 0, if the model
        has one (faster shrinking); by default ``det`` of the scaled coefficients.
    grid : tuple, optional
        The check grid ``(H, W)`` ``det`` evaluates on.
    layout : {None, "full", "half"}
        How ``det``'s last two dims lie on the frequency torus: the full ``H × W`` grid, or
        torch's rfft half grid ``H × (W // 2 + 1)`` (Hermitian symmetry). With a layout, a
        complex determinant must also wind 0 times around 0 along every grid row and column
        (:meth:`_winding_ok`): this sees zeros that passed *between* the grid's points.
    degree : int, optional
        The determinant is a polynomial of this degree in ``c`` along every line
        ``a + c·b`` of coefficient space, at every frequency (``C`` for a ``C``-plane model
        whose symbol is affine in the coefficients). Rays are then evaluated from ``degree + 1``
        determinants and per-frequency Horner sums (:meth:`_ray`) instead of one ``det`` call
        per point.
    window : callable, optional
        ``coef (B, T) -> (B, n1, n2)``: the real coefficients of ``det`` as a trigonometric
        polynomial (lag 0 in the middle), with ``degree``. Gives :meth:`step` a certificate
        from the windows alone (no grid evaluation) for steps that are short against the margin.
    evaluate : callable, optional
        ``windows (B, n1, n2) -> (B, ...)``: such polynomials on the check grid (what ``det``
        returns for the window of ``coef``). Gives :meth:`step` its per-frequency certificate.

    Examples
    --------
    >>> import torch
    >>> w = torch.linspace(0, 2 * torch.pi, 65)[:-1]
    >>> region = StationaryRegion(lambda a: 1 - 2 * a[:, :1] * torch.cos(w), tol=1e-7)  # AR(±1)
    >>> region.contains(torch.tensor([[0.4], [0.6]])).tolist()
    [True, False]
    >>> round(float(region.shrink(torch.tensor([[1.0]]))), 3)
    0.5
    """

    def __init__(self, det: Callable[[torch.Tensor], torch.Tensor], tol: float,
                 det_along: Callable[[torch.Tensor], Callable[[torch.Tensor], torch.Tensor]] | None = None,
                 grid: tuple[int, int] | None = None, layout: str | None = None, degree: int | None = None,
                 window: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 evaluate: Callable[[torch.Tensor], torch.Tensor] | None = None):
        if layout not in (None, "full", "half"):
            raise ValueError(f"layout must be None, 'full' or 'half', got {layout!r}")
        if layout == "half" and grid is None:
            raise ValueError("layout='half' needs the grid size (H, W)")
        self.det = det
        self.tol = float(tol)
        self.det_along = det_along
        self.grid = grid
        self.layout = layout
        if degree is not None and (not isinstance(degree, int) or degree < 1):
            raise ValueError(f"degree must be a positive int, got {degree!r}")
        if window is not None and degree is None:
            raise ValueError("a determinant window needs its degree")
        self.degree = degree
        self.window = window
        self.evaluate = evaluate if window is not None else None

    def _line(self, start: torch.Tensor, step: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """``c (B,) ↦ det(start + c · step)`` by Horner sums of the per-frequency polynomial.

        Its ``degree + 1`` coefficients are interpolated from the determinants at
        ``c = 0, 1/D, …, 1`` (one batched ``det`` call), so every further point costs a few
        elementwise products instead of a ``det`` evaluation. Interpolation amplifies rounding
        by at most ``‖V⁻¹‖ ≈ 30`` (D = 3): far below any tolerance.
        """
        D = self.degree
        B, T = start.shape
        s64, d64 = start.to(torch.float64), step.to(torch.float64)
        nodes = torch.arange(D + 1, dtype=torch.float64, device=start.device) / D
        pts = (s64[None] + nodes[:, None, None] * d64[None]).reshape((D + 1) * B, T)
        vals = self.det(pts.to(start.dtype))
        vals = vals.reshape(D + 1, B, *vals.shape[1:])
        vinv = torch.linalg.inv(nodes[:, None] ** torch.arange(D + 1, dtype=torch.float64, device=start.device))
        vinv = vinv.to(vals.dtype)
        coefs = [torch.tensordot(vinv[k], vals, dims=1) for k in range(D + 1)]  # (B, ...) each
        shape = (B,) + (1,) * (vals.dim() - 2)

        def at(c: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
            q = coefs if idx is None else [v[idx] for v in coefs]
            c = c.to(torch.float64).view(-1, *shape[1:]).to(vals.dtype)
            v = q[D] * c  # (in place from here: several times faster for complex grids)
            v += q[D - 1]
            for qk in reversed(q[:D - 1]):
                v *= c
                v += qk
            return v
        return at

    def _ray(self, coef: torch.Tensor) -> Callable[..., torch.Tensor]:
        """``c (B,) ↦ det(c · coef)``: the model's closed form in ``c`` if it has one.

        Every ray also takes ``idx``: ``c`` is then for those batch entries only (the chord
        refinement works on the entries that need it).
        """
        if self.det_along is not None:
            along, B = self.det_along(coef), coef.shape[0]

            def at(c: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
                if idx is None:
                    return along(c)
                full = torch.zeros(B, dtype=c.dtype, device=c.device)
                full[idx] = c
                return along(full)[idx]
            return at
        if self.degree is not None and self.degree <= 4:
            return self._line(torch.zeros_like(coef), coef)
        c64 = coef.to(torch.float64)
        return lambda c, idx=None: self.det(((c64 if idx is None else c64[idx]) * c[:, None]).to(coef.dtype))

    def margin(self, coef: torch.Tensor) -> torch.Tensor:
        """``min_ω |det Λ(ω)|`` on the check grid, ``(B,)`` float64."""
        return min_abs(self.det(coef))

    @staticmethod
    def _interval(d0: torch.Tensor, d1: torch.Tensor, tol: float) -> torch.Tensor:
        """Whether the chord ``d0 → d1`` stays ``tol`` away from 0 at every frequency, ``(B,)``.

        Between two close samples the determinant moves along (nearly) a straight line: it
        crosses 0 iff the chord passes through it. Exact where ``det`` is affine in the path
        parameter (one plane, a diagonal support per plane, the GMRF denominator: a real
        determinant that changes sign has distance 0); for 3D models the samples must be
        close enough for the chord to follow the curve.
        """
        if not d0.is_complex():
            dist2 = torch.where(d0 * d1 <= 0, torch.zeros_like(d1), torch.minimum(d0 * d0, d1 * d1))
            return dist2.flatten(1).amin(1) >= tol * tol
        # Screens: the chord keeps ≥ |d0| − |v| from 0 (v = d1 − d0), and, where d0 and d1 are
        # at most 90° apart, ≥ min(|d0|, |d1|)/√2; the projection only where both fail (near
        # the zeros). On contiguous real and imaginary parts, in place: a few passes.
        x0, y0, x1, y1 = d0.real.contiguous(), d0.imag.contiguous(), d1.real.contiguous(), d1.imag.contiguous()
        a0 = x0 * x0
        a0.addcmul_(y0, y0)
        a1 = x1 * x1
        a1.addcmul_(y1, y1)
        dot = x0 * x1
        dot.addcmul_(y0, y1)
        vv = a0 + a1
        vv.add_(dot, alpha=-2)  # |d1 − d0|²
        clear = (a0 >= 4 * vv) & (a0 >= 4 * tol * tol)
        clear |= (dot >= 0) & (torch.minimum(a0, a1) >= 2 * tol * tol)
        if bool(clear.all()):
            return torch.ones(d0.shape[0], dtype=torch.bool, device=d0.device)
        # The projection from these sums (|d0 + t v|² = a0 − 2t·num + t²|v|²), trusted where it
        # is clear of tol² by more than its cancellation error; the rest exactly, point by point.
        num = a0 - dot
        t = (num / vv.clamp_min(1e-300)).clamp_(0, 1)
        dist2 = a0 - t * (2 * num - t * vv)
        clear |= dist2 >= 4 * tol * tol + 1e-13 * (a0 + a1)
        if bool(clear.all()):
            return torch.ones(d0.shape[0], dtype=torch.bool, device=d0.device)
        hard = ~clear
        h0, hv = d0[hard], d1[hard] - d0[hard]
        num = -(h0.real * hv.real + h0.imag * hv.imag)
        t = (num / (hv.real * hv.real + hv.imag * hv.imag).clamp_min(1e-300)).clamp(0, 1)
        px, py = h0.real + t * hv.real, h0.imag + t * hv.imag
        clear[hard] = (px * px + py * py) >= tol * tol
        return clear.flatten(1).all(1)

    def _path_ok(self, ray, c0: torch.Tensor, c1: torch.Tensor, d0: torch.Tensor, d1: torch.Tensor,
                 tol: float, depth: int = 4, idx: torch.Tensor | None = None) -> torch.Tensor:
        """Whether the path ``c0 → c1`` is valid, ``(B,)``: the chord test, refined by halving.

        A chord that passes within ``tol`` of 0 while both ends are farther may be a curve
        that bends past 0 (a near miss): the interval is halved, up to ``depth`` times, until
        every piece's chord is clear (valid) or some sample has ``|det| < tol`` (invalid);
        still unresolved at the last level, it counts as invalid. Only the entries that need
        it are refined (``idx``: their rows of the ray's batch).
        """
        ok = self._interval(d0, d1, tol)
        if depth == 0 or bool(ok.all()):
            return ok
        ends = (min_abs(d0) >= tol) & (min_abs(d1) >= tol)
        need = ~ok & ends
        if not bool(need.any()):
            return ok
        sub = need.nonzero().flatten()
        rows = sub if idx is None else idx[sub]
        c0s, c1s, d0s, d1s = c0[sub], c1[sub], d0[sub], d1[sub]
        mid = 0.5 * (c0s + c1s)
        dm = ray(mid, rows)
        both = (self._path_ok(ray, c0s, mid, d0s, dm, tol, depth - 1, rows)
                & self._path_ok(ray, mid, c1s, dm, d1s, tol, depth - 1, rows))
        out = ok.clone()
        out[sub] = both
        return out

    def real_points_positive(self, d: torch.Tensor) -> torch.Tensor:
        """``det > 0`` at the self-conjugate frequencies ``ω ∈ {0, π}²`` of the grid, ``(B,)``."""
        d = d.reshape(d.shape[0], *d.shape[-2:])
        H, W = self.grid if self.grid is not None else d.shape[-2:]
        rows = [0] + ([H // 2] if H % 2 == 0 and H > 1 else [])
        cols = [0] + ([d.shape[-1] - 1 if self.layout == "half" else W // 2] if W % 2 == 0 and W > 1 else [])
        v = d[:, rows][:, :, cols]
        return (v.real > 0).flatten(1).all(1)

    def _winding_ok(self, d: torch.Tensor, strict: bool = False) -> torch.Tensor:
        """Zero winding number of ``det`` along every grid row and column, ``(B,)`` bool.

        A zero of a complex determinant that crosses the torus between grid points leaves
        no small value on the grid, but changes the winding number of the loops that pass
        beside it (the winding is constant on a component of the region and 0 at ``a = 0``).
        Only loops the grid resolves (phase steps below π/2) are counted; ``strict``: an
        unresolved loop fails (e.g. a real determinant that changes sign between points).
        A loop whose values all lie in one open half-plane through 0 winds 0 times, resolved
        or not: only the other loops need phases (:meth:`_half_plane_loops`).
        """
        B = d.shape[0]
        if self.layout is None or not d.is_complex():
            return torch.ones(B, dtype=torch.bool, device=d.device)
        d = d.reshape(B, *d.shape[-2:])
        if strict:
            return self._winding_ok_exact(d, strict)
        cols_ok, rows_ok = self._half_plane_loops(d)
        out = cols_ok.all(-1) & rows_ok.all(-1)
        hard = (~out).nonzero().flatten()
        if hard.numel() == 1:  # one image: the phases of its other loops only
            b = int(hard)
            out[b] = bool(self._winding_ok_exact(d[b:b + 1], False, (~cols_ok[b]).nonzero().flatten(),
                                                 (~rows_ok[b]).nonzero().flatten()))
        elif hard.numel():  # a batch: all loops of those images at once
            out[hard] = self._winding_ok_exact(d[hard], False)
        return out

    def _half_plane_loops(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Which grid loops of ``d (B, H, W')`` lie in the half-plane facing their first value.

        Column loops (along dim −2) start at row 0; a full row of the half layout is row ``r``
        of the half grid and the conjugate of row ``−r``: its values face ``d[r, 0]`` iff those
        of row ``−r`` face ``d[−r, 0] = conj d[r, 0]``, so both half rows must pass.
        Returns ``(B, W')`` for the columns and ``(B, H)`` for the rows.
        """
        def faces(ref: torch.Tensor) -> torch.Tensor:
            return (d.real * ref.real + d.imag * ref.imag) > 0

        cols = faces(d[:, :1]).all(-2)
        rows = faces(d[:, :, :1]).all(-1)
        if self.layout == "half":
            H = d.shape[-2]
            rows = rows & rows[:, (-torch.arange(H, device=d.device)) % H]
        return cols, rows

    def _winding_ok_exact(self, d: torch.Tensor, strict: bool, cols: torch.Tensor | None = None,
                          rows_idx: torch.Tensor | None = None) -> torch.Tensor:
        """The winding test from the loops' quadrant turns (:func:`_turns`), on the given column
        and row loops only (default all)."""
        B = d.shape[0]
        per = max(1, _CHUNK // max(1, d[0].numel()))
        if B > per:  # a few images at a time: the passes stay in cache (2.5x at 20 × 512²)
            return torch.cat([self._winding_ok_exact(d[i:i + per], strict, cols, rows_idx) for i in range(0, B, per)])

        def count(turns: torch.Tensor, resolved: torch.Tensor) -> torch.Tensor:
            # A loop whose phase jumps by π/2 or more between neighbours is not resolved by the
            # grid (it passes a near-zero: the chord test's business): its count is not used.
            n = turns.abs() // 4
            return torch.where(resolved, n, torch.ones_like(n) if strict else torch.zeros_like(n)).amax(-1)

        cl = d if cols is None else d[:, :, cols]
        ok_cols = count(*_turns(cl, -2, wrap=True)) == 0 if cl.shape[-1] else torch.ones(B, dtype=torch.bool,
                                                                                        device=d.device)
        if self.layout != "half":
            rl = d if rows_idx is None else d[:, rows_idx]
            return ok_cols & ((count(*_turns(rl, -1, wrap=True)) == 0) if rl.shape[1] else True)
        # A full row r of the half layout is half row r, then the conjugate of half row −r reversed
        # (its turns: _turns' mirrored ones of half row −r), joined by two steps: d[r, Wr−1] →
        # conj d[−r, Wr−1] and, at the wrap, conj d[−r, 0] → d[r, 0]. For even W both join a
        # Hermitian column's value to itself (up to rounding: a value just above or just below an
        # axis must be counted on one side throughout, so the joins are counted too); for odd W
        # the first is a real step between the halves.
        H, Wr = d.shape[-2], d.shape[-1]
        rows = torch.arange(H, device=d.device) if rows_idx is None else rows_idx
        neg = (-rows) % H
        if Wr > 1:
            fwd, back, res = _turns(d, -1, wrap=False, both=True)  # (B, H): every half row
            tot, ok = fwd[:, rows] + back[:, neg], res[:, rows] & res[:, neg]
        else:
            tot = torch.zeros(B, rows.numel(), dtype=torch.long, device=d.device)
            ok = torch.ones(B, rows.numel(), dtype=torch.bool, device=d.device)
        last, first = d[:, :, -1], d[:, :, 0]
        for a, b in ((last[:, rows], last[:, neg].conj()), (first[:, neg].conj(), first[:, rows])):
            j, rj = _turns(torch.stack([a, b], -1), -1, wrap=False)
            tot, ok = tot + j, ok & rj
        return ok_cols & ((count(tot, ok) == 0) if rows.numel() else True)

    def segment(self, start: torch.Tensor, end: torch.Tensor, samples: int = 2,
                det_start: torch.Tensor | None = None, det_end: torch.Tensor | None = None) -> torch.Tensor:
        """The margin along the segment ``start → end``, ``(B,)``: −1 where it may cross a zero.

        ``min |det|`` over the points ``c = 1/K, …, 1`` (``K = samples``) and the grid, or −1
        for a batch entry whose path is not valid at the region's tolerance (see
        :meth:`_interval`: the chords between consecutive samples). ``det_start``,
        ``det_end``: ``det(start)``, ``det(end)`` if already known.
        """
        s64, step = start.to(torch.float64), (end - start).to(torch.float64)

        def ray(c: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
            if idx is None:
                return self.det((s64 + step * c[:, None]).to(start.dtype))
            return self.det((s64[idx] + step[idx] * c[:, None]).to(start.dtype))

        B = start.shape[0]
        prev = self.det(start) if det_start is None else det_start
        out = torch.full((B,), torch.inf, dtype=torch.float64, device=start.device)
        ok = torch.ones(B, dtype=torch.bool, device=start.device)
        for k in range(1, samples + 1):
            if k == samples and det_end is not None:
                cur = det_end
            else:
                cur = ray(torch.full((B,), k / samples, dtype=torch.float64, device=start.device))
            c0 = torch.full((B,), (k - 1) / samples, dtype=torch.float64, device=start.device)
            ok &= self._path_ok(ray, c0, torch.full_like(c0, k / samples), prev, cur, self.tol)
            if k == samples:
                ok &= self._winding_ok(cur)
            out = torch.minimum(out, min_abs(cur))
            prev = cur
        return torch.where(ok, out, torch.full_like(out, -1.0))

    def _step_windows(self, start: torch.Tensor, end: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The determinant window along ``start → end`` as a polynomial in c: ``(D + 1, B, n1, n2)``.

        Interpolated from the windows at ``c = 0, 1/D, …, 1``; also returns a bound on the
        interpolation's rounding, ``(B,)``, and the window at ``end``.
        """
        B, T = start.shape
        D = self.degree
        s64, d64 = start.to(torch.float64), (end - start).to(torch.float64)
        nodes = torch.arange(D + 1, dtype=torch.float64, device=start.device) / D
        win = self.window((s64[None] + nodes[:, None, None] * d64[None]).reshape((D + 1) * B, T))
        win = win.to(torch.float64).reshape(D + 1, B, *win.shape[-2:])
        vinv = torch.linalg.inv(nodes[:, None] ** torch.arange(D + 1, dtype=torch.float64, device=start.device))
        return torch.tensordot(vinv, win, dims=1), 1e-12 * win.abs().sum((0, 2, 3)), win[D]

    def step_bound(self, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
        """``max_{ω, c ∈ [0, 1]} |det(start + c (end − start)) − det(start)|`` bounded above, ``(B,)``.

        With the determinant window (``window``) of degree D along the segment,
        ``W(c) = Σ_k c^k P_k`` (interpolated from D + 1 windows); the bound is
        ``Σ_{k ≥ 1} ‖P_k‖₁``, valid at every frequency, on the grid or between its points.
        Infinite without a window.
        """
        if self.window is None:
            return torch.full((start.shape[0],), math.inf, dtype=torch.float64, device=start.device)
        P, err, _ = self._step_windows(start, end)
        return P[1:].abs().sum((0, 2, 3)) + err

    def step(self, start: torch.Tensor, end: torch.Tensor, threshold: torch.Tensor,
             det_start: torch.Tensor | None = None, margin_start: torch.Tensor | None = None, samples: int = 2
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Whether an optimiser step ``start → end`` stays in the region with ``segment ≥ threshold``.

        The decision of ``segment(start, end, samples) >= threshold`` (``threshold ≥ tol``),
        cheaper where the step is short against the margin. With the determinant window of
        degree D along the step, ``det_ω(c) = d_0(ω) + Σ_{k≥1} c^k q_k(ω)``: where
        ``|d_0(ω)| − Σ_k |q_k(ω)| ≥ threshold`` at every frequency (first tried with the
        window's ℓ1 norms, ``margin(start) −`` :meth:`step_bound`, then on the grid with
        ``evaluate``), every point of the segment has ``|det| ≥ threshold``, each ``det(ω)``
        moves inside a disc around its start value that keeps ``threshold`` away from 0 (so
        every chord test passes) and only the end point's winding numbers are checked;
        otherwise :meth:`segment` decides. Returns ``(ok (B,), det(end), margin(end))``.
        """
        B = start.shape[0]
        thr = torch.as_tensor(threshold, dtype=torch.float64, device=start.device).expand(B)
        if det_start is None:
            det_start = self.det(start)
        if margin_start is None:
            margin_start = min_abs(det_start)
        sure = torch.zeros(B, dtype=torch.bool, device=start.device)
        if self.window is not None:
            P, err, w_end = self._step_windows(start, end)
            sure = (margin_start.to(torch.float64) - P[1:].abs().sum((0, 2, 3)) - err) >= thr
        # det(end) from the window already at hand where the region can evaluate windows
        d_end = self.det(end) if self.evaluate is None else self.evaluate(w_end)
        m_end = min_abs(d_end)
        if self.evaluate is not None and not bool(sure.all()):
            idx = (~sure).nonzero().flatten()
            D = P.shape[0] - 1
            q = self.evaluate(P[1:, idx].reshape(D * idx.numel(), *P.shape[-2:]))
            q = q.reshape(D, idx.numel(), *q.shape[1:])
            room = _abs2(det_start[idx])  # |d_0| − Σ_k |q_k|, in place
            room.sqrt_()
            for k in range(D):
                room -= _abs2(q[k]).sqrt_()
            lb = room.flatten(1).amin(1) - err[idx]
            sure[idx] = lb >= thr[idx]
        ok = torch.zeros(B, dtype=torch.bool, device=start.device)
        if bool(sure.any()):
            ok[sure] = self._winding_ok(d_end[sure])
        rest = ~sure
        if bool(rest.any()):
            seg = self.segment(start[rest], end[rest], samples, det_start=det_start[rest], det_end=d_end[rest])
            ok[rest] = seg >= thr[rest]
        return ok, d_end, m_end

    def contains(self, coef: torch.Tensor, samples: int = 16, tol: float | None = None) -> torch.Tensor:
        """Whether each coefficient vector is in the region, ``(B,)`` bool.

        In: the segment from 0 is valid (:meth:`segment`'s test along the ray), or the point
        itself passes the tests a point of the component of 0 must pass: ``|det| ≥ tol`` on the
        grid, winding number 0 along every resolved grid loop and ``det > 0`` at the
        frequencies where it is real (``ω ∈ {0, π}²``: it cannot change sign there without
        passing 0) for complex determinants with a ``layout``, ``det ≥ tol`` everywhere for
        real ones. The second test accepts fits whose straight path from 0 passes a zero pair
        that has vanished again.

        Where the point test exists (real determinants, complex ones with a ``layout``) the
        path test cannot accept a point the point test rejects: its last sample is the point,
        whose chord end ``|det| < tol``, winding number or real value of the wrong sign (reached
        from ``det(0) = 1`` through 0: a chord through 0) fails it too. So the path is only
        walked for regions without a point test.
        """
        tol = self.tol if tol is None else float(tol)
        d = self.det(coef)
        end = self._point_ok(d, tol)
        if bool(end.all()) or self.layout is not None or not d.is_complex():
            return end
        return end | (self.shrink(coef, tol, samples, steps=0) >= 1)

    def shrink_into(self, coef: torch.Tensor, samples: int = 16, steps: int = 24, tol: float | None = None
                    ) -> torch.Tensor:
        """1 where :meth:`contains` accepts ``coef``, elsewhere :meth:`shrink`'s factor, ``(B,)`` float64.

        The same decisions as ``contains`` then ``shrink`` on the entries outside, with the
        ray's samples checked once (``contains`` shrinks with ``steps=0`` to test the path).
        """
        tol = self.tol if tol is None else float(tol)
        end = self._point_ok(self.det(coef), tol)
        c = torch.ones(coef.shape[0], dtype=torch.float64, device=coef.device)
        if not bool(end.all()):
            c[~end] = self.shrink(coef[~end], tol, samples, steps)
        return c

    def _point_ok(self, d: torch.Tensor, tol: float) -> torch.Tensor:
        """:meth:`contains`' test of the point itself (without the path from 0), ``(B,)``."""
        if d.is_complex():
            end = (min_abs(d) >= tol) & self._winding_ok(d) & self.real_points_positive(d)
            if self.layout is None:
                end = torch.zeros_like(end)
            return end
        return d.flatten(1).amin(1) >= tol

    def shrink(self, coef: torch.Tensor, tol: float | None = None, samples: int = 16, steps: int = 24,
               accept: Callable[[torch.Tensor], torch.Tensor] | None = None, accept_steps: int | None = None
               ) -> torch.Tensor:
        """Largest factor ``c ∈ [0, 1]`` per entry with the segment ``0 → c·coef`` in the region.

        The path ``0 → coef`` is checked at ``samples`` points; the first failing interval is
        refined to the precision of ``steps`` bisections (each trial checking the path from the
        last good point; safeguarded secant steps where the failure is a small ``|det|``), so
        the result is on the valid side, within ``2**-steps / samples`` of the boundary.
        ``accept(c) -> (B,) bool`` is an extra condition of the model (e.g. the CAR recursion's
        spectral radius, SAR's variance ratio), assumed to hold up to some ``c`` and fail
        beyond; it is bisected on ``[0, c_region]`` only where it fails at ``c_region``, in
        ``accept_steps`` steps (default ``steps``). ``tol`` defaults to the region's.

        Shape:
            coef ``(B, T)`` → ``(B,)`` float64.
        """
        tol = self.tol if tol is None else float(tol)
        B = coef.shape[0]
        dev = coef.device
        ray = self._ray(coef)
        good = torch.zeros(B, dtype=torch.float64, device=dev)  # last sample known valid
        hi = torch.full((B,), -1.0, dtype=torch.float64, device=dev)  # first failing sample
        prev = ray(good)
        for k in range(1, samples + 1):
            c = torch.full((B,), k / samples, dtype=torch.float64, device=dev)
            cur = ray(c)
            ok = self._path_ok(ray, good, c, prev, cur, tol) & self._winding_ok(cur) & (hi < 0)
            hi = torch.where((hi < 0) & ~ok, c, hi)
            good = torch.where(ok, c, good)
            prev = cur
            if bool((hi >= 0).all()):
                break
        todo = hi >= 0
        if accept is not None and todo.any():
            todo &= accept(good)  # where the extra condition binds first, the edge needs no precision
        if todo.any() and steps > 0:
            # The bracket good (valid) < hi (invalid) is narrowed to the bisection's precision
            # (width · 2^-steps) by Illinois (modified regula falsi) steps on
            # f(c) = min |det| − tol where hi failed by a small value (f < 0): a near-unit-root
            # fit's boundary in about a third of the checks. A bisection step is taken instead
            # where f(hi) ≥ 0 (a chord or winding failure) or the last three steps did not
            # halve the bracket. Every trial is checked exactly as a bisection's mid-point
            # would be, so the result has the same guarantee (valid, within the precision);
            # the point found within it follows f's rounding (a batch may differ from a single
            # entry by up to the precision).
            d_good = ray(good)
            # f at the two ends, Illinois-weighted (halving keeps the sign, which is all the
            # choice between secant and bisection needs)
            ga, gb = min_abs(d_good) - tol, min_abs(ray(hi)) - tol
            eps = (hi - good) * 2.0 ** -steps
            hist = [hi - good] * 3  # the bracket's widths over the last three steps
            last = torch.zeros_like(todo, dtype=torch.int8)  # 1: good moved last, −1: hi moved last
            for _ in range(3 * steps):
                w = hi - good
                active = todo & (w > eps)
                if not bool(active.any()):
                    break
                sec = good + w * ga / (ga - gb).clamp_min(1e-300)
                sec = torch.minimum(torch.maximum(sec, good + 0.5 * eps), hi - 0.5 * eps)
                use = (gb < 0) & (ga > 0) & (w <= 0.5 * hist[0])
                mid = torch.where(active, torch.where(use, sec, 0.5 * (good + hi)), good)
                d_mid = ray(mid)
                ok = self._path_ok(ray, good, mid, d_good, d_mid, tol) & self._winding_ok(d_mid)
                f_mid = min_abs(d_mid) - tol
                hist = hist[1:] + [w]
                up, down = active & ok, active & ~ok
                # Illinois: an end kept twice in a row has its weight halved.
                gb = torch.where(up & (last == 1), 0.5 * gb, gb)
                ga = torch.where(down & (last == -1), 0.5 * ga, ga)
                good = torch.where(up, mid, good)
                ga = torch.where(up, f_mid, ga)
                hi = torch.where(down, mid, hi)
                gb = torch.where(down, f_mid, gb)
                last = torch.where(up, 1, torch.where(down, -1, last)).to(torch.int8)
                d_good = torch.where(up.view(-1, *[1] * (d_mid.dim() - 1)), d_mid, d_good)
        if accept is not None:
            fail = ~accept(good)
            if fail.any():
                lo, hi = torch.zeros_like(good), good.clone()
                for _ in range(steps if accept_steps is None else accept_steps):
                    mid = 0.5 * (lo + hi)
                    ok = accept(mid)
                    lo = torch.where(fail & ok, mid, lo)
                    hi = torch.where(fail & ~ok, mid, hi)
                good = torch.where(fail, lo, good)
        return good
