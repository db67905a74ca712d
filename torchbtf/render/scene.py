"""Scenes: a dataclass API, JSON/YAML scene files, and a renderer that computes only what it needs.

A scene holds objects (a model file + a grid or a UV-mapped mesh displaced by the model's range
map), lights, a camera and an image size. :class:`SceneRenderer` renders it with pyrender
offscreen (OSMesa, or EGL, see :mod:`torchbtf.render.gl`):

1. **plan** (:mod:`torchbtf.render.planner`): per object and light, the direction cluster of
   every visible face and the texture resolution its screen footprint needs;
2. **synthesize** only those clusters, at only that pyramid level, through a
   :class:`~torchbtf.render.planner.TextureCache` shared by all frames;
3. **render** one unlit pass per light: faces are split by cluster, each group textured with
   its cluster's synthesis (one primitive per cluster, all with the object's UVs); faces a light
   does not reach are black in its pass. The passes are summed in linear light, weighted by each
   light's intensity and colour (the BTF texture already contains the reflectance for its
   light and view, so no GL lighting is applied).

The :class:`RenderLog` lists per frame the clusters computed, reused from the cache and skipped,
the skip levels and the times.

Scene file (JSON, or YAML when PyYAML is installed); relative paths are relative to the file::

    {
      "width": 256, "height": 256, "background": [0, 0, 0],
      "camera": {"position": [0, -1.2, 1.2], "target": [0, 0, 0], "up": [0, 0, 1], "yfov": 45},
      "lights": [{"type": "directional", "direction": [0.5, 0, 1], "intensity": 1.0}],
      "objects": [{"model": "leather.pt", "mesh": "grid", "size": [256, 256], "grid": 128,
                   "extent": 1.0, "height_scale": 1.0, "seed": 0}],
      "visibility": "faces", "footprint_quantile": 0.0
    }

World frame: the grid lies in the xy-plane with z out of its surface; a light ``direction``
points from the scene towards the light.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
import weakref
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .bump import linear_to_srgb, srgb_to_linear
from .displacement import displace_mesh, grid_mesh, mesh_uv
from .gl import choose_backend, import_pyrender
from .io import atomic_path, write_depth, write_image
from .planner import (
    ModelLike,
    ObjectGeometry,
    ObjectPlan,
    TextureCache,
    cluster_generator,
    look_at,
    perspective,
    plan_object,
)

__all__ = [
    "Camera",
    "FrameLog",
    "Light",
    "RenderLog",
    "RenderResult",
    "Scene",
    "SceneError",
    "SceneObject",
    "SceneRenderer",
    "load_scene",
    "orbit_lights",
    "render_frames",
    "render_scene",
    "render_scene_file",
]

Vec3 = tuple[float, float, float]


class SceneError(ValueError):
    """A scene (file or dataclass) is invalid; the message names the offending field."""


def _vec3(value: Any, where: str, *, nonzero: bool = False) -> Vec3:
    try:
        arr = [float(x) for x in value]
    except (TypeError, ValueError):
        raise SceneError(f"{where}: expected 3 numbers, got {value!r}") from None
    if len(arr) != 3 or not all(math.isfinite(x) for x in arr):
        raise SceneError(f"{where}: expected 3 finite numbers, got {value!r}")
    if nonzero and not any(arr):
        raise SceneError(f"{where}: must not be the zero vector")
    return tuple(arr)  # type: ignore[return-value]


def _positive(value: Any, where: str, kind: type = float) -> Any:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or (kind is int and not float(value).is_integer())
    ):
        raise SceneError(f"{where}: expected a positive {kind.__name__}, got {value!r}")
    if not value > 0:
        raise SceneError(f"{where}: expected a positive {kind.__name__}, got {value!r}")
    return kind(value)


@dataclass
class Camera:
    """Perspective camera looking from ``position`` at ``target``; ``yfov`` in degrees.

    Examples
    --------
    >>> Camera(position=(0, 0, 2)).pose()[:3, 3].tolist()
    [0.0, 0.0, 2.0]
    """

    position: Vec3 = (0.0, 0.0, 2.0)
    target: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 1.0, 0.0)
    yfov: float = 45.0
    znear: float = 0.01
    zfar: float = 100.0

    def validate(self, where: str = "camera") -> None:
        self.position = _vec3(self.position, f"{where}.position")
        self.target = _vec3(self.target, f"{where}.target")
        self.up = _vec3(self.up, f"{where}.up", nonzero=True)
        self.yfov = _positive(self.yfov, f"{where}.yfov")
        if not self.yfov < 180:
            raise SceneError(f"{where}.yfov: must be below 180 degrees, got {self.yfov}")
        self.znear = _positive(self.znear, f"{where}.znear")
        self.zfar = _positive(self.zfar, f"{where}.zfar")
        if self.zfar <= self.znear:
            raise SceneError(f"{where}: zfar ({self.zfar}) must exceed znear ({self.znear})")
        try:
            self.pose()
        except ValueError as exc:
            raise SceneError(f"{where}: {exc}") from None

    def pose(self) -> np.ndarray:
        """Camera-to-world ``(4, 4)`` (OpenGL convention)."""
        return look_at(self.position, self.target, self.up)

    def projection(self, width: int, height: int) -> np.ndarray:
        return perspective(self.yfov, width / height, self.znear, self.zfar)


@dataclass
class Light:
    """A directional light (``direction`` points towards the light) or a point light.

    Examples
    --------
    >>> Light(direction=(0, 0, 1)).as_planner()[0]
    'directional'
    """

    type: str = "directional"
    direction: Vec3 | None = (0.0, 0.0, 1.0)
    position: Vec3 | None = None
    intensity: float = 1.0
    color: Vec3 = (1.0, 1.0, 1.0)

    def validate(self, where: str = "light") -> None:
        if self.type not in ("directional", "point"):
            raise SceneError(f"{where}.type: expected 'directional' or 'point', got {self.type!r}")
        if self.type == "directional":
            if self.direction is None:
                raise SceneError(f"{where}.direction: required for a directional light")
            self.direction = _vec3(self.direction, f"{where}.direction", nonzero=True)
        else:
            if self.position is None:
                raise SceneError(f"{where}.position: required for a point light")
            self.position = _vec3(self.position, f"{where}.position")
        if (
            isinstance(self.intensity, bool)
            or not isinstance(self.intensity, (int, float))
            or self.intensity < 0
        ):
            raise SceneError(f"{where}.intensity: expected a number >= 0, got {self.intensity!r}")
        self.color = _vec3(self.color, f"{where}.color")

    def as_planner(self) -> tuple[str, np.ndarray]:
        vec = self.direction if self.type == "directional" else self.position
        return self.type, np.asarray(vec, dtype=np.float64)


@dataclass
class SceneObject:
    """One displaced object.

    Attributes
    ----------
    model : str, PathLike or model
        A model file (loaded with ``torchbtf.BTFSAR.load``) or a fitted model object.
    mesh : str
        ``"grid"`` or a mesh file with UVs (anything ``trimesh.load`` reads, e.g. OBJ).
    size : (H, W) or None
        Texture and range-map size in texels (None: as fitted).
    grid : int or None
        Grid vertices per side (None: one per texel, capped at 256).
    extent : float
        World width of the grid.
    height_scale : float
        Relief exaggeration (1 = true proportions).
    pose : 4×4 nested list or None
        Object-to-world transform.
    seed : int
        Texture synthesis seed (cluster k uses ``cluster_generator(seed, k)``).
    max_skip_levels : int or None
        Cap on the pyramid levels dropped for small footprints (None: ``model.levels − 1``).
    name : str or None
    """

    model: Any
    mesh: str = "grid"
    size: tuple[int, int] | None = None
    grid: int | None = None
    extent: float = 1.0
    height_scale: float = 1.0
    pose: Any = None
    seed: int = 0
    max_skip_levels: int | None = None
    name: str | None = None

    def validate(self, where: str = "object") -> None:
        if self.model is None or (isinstance(self.model, str) and not self.model):
            raise SceneError(f"{where}.model: a model file or a model object is required")
        if not isinstance(self.model, (str, os.PathLike)) and not isinstance(self.model, ModelLike):
            raise SceneError(
                f"{where}.model: expected a path or a model with n_clusters, channels, cluster_of, "
                f"synthesize_cluster and height_map; got {type(self.model).__name__}"
            )
        if not isinstance(self.mesh, (str, os.PathLike)):
            raise SceneError(f"{where}.mesh: expected 'grid' or a mesh file path, got {self.mesh!r}")
        if self.size is not None:
            if not isinstance(self.size, (list, tuple)) or len(self.size) != 2:
                raise SceneError(f"{where}.size: expected [H, W], got {self.size!r}")
            self.size = tuple(_positive(s, f"{where}.size", int) for s in self.size)  # type: ignore[assignment]
        if self.grid is not None:
            self.grid = _positive(self.grid, f"{where}.grid", int)
            if self.grid < 2:
                raise SceneError(f"{where}.grid: needs at least 2 vertices per side, got {self.grid}")
        self.extent = _positive(self.extent, f"{where}.extent")
        if isinstance(self.height_scale, bool) or not isinstance(self.height_scale, (int, float)):
            raise SceneError(f"{where}.height_scale: expected a number, got {self.height_scale!r}")
        if self.pose is not None:
            arr = np.asarray(self.pose, dtype=np.float64) if _is_numeric(self.pose) else None
            if arr is None or arr.shape != (4, 4) or not np.isfinite(arr).all():
                raise SceneError(f"{where}.pose: expected a 4x4 matrix, got {self.pose!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SceneError(f"{where}.seed: expected an int, got {self.seed!r}")
        if self.max_skip_levels is not None and (
            isinstance(self.max_skip_levels, bool)
            or not isinstance(self.max_skip_levels, int)
            or self.max_skip_levels < 0
        ):
            raise SceneError(f"{where}.max_skip_levels: expected an int >= 0, got {self.max_skip_levels!r}")


def _is_numeric(x: Any) -> bool:
    try:
        np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return True


@dataclass
class Scene:
    """Objects, lights, camera and image size. ``visibility``: ``"faces"`` (frustum and
    back-face culling, cheap, conservative) or ``"pixels"`` (a face-id render pass: only faces
    that cover a pixel count). ``footprint_quantile``: see
    :func:`~torchbtf.render.planner.plan_object` (0 = never under one texel per pixel).

    Examples
    --------
    >>> s = Scene.from_dict({"objects": [{"model": "m.pt"}], "lights": [{"direction": [0, 0, 1]}]})
    >>> s.width, s.lights[0].type
    (256, 'directional')
    """

    objects: list[SceneObject]
    lights: list[Light] = field(default_factory=lambda: [Light()])
    camera: Camera = field(default_factory=Camera)
    width: int = 256
    height: int = 256
    background: Vec3 = (0.0, 0.0, 0.0)
    visibility: str = "faces"
    footprint_quantile: float = 0.0

    def validate(self) -> Scene:
        if not isinstance(self.objects, list) or not self.objects:
            raise SceneError("scene.objects: at least one object is required")
        if not isinstance(self.lights, list) or not self.lights:
            raise SceneError("scene.lights: at least one light is required")
        for i, o in enumerate(self.objects):
            if not isinstance(o, SceneObject):
                raise SceneError(f"scene.objects[{i}]: expected a SceneObject, got {type(o).__name__}")
            o.validate(f"scene.objects[{i}]")
        for i, light in enumerate(self.lights):
            if not isinstance(light, Light):
                raise SceneError(f"scene.lights[{i}]: expected a Light, got {type(light).__name__}")
            light.validate(f"scene.lights[{i}]")
        if not isinstance(self.camera, Camera):
            raise SceneError(f"scene.camera: expected a Camera, got {type(self.camera).__name__}")
        self.camera.validate("scene.camera")
        self.width = _positive(self.width, "scene.width", int)
        self.height = _positive(self.height, "scene.height", int)
        self.background = _vec3(self.background, "scene.background")
        if self.visibility not in ("faces", "pixels"):
            raise SceneError(f"scene.visibility: expected 'faces' or 'pixels', got {self.visibility!r}")
        q = self.footprint_quantile
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not 0 <= q < 1:
            raise SceneError(f"scene.footprint_quantile: expected a number in [0, 1), got {q!r}")
        return self

    @classmethod
    def from_dict(cls, data: dict, base_dir: str | os.PathLike | None = None) -> Scene:
        """Build and validate a scene from plain data (as read from a scene file)."""
        if not isinstance(data, dict):
            raise SceneError(f"scene: expected a mapping at the top level, got {type(data).__name__}")
        base = Path(base_dir) if base_dir is not None else None
        kw = _pick(data, cls, "scene", skip=("objects", "lights", "camera"))
        objects = []
        raw_objects = data.get("objects")
        if not isinstance(raw_objects, list):
            raise SceneError(f"scene.objects: expected a list, got {type(raw_objects).__name__}")
        for i, od in enumerate(raw_objects):
            where = f"scene.objects[{i}]"
            if not isinstance(od, dict):
                raise SceneError(f"{where}: expected a mapping, got {type(od).__name__}")
            okw = _pick(od, SceneObject, where)
            if "model" not in okw:
                raise SceneError(f"{where}.model: missing (a model file is required)")
            for key in ("model", "mesh"):
                val = okw.get(key)
                if isinstance(val, str) and base is not None and not (key == "mesh" and val == "grid"):
                    okw[key] = str(base / val) if not os.path.isabs(val) else val
            objects.append(SceneObject(**okw))
        raw_lights = data.get("lights", [{}])
        if not isinstance(raw_lights, list):
            raise SceneError(f"scene.lights: expected a list, got {type(raw_lights).__name__}")
        lights = []
        for i, ld in enumerate(raw_lights):
            if not isinstance(ld, dict):
                raise SceneError(f"scene.lights[{i}]: expected a mapping, got {type(ld).__name__}")
            lkw = _pick(ld, Light, f"scene.lights[{i}]")
            if lkw.get("type") == "point" and "direction" not in lkw:
                lkw["direction"] = None
            lights.append(Light(**lkw))
        cam_raw = data.get("camera", {})
        if not isinstance(cam_raw, dict):
            raise SceneError(f"scene.camera: expected a mapping, got {type(cam_raw).__name__}")
        camera = Camera(**_pick(cam_raw, Camera, "scene.camera"))
        return cls(objects=objects, lights=lights, camera=camera, **kw).validate()

    def to_dict(self) -> dict:
        """Plain data (model objects are written by their ``repr``; paths as strings)."""
        out = asdict(self)
        for o, od in zip(self.objects, out["objects"]):
            od["model"] = str(o.model) if isinstance(o.model, (str, os.PathLike)) else repr(o.model)
        return out


def save_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Write a scene file (``.json``; ``.yaml``/``.yml`` with PyYAML) atomically.

    Model objects cannot be written: every ``SceneObject.model`` must be a path.

    Examples
    --------
    >>> save_scene(Scene(objects=[SceneObject(model="m.pt")]), "scene.json")  # doctest: +SKIP
    """
    path = Path(path)
    scene.validate()
    for i, o in enumerate(scene.objects):
        if not isinstance(o.model, (str, os.PathLike)):
            raise SceneError(f"scene.objects[{i}].model: only model file paths can be saved in a scene file")
    data = scene.to_dict()
    ext = path.suffix.lower()
    if ext == ".json":
        text = json.dumps(data, indent=1)
    elif ext in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise SceneError(
                f"{path}: YAML scene files need PyYAML (pip install pyyaml); or use JSON"
            ) from None
        text = yaml.safe_dump(data, sort_keys=False)
    else:
        raise SceneError(f"{path}: unknown scene file type {ext!r}; use .json, .yaml or .yml")
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return path


def _pick(data: dict, cls: type, where: str, skip: Sequence[str] = ()) -> dict:
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names - set(skip))
    if unknown:
        raise SceneError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(names)}")
    return {k: v for k, v in data.items() if k in names and k not in skip}


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file: ``.json``, or ``.yaml``/``.yml`` (needs PyYAML).

    Raises
    ------
    SceneError
        For a missing or unparsable file and for invalid content (naming the field).

    Examples
    --------
    >>> scene = load_scene("scene.json")  # doctest: +SKIP
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"scene file not found: {path}")
    text = path.read_text()
    ext = path.suffix.lower()
    if ext == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SceneError(
                f"{path}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
            ) from None
    elif ext in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise SceneError(
                f"{path}: YAML scene files need PyYAML (pip install pyyaml); or use JSON"
            ) from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise SceneError(f"{path}: invalid YAML: {exc}") from None
    else:
        raise SceneError(f"{path}: unknown scene file type {ext!r}; use .json, .yaml or .yml")
    return Scene.from_dict(data, base_dir=path.parent)


def _load_model(path: str | os.PathLike) -> ModelLike:
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"model file not found: {path}")
    try:
        from torchbtf import BTFSAR
    except ImportError as exc:  # pragma: no cover - until btfsar lands
        raise SceneError(f"cannot load {path}: torchbtf.BTFSAR is not available ({exc})") from None
    return BTFSAR.load(path)


# --------------------------------------------------------------------------------------------
# logs and results


@dataclass
class FrameLog:
    """What one frame computed. Cluster entries are dicts ``{"object", "cluster", "size",
    "skip_levels"}``; ``clusters_skipped`` maps object name → clusters never needed this frame."""

    index: int
    clusters_computed: list[dict] = field(default_factory=list)
    clusters_reused: list[dict] = field(default_factory=list)
    clusters_skipped: dict[str, list[int]] = field(default_factory=dict)
    skip_levels: dict[str, int] = field(default_factory=dict)
    texels_per_pixel: dict[str, float] = field(default_factory=dict)
    visible_faces: dict[str, int] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)


@dataclass
class RenderLog:
    """The log of a render session: one :class:`FrameLog` per frame, plus the files written."""

    backend: str
    frames: list[FrameLog] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)

    @property
    def n_computed(self) -> int:
        return sum(len(f.clusters_computed) for f in self.frames)

    @property
    def n_reused(self) -> int:
        return sum(len(f.clusters_reused) for f in self.frames)

    @property
    def n_skipped(self) -> int:
        return sum(sum(len(v) for v in f.clusters_skipped.values()) for f in self.frames)

    def total_time(self, key: str = "total") -> float:
        return float(sum(f.times.get(key, 0.0) for f in self.frames))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["totals"] = {
            "frames": len(self.frames),
            "clusters_computed": self.n_computed,
            "clusters_reused": self.n_reused,
            "clusters_skipped": self.n_skipped,
            **{f"{k}_s": self.total_time(k) for k in ("plan", "synthesize", "render", "total")},
        }
        return d

    def summary(self) -> str:
        """One human-readable paragraph (what the CLI prints)."""
        t = self.to_dict()["totals"]
        head = (
            f"{t['frames']} frame(s) on {self.backend}: {t['clusters_computed']} cluster texture(s) "
            f"computed, {t['clusters_reused']} reused from cache, {t['clusters_skipped']} skipped "
            f"(not seen); plan {t['plan_s']:.3f} s, synthesis {t['synthesize_s']:.3f} s, "
            f"render {t['render_s']:.3f} s, total {t['total_s']:.3f} s"
        )
        lines = [head]
        if self.frames:
            f0 = self.frames[0]
            for name in f0.skip_levels:
                lines.append(
                    f"  {name}: skip_levels {f0.skip_levels[name]}, visible faces "
                    f"{f0.visible_faces.get(name, 0)}, texels/pixel {f0.texels_per_pixel.get(name, 0):.2f}"
                )
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def write_json(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps(self.to_dict(), indent=1, default=_json_default))
        return path


def _json_default(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return str(x)


@dataclass
class RenderResult:
    """One rendered frame.

    Shape:
        color ``(3, H, W)`` float32 linear RGB; depth ``(H, W)`` float32 eye-space distance
        along the view axis (0 = background); mask ``(H, W)`` bool (a surface was hit).
    """

    color: Tensor
    depth: Tensor
    log: FrameLog

    @property
    def mask(self) -> Tensor:
        return self.depth > 0

    def srgb(self) -> Tensor:
        """sRGB-encoded colour in [0, 1] (what a PNG stores)."""
        return linear_to_srgb(self.color)

    def save(self, path: str | os.PathLike, depth_path: str | os.PathLike | None = None) -> list[str]:
        """Write colour (PNG/EXR; an EXR also gets the ``Z`` channel) and optionally depth."""
        out = [str(write_image(path, self.color, self.depth))]
        if depth_path is not None:
            out.append(str(write_depth(depth_path, self.depth)))
        return out


# --------------------------------------------------------------------------------------------
# the renderer


@dataclass
class _Prepared:
    name: str
    model: ModelLike
    obj: SceneObject
    geom: ObjectGeometry
    max_skip: int
    model_key: int


class SceneRenderer:
    """Render a scene frame by frame, synthesizing only the cluster textures each frame needs.

    Parameters
    ----------
    scene : Scene
    backend : {"osmesa", "egl"} or None
        GL backend (see :func:`torchbtf.render.gl.choose_backend`).
    cache : TextureCache or None
        Shared texture cache (a new 1 GiB one by default).
    model_loader : callable or None
        ``path -> model`` for objects whose ``model`` is a path (default ``BTFSAR.load``).

    Examples
    --------
    >>> with SceneRenderer(scene) as r:  # doctest: +SKIP
    ...     result = r.render()
    ...     result.save("out.png")
    """

    def __init__(
        self,
        scene: Scene,
        backend: str | None = None,
        cache: TextureCache | None = None,
        model_loader: Callable[[str | os.PathLike], ModelLike] | None = None,
    ) -> None:
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
        self.scene = copy.copy(scene.validate())
        self.backend = choose_backend(backend)
        self.cache = cache if cache is not None else TextureCache()
        loader = model_loader or _load_model
        models: dict[str, ModelLike] = {}
        self._objects: list[_Prepared] = []
        for i, obj in enumerate(self.scene.objects):
            if isinstance(obj.model, (str, os.PathLike)):
                key = str(obj.model)
                if key not in models:
                    models[key] = loader(obj.model)
                model = models[key]
            else:
                model = obj.model
            if not isinstance(model, ModelLike):
                raise SceneError(f"scene.objects[{i}].model: loaded object lacks the model interface")
            if int(model.channels) not in (1, 3):
                raise SceneError(
                    f"scene.objects[{i}]: rendering needs a model with 1 or 3 channels, got {model.channels}"
                )
            name = obj.name or f"object{i}"
            self._objects.append(self._prepare(name, model, obj, i))
        self._renderer = None
        self._gl_textures: dict[tuple, Any] = {}
        self._frame = 0

    # -- geometry --------------------------------------------------------------------------------
    @staticmethod
    def _prepare(name: str, model: ModelLike, obj: SceneObject, i: int) -> _Prepared:
        height = model.height_map(obj.size)
        if not isinstance(height, Tensor) or height.dim() != 2:
            raise SceneError(
                f"scene.objects[{i}]: model.height_map returned {getattr(height, 'shape', height)!r}"
            )
        tex_hw = tuple(int(s) for s in height.shape)
        if str(obj.mesh) == "grid":
            grid = obj.grid if obj.grid is not None else min(max(tex_hw), 256)
            mesh = grid_mesh(height, grid=grid, extent=obj.extent, height_scale=obj.height_scale)
        else:
            import trimesh

            path = Path(obj.mesh)
            if not path.is_file():
                raise SceneError(f"scene.objects[{i}].mesh: file not found: {path}")
            try:
                loaded = trimesh.load(path, force="mesh", process=False)
            except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
                raise SceneError(f"scene.objects[{i}].mesh: cannot read {path}: {exc}") from None
            try:
                mesh_uv(loaded)
            except ValueError as exc:
                raise SceneError(f"scene.objects[{i}].mesh: {exc}") from None
            mesh = displace_mesh(loaded, height, height_scale=obj.height_scale)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        if obj.pose is not None:
            pose = np.asarray(obj.pose, dtype=np.float64)
            vertices = vertices @ pose[:3, :3].T + pose[:3, 3]
        geom = ObjectGeometry(
            vertices=vertices,
            faces=np.asarray(mesh.faces, dtype=np.int64),
            uv=np.asarray(mesh.visual.uv, dtype=np.float64),
            tex_size=tex_hw,
        )
        levels = getattr(model, "levels", 1)
        max_skip = obj.max_skip_levels if obj.max_skip_levels is not None else max(int(levels) - 1, 0)
        return _Prepared(name=name, model=model, obj=obj, geom=geom, max_skip=max_skip, model_key=id(model))

    # -- GL ---------------------------------------------------------------------------------------
    def _gl(self):
        if self._renderer is None:
            pr = import_pyrender(self.backend)
            self._pr = pr
            self._renderer = pr.OffscreenRenderer(self.scene.width, self.scene.height)
        return self._pr, self._renderer

    def close(self) -> None:
        """Release the GL context (the texture cache is kept)."""
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None
        self._gl_textures.clear()

    def __enter__(self) -> SceneRenderer:  # noqa: PYI034 - Self needs Python 3.11
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _camera_node(self, pr, camera: Camera):
        cam = pr.PerspectiveCamera(
            yfov=math.radians(camera.yfov),
            znear=camera.znear,
            zfar=camera.zfar,
            aspectRatio=self.scene.width / self.scene.height,
        )
        return cam, camera.pose()

    def _visible_by_pixels(self, camera: Camera) -> list[np.ndarray]:
        """Face-id pass: each face gets a unique flat colour; the faces that cover a pixel."""
        pr, renderer = self._gl()
        scene = pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0, 0, 0])
        offsets, total = [], 0
        for p in self._objects:
            g = p.geom
            ids = np.arange(g.n_faces, dtype=np.int64) + total + 1
            total += g.n_faces
            offsets.append(total - g.n_faces)
            rgb = np.stack(((ids >> 16) & 255, (ids >> 8) & 255, ids & 255), 1).astype(np.uint8)
            colors = np.repeat(rgb, 3, axis=0)
            colors = np.concatenate((colors, np.full((len(colors), 1), 255, np.uint8)), 1)
            prim = pr.Primitive(
                positions=g.vertices[g.faces].reshape(-1, 3).astype(np.float32),
                color_0=colors,
                material=pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0]),
                mode=pr.constants.GLTF.TRIANGLES,
            )
            scene.add(pr.Mesh(primitives=[prim]))
        if total >= (1 << 24) - 1:
            raise ValueError(f"visibility='pixels' supports fewer than 2**24 faces, scene has {total}")
        cam, pose = self._camera_node(pr, camera)
        scene.add(cam, pose=pose)
        color, _ = renderer.render(scene, flags=pr.RenderFlags.FLAT)
        c = color.astype(np.int64)
        seen = np.unique((c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2])
        seen = seen[seen > 0] - 1
        out = []
        for p, off in zip(self._objects, offsets):
            vis = np.zeros(p.geom.n_faces, dtype=bool)
            local = seen[(seen >= off) & (seen < off + p.geom.n_faces)] - off
            vis[local] = True
            out.append(vis)
        return out

    # -- planning and synthesis ------------------------------------------------------------------
    def plan(self, lights: list[Light] | None = None, camera: Camera | None = None) -> list[ObjectPlan]:
        """Plans of all objects for the given (or the scene's) lights and camera."""
        lights = self.scene.lights if lights is None else lights
        camera = self.scene.camera if camera is None else camera
        pose = camera.pose()
        proj = camera.projection(self.scene.width, self.scene.height)
        vis = (
            self._visible_by_pixels(camera)
            if self.scene.visibility == "pixels"
            else [None] * len(self._objects)
        )
        return [
            plan_object(
                p.model,
                p.geom,
                pose,
                proj,
                (self.scene.height, self.scene.width),
                [light.as_planner() for light in lights],
                max_skip_levels=p.max_skip,
                visible=v,
                footprint_quantile=self.scene.footprint_quantile,
            )
            for p, v in zip(self._objects, vis)
        ]

    def _texture(self, p: _Prepared, k: int, skip: int, log: FrameLog):
        """The cluster texture (tensor, pyrender Texture), from the cache or synthesized.

        The shared cache holds tensors (it may serve several renderers); the GL textures live
        in this renderer's GL context, so they are kept here, per renderer.
        """
        pr, _ = self._gl()
        size = p.geom.tex_size
        key = (p.model_key, int(k), size, int(skip), int(p.obj.seed))
        entry = {"object": p.name, "cluster": int(k), "size": list(size), "skip_levels": int(skip)}
        tex = self.cache.get(key)
        owner = self.cache.payload(key) if tex is not None else None
        if tex is not None and owner is not None and owner() is not p.model:
            tex = None  # a dead model's id was reused: stale entry
        if tex is not None:
            log.clusters_reused.append(entry)
        else:
            device = getattr(p.model, "device", "cpu")
            gen = cluster_generator(p.obj.seed, k, device)
            tex = p.model.synthesize_cluster(int(k), size=size, generator=gen, skip_levels=int(skip))
            if not isinstance(tex, Tensor) or tex.dim() != 3 or tex.shape[0] != p.model.channels:
                raise ValueError(f"model.synthesize_cluster({k}) returned {getattr(tex, 'shape', tex)!r}")
            try:
                owner = weakref.ref(p.model)
            except TypeError:  # not weak-referenceable: no staleness check needed, it stays alive
                owner = None
            self.cache.put(key, tex, owner)
            self._gl_textures.pop(key, None)
            entry["shape"] = list(tex.shape[-2:])
            log.clusters_computed.append(entry)
        gl_tex = self._gl_textures.get(key)
        if gl_tex is None:
            img = tex.detach().to("cpu", torch.float32).clamp(0, 1)
            if img.shape[0] == 1:
                img = img.expand(3, -1, -1)
            u8 = np.ascontiguousarray((img * 255.0).round().to(torch.uint8).permute(1, 2, 0).numpy())
            sampler = pr.Sampler(wrapS=pr.constants.GLTF.REPEAT, wrapT=pr.constants.GLTF.REPEAT)
            gl_tex = pr.Texture(source=u8, source_channels="RGB", sampler=sampler)
            self._gl_textures[key] = gl_tex
            # keep GL textures only for what the cache still holds (bounded memory)
            for old in [kk for kk in self._gl_textures if kk not in self.cache]:
                del self._gl_textures[old]
        return tex, gl_tex

    # -- rendering --------------------------------------------------------------------------------
    def render(self, lights: list[Light] | None = None, camera: Camera | None = None) -> RenderResult:
        """Render one frame (the scene's lights/camera unless overridden).

        Returns
        -------
        RenderResult
            Linear colour, depth and the frame's log.
        """
        pr, renderer = self._gl()  # GL start-up (first frame only) is not part of the timings
        t0 = time.perf_counter()
        lights = self.scene.lights if lights is None else lights
        camera = self.scene.camera if camera is None else camera
        if not lights:
            raise ValueError("render needs at least one light")
        for i, light in enumerate(lights):
            light.validate(f"lights[{i}]")
        camera.validate("camera")
        log = FrameLog(index=self._frame)
        self._frame += 1
        plans = self.plan(lights, camera)
        t1 = time.perf_counter()
        textures: list[dict[int, Any]] = []
        for p, plan in zip(self._objects, plans):
            textures.append({k: self._texture(p, k, plan.skip_levels, log)[1] for k in plan.needed})
            log.clusters_skipped[p.name] = sorted(set(range(int(p.model.n_clusters))) - set(plan.needed))
            log.skip_levels[p.name] = plan.skip_levels
            log.texels_per_pixel[p.name] = plan.texels_per_pixel
            log.visible_faces[p.name] = int(plan.visible.sum())
        t2 = time.perf_counter()

        cam, cam_pose = self._camera_node(pr, camera)
        black = pr.MetallicRoughnessMaterial(baseColorFactor=[0.0, 0.0, 0.0, 1.0])
        h, w = self.scene.height, self.scene.width
        color = torch.zeros(3, h, w, dtype=torch.float32)
        depth = torch.zeros(h, w, dtype=torch.float32)
        for li, light in enumerate(lights):
            scene = pr.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0, 0, 0])
            for p, plan, texs in zip(self._objects, plans, textures):
                scene.add(pr.Mesh(primitives=self._primitives(pr, p.geom, plan.clusters[li], texs, black)))
            scene.add(cam, pose=cam_pose)
            rgb, d = renderer.render(scene, flags=pr.RenderFlags.FLAT)
            if li == 0:  # the geometry, hence the depth, is the same in every pass
                depth = torch.from_numpy(np.ascontiguousarray(d, dtype=np.float32))
            weight = torch.tensor(light.color, dtype=torch.float32).view(3, 1, 1) * float(light.intensity)
            lin = srgb_to_linear(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0)
            color += lin * weight
        bg = srgb_to_linear(torch.tensor(self.scene.background, dtype=torch.float32)).view(3, 1, 1)
        color = torch.where(depth > 0, color, bg.expand(3, h, w))
        t3 = time.perf_counter()
        log.times = {"plan": t1 - t0, "synthesize": t2 - t1, "render": t3 - t2, "total": t3 - t0}
        return RenderResult(color=color, depth=depth, log=log)

    @staticmethod
    def _primitives(pr, geom: ObjectGeometry, clusters: np.ndarray, textures: dict, black) -> list:
        """One primitive per cluster (its faces, compacted vertices, the cluster's texture) plus a
        black one for the faces that need no texture (hidden or unlit): they still occlude."""
        prims = []
        order = np.argsort(clusters, kind="stable")
        sorted_k = clusters[order]
        bounds = np.flatnonzero(np.diff(sorted_k)) + 1
        for group in np.split(order, bounds):
            if group.size == 0:
                continue
            k = int(clusters[group[0]])
            faces = geom.faces[group]
            used, inverse = np.unique(faces, return_inverse=True)
            kwargs: dict[str, Any] = {
                "positions": geom.vertices[used].astype(np.float32),
                "indices": inverse.reshape(-1, 3).astype(np.uint32),
                "mode": pr.constants.GLTF.TRIANGLES,
            }
            if k >= 0:
                kwargs["texcoord_0"] = geom.uv[used].astype(np.float32)
                kwargs["material"] = pr.MetallicRoughnessMaterial(baseColorTexture=textures[k])
            else:
                kwargs["material"] = black
            prims.append(pr.Primitive(**kwargs))
        return prims


def orbit_lights(
    lights: Sequence[Light], angle_deg: float, center: Vec3 = (0.0, 0.0, 0.0), axis: Vec3 = (0.0, 0.0, 1.0)
) -> list[Light]:
    """The lights rotated by ``angle_deg`` about ``axis`` through ``center`` (a light circling
    the object keeps its elevation).

    Examples
    --------
    >>> orbit_lights([Light(direction=(1, 0, 1))], 90)[0].direction
    (0.0, 1.0, 1.0)
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    t = math.radians(angle_deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    rot = np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * (k @ k)
    c = np.asarray(center, dtype=np.float64)
    out = []
    for light in lights:
        new = copy.copy(light)
        if light.type == "directional":
            new.direction = tuple(
                float(round(x, 12)) for x in rot @ np.asarray(light.direction, dtype=np.float64)
            )
        else:
            new.position = tuple(
                float(round(x, 12)) for x in rot @ (np.asarray(light.position, dtype=np.float64) - c) + c
            )
        out.append(new)
    return out


def render_scene(scene: Scene, backend: str | None = None, **kwargs) -> RenderResult:
    """Render one frame of ``scene`` (convenience wrapper of :class:`SceneRenderer`).

    Examples
    --------
    >>> result = render_scene(scene)  # doctest: +SKIP
    """
    with SceneRenderer(scene, backend=backend, **kwargs) as r:
        return r.render()


def render_frames(
    scene: Scene,
    frames: int,
    orbit: str = "light",
    degrees: float = 360.0,
    backend: str | None = None,
    progress: bool = False,
    renderer: SceneRenderer | None = None,
    **kwargs,
) -> Iterator[RenderResult]:
    """Yield ``frames`` renders with the lights (``orbit="light"``) or the camera
    (``orbit="camera"``) circling the camera target about the world z axis over ``degrees``.

    The cluster cache is shared by all frames, so later frames reuse what earlier ones
    synthesized.

    Examples
    --------
    >>> for res in render_frames(scene, 8): res.save(...)  # doctest: +SKIP
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    if orbit not in ("light", "camera"):
        raise ValueError(f"orbit must be 'light' or 'camera', got {orbit!r}")
    own = renderer is None
    r = renderer if renderer is not None else SceneRenderer(scene, backend=backend, **kwargs)
    try:
        steps = range(frames)
        if progress:
            from tqdm.auto import tqdm

            steps = tqdm(steps, desc="render", unit="frame")
        center = r.scene.camera.target
        for f in steps:
            angle = degrees * f / frames
            if orbit == "light":
                yield r.render(lights=orbit_lights(r.scene.lights, angle, center))
            else:
                cam = copy.copy(r.scene.camera)
                pos = orbit_lights(
                    [Light(type="point", direction=None, position=cam.position)], angle, center
                )[0].position
                cam.position = pos
                yield r.render(camera=cam)
    finally:
        if own:
            r.close()


def _frame_path(path: Path, f: int, frames: int) -> Path:
    return path if frames == 1 else path.with_name(f"{path.stem}_{f:04d}{path.suffix}")


def render_scene_file(
    scene_path: str | os.PathLike,
    out_path: str | os.PathLike,
    frames: int | None = None,
    progress: bool = True,
    *,
    orbit_light: bool = True,
    degrees: float = 360.0,
    depth_path: str | os.PathLike | None = None,
    backend: str | None = None,
    log_path: str | os.PathLike | None = None,
    model_loader: Callable[[str | os.PathLike], ModelLike] | None = None,
) -> RenderLog:
    """Render a scene file to an image (what ``torchbtf render SCENE -o OUT`` calls).

    Parameters
    ----------
    scene_path : path
        ``.json`` (or ``.yaml``/``.yml`` with PyYAML) scene file, see :mod:`torchbtf.render.scene`.
    out_path : path
        ``.png`` (sRGB 8-bit) or ``.exr`` (linear float32 RGB + ``Z`` depth). With several
        frames, ``out_0000.png``, ``out_0001.png``, …
    frames : int or None
        None or 1: one frame. N > 1: a batch of N frames, the light circling the object
        (``orbit_light=True``, the CLI's ``--orbit-light``) or the camera circling it
        (``orbit_light=False``), over ``degrees``.
    progress : bool
        A tqdm progress bar over the frames.
    orbit_light : bool
        See ``frames``.
    degrees : float
        Total orbit angle.
    depth_path : path or None
        Also write depth (``.exr``, ``.npy`` or 16-bit ``.png``); numbered like ``out_path``.
    backend : {"osmesa", "egl"} or None
        GL backend; None = automatic (``TORCHBTF_GL`` / ``PYOPENGL_PLATFORM`` override).
    log_path : path or None
        Write the :class:`RenderLog` as JSON there.
    model_loader : callable or None
        ``path -> model`` (default ``torchbtf.BTFSAR.load``).

    Returns
    -------
    RenderLog
        Clusters computed / reused / skipped, skip levels and times per frame; files written.

    Examples
    --------
    >>> log = render_scene_file("scene.json", "out.png", frames=8)  # doctest: +SKIP
    >>> print(log.summary())  # doctest: +SKIP
    """
    scene = load_scene(scene_path)
    out_path = Path(out_path)
    if out_path.suffix.lower() not in (".png", ".exr"):
        raise SceneError(f"output {out_path}: use a .png or .exr file name")
    n = 1 if frames is None else frames
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    renderer = SceneRenderer(scene, backend=backend, model_loader=model_loader)
    log = RenderLog(backend=renderer.backend)
    try:
        results = render_frames(
            scene,
            n,
            orbit="light" if orbit_light else "camera",
            degrees=degrees,
            progress=progress and n > 1,
            renderer=renderer,
        )
        for f, res in enumerate(results):
            dpath = _frame_path(Path(depth_path), f, n) if depth_path is not None else None
            log.outputs.extend(res.save(_frame_path(out_path, f, n), dpath))
            log.frames.append(res.log)
    finally:
        renderer.close()
    if log_path is not None:
        log.outputs.append(str(log.write_json(log_path)))
    return log
