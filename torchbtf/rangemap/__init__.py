"""Range map of a BTF: robust photometric stereo and normal integration (MODEL.md "Range map").

:func:`estimate` takes the images of one view of a BTF (default: the view closest to the surface
normal), runs :func:`photometric_stereo` on their linear luminance with the BTF's light
directions, and integrates the normals to heights (:func:`integrate_normals`).

Example
-------
>>> import torch
>>> from torchbtf.rangemap import photometric_stereo, integrate_normals
>>> lights = torch.tensor([[0., 0., 1.], [.6, 0., .8], [0., .6, .8], [-.6, 0., .8], [0., -.6, .8]])
>>> res = photometric_stereo(torch.rand(5, 3, 16, 16), lights)
>>> integrate_normals(res.normals).shape
torch.Size([16, 16])
"""
from __future__ import annotations

import dataclasses

import torch

from .integrate import (
    height_to_normals,
    integrate_gradients,
    integrate_normals,
    normals_to_gradients,
)
from .photometric import (
    REC709,
    PhotometricResult,
    PhotometricStereo,
    check_light_directions,
    luminance,
    photometric_stereo,
)

__all__ = [
    "REC709",
    "PhotometricResult",
    "PhotometricStereo",
    "RangeMap",
    "check_light_directions",
    "default_view",
    "estimate",
    "height_to_normals",
    "integrate_gradients",
    "integrate_normals",
    "luminance",
    "normals_to_gradients",
    "photometric_stereo",
]


@dataclasses.dataclass(frozen=True)
class RangeMap:
    """A material's range map estimated from one view of a BTF.

    Attributes
    ----------
    height : torch.Tensor
        ``(H, W)`` zero-mean heights in pixel units (CONVENTIONS.md frame).
    normals : torch.Tensor
        ``(3, H, W)`` unit normals from photometric stereo.
    albedo : torch.Tensor
        ``(C, H, W)`` linear Lambertian albedo per channel.
    reliability : torch.Tensor
        ``(H, W)`` in ``[0, 1]`` (:class:`PhotometricResult`).
    view : int
        Index of the BTF view the images came from.
    """

    height: torch.Tensor
    normals: torch.Tensor
    albedo: torch.Tensor
    reliability: torch.Tensor
    view: int


def default_view(view_angles: torch.Tensor) -> int:
    """Index of the view with theta closest to 0 (the first one on ties).

    Shape:
        ``view_angles (V, 2)`` of ``(theta, phi)`` degrees.

    Example
    -------
    >>> default_view(torch.tensor([[15., 0.], [0., 0.], [30., 90.]]))
    1
    """
    if not isinstance(view_angles, torch.Tensor) or view_angles.dim() != 2 or view_angles.shape[1] != 2:
        raise ValueError(f"view_angles must be a (V, 2) tensor, got {getattr(view_angles, 'shape', view_angles)}")
    if view_angles.shape[0] == 0:
        raise ValueError("the BTF has no views")
    return int(view_angles[:, 0].abs().argmin())


def estimate(btf, view: int | None = None, *, periodic: bool = True, **options) -> RangeMap:
    """Range map of a BTF from all lights of one view.

    Parameters
    ----------
    btf : torchbtf.BTF
        The measurement; images of any view are registered to the surface, so the normals are in
        the surface frame whichever view is used.
    view : int, optional
        View index; default :func:`default_view` (theta closest to 0).
    periodic : bool
        Integrate on the torus (True) or with mirror borders (False), see
        :func:`integrate_normals`. Measured (cropped) samples are not periodic: the mirror option
        avoids wrap-around artefacts there; toroidal synthetic samples use True.
    **options
        Passed to :func:`photometric_stereo` (``method``, ``trim``, ...).

    Returns
    -------
    RangeMap
        Heights ``(H, W)``, normals ``(3, H, W)``, albedo ``(C, H, W)``, reliability ``(H, W)``,
        the view used.

    Shape:
        ``btf (V, L, C, H, W)`` -> ``height (H, W)``.

    Example
    -------
    >>> from torchbtf.data import synthetic_btf  # doctest: +SKIP
    >>> btf, truth = synthetic_btf(size=32)  # doctest: +SKIP
    >>> estimate(btf).height.shape  # doctest: +SKIP
    torch.Size([32, 32])
    """
    for attr in ("view_angles", "view_stack", "directions", "num_views"):
        if not hasattr(btf, attr):
            raise TypeError(f"btf must be a torchbtf.BTF (missing .{attr}), got {type(btf).__name__}")
    if view is None:
        view = default_view(btf.view_angles)
    if not isinstance(view, int) or isinstance(view, bool):
        raise TypeError(f"view must be an int index, got {type(view).__name__}")
    if not 0 <= view < btf.num_views:
        raise ValueError(f"view {view} is out of range for a BTF with {btf.num_views} views")
    images = btf.view_stack(view, linear=True)
    _, light_vecs = btf.directions()
    res = photometric_stereo(images, light_vecs.to(images.device), **options)
    height = integrate_normals(res.normals, periodic=periodic)
    return RangeMap(height=height, normals=res.normals, albedo=res.albedo,
                    reliability=res.reliability, view=view)
