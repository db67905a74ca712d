"""BTF data: the container, direction samplings, loaders/writers and a synthetic BTF.

Example
-------
>>> from torchbtf.data import synthetic_btf, sampling
>>> btf, truth = synthetic_btf(sampling.ubo81()[:4], size=16)
>>> btf.shape
(4, 4, 3, 16, 16)
"""

from . import sampling
from .btf import BTF, ImageSource, linear_to_srgb, srgb_to_linear
from .loaders import load_btf, save_btf
from .stream import TextureStream
from .synthetic import SyntheticTruth, synthetic_btf, synthetic_btf_groups

__all__ = [
    "BTF",
    "ImageSource",
    "SyntheticTruth",
    "TextureStream",
    "linear_to_srgb",
    "load_btf",
    "sampling",
    "save_btf",
    "srgb_to_linear",
    "synthetic_btf",
    "synthetic_btf_groups",
]
