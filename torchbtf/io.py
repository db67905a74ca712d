"""Image file I/O: OpenEXR (float16/float32, any channel set) and 8/16-bit PNG/JPEG.

Every writer is atomic: it writes a temporary file in the destination folder and moves it
into place with ``os.replace``, so a reader never sees a half-written file.

Example
-------
>>> import tempfile, os, torch
>>> from torchbtf import io
>>> d = tempfile.mkdtemp()
>>> x = torch.rand(3, 4, 5)
>>> io.write_exr(os.path.join(d, "a.exr"), x)
>>> bool(torch.equal(io.read_exr(os.path.join(d, "a.exr")), x))
True
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, BinaryIO

import numpy as np
import OpenEXR
import torch
from PIL import Image

__all__ = [
    "atomic_open",
    "atomic_path",
    "exr_channel_names",
    "read_exr",
    "read_exr_channels",
    "read_image",
    "write_exr",
    "write_image",
]

PathLike = str | os.PathLike

# Channel orders of the common groups; any other channels follow alphabetically.
_GROUPS = (("R", "G", "B", "A"), ("X", "Y", "Z"))
_DEFAULT_NAMES = {1: ["Y"], 2: ["Y", "A"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}


# --------------------------------------------------------------------------- atomic writes
@contextlib.contextmanager
def atomic_path(path: PathLike, suffix: str | None = None) -> Iterator[str]:
    """Yield a temporary path next to ``path``; on success move it onto ``path`` atomically.

    Parameters
    ----------
    path : str or os.PathLike
        The final destination.
    suffix : str, optional
        Suffix of the temporary name (default: that of ``path``, so format sniffing works).

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "x.txt")
    >>> with atomic_path(p) as tmp, open(tmp, "w") as f:
    ...     _ = f.write("hi")
    >>> with open(p) as f:
    ...     f.read()
    'hi'
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    if suffix is None:
        suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp" + suffix, dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)  # the only portable way to read it
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "wb") -> Iterator[BinaryIO]:
    """Open a temporary file next to ``path`` for writing; moved onto ``path`` on success.

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "x.bin")
    >>> with atomic_open(p) as f:
    ...     _ = f.write(b"abc")
    >>> with open(p, "rb") as f:
    ...     f.read()
    b'abc'
    """
    if "w" not in mode:
        raise ValueError(f"atomic_open is for writing, got mode {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        yield f  # type: ignore[misc]


# --------------------------------------------------------------------------- OpenEXR
def _order(names: Sequence[str]) -> list[str]:
    names = list(names)
    out: list[str] = []
    for group in _GROUPS:
        if all(c in names for c in group[:3]):
            out += [c for c in group if c in names and c not in out]
    out += sorted(n for n in names if n not in out)
    return out


def _open_exr(path: PathLike, header_only: bool = False) -> Any:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such EXR file: {path}")
    try:
        return OpenEXR.File(path, separate_channels=True, header_only=header_only)
    except Exception as e:  # OpenEXR raises RuntimeError with its own message
        raise ValueError(f"cannot read EXR file {path}: {e}") from e


def exr_channel_names(path: PathLike) -> list[str]:
    """Channel names of an EXR file, in the order :func:`read_exr` returns them.

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "z.exr")
    >>> write_exr(p, torch.zeros(1, 2, 2), channels=["Z"])
    >>> exr_channel_names(p)
    ['Z']
    """
    f = _open_exr(path, header_only=True)
    return _order([c.name for c in f.header()["channels"]])


def read_exr_channels(path: PathLike) -> dict[str, torch.Tensor]:
    """All channels of an EXR file as ``{name: (H, W) tensor}`` in their stored dtype.

    Shape:
        each value ``(H, W)``; float16, float32 (or int32 for UINT channels).

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "n.exr")
    >>> write_exr(p, {"N.X": torch.ones(2, 2), "N.Y": torch.zeros(2, 2)})
    >>> sorted(read_exr_channels(p))
    ['N.X', 'N.Y']
    """
    f = _open_exr(path)
    out: dict[str, torch.Tensor] = {}
    for name, ch in f.channels().items():
        arr = np.ascontiguousarray(ch.pixels)
        if arr.dtype == np.uint32:
            arr = arr.astype(np.int64)  # torch has no uint32 arithmetic to speak of
        out[name] = torch.from_numpy(arr.copy())
    return out


def read_exr(
    path: PathLike, channels: Sequence[str] | None = None, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Read an EXR image as a ``(C, H, W)`` tensor.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    channels : sequence of str, optional
        Channel names to return, in this order (default: all, RGB(A) and XYZ groups first in
        their natural order, then the others alphabetically).
    dtype : torch.dtype, optional
        Cast the result (default: the stored dtype; mixed float16/float32 become float32).

    Returns
    -------
    torch.Tensor
        ``(C, H, W)``.

    Shape:
        output ``(C, H, W)``.

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "h.exr")
    >>> write_exr(p, torch.ones(3, 2, 2, dtype=torch.float16))
    >>> read_exr(p).dtype, read_exr(p, channels=["G"]).shape
    (torch.float16, torch.Size([1, 2, 2]))
    """
    chans = read_exr_channels(path)
    names = _order(chans) if channels is None else list(channels)
    missing = [n for n in names if n not in chans]
    if missing:
        raise ValueError(f"EXR file {os.fspath(path)} has no channel(s) {missing}; it has {sorted(chans)}")
    if not names:
        raise ValueError("read_exr: no channels requested")
    planes = [chans[n] for n in names]
    common = planes[0].dtype
    if any(p.dtype != common for p in planes):
        common = torch.float32
    out = torch.stack([p.to(common) for p in planes])
    return out if dtype is None else out.to(dtype)


def write_exr(
    path: PathLike,
    data: torch.Tensor | np.ndarray | Mapping[str, Any],
    channels: Sequence[str] | None = None,
    *,
    half: bool | None = None,
    compression: str = "zip",
) -> None:
    """Write an EXR image atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination.
    data : torch.Tensor, numpy.ndarray or mapping
        ``(C, H, W)`` or ``(H, W)`` float16/float32 planes, or ``{name: (H, W)}``. float64 is
        written as float32 (OpenEXR has no double).
    channels : sequence of str, optional
        Names for the C planes (default ``Y``, ``Y A``, ``R G B``, ``R G B A`` for C = 1..4).
    half : bool, optional
        Force float16 (True) or float32 (False); default: keep the input dtype.
    compression : {"zip", "none", "piz", "rle", "zips"}
        Compression method (all lossless).

    Shape:
        data ``(C, H, W)`` or ``(H, W)``.

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "n.exr")
    >>> write_exr(p, torch.rand(3, 4, 4), channels=["N.X", "N.Y", "N.Z"])
    >>> read_exr(p).shape
    torch.Size([3, 4, 4])
    """
    comp = {
        "zip": OpenEXR.ZIP_COMPRESSION, "none": OpenEXR.NO_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION,
        "rle": OpenEXR.RLE_COMPRESSION, "zips": OpenEXR.ZIPS_COMPRESSION,
    }.get(compression)
    if comp is None:
        raise ValueError(f"compression must be one of zip, none, piz, rle, zips; got {compression!r}")
    if isinstance(data, Mapping):
        if channels is not None:
            raise ValueError("give channel names either as mapping keys or as channels=, not both")
        items = list(data.items())
    else:
        arr = data.detach().cpu().numpy() if isinstance(data, torch.Tensor) else np.asarray(data)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise ValueError(f"EXR data must have shape (C, H, W) or (H, W), got {arr.shape}")
        C = arr.shape[0]
        names = list(channels) if channels is not None else _DEFAULT_NAMES.get(C)
        if names is None:
            raise ValueError(f"{C} planes need explicit channel names (channels=[...])")
        if len(names) != C:
            raise ValueError(f"{len(names)} channel names for {C} planes")
        items = list(zip(names, arr))
    if not items:
        raise ValueError("write_exr: no channels to write")
    if len({n for n, _ in items}) != len(items):
        raise ValueError(f"duplicate channel names: {[n for n, _ in items]}")
    planes: dict[str, np.ndarray] = {}
    shape = None
    for name, plane in items:
        if not isinstance(name, str) or not name:
            raise TypeError(f"channel names must be non-empty strings, got {name!r}")
        a = plane.detach().cpu().numpy() if isinstance(plane, torch.Tensor) else np.asarray(plane)
        if a.ndim != 2:
            raise ValueError(f"channel {name!r} must be 2-D (H, W), got shape {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"channel {name!r} has shape {a.shape}, others {shape}")
        if a.dtype == np.float64:
            a = a.astype(np.float32)
        if a.dtype not in (np.float16, np.float32):
            raise TypeError(f"channel {name!r}: EXR planes must be float16/float32, got {a.dtype}")
        if half is True:
            a = a.astype(np.float16)
        elif half is False:
            a = a.astype(np.float32)
        # OpenEXR silently writes garbage for strided views: always hand it a contiguous copy.
        planes[name] = np.ascontiguousarray(a)
    header = {"compression": comp, "type": OpenEXR.scanlineimage}
    with atomic_path(path, suffix=".exr") as tmp:
        OpenEXR.File(header, planes).write(tmp)


# --------------------------------------------------------------------------- PNG / JPEG
def read_image(path: PathLike | BinaryIO, mode: str | None = "RGB") -> torch.Tensor:
    """Read a PNG/JPEG/TIFF/... image as a ``(C, H, W)`` uint8 (or uint16 for 16-bit PNG) tensor.

    Parameters
    ----------
    path : str, os.PathLike or binary file object
        The image.
    mode : str or None
        PIL mode to convert to ("RGB", "L", ...); ``"auto"``: "L" for greyscale files, "RGB"
        for all others (palette, CMYK, YCbCr, alpha dropped); None keeps the file's own
        (16-bit kept). JPEG colour handling (YCbCr, CMYK) is PIL's: the result is RGB order.

    Shape:
        output ``(C, H, W)``.

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "a.png")
    >>> write_image(p, torch.full((3, 2, 2), 7, dtype=torch.uint8))
    >>> read_image(p)[:, 0, 0].tolist()
    [7, 7, 7]
    """
    name = path if isinstance(path, (str, os.PathLike)) else getattr(path, "name", "<stream>")
    try:
        with Image.open(path) as im:
            im.load()
            if mode == "auto":
                mode = "L" if im.mode in ("1", "L", "LA") else "RGB"
            if mode is not None and im.mode != mode:
                if mode == "RGB" and im.mode in ("I;16", "I;16B", "I"):
                    a = np.asarray(im, dtype=np.uint16)
                    return torch.from_numpy(np.array(np.repeat(a[None], 3, 0), order="C", copy=True))
                im = im.convert(mode)
            a = np.asarray(im)
    except (OSError, SyntaxError, ValueError) as e:  # PIL's errors for unreadable images
        raise ValueError(f"cannot read image {os.fspath(name) if not isinstance(name, str) else name}: {e}") from e
    if a.dtype == np.int32:
        a = a.astype(np.uint16)
    if a.ndim == 2:
        a = a[:, :, None]
    # A real copy: PIL's buffer is read-only, and torch must own writable memory.
    return torch.from_numpy(np.array(a.transpose(2, 0, 1), order="C", copy=True))


def write_image(path: PathLike, image: torch.Tensor | np.ndarray, *, quality: int = 95) -> None:
    """Write a ``(C, H, W)`` uint8 image (C = 1, 3 or 4; uint16 C = 1 for PNG) atomically.

    The format comes from the file extension (``.png``, ``.jpg``, ...); ``quality`` is the
    JPEG quality.

    Shape:
        image ``(C, H, W)`` or ``(H, W)``.

    Example
    -------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "a.jpg")
    >>> write_image(p, torch.zeros(3, 8, 8, dtype=torch.uint8))
    >>> read_image(p).shape
    torch.Size([3, 8, 8])
    """
    a = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[0] not in (1, 3, 4):
        raise ValueError(f"image must have shape (C, H, W) with C in 1, 3, 4; got {a.shape}")
    if a.dtype == np.uint16:
        if a.shape[0] != 1:
            raise ValueError("16-bit images can only be written with one channel")
        im = Image.fromarray(np.ascontiguousarray(a[0]))
    elif a.dtype == np.uint8:
        hwc = np.ascontiguousarray(a.transpose(1, 2, 0))
        im = Image.fromarray(hwc[:, :, 0] if a.shape[0] == 1 else hwc)
    else:
        raise TypeError(f"image dtype must be uint8 (or uint16 greyscale), got {a.dtype}")
    ext = os.path.splitext(os.fspath(path))[1].lower()
    fmt = Image.registered_extensions().get(ext)
    if fmt is None:
        raise ValueError(f"unknown image extension {ext!r} in {os.fspath(path)}")
    kwargs: dict[str, Any] = {"quality": int(quality)} if fmt == "JPEG" else {}
    with atomic_open(path) as f:
        im.save(f, format=fmt, **kwargs)
