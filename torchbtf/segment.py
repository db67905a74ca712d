"""Segmentation of the illumination/view space of a BTF (BTF-SAR step 2).

Every BTF image is described by the cumulative histograms of its L, a and b channels in CIE
Lab; the images are clustered by K-means (k-means++ initialisation, several restarts) and
each cluster is represented by the measured image closest to its centre. The paper finds
c = 20 clusters enough for most materials; :func:`suggest_clusters` estimates c from an
eigen-analysis of the BTF images.

Colour handling: :func:`kornia.color.rgb_to_lab` expects *sRGB-encoded* values (it removes
the sRGB curve itself), so sRGB BTFs are fed as encoded and linear (HDR) BTFs are first
passed through the sRGB curve (:func:`kornia.color.linear_rgb_to_rgb`, unclipped). Linear
values are taken relative to a white of 1.0: values above it give L above 100, which lies
above every data-driven threshold (the fine pass spans L in [0, 100]), so scale an HDR BTF
to a white of about 1 first.

Example
-------
>>> import torch
>>> from torchbtf.segment import segment
>>> g = torch.Generator().manual_seed(0)
>>> dark = 0.2 + 0.05 * torch.rand(10, 3, 16, 16, generator=g)
>>> light = 0.7 + 0.05 * torch.rand(10, 3, 16, 16, generator=g)
>>> seg = segment(torch.cat([dark, light]), n_clusters=2, generator=g)
>>> seg.labels.tolist() == [0] * 10 + [1] * 10
True
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from kornia.color import linear_rgb_to_rgb, rgb_to_lab, rgb_to_linear_rgb

from .data.btf import to_float

__all__ = [
    "LAB_RANGES",
    "Segmentation",
    "eigen_energy",
    "lab_cumulative_histograms",
    "segment",
    "suggest_clusters",
    "to_lab",
]

#: Value ranges (lo, hi) of L, a, b used by ``edges="range"`` and for the fine pre-binning.
LAB_RANGES: tuple[tuple[float, float], ...] = ((0.0, 100.0), (-128.0, 128.0), (-128.0, 128.0))

# Resolution of the first, data-independent histogram pass from which "quantile" edges are
# picked: 0.2 L units and 0.5 a/b units, far below any perceptible difference.
_FINE_BINS = 512
# Pooled tail fraction left outside the span of the "adaptive" thresholds (per side).
_TAIL = 1e-3


# --------------------------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------------------------


def _is_btf(obj: Any) -> bool:
    return not isinstance(obj, torch.Tensor) and hasattr(obj, "batches") and hasattr(obj, "shape")


def _as_float(images: torch.Tensor) -> torch.Tensor:
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise TypeError(f"images must be uint8 or floating point, got dtype {images.dtype}")
    return images if images.dtype in (torch.float32, torch.float64) else images.float()


def to_lab(images: torch.Tensor, linear: bool = False) -> torch.Tensor:
    """Convert RGB (or grey) images to CIE Lab (D65, kornia's scale).

    Parameters
    ----------
    images : torch.Tensor
        ``(..., C, H, W)`` with C = 3 (RGB) or C = 1 (grey). uint8 is read as 8-bit sRGB
        (divided by 255); floats are sRGB-encoded in [0, 1] unless ``linear``.
    linear : bool
        The float values are linear RGB (HDR). They get the sRGB curve before kornia's
        ``rgb_to_lab`` (which removes it again), unclipped above 1, negatives clamped to 0.

    Returns
    -------
    torch.Tensor
        ``(..., 3, H, W)`` Lab for RGB input, ``(..., 1, H, W)`` (L only) for grey input;
        float32 (float64 stays float64).

    Shape:
        ``(..., C, H, W) -> (..., 3 or 1, H, W)``.

    Example
    -------
    >>> import torch
    >>> lab = to_lab(torch.ones(3, 2, 2))
    >>> round(lab[0, 0, 0].item(), 2), round(abs(lab[1, 0, 0].item()), 2)
    (100.0, 0.0)
    """
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a torch.Tensor, got {type(images).__name__}")
    if images.dim() < 3 or images.shape[-3] not in (1, 3):
        raise ValueError(f"images must have shape (..., C, H, W) with C in (1, 3), got {tuple(images.shape)}")
    if images.dtype == torch.uint8 and linear:
        raise ValueError("uint8 images are sRGB-encoded; linear=True needs float images")
    x = _as_float(images)
    grey = x.shape[-3] == 1
    if grey:
        x = x.expand(*x.shape[:-3], 3, *x.shape[-2:])
    if linear:
        x = linear_rgb_to_rgb(x.clamp(min=0.0))
    lab = rgb_to_lab(x)
    return lab[..., :1, :, :] if grey else lab


# --------------------------------------------------------------------------------------------
# Fast Lab planes and histogram indices (what segment spends its time on)
# --------------------------------------------------------------------------------------------

# CIE Lab as in kornia's rgb_to_lab: f(t) = t^(1/3) above the threshold, 7.787 t + 4/29 below
# (the tangent line: value and slope meet at the threshold).
_LAB_EPS = 0.008856
_LAB_SLOPE = 7.787
_WHITE_D65 = (0.95047, 1.0, 1.08883)
# [L, a, b] = _LAB_A @ [f(X/Xn), f(Y/Yn), f(Z/Zn)] + [-16, 0, 0]
_LAB_A = ((0.0, 116.0, 0.0), (500.0, -500.0, 0.0), (0.0, 200.0, -200.0))
# Images per internal chunk: the float32 work tensors of a chunk of 4096-pixel images stay
# within a few MB (cache), and the bincount codes stay below 2**22 (see _codes).
_CHUNK_VALUES = 1 << 18
_LUTS: dict = {}
# 1.5 * 2**23 and its float32 bit pattern: x + _MAGIC holds round(x) in the low 22 bits.
_MAGIC = 12582912.0
_MAGIC_BITS = 0x4B400000


def _xyz_matrix(device) -> torch.Tensor:
    """Linear RGB -> XYZ / white (3, 3) float32: kornia's matrix, each row divided by D65's white."""
    key = ("xyz", str(device))
    if key not in _LUTS:
        from kornia.color import rgb_to_xyz

        m = rgb_to_xyz(torch.eye(3, dtype=torch.float64).view(3, 3, 1, 1))[..., 0, 0].T  # (XYZ, RGB)
        m = m / torch.tensor(_WHITE_D65, dtype=torch.float64)[:, None]
        _LUTS[key] = m.to(device=device, dtype=torch.float32)
    return _LUTS[key]


def _decode_lut(device, srgb: bool) -> torch.Tensor:
    """(256,) float32 linear values of the 8-bit codes (sRGB-decoded when ``srgb``)."""
    key = ("lut", str(device), srgb)
    if key not in _LUTS:
        x = torch.arange(256, dtype=torch.float32) / 255.0
        _LUTS[key] = (rgb_to_linear_rgb(x.view(1, 256, 1).expand(3, 256, 1))[0, :, 0] if srgb else x).to(device)
    return _LUTS[key]


def _strided_codes(images: torch.Tensor) -> torch.Tensor | None:
    """Channel-major int32 codes ``(C * n * P,)`` of uint8 ``images`` subsampled every 4th
    (or 8th) column, read as the low byte of little-endian int32 (int64) words: a contiguous
    word copy instead of a byte-strided gather (4x faster). None where the layout does not
    allow it (other strides, a big-endian machine, words not aligned)."""
    step = images.stride(-1)
    word = {4: torch.int32, 8: torch.int64}.get(step)
    if (word is None or sys.byteorder != "little" or images.device.type != "cpu"
            or any(s % step for s in images.stride()) or images.storage_offset() % step):
        return None
    last = images.storage_offset() + sum((n - 1) * s for n, s in zip(images.shape, images.stride()))
    if images.numel() == 0 or last + step > images.untyped_storage().nbytes():
        return None
    words = torch.empty(0, dtype=word).set_(
        images.untyped_storage(), images.storage_offset() // step, images.shape,
        tuple(s // step for s in images.stride()))
    t = words.transpose(0, 1)
    low = torch.bitwise_and(t, 255, out=torch.empty(t.shape, dtype=word)).view(-1)
    return low if word == torch.int32 else low.int()


def _linear_planes(images: torch.Tensor, linear: bool) -> torch.Tensor:
    """Linear RGB (or grey) values, channel-major float32 ``(C, n * P)``.

    uint8 values (and floats that are exactly 8-bit codes ``k / 255``) are decoded by a
    256-entry table, so 8-bit data given as uint8 or as float give identical values.
    """
    c = images.shape[1]
    if images.dtype == torch.uint8:
        codes = _strided_codes(images)
        if codes is None:
            codes = images.transpose(0, 1).reshape(c, -1).flatten().int()
        return _decode_lut(images.device, not linear).index_select(0, codes).view(c, -1)
    planes = images.transpose(0, 1).reshape(c, -1)
    x = planes.to(torch.float32)
    if linear:
        return x.clamp(min=0.0)
    codes = torch.round(x * 255.0)
    if bool((codes.clamp(0, 255) / 255.0 == x).all()):
        return _decode_lut(x.device, True).index_select(0, codes.flatten().int()).view(c, -1)
    # sRGB decode of arbitrary floats as kornia's rgb_to_linear_rgb does it.
    return rgb_to_linear_rgb(x.view(1, c, -1, 1) if c == 3 else x.expand(3, -1).reshape(1, 3, -1, 1))[0, :c, :, 0]


def _lab_f(lin: torch.Tensor) -> torch.Tensor:
    """``f(X/Xn), f(Y/Yn), f(Z/Zn)`` ``(3, M)`` from linear RGB ``(3, M)`` (grey ``(1, M)``: f(Y) only)."""
    m = _xyz_matrix(lin.device)
    t = torch.mm(m, lin) if lin.shape[0] == 3 else lin * float(m[1].sum())
    # Cube root as 2^(log2(t) / 3) (several times faster than pow here); below the threshold
    # f is the tangent line f(eps) + slope (t - eps).
    f = t.clamp(min=_LAB_EPS).log2_().mul_(1.0 / 3.0).exp2_()
    if bool(t.amin() < _LAB_EPS):  # (most chunks of a BTF hold no such dark values)
        f.add_(t.sub_(_LAB_EPS).clamp_(max=0.0), alpha=_LAB_SLOPE)
    return f


def _lab_affine(lin: torch.Tensor, scale: torch.Tensor | None = None, shift: torch.Tensor | None = None
                ) -> torch.Tensor:
    """CIE Lab ``(3, M)`` (grey: L only, ``(1, M)``) from linear RGB ``(C, M)``, optionally mapped
    per channel to ``lab * scale + shift`` (``(C', 1)`` each) in the same matrix product."""
    f = _lab_f(lin)
    a = torch.tensor(_LAB_A, dtype=torch.float64)[1:2, 1:2] if f.shape[0] == 1 else torch.tensor(_LAB_A, dtype=torch.float64)
    bias = torch.tensor([[-16.0], [0.0], [0.0]], dtype=torch.float64)[: f.shape[0]]
    if scale is not None:
        a = a * scale.double().cpu()
        bias = bias * scale.double().cpu() + shift.double().cpu()
    a, bias = a.to(device=f.device, dtype=f.dtype), bias.to(device=f.device, dtype=f.dtype)
    return torch.addmm(bias, a, f)


def _check_edges(edges: torch.Tensor, channels: int) -> None:
    if edges.dim() != 2 or edges.shape[0] != channels or edges.shape[1] < 1:
        raise ValueError(f"edges must have shape ({channels}, bins) with bins >= 1, got {tuple(edges.shape)}")
    if (edges.diff(dim=1) < 0).any():
        raise ValueError("edges must be non-decreasing along each row")


def lab_cumulative_histograms(
    images: torch.Tensor, edges: torch.Tensor, linear: bool = False
) -> torch.Tensor:
    """Cumulative histograms of the Lab channels, batched over images.

    ``features[n, c, k]`` is the fraction of pixels of image n whose Lab channel c is below
    ``edges[c, k]`` (the empirical CDF just below each threshold). Computed in chunks of
    images with one ``bucketize`` per channel and one ``bincount`` per chunk: no per-image
    loop. Lab is kornia's conversion (:func:`to_lab`), evaluated channel-major with the cube
    root as ``2^(log2(t) / 3)`` and 8-bit codes decoded by a table (values agree with
    :func:`to_lab` to float32 rounding).

    Parameters
    ----------
    images : torch.Tensor
        ``(N, C, H, W)``, C = 3 or 1; encoding as in :func:`to_lab`.
    edges : torch.Tensor
        ``(C', bins)`` non-decreasing thresholds per Lab channel (C' = 3 for RGB, 1 for grey).
    linear : bool
        Images are linear RGB (see :func:`to_lab`).

    Returns
    -------
    torch.Tensor
        ``(N, C' * bins)`` float32 in [0, 1], channel-major (L thresholds first).

    Shape:
        ``(N, C, H, W), (C', bins) -> (N, C' * bins)``.

    Example
    -------
    >>> import torch
    >>> edges = torch.tensor([[50.0], [0.0], [0.0]])
    >>> lab_cumulative_histograms(torch.zeros(2, 3, 4, 4), edges)[0].tolist()
    [1.0, 0.0, 0.0]
    """
    return _cumulative_histograms(images, edges, linear)


def _cumulative_histograms(
    images: torch.Tensor, edges: torch.Tensor, linear: bool, uniform: bool = False
) -> torch.Tensor:
    """Worker of :func:`lab_cumulative_histograms`; ``uniform``: edges evenly spaced per row.

    Images are converted in chunks of about ``_CHUNK_VALUES`` pixels, channel-major, so the
    float32 work tensors stay in cache; each chunk ends in one ``bincount``.
    """
    if not isinstance(images, torch.Tensor) or images.dim() != 4:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ValueError(f"images must be an (N, C, H, W) tensor, got {shape}")
    if images.shape[1] not in (1, 3):
        raise ValueError(f"images must have shape (N, C, H, W) with C in (1, 3), got {tuple(images.shape)}")
    if images.dtype != torch.uint8 and not images.is_floating_point():
        raise TypeError(f"images must be uint8 or floating point, got dtype {images.dtype}")
    if images.dtype == torch.uint8 and linear:
        raise ValueError("uint8 images are sRGB-encoded; linear=True needs float images")
    n, c = images.shape[0], images.shape[1]
    _check_edges(edges, c)
    bins = edges.shape[1]
    pixels = images.shape[-1] * images.shape[-2]
    dev = images.device
    fast = uniform and bins > 1
    if fast:
        # Evenly spaced thresholds e_k = e_0 + k step: the count of thresholds <= v is
        # floor((v - e_0) / step) + 1, clamped to [0, bins]: O(1) per value instead of a binary
        # search. The floor is a round-to-nearest of w - 1/2, done by adding 1.5 * 2**23 in
        # float32 (the integer then sits in the low mantissa bits); the clamp to
        # [-1/4, bins - 1/4] makes the rounding land in [0, bins].
        e = edges.to(torch.float64)
        step = e[:, 1] - e[:, 0]
        scale, shift = (1.0 / step).view(c, 1), (-(e[:, 0] - step) / step - 0.5).view(c, 1)
    else:
        sorted_edges = edges.to(device=dev, dtype=torch.float32)
    # Images per chunk; the flat bincount codes stay below 2**22 (exact in the float32 trick).
    per = max(1, min(_CHUNK_VALUES // max(pixels, 1), (1 << 22) // (c * (bins + 1))))
    counts = torch.empty(n, c, bins + 1, dtype=torch.int64, device=dev)
    for s in range(0, n, per):
        chunk = images[s:s + per]
        m = chunk.shape[0]
        lin = _linear_planes(chunk, linear)
        offset = (torch.arange(m, device=dev).view(1, m, 1) * (c * (bins + 1))
                  + torch.arange(c, device=dev).view(c, 1, 1) * (bins + 1))
        if fast:
            w = _lab_affine(lin, scale, shift).view(c, m, pixels).clamp_(-0.25, bins - 0.25)
            w.add_(offset.to(torch.float32).add_(_MAGIC))
            codes = w.view(torch.int32).sub_(_MAGIC_BITS).flatten()
        else:
            lab = _lab_affine(lin).view(c, m, pixels)
            idx = torch.stack([torch.bucketize(lab[ch], sorted_edges[ch].contiguous(), right=True) for ch in range(c)])
            codes = (idx + offset).flatten()
        counts[s:s + m] = torch.bincount(codes, minlength=m * c * (bins + 1)).view(m, c, bins + 1)
    cdf = counts.cumsum(dim=-1)[..., :bins]
    return (cdf.to(torch.float32) / pixels).reshape(n, c * bins)


# --------------------------------------------------------------------------------------------
# Iteration over a BTF or a tensor
# --------------------------------------------------------------------------------------------


def _grid_and_batches(
    source: Any, batch_size: int, encoding: str | None, max_pixels: int | None = None
) -> tuple[tuple[int, ...], bool, Iterator[tuple[torch.Tensor, torch.Tensor]]]:
    """Return (grid shape, linear flag, iterator of (flat indices, images (n, C, H, W))).

    With ``max_pixels``, images larger than that are subsampled on a regular grid (every
    ``s``-th row and column): a histogram needs a sample of the pixels, not all of them.
    """
    if max_pixels is not None and (not isinstance(max_pixels, int) or max_pixels < 1):
        raise ValueError(f"max_pixels must be a positive int or None, got {max_pixels!r}")
    h, w = int(source.shape[-2]), int(source.shape[-1])
    stride = 1 if max_pixels is None else max(1, math.ceil(math.sqrt(h * w / max_pixels)))
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if _is_btf(source):
        btf_encoding = getattr(source, "encoding", "srgb")
        if encoding is not None and encoding != btf_encoding:
            raise ValueError(f"encoding={encoding!r} contradicts the BTF's encoding {btf_encoding!r}")
        if btf_encoding not in ("srgb", "linear"):
            raise ValueError(f"BTF encoding must be 'srgb' or 'linear', got {btf_encoding!r}")
        num_v, num_l = int(source.shape[0]), int(source.shape[1])

        def btf_iter() -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
            # Values as encoded (sRGB in [0, 1], or linear for HDR BTFs). Subsample the stored
            # (e.g. uint8) pixels before decoding them: the decode is most of the read cost.
            if not hasattr(source, "read_stored"):
                for v_idx, l_idx, imgs in source.batches(batch_size=batch_size, linear=False):
                    yield v_idx.to(torch.long) * num_l + l_idx.to(torch.long), imgs[..., ::stride, ::stride]
                return
            n = num_v * num_l
            stored = source.images if not getattr(source, "is_lazy", True) else None
            stored = stored.view(n, *stored.shape[2:]) if stored is not None and stored.is_contiguous() else None
            for start in range(0, n, batch_size):
                k = torch.arange(start, min(start + batch_size, n))
                if stored is not None:  # in memory: read only the sampled pixels
                    raw = stored[start:start + k.numel(), :, ::stride, ::stride]
                else:
                    raw = source.read_stored(k // num_l, k % num_l, stride=stride)
                # 8-bit sRGB stays 8-bit: the histograms decode it by a table.
                yield k, raw if raw.dtype == torch.uint8 and btf_encoding == "srgb" else to_float(
                    raw, btf_encoding, linear=False)

        return (num_v, num_l), btf_encoding == "linear", btf_iter()
    if not isinstance(source, torch.Tensor):
        raise TypeError(
            f"expected a BTF or an image tensor (N, C, H, W) / (V, L, C, H, W), got {type(source).__name__}"
        )
    if source.dim() not in (4, 5):
        raise ValueError(f"image tensor must be (N, C, H, W) or (V, L, C, H, W), got {tuple(source.shape)}")
    enc = "srgb" if encoding is None else encoding
    if enc not in ("srgb", "linear"):
        raise ValueError(f"encoding must be 'srgb' or 'linear', got {encoding!r}")
    grid = tuple(source.shape[:-3])
    flat = source.reshape(-1, *source.shape[-3:])

    def tensor_iter() -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        for start in range(0, flat.shape[0], batch_size):
            stop = min(start + batch_size, flat.shape[0])
            yield torch.arange(start, stop, device=flat.device), flat[start:stop, :, ::stride, ::stride]

    return grid, enc == "linear", tensor_iter()


def _check_batch(imgs: torch.Tensor) -> None:
    if imgs.dim() != 4 or imgs.shape[1] not in (1, 3):
        raise ValueError(f"images must be (N, C, H, W) with C in (1, 3), got {tuple(imgs.shape)}")
    if imgs.is_floating_point() and not torch.isfinite(imgs).all():
        raise ValueError("images contain NaN or infinite values")


# --------------------------------------------------------------------------------------------
# Segmentation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # eq=False: tensor fields have no boolean ==
class Segmentation:
    """Result of :func:`segment`: a cluster for every measured (view, light) pair.

    Attributes
    ----------
    labels : torch.Tensor
        long, shape ``grid`` (``(V, L)`` for a BTF or a 5-D tensor, ``(N,)`` for a 4-D
        tensor); cluster index of each image. Clusters are numbered in order of first
        occurrence in flat (row-major) order, so the labelling is canonical: image 0 is in
        cluster 0, the first image not in cluster 0 is in cluster 1, and so on.
    representatives : torch.Tensor
        long ``(K, len(grid))``: the index (``[v, l]`` for a BTF) of the member image closest
        to each cluster centre.
    centers : torch.Tensor
        float32 ``(K, F)`` cluster centres in feature space.
    features : torch.Tensor
        float32 ``(prod(grid), F)`` feature of every image (flat order), F = channels * bins.
    edges : torch.Tensor
        float32 ``(channels, bins)`` Lab thresholds of the cumulative histograms; pass to
        :func:`lab_cumulative_histograms` (or use :meth:`predict`) to featurise new images.
    sizes : torch.Tensor
        long ``(K,)`` number of images per cluster.
    inertia : float
        sum of squared distances of the features to their centres.
    n_clusters : int
        K.
    linear : bool
        whether the images were linear RGB (affects :meth:`predict`'s default).
    """

    labels: torch.Tensor
    representatives: torch.Tensor
    centers: torch.Tensor
    features: torch.Tensor
    edges: torch.Tensor
    sizes: torch.Tensor
    inertia: float
    n_clusters: int
    linear: bool = False

    def __repr__(self) -> str:
        sizes = self.sizes.tolist()
        return (
            f"Segmentation(grid={self.grid}, n_clusters={self.n_clusters}, "
            f"features={self.features.shape[1]}, sizes={sizes}, inertia={self.inertia:.4g})"
        )

    @property
    def grid(self) -> tuple[int, ...]:
        """Shape of the measured index grid, ``(V, L)`` or ``(N,)``."""
        return tuple(self.labels.shape)

    @property
    def representative_flat(self) -> torch.Tensor:
        """long ``(K,)`` flat (row-major) indices of the representatives."""
        flat = torch.zeros(self.n_clusters, dtype=torch.long, device=self.representatives.device)
        for dim, size in enumerate(self.grid):
            flat = flat * size + self.representatives[:, dim]
        return flat

    def cluster_of(self, *index: int | torch.Tensor) -> torch.Tensor:
        """Cluster of measured image(s): ``cluster_of(v, l)`` (or ``cluster_of(n)``).

        Indices may be ints or equally shaped long tensors (batched look-up). For a query
        direction that was not measured, find the nearest measured pair first
        (``v, l = btf.nearest(theta_i, phi_i, theta_v, phi_v)``).

        Shape:
            ints -> ``()``; tensors of shape S -> ``S``.

        Example
        -------
        >>> import torch
        >>> seg = Segmentation(torch.tensor([[0, 1], [1, 0]]), torch.tensor([[0, 0], [0, 1]]),
        ...     torch.zeros(2, 3), torch.zeros(4, 3), torch.zeros(3, 1), torch.tensor([2, 2]), 0.0, 2)
        >>> seg.cluster_of(1, 0).item(), seg.cluster_of(torch.tensor([0, 1]), torch.tensor([1, 1])).tolist()
        (1, [1, 0])
        """
        if len(index) != len(self.grid):
            raise ValueError(f"cluster_of needs {len(self.grid)} indices for grid {self.grid}, got {len(index)}")
        idx = []
        for dim, (i, size) in enumerate(zip(index, self.grid)):
            t = torch.as_tensor(i, device=self.labels.device)
            if t.is_floating_point() or t.dtype == torch.bool:
                raise TypeError(f"index {dim} must be integer, got dtype {t.dtype}")
            if ((t < 0) | (t >= size)).any():
                raise ValueError(f"index {dim} out of range [0, {size}): {t.tolist()}")
            idx.append(t.long())
        return self.labels[tuple(idx)]

    def members(self, k: int) -> torch.Tensor:
        """long ``(n_k, len(grid))`` indices of the images in cluster ``k``."""
        if not 0 <= k < self.n_clusters:
            raise ValueError(f"cluster index must be in [0, {self.n_clusters}), got {k}")
        return torch.nonzero(self.labels == k)

    def predict(self, images: torch.Tensor, linear: bool | None = None) -> torch.Tensor:
        """Assign new images ``(N, C, H, W)`` to the nearest cluster centre -> long ``(N,)``.

        ``linear`` defaults to the encoding the segmentation was computed with.
        """
        lin = self.linear if linear is None else linear
        feats = lab_cumulative_histograms(images, self.edges, linear=lin)
        return torch.cdist(feats, self.centers.to(feats.device)).argmin(dim=1)


def _initial_edges(edges: str | torch.Tensor, bins: int, channels: int) -> torch.Tensor:
    """Thresholds of the single pass: given, evenly spaced in LAB_RANGES, or the fine grid."""
    if isinstance(edges, torch.Tensor):
        _check_edges(edges, channels)
        return edges.detach().to(torch.float64).cpu()
    n = bins if edges == "range" else _FINE_BINS - 1
    # Interior points of an even split of each range: n thresholds, n + 1 cells.
    return torch.stack(
        [torch.linspace(lo, hi, n + 2, dtype=torch.float64)[1:-1] for lo, hi in LAB_RANGES[:channels]]
    )


def _edge_columns(pooled: torch.Tensor, bins: int, mode: str) -> torch.Tensor:
    """Indices into the fine interior edges, ``(channels, bins)``, non-decreasing per row.

    ``pooled[c, j]`` is the pooled CDF of channel c at fine edge j.
    """
    def first_at_least(level: torch.Tensor) -> torch.Tensor:
        rows = [torch.searchsorted(pooled[ch].contiguous(), level) for ch in range(pooled.shape[0])]
        return torch.stack(rows).clamp(max=_FINE_BINS - 2)

    if mode == "quantile":
        return first_at_least(torch.arange(1, bins + 1, dtype=torch.float64) / (bins + 1))
    # "adaptive": evenly spaced between the pooled 0.1 % and 99.9 % points of each channel.
    span = first_at_least(torch.tensor([_TAIL, 1.0 - _TAIL], dtype=torch.float64))
    t = torch.linspace(0.0, 1.0, bins, dtype=torch.float64) if bins > 1 else torch.tensor([0.5], dtype=torch.float64)
    return torch.round(span[:, :1] + (span[:, 1:] - span[:, :1]) * t).long()


def segment(
    btf: Any,
    n_clusters: int = 20,
    bins: int = 32,
    *,
    edges: str | torch.Tensor = "adaptive",
    n_init: int = 10,
    max_iter: int = 300,
    batch_size: int = 256,
    encoding: str | None = None,
    generator: torch.Generator | None = None,
    max_pixels: int | None = 4096,
) -> Segmentation:
    """Segment the illumination/view space of a BTF by K-means on Lab cumulative histograms.

    Parameters
    ----------
    btf : BTF or torch.Tensor
        A :class:`torchbtf.BTF` (read in batches through ``btf.batches``, so a 6561-image
        256x256 BTF never has to be in memory at once), or an image tensor ``(N, C, H, W)`` or
        ``(V, L, C, H, W)`` (uint8 sRGB, or float: sRGB in [0, 1] or linear, see ``encoding``).
    n_clusters : int
        Number of clusters K (paper: 20 suffices for most materials; see
        :func:`suggest_clusters`). Must not exceed the number of images.
    bins : int
        Thresholds per Lab channel (default 32), so the feature has ``3 * bins`` entries
        (``bins`` for grey images).
    edges : {"adaptive", "quantile", "range"} or torch.Tensor
        Where the thresholds lie. ``"adaptive"`` (default): evenly spaced per channel between
        the 0.1 % and 99.9 % points of the pooled Lab values of the whole BTF, so distances
        between features stay proportional to Lab differences (a cumulative-histogram L2
        distance approximates a Cramer-von Mises / W1-type distance) while the span adapts to
        the material (low-chroma materials get fine a/b thresholds). ``"quantile"``: at the
        pooled quantiles k / (bins + 1) (equal-population cells; this stresses within-group
        variation and can split groups by brightness). ``"range"``: evenly spaced inside the
        fixed :data:`LAB_RANGES` (data independent, comparable across BTFs). A
        ``(channels, bins)`` tensor: these thresholds. The data-driven choices are read from
        a fine 512-cell histogram pass over the same images (no second pass), and their
        thresholds lie on that fine grid.
    n_init : int
        K-means restarts (k-means++ seeding each); the best inertia wins.
    max_iter : int
        Lloyd iterations per restart.
    batch_size : int
        Images converted per batch.
    encoding : {"srgb", "linear"} or None
        Colour encoding of a float tensor input (default "srgb"); for a BTF its own
        ``encoding`` is used (a contradicting value raises).
    generator : torch.Generator or None
        Source of the K-means random state; equal generator states give equal results.
    max_pixels : int or None
        Histograms of images with more pixels are computed on a regular subsample (every
        ``s``-th row and column, ``s = ceil(sqrt(H W / max_pixels))``; default 4096, i.e.
        stride 4 for 256², 13 for 800²): the features are distributions, which a regular
        sample of ~4k pixels estimates to within ~0.01 per cumulative fraction (the test
        bounds the deviation), at a fraction of the Lab conversion cost. None uses every pixel.

    Returns
    -------
    Segmentation
        Labels, representatives (images closest to the centres), centres, features.

    Notes
    -----
    K-means is Lloyd's algorithm with greedy k-means++ seeding (as scikit-learn's ``KMeans``,
    same tolerance convention), in torch on the CPU (iterations in float32 on centred
    features, final assignment and inertia in float64), drawing from ``generator``; Hamerly's
    bounds skip the distances of points that provably keep their centre (measured: the 10
    restarts on 6561 x 96 features take about 0.3 CPU s on a loaded 2-core machine). The Lab
    conversion and histograms are done in torch, in cache-sized chunks, on the images' device
    (8-bit images decoded by a table).

    Shape:
        BTF ``(V, L, C, H, W)`` -> labels ``(V, L)``, representatives ``(K, 2)``;
        tensor ``(N, C, H, W)`` -> labels ``(N,)``, representatives ``(K, 1)``.

    Example
    -------
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> reds = torch.rand(6, 3, 8, 8, generator=g) * torch.tensor([1.0, 0.1, 0.1]).view(3, 1, 1)
    >>> blues = torch.rand(6, 3, 8, 8, generator=g) * torch.tensor([0.1, 0.1, 1.0]).view(3, 1, 1)
    >>> seg = segment(torch.stack([reds, blues]), n_clusters=2, bins=8, generator=g)
    >>> seg.labels.tolist()
    [[0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1]]
    """
    if not isinstance(n_clusters, int) or isinstance(n_clusters, bool) or n_clusters < 1:
        raise ValueError(f"n_clusters must be a positive int, got {n_clusters!r}")
    if not isinstance(bins, int) or isinstance(bins, bool) or not 1 <= bins < _FINE_BINS:
        raise ValueError(f"bins must be an int in [1, {_FINE_BINS - 1}], got {bins!r}")
    for name, val in (("n_init", n_init), ("max_iter", max_iter)):
        if not isinstance(val, int) or isinstance(val, bool) or val < 1:
            raise ValueError(f"{name} must be a positive int, got {val!r}")
    if isinstance(edges, str):
        if edges not in ("adaptive", "quantile", "range"):
            raise ValueError(f"edges must be 'adaptive', 'quantile', 'range' or a tensor, got {edges!r}")
    elif not isinstance(edges, torch.Tensor):
        raise TypeError(f"edges must be a str or a torch.Tensor, got {type(edges).__name__}")

    grid, linear, batches = _grid_and_batches(btf, batch_size, encoding, max_pixels)
    total = 1
    for s in grid:
        total *= s
    if total < 1:
        raise ValueError(f"no images to segment (grid {grid})")
    if n_clusters > total:
        raise ValueError(f"n_clusters={n_clusters} exceeds the number of images ({total})")

    # One pass over the images: features at fixed edges ("range" or given), or, for the
    # data-driven modes, fine histograms from which the thresholds are then picked.
    feats: torch.Tensor | None = None
    pass_edges = torch.empty(0)
    seen = torch.zeros(total, dtype=torch.bool)
    channels = 0
    for flat_idx, imgs in batches:
        _check_batch(imgs)
        if feats is None:
            channels = 3 if imgs.shape[1] == 3 else 1
            pass_edges = _initial_edges(edges, bins, channels)
            feats = torch.empty(total, channels * pass_edges.shape[1], dtype=torch.float32, device=imgs.device)
        elif imgs.shape[1] != channels:
            raise ValueError(f"channel count changed between batches: {imgs.shape[1]} vs {channels}")
        flat_idx = flat_idx.to(feats.device)
        feats[flat_idx] = _cumulative_histograms(
            imgs.to(feats.device), pass_edges, linear, uniform=isinstance(edges, str)
        )
        seen[flat_idx.cpu()] = True
    if feats is None or not bool(seen.all()):
        raise ValueError(f"the BTF's batches did not cover all {total} images")

    if isinstance(edges, str) and edges in ("adaptive", "quantile"):
        # Thresholds chosen among the fine edges from the pooled CDF of the whole BTF: the
        # features are then exactly a column subset of the fine pass (F(t) = fraction < t).
        fine = feats.view(total, channels, _FINE_BINS - 1)
        pooled = fine.mean(dim=0).double().cpu()  # pooled CDF at e_1..e_{FINE-1}
        cols = _edge_columns(pooled, bins, edges)
        used_edges = torch.gather(pass_edges.cpu(), 1, cols).to(torch.float32)
        flat_cols = (cols + torch.arange(channels)[:, None] * (_FINE_BINS - 1)).flatten()
        feats = feats[:, flat_cols.to(feats.device)]
    else:
        used_edges = pass_edges.to(torch.float32)

    # K-means on the CPU (the features are small: 6561 x 96 for a Bonn BTF).
    raw, centers_raw, dist, inertia = _kmeans(feats.detach().cpu().double(), n_clusters, n_init, max_iter, generator)

    # Canonical numbering: by first occurrence in flat order (clusters left empty go last).
    first = torch.full((n_clusters,), total, dtype=torch.long)
    first.scatter_reduce_(0, raw, torch.arange(total), reduce="amin")
    order = torch.argsort(first, stable=True)  # new k -> old k
    remap = torch.empty_like(order)
    remap[order] = torch.arange(n_clusters)
    labels = remap[raw]
    dist = dist[:, order]
    centers = centers_raw[order]
    sizes = torch.bincount(labels, minlength=n_clusters)
    if bool((sizes == 0).any()):
        raise ValueError(
            f"only {int((sizes > 0).sum())} distinct appearance clusters found for n_clusters={n_clusters}; "
            "lower n_clusters"
        )

    # Representative: the member closest to its centre (non-members masked out).
    member = labels[:, None] == torch.arange(n_clusters)[None, :]
    rep_flat = torch.where(member, dist, torch.full_like(dist, float("inf"))).argmin(dim=0)
    # divmod, not torch.unravel_index: its first call imports torch.fx's symbolic shapes (and
    # sympy), 0.5 s of a fit measured by benchmarks/speed.py.
    coords, rest = [], rep_flat
    for n in reversed(grid):
        coords.append(rest % n)
        rest = rest // n
    reps = torch.stack(coords[::-1], dim=1)

    device = feats.device
    return Segmentation(
        labels=labels.view(grid).to(device),
        representatives=reps.to(device),
        centers=centers.to(device=device, dtype=torch.float32),
        features=feats,
        edges=used_edges.to(device),
        sizes=sizes.to(device),
        inertia=inertia,
        n_clusters=n_clusters,
        linear=linear,
    )


# --------------------------------------------------------------------------------------------
# K-means (k-means++ seeding, Lloyd iterations with Hamerly's bounds)
# --------------------------------------------------------------------------------------------


def _sq_dists(x: torch.Tensor, x_sq: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Squared distances ``(N, K)`` of rows of ``x`` to rows of ``c`` (one matrix product)."""
    return torch.addmm(x_sq[:, None] + (c * c).sum(1)[None, :], x, c.T, alpha=-2.0).clamp_(min=0.0)


def _top2(d2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Smallest and second-smallest entry of each row of ``d2 (M, K)`` (K >= 2) and the
    smallest's column: (first (M,), second (M,), argmin (M,)). Two ``min`` passes: several
    times faster than ``topk`` on narrow rows."""
    first, arg = d2.min(dim=1)
    second = d2.scatter(1, arg[:, None], math.inf).min(dim=1).values
    return first, second, arg


def _kmeans_pp(x: torch.Tensor, x_sq: torch.Tensor, k: int, runs: int, generator: torch.Generator | None
               ) -> torch.Tensor:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii; ``2 + log k`` trials per centre, as
    scikit-learn does) of ``runs`` independent restarts at once: each new centre is the best
    of the trials drawn with probability proportional to the squared distance to the nearest
    centre so far. Returns the centres ``(runs, k, F)``."""
    n = x.shape[0]
    trials = 2 + int(math.log(k))
    gdev = generator.device if generator is not None else torch.device("cpu")
    draws = torch.rand(runs, 1 + (k - 1) * trials, generator=generator, dtype=torch.float64, device=gdev).cpu()
    idx = torch.empty(runs, k, dtype=torch.long)
    idx[:, 0] = (draws[:, 0] * n).long().clamp_(max=n - 1)
    closest = _sq_dists(x, x_sq, x[idx[:, 0]]).T.contiguous()  # (runs, N)
    rows = torch.arange(runs)
    for c in range(1, k):
        cum = closest.cumsum(1)
        u = draws[:, 1 + (c - 1) * trials:1 + c * trials] * cum[:, -1:]
        cand = torch.searchsorted(cum, u.contiguous()).clamp_(max=n - 1)  # (runs, trials)
        d = _sq_dists(x, x_sq, x[cand.flatten()]).T.reshape(runs, trials, n)
        d = torch.minimum(d, closest[:, None, :])
        best = d.sum(2).argmin(1)
        idx[:, c] = cand[rows, best]
        closest = d[rows, best]
    return x[idx]


def _lloyd(x: torch.Tensor, x_sq: torch.Tensor, centers: torch.Tensor, max_iter: int, tol: float
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Lloyd's iterations from ``centers``; returns (labels (N,), centres (K, F)).

    Hamerly's bounds skip the distance computation of points that provably keep their centre
    (upper bound to the own centre below the lower bound to every other one, or below half the
    distance to the nearest other centre), so late iterations cost O(N) instead of O(N K F).
    The labels are those plain Lloyd iterations give (up to ties); stops when no label changes
    or the centres move less than ``tol`` (squared, summed), as scikit-learn does.
    """
    n, k = x.shape[0], centers.shape[0]
    if k == 1:
        return torch.zeros(n, dtype=torch.long), x.mean(0, keepdim=True)
    first, second, labels = _top2(_sq_dists(x, x_sq, centers))
    upper, lower = first.sqrt_(), second.sqrt_()
    # Rounding slack of the bounds (distances from the expansion |x|^2 + |c|^2 - 2 x.c).
    margin = 8.0 * (torch.finfo(x.dtype).eps * (1.0 + float(x_sq.max()))) ** 0.5
    sums = torch.zeros_like(centers).index_add_(0, labels, x)
    counts = torch.bincount(labels, minlength=k).to(x.dtype)
    for _ in range(max_iter):
        empty = counts == 0
        new = sums / counts.clamp(min=1)[:, None]
        if bool(empty.any()):
            # Move each empty centre to the point farthest from its own centre (as sklearn);
            # then every bound is reset and the sums rebuilt.
            far = torch.argsort(upper, descending=True)[: int(empty.sum())]
            new[empty] = x[far]
            lower.zero_()
        move = (new - centers).norm(dim=1)
        shift = float((move * move).sum())
        centers = new
        # Bounds after the move: the own centre moved by move[a], any other by at most the
        # largest move among the others.
        upper += move.index_select(0, labels)
        lower -= float(move.max())
        check = (upper + margin > lower).nonzero().flatten()
        changed = 0
        if check.numel():
            xc = x.index_select(0, check)
            first, second, new_labels = _top2(_sq_dists(xc, x_sq.index_select(0, check), centers))
            old = labels.index_select(0, check)
            moved = (new_labels != old).nonzero().flatten()
            changed = moved.numel()
            if changed:
                rows, old_l, new_l = check[moved], old[moved], new_labels[moved]
                xr = xc.index_select(0, moved)
                sums.index_add_(0, new_l, xr).index_add_(0, old_l, xr, alpha=-1.0)
                one = torch.ones(changed, dtype=x.dtype)
                counts.index_add_(0, new_l, one).index_add_(0, old_l, one, alpha=-1.0)
                labels.index_copy_(0, rows, new_l)
            upper.index_copy_(0, check, first.sqrt_())
            lower.index_copy_(0, check, second.sqrt_())
        if bool(empty.any()):
            sums = torch.zeros_like(centers).index_add_(0, labels, x)
            counts = torch.bincount(labels, minlength=k).to(x.dtype)
        if changed == 0 or shift <= tol:
            break
    return labels, centers


def _kmeans(x: torch.Tensor, k: int, n_init: int, max_iter: int, generator: torch.Generator | None,
            tol: float = 1e-4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """Best of ``n_init`` k-means runs on CPU ``x (N, F)`` (float64 in and out).

    Seeding and Lloyd iterations run in float32 on the centred features (centring keeps the
    norms, hence the rounding of the distance expansion, small; the bounds carry a matching
    slack); the final assignment, distances and inertia of every run are float64.
    Returns (labels (N,), centres (K, F), distances (N, K), inertia). ``tol`` is relative to
    the mean feature variance (scikit-learn's convention). Deterministic for a given generator.
    """
    x = x.double()
    mu = x.mean(0)
    xc64 = x - mu
    xc64_sq = (xc64 * xc64).sum(1)
    xc = xc64.float()
    xc_sq = (xc * xc).sum(1)
    tol_abs = tol * float(xc64_sq.mean() / x.shape[1])
    best, best_inertia = None, math.inf
    for init in _kmeans_pp(xc, xc_sq, k, n_init, generator):
        _, centers = _lloyd(xc, xc_sq, init, max_iter, tol_abs)
        inertia = float(_sq_dists(xc, xc_sq, centers).min(1).values.double().sum())
        if inertia < best_inertia:
            best, best_inertia = centers, inertia
    c64 = best.double()
    d2 = _sq_dists(xc64, xc64_sq, c64)
    labels = d2.argmin(1)  # consistent with the final centres
    inertia = float(d2.gather(1, labels[:, None]).sum())
    centers = c64 + mu
    return labels, centers, d2.sqrt(), inertia


# --------------------------------------------------------------------------------------------
# Eigen-analysis: how many clusters
# --------------------------------------------------------------------------------------------


def eigen_energy(
    btf: Any,
    size: int = 16,
    *,
    center: bool = True,
    batch_size: int = 256,
    encoding: str | None = None,
) -> torch.Tensor:
    """Cumulative energy fraction of the principal components of the BTF images.

    Each image is area-downsampled to ``size x size`` and flattened (``D = C size^2``); the
    ``D x D`` second-moment matrix is accumulated in float64 batch by batch (never the
    ``N x N`` Gram matrix), centred on the mean image when ``center``, and its eigenvalues
    sorted descending give ``energy[k] = sum(lambda[:k+1]) / sum(lambda)``. Values as encoded
    (sRGB in [0, 1] or linear).

    Returns
    -------
    torch.Tensor
        float64 ``(min(N, D),)`` non-decreasing, last entry 1 (all zeros for a constant BTF).

    Shape:
        ``(V, L, C, H, W)`` or ``(N, C, H, W)`` -> ``(min(N, C size^2),)``.

    Example
    -------
    >>> import torch
    >>> imgs = torch.rand(4, 1, 1, 1, 1).expand(4, 1, 1, 8, 8)  # one varying brightness
    >>> eigen_energy(imgs, size=4)[0].item() > 0.999
    True
    """
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise ValueError(f"size must be a positive int, got {size!r}")
    grid, _, batches = _grid_and_batches(btf, batch_size, encoding)
    total = 1
    for s in grid:
        total *= s
    moment: torch.Tensor | None = None
    mean_sum: torch.Tensor | None = None
    count = 0
    for _, imgs in batches:
        _check_batch(imgs)
        x = _as_float(imgs)
        x = F.interpolate(x, size=(size, size), mode="area") if x.shape[-2:] != (size, size) else x
        x = x.reshape(x.shape[0], -1).double()
        if moment is None:
            moment = x.new_zeros(x.shape[1], x.shape[1])
            mean_sum = x.new_zeros(x.shape[1])
        moment += x.T @ x
        mean_sum += x.sum(dim=0)
        count += x.shape[0]
    if moment is None or mean_sum is None or count == 0:
        raise ValueError(f"no images for the eigen-analysis (grid {grid})")
    if center:
        mean = mean_sum / count
        moment = moment - count * torch.outer(mean, mean)
    eig = torch.linalg.eigvalsh(moment).flip(0).clamp(min=0.0)[: min(count, moment.shape[0])]
    tot = eig.sum()
    if tot <= 0:
        return torch.zeros_like(eig)
    return (eig.cumsum(0) / tot).clamp(max=1.0)


def suggest_clusters(
    btf: Any,
    energy: float = 0.9,
    size: int = 16,
    *,
    batch_size: int = 256,
    encoding: str | None = None,
) -> int:
    """Suggest the number of clusters for :func:`segment` by eigen-analysis of the images.

    ``m`` = the fewest centred principal components (of the downsampled images, see
    :func:`eigen_energy`) that hold the fraction ``energy`` of the variance; the suggestion is
    ``m + 1``, because K cluster centres span an affine subspace of dimension K - 1 (K well
    separated appearance groups produce K - 1 dominant centred components). The result is
    clipped to ``[1, N]``; a constant BTF gives 1. Illumination changes (shading, shadows,
    highlights) are appearance modes too, so on a BTF the suggestion counts more than the
    materials (measured: 13 for the 4-material ``synthetic_btf_groups`` at energy 0.9).

    Parameters
    ----------
    btf : BTF or torch.Tensor
        As for :func:`segment`.
    energy : float
        Energy (variance) fraction in (0, 1], default 0.9.
    size : int
        Images are area-downsampled to ``size x size`` first (default 16).

    Returns
    -------
    int
        Suggested number of clusters.

    Shape:
        ``(V, L, C, H, W)`` / ``(N, C, H, W)`` / BTF -> int.

    Example
    -------
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> base = torch.rand(3, 3, 8, 8, generator=g)  # three distinct appearances
    >>> imgs = base.repeat_interleave(5, 0) + 0.01 * torch.rand(15, 3, 8, 8, generator=g)
    >>> suggest_clusters(imgs, energy=0.95, size=8)
    3
    """
    if not isinstance(energy, (int, float)) or isinstance(energy, bool) or not 0.0 < float(energy) <= 1.0:
        raise ValueError(f"energy must be in (0, 1], got {energy!r}")
    cum = eigen_energy(btf, size=size, batch_size=batch_size, encoding=encoding)
    if cum.numel() == 0 or cum[-1] <= 0:
        return 1
    # Tolerance: the cumulative sum of an exact split can land a rounding error below 1.
    m = int(torch.searchsorted(cum, torch.tensor([float(energy) - 1e-12], dtype=cum.dtype)).item()) + 1
    return int(min(m + 1, _num_images(btf)))


def _num_images(btf: Any) -> int:
    if isinstance(btf, torch.Tensor):
        n = 1
        for s in btf.shape[:-3]:
            n *= int(s)
        return n
    return int(btf.shape[0]) * int(btf.shape[1])
