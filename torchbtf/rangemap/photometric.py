"""Robust over-determined photometric stereo (MODEL.md "Range map").

Lambertian model at one fixed view: ``I_k(r) = rho(r) * max(0, n(r) . l_k)`` for the lights
``k = 1..L``. Per pixel the scaled normal ``g = rho * n`` solves the weighted least-squares
problem ``min_g sum_k w_k (I_k - l_k . g)^2``; ``n = g / |g|``, ``rho = |g|``.

Shadows (the clamp at zero, and cast shadows) and specular highlights break the linear model.
Three methods, chosen by ``method``:

``"lstsq"``
    Plain least squares over all ``L`` samples (``w_k = 1``). Biased by shadows and highlights.
``"trimmed"``
    Per pixel, drop the darkest ``trim[0]`` and the brightest ``trim[1]`` fraction of the
    samples (by rank) and every sample darker than ``shadow_level`` times the pixel's median
    sample, then least squares on the rest.
``"irls"`` (default)
    Start from ``"trimmed"``, then ``iterations`` rounds of iteratively reweighted least
    squares: samples the current fit predicts to be in attached shadow (``l_k . g <=
    shadow_level * |g|``) or that are darker than ``shadow_level * |g|`` get weight 0 (the clamp
    makes them carry no linear information; dark samples that the fit predicts lit are cast
    shadows); the others get Tukey's biweight ``(1 - (r / (c s))^2)^2`` of their residual ``r``,
    with ``s = 1.4826 * median |r|`` over the weighted samples (re-estimated in the first two
    rounds, then held fixed; floored at ``noise_floor * |g|`` so noise-free data do not collapse
    the scale) and ``c = tukey``. Highlights and cast shadows thus drop out, and lit samples that
    the generous initial trim (40 % brightest by default, because broad specular lobes raise many
    samples) removed come back.

Pixels whose trimmed light matrix is ill-conditioned (deep shadows leave too few samples, or
nearly coplanar ones) start from all their lit (non-dark) samples instead; a reweighting round
that would make a pixel ill-conditioned is not taken (the pixel keeps its last estimate). Pixels
that never get a well-conditioned system fall back to plain least squares and are flagged
(``fallback``, reliability 0).

No sample is dropped silently: the result carries ``support``, the effective number of samples
(sum of weights) per pixel, and a ``reliability`` in ``[0, 1]``.

All normal equations are formed and solved in float64; the results have the dtype of ``images``.
"""
from __future__ import annotations

import dataclasses
import math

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


def _sym3_solve(gram: torch.Tensor, rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form solve of batched symmetric 3x3 systems and their condition numbers.

    ``gram (P, 9)`` row-major symmetric matrices, ``rhs (P, 3)``. Returns ``g (P, 3)`` (zero where
    the system is singular) and the 2-norm condition number ``(P,)`` of the Gram matrix
    (eigenvalues by the trigonometric formula; elementwise, far faster than a batched eigh).
    """
    a, d, e = gram[:, 0], gram[:, 1], gram[:, 2]
    b, f, c = gram[:, 4], gram[:, 5], gram[:, 8]
    # Adjugate (cofactors) and determinant.
    c00, c01, c02 = b * c - f * f, e * f - d * c, d * f - b * e
    c11, c12, c22 = a * c - e * e, d * e - a * f, a * b - d * d
    det = a * c00 + d * c01 + e * c02
    x, y, z = rhs[:, 0], rhs[:, 1], rhs[:, 2]
    adj_rhs = torch.stack([c00 * x + c01 * y + c02 * z, c01 * x + c11 * y + c12 * z,
                           c02 * x + c12 * y + c22 * z], dim=1)
    # Eigenvalues of a symmetric 3x3 (Smith 1961).
    q = (a + b + c) / 3
    p1 = d * d + e * e + f * f
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * p1
    pp = (p2 / 6).sqrt()
    safe = pp.clamp_min(1e-300)
    ba, bb, bc = (a - q) / safe, (b - q) / safe, (c - q) / safe
    bd, be, bf = d / safe, e / safe, f / safe
    r = 0.5 * (ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be))
    phi = torch.acos(r.clamp(-1.0, 1.0)) / 3
    lam_max = q + 2 * pp * torch.cos(phi)
    lam_min = q + 2 * pp * torch.cos(phi + 2 * math.pi / 3)
    lam_min = torch.where(pp > 0, lam_min, q)
    lam_max = torch.where(pp > 0, lam_max, q)
    cond = lam_max.clamp_min(0) / lam_min.clamp_min(1e-300)
    ok = (det.abs() > 1e-14 * lam_max.abs().clamp_min(1e-300) ** 3) & (lam_max > 0)
    g = torch.where(ok[:, None], adj_rhs / torch.where(ok, det, torch.ones_like(det))[:, None],
                    torch.zeros_like(adj_rhs))
    cond = torch.where(ok, cond, torch.full_like(cond, math.inf))
    return g, cond


def _solve_weighted(w: torch.Tensor, intens: torch.Tensor, lights: torch.Tensor, outer: torch.Tensor):
    """Per-pixel weighted normal equations ``(sum w l l^T) g = sum w I l``.

    ``w, intens`` are ``(P, L)`` float64, ``lights (L, 3)``, ``outer (L, 9)``. Returns ``g (P, 3)``
    and the condition number ``(P,)`` of the weighted light matrix (the square root of the Gram's).
    """
    g, cond = _sym3_solve(w @ outer, (w * intens) @ lights)
    return g, cond.sqrt()


def _masked_median_abs(r: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Median of ``|r|`` over the samples with ``w > 0``, per row; 0 for rows without any."""
    # float32 is plenty for a scale estimate and halves the cost of the per-row sort.
    vals = torch.where(w > 0, r.abs(), torch.full_like(r, math.nan)).to(torch.float32)
    med = vals.nanmedian(dim=1).values
    return torch.nan_to_num(med, nan=0.0).to(r.dtype)


def _fit_chunk(
    intens: torch.Tensor,
    lights: torch.Tensor,
    outer: torch.Tensor,
    pinv: torch.Tensor,
    method: str,
    lo: int,
    hi: int,
    shadow_level: float,
    iterations: int,
    tukey: float,
    noise_floor: float,
    max_condition: float,
):
    """Robust fit of one chunk of pixels: ``intens (P, L)`` float64. Returns ``g, w, fallback``."""
    ones = torch.ones_like(intens)
    g_all = intens @ pinv.T  # plain least squares: the same (L^T L)^-1 L^T for every pixel
    if method == "lstsq":
        return g_all, ones, torch.zeros(intens.shape[0], dtype=torch.bool, device=intens.device)

    # One sort gives the rank thresholds and the median; ties at a threshold are all kept.
    srt = intens.sort(dim=1).values
    n_l = intens.shape[1]
    keep = (intens >= srt[:, lo:lo + 1]) & (intens <= srt[:, n_l - 1 - hi:n_l - hi])
    # Relative to the median, not the maximum: one highlight must not make the whole pixel "dark".
    dark = intens <= shadow_level * srt[:, n_l // 2:n_l // 2 + 1]
    w = (keep & ~dark).to(intens.dtype)
    g, cond = _solve_weighted(w, intens, lights, outer)
    bad = ~(cond <= max_condition)
    if bool(bad.any()):
        # Too few trimmed samples left (deep shadows): start those pixels from all lit samples.
        w_lit = (~dark[bad]).to(intens.dtype)
        g_lit, cond_lit = _solve_weighted(w_lit, intens[bad], lights, outer)
        g[bad], w[bad], cond[bad] = g_lit, w_lit, cond_lit
        bad = ~(cond <= max_condition)
    if method == "irls":
        scale = None
        for it in range(iterations):
            # Pixels still without a well-posed estimate restart from plain least squares.
            g_cur = torch.where(bad[:, None], g_all, g)
            pred = g_cur @ lights.T
            resid = intens - pred
            rho = g_cur.norm(dim=1, keepdim=True)
            # Linear regime only: lit by the current fit (n . l > shadow_level) and not black.
            usable = (pred > shadow_level * rho) & (intens > shadow_level * rho)
            if it < 2:  # the scale is re-estimated in the first two rounds, then held fixed
                scale = 1.4826 * _masked_median_abs(resid, w * usable)
            floor = noise_floor * rho[:, 0] + 1e-12
            u = resid / (tukey * torch.maximum(scale, floor)[:, None])
            w_new = torch.where(usable & (u.abs() < 1), (1 - u * u) ** 2, torch.zeros_like(u))
            g_new, cond_new = _solve_weighted(w_new, intens, lights, outer)
            # An update that would make a pixel ill-posed is not taken: it keeps its last estimate.
            ok = cond_new <= max_condition
            if bool(ok.all()):  # the usual case: skip two full-size selects
                g, w, bad = g_new, w_new, torch.zeros_like(bad)
            else:
                g = torch.where(ok[:, None], g_new, g)
                w = torch.where(ok[:, None], w_new, w)
                bad = bad & ~ok
    fallback = bad
    g = torch.where(fallback[:, None], g_all, g)
    w = torch.where(fallback[:, None], ones, w)
    return g, w, fallback


def photometric_stereo(
    images: torch.Tensor,
    light_dirs: torch.Tensor,
    *,
    method: str = "irls",
    trim: tuple[float, float] = (0.1, 0.4),
    shadow_level: float = 0.02,
    iterations: int = 4,
    tukey: float = 4.685,
    noise_floor: float = 1e-3,
    max_condition: float = 100.0,
    chunk_pixels: int = 32768,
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
    trim : (float, float)
        Fractions of darkest and brightest samples dropped per pixel by rank ("trimmed", and the
        start of "irls"); each in ``[0, 1)``, at least 3 samples must remain. Ties at a rank
        threshold are all kept.
    shadow_level : float
        Shadow threshold: samples darker than ``shadow_level`` times the pixel's median (initial
        trim) or than ``shadow_level * |g|`` (reweighting), or predicted below it, get weight 0.
    iterations : int
        Reweighting rounds of "irls".
    tukey : float
        Tukey biweight constant ``c`` (4.685: 95 % efficiency under Gaussian noise).
    noise_floor : float
        Lower bound of the residual scale, relative to the pixel's albedo.
    max_condition : float
        Limit on the condition number of the light matrix (:func:`check_light_directions`) and,
        per pixel, of the weighted light matrix; pixels above it fall back to plain least squares.
    chunk_pixels : int
        Pixels processed at once (bounds the float64 working memory to about
        ``12 * 8 * chunk_pixels * L`` bytes).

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
    if len(trim) != 2 or not all(0.0 <= float(t) < 1.0 for t in trim):
        raise ValueError(f"trim must be two fractions in [0, 1), got {trim}")
    lo, hi = math.floor(trim[0] * n_l), math.floor(trim[1] * n_l)
    if method != "lstsq" and n_l - lo - hi < 3:
        raise ValueError(f"trim={trim} leaves {n_l - lo - hi} of {n_l} samples; at least 3 are needed")
    if not 0.0 <= shadow_level < 1.0:
        raise ValueError(f"shadow_level must be in [0, 1), got {shadow_level}")
    if int(iterations) < 0 or tukey <= 0 or noise_floor < 0 or chunk_pixels < 1:
        raise ValueError(
            f"need iterations >= 0, tukey > 0, noise_floor >= 0, chunk_pixels >= 1; got "
            f"{iterations}, {tukey}, {noise_floor}, {chunk_pixels}"
        )
    check_light_directions(light_dirs, max_condition)

    dev, out_dtype = images.device, images.dtype
    lights = _unit_lights(light_dirs).to(dev)
    outer = (lights[:, :, None] * lights[:, None, :]).reshape(n_l, 9)
    pinv = torch.linalg.pinv(lights)  # (3, L)
    lum = luminance(images).reshape(n_l, h * w)
    # Positive channel weights carry any NaN/Inf of a channel into the luminance: check it there.
    if not torch.isfinite(lum).all():
        bad = int((~torch.isfinite(images)).sum())
        raise ValueError(f"images contains {bad} NaN/Inf values")
    chans = images.reshape(n_l, n_c, h * w)

    n_pix = h * w
    normals = torch.empty(3, n_pix, dtype=torch.float64, device=dev)
    albedo = torch.empty(n_c, n_pix, dtype=torch.float64, device=dev)
    reliability = torch.empty(n_pix, dtype=torch.float64, device=dev)
    support = torch.empty(n_pix, dtype=torch.float64, device=dev)
    fallback = torch.empty(n_pix, dtype=torch.bool, device=dev)
    for start in range(0, n_pix, chunk_pixels):
        sl = slice(start, min(start + chunk_pixels, n_pix))
        intens = lum[:, sl].T.to(torch.float64)  # (P, L)
        g, wts, fb = _fit_chunk(
            intens, lights, outer, pinv, method, lo, hi, shadow_level, int(iterations), tukey,
            noise_floor, max_condition,
        )
        rho = g.norm(dim=1)
        black = rho <= 1e-12
        n = torch.where(black[:, None], torch.tensor([0.0, 0.0, 1.0], dtype=g.dtype, device=dev),
                        g / rho.clamp_min(1e-300)[:, None])
        shade = n @ lights.T  # (P, L): n . l_k
        # Second least squares with n fixed, per channel: rho_c = <w s, I_c> / <w s, s>.
        ws = wts * shade
        denom = (ws * shade).sum(dim=1).clamp_min(1e-300)
        ich = chans[:, :, sl].to(torch.float64)  # (L, C, P), no transposed copy
        albedo[:, sl] = torch.einsum("pl,lcp->cp", ws, ich) / denom[None, :]
        resid = intens - rho[:, None] * shade
        wsum = wts.sum(dim=1)
        rms_r = ((wts * resid * resid).sum(dim=1) / wsum.clamp_min(1e-300)).sqrt()
        rms_i = ((wts * intens * intens).sum(dim=1) / wsum.clamp_min(1e-300)).sqrt()
        fit = (1.0 - rms_r / rms_i.clamp_min(1e-300)).clamp(0.0, 1.0)
        rel = (wsum / n_l) * fit
        rel = torch.where(fb | black, torch.zeros_like(rel), rel)
        normals[:, sl] = n.T
        reliability[sl] = rel
        support[sl] = wsum
        fallback[sl] = fb

    return PhotometricResult(
        normals=normals.reshape(3, h, w).to(out_dtype),
        albedo=albedo.reshape(n_c, h, w).to(out_dtype),
        reliability=reliability.reshape(h, w).to(out_dtype),
        support=support.reshape(h, w).to(out_dtype),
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
            "method", "trim", "shadow_level", "iterations", "tukey", "noise_floor",
            "max_condition", "chunk_pixels",
        }
        if bad:
            raise TypeError(f"unknown photometric_stereo options: {sorted(bad)}")
        self.options = dict(options)

    def forward(self, images: torch.Tensor, light_dirs: torch.Tensor) -> PhotometricResult:
        return photometric_stereo(images, light_dirs, **self.options)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options.items())
