"""Robust over-determined photometric stereo (MODEL.md "Range map").

Lambertian model at one fixed view: ``I_k(r) = rho(r) * max(0, n(r) . l_k)`` for the lights
``k = 1..L``. Per pixel the scaled normal ``g = rho * n`` solves the weighted least-squares
problem ``min_g sum_k w_k (I_k - l_k . g)^2``; ``n = g / |g|``, ``rho = |g|``.

Shadows (the clamp at zero, and cast shadows) and specular highlights break the linear model.
Highlights only ever add light and shadows only remove it; the robust methods use that.
Three methods, chosen by ``method``:

``"lstsq"``
    Plain least squares over all ``L`` samples (``w_k = 1``). Biased by shadows and highlights.
``"trimmed"``
    Per pixel, drop every sample darker than ``shadow_level`` times the pixel's median sample,
    the darkest 10 % and the brightest fraction of the samples (by rank), then least squares on
    the rest. The brightest fraction adapts (``trim=None``, default): 60 %, 40 %, 25 %, 10 %, 0 %
    are tried in turn and each pixel takes the first that leaves at least ``max(4, 0.3 L)``
    samples whose light matrix has condition number ``<= trim_condition`` (broad specular
    lobes raise most samples, but with few lights the brightest samples are also the ones that
    condition the fit). ``trim=(lo, hi)`` fixes the fractions instead.
``"irls"`` (default)
    Start from ``"trimmed"``, then ``iterations`` rounds of iteratively reweighted least
    squares: samples the current fit predicts to be in attached shadow (``l_k . g <=
    shadow_level * |g|``) or that are darker than ``shadow_level * |g|`` get weight 0 (the clamp
    makes them carry no linear information); the others get a one-sided Tukey biweight
    ``(1 - (r / (c s))^2)^2`` of their residual ``r``, with ``c = highlight_cut`` for ``r > 0``
    (highlights) and ``c = shadow_cut`` for ``r < 0`` (shadows). The scale ``s`` holds with few
    samples: the weighted residual variance with its ``sum w - 3`` degrees of freedom, pooled with
    ``pool_weight`` pseudo-samples of the image's median relative scale (noise relative to the
    albedo is shared by all pixels), floored at ``noise_floor * |g|``; re-estimated in the first
    two rounds, then held fixed.

    Two more chains of 2 rounds each start from a shallower trim (at most 40 % of the brightest
    dropped) and, unless ``bright_start=False``, from the brighter half of the samples (soft cast
    shadows dim many samples a little, and a trimmed start sits among them). Each pixel keeps the
    main chain unless another has a clearly larger robust support (sum of the weights under a
    common scale, ``> 1.2 x + 2``).

Pixels whose trimmed light matrix is ill-conditioned (deep shadows leave too few samples, or
nearly coplanar ones) start from all their lit (non-dark) samples instead; a reweighting round
that would make a pixel ill-conditioned is not taken (the pixel keeps its last estimate). Pixels
that never get a well-conditioned system fall back to plain least squares and are flagged
(``fallback``, reliability 0).

No sample is dropped silently: the result carries ``support``, the effective number of samples
(sum of weights) per pixel, and a ``reliability`` in ``[0, 1]``.

Precision and speed: the reweighting rounds form and solve their 3x3 normal equations in
float32 in the layout ``(L, P)`` (one BLAS product per round for all pixels, closed-form 3x3
solves, exact eigenvalues only where a cheap condition bound does not clear the limit); every
returned solution is one final float64 solve with the final weights, and plain least squares is
float64 throughout. Results have the dtype of ``images``. ``benchmarks/rangemap.py`` measures the
error against geometric ground truth and the time per megapixel-light.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import nn

__all__ = [
    "REC709",
    "PhotometricResult",
    "PhotometricStereo",
    "check_light_directions",
    "luminance",
    "photometric_stereo",
]

# Rec. 709 / sRGB luminance weights for linear RGB (the primaries of sRGB encoded BTFs).
REC709 = (0.2126, 0.7152, 0.0722)

_METHODS = ("lstsq", "trimmed", "irls")
# Adaptive trim: fractions of the brightest samples dropped, tried in this order per pixel (the
# first that leaves a well-conditioned set wins); the deep list starts the main chain, the
# shallow one a second chain (see _fit_chunk).
_TRIM_DEEP = (0.6, 0.4, 0.25, 0.1, 0.0)
_TRIM_SHALLOW = (0.4, 0.25, 0.1, 0.0)
# Another chain replaces the main one where its robust support s_b > 1.2 s_a + 2 samples.
_MARGIN = (1.2, 2.0)
_ALT_ROUNDS = 2  # reweighting rounds of the other chains
_CHUNK_SAMPLES = 2**18  # samples (pixels x lights) per chunk: float32 working set ~1 MB


@dataclasses.dataclass(frozen=True)
class PhotometricResult:
    """Output of :func:`photometric_stereo`.

    Attributes
    ----------
    normals : torch.Tensor
        ``(3, H, W)`` unit normals ``(nx, ny, nz)`` in the surface frame of CONVENTIONS.md.
    albedo : torch.Tensor
        ``(C, H, W)`` Lambertian albedo per channel (second least squares with the normals fixed).
    reliability : torch.Tensor
        ``(H, W)`` in ``[0, 1]``: ``(support / L) * max(0, 1 - rms_w(residual) / rms_w(I))``; 0 where
        the robust fit fell back to plain least squares or the pixel is black.
    support : torch.Tensor
        ``(H, W)`` effective number of samples used (sum of the final weights, ``<= L``).
    fallback : torch.Tensor
        ``(H, W)`` bool: the weighted system was ill-conditioned (condition number of the weighted
        light matrix above ``max_condition``), so the all-samples least-squares solution is used.
    """

    normals: torch.Tensor
    albedo: torch.Tensor
    reliability: torch.Tensor
    support: torch.Tensor
    fallback: torch.Tensor


def luminance(images: torch.Tensor) -> torch.Tensor:
    """Luminance of linear images: Rec. 709 weights for 3 channels, the channel mean otherwise.

    Parameters
    ----------
    images : torch.Tensor
        ``(..., C, H, W)`` floating tensor of *linear* values.

    Returns
    -------
    torch.Tensor
        ``(..., H, W)``.

    Shape:
        ``(..., C, H, W) -> (..., H, W)``.

    Example
    -------
    >>> luminance(torch.ones(2, 3, 4, 4)).shape
    torch.Size([2, 4, 4])
    """
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a torch.Tensor, got {type(images).__name__}")
    if images.dim() < 3:
        raise ValueError(f"images must have shape (..., C, H, W), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise TypeError(f"images must be floating (linear values), got {images.dtype}")
    if images.shape[-3] == 3:
        from kornia.color import rgb_to_grayscale

        w = torch.tensor(REC709, dtype=images.dtype, device=images.device)
        flat = images.reshape(-1, 3, *images.shape[-2:])
        return rgb_to_grayscale(flat, rgb_weights=w).reshape(*images.shape[:-3], *images.shape[-2:])
    return images.mean(dim=-3)


def check_light_directions(light_dirs: torch.Tensor, max_condition: float = 100.0) -> float:
    """Validate a light set for photometric stereo and return its condition number.

    The ``(L, 3)`` matrix of unit light directions must have at least 3 rows and a 2-norm
    condition number ``sigma_max / sigma_min <= max_condition``. Lights on one plane through the
    origin (e.g. one great circle) have an infinite condition number; with the default limit 100,
    a set whose directions all lie within about 0.4 degrees of one plane is rejected (Bonn's 81
    lights: 1.12; one ring of 6 lights at theta = 15 degrees: 5.3).

    Parameters
    ----------
    light_dirs : torch.Tensor
        ``(L, 3)`` light directions (normalised here; any positive length).
    max_condition : float
        Largest accepted condition number.

    Returns
    -------
    float
        The condition number of the normalised light matrix.

    Raises
    ------
    ValueError
        Fewer than 3 lights, a zero-length direction, or a condition number above the limit.

    Shape:
        ``light_dirs (L, 3)``.

    Example
    -------
    >>> round(check_light_directions(torch.eye(3)), 6)
    1.0
    """
    if not isinstance(light_dirs, torch.Tensor):
        raise TypeError(f"light_dirs must be a torch.Tensor, got {type(light_dirs).__name__}")
    if light_dirs.dim() != 2 or light_dirs.shape[1] != 3:
        raise ValueError(f"light_dirs must have shape (L, 3), got {tuple(light_dirs.shape)}")
    if light_dirs.shape[0] < 3:
        raise ValueError(f"photometric stereo needs at least 3 lights, got {light_dirs.shape[0]}")
    d = _unit_lights(light_dirs)
    # Singular values of the (L, 3) matrix from the eigenvalues of its 3x3 Gram (cheaper than an SVD).
    s = torch.linalg.eigvalsh(d.T @ d).clamp_min(0).sqrt().flip(0)
    cond = float(s[0] / s[-1]) if float(s[-1]) > 1e-12 * float(s[0]) else math.inf
    if not cond <= max_condition:
        raise ValueError(
            f"light directions are (nearly) coplanar: condition number {cond:.4g} exceeds "
            f"max_condition={max_condition:g} (singular values {[round(float(v), 6) for v in s]})"
        )
    return cond


def _unit_lights(light_dirs: torch.Tensor) -> torch.Tensor:
    d = light_dirs.to(torch.float64)
    if not torch.isfinite(d).all():
        raise ValueError("light_dirs contains NaN/Inf values")
    norm = d.norm(dim=1, keepdim=True)
    if bool((norm <= 1e-12).any()):
        bad = torch.nonzero(norm[:, 0] <= 1e-12).flatten().tolist()
        raise ValueError(f"light_dirs has zero-length directions at rows {bad}")
    return d / norm


def _sym3_solve(gram: torch.Tensor, rhs: torch.Tensor, limit: float = math.inf):
    """Closed-form solve of batched symmetric 3x3 systems and their condition numbers.

    ``gram (6, P)``: the entries ``xx, xy, xz, yy, yz, zz`` of one symmetric positive
    semi-definite matrix per column; ``rhs (3, P)``. Returns ``g (3, P)`` (zero where the system
    is singular) and ``cond (P,)``: the 2-norm condition number of the Gram matrix wherever it
    exceeds ``limit`` (and inf where singular), elsewhere an upper bound of it that is itself
    ``<= limit``. So ``cond <= t`` is exact for every ``t >= limit``.

    The bound ``tr(A) * m2(A) / det(A)`` (``m2``: the sum of the principal 2x2 minors, so
    ``lam_min >= det / m2`` and ``lam_max <= tr``) costs a few products; the exact eigenvalues
    (trigonometric formula, Smith 1961) are computed only for the columns the bound does not
    clear.
    """
    a, d, e, b, f, c = gram[0], gram[1], gram[2], gram[3], gram[4], gram[5]
    # Adjugate (cofactors) and determinant.
    c00, c01, c02 = b * c - f * f, e * f - d * c, d * f - b * e
    c11, c12, c22 = a * c - e * e, d * e - a * f, a * b - d * d
    det = a * c00 + d * c01 + e * c02
    tr = a + b + c
    ok = (det > 1e-14 * tr * tr * tr) & (tr > 0)
    inv_det = torch.where(ok, det, torch.ones_like(det)).reciprocal_().mul_(ok)
    x, y, z = rhs[0], rhs[1], rhs[2]
    g = torch.stack([c00 * x + c01 * y + c02 * z, c01 * x + c11 * y + c12 * z,
                     c02 * x + c12 * y + c22 * z]).mul_(inv_det)
    cond = tr * (c00 + c11 + c22) * inv_det
    cond = torch.where(ok, cond, math.inf)
    need = torch.nonzero(ok & ~(cond <= limit)).flatten()
    if need.numel():
        cond[need] = _sym3_cond(gram[:, need].double()).to(cond.dtype)
    return g, cond


def _sym3_cond(gram: torch.Tensor) -> torch.Tensor:
    """Exact 2-norm condition numbers ``(P,)`` of symmetric PSD 3x3 matrices ``gram (6, P)``."""
    a, d, e, b, f, c = gram[0], gram[1], gram[2], gram[3], gram[4], gram[5]
    q = (a + b + c) / 3
    p1 = d * d + e * e + f * f
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * p1
    pp = (p2 / 6).sqrt()
    inv = 1 / pp.clamp_min(1e-300)
    ba, bb, bc = (a - q) * inv, (b - q) * inv, (c - q) * inv
    bd, be, bf = d * inv, e * inv, f * inv
    r = 0.5 * (ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be))
    phi = torch.acos(r.clamp(-1.0, 1.0)) / 3
    lam_max = torch.where(pp > 0, q + 2 * pp * torch.cos(phi), q)
    lam_min = torch.where(pp > 0, q + 2 * pp * torch.cos(phi + 2 * math.pi / 3), q)
    return lam_max.clamp_min(0) / lam_min.clamp_min(1e-300)


def _norm3(g: torch.Tensor) -> torch.Tensor:
    """Column norms ``(P,)`` of ``g (3, P)`` (a strided ``vector_norm(dim=0)`` is far slower)."""
    return (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt()


def _solve(w: torch.Tensor, intens: torch.Tensor, lights_t: torch.Tensor, outer_t: torch.Tensor,
           limit: float = math.inf):
    """Per-pixel weighted normal equations ``(sum_k w_k l_k l_k^T) g = sum_k w_k I_k l_k``.

    ``w, intens (L, P)`` in the working dtype, ``lights_t (3, L)``, ``outer_t (9, L)``. The
    normal equations are formed and solved in the working dtype (float32: the rounds only pick
    weights; the returned solution is one float64 solve). Returns ``g (3, P)`` and the condition number ``(P,)`` of the weighted light
    matrix (the square root of the Gram's), exact where above ``limit`` (:func:`_sym3_solve`).
    """
    g, cond = _sym3_solve(outer_t @ w, lights_t @ (w * intens), limit * limit)
    return g, cond.sqrt()


def _mask(op, a, b):
    """``op(a, b)`` (a comparison) as a 0/1 tensor of ``a``'s shape and dtype: torch writes a
    float comparison several times faster than a bool one, and multiplies by it faster too."""
    return op(a, b, out=torch.empty_like(a))


def _residuals(intens, g, lights, shadow_level):
    """Residuals ``I - L g`` ``(L, P)`` and the linear-regime mask (lit by the fit, not black),
    the mask as 0/1 in the dtype of ``intens``."""
    g32 = g.to(intens.dtype)
    pred = lights @ g32
    lvl = _norm3(g32)[None] * shadow_level
    usable = torch.minimum(pred, intens).gt_(lvl)
    resid = torch.sub(intens, pred, out=pred)  # reuse the prediction's memory
    return resid, usable


def _tukey_weights(resid, usable, scale, cuts):
    """One-sided Tukey weights ``(L, P)`` of the residuals ``resid`` at ``scale (1, P)``.

    ``u = r / (c_pos s)`` for positive residuals (highlights only add light), ``u = r / (c_neg
    s)`` for negative ones (shadows only remove it); ``w = (1 - u^2)^2`` for ``|u| < 1``, 0 outside
    and where ``usable`` (0/1) is 0.
    """
    c_neg, c_pos = cuts
    # The one-sided choice without a select: with k_pos >= k_neg (c_pos <= c_neg) the wanted
    # product r k is the larger of r k_pos, r k_neg for r > 0 and for r < 0 alike (the smaller
    # one otherwise); the rounding is monotone, so this holds for the float32 products too.
    u = resid * (1 / (c_pos * scale))
    other = resid * (1 / (c_neg * scale))
    u = torch.maximum(u, other, out=u) if c_pos <= c_neg else torch.minimum(u, other, out=u)
    w = torch.rsub(u.square_(), 1).clamp_min_(0).square_()
    return w.mul_(usable)


def _scale(resid, inl, rho, noise_floor, pool_weight):
    """Residual scale ``(1, P)`` per pixel that holds with few samples.

    ``inl (L, P)``: the current inliers (0/1 in the dtype of ``resid``). The residual variance over them with its
    degrees of freedom ``nu = n - 3`` is pooled with ``pool_weight`` pseudo-samples of the
    image-wide (chunk-wide) relative variance: the noise level relative to the albedo is shared by
    all pixels, and a handful of samples alone gives a scale that is often far too small. The
    image-wide value is the median over pixels of ``var / rho^2`` divided by the median of
    ``chi2_nu / nu`` (Wilson-Hilferty), so that it is consistent however few samples each pixel
    has. Inliers are counted with unit weights (Tukey weights would shrink the scale round after
    round). Floored at ``noise_floor * rho``.
    """
    w = inl
    dof = w.sum(dim=0) - 3
    var = (w * resid.square()).sum(dim=0) / dof.clamp_min(1)
    ok = (dof >= 1) & (rho > 0)
    if bool(ok.any()):
        nu = dof[ok]
        rel = var[ok] / rho[ok].square() / (1 - 2 / (9 * nu)) ** 3
        pooled = rel.median()
    else:
        pooled = var.new_tensor(0.0)
    dof = dof.clamp_min(0)
    var = (dof * var + pool_weight * pooled * rho.square()) / (dof + pool_weight).clamp_min(1e-12)
    return torch.maximum(var.sqrt(), noise_floor * rho + 1e-12)[None]


def _irls(intens, g, w, bad, lights_t, outer_t, cfg, iterations):
    """Reweighting rounds with one-sided Tukey cuts from ``g (3, P)``, ``w (L, P)``.

    Returns ``g, w, bad, scale``. An update that would make a pixel's weighted light matrix
    ill-conditioned is not taken (the pixel keeps its last estimate).
    """
    scale = None
    for it in range(iterations):
        resid, usable = _residuals(intens, g, cfg["lights"], cfg["shadow_level"])
        if it < 2:  # the scale is re-estimated in the first two rounds, then held fixed
            scale = _scale(resid, _mask(torch.gt, w, 0.0).mul_(usable), _norm3(g).to(intens.dtype), cfg["noise_floor"],
                           cfg["pool_weight"])
        w_new = _tukey_weights(resid, usable, scale, cfg["cuts"])
        g_new, cond_new = _solve(w_new, intens, lights_t, outer_t, cfg["max_condition"])
        # Pixels already without a well-posed estimate fall back to least squares at the end
        # unless a round makes them well-posed: any update is fine for them.
        ok = (cond_new <= cfg["max_condition"]) | bad
        if bool(ok.all()):  # the usual case: no selects
            g, w, bad = g_new, w_new, bad & ~(cond_new <= cfg["max_condition"])
        else:
            g = torch.where(ok, g_new, g)
            w = torch.where(ok, w_new, w)
            bad = bad & ~ok
    return g, w, bad, scale


def _trim_start(intens, srt, lit, lights_t, outer_t, cfg, hi_lists):
    """Initial weights: drop the darkest ``lo`` and the brightest ``hi`` samples and the dark ones.

    Each list of ``hi_lists`` holds candidate numbers of brightest samples to drop, most
    aggressive first; for each list, each pixel takes the first candidate that leaves at least
    ``min_keep`` samples whose light matrix has condition number ``<= trim_condition`` (broad
    specular lobes raise many of the brightest samples, but with few lights the brightest are also
    the best-conditioned ones), else the list's last. Every candidate is solved once, whichever
    lists share it. Returns one ``(g (3, P), w (L, P), cond (P,))`` per list.
    """
    n_l = intens.shape[0]
    base = _mask(torch.ge, intens, srt[cfg["lo"]]).mul_(lit)
    state = [None] * len(hi_lists)  # per list: g, cond, thr, done
    for hi in sorted({h for hl in hi_lists for h in hl}, reverse=True):
        if all(st is not None and bool(st[3].all()) for st in state):
            break
        t_k = srt[n_l - 1 - hi]
        wk = _mask(torch.le, intens, t_k).mul_(base)
        gk, ck = _solve(wk, intens, lights_t, outer_t, cfg["trim_condition"])
        good = (ck <= cfg["trim_condition"]) & (wk.sum(dim=0) >= cfg["min_keep"])
        for j, hl in enumerate(hi_lists):
            if hi not in hl:
                continue
            if state[j] is None:
                state[j] = (gk, ck, t_k, good)
                continue
            g, cond, thr, done = state[j]
            take = ~done if hi == hl[-1] else ~done & good
            state[j] = (torch.where(take, gk, g), torch.where(take, ck, cond),
                        torch.where(take, t_k, thr), done | take)
    return [(g, _mask(torch.le, intens, thr).mul_(base), cond) for g, cond, thr, _ in state]


def _fit_chunk(intens, intens64, lights_t, outer_t, pinv, method, cfg):
    """Robust fit of one chunk ``intens (L, P)`` (float32; ``intens64`` the same in float64).

    Returns ``g (3, P)`` float64 (the final weighted least squares in float64), ``w (L, P)`` in
    the working dtype or None (all ones), ``fallback (P,)``.
    """
    n_l, n_p = intens.shape
    g_all = pinv @ intens64  # plain least squares: one (L^T L)^-1 L^T for every pixel
    if method == "lstsq":
        return g_all, None, torch.zeros(n_p, dtype=torch.bool, device=intens.device)

    # Order statistics per pixel; rows of `srt` index ranks: srt[k] is (P,). On the CPU NumPy's
    # (SIMD) sort of the columns is ~10x faster than torch's sort of the (P, L) transpose rows.
    if intens.device.type == "cpu":
        srt = torch.from_numpy(np.sort(intens.numpy(), axis=0))
    else:
        srt = intens.T.contiguous().sort(dim=1).values.T
    # Relative to the median, not the maximum: one highlight must not make the whole pixel "dark".
    med = srt[n_l // 2]
    lit = _mask(torch.gt, intens, cfg["shadow_level"] * med)  # 0/1 (as every weight mask here)
    hi_lists = [cfg["hi_list"]] + ([cfg["hi_shallow"]] if method == "irls" and cfg["hi_shallow"] else [])
    starts = _trim_start(intens, srt, lit, lights_t, outer_t, cfg, hi_lists)
    g, w, cond = starts[0]
    bad = ~(cond <= cfg["max_condition"])
    if bool(bad.any()):
        # Too few trimmed samples left (deep shadows): start those pixels from all lit samples.
        w_lit = lit
        g_lit, cond_lit = _solve(w_lit, intens, lights_t, outer_t, cfg["max_condition"])
        g = torch.where(bad, g_lit, g)
        w = torch.where(bad, w_lit, w)
        bad = bad & ~(cond_lit <= cfg["max_condition"])
    if method == "irls":
        g = torch.where(bad, g_all, g)
        g, w, bad, scale = _irls(intens, g, w, bad, lights_t, outer_t, cfg, cfg["iterations"])
        alts = [("shallow", _ALT_ROUNDS)] if len(starts) > 1 else []
        if cfg["bright_start"]:
            alts.append(("bright", _ALT_ROUNDS))
        for kind, rounds in alts:
            # Other starts: a shallower trim (at most 40 % of the brightest dropped: cast shadows
            # and highlights together), and the brighter half (soft cast shadows dim many samples
            # a little, and a trimmed start sits among them). Each pixel keeps the chain with the
            # clearly larger robust support under a common scale.
            if kind == "shallow":
                gb, wb, cb = starts[1]
            else:
                wb = _mask(torch.ge, intens, med).mul_(lit)
                gb, cb = _solve(wb, intens, lights_t, outer_t, cfg["max_condition"])
            badb = ~(cb <= cfg["max_condition"])
            gb = torch.where(badb, g, gb)
            gb, wb, badb, scale_b = _irls(intens, gb, wb, bad | badb, lights_t, outer_t, cfg, rounds)
            common = torch.minimum(scale, scale_b)
            res_a = _residuals(intens, g, cfg["lights"], cfg["shadow_level"])
            sa = _tukey_weights(*res_a, common, cfg["cuts"]).sum(dim=0)
            res_b = _residuals(intens, gb, cfg["lights"], cfg["shadow_level"])
            sb = _tukey_weights(*res_b, common, cfg["cuts"]).sum(dim=0)
            m_rel, m_abs = cfg["margin"]
            take = (sb > m_rel * sa + m_abs) & ~badb
            if bool(take.any()):
                g = torch.where(take, gb, g)
                w = torch.where(take, wb, w)
                bad = torch.where(take, badb, bad)
                scale = torch.where(take, scale_b, scale)
    if bool(bad.any()):
        w = torch.where(bad, torch.ones_like(w), w)
    # Final solve with the final weights in float64 (the rounds above ran in float32).
    w64 = w.double()
    g, _ = _sym3_solve(outer_t.double() @ w64, lights_t.double() @ (w64 * intens64))
    g = torch.where(bad, g_all, g)
    return g, w, bad


def photometric_stereo(
    images: torch.Tensor,
    light_dirs: torch.Tensor,
    *,
    method: str = "irls",
    trim: tuple[float, float] | None = None,
    shadow_level: float = 0.02,
    iterations: int = 3,
    shadow_cut: float = 3.0,
    highlight_cut: float = 2.5,
    noise_floor: float = 1e-3,
    pool_weight: float = 8.0,
    trim_condition: float = 10.0,
    bright_start: bool = True,
    max_condition: float = 100.0,
    chunk_pixels: int | None = None,
) -> PhotometricResult:
    """Normals, albedo and reliability from ``L >= 3`` images of one view under known lights.

    Normals come from the luminance (:func:`luminance`) of the images; the albedo of each channel
    is then the weighted least-squares ``rho_c = sum_k w_k s_k I_ck / sum_k w_k s_k^2`` with
    ``s_k = n . l_k`` and the final weights ``w_k``. See the module docstring for the methods.

    Parameters
    ----------
    images : torch.Tensor
        ``(L, C, H, W)`` floating *linear* intensities (decode sRGB first), registered to the
        surface, one image per light.
    light_dirs : torch.Tensor
        ``(L, 3)`` directions towards the lights in the surface frame (normalised here).
    method : {"irls", "trimmed", "lstsq"}
        Robust estimator (module docstring).
    trim : (float, float) or None
        ``None`` (default): the adaptive trim of the module docstring. Else fixed fractions of
        darkest and brightest samples dropped per pixel by rank ("trimmed", and the start of
        "irls"); each in ``[0, 1)``, at least 3 samples must remain. Ties at a rank threshold
        are all kept.
    shadow_level : float
        Shadow threshold: samples darker than ``shadow_level`` times the pixel's median (initial
        trim) or than ``shadow_level * |g|`` (reweighting), or predicted below it, get weight 0.
    iterations : int
        Reweighting rounds of the main "irls" chain.
    shadow_cut, highlight_cut : float
        Tukey cut ``c`` (in units of the residual scale) for negative residuals (shadows) and for
        positive residuals (highlights).
    noise_floor : float
        Lower bound of the residual scale, relative to the pixel's albedo.
    pool_weight : float
        Pseudo-samples of the image-wide relative scale pooled into each pixel's scale.
    trim_condition : float
        Largest condition number of the light matrix left by the adaptive trim.
    bright_start : bool
        Run the chain that starts from the brighter half of the samples ("irls").
    max_condition : float
        Limit on the condition number of the light matrix (:func:`check_light_directions`) and,
        per pixel, of the weighted light matrix; pixels above it fall back to plain least squares.
    chunk_pixels : int, optional
        Pixels processed at once; default ``max(1024, 2**18 // L)`` (a cache-sized working set;
        the working memory is about ``20 * 8 * chunk_pixels * L`` bytes).

    Returns
    -------
    PhotometricResult
        ``normals (3, H, W)``, ``albedo (C, H, W)``, ``reliability (H, W)``, ``support (H, W)``,
        ``fallback (H, W)``; floating results in the dtype of ``images``.

    Raises
    ------
    ValueError
        Bad shapes, fewer than 3 lights, (nearly) coplanar lights, bad options.
    TypeError
        Non-tensor or integer images.

    Shape:
        ``images (L, C, H, W)``, ``light_dirs (L, 3)`` -> ``normals (3, H, W)``,
        ``albedo (C, H, W)``, ``reliability (H, W)``.

    Example
    -------
    >>> import torch
    >>> lights = torch.tensor([[0., 0., 1.], [.5, 0., .87], [0., .5, .87], [-.5, 0., .87]])
    >>> n = torch.tensor([0.2, -0.1, 1.0]); n = n / n.norm()
    >>> imgs = (0.8 * (lights / lights.norm(dim=1, keepdim=True) @ n)).clamp_min(0)
    >>> imgs = imgs.reshape(4, 1, 1, 1).expand(4, 1, 2, 2).contiguous()
    >>> res = photometric_stereo(imgs, lights, method="lstsq")
    >>> bool(torch.allclose(res.normals[:, 0, 0], n, atol=1e-5))
    True
    >>> round(float(res.albedo[0, 0, 0]), 4)
    0.8
    """
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a torch.Tensor, got {type(images).__name__}")
    if images.dim() != 4:
        raise ValueError(f"images must have shape (L, C, H, W), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise TypeError(f"images must be floating linear intensities, got {images.dtype} (decode sRGB first)")
    if not isinstance(light_dirs, torch.Tensor):
        raise TypeError(f"light_dirs must be a torch.Tensor, got {type(light_dirs).__name__}")
    if light_dirs.dim() != 2 or light_dirs.shape[1] != 3:
        raise ValueError(f"light_dirs must have shape (L, 3), got {tuple(light_dirs.shape)}")
    n_l, n_c, h, w = images.shape
    if light_dirs.shape[0] != n_l:
        raise ValueError(f"images has {n_l} lights but light_dirs has {light_dirs.shape[0]} rows")
    if n_l < 3:
        raise ValueError(f"photometric stereo needs at least 3 lights, got {n_l}")
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if trim is None:
        # Adaptive: drop the brightest 40 % .. 0 % (first that stays well conditioned), darkest 10 %.
        lo = math.floor(0.1 * n_l)
        hi_list, hi_shallow = (
            sorted({math.floor(f * n_l) for f in fr if n_l - lo - math.floor(f * n_l) >= 3}, reverse=True)
            for fr in (_TRIM_DEEP, _TRIM_SHALLOW))
        min_keep = max(4.0, 0.3 * n_l) if n_l > 4 else 3.0
    else:
        if (not isinstance(trim, (tuple, list)) or len(trim) != 2
                or not all(isinstance(t, (int, float)) and 0.0 <= float(t) < 1.0 for t in trim)):
            raise ValueError(f"trim must be None (adaptive) or two fractions in [0, 1), got {trim!r}")
        lo, hi = math.floor(trim[0] * n_l), math.floor(trim[1] * n_l)
        if method != "lstsq" and n_l - lo - hi < 3:
            raise ValueError(f"trim={trim} leaves {n_l - lo - hi} of {n_l} samples; at least 3 are needed")
        hi_list, hi_shallow, min_keep = [hi], [], 0.0
    if not 0.0 <= shadow_level < 1.0:
        raise ValueError(f"shadow_level must be in [0, 1), got {shadow_level}")
    if chunk_pixels is None:
        chunk_pixels = max(1024, _CHUNK_SAMPLES // n_l)
    if int(iterations) < 0 or noise_floor < 0 or pool_weight < 0 or chunk_pixels < 1:
        raise ValueError(
            f"need iterations >= 0, noise_floor >= 0, pool_weight >= 0, chunk_pixels >= 1; got "
            f"{iterations}, {noise_floor}, {pool_weight}, {chunk_pixels}"
        )
    if not (shadow_cut > 0 and highlight_cut > 0):
        raise ValueError(f"shadow_cut and highlight_cut must be > 0, got {shadow_cut}, {highlight_cut}")
    if not trim_condition >= 1:
        raise ValueError(f"trim_condition must be >= 1, got {trim_condition}")
    check_light_directions(light_dirs, max_condition)
    cfg = {"lo": lo, "hi_list": hi_list, "hi_shallow": hi_shallow, "min_keep": min_keep, "trim_condition": trim_condition,
           "shadow_level": shadow_level, "iterations": int(iterations), "cuts": (shadow_cut, highlight_cut),
           "noise_floor": noise_floor, "max_condition": max_condition, "pool_weight": pool_weight,
           "bright_start": bright_start, "margin": _MARGIN}

    dev, out_dtype = images.device, images.dtype
    # Albedo and reliability in float64 for float64 input, else float32 (sums of <= L terms).
    work = torch.float64 if out_dtype == torch.float64 else torch.float32
    lights = _unit_lights(light_dirs).to(dev)  # float64
    # The 6 distinct entries of l l^T (xx, xy, xz, yy, yz, zz) per light: the Gram is symmetric.
    outer = (lights[:, :, None] * lights[:, None, :]).reshape(n_l, 9)[:, [0, 1, 2, 4, 5, 8]]
    pinv = torch.linalg.pinv(lights)  # (3, L)
    # The reweighting rounds run in float32 (the benchmark's suites: no change of the mean
    # angular error at 0.01 degrees); every returned solution is one final float64 solve.
    lights_t, outer_t = lights.T.float().contiguous(), outer.T.float().contiguous()
    cfg["lights"] = lights.float()
    lum = luminance(images).reshape(n_l, h * w)
    # Positive channel weights carry any NaN/Inf of a channel into the luminance: check it there.
    if not torch.isfinite(lum).all():
        bad = int((~torch.isfinite(images)).sum())
        raise ValueError(f"images contains {bad} NaN/Inf values")
    chans = images.reshape(n_l, n_c, h * w)

    n_pix = h * w
    normals = torch.empty(3, n_pix, dtype=out_dtype, device=dev)
    albedo = torch.empty(n_c, n_pix, dtype=out_dtype, device=dev)
    reliability = torch.empty(n_pix, dtype=out_dtype, device=dev)
    support = torch.empty(n_pix, dtype=out_dtype, device=dev)
    fallback = torch.empty(n_pix, dtype=torch.bool, device=dev)
    lights_w = lights.to(work)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=dev)[:, None]
    for start in range(0, n_pix, chunk_pixels):
        sl = slice(start, min(start + chunk_pixels, n_pix))
        chunk = lum[:, sl]  # (L, P) view
        intens64 = chunk.to(torch.float64).contiguous()
        intens32 = chunk.to(torch.float32).contiguous()
        g, wts, fb = _fit_chunk(intens32, intens64, lights_t, outer_t, pinv, method, cfg)
        rho = _norm3(g)
        black = rho <= 1e-12
        n = torch.where(black, up, g / rho.clamp_min(1e-300))  # (3, P) float64
        intens = intens64 if work == torch.float64 else intens32
        wts = torch.ones_like(intens) if wts is None else wts.to(work)
        shade = lights_w @ n.to(work)  # (L, P): n . l_k
        # Second least squares with n fixed, per channel: rho_c = <w s, I_c> / <w s, s>.
        ws = wts * shade
        denom = (ws * shade).sum(dim=0).clamp_min(1e-30)
        ich = chans[:, :, sl].to(work)  # (L, C, P)
        # One channel at a time: far faster than einsum("lp,lcp->cp") on this layout.
        for ch in range(n_c):
            albedo[ch, sl] = ((ws * ich[:, ch]).sum(dim=0) / denom).to(out_dtype)
        resid = intens - rho.to(work) * shade
        wsum = wts.sum(dim=0)
        rms_r = ((wts * resid.square()).sum(dim=0) / wsum.clamp_min(1e-30)).sqrt()
        rms_i = ((wts * intens.square()).sum(dim=0) / wsum.clamp_min(1e-30)).sqrt()
        fit = (1.0 - rms_r / rms_i.clamp_min(1e-30)).clamp(0.0, 1.0)
        rel = (wsum / n_l) * fit
        rel = torch.where(fb | black, torch.zeros_like(rel), rel)
        normals[:, sl] = n.to(out_dtype)
        reliability[sl] = rel.to(out_dtype)
        support[sl] = wsum.to(out_dtype)
        fallback[sl] = fb

    return PhotometricResult(
        normals=normals.reshape(3, h, w),
        albedo=albedo.reshape(n_c, h, w),
        reliability=reliability.reshape(h, w),
        support=support.reshape(h, w),
        fallback=fallback.reshape(h, w),
    )


class PhotometricStereo(nn.Module):
    """Thin module around :func:`photometric_stereo` holding its options.

    Parameters
    ----------
    **options
        Keyword options of :func:`photometric_stereo` (``method``, ``trim``, ...).

    Shape:
        ``forward(images (L, C, H, W), light_dirs (L, 3)) -> PhotometricResult``.

    Example
    -------
    >>> ps = PhotometricStereo(method="trimmed")
    >>> lights = torch.tensor([[0., 0., 1.], [.6, 0., .8], [0., .6, .8], [-.6, 0., .8], [0., -.6, .8]])
    >>> res = ps(torch.rand(5, 1, 8, 8), lights)
    >>> res.normals.shape
    torch.Size([3, 8, 8])
    """

    def __init__(self, **options) -> None:
        super().__init__()
        bad = set(options) - {
            "method", "trim", "shadow_level", "iterations", "shadow_cut", "highlight_cut",
            "noise_floor", "pool_weight", "trim_condition", "bright_start", "max_condition",
            "chunk_pixels",
        }
        if bad:
            raise TypeError(f"unknown photometric_stereo options: {sorted(bad)}")
        self.options = dict(options)

    def forward(self, images: torch.Tensor, light_dirs: torch.Tensor) -> PhotometricResult:
        return photometric_stereo(images, light_dirs, **self.options)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())
