"""Built-in real textures (shipped by scikit-image), for demos, tests and benchmarks."""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["TEXTURES", "builtin_texture"]

# name -> (loader in skimage.data, crop rows, crop cols): crops that hold only the material.
TEXTURES = {
    "wood": ("coffee", slice(5, 395), slice(490, 600)),  # the table top right of the saucer
}


def builtin_texture(name: str = "wood", size: int | tuple[int, int] | None = None,
                    dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A real colour texture as an sRGB-encoded ``(1, 3, H, W)`` batch in ``[0, 1]``.

    ``size=None`` gives the crop as it is (wood: 390×110); a larger ``size`` mirror-tiles the
    crop (continuous at the tile borders) and crops it.

    Examples
    --------
    >>> builtin_texture(size=64).shape
    torch.Size([1, 3, 64, 64])
    """
    import skimage.data

    if name not in TEXTURES:
        raise ValueError(f"unknown built-in texture {name!r}; choose from {sorted(TEXTURES)}")
    loader, rows, cols = TEXTURES[name]
    img = getattr(skimage.data, loader)()[rows, cols].astype(np.float64) / 255.0
    if size is not None:
        h, w = (size, size) if isinstance(size, int) else size
        if h < 1 or w < 1:
            raise ValueError(f"size must be positive, got {size!r}")
        reps = (-(-h // img.shape[0]), -(-w // img.shape[1]))
        tiles = [[img[:: 1 if r % 2 == 0 else -1, :: 1 if c % 2 == 0 else -1] for c in range(reps[1])]
                 for r in range(reps[0])]
        img = np.concatenate([np.concatenate(row, axis=1) for row in tiles], axis=0)
        img = img[:h, :w]
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None].to(dtype)
