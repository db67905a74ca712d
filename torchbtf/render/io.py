"""Writing renders: PNG (8-bit sRGB) and OpenEXR (linear float colour plus a ``Z`` depth channel).

Every file is written atomically: to a temporary file in the target folder, then ``os.replace``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..io import atomic_path, write_exr
from .bump import linear_to_srgb

__all__ = ["atomic_path", "write_depth", "write_image"]


def _hwc(color: Tensor) -> np.ndarray:
    if not isinstance(color, Tensor):
        raise TypeError(f"color must be a Tensor, got {type(color).__name__}")
    if color.dim() != 3 or color.shape[0] not in (1, 3, 4):
        raise ValueError(f"color must be (C, H, W) with C in (1, 3, 4), got shape {tuple(color.shape)}")
    return color.detach().to("cpu", torch.float32).permute(1, 2, 0).numpy()


def write_image(path: str | os.PathLike, color: Tensor, depth: Tensor | None = None) -> Path:
    """Write a linear-light render to ``.png`` (sRGB-encoded, 8-bit) or ``.exr`` (float32).

    Parameters
    ----------
    path : str or PathLike
        Ending in ``.png`` or ``.exr``.
    color : Tensor
        Linear RGB (or grey) values; PNG clips to [0, 1] after sRGB encoding.
    depth : Tensor or None
        Eye-space depth (0 = background); stored as the EXR ``Z`` channel (ignored for PNG:
        use :func:`write_depth`).

    Shape:
        color ``(C, H, W)``, C in {1, 3, 4}; depth ``(H, W)``.

    Examples
    --------
    >>> import tempfile, os
    >>> p = write_image(os.path.join(tempfile.mkdtemp(), "x.png"), torch.rand(3, 4, 4))
    >>> p.suffix
    '.png'
    """
    path = Path(path)
    img = _hwc(color)
    ext = path.suffix.lower()
    if ext == ".png":
        from PIL import Image

        enc = linear_to_srgb(torch.from_numpy(img.copy())).numpy()
        u8 = np.round(enc * 255.0).astype(np.uint8)
        mode = {1: "L", 3: "RGB", 4: "RGBA"}[u8.shape[2]]
        with atomic_path(path) as tmp:
            Image.fromarray(u8[..., 0] if mode == "L" else u8, mode=mode).save(tmp, format="PNG")
    elif ext == ".exr":
        names = {1: "Y", 3: "RGB", 4: "RGBA"}[img.shape[2]]
        channels = {c: img[..., i] for i, c in enumerate(names)}
        if depth is not None:
            d = depth.detach().to("cpu", torch.float32).numpy()
            if d.shape != img.shape[:2]:
                raise ValueError(f"depth shape {d.shape} does not match the image {img.shape[:2]}")
            channels["Z"] = d
        write_exr(path, channels)
    else:
        raise ValueError(f"unsupported image format {ext!r} for {path}; use .png or .exr")
    return path


def write_depth(path: str | os.PathLike, depth: Tensor) -> Path:
    """Write a depth map: ``.exr`` (float32 ``Z``), ``.npy``, or ``.png`` (16-bit, 0 = background,
    65535 = the farthest surface; the range is min..max of the non-zero depths).

    Shape:
        depth ``(H, W)``.

    Examples
    --------
    >>> import tempfile, os
    >>> write_depth(os.path.join(tempfile.mkdtemp(), "d.npy"), torch.ones(2, 2)).suffix
    '.npy'
    """
    path = Path(path)
    if not isinstance(depth, Tensor) or depth.dim() != 2:
        raise ValueError(f"depth must be a (H, W) Tensor, got {getattr(depth, 'shape', type(depth))}")
    d = depth.detach().to("cpu", torch.float32).numpy()
    ext = path.suffix.lower()
    if ext == ".exr":
        write_exr(path, {"Z": d})
    elif ext == ".npy":
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.save(fh, d)
    elif ext == ".png":
        from PIL import Image

        fg = d > 0
        out = np.zeros(d.shape, np.uint16)
        if fg.any():
            lo, hi = float(d[fg].min()), float(d[fg].max())
            out[fg] = np.round(1 + (d[fg] - lo) / max(hi - lo, 1e-12) * 65534).astype(np.uint16)
        with atomic_path(path) as tmp:
            Image.fromarray(out).save(tmp, format="PNG")
    else:
        raise ValueError(f"unsupported depth format {ext!r} for {path}; use .exr, .npy or .png")
    return path
