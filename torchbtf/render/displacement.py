"""Displacement mapping: meshes displaced by a (roller-enlarged) range map, and their face frames.

Two sources of geometry:

* :func:`grid_mesh` — a regular grid in the world xy-plane (z up, out of the surface) whose
  vertices are lifted by the range map;
* :func:`displace_mesh` — a user's :class:`trimesh.Trimesh` with UVs, whose vertices move along
  their normals by the range map sampled at their UVs.

UVs follow the OpenGL convention used by pyrender: ``u`` grows with the image column, ``v``
grows *up* the image (``v = 1`` is row 0). The texture frame of the surface at a face is then
the CONVENTIONS.md frame: x = ∂P/∂u (column direction), y = ∂P/∂v (up the image), z = normal.

Heights are in pixel (texel) units; one texel is ``sqrt(world area / (UV area · H · W))`` world
units, so ``height_scale=1`` gives the relief its true proportions.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "displace_mesh",
    "face_frames",
    "grid_mesh",
    "sample_periodic",
    "texel_size",
]


def sample_periodic(image: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup of a tileable image at UV coordinates, wrapping around its borders.

    Texel ``(row, col)`` has its centre at ``u = (col + 0.5) / W``, ``v = 1 − (row + 0.5) / H``.

    Shape:
        image ``(C, H, W)`` or ``(H, W)``; uv ``(N, 2)`` → ``(C, N)`` (or ``(N,)``).

    Examples
    --------
    >>> img = torch.arange(4.0).reshape(1, 2, 2)
    >>> sample_periodic(img, torch.tensor([[0.25, 0.75], [0.0, 0.75]]))
    tensor([[0.0000, 0.5000]])
    """
    squeeze = image.dim() == 2
    img = image.unsqueeze(0) if squeeze else image
    if img.dim() != 3:
        raise ValueError(f"image must be (H, W) or (C, H, W), got shape {tuple(image.shape)}")
    uv = torch.as_tensor(uv, dtype=torch.float64, device=img.device)
    if uv.dim() != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got shape {tuple(uv.shape)}")
    h, w = img.shape[-2:]
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0).to(img.dtype), (y - y0).to(img.dtype)
    c0, r0 = x0.long() % w, y0.long() % h
    c1, r1 = (c0 + 1) % w, (r0 + 1) % h
    top = img[:, r0, c0] * (1 - fx) + img[:, r0, c1] * fx
    bot = img[:, r1, c0] * (1 - fx) + img[:, r1, c1] * fx
    out = top * (1 - fy) + bot * fy
    return out[0] if squeeze else out


def _trimesh():
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("displacement needs trimesh: pip install 'torchbtf[render]'") from exc
    return trimesh


def _check_height(height: Tensor) -> Tensor:
    if not isinstance(height, Tensor):
        raise TypeError(f"height must be a Tensor, got {type(height).__name__}")
    if height.dim() != 2 or min(height.shape) < 2:
        raise ValueError(f"height must be (H, W) with H, W >= 2, got shape {tuple(height.shape)}")
    if not bool(torch.isfinite(height).all()):
        raise ValueError("height contains non-finite values")
    return height.detach().to(torch.float64)


def texel_size(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, tex_hw: tuple[int, int]) -> float:
    """World length of one texel: ``sqrt(world area / (UV area · H · W))`` over all faces.

    Shape:
        vertices ``(V, 3)``, faces ``(F, 3)``, uv ``(V, 2)``.

    Examples
    --------
    >>> v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], float); f = np.array([[0, 1, 2]])
    >>> texel_size(v, f, np.array([[0, 0], [1, 0], [0, 1]], float), (4, 4))
    0.5
    """
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    t = uv[faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    if uv_area <= 0 or area <= 0:
        raise ValueError("mesh has zero world or UV area: cannot relate texels to world units")
    return float(np.sqrt(area / (uv_area * tex_hw[0] * tex_hw[1])))


def grid_mesh(
    height: Tensor,
    grid: int | tuple[int, int] | None = None,
    extent: float = 1.0,
    height_scale: float = 1.0,
):
    """A grid in the world xy-plane displaced along +z by a range map.

    The grid spans ``extent`` world units along x (columns) and ``extent · H / W`` along y (up
    the image), centred on the origin; vertex ``(i, j)`` has UV ``(j / (nx − 1), 1 − i / (ny − 1))``
    and height ``height_scale · texel · h(uv)`` with ``texel = extent / W``. Faces are
    counter-clockwise seen from +z.

    Parameters
    ----------
    height : Tensor
        Range map ``(H, W)`` in pixel units (e.g. ``model.height_map(size)``).
    grid : int or (ny, nx) or None
        Vertices per side; None = one vertex per texel (``(H, W)``).
    extent : float
        World width of the grid.
    height_scale : float
        Relief exaggeration (1 = true proportions).

    Returns
    -------
    trimesh.Trimesh
        With ``visual.uv`` set and ``process=False`` (vertex order kept).

    Shape:
        height ``(H, W)`` → ``ny · nx`` vertices, ``2 (ny − 1)(nx − 1)`` faces.

    Examples
    --------
    >>> m = grid_mesh(torch.zeros(8, 8), grid=4)
    >>> m.vertices.shape, m.faces.shape
    ((16, 3), (18, 3))
    """
    h = _check_height(height)
    if extent <= 0:
        raise ValueError(f"extent must be positive, got {extent}")
    th, tw = h.shape
    if grid is None:
        ny, nx = th, tw
    elif isinstance(grid, int):
        ny, nx = grid, grid
    else:
        ny, nx = (int(g) for g in grid)
    if ny < 2 or nx < 2:
        raise ValueError(f"grid must have at least 2 vertices per side, got {(ny, nx)}")
    u = torch.linspace(0.0, 1.0, nx, dtype=torch.float64)
    v = torch.linspace(1.0, 0.0, ny, dtype=torch.float64)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    uv = torch.stack((uu.reshape(-1), vv.reshape(-1)), 1)
    texel = extent / tw
    z = sample_periodic(h, uv) * texel * height_scale
    x = (uv[:, 0] - 0.5) * extent
    y = (uv[:, 1] - 0.5) * extent * th / tw
    vertices = torch.stack((x, y, z), 1).numpy()
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    # a is up-left, b below it (−y), c right of it (+x): (a, b, c) and (b, d, c) wind CCW about +z
    faces = np.concatenate((np.stack((a, b, c), -1).reshape(-1, 3), np.stack((b, d, c), -1).reshape(-1, 3)))
    trimesh = _trimesh()
    visual = trimesh.visual.TextureVisuals(uv=uv.numpy())
    return trimesh.Trimesh(vertices=vertices, faces=faces, visual=visual, process=False)


def mesh_uv(mesh) -> np.ndarray:
    """The ``(V, 2)`` UVs of a trimesh, or a ``ValueError`` if it has none."""
    uv = getattr(getattr(mesh, "visual", None), "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        raise ValueError("mesh has no per-vertex UV coordinates (needed to map the BTF texture)")
    return np.asarray(uv, dtype=np.float64)


def displace_mesh(mesh, height: Tensor, height_scale: float = 1.0):
    """Move a UV-mapped mesh's vertices along their normals by the range map at their UVs.

    The displacement is ``height_scale · texel · (h(uv) − mean h)`` world units, ``texel`` from
    :func:`texel_size` (the mean is removed so the mesh keeps its overall size). Vertices
    duplicated along UV seams move consistently only where the range map tiles across the
    seam (the roller makes it periodic).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        With ``visual.uv`` (one UV per vertex).
    height : Tensor
        Range map ``(H, W)`` in pixel units.
    height_scale : float
        Relief exaggeration.

    Returns
    -------
    trimesh.Trimesh
        A new mesh (the input is not modified), UVs kept.

    Shape:
        height ``(H, W)``; the mesh keeps its vertex and face counts.

    Examples
    --------
    >>> import trimesh
    >>> m = grid_mesh(torch.zeros(4, 4), grid=3)
    >>> displace_mesh(m, torch.ones(4, 4)).vertices.shape
    (9, 3)
    """
    trimesh = _trimesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    h = _check_height(height)
    uv = mesh_uv(mesh)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    texel = texel_size(vertices, faces, uv, tuple(h.shape))
    d = (sample_periodic(h, torch.from_numpy(uv)) - h.mean()).numpy() * texel * height_scale
    moved = vertices + np.asarray(mesh.vertex_normals, dtype=np.float64) * d[:, None]
    visual = trimesh.visual.TextureVisuals(uv=uv)
    return trimesh.Trimesh(vertices=moved, faces=faces, visual=visual, process=False)


def face_frames(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-face texture frames (x = ∂P/∂u, y = ∂P/∂v, z = normal, right-handed) and centroids.

    The tangent is made orthogonal to the face normal (Gram–Schmidt) and ``y = z × x``; faces
    whose UVs are degenerate get an arbitrary tangent perpendicular to the normal.

    Returns
    -------
    frames : ndarray ``(F, 3, 3)``
        Rows x, y, z of each face's frame (world coordinates); ``frames @ d`` expresses a world
        direction ``d`` in the face's texture frame.
    centroids : ndarray ``(F, 3)``

    Shape:
        vertices ``(V, 3)``, faces ``(F, 3)``, uv ``(V, 2)``.

    Examples
    --------
    >>> m = grid_mesh(torch.zeros(4, 4), grid=2)
    >>> fr, c = face_frames(m.vertices, m.faces, m.visual.uv)
    >>> np.round(fr[0], 6).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    t = np.asarray(uv, dtype=np.float64)[faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    n = np.cross(e1, e2)
    n_len = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(n_len > 0, n_len, 1.0)
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    safe = np.abs(det) > 1e-15
    tangent = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / np.where(safe, det, 1.0)[:, None]
    tangent = tangent - (tangent * n).sum(1, keepdims=True) * n
    t_len = np.linalg.norm(tangent, axis=1, keepdims=True)
    bad = (~safe) | (t_len[:, 0] < 1e-12)
    if bad.any():  # any unit vector perpendicular to n
        helper = np.where(np.abs(n[bad, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        alt = np.cross(n[bad], helper)
        tangent[bad] = alt
        t_len[bad] = np.linalg.norm(alt, axis=1, keepdims=True)
    x = tangent / t_len
    y = np.cross(n, x)
    return np.stack((x, y, n), axis=1) + 0.0, tri.mean(axis=1)  # + 0.0: no -0.0 entries
