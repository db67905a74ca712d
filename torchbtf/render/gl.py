"""OpenGL offscreen backend selection for pyrender (OSMesa first, EGL as the fallback).

PyOpenGL fixes its platform the first time anything imports ``OpenGL``, from the environment
variable ``PYOPENGL_PLATFORM``. This module therefore chooses the platform *before* pyrender is
imported, and pyrender is only ever imported through :func:`import_pyrender`.

Choice, first match wins:

1. the ``backend`` argument (``"osmesa"`` or ``"egl"``),
2. the environment variable ``TORCHBTF_GL``,
3. a pre-set ``PYOPENGL_PLATFORM``,
4. automatic: ``"osmesa"`` if ``libOSMesa`` loads, else ``"egl"`` if ``libEGL`` loads.

A backend whose library does not load raises :class:`GLBackendError` naming every library
that was tried.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from types import ModuleType

__all__ = ["BACKENDS", "GLBackendError", "backend_available", "choose_backend", "import_pyrender"]

#: Known backends and the shared libraries that provide them (tried in order).
BACKENDS: dict[str, tuple[str, ...]] = {
    "osmesa": ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so", "OSMesa"),
    "egl": ("libEGL.so.1", "libEGL.so", "EGL"),
}
_AUTO_ORDER = ("osmesa", "egl")


class GLBackendError(RuntimeError):
    """No usable OpenGL offscreen backend (or a conflicting one is already loaded)."""


def _library_loads(names: tuple[str, ...]) -> str | None:
    """Return the first of ``names`` that ``ctypes`` can load, or None."""
    for name in names:
        candidates = [name]
        if not name.startswith("lib"):  # a bare name: ask the linker cache for the file
            found = ctypes.util.find_library(name)
            candidates = [found] if found else []
        for cand in candidates:
            try:
                ctypes.CDLL(cand)
            except OSError:
                continue
            return cand
    return None


def backend_available(backend: str) -> bool:
    """True if the shared library behind ``backend`` ("osmesa" or "egl") loads.

    Examples
    --------
    >>> isinstance(backend_available("egl"), bool)
    True
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown GL backend {backend!r}; expected one of {sorted(BACKENDS)}")
    return _library_loads(BACKENDS[backend]) is not None


def _loaded_platform() -> str | None:
    """The platform PyOpenGL already committed to, if ``OpenGL`` has been imported."""
    if "OpenGL" not in sys.modules:
        return None
    return os.environ.get("PYOPENGL_PLATFORM", "").lower() or "default"


def choose_backend(backend: str | None = None) -> str:
    """Choose the offscreen OpenGL backend and set ``PYOPENGL_PLATFORM`` accordingly.

    Parameters
    ----------
    backend : {"osmesa", "egl"} or None
        Forced choice. None: ``TORCHBTF_GL``, then ``PYOPENGL_PLATFORM``, then automatic
        (OSMesa if its library loads, else EGL).

    Returns
    -------
    str
        The chosen backend name, also written to ``os.environ["PYOPENGL_PLATFORM"]``.

    Raises
    ------
    ValueError
        For an unknown backend name.
    GLBackendError
        If the requested (or every automatic) backend's library does not load, naming the
        libraries tried; or if ``OpenGL`` was already imported with another platform.

    Examples
    --------
    >>> choose_backend() in ("osmesa", "egl")  # doctest: +SKIP
    True
    """
    source = "argument"
    if backend is None and os.environ.get("TORCHBTF_GL"):
        backend, source = os.environ["TORCHBTF_GL"], "TORCHBTF_GL"
    if backend is None and os.environ.get("PYOPENGL_PLATFORM"):
        backend, source = os.environ["PYOPENGL_PLATFORM"], "PYOPENGL_PLATFORM"
    loaded = _loaded_platform()
    if backend is not None:
        backend = backend.strip().lower()
        if backend not in BACKENDS:
            raise ValueError(
                f"unknown GL backend {backend!r} (from {source}); expected one of {sorted(BACKENDS)}"
            )
        if loaded is not None and loaded != backend:
            raise GLBackendError(
                f"PyOpenGL was already imported with platform {loaded!r}; cannot switch to "
                f"{backend!r} in this process (choose the backend before importing OpenGL)"
            )
        if _library_loads(BACKENDS[backend]) is None:
            raise GLBackendError(
                f"GL backend {backend!r} (from {source}) is not available: none of the "
                f"libraries {list(BACKENDS[backend])} could be loaded. Install it "
                "(apt-get install libosmesa6 for OSMesa; Mesa's libegl1 for EGL) or choose "
                "another backend with TORCHBTF_GL=osmesa|egl."
            )
        os.environ["PYOPENGL_PLATFORM"] = backend
        return backend
    if loaded is not None and loaded in BACKENDS:
        return loaded
    tried = []
    for name in _AUTO_ORDER:
        tried.extend(BACKENDS[name])
        if _library_loads(BACKENDS[name]) is not None:
            os.environ["PYOPENGL_PLATFORM"] = name
            return name
    raise GLBackendError(
        "no OpenGL offscreen backend available: tried OSMesa and EGL, none of the libraries "
        f"{tried} could be loaded. Install OSMesa (apt-get install libosmesa6) or Mesa EGL."
    )


def import_pyrender(backend: str | None = None) -> ModuleType:
    """Choose the GL backend, then import and return :mod:`pyrender`.

    Also restores ``numpy.infty`` (removed in NumPy 2, still used by pyrender 0.1.45).

    Examples
    --------
    >>> pyrender = import_pyrender()  # doctest: +SKIP
    """
    choose_backend(backend)
    import numpy as np

    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender's Mesh.bounds still spells it this way
    try:
        import pyrender
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise GLBackendError(
            "pyrender is not installed; install the render extra: pip install 'torchbtf[render]'"
        ) from exc
    return pyrender
