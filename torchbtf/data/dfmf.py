"""Bonn's DFMF ``.btf`` files (UBO2014): a lazy, memory-mapped reader and a writer.

A DFMF ("decorrelated full matrix factorization") file stores a BTF as, per decorrelated
colour channel ``c``, the factors of the ``(V*L) x (H*W)`` matrix of its values:
``X_c = U_c @ SxV_c.T`` with ``SxV_c = V_c * S_c`` (right singular vectors scaled by the
singular values). An image is one row of ``X_c`` per channel followed by the inverse colour
transform. :func:`load_dfmf` memory-maps the file and decodes images on demand, in batches, as
one matrix product per channel on the BTF's device (torch on a GPU; on the CPU numpy's
OpenBLAS, which ran these products 1.7 times as fast as torch's MKL on the AMD EPYC measured),
then the inverse colour transform: the BTF is never materialised.

File layout (little-endian; learned from the public descriptions of Bonn's btflib and of
pysmtb's reader)::

    signature        10 bytes   b"!DFMF08FCR"
    meta block       u32 size (bytes of the block, these 4 included), u32 version (1..4),
                     3 x 80 bytes (measurement setup, image sensor, light source),
                     f32 pixels per mm, 3 x f32 RGB scale factor,
                     version >= 2: u32 cosine flag (cos(theta_light) multiplied into the data),
                     version >= 3: u32 n + n bytes of XML,
                     version >= 4: u32 channels, per channel u32 n + n bytes of its name
    sampling         u32 views; per view: 2 x f32 (theta, phi) radians, u32 lights,
                     lights x 2 x f32 (theta, phi) radians
    size             u32 width, u32 height
    rotations        u32 n, n x 9 x f32 (3x3 row-major; read and kept in ``meta``, not applied)
    colour           u32 max components, i32 colour model, 3 x f32 mean, 9 x f32 matrix
    per channel      u8 scalar size (2 = float16, 4 = float32, 8 = float64), u32 components K,
                     u32 rows, u32 cols, K scalars S, rows x K U, cols x K SxV (row-major)

``U`` holds the directions (rows = V*L, view-major: row ``v * L + l``) and ``SxV`` the pixels
(rows = H*W, row-major pixels), as in UBO2014; the transposed arrangement is read too.

Conventions (docs/CONVENTIONS.md): angles become degrees, theta from the normal and phi
wrapped to ``[0, 360)``, taken in the frame of the stored image (phi = 0 along +x, the image
column direction), as the UBO2003 names are read. Decoded values are linear float32
(``encoding="linear"``); a set cosine flag is divided out.

Colour models (``color_model``): 0 RGB, 1 YUV, 3 PCA (matrix + mean from the file),
4 YCoCg, 9 log(Y) U V, 10 log(Y) and signed log(U), log(V), 11 log(Y) U/Y V/Y,
12 log(RGB); the log models use ``DRR_EPS``. 2 (Lab) and 5/6 (spectral) are refused.

Example
-------
>>> import os, tempfile
>>> from torchbtf.data import synthetic_btf, sampling
>>> btf, _ = synthetic_btf(sampling.ubo81()[:3], size=8, encoding="linear")
>>> path = os.path.join(tempfile.mkdtemp(), "m.btf")
>>> save_dfmf(btf, path, components=9, dtype=torch.float32)
>>> lazy = load_dfmf(path)
>>> lazy.is_lazy, lazy.shape, lazy.encoding
(True, (3, 3, 3, 8, 8), 'linear')
>>> bool((lazy.get(1, 2) - btf.get(1, 2)).abs().max() < 1e-4)
True
"""

from __future__ import annotations

import math
import os
import struct
import sys
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from .. import io as tio
from . import sampling as _sampling
from .btf import BTF, ImageSource

__all__ = [
    "COLOR_MODELS",
    "DRR_EPS",
    "HEADER_VERSIONS",
    "SIGNATURE",
    "DFMFError",
    "DFMFHeader",
    "DFMFSource",
    "load_dfmf",
    "read_dfmf_header",
    "save_dfmf",
    "write_dfmf",
]

SIGNATURE = b"!DFMF08FCR"
HEADER_VERSIONS = (1, 2, 3, 4)
# Bonn's other binary formats, named in the error when one is given to this reader.
_OTHER_BONN = {b"!FMF12FCER": "FMF", b"!FMF06FCR": "FMF", b"!FMF06FC": "FMF",
               b"!PVF06FCR": "PVF", b"!PVF06FC": "PVF"}
COLOR_MODELS = {0: "rgb", 1: "yuv", 3: "pca", 4: "ycocg", 9: "ylog_uv", 10: "ylog_ulog_vlog",
                11: "ylog_udivy_vdivy", 12: "log_rgb"}
_REFUSED_MODELS = {2: "Lab", 5: "spectral", 6: "spectral linear"}
_MODEL_CODES = {name: code for code, name in COLOR_MODELS.items()}
# The offset of Bonn's log colour models (not stored in the file; btflib's default).
DRR_EPS = 1e-5
_SCALARS = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
_TORCH_SCALARS = {torch.float16: 2, torch.float32: 4, torch.float64: 8}
# Inverse colour transforms: rgb = M @ decorrelated (btflib's constants; YUV is BT.601's).
_YUV2RGB = ((1.0, 0.0, 1.13983), (1.0, -0.39465, -0.5806), (1.0, 2.03211, 0.0))
_YCOCG2RGB = ((1.0, 1.0, -1.0), (1.0, 0.0, 1.0), (1.0, -1.0, -1.0))


class DFMFError(ValueError):
    """A ``.btf`` file that is not a readable DFMF file (truncated, corrupt, unsupported)."""

    def __init__(self, path: str, problem: str) -> None:
        self.path = path
        self.problem = problem
        super().__init__(f"{path}: {problem}")


# --------------------------------------------------------------------------- header
class DFMFHeader:
    """Everything in a DFMF file but the factors (which stay on disk, memory-mapped).

    Attributes
    ----------
    version : int
        Meta-block version (1..4).
    view_angles, light_angles : torch.Tensor
        ``(V, 2)`` / ``(L, 2)`` float64 (theta, phi) degrees in torchbtf's convention.
    width, height, num_channels : int
        Image size and decorrelated channels stored.
    color_model : int
        One of :data:`COLOR_MODELS`.
    color_mean, color_matrix : torch.Tensor
        ``(3,)`` and ``(3, 3)`` float64 (used by the PCA model).
    cosine : bool
        cos(theta_light) is multiplied into the stored values.
    channels : list of dict
        Per channel: ``scalar`` (bytes), ``components``, ``rows``, ``cols`` and the byte
        offsets ``s``, ``u``, ``sxv`` of its arrays.
    dirs_in_u : bool
        ``U`` holds the directions (UBO2014) rather than the pixels.
    meta : dict
        The strings, ppmm, RGB scale, XML, channel names, rotations, light spread.
    """

    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)

    @property
    def num_views(self) -> int:
        return int(self.view_angles.shape[0])

    @property
    def num_lights(self) -> int:
        return int(self.light_angles.shape[0])

    @property
    def out_channels(self) -> int:
        """Channels of the decoded images (3 for the models that mix colour)."""
        return self.num_channels if self.color_model in (0, 12) else 3


class _Cursor:
    """Sequential reads from a byte buffer that name what is missing when the file ends early."""

    def __init__(self, buf: Any, path: str) -> None:
        self.buf = buf
        self.size = len(buf)
        self.pos = 0
        self.path = path

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.size:
            raise DFMFError(self.path, f"truncated: {what} needs {n} bytes at offset {self.pos}, "
                                       f"the file has {self.size} bytes")

    def take(self, n: int, what: str) -> bytes:
        self.need(n, what)
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return out

    def unpack(self, fmt: str, what: str) -> tuple:
        n = struct.calcsize("<" + fmt)
        self.need(n, what)
        out = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos += n
        return out

    def u32(self, what: str) -> int:
        return int(self.unpack("I", what)[0])

    def floats(self, n: int, what: str) -> np.ndarray:
        self.need(4 * n, what)
        out = np.frombuffer(self.buf, dtype="<f4", count=n, offset=self.pos).astype(np.float64)
        self.pos += 4 * n
        return out


def _text(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("latin-1")


def _angles_deg(rad: np.ndarray, path: str, what: str) -> torch.Tensor:
    """(N, 2) radians (inclination, azimuth) -> float64 degrees, phi in [0, 360)."""
    if not np.isfinite(rad).all():
        raise DFMFError(path, f"{what} contain non-finite angles")
    deg = np.rad2deg(rad)
    # float32 radians carry ~1e-5 degree noise: 0 <= theta <= 180 up to that.
    if (deg[:, 0] < -1e-3).any() or (deg[:, 0] > 180 + 1e-3).any():
        raise DFMFError(path, f"{what}: inclination outside [0, pi] radians: {rad[:, 0].min():.6g} .. "
                              f"{rad[:, 0].max():.6g}")
    deg[:, 0] = np.clip(deg[:, 0], 0.0, 180.0)
    deg[:, 1] = np.mod(deg[:, 1], 360.0)
    deg[:, 1] = np.where(deg[:, 1] >= 360.0, 0.0, deg[:, 1])
    return torch.from_numpy(np.ascontiguousarray(deg))


def _parse(buf: Any, path: str, tol: float) -> DFMFHeader:
    cur = _Cursor(buf, path)
    if cur.size < len(SIGNATURE):
        raise DFMFError(path, f"truncated: {cur.size} bytes, shorter than the 10-byte signature")
    sig = cur.take(len(SIGNATURE), "signature")
    if sig != SIGNATURE:
        for other, kind in _OTHER_BONN.items():
            if bytes(buf[:len(other)]) == other:
                raise DFMFError(path, f"Bonn {kind} file (signature {other.decode()}); only DFMF "
                                      f"({SIGNATURE.decode()}, UBO2014) is supported")
        raise DFMFError(path, f"unknown signature {sig!r}; a Bonn DFMF file starts with {SIGNATURE!r}")

    # ---- meta block
    start = cur.pos
    block, version = cur.unpack("II", "meta block size and version")
    if version not in HEADER_VERSIONS:
        raise DFMFError(path, f"unknown meta-block version {version}; supported: {list(HEADER_VERSIONS)}")
    meta: dict[str, Any] = {"header_version": version}
    meta["measurement_setup"] = _text(cur.take(80, "measurement setup string"))
    meta["image_sensor"] = _text(cur.take(80, "image sensor string"))
    meta["light_source"] = _text(cur.take(80, "light source string"))
    ppmm, *rgb_scale = cur.unpack("4f", "ppmm and RGB scale factor")
    meta["ppmm"], meta["rgb_scale_factor"] = float(ppmm), [float(x) for x in rgb_scale]
    cosine = bool(cur.u32("cosine flag")) if version >= 2 else False
    xml = ""
    if version >= 3:
        n = cur.u32("XML size")
        xml = cur.take(n, "XML string").decode("utf-8", errors="replace")
    meta["xml"] = xml
    num_channels = 3
    names = ["R", "G", "B"]
    if version >= 4:
        num_channels = cur.u32("channel count")
        if num_channels < 1 or num_channels * 4 > cur.size - cur.pos:
            raise DFMFError(path, f"corrupt meta block: {num_channels} channels")
        names = []
        for c in range(num_channels):
            n = cur.u32(f"name size of channel {c}")
            names.append(_text(cur.take(n, f"name of channel {c}")))
    meta["channel_names"] = names
    if cur.pos - start != block:
        raise DFMFError(path, f"inconsistent meta block: its size field says {block} bytes, "
                              f"version {version} fields take {cur.pos - start}")

    # ---- directions
    num_views = cur.u32("view count")
    if num_views < 1 or num_views * 12 > cur.size - cur.pos:
        raise DFMFError(path, f"corrupt sampling: {num_views} views cannot fit in the file")
    views = np.empty((num_views, 2))
    lights_first: np.ndarray | None = None
    spread = 0.0
    for v in range(num_views):
        views[v] = cur.floats(2, f"direction of view {v}")
        n = cur.u32(f"light count of view {v}")
        rad = cur.floats(2 * n, f"{n} light directions of view {v}").reshape(n, 2)
        if n < 1:
            raise DFMFError(path, f"view {v} has no light directions")
        if lights_first is None:
            lights_first = rad
        elif n != lights_first.shape[0]:
            raise DFMFError(path, f"view {v} has {n} lights, view 0 has {lights_first.shape[0]}; "
                                  "torchbtf needs one light list for all views")
        elif not np.array_equal(rad, lights_first):
            d = _sampling.angular_distance(_angles_deg(rad, path, "light directions"),
                                           _angles_deg(lights_first, path, "light directions"))
            spread = max(spread, float(d.max()))
    view_angles = _angles_deg(views, path, "view directions")
    light_angles = _angles_deg(lights_first, path, "light directions")  # type: ignore[arg-type]
    if spread > tol:
        raise DFMFError(path, f"the per-view light lists differ by up to {spread:.3g} degrees (> tol={tol}); "
                              "torchbtf's BTF has one light list: pass a larger tol to use view 0's")
    meta["light_spread_deg"] = spread
    width, height = cur.unpack("II", "image size")
    if width < 1 or height < 1:
        raise DFMFError(path, f"corrupt image size {width}x{height}")
    nrot = cur.u32("rotation count")
    cur.need(36 * nrot, f"{nrot} rotations")
    meta["rotations"] = torch.from_numpy(cur.floats(9 * nrot, "rotations").reshape(nrot, 3, 3))

    # ---- colour transform
    max_k = cur.u32("component count")
    model = int(cur.unpack("i", "colour model")[0])
    if model in _REFUSED_MODELS:
        raise DFMFError(path, f"colour model {model} ({_REFUSED_MODELS[model]}) is not supported")
    if model not in COLOR_MODELS:
        raise DFMFError(path, f"unknown colour model {model}; supported: {sorted(COLOR_MODELS)}")
    if model not in (0, 12) and num_channels != 3:
        raise DFMFError(path, f"colour model {model} ({COLOR_MODELS[model]}) needs 3 channels, "
                              f"the file has {num_channels}")
    mean = cur.floats(3, "colour mean")
    matrix = cur.floats(9, "colour matrix").reshape(3, 3)
    if not (np.isfinite(mean).all() and np.isfinite(matrix).all()):
        raise DFMFError(path, "non-finite colour mean or matrix")

    # ---- factors (offsets only: the arrays stay on disk)
    n_dirs, n_pix = num_views * lights_first.shape[0], width * height  # type: ignore[union-attr]
    chans: list[dict[str, int]] = []
    dirs_in_u: bool | None = None
    for c in range(num_channels):
        scalar = int(cur.unpack("B", f"scalar size of channel {c}")[0])
        if scalar not in _SCALARS:
            raise DFMFError(path, f"channel {c}: unsupported scalar size {scalar} (2, 4 or 8 bytes)")
        k, rows, cols = cur.unpack("III", f"matrix sizes of channel {c}")
        if not 1 <= k <= max_k:
            raise DFMFError(path, f"channel {c}: {k} components, the header allows 1..{max_k}")
        if (rows, cols) == (n_dirs, n_pix):
            here = True
        elif (rows, cols) == (n_pix, n_dirs):
            here = False
        else:
            raise DFMFError(path, f"inconsistent sizes: channel {c} stores a {rows} x {cols} matrix; the header "
                                  f"has {num_views} x {lights_first.shape[0]} = {n_dirs} directions and "  # type: ignore[union-attr]
                                  f"{width} x {height} = {n_pix} pixels")
        if dirs_in_u is not None and here != dirs_in_u:
            raise DFMFError(path, f"channel {c} is stored transposed with respect to channel 0")
        dirs_in_u = here
        info = {"scalar": scalar, "components": k, "rows": rows, "cols": cols}
        for name, count in (("s", k), ("u", rows * k), ("sxv", cols * k)):
            cur.need(count * scalar, f"channel {c} {name.upper()} ({count} values of {scalar} bytes)")
            info[name] = cur.pos
            cur.pos += count * scalar
        chans.append(info)
    meta["trailing_bytes"] = cur.size - cur.pos
    return DFMFHeader(version=version, view_angles=view_angles, light_angles=light_angles, width=width,
                      height=height, num_channels=num_channels, color_model=model,
                      color_mean=torch.from_numpy(mean), color_matrix=torch.from_numpy(matrix),
                      cosine=cosine, channels=chans, dirs_in_u=bool(dirs_in_u), max_components=max_k, meta=meta)


def read_dfmf_header(path: str | os.PathLike, tol: float = 0.6) -> DFMFHeader:
    """Parse a DFMF file's header and check every size against the file (reads no factor).

    Parameters
    ----------
    path : str or os.PathLike
        The ``.btf`` file.
    tol : float
        Degrees by which the per-view light lists may differ from view 0's.

    Returns
    -------
    DFMFHeader

    Raises
    ------
    DFMFError
        Truncated or corrupt file, unknown signature/version/colour model, inconsistent sizes.

    Shape:
        ``view_angles (V, 2)``, ``light_angles (L, 2)``.

    Example
    -------
    >>> import os, tempfile
    >>> from torchbtf.data import synthetic_btf, sampling
    >>> p = os.path.join(tempfile.mkdtemp(), "m.btf")
    >>> save_dfmf(synthetic_btf(sampling.ubo81()[:2], size=8, encoding="linear")[0], p, components=4)
    >>> h = read_dfmf_header(p)
    >>> h.version, h.num_views, h.num_lights, h.width, COLOR_MODELS[h.color_model]
    (4, 2, 2, 8, 'yuv')
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such DFMF file: {path}")
    mm = _memmap(path)
    return _parse(mm, path, tol)


def _memmap(path: str) -> np.ndarray:
    if os.path.getsize(path) == 0:
        raise DFMFError(path, "truncated: the file is empty")
    # Copy-on-write: the arrays are writable views for torch.from_numpy, the file is never touched.
    return np.memmap(path, dtype=np.uint8, mode="c")


# --------------------------------------------------------------------------- decoding
class DFMFSource(ImageSource):
    """Lazy ``(V, L, C, H, W)`` float32 images decoded from a memory-mapped DFMF file.

    ``read_to`` gathers the direction-factor rows of the requested pairs and multiplies them
    with the pixel factors (one matrix product per channel, on the requested device), then
    applies the inverse colour transform. The pixel factors are converted to float32 on a
    device on first use and cached there (``sum_c K_c * H * W * 4`` bytes: 190 MB for
    UBO2014's 400x400 and 100 components); the images themselves are never all decoded.

    On the CPU (``cpu_backend = "openblas"``, the default) the products run in numpy's
    OpenBLAS, one thread per call, over 1024-pixel column blocks split between
    ``torch.get_num_threads()`` worker threads, each block's three products colour-mixed while
    in cache; the memory of the previous result is reused once the caller has dropped it.
    ``cpu_backend = "torch"`` decodes with ``torch.mm`` as on other devices.

    Shape:
        ``read_to(v (N,), l (N,), device, stride)`` -> ``(N, C, ceil(H / stride), ceil(W / stride))``.

    Example
    -------
    >>> import os, tempfile
    >>> from torchbtf.data import synthetic_btf, sampling
    >>> p = os.path.join(tempfile.mkdtemp(), "m.btf")
    >>> save_dfmf(synthetic_btf(sampling.ubo81()[:2], size=8, encoding="linear")[0], p, components=4)
    >>> src = DFMFSource(p)
    >>> src.read(torch.tensor([0, 1]), torch.tensor([1, 0])).shape
    torch.Size([2, 3, 8, 8])
    """

    dtype = torch.float32
    #: ``"openblas"``: on the CPU, decode with numpy's BLAS (see :func:`_decode_cpu`); ``"torch"``:
    #: with ``torch.mm`` as on other devices (its MKL products: 0.6 times as fast on the AMD EPYC measured).
    cpu_backend = "openblas"

    def __init__(self, path: str | os.PathLike, tol: float = 0.6) -> None:
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"no such DFMF file: {self.path}")
        self._mm = _memmap(self.path)
        self.header = h = _parse(self._mm, self.path, tol)
        self.shape = (h.num_views, h.num_lights, h.out_channels, h.height, h.width)
        self.nbytes_stored = int(self._mm.shape[0])
        self._cache: dict[tuple[str, str], Any] = {}
        self._spare: np.ndarray | None = None  # the last CPU result, reused once nobody holds it

    # ---- raw factors (numpy views of the memory map)
    def factors(self, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(S, U, SxV)`` of channel ``c`` as memory-mapped numpy arrays in the stored dtype."""
        ch = self.header.channels[c]
        dt, k = _SCALARS[ch["scalar"]], ch["components"]
        s = np.ndarray((k,), dt, self._mm, ch["s"])
        u = np.ndarray((ch["rows"], k), dt, self._mm, ch["u"])
        sxv = np.ndarray((ch["cols"], k), dt, self._mm, ch["sxv"])
        return s, u, sxv

    def _factor_pair(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """``(directions (V*L, K), pixels (H*W, K))`` of channel ``c``, memory-mapped."""
        _, u, sxv = self.factors(c)
        return (u, sxv) if self.header.dirs_in_u else (sxv, u)

    def _colour(self, device: torch.device) -> dict[str, torch.Tensor]:
        h = self.header
        return {"cos": _sampling.to_vectors(h.light_angles)[:, 2].to(device=device, dtype=torch.float32),
                "mix": _mix_matrix(h).to(device=device, dtype=torch.float32),
                "mean": h.color_mean.to(device=device, dtype=torch.float32)}

    def _cached(self, device: torch.device) -> dict[str, Any]:
        """Float32 factors on a non-CPU ``device``: ``dirs`` (V*L, K) and ``pix`` (K, H*W) per channel."""
        key = (str(device), "f")
        got = self._cache.get(key)
        if got is None:
            dirs, pix = [], []
            for c in range(self.header.num_channels):
                d, p = self._factor_pair(c)
                dirs.append(torch.from_numpy(d.astype(np.float32)).to(device))
                # (K, H*W) contiguous: the product (N, K) @ (K, P) streams it once per batch.
                pix.append(torch.from_numpy(np.ascontiguousarray(p.T, dtype=np.float32)).to(device))
            got = {"dirs": dirs, "pix": pix, **self._colour(device)}
            self._cache[key] = got
        return got

    def check_finite(self) -> None:
        """Read every factor once and raise :class:`DFMFError` on NaN or infinity."""
        for c in range(self.header.num_channels):
            for name, a in zip(("S", "U", "SxV"), self.factors(c)):
                if not np.isfinite(a).all():
                    raise DFMFError(self.path, f"channel {c}: {name} contains NaN or infinite values")

    def _strided(self, device: torch.device, stride: int) -> list[torch.Tensor]:
        """Pixel factors of every ``stride``-th row and column, cached per (device, stride)."""
        key = (str(device), f"s{stride}")
        got = self._cache.get(key)
        if got is None:
            h = self.header
            got = [p.view(-1, h.height, h.width)[:, ::stride, ::stride].reshape(p.shape[0], -1).contiguous()
                   for p in self._cached(device)["pix"]]
            self._cache[key] = got
        return got

    def _cpu_factors(self, stride: int) -> dict[str, Any]:
        """Float32 numpy factors for the CPU decoder, converted once from the memory map.

        ``dirs[c]`` is ``(V*L, K)``; ``blocks[c]`` are the pixel factors of every ``stride``-th row
        and column cut into :data:`_BLOCK`-pixel column blocks ``(K, w)``, each contiguous: a
        block's product with a batch of direction rows stays in cache while it is colour-mixed.
        """
        key = ("cpu", f"n{stride}")
        got = self._cache.get(key)
        if got is None:
            h = self.header
            dirs, blocks = [], []
            for c in range(h.num_channels):
                d, p = self._factor_pair(c)
                dirs.append(np.ascontiguousarray(d, dtype=np.float32))
                if stride > 1:
                    p = p.reshape(h.height, h.width, -1)[::stride, ::stride].reshape(-1, p.shape[1])
                blocks.append([np.ascontiguousarray(p[i:i + _BLOCK].T, dtype=np.float32)
                               for i in range(0, p.shape[0], _BLOCK)])
            col = {k: v.numpy() for k, v in self._colour(torch.device("cpu")).items()}
            got = {"dirs": dirs, "blocks": blocks, **col}
            self._cache[key] = got
        return got

    def read(self, v: torch.Tensor, l: torch.Tensor) -> torch.Tensor:
        return self.read_to(v, l, torch.device("cpu"))

    def read_to(self, v: torch.Tensor, l: torch.Tensor, device: torch.device, stride: int = 1) -> torch.Tensor:
        device = torch.device(device)
        h = self.header
        rows, cols = -(-h.height // stride), -(-h.width // stride)
        if device.type == "cpu" and self.cpu_backend == "openblas":
            shape = (int(v.shape[0]), h.out_channels, rows * cols)
            with _SPARE_LOCK:
                out, self._spare = self._spare, None
            # The previous result's memory, if it was dropped (only this frame holds it): a fresh
            # array costs its page faults, a tenth of a decode of 256 images of 256x256.
            if out is None or out.shape != shape or sys.getrefcount(out) > 2:
                out = np.empty(shape, np.float32)
            _decode_cpu(self._cpu_factors(stride), h, v.to(torch.long).numpy(), l.to(torch.long).numpy(), out)
            self._spare = out
            return torch.from_numpy(out).view(-1, h.out_channels, rows, cols)
        f = self._cached(device)
        pix = f["pix"] if stride == 1 else self._strided(device, stride)
        idx = (v.to(torch.long) * h.num_lights + l.to(torch.long)).to(device)
        n, P = int(idx.shape[0]), rows * cols
        # Each product writes its channel's rows of the (N, C, P) result in place: no copies.
        y = torch.empty((n, h.num_channels, P), dtype=torch.float32, device=device)
        for c in range(h.num_channels):
            torch.mm(f["dirs"][c].index_select(0, idx), pix[c], out=y[:, c])
        out = _undecorrelate(y, h.color_model, f["mix"], f["mean"])
        if h.cosine:
            out /= f["cos"][l.to(device)].clamp(min=1e-6).view(-1, 1, 1)
        return out.view(n, h.out_channels, rows, cols)


# Pixels per column block of the CPU decoder and images per product: a (256, 3, 1024) float32
# tile (3 MB) stays in cache between its products and its colour mix (measured on a 16 MB L3).
_BLOCK = 1024
_ROWS = 256
# Below this many multiply-adds a read is decoded on the calling thread alone.
_MIN_SPLIT = 1 << 22
_BLAS: Any = None
_POOL: list = [None, 0, 0]  # executor, workers, the process that made it
_SPARE_LOCK = threading.Lock()


def _workers() -> int:
    """Decoding threads: torch's intra-op thread count, so that torch.set_num_threads governs it."""
    return torch.get_num_threads()


def _blas_controller() -> Any:
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController  # a dependency of scikit-learn

        _BLAS = ThreadpoolController()
    return _BLAS


def _pool(n: int) -> Any:
    """A thread pool of at least ``n`` workers, made anew in a forked child (whose threads are gone)."""
    if _POOL[1] < n or _POOL[2] != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        if _POOL[0] is not None and _POOL[2] == os.getpid():
            _POOL[0].shutdown(wait=False)
        _POOL[:] = [ThreadPoolExecutor(n, thread_name_prefix="torchbtf-dfmf"), n, os.getpid()]
    return _POOL[0]


def _decode_cpu(f: dict[str, Any], h: DFMFHeader, v: np.ndarray, l: np.ndarray, out: np.ndarray) -> None:
    """``(N, C', P)`` float32 images decoded into ``out`` with numpy's BLAS, block by block.

    Every product runs in numpy's OpenBLAS, held at one thread per call for the duration (for
    the whole process: numpy's BLAS elsewhere is single-threaded meanwhile). With more than one
    of ``torch.get_num_threads()`` the column blocks are split between worker threads that mix
    colours in numpy too, so that no two thread pools ever spin against each other (torch's
    OpenMP pool and OpenBLAS's, both spinning, slowed each other when mixed); alone, the calling
    thread mixes with torch's kernels. Each block's products are mixed while still in cache.
    """
    model, C = h.color_model, h.num_channels
    idx = v * h.num_lights + l
    n = int(idx.shape[0])
    cos = f["cos"][l] if h.cosine else None
    linear_cos = cos is not None and model in (0, 1, 4)
    dirs = []
    for d in f["dirs"]:
        a = d[idx]
        if linear_cos:  # a linear mix commutes with the per-image 1/cos: fold it into the rows
            a /= np.maximum(cos, 1e-6)[:, None]
        dirs.append(a)
    P = out.shape[2]
    blocks = f["blocks"]
    nb = len(blocks[0])
    direct = model in (0, 12)  # no mix: each product lands in its output plane

    # On the calling thread a linear mix runs as torch's fused a + alpha * b kernels (a third
    # faster than numpy's); worker threads keep to numpy, whose kernels start no thread pool.
    program = _mix_program(f["mix"]) if model in (1, 3, 4) else None

    def work(ks: Any, inline: bool = False) -> None:
        y = None if direct else np.empty((min(n, _ROWS), C, _BLOCK), np.float32)
        for k in ks:
            p0 = k * _BLOCK
            w = blocks[0][k].shape[1]
            for n0 in range(0, n, _ROWS):
                n1 = min(n0 + _ROWS, n)
                o = out[n0:n1, :, p0:p0 + w]
                t = o if direct else y[:n1 - n0, :, :w]
                for c in range(C):
                    np.matmul(dirs[c][n0:n1], blocks[c][k], out=t[:, c])
                if inline and program is not None:
                    _mix_torch(torch.from_numpy(t), torch.from_numpy(o), program, f["mean"] if model == 3 else None)
                else:
                    _undecorrelate_np(t, o, model, f["mix"], f["mean"])
                if cos is not None and not linear_cos:
                    o /= np.maximum(cos[n0:n1], 1e-6)[:, None, None]

    workers = max(1, min(_workers(), nb))
    if n * P * sum(d.shape[1] for d in dirs) < _MIN_SPLIT:
        workers = 1  # a few million multiply-adds: not worth handing out
    with _blas_controller().limit(limits=1, user_api="blas"):
        if workers == 1:
            work(range(nb), inline=True)
        else:
            # Each worker takes the next block from a shared counter: on a loaded machine a
            # descheduled worker leaves the blocks it has not begun to the others.
            counter, lock = [0], threading.Lock()

            def take() -> Any:
                while True:
                    with lock:
                        k = counter[0]
                        counter[0] += 1
                    if k >= nb:
                        return
                    yield k

            list(_pool(workers).map(lambda _: work(take()), range(workers)))


def _mix_program(mix: np.ndarray) -> list[list[tuple[int, float]]]:
    """Per output channel, its (input channel, coefficient) terms, zeros dropped."""
    return [[(c, float(m)) for c, m in enumerate(row) if m != 0.0] for row in mix]


def _mix_torch(y: torch.Tensor, out: torch.Tensor, program: list, mean: np.ndarray | None) -> None:
    """``out[:, j] = sum_c mix[j, c] * y[:, c] (+ mean[j])`` in fused torch kernels; ``(n, C, w)`` tiles."""
    for j, terms in enumerate(program):
        o = out[:, j]
        if not terms:
            o.zero_()
        elif terms[0][1] == 1.0 and len(terms) > 1:
            torch.add(y[:, terms[0][0]], y[:, terms[1][0]], alpha=terms[1][1], out=o)
            terms = terms[2:]
        else:
            torch.mul(y[:, terms[0][0]], terms[0][1], out=o)
            terms = terms[1:]
        for c, m in terms:
            o.add_(y[:, c], alpha=m)
        if mean is not None:
            o.add_(float(mean[j]))


def _undecorrelate_np(y: np.ndarray, out: np.ndarray, model: int, mix: np.ndarray, mean: np.ndarray) -> None:
    """:func:`_undecorrelate` on a numpy tile: ``(n, C, w)`` ``y`` (overwritten) into ``out``."""
    eps = DRR_EPS
    if model in (9, 10, 11):
        np.exp(y[:, 0], out=y[:, 0])
        y[:, 0] -= eps
        if model == 10:
            sign = np.sign(y[:, 1:])
            np.abs(y[:, 1:], out=y[:, 1:])
            y[:, 1:] += math.log(eps)
            np.exp(y[:, 1:], out=y[:, 1:])
            y[:, 1:] *= sign
        elif model == 11:
            y[:, 1:] *= (y[:, 0] + eps)[:, None]
    elif model == 12:
        np.exp(y, out=y)
        y -= eps
    if model in (0, 12):
        return  # y is out
    np.matmul(mix, y, out=out)  # (3, 3) @ (n, 3, w): one small product per image
    if model == 3:
        out += mean[:, None]


def _mix_matrix(h: DFMFHeader) -> torch.Tensor:
    if h.color_model in (1, 9, 10, 11):
        return torch.tensor(_YUV2RGB, dtype=torch.float64)
    if h.color_model == 4:
        return torch.tensor(_YCOCG2RGB, dtype=torch.float64)
    if h.color_model == 3:  # btflib: rgb_row = d_row @ T + mean
        return h.color_matrix.T.clone()
    return torch.eye(h.num_channels, dtype=torch.float64)


def _undecorrelate(y: torch.Tensor, model: int, mix: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """``(N, C, P)`` decorrelated channels -> ``(N, C', P)`` linear values (``y`` is overwritten)."""
    eps = DRR_EPS
    if model in (9, 10, 11):
        y[:, 0].exp_().sub_(eps)
        if model == 10:
            sign = torch.sign(y[:, 1:])
            y[:, 1:].abs_().add_(math.log(eps)).exp_().mul_(sign)
        elif model == 11:
            y[:, 1:].mul_((y[:, 0] + eps).unsqueeze(1))
    elif model == 12:
        y.exp_().sub_(eps)
    if model in (0, 12):
        return y
    out = torch.matmul(mix, y)  # (3, 3) @ (N, 3, P): one pass over the batch
    if model == 3:
        out += mean.view(3, 1)
    return out


# --------------------------------------------------------------------------- loading
def load_dfmf(
    path: str | os.PathLike,
    *,
    tol: float = 0.6,
    verify: str = "header",
    encoding: str | None = None,
    device: torch.device | str | None = None,
) -> BTF:
    """Open a Bonn DFMF ``.btf`` file (UBO2014) as a lazy :class:`~torchbtf.data.BTF`.

    Only the header is parsed; images are decoded on demand (see :class:`DFMFSource`).

    Parameters
    ----------
    path : str or os.PathLike
        The ``.btf`` file.
    tol : float
        Degrees by which the per-view light lists may differ from view 0's (which is used).
    verify : {"header", "full", "none"}
        ``"full"`` also reads every factor once and refuses NaN/infinite values; the header
        and every size are always checked.
    encoding : {"linear", "srgb"}, optional
        Override the colour encoding of the decoded values (default: linear).
    device : torch.device or str, optional
        Where images are decoded and returned.

    Returns
    -------
    BTF
        Lazy, float32, ``meta["layout"] == "dfmf"`` plus the header's facts.

    Raises
    ------
    DFMFError
        Truncated or corrupt file, unknown signature/version/colour model, inconsistent sizes.

    Shape:
        result ``(V, L, C, H, W)``.

    Example
    -------
    >>> import os, tempfile
    >>> from torchbtf.data import synthetic_btf, sampling
    >>> p = os.path.join(tempfile.mkdtemp(), "m.btf")
    >>> save_dfmf(synthetic_btf(sampling.ubo81()[:2], size=8, encoding="linear")[0], p, components=4)
    >>> load_dfmf(p).meta["color_model"]
    'yuv'
    """
    if verify not in ("header", "full", "none"):
        raise ValueError(f"verify must be 'header', 'full' or 'none', got {verify!r}")
    if encoding is not None and encoding not in ("srgb", "linear"):
        raise ValueError(f"encoding must be 'srgb' or 'linear', got {encoding!r}")
    src = DFMFSource(path, tol=tol)
    if verify == "full":
        src.check_finite()
    h = src.header
    meta = {k: v for k, v in h.meta.items() if k != "xml"}
    meta.update(layout="dfmf", path=src.path, color_model=COLOR_MODELS[h.color_model], cosine=h.cosine,
                components=[ch["components"] for ch in h.channels],
                scalar_bytes=[ch["scalar"] for ch in h.channels], xml_bytes=len(h.meta["xml"]))
    btf = BTF(src, h.view_angles, h.light_angles, encoding or "linear", meta=meta)
    return btf.to(device) if device is not None else btf


# --------------------------------------------------------------------------- writing
def _forward_colour(x: torch.Tensor, model: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(C, N)`` linear values -> decorrelated ``(C, N)`` float64, with (mean, matrix) for the header."""
    eye, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    eps = DRR_EPS
    if model == 0:
        return x, zero, eye
    if model == 12:
        return torch.log((x + eps).clamp(min=eps * 1e-3)), zero, eye
    if model == 3:
        mean = x.mean(1)
        cov = torch.cov(x)
        _, vecs = torch.linalg.eigh(cov)
        e = vecs.flip(1)  # columns by decreasing variance; rgb = e @ d + mean
        return e.T @ (x - mean[:, None]), mean, e.T.contiguous()
    if model == 4:
        return torch.linalg.solve(torch.tensor(_YCOCG2RGB, dtype=torch.float64), x), zero, eye
    d = torch.linalg.solve(torch.tensor(_YUV2RGB, dtype=torch.float64), x)
    if model == 1:
        return d, zero, eye
    yl = d[0] + eps
    if bool((yl <= 0).any()):
        raise ValueError(f"colour model {model} ({COLOR_MODELS[model]}) needs luminance > -{eps}; "
                         f"the BTF has luminance down to {float(d[0].min()):.3g}")
    out = d.clone()
    out[0] = torch.log(yl)
    if model == 10:
        out[1:] = torch.sign(d[1:]) * (torch.log(d[1:].abs().clamp(min=eps)) - math.log(eps))
    elif model == 11:
        out[1:] = d[1:] / yl
    return out, zero, eye


def _write_meta(f: Any, version: int, *, cosine: bool, xml: str, channel_names: Sequence[str],
                strings: Sequence[str], ppmm: float, rgb_scale: Sequence[float]) -> None:
    body = b"".join(s.encode("latin-1")[:80].ljust(80, b"\0") for s in strings)
    body += struct.pack("<4f", ppmm, *rgb_scale)
    if version >= 2:
        body += struct.pack("<I", int(cosine))
    if version >= 3:
        xb = xml.encode("utf-8")
        body += struct.pack("<I", len(xb)) + xb
    if version >= 4:
        body += struct.pack("<I", len(channel_names))
        for name in channel_names:
            nb = name.encode("latin-1")
            body += struct.pack("<I", len(nb)) + nb
    f.write(struct.pack("<II", 8 + len(body), version) + body)


def _rad(angles: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(np.deg2rad(angles.detach().to(torch.float64).cpu().numpy()), dtype="<f4")


def write_dfmf(
    path: str | os.PathLike,
    u: Sequence[torch.Tensor],
    sxv: Sequence[torch.Tensor],
    view_angles: Any,
    light_angles: Any,
    height: int,
    width: int,
    *,
    s: Sequence[torch.Tensor] | None = None,
    color_model: int | str = 0,
    color_mean: Any = None,
    color_matrix: Any = None,
    version: int = 4,
    dtype: torch.dtype = torch.float16,
    cosine: bool = False,
    channel_names: Sequence[str] | None = None,
    xml: str = "",
    rotations: Any = None,
    light_angles_per_view: Sequence[Any] | None = None,
    ppmm: float = 0.0,
    rgb_scale: Sequence[float] = (1.0, 1.0, 1.0),
    strings: Sequence[str] = ("torchbtf", "", ""),
    dirs_in_u: bool = True,
) -> None:
    """Write DFMF factors as given (the low-level writer; see :func:`save_dfmf`).

    Parameters
    ----------
    path : str or os.PathLike
        Destination ``.btf`` (written atomically).
    u, sxv : sequence of torch.Tensor
        Per decorrelated channel: ``(V*L, K_c)`` direction factors (row ``v * L + l``) and
        ``(H*W, K_c)`` pixel factors (singular values multiplied in; row-major pixels).
    view_angles, light_angles : array-like
        ``(V, 2)`` / ``(L, 2)`` (theta, phi) degrees.
    height, width : int
        Image size.
    s : sequence of torch.Tensor, optional
        Singular values ``(K_c,)`` (informational; default ones).
    color_model : int or str
        A key or name of :data:`COLOR_MODELS`; the factors are already in that space.
    color_mean, color_matrix : array-like, optional
        ``(3,)`` and ``(3, 3)`` (PCA model; default zeros and identity).
    version : int
        Meta-block version 1..4 (versions < 4 imply 3 channels).
    dtype : torch.dtype
        Stored scalars: float16 (UBO2014), float32 or float64.
    cosine : bool
        Set the cosine flag (the values have cos(theta_light) multiplied in).
    channel_names, xml, ppmm, rgb_scale, strings :
        Header facts (``strings``: measurement setup, image sensor, light source).
    rotations : array-like, optional
        ``(n, 3, 3)`` rotations stored after the image size.
    light_angles_per_view : sequence, optional
        A ``(L, 2)`` light list per view (default: ``light_angles`` for every view).
    dirs_in_u : bool
        Store directions in ``U`` (UBO2014) or transposed (pixels in ``U``).

    Shape:
        ``u[c] (V*L, K_c)``, ``sxv[c] (H*W, K_c)``, ``s[c] (K_c,)``.

    Example
    -------
    >>> import os, tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "f.btf")
    >>> a = torch.tensor([[0.0, 0.0], [30.0, 90.0]])
    >>> write_dfmf(p, [torch.ones(4, 1)], [torch.full((6, 1), 0.5)], a, a, 2, 3,
    ...            color_model="log_rgb", version=4, channel_names=["Y"])
    >>> round(float(load_dfmf(p).get(1, 0)[0, 1, 2]), 4)
    1.6487
    """
    path = os.fspath(path)
    if version not in HEADER_VERSIONS:
        raise ValueError(f"version must be one of {HEADER_VERSIONS}, got {version!r}")
    if dtype not in _TORCH_SCALARS:
        raise ValueError(f"dtype must be float16, float32 or float64, got {dtype}")
    model = _MODEL_CODES.get(color_model, color_model) if isinstance(color_model, str) else int(color_model)
    if model not in COLOR_MODELS:
        raise ValueError(f"color_model must be one of {COLOR_MODELS}, got {color_model!r}")
    va = torch.as_tensor(view_angles, dtype=torch.float64)
    la = torch.as_tensor(light_angles, dtype=torch.float64)
    for name, a in (("view_angles", va), ("light_angles", la)):
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"{name} must have shape (N, 2), got {tuple(a.shape)}")
    nc = len(u)
    if nc < 1 or len(sxv) != nc:
        raise ValueError(f"u and sxv need one matrix per channel, got {len(u)} and {len(sxv)}")
    if version < 4 and nc != 3:
        raise ValueError(f"header version {version} stores 3 channels, got {nc} (use version 4)")
    if model not in (0, 12) and nc != 3:
        raise ValueError(f"colour model {COLOR_MODELS[model]} needs 3 channels, got {nc}")
    n_dirs, n_pix = va.shape[0] * la.shape[0], int(height) * int(width)
    for c in range(nc):
        if u[c].ndim != 2 or sxv[c].ndim != 2 or u[c].shape[1] != sxv[c].shape[1] or u[c].shape[1] < 1:
            raise ValueError(f"channel {c}: u {tuple(u[c].shape)} and sxv {tuple(sxv[c].shape)} "
                             "must be (rows, K) with the same K >= 1")
        if u[c].shape[0] != n_dirs or sxv[c].shape[0] != n_pix:
            raise ValueError(f"channel {c}: u must be ({n_dirs}, K) and sxv ({n_pix}, K), "
                             f"got {tuple(u[c].shape)} and {tuple(sxv[c].shape)}")
    names = list(channel_names) if channel_names is not None else (["R", "G", "B"] if nc == 3 else
                                                                   [f"C{c}" for c in range(nc)])
    if len(names) != nc:
        raise ValueError(f"channel_names has {len(names)} names for {nc} channels")
    mean = np.zeros(3) if color_mean is None else np.asarray(color_mean, dtype=np.float64).reshape(3)
    mat = np.eye(3) if color_matrix is None else np.asarray(color_matrix, dtype=np.float64).reshape(3, 3)
    rot = np.zeros((0, 3, 3)) if rotations is None else np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    per_view = [la] * va.shape[0] if light_angles_per_view is None else [
        torch.as_tensor(x, dtype=torch.float64) for x in light_angles_per_view]
    if len(per_view) != va.shape[0]:
        raise ValueError(f"light_angles_per_view has {len(per_view)} lists for {va.shape[0]} views")
    npdt = _SCALARS[_TORCH_SCALARS[dtype]]
    with tio.atomic_open(path) as f:
        f.write(SIGNATURE)
        _write_meta(f, version, cosine=cosine, xml=xml, channel_names=names, strings=(list(strings) + [""] * 3)[:3],
                    ppmm=ppmm, rgb_scale=rgb_scale)
        f.write(struct.pack("<I", va.shape[0]))
        vr = _rad(va)
        for v in range(va.shape[0]):
            lr = _rad(per_view[v])
            f.write(vr[v].tobytes() + struct.pack("<I", lr.shape[0]) + lr.tobytes())
        f.write(struct.pack("<III", int(width), int(height), rot.shape[0]))
        f.write(np.ascontiguousarray(rot, dtype="<f4").tobytes())
        f.write(struct.pack("<Ii", max(int(x.shape[1]) for x in u), model))
        f.write(np.asarray(mean, dtype="<f4").tobytes() + np.asarray(mat, dtype="<f4").tobytes())
        for c in range(nc):
            k = int(u[c].shape[1])
            sc = torch.ones(k) if s is None else torch.as_tensor(s[c]).reshape(k)
            a, b = (u[c], sxv[c]) if dirs_in_u else (sxv[c], u[c])
            f.write(struct.pack("<BIII", npdt.itemsize, k, a.shape[0], b.shape[0]))
            for m in (sc, a, b):
                f.write(np.ascontiguousarray(m.detach().cpu().to(torch.float64).numpy(), dtype=npdt).tobytes())


def save_dfmf(
    btf: BTF,
    path: str | os.PathLike,
    *,
    components: int | Sequence[int] = 100,
    color_model: int | str = "yuv",
    dtype: torch.dtype = torch.float16,
    version: int = 4,
    cosine: bool = False,
    **kw: Any,
) -> None:
    """Write a BTF as a DFMF file: truncated SVD of each decorrelated colour channel.

    The ``(V*L) x (H*W)`` matrix of each channel is decomposed in float64 (it is held in
    memory: meant for tests and benchmarks, not UBO2014-sized BTFs).

    Parameters
    ----------
    btf : BTF
        Any BTF (decoded to linear values).
    path : str or os.PathLike
        Destination ``.btf`` (written atomically).
    components : int or sequence of int
        Components kept per channel (clipped to the matrix rank bound).
    color_model : int or str
        Decorrelation (:data:`COLOR_MODELS`; models other than rgb/log_rgb need 3 channels).
    dtype : torch.dtype
        Stored scalars (float16 as UBO2014, float32, float64).
    version : int
        Meta-block version 1..4.
    cosine : bool
        Multiply cos(theta_light) into the stored values and set the flag.
    **kw
        Passed to :func:`write_dfmf` (``xml``, ``channel_names``, ``rotations``, ...).

    Shape:
        ``btf (V, L, C, H, W)`` -> per channel ``U (V*L, K)``, ``SxV (H*W, K)`` on disk.

    Example
    -------
    >>> import os, tempfile
    >>> from torchbtf.data import synthetic_btf, sampling
    >>> btf = synthetic_btf(sampling.ubo81()[:2], size=8, encoding="linear")[0]
    >>> p = os.path.join(tempfile.mkdtemp(), "m.btf")
    >>> save_dfmf(btf, p, components=4, dtype=torch.float32, version=1)
    >>> bool((load_dfmf(p).get(0, 1) - btf.get(0, 1)).abs().max() < 1e-4)
    True
    """
    if not isinstance(btf, BTF):
        raise TypeError(f"save_dfmf needs a BTF, got {type(btf).__name__}")
    V, L, C, H, W = btf.shape
    model = _MODEL_CODES.get(color_model, color_model) if isinstance(color_model, str) else int(color_model)
    if model not in COLOR_MODELS:
        raise ValueError(f"color_model must be one of {COLOR_MODELS}, got {color_model!r}")
    x = btf.to_tensor(linear=True).to(torch.float64).cpu()  # (V, L, C, H, W)
    if cosine:
        x = x * _sampling.to_vectors(btf.light_angles.cpu())[:, 2].view(1, L, 1, 1, 1)
    x = x.permute(2, 0, 1, 3, 4).reshape(C, -1)  # (C, V*L*H*W)
    d, mean, mat = _forward_colour(x, model)
    d = d.view(C, V * L, H * W)
    ks = [int(components)] * C if isinstance(components, int) else [int(k) for k in components]
    if len(ks) != C or min(ks) < 1:
        raise ValueError(f"components must be a positive int or one per channel ({C}), got {components!r}")
    us, sxvs, ss = [], [], []
    for c in range(C):
        uu, sv, vh = torch.linalg.svd(d[c], full_matrices=False)
        k = min(ks[c], sv.shape[0])
        us.append(uu[:, :k])
        sxvs.append(vh[:k].T * sv[:k])
        ss.append(sv[:k])
    write_dfmf(path, us, sxvs, btf.view_angles.cpu(), btf.light_angles.cpu(), H, W, s=ss,
               color_model=model, color_mean=mean, color_matrix=mat, version=version, dtype=dtype,
               cosine=cosine, **kw)
