"""Spectral helpers shared by the factor models.

Karhunen–Loève (PCA) decorrelation of spectral planes, for the 2D model variants (MODEL.md "2D
variants": decorrelate the d planes with the eigenvectors of the image's colour covariance, fit d
independent 2D models, synthesize, transform back); Moisan's periodic component; the colour
band-limit factor (a real ``C × C`` matrix per ring, :func:`fit_colour_band`) of the SAR, CAR
and GMRF; the synthesizers' white noise in the frequency domain (:func:`white_spectrum`).
"""
from __future__ import annotations

import functools
import math

import torch

__all__ = [
    "NOISE_KINDS",
    "check_noise_kind",
    "crop_density",
    "fit_colour_band",
    "half_weights",
    "kl_basis",
    "kl_forward",
    "kl_inverse",
    "match_plane_power",
    "moisan_crop_density",
    "moisan_torus_density",
    "optimal_smooth_share",
    "periodic_component",
    "periodic_spectrum",
    "plane_power",
    "white_spectrum",
]

# The synthesizers' white noise (:func:`white_spectrum`): "phase" gives every frequency its root
# mean power and a uniform phase (random-phase noise: each draw has the model's power spectrum and,
# for one plane, its variance exactly); "gaussian" is the Gaussian field.
NOISE_KINDS = ("phase", "gaussian")
DEFAULT_NOISE = "phase"


def kl_basis(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image plane means and orthonormal KL basis (eigenvectors of the colour covariance).

    Shape:
        x: ``(B, C, H, W)``; returns mean ``(B, C)`` and basis ``(B, C, C)`` (columns are
        eigenvectors, largest variance first), both float64.

    Examples
    --------
    >>> m, U = kl_basis(torch.rand(2, 3, 8, 8))
    >>> U.shape
    torch.Size([2, 3, 3])
    """
    y = x.to(torch.float64)
    mean = y.mean(dim=(-2, -1))
    z = (y - mean[..., None, None]).flatten(2)  # (B, C, N)
    cov = z @ z.transpose(1, 2) / z.shape[-1]
    _, evecs = torch.linalg.eigh(cov)
    evecs = evecs.flip(-1)
    # Fix the sign so the basis is deterministic: largest-magnitude entry of each column positive.
    idx = evecs.abs().argmax(dim=1, keepdim=True)
    sign = torch.sign(torch.gather(evecs, 1, idx))
    sign[sign == 0] = 1
    return mean, evecs * sign


def kl_forward(x: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Decorrelated planes ``Z = U^T (Y - mean)``, float64. Shape: ``(B, C, H, W)``."""
    y = x.to(torch.float64) - mean.to(torch.float64)[..., None, None]
    return torch.einsum("bcd,bchw->bdhw", basis.to(torch.float64), y)


def kl_inverse(z: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Back-transform ``Y = U Z + mean`` (in the dtype of ``z``). Shape: ``(B, C, H, W)``."""
    y = torch.einsum("bcd,bdhw->bchw", basis.to(z.dtype), z)
    return y + mean.to(z.dtype)[..., None, None]


def periodic_component(x: torch.Tensor) -> torch.Tensor:
    """Periodic part of Moisan's periodic + smooth decomposition over the last two dims, float64.

    A torus model fitted to a non-periodic crop sees the jumps across its borders as texture
    (a cross of spurious power up to the Nyquist frequency, which a band-limited image does not
    have). The smooth part solves a Poisson equation driven by those jumps; ``x − smooth``
    tiles without seams and keeps the texture. L. Moisan, J. Math. Imaging Vis. 39, 2011.

    Shape:
        ``(..., H, W) -> (..., H, W)``.

    Examples
    --------
    >>> x = torch.linspace(0, 1, 16).expand(16, 16)  # a ramp: all border jump, no texture
    >>> float(periodic_component(x).std()) < 0.1 * float(x.std())
    True
    """
    u = x.to(torch.float64)
    return u - torch.fft.irfft2(_smooth_spectrum(u), s=u.shape[-2:])


def periodic_spectrum(x: torch.Tensor) -> torch.Tensor:
    """``rfft2`` of :func:`periodic_component` ``(x)``, float64 → complex128 ``(..., H, W // 2 + 1)``.

    The smooth part's spectrum is subtracted from that of ``x``: one forward FFT, no inverse.
    """
    u = x.to(torch.float64)
    return torch.fft.rfft2(u) - _smooth_spectrum(u)


def _smooth_spectrum(u: torch.Tensor) -> torch.Tensor:
    """``rfft2`` of the smooth part of Moisan's decomposition of float64 ``u``."""
    h, w = u.shape[-2:]
    # The jump image v is zero but on the four borders (v[0] = a, v[-1] = -a, v[:, 0] = b,
    # v[:, -1] = -b), so its DFT is two outer products of 1-D DFTs: no 2-D forward FFT.
    a = torch.fft.rfft(u[..., -1, :] - u[..., 0, :])  # (..., w // 2 + 1)
    b = torch.fft.fft(u[..., :, -1] - u[..., :, 0])  # (..., h)
    p1, p2 = _smooth_kernels(h, w, u.dtype, str(u.device), True)
    s_hat = a.unsqueeze(-2) * p1
    s_hat += b.unsqueeze(-1) * p2
    return s_hat


@functools.lru_cache(maxsize=16)
def _smooth_kernels(h: int, w: int, dtype: torch.dtype, device: str, half: bool
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(1 − e^{iθ}) / D`` and ``(1 − e^{iφ}) / D`` on the rfft half grid (``half``) or the full
    grid (``D`` the Laplacian's symbol; 0 at DC, whose smooth part is free): the smooth part's
    spectrum is ``a·p1 + b·p2``."""
    q = 2 * math.pi * torch.arange(h, dtype=dtype, device=device) / h
    r = 2 * math.pi * torch.arange(w // 2 + 1 if half else w, dtype=dtype, device=device) / w
    denom = 2 * torch.cos(q)[:, None] + 2 * torch.cos(r)[None, :] - 4
    denom[0, 0] = 1.0
    inv = 1 / denom
    inv[0, 0] = 0.0
    return (1 - torch.exp(1j * q))[:, None] * inv, (1 - torch.exp(1j * r))[None, :] * inv


def _lags(c: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, ...]:
    """The lags ``−(H−1)..H−1``, ``−(W−1)..W−1`` of an ``H × W`` crop and their pixel pairs, after
    checking that the covariance grid of ``c (..., G1, G2)`` holds them."""
    G1, G2 = c.shape[-2:]
    if G1 < 2 * H - 1 or G2 < 2 * W - 1:
        raise ValueError(f"a {H}x{W} crop needs covariance lags up to ({H - 1}, {W - 1}): a grid of at least "
                         f"({2 * H - 1}, {2 * W - 1}), got ({G1}, {G2})")
    dn, dx = torch.arange(1 - H, H, device=c.device), torch.arange(1 - W, W, device=c.device)
    return dn, dx, (H - dn.abs()).to(c.dtype), (W - dx.abs()).to(c.dtype)


def _crop_uu(c: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``E[û û*]`` of an ``H × W`` crop of the stationary field with covariance ``c (..., G1, G2)``
    (lag ``Δ`` at index ``Δ mod G``, ``G ≥ 2H − 1, 2W − 1``): the lags weighted by their pixel
    pairs, folded onto the crop's grid, one FFT. Complex ``(..., H, W)``."""
    G1, G2 = c.shape[-2:]
    dn, dx, tn, tx = _lags(c, H, W)
    v = c[..., dn % G1, :][..., dx % G2] * tn[:, None] * tx
    v = v.new_zeros(*v.shape[:-2], H, v.shape[-1]).index_add_(v.dim() - 2, dn % H, v)
    v = v.new_zeros(*v.shape[:-1], W).index_add_(v.dim() - 1, dx % W, v)
    return torch.fft.fft2(v)


def crop_density(c: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Expected periodogram ``E[|û|²] / (HW)`` of an ``H × W`` crop of a stationary field (its
    density convolved with the crop's Fejér kernels), from its covariance ``c (..., G1, G2)`` as
    :func:`moisan_crop_density` takes it. Real ``(..., H, W)`` for auto-covariances."""
    return _crop_uu(c, H, W).real / (H * W)


def moisan_crop_density(c: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Expected cross-periodogram of the Moisan periodic components of an ``H × W`` crop.

    For a stationary field with cross-covariances ``c_ij(Δ) = E[u_i(t + Δ) u_j(t)]`` the
    periodic component ``p = u − s`` of a crop (:func:`periodic_component`) is linear in the
    crop, so ``K_ij(k) = E[p̂_i(k) p̂_j(k)*] / (HW)`` is a sum of covariance terms: with
    ``α = 1 − e^{iθ}``, ``β = 1 − e^{iφ}`` (``θ = 2πq/H``, ``φ = 2πr/W``), ``b = 1 / (2cos θ +
    2cos φ − 4)`` (0 at DC) and the smooth part ``ŝ = b (α R̂ + β Ĉ)`` driven by the row jumps
    ``R̂`` (last row − first) and the column jumps ``Ĉ``::

        HW·K = E[ûû*] − E[ûŝ*] − E[ŝû*] + E[ŝŝ*]

    each a (folded) DFT of ``c`` weighted by the number of pixel pairs at a lag: ``O(HW log)``.
    A crop's Moisan spectrum is *not* the field's density: on a band-limited (blurred) crop
    the border jumps' leakage lifts its highest rings by 2-4 dB. So a model fitted to a crop's
    Moisan spectrum ``T`` should satisfy ``K(S) = T`` (:func:`fit_colour_band`). Checked
    against Monte Carlo crops (tests).

    Shape:
        ``c (..., C, C, G1, G2)`` real, lag ``Δ`` at index ``Δ mod G`` (a torus covariance on a
        grid with ``G1 ≥ 2H − 1``, ``G2 ≥ 2W − 1``: e.g. ``irfft2`` of the density on the doubled
        grid) → complex ``(..., C, C, H, W)`` on the crop's full DFT grid.
    """
    G1, G2 = c.shape[-2:]
    dt, dev = c.dtype, c.device
    dn, dx, tn, tx = _lags(c, H, W)  # (tn, tx: pixel pairs at each lag)
    n, x = torch.arange(H, device=dev), torch.arange(W, device=dev)

    def fold(v: torch.Tensor, m: int, dim: int) -> torch.Tensor:  # lags −(m−1)..(m−1) summed mod m
        v = v.movedim(dim, -1)
        out = v.new_zeros(*v.shape[:-1], m).index_add_(v.dim() - 1, torch.arange(1 - m, m, device=dev) % m, v)
        return out.movedim(-1, dim)

    def at(rows, cols):  # c at lag rows (·) × cols (·)
        return c[..., rows % G1, :][..., cols % G2]

    UU = _crop_uu(c, H, W)
    RR = torch.fft.fft(fold((2 * at(dn[H - 1:H], dx) - at(dn[-1:], dx) - at(dn[:1], dx))[..., 0, :] * tx, W, -1))
    CC = torch.fft.fft(fold((2 * at(dn, dx[W - 1:W]) - at(dn, dx[-1:]) - at(dn, dx[:1]))[..., 0] * tn, H, -1))
    G = (at(H - 1 - n, x - W + 1) - at(H - 1 - n, x) - at(-n, x - W + 1) + at(-n, x))  # E[row jump(x) col jump(n)]
    RC = torch.fft.ifft(torch.fft.fft(G, dim=-1), dim=-2) * H  # Σ G(n, x) e^{−iφx + iθn}
    UR = torch.fft.fft(torch.fft.fft(fold((at(n - H + 1, dx) - at(n, dx)) * tx, W, -1), dim=-1), dim=-2)
    UC = torch.fft.fft(torch.fft.fft(fold((at(dn, x - W + 1) - at(dn, x)) * tn[:, None], H, -2), dim=-2), dim=-1)
    # ŝ = p1 R̂ + p2 Ĉ with periodic_component's own kernels (p1 = α b, p2 = β b; b real)
    p1, p2 = _smooth_kernels(H, W, dt, str(dev), False)
    tr = lambda v: v.transpose(-3, -4)  # (i, j) → (j, i)
    SS = (p1.abs() ** 2 * RR[..., None, :] + p2.abs() ** 2 * CC[..., :, None]
          + p1 * p2.conj() * RC + p2 * p1.conj() * tr(RC).conj())
    US = p1.conj() * UR + p2.conj() * UC  # E[û_i ŝ_j*]
    return (UU - US - tr(US).conj() + SS) / (H * W)


def moisan_torus_density(S: torch.Tensor, W: int) -> torch.Tensor:
    """Expected cross-periodogram of the Moisan periodic component of a torus tile, in closed form.

    For a stationary field on the ``H × W`` torus (a seamless tile) with cross-spectral density
    ``S(k)`` at the tile's own frequencies, ``E[û(k) û(k')*] = HW S(k) δ``, the border jumps are
    sums of one column (row jumps) or one row (column jumps) of ``û``:
    ``R̂(r) = −(1/H) Σ_q ᾱ_q û(q, r)``, ``Ĉ(q) = −(1/W) Σ_r β̄_r û(q, r)``. So the smooth part's
    covariances with ``û`` and with itself are local, and with ``a = |α|² = 2 − 2cos θ``,
    ``c = |β|² = 2 − 2cos φ``, ``b = −1 / (a + c)`` (0 at DC)::

        K(q, r) = S(q, r) (1 + 2b (a/H + c/W) + 2b² a c / HW)
                  + b² (a RR(r) + c CC(q)) / HW,
        RR(r) = (W/H) Σ_q a_q S(q, r),   CC(q) = (H/W) Σ_r c_r S(q, r)

    ``O(HW)``: the same as :func:`moisan_crop_density` of the tile's covariance repeated
    2 × 2 (:func:`_moisan_covariance`'s ``"torus"`` view; tested), without the doubled grid's
    FFTs and lag gathers.

    Shape:
        ``S (..., H, W // 2 + 1)`` on the tile's rfft half grid (the density of a real field:
        ``S(−k) = conj S(k)`` element-wise) → ``K`` of the same shape and dtype.
    """
    H, Wr = S.shape[-2:]
    if Wr != W // 2 + 1:
        raise ValueError(f"S has {Wr} columns, the rfft half grid of width {W} has {W // 2 + 1}")
    rdt = S.real.dtype if S.is_complex() else S.dtype
    dev = S.device
    a = (2 - 2 * torch.cos(2 * math.pi * torch.arange(H, dtype=rdt, device=dev) / H))[:, None]
    c = (2 - 2 * torch.cos(2 * math.pi * torch.arange(Wr, dtype=rdt, device=dev) / W))[None, :]
    d = a + c
    d[0, 0] = 1.0
    b = -1 / d
    b[0, 0] = 0.0
    N = H * W
    RR = (W / H) * (a * S).sum(-2, keepdim=True)
    # Σ over the full row: the interior columns r and −r (S(q, −r) = conj S(−q, r)), the
    # self-conjugate ones (0, where c = 0, and W/2 for even W) once.
    last = (W - 1) // 2
    A = (c[:, 1:last + 1] * S[..., 1:last + 1]).sum(-1)
    A = A + A[..., _neg_rows(H, dev)].conj() if S.is_complex() else A + A[..., _neg_rows(H, dev)]
    if W % 2 == 0:
        A = A + 4 * S[..., -1]
    CC = (H / W) * A[..., None]
    return S * (1 + 2 * b * (a / H + c / W) + 2 * b * b * a * c / N) + b * b * (a * RR + c * CC) / N


def half_weights(W: int, device) -> torch.Tensor:
    """Multiplicity of each rfft column in the full grid (1 for the self-conjugate ones)."""
    w = torch.full((W // 2 + 1,), 2.0, dtype=torch.float64, device=device)
    w[0] = 1.0
    if W % 2 == 0:
        w[-1] = 1.0
    return w


# ---------------------------------------------------------------------------- colour band-limit factor
def _radial_filter(radial: torch.Tensor | None, size, half: bool = False) -> torch.Tensor | None:
    """The colour band-limit factor ``M(|f|)`` on the grid of ``size``: real ``(B, H, W, C, C)``
    (``W // 2 + 1`` columns with ``half``), or None.

    ``radial (B, K, C, C)`` holds ``M`` at :data:`torchbtf.models.sar.RADIAL_NODES`; in between it
    is interpolated linearly in ``|f|`` (a convex combination: ``M S Mᵀ`` stays a density) and held
    constant outside, as :func:`torchbtf.models.sar.radial_gain` does for the SAR's gains.
    """
    if radial is None:
        return None
    from .sar import RADIAL_RINGS

    H, W = size
    dev = radial.device
    K = radial.shape[1]
    f1 = torch.fft.fftfreq(H, dtype=torch.float64, device=dev)
    f2 = (torch.fft.rfftfreq if half else torch.fft.fftfreq)(W, dtype=torch.float64, device=dev)
    f = torch.sqrt(f1[:, None] ** 2 + f2[None, :] ** 2)
    pos = (f * (2 * RADIAL_RINGS) - 0.5).clamp(0, K - 1)
    lo = pos.floor().long().clamp(max=K - 1)
    hi = (lo + 1).clamp(max=K - 1)
    t = (pos - lo)[None, :, :, None, None]
    R = radial.to(torch.float64)
    return R[:, lo] * (1 - t) + R[:, hi] * t


# Rounds of the band fits' correction for the crop's Moisan spectrum (moisan_crop_density):
# fit_colour_band's ``fine`` and the SAR's per-component gains. Measured (benchmarks/
# real_textures.py, SAR, 96² crops, median spec dB native/upsample2/blur/JPEG): the gains'
# rounds (the grey crops) 0.87 / 1.11 / 1.81 / 0.85 → 0.87 / 0.96 / 1.38 / 0.85; 3 rounds
# gain most of it (6: within 0.05 dB).
MOISAN_ROUNDS = 3
# The rounds are skipped for an image whose model tiles' expected Moisan ring powers (the plane
# traces) are all within this of the density's: measured, native and JPEG crops 0.02-0.1 dB
# (96² and 256²), blurred and upsampled ones 0.6-5 dB.
MOISAN_MIN_GAP_DB = 0.25


def _moisan_gap_db(K: torch.Tensor, S: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The largest ``|10 log10(K / S)|`` over the valid rings, per image: ``(B, K) → (B,)``."""
    g = (10 * torch.log10(K.clamp_min(1e-300) / S.clamp_min(1e-300))).abs()
    return torch.where(valid & torch.isfinite(g), g, torch.zeros_like(g)).amax(-1)


def _tile_gap(Rt: torch.Tensor, Ff: torch.Tensor, bgrid: tuple[int, int], size: tuple[int, int]
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ring means of the traces of a tile's expected Moisan spectrum and of the model's density
    ``M(|f|) F Fᴴ Mᵀ``, ``(B, K)`` each, and the rings with frequencies ``(K,)``: the quick test
    of whether the Moisan rounds have anything to correct. On the band grid's even frequencies
    (a tile of half its size) where its sides are even and at least 64, the gap scaled to the
    crop's ``size`` as the rounds scale it. ``Rt (B, K, C, C)``, ``Ff (B, h, w // 2 + 1, C, C)``.
    """
    h, w = bgrid
    sub = 2 if h % 2 == 0 and w % 2 == 0 and min(h, w) >= 64 else 1
    hs, ws = h // sub, w // sub
    G = _radial_filter(Rt, (hs, ws), half=True).to(Ff.dtype) @ Ff[:, ::sub, ::sub]
    t = torch.view_as_real(G).square().sum((-3, -2, -1)) if G.is_complex() else G.square().sum((-2, -1))
    S, K = _moisan_view(t, (hs, ws), "torus", size)
    tw = _ring_weight(hs, ws, str(t.device))
    return _ring_sums(K, ws) / tw.clamp_min(1e-300), _ring_sums(S, ws) / tw.clamp_min(1e-300), tw > 0


# Whose Moisan spectrum the rounds match to the crop's: "torus" (default), a synthesized tile of
# the crop's size (seamless: its periodic component still loses a smooth part driven by its wrap
# differences, which lifts a blurred tile's highest rings by 2-3 dB); "crop", a crop of the
# model's field (its border jumps' leakage). Measured on 22 real crops x 4 versions (SAR, spec
# medians native/upsample2/blur/JPEG): the crop view 0.54 / 0.90 / 1.19 / 0.51 dB on
# benchmarks/real_textures.py and 0.71 / 1.29 / 1.39 / 0.58 on 14 other crops, the torus view
# 0.53 / 0.74 / 1.06 / 0.49 and 0.51 / 1.07 / 1.28 / 0.54; the crop view fits a crop of a larger
# synthesis better on some (brick blur 1.04 against 1.76 dB), and on smooth crops its leakage
# estimate took the tile 7 dB below the crop's knee (cell: 2.20 against 0.39 dB).
MOISAN_VIEW = "torus"
MOISAN_VIEWS = ("torus", "crop")


def _moisan_covariance(Sf: torch.Tensor, size: tuple[int, int], view: str | None = None) -> torch.Tensor:
    """The covariance on the doubled grid ``(..., 2H, 2W)`` that :func:`moisan_crop_density` takes,
    from the density ``Sf (..., 2H, W + 1)`` on the rfft half grid of ``(2H, 2W)``: that of the
    stationary field (``view="crop"``) or of its tile of size ``(H, W)`` wrapped around
    (``"torus"``: the density at the tile's own frequencies, its covariance repeated 2 × 2).
    Default :data:`MOISAN_VIEW`."""
    view = MOISAN_VIEW if view is None else view
    if view not in MOISAN_VIEWS:
        raise ValueError(f"view must be one of {MOISAN_VIEWS}, got {view!r}")
    H, W = size
    if view == "crop":
        return torch.fft.irfft2(Sf, s=(2 * H, 2 * W))
    rep = (1,) * (Sf.dim() - 2) + (2, 2)
    return torch.fft.irfft2(Sf[..., ::2, ::2], s=(H, W)).repeat(*rep)


def _moisan_view(Sf: torch.Tensor, tile: tuple[int, int], view: str | None = None,
                 size: tuple[int, int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's density and its view's expected Moisan spectrum, on the tile's rfft half grid.

    ``view`` (default :data:`MOISAN_VIEW`): ``"torus"``, ``Sf (..., h, w // 2 + 1)`` the density
    at a tile's own frequencies (:func:`moisan_torus_density`); ``"crop"``, ``Sf (..., 2h, w + 1)``
    on the doubled grid's half grid, whose covariance (:func:`_moisan_covariance`)
    :func:`moisan_crop_density` takes. Returns ``(S, K)``, both ``(..., h, w // 2 + 1)``.
    ``size``: the crop's, where larger than the ``tile`` (torus view): the gap ``K − S`` of a tile
    is ∝ 1 / its side (the border terms of :func:`moisan_torus_density` are ``1/H``, ``1/W`` times
    means over the frequencies), so the tile's gap is scaled by ``sqrt(hw / HW)`` (measured: within
    0.35 dB of the exact gap at 256², 128² and 96 × 128, for gaps up to 22 dB; tested).
    Shape: ``Sf (..., C, C, ·, ·)`` for the crop view (the cross-spectra; ``C = 1`` for one plane).
    """
    view = MOISAN_VIEW if view is None else view
    h, w = tile
    if view == "torus":
        K = moisan_torus_density(Sf, w)
        if size is not None and tuple(size) != (h, w):
            K = Sf + math.sqrt(h * w / (size[0] * size[1])) * (K - Sf)
        return Sf, K
    K = moisan_crop_density(_moisan_covariance(Sf, tile, view), h, w)[..., : w // 2 + 1]
    return Sf[..., ::2, ::2], K


def _sym_sqrt(A: torch.Tensor, inverse: bool = False, both: bool = False):
    """``A^{±1/2}`` of symmetric PSD ``(..., C, C)`` (eigenvalues floored at 1e-12 of the largest).

    Normalised by the trace first (eigh of a badly scaled matrix may not converge). ``both``:
    the pair ``(A^{1/2}, A^{-1/2})`` from one eigendecomposition."""
    tr = torch.diagonal(A, dim1=-2, dim2=-1).sum(-1).abs().clamp_min(1e-300)[..., None, None]
    e, V = torch.linalg.eigh(torch.nan_to_num(0.5 * (A + A.transpose(-1, -2)) / tr))
    e = e.clamp_min(1e-12 * e.amax(-1, keepdim=True).clamp_min(1e-300))
    Vt = V.transpose(-1, -2)
    if both:
        r = e.sqrt()
        return (V * r[..., None, :]) @ Vt * tr.sqrt(), (V / r[..., None, :]) @ Vt * tr.rsqrt()
    return (V * (e.rsqrt() if inverse else e.sqrt())[..., None, :]) @ Vt * tr.rsqrt().pow(1 if inverse else -1)


def _congruence_root(S: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """The symmetric PSD ``X`` with ``X S X = T`` for SPD ``S`` and PSD ``T`` ``(..., C, C)``.

    ``X = S^{-1/2} (S^{1/2} T S^{1/2})^{1/2} S^{-1/2}``, computed as ``L^{-T} (Lᵀ T L)^{1/2} L^{-1}``
    with ``S = L Lᵀ`` (Cholesky): the same matrix, one eigendecomposition instead of two.
    Where the Cholesky factorisation fails (``S`` numerically singular) the two square roots'
    form is used, with their eigenvalue floor.
    """
    L, info = torch.linalg.cholesky_ex(S)
    bad = info != 0
    if bool(bad.any()):
        L = torch.where(bad[..., None, None], torch.eye(S.shape[-1], dtype=S.dtype, device=S.device), L)
    Y = _sym_sqrt(L.transpose(-1, -2) @ T @ L)
    Li = torch.linalg.solve_triangular(L, torch.eye(S.shape[-1], dtype=S.dtype, device=S.device).expand_as(L),
                                       upper=False)
    X = Li.transpose(-1, -2) @ Y @ Li
    if bool(bad.any()):
        Sh, Si = _sym_sqrt(S[bad], both=True)
        X[bad] = Si @ _sym_sqrt(Sh @ T.expand_as(S)[bad] @ Sh) @ Si
    return X


@functools.lru_cache(maxsize=16)
def _ring_layout(H: int, W: int, device: str):
    """The band fit's rings on the rfft half grid of ``(H, W)`` (cached): each frequency's ring
    and twin weight (0 at DC), the frequencies in ring order, the rings' cumulative counts and
    the square roots of the weights in that order."""
    from .sar import RADIAL_NODES, _ring_index

    f1 = torch.fft.fftfreq(H, dtype=torch.float64, device=device)
    f2 = torch.fft.rfftfreq(W, dtype=torch.float64, device=device)
    idx, wt = _ring_index(torch.sqrt(f1[:, None] ** 2 + f2[None, :] ** 2), W)
    idx, wt = idx.flatten(), wt.flatten() * (idx.flatten() >= 0)
    keep = (idx >= 0).nonzero().flatten()
    order = keep[torch.sort(idx[keep], stable=True).indices]
    counts = torch.bincount(idx[keep], minlength=len(RADIAL_NODES)).cumsum(0).tolist()
    return idx, wt, order, counts, wt[order].sqrt()


SHARE_STEPS = 64  # the grid of shares in [0, 1] that optimal_smooth_share searches


def _lift_lowest_ring(target: torch.Tensor, ring_weight: torch.Tensor, extra: torch.Tensor, n: int) -> torch.Tensor:
    """``target (B, K, ...)`` (ring means of ``|Ẑ|² / n``) with the variance ``extra (B, ...)`` added to
    its lowest ring (a new tensor): the band fits' place for the crop's smooth part."""
    out = target.clone()
    out[:, 0] += extra.to(out.dtype) * n / ring_weight[0].clamp_min(1e-300)
    return out


def optimal_smooth_share(ring_power: torch.Tensor, ring_weight: torch.Tensor, extra: torch.Tensor, n: int,
                         rings: int | None = None) -> torch.Tensor:
    """The share ``t (B,)`` of a crop's smooth-part variance that the band fit puts into the lowest ring.

    A stationary model cannot hold the crop's smooth part (the gradient that its Moisan periodic
    component lacks), yet its variance is matched to the crop's. Of the excess ``E = extra``, the
    share ``t`` goes into the lowest ring and the variance calibration spreads the rest over
    every ring (a power gain ``u = (V + E) / (V + t E)``). ``t`` minimises the sum over the
    metric's rings of the squared dB gaps to the periodic planes' ring powers,
    ``dB(u (v₀ + t E) / v₀)² + (R − 1) dB(u)²``, on a grid of :data:`SHARE_STEPS` shares: little
    excess goes where it costs least spread thin, a large one into the lowest ring (its gap grows
    only as the log). Measured on 22 real crops × 4 versions: docs/real_textures_heldout.md.

    Parameters
    ----------
    ring_power : Tensor
        ``(B, K)`` ring means of the periodic planes' periodogram ``|Ẑ|² / n`` (summed over planes).
    ring_weight : Tensor
        ``(K,)`` frequencies per ring (conjugate twins counted twice).
    extra : Tensor
        ``(B,)`` the smooth-part variance (the crop's minus its periodic component's).
    n : int
        Pixels of the crop.
    rings : int, optional
        The metric's rings among the first of ``K`` (default: all but the last, the corners).

    Shape:
        ``(B, K), (K,), (B,) → (B,)`` float64.

    Examples
    --------
    >>> w = torch.full((17,), 36.0)
    >>> flat = torch.ones(1, 17)  # every ring the same power: spread a small excess thin
    >>> optimal_smooth_share(flat, w, torch.tensor([0.01 * 17 * 36 / 1024]), 1024).item()
    0.0
    >>> low = torch.tensor([[100.0] + [0.01] * 16])  # the power in the lowest ring: put it there
    >>> optimal_smooth_share(low, w, torch.tensor([3600 / 1024]), 1024).item()
    1.0
    """
    P = ring_power.to(torch.float64)
    K = P.shape[-1]
    R = K - 1 if rings is None else int(rings)
    v = P * ring_weight.to(torch.float64) / n  # the variance in each ring
    V, v0 = v.sum(1), v[:, 0].clamp_min(1e-300)
    E = extra.to(torch.float64).clamp_min(0)
    valid = int((ring_weight[:R] > 0).sum())
    t = torch.linspace(0, 1, SHARE_STEPS + 1, dtype=torch.float64, device=P.device)
    u = (V + E)[:, None] / (V[:, None] + t * E[:, None]).clamp_min(1e-300)
    d0 = 10 * torch.log10(u * (v0[:, None] + t * E[:, None]) / v0[:, None])
    du = 10 * torch.log10(u)
    cost = d0 ** 2 + (valid - 1) * du ** 2
    return t[cost.argmin(1)]


def fit_colour_band(raw: torch.Tensor, Fm: torch.Tensor, iters: int = 8, periodic: torch.Tensor | None = None,
                    smooth_share: float | torch.Tensor | None = None, fine: torch.Tensor | None = None,
                    rounds: int = MOISAN_ROUNDS, spectrum: torch.Tensor | None = None,
                    shares: list | None = None, moisan: bool = False, view: str | None = None) -> torch.Tensor:
    """The colour band-limit factor ``radial (B, K, C, C)`` of a model with synthesis filter ``Fm``.

    ``raw (B, C, H, W)``: the zero-mean training planes; ``Fm``: the model's synthesis filter
    ``F`` (``F Fᴴ`` its density) on the rfft half grid of the band grid
    ``(min(H, 96), min(W, 96))``, complex ``(B, h, wr, C, C)``.

    Per ring of :func:`torchbtf.models.sar._ring_index` (the metric's 16 rings and the corners) the
    target ``T_k`` is the ring mean of the real cross-periodogram ``Re(Ẑ_i Ẑ_j*) / N`` of the
    planes' periodic components plus, in the lowest ring, the share
    ``smooth_share`` (a float or one per image ``(B,)``; default
    :data:`torchbtf.models.sar.BAND_SMOOTH_SHARE`, ``None``: per image
    :func:`optimal_smooth_share` of the planes' traces) of the crop's smooth-part covariance
    (as the SAR's gains); ``shares``: a list the shares used ``(B,)`` are appended to. Fixed
    point on the node matrices: ``M_k ← X_k M_k`` with ``X_k`` the symmetric solution of
    ``X S_k X = T_k`` (``S_k``: the ring mean of ``M F Fᴴ Mᵀ``,
    ``X = S^{-1/2}(S^{1/2} T S^{1/2})^{1/2} S^{-1/2}``), exact for a density constant over a ring.
    The estimators then fold one amplitude per plane into the rows (the exact variance).
    ``periodic``: the planes' periodic components when already computed (or the planes
    themselves, for a toroidal sample: no smooth part); ``spectrum``: their ``rfft2``, where the
    caller has it. Shared by the SAR, CAR and GMRF.

    ``moisan``: the target is the crop's *Moisan* spectrum,
    which is not the material's density but its image under the Moisan operator; so ``rounds``
    times the target is moved, per ring, by the gap between the model's density and the expected
    Moisan spectrum of its tiles of the crop's size (``view`` ``"torus"``, default
    :data:`MOISAN_VIEW`: :func:`moisan_torus_density`, from ``Fm``) or of its crops (``"crop"``:
    :func:`moisan_crop_density`, from ``fine``, the filter on the rfft half grid of the doubled
    crop, complex ``(B, 2H, W + 1, C, C)``, crops within the band grid only; passing ``fine``
    implies ``moisan``; a crop larger than the band grid takes the gap of a band-grid tile,
    scaled to its size)
    (``T ← ring(S) + T⁰ − ring(K(S))``, or the congruence ``T ← X ring(S) X`` with
    ``X ring(K(S)) X = T⁰`` where that difference is not positive definite) and the factor
    refitted: those tiles or crops then have the crop's Moisan spectrum.
    """
    from .sar import (
        BAND_SMOOTH_SHARE,
        RADIAL_NODES,
        _radial_fit_setup,
        band_grid,
    )

    B, C, H, W = raw.shape
    K = len(RADIAL_NODES)
    raw = raw.to(torch.float64)
    if spectrum is not None:
        if periodic is None or spectrum.shape != (B, C, H, W // 2 + 1):
            raise ValueError(f"spectrum {tuple(spectrum.shape)} must be the rfft2 of the periodic planes "
                             f"{(B, C, H, W)}")
        Z = spectrum.to(torch.complex128).clone()
    elif periodic is None:  # the periodic component's spectrum directly (no inverse FFT)
        Z = periodic_spectrum(raw)
    else:
        Z = torch.fft.rfft2(periodic.to(torch.float64))
    Z[..., 0, 0] = 0  # zero mean
    # Ring sums of the real cross-periodogram Re(Z_i Z_j*) (twins counted twice): per ring the
    # Gram matrix of the planes' real and imaginary parts over its frequencies, one bmm each
    # (the frequencies gathered ring by ring once): one pass over the spectrum.
    _, _, order, counts, sw = _ring_layout(H, W, str(raw.device))
    X = torch.view_as_real(Z).reshape(B, C, -1, 2)[:, :, order] * sw[:, None]  # (B, C, n, 2)
    sums = []  # (B, C, C) per ring
    for a, b in zip([0, *counts[:-1]], counts):
        x = X[:, :, a:b].reshape(B, C, -1)
        sums.append(x @ x.transpose(1, 2))
    sums = torch.stack(sums, 1)  # (B, K, C, C)
    tw = _ring_weight(H, W, str(raw.device))
    T = sums / (H * W) / tw.clamp_min(1e-300)[:, None, None]
    # The crop's smooth part: the planes' covariance minus their periodic components' (Parseval).
    smooth = (torch.einsum("bihw,bjhw->bij", raw, raw) - sums.sum(1) / (H * W)) / (H * W)
    share = BAND_SMOOTH_SHARE if smooth_share is None else smooth_share
    if share is None:  # per image, from the traces (optimal_smooth_share)
        share = optimal_smooth_share(torch.diagonal(T, dim1=-2, dim2=-1).sum(-1), tw,
                                     torch.diagonal(smooth, dim1=-2, dim2=-1).sum(-1), H * W)
    share = torch.as_tensor(share, dtype=torch.float64, device=raw.device).expand(B)
    if shares is not None:
        shares.append(share)
    T = _lift_lowest_ring(T, tw, share[:, None, None] * smooth, H * W)
    bgrid = band_grid(H, W)
    # M depends on |f| only and is real: Re(M F Fᴴ Mᵀ) = M Re(F Fᴴ) Mᵀ, so the model's density is
    # summed over each distinct |f| of the band grid once (sar._radial_fit_setup), and every
    # round works on those few hundred |f| instead of the grid.
    inv, mw, A, interp, msum = _radial_fit_setup(bgrid, raw.device)
    Fr = torch.view_as_real(Fm.to(torch.complex128).reshape(B, -1, C, C))  # (B, n, C, C, 2)
    S0 = torch.einsum("bnikr,bnjkr->bnij", Fr, Fr) * mw[None, :, None, None]
    S0 = S0.new_zeros(B, A.shape[1], C, C).index_add_(1, inv, S0)  # (B, R, C, C)
    valid = (tw > 0) & (msum > 0)
    Rt = T.new_zeros(B, K, C, C) + torch.eye(C, dtype=torch.float64, device=T.device)

    def fixed_point(Rt, T):
        for _ in range(iters):
            Mu = (Rt.permute(0, 2, 3, 1).reshape(B * C * C, K) @ interp).reshape(B, C, C, -1).permute(0, 3, 1, 2)
            S = torch.einsum("kr,brij->bkij", A, Mu @ S0 @ Mu.transpose(-1, -2))
            Rt = torch.where(valid[None, :, None, None], _congruence_root(S, T) @ Rt, Rt)
        return Rt

    Rt = fixed_point(Rt, T)
    torus = (MOISAN_VIEW if view is None else view) == "torus"
    if (moisan or fine is not None) and rounds > 0 and (bgrid == (H, W) or torus):
        T0 = T
        h, w = bgrid
        if torus:  # a tile of the band grid's size (its gap scaled to the crop's): the band grid's filter
            Ff, gsize = Fm.to(torch.complex128).reshape(B, h, w // 2 + 1, C, C), bgrid
        elif fine is None:
            raise ValueError("the crop view of the Moisan rounds needs the filter on the doubled grid (fine=)")
        else:
            Ff, gsize = fine.to(torch.complex128).reshape(B, 2 * H, W + 1, C, C), (2 * H, 2 * W)
        btw = _ring_weight(h, w, str(raw.device)).clamp_min(1e-300)

        def ring_real(v):  # (B, C, C, h, wr) → ring means of the real part (B, K, C, C)
            return (_ring_sums(v.real, w) / btw).permute(0, 3, 1, 2)

        keep = torch.zeros(B, dtype=torch.bool, device=raw.device)
        if torus:
            # Images whose tiles are within MOISAN_MIN_GAP_DB of the density keep their target.
            keep = _moisan_gap_db(*_tile_gap(Rt, Ff, bgrid, (H, W))) < MOISAN_MIN_GAP_DB
            # M is real, so Re(M F Fᴴ Mᵀ) = M Re(F Fᴴ) Mᵀ; and the torus view's ring means need the
            # real part only (moisan_torus_density's multipliers are real): real products per round.
            P0 = (Ff @ Ff.conj().transpose(-1, -2)).real if not bool(keep.all()) else None
        for _ in range(0 if bool(keep.all()) else int(rounds)):
            Mg = _radial_filter(Rt, gsize, half=True)
            if torus:
                Sf = Mg @ P0 @ Mg.transpose(-1, -2)  # the real part of the model's cross-spectra
            else:
                G = Mg.to(torch.complex128) @ Ff
                Sf = G @ G.conj().transpose(-1, -2)  # the model's cross-spectra (B, ·, ·, C, C)
            Sk, Kc = _moisan_view(Sf.permute(0, 3, 4, 1, 2), bgrid, view, (H, W))
            Sk, Kk = ring_real(Sk), ring_real(Kc)
            # Rings with no frequency (small crops) or a non-finite gap keep their target (identity
            # stand-ins there, so that the eigen-decompositions stay defined).
            eye = torch.eye(C, dtype=T0.dtype, device=T0.device).expand_as(T0)
            use = valid[None] & torch.isfinite(Sk).all(-1).all(-1) & torch.isfinite(Kk).all(-1).all(-1)
            use = use & (torch.linalg.eigvalsh(torch.where(use[..., None, None], Kk, eye))[..., 0] > 0)
            m = use[..., None, None]
            Kk, Sk, Tu = torch.where(m, Kk, eye), torch.where(m, Sk, eye), torch.where(m, T0, eye)
            Ta = Sk + Tu - Kk  # (identity where not used, as the two below)
            Ta = 0.5 * (Ta + Ta.transpose(-1, -2))
            X = _congruence_root(Kk, Tu)  # X Kk X = Tu
            Tm = X @ Sk @ X
            pd = torch.linalg.eigvalsh(Ta)[..., 0] > 1e-3 * torch.linalg.eigvalsh(Tm)[..., -1]
            T = torch.where((pd & use)[..., None, None], Ta, torch.where(m, Tm, T0))
            T = torch.where(keep[:, None, None, None], T0, T)
            Rt = fixed_point(Rt, T)  # (from the last round's factor)
    if not bool(valid.all()):  # rings with no frequency (small images): the nearest fitted node's
        k = torch.arange(K, device=Rt.device)
        vk = k[valid]
        Rt = Rt[:, vk[(k[:, None] - vk[None, :]).abs().argmin(1)]] if vk.numel() else torch.eye(C).expand_as(Rt)
    return Rt


# ---------------------------------------------------------------------------- white noise
@functools.lru_cache(maxsize=64)
def _neg_rows(H: int, device) -> torch.Tensor:
    """``(-arange(H)) % H`` (the row of each frequency's conjugate), cached per (H, device)."""
    return (-torch.arange(H, device=device)) % H


def check_noise_kind(kind) -> str:
    """``kind`` if it is one of :data:`NOISE_KINDS`, else a ValueError naming it."""
    if kind not in NOISE_KINDS:
        raise ValueError(f"noise_kind must be one of {NOISE_KINDS}, got {kind!r}")
    return kind


def white_spectrum(shape, dtype: torch.dtype, device=None, generator: torch.Generator | None = None,
                   scaled: bool = True, std: float | None = None, kind: str = "gaussian") -> torch.Tensor:
    """The rfft2 half spectrum of unit white noise, drawn directly (no forward FFT).

    ``kind="gaussian"``: white Gaussian noise. Interior columns are complex with independent
    ``N(0, N/2)`` real and imaginary parts; the columns ``t2 = 0`` (and ``W/2`` for even W) are
    made Hermitian along rows, with real self-conjugate entries of variance ``N``: exactly the
    distribution of ``rfft2(randn)``.

    ``kind="phase"``: random-phase noise (Galerne, Gousseau & Morel 2011): independent uniform
    phases, every entry at the root mean power ``sqrt(N)`` of the Gaussian's (self-conjugate
    entries ``±sqrt(N)``). White, with a flat periodogram in every draw: a linear filter of it
    has the filter's power spectrum exactly, so a one-plane field's sample variance is its
    expected one in every draw; its pixels are Gaussian only asymptotically (a sum of many
    random-phase cosines).

    ``scaled=False`` leaves out the factor ``sqrt(N / 2)`` (callers fold it into a later pass);
    ``std`` replaces that factor by any other (drawn at that scale, no extra pass).

    Shape:
        ``shape = (B, C, H, W)`` → complex ``(B, C, H, W // 2 + 1)``.

    Examples
    --------
    >>> e = white_spectrum((1, 1, 8, 8), torch.float64, generator=torch.Generator().manual_seed(0), kind="phase")
    >>> bool(torch.allclose(e.abs(), torch.full_like(e.abs(), 8.0)))
    True
    """
    H, W = shape[-2:]
    if std is None:
        std = math.sqrt(H * W / 2) if scaled else 1.0
    return _half_spectrum_noise(shape, dtype, device, generator, std, explicit=True, phase=check_noise_kind(kind) == "phase")


def _half_spectrum_noise(shape, dtype, device, generator, std: float, explicit: bool | None,
                         phase: bool = False) -> torch.Tensor:
    """Worker of :func:`white_spectrum`. ``explicit=False`` leaves columns 0 and W/2 as drawn
    (scaled by sqrt 2) for an inverse real FFT that takes their Hermitian part itself;
    ``None`` leaves them as drawn, unscaled (a :class:`DrawFactor` has the sqrt 2 folded in).
    ``phase``: random-phase noise (:func:`_phase_noise`); its columns 0 and W/2 are always made
    Hermitian here (the Hermitian part of a unit-modulus draw is not unit-modulus)."""
    if phase:
        return _phase_noise(shape, dtype, device, generator, std * math.sqrt(2), explicit)
    B, C, H, W = shape
    Wr = W // 2 + 1
    z = torch.empty(B, C, H, Wr, 2, dtype=dtype, device=device).normal_(0.0, std, generator=generator)
    e = torch.view_as_complex(z)
    if explicit is None:
        return e
    # Columns 0 and W/2 (even W) in one strided view; each made Hermitian along rows.
    cols = e[..., :: Wr - 1] if W % 2 == 0 and Wr > 1 else e[..., :1]
    if explicit:
        cols.add_(cols.index_select(-2, _neg_rows(H, e.device)).conj()).mul_(1 / math.sqrt(2))
    else:
        cols.mul_(math.sqrt(2))
    return e


def _phase_noise(shape, dtype, device, generator, modulus: float, explicit: bool | None) -> torch.Tensor:
    """Random-phase half spectrum: ``modulus · exp(iθ)``, θ uniform and independent; columns 0
    and W/2 Hermitian along rows (rows ``k ≤ H - k`` keep their phase, the others their
    conjugate's; the self-conjugate entries are ``±modulus``), divided by sqrt 2 for ``explicit=None``.
    Drawing θ costs a uniform draw and a cos and sin: less than the Gaussian draw alone
    (24 against 27 ms at 1024²x3, float32, one thread; normalising a Gaussian draw took 41)."""
    B, C, H, W = shape
    Wr = W // 2 + 1
    th = torch.empty(B, C, H, Wr, dtype=dtype, device=device).uniform_(-math.pi, math.pi, generator=generator)
    e = torch.complex(torch.cos(th).mul_(modulus), torch.sin(th).mul_(modulus))
    cols = e[..., :: Wr - 1] if W % 2 == 0 and Wr > 1 else e[..., :1]
    neg = _neg_rows(H, e.device)
    rows = torch.arange(H, device=e.device)
    mirrored = (rows > neg).view(-1, 1)
    herm = torch.where(mirrored, cols.index_select(-2, neg).conj(), cols)
    own = (rows == neg).view(-1, 1)
    herm = torch.where(own, torch.where(herm.real < 0, -1.0, 1.0).to(herm.dtype) * modulus, herm)
    if explicit is None:
        herm = herm * (1 / math.sqrt(2))
    cols.copy_(herm)
    return e


@functools.lru_cache(maxsize=16)
def _ring_of(H: int, W: int, device: str) -> torch.Tensor:
    """Each half-grid frequency's ring of :func:`_ring_layout`, DC as one more ring ``K`` (cached)."""
    idx, _, _, counts, _ = _ring_layout(H, W, device)
    return torch.where(idx < 0, len(counts), idx)


@functools.lru_cache(maxsize=16)
def _ring_weight(H: int, W: int, device: str) -> torch.Tensor:
    """Frequencies per ring of :func:`_ring_layout` (twins counted twice), float64 ``(K,)`` (cached:
    not to be modified)."""
    idx, wt, _, counts, _ = _ring_layout(H, W, device)
    return torch.zeros(len(counts), dtype=torch.float64, device=device).index_add_(0, idx.clamp_min(0), wt)


def _ring_sums(a: torch.Tensor, W: int) -> torch.Tensor:
    """``Σ w a`` over each ring of the band fit (:func:`_ring_layout`, DC left out) of a power
    ``a (..., H, W // 2 + 1)`` on the rfft half grid, twins counted twice: float64 ``(..., K)``."""
    idx, wt, _, counts, _ = _ring_layout(a.shape[-2], W, str(a.device))  # (weight 0 at DC)
    flat = a.flatten(-2).to(torch.float64) * wt
    return flat.new_zeros(*flat.shape[:-1], len(counts)).index_add_(-1, idx.clamp_min(0), flat)


def plane_power(filt: torch.Tensor, W: int, rings: bool = False) -> torch.Tensor:
    """The power each output plane of a colour filter receives from unit white noise, DC
    excluded: ``Σ_t Σ_j |F_cj(t)|²`` over the full grid, float64 ``(B, C)`` (the half grid's
    columns weighted by :func:`half_weights`); ``rings``: per ring of the band fit (the metric's
    16 rings and the corners, :func:`torchbtf.models.sar._ring_index`), ``(B, C, K)``.
    Shape: ``filt (B, C, C, H, W // 2 + 1)``, complex or real."""
    if filt.is_complex():
        r = torch.view_as_real(filt)
        a = torch.mul(r[..., 0], r[..., 0]).addcmul_(r[..., 1], r[..., 1])
    else:
        a = filt.square()
    a = a.sum(2).to(torch.float64)  # (B, C, H, Wr)
    if rings:
        return _ring_sums(a, W)
    a[..., 0, 0] = 0
    return (a.sum(-2) * half_weights(W, filt.device)).sum(-1)


# Per-ring power match (match_plane_power): rings of more frequencies keep a draw's own power. A
# colour draw's ring power scatters by about its cross-coupling / sqrt(n) (n: the ring's
# frequencies): at most 1.6 % (0.07 dB) above 4096. At 1024² only the lowest ring is matched
# (the query's draw 77 → 57 ms against a 51-ms floor, benchmarks/speed.py); up to 256² every ring.
MATCH_RING_MAX = 4096


@functools.lru_cache(maxsize=32)
def _match_blocks(H: int, W: int, device: str):
    """Where only the leading rings of at most :data:`MATCH_RING_MAX` frequencies are matched:
    ``(k, [(rows slice, ring index (h, c) with the rest mapped to k, twin weights (h, c))] ×
    2, c)``, the two row blocks (top, bottom) of the first ``c`` columns that hold rings
    ``0..k-1``; None where every ring is matched (the blocks would cover the grid)."""
    idx, wt, _, counts, _ = _ring_layout(H, W, device)
    n = torch.diff(torch.tensor([0, *counts])).tolist()
    k = 0
    while k < len(n) and n[k] <= MATCH_RING_MAX:
        k += 1
    f = k / 32  # rings 0..k-1 lie within |f| <= k / 32 (ring j's outer edge (j + 1) / 32)
    R, Cc = math.floor(H * f), math.floor(W * f) + 1
    if k == len(n) or 2 * R + 1 >= H or Cc >= W // 2 + 1:
        return None
    if k == 0:  # every ring that large: none matched
        return 0, [], 0
    Wr = W // 2 + 1
    ring = torch.where((idx < 0) | (idx >= k), k, idx).reshape(H, Wr)
    w2 = wt.reshape(H, Wr)
    out = []
    for rows in (slice(0, R + 1), slice(H - R, H)):
        out.append((rows, ring[rows, :Cc].contiguous(), w2[rows, :Cc].contiguous()))
    return k, out, Cc


def _match_low_rings(y: torch.Tensor, power: torch.Tensor, blocks) -> torch.Tensor:
    """:func:`match_plane_power` for the rings ``0..k-1`` of :func:`_match_blocks`, in place."""
    k, parts, Cc = blocks
    if k == 0:
        return y
    got = y.real.new_zeros(*y.shape[:-2], k + 1, dtype=torch.float64)
    views = []
    for rows, ring, wt in parts:
        v = y[..., rows, :Cc]
        a = torch.view_as_real(v).square().sum(-1).to(torch.float64) * wt
        got.index_add_(-1, ring.flatten(), a.flatten(-2))
        views.append((v, ring))
    p = power[..., :k].to(torch.float64)
    g = got[..., :k]
    scale = torch.where((p > 0) & (g > 0), (p / g.clamp_min(1e-300)).sqrt(), torch.ones_like(p))
    scale = torch.cat([scale, torch.ones_like(scale[..., :1])], -1).to(y.real.dtype)
    for v, ring in views:
        v.mul_(scale[..., ring])
    return y


def match_plane_power(y: torch.Tensor, power: torch.Tensor, W: int) -> torch.Tensor:
    """Scale each plane of a half spectrum ``y (B, C, H, W // 2 + 1)`` (in place) so that its
    power, DC excluded, is ``power (B, C)`` (:func:`plane_power` of the filter that drew it), or
    its power in each ring is ``power (B, C, K)`` (``plane_power(..., rings=True)``).

    Random-phase noise gives a one-plane field its expected power exactly; a colour filter
    mixes the planes' noises, and the cross terms of one draw leave each plane's power off by
    a few % where it sits in few frequencies (a blurred coffee crop: 4-draw std 0.89x). One
    scalar per plane and draw removes that, keeping the draw's spectral shape and phases. Per
    ring, it also keeps the draw's radial profile: where a plane's variance sits in the lowest
    ring's handful of frequencies (a crop's shading), one scalar set by that ring's scatter
    moved every other ring of a draw too (a cheek of chelsea, JPEG: rings 2-15 1.3 dB low on
    4 draws). Rings of more than :data:`MATCH_RING_MAX` frequencies (large grids) keep the
    draw's power (its scatter there is below 0.07 dB).
    """
    r = torch.view_as_real(y)
    if power.dim() == 3:
        blocks = _match_blocks(y.shape[-2], W, str(y.device))
        if blocks is not None:  # only the rings with few frequencies, in their low-frequency blocks
            return _match_low_rings(y, power, blocks)
        got = _ring_sums(torch.mul(r[..., 0], r[..., 0]).addcmul_(r[..., 1], r[..., 1]), W)
        p = power.to(torch.float64)
        scale = torch.where((p > 0) & (got > 0), (p / got.clamp_min(1e-300)).sqrt(), torch.ones_like(p))
        # DC (index K: the mean's, or the exact field's own term) keeps its value; the scales are
        # gathered in y's precision (casting before the gather: the same values, a quarter of the work).
        scale = torch.cat([scale, torch.ones_like(scale[..., :1])], -1).to(r.dtype)
        return y.mul_(scale[..., _ring_of(y.shape[-2], W, str(y.device))].reshape(y.shape))
    # Σ w |y|² without a temporary: twice the whole half grid, less the self-conjugate columns once, less DC.
    got = 2 * torch.linalg.vector_norm(r, dim=(-3, -2, -1), dtype=torch.float64) ** 2
    got -= torch.linalg.vector_norm(r[..., 0, :], dim=(-2, -1), dtype=torch.float64) ** 2
    if W % 2 == 0 and y.shape[-1] > 1:
        got -= torch.linalg.vector_norm(r[..., -1, :], dim=(-2, -1), dtype=torch.float64) ** 2
    got -= r[..., 0, 0, :].to(torch.float64).square().sum(-1)
    scale = (power.to(torch.float64) / got.clamp_min(1e-300)).sqrt()
    scale = torch.where(power > 0, scale, torch.ones_like(scale)).to(r.dtype)
    return y.mul_(scale[..., None, None])
