"""Rendering BTF-SAR models: bump mapping (torch), displacement mapping (pyrender offscreen,
OSMesa or EGL) and scenes that synthesize only the direction clusters and resolutions they see.

pyrender/OpenGL are imported lazily (after :func:`choose_backend` has set the platform), so
importing this package needs neither.

Examples
--------
>>> from torchbtf.render import bump_shade, Scene, SceneObject, Light, Camera  # doctest: +SKIP
>>> log = render_scene_file("scene.json", "out.png")  # doctest: +SKIP
"""
from .bump import (
    BumpShader,
    angles_to_vectors,
    bump_map,
    bump_shade,
    height_to_normals,
    linear_to_srgb,
    srgb_to_linear,
)
from .displacement import (
    displace_mesh,
    face_frames,
    grid_mesh,
    sample_periodic,
    texel_size,
)
from .gl import (
    BACKENDS,
    GLBackendError,
    backend_available,
    choose_backend,
    import_pyrender,
)
from .io import write_depth, write_image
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
from .scene import (
    Camera,
    FrameLog,
    Light,
    RenderLog,
    RenderResult,
    Scene,
    SceneError,
    SceneObject,
    SceneRenderer,
    load_scene,
    orbit_lights,
    render_frames,
    render_scene,
    render_scene_file,
    save_scene,
)

__all__ = [
    "BACKENDS",
    "BumpShader",
    "Camera",
    "FrameLog",
    "GLBackendError",
    "Light",
    "ModelLike",
    "ObjectGeometry",
    "ObjectPlan",
    "RenderLog",
    "RenderResult",
    "Scene",
    "SceneError",
    "SceneObject",
    "SceneRenderer",
    "TextureCache",
    "angles_to_vectors",
    "backend_available",
    "bump_map",
    "bump_shade",
    "choose_backend",
    "cluster_generator",
    "displace_mesh",
    "face_frames",
    "grid_mesh",
    "height_to_normals",
    "import_pyrender",
    "linear_to_srgb",
    "load_scene",
    "look_at",
    "orbit_lights",
    "perspective",
    "plan_object",
    "render_frames",
    "render_scene",
    "render_scene_file",
    "sample_periodic",
    "save_scene",
    "srgb_to_linear",
    "texel_size",
    "write_depth",
    "write_image",
]
