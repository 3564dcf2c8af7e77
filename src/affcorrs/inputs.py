"""The one gate for affcorrs' inputs: images, part masks, depth maps, and the one reader of files.

Every loader accepts a path (``str`` / :class:`pathlib.Path`), a :class:`PIL.Image.Image`
or a :class:`numpy.ndarray`, and either returns a clean array or raises
:class:`~affcorrs.errors.InputError` whose message names the input and the problem and
whose hint says how to fix it.

Conversion conventions (all logged):

* **Images** are returned as ``H x W x 3`` ``uint8`` RGB, with the EXIF orientation applied.

  - Grayscale (``1``, ``L``, ``I;16``, ``I``, ``F``) is replicated to three channels (info log).
  - 16-bit / 32-bit / float images are scaled to 8 bit *by the image's own maximum*
    (``round(v * 255 / max)``, negatives clipped to 0; an all-zero image stays black) with a
    warning, because their absolute range is unknown.
  - Transparency (``RGBA``, ``LA``, ``PA``, ``P`` with a transparency entry, ``H x W x 4``
    arrays) is **composited on white** (``rgb * a + 255 * (1 - a)``) with a warning when any
    pixel is not fully opaque; fully opaque alpha is dropped silently.  White is chosen
    because transparent cut-outs of objects are usually shown on white and because black
    would blend into dark object parts.
  - ``CMYK`` / ``YCbCr`` / ``LAB`` / ``HSV`` are converted to RGB by PIL (info log).
  - Arrays: ``uint8`` is taken as is; ``uint16`` follows the 16-bit rule; other integer
    dtypes must lie in ``[0, 255]``; float arrays must be finite and in ``[0, 1]`` and are
    mapped with ``round(v * 255)``; ``H x W`` and ``H x W x 1`` are grayscale,
    ``H x W x 4`` is RGBA.  Anything else is refused, naming the shape / dtype.

* **Masks** are returned as ``H x W`` ``bool``; see :func:`load_mask` for the rules.

* **Depth** is returned as ``H x W`` ``float32`` metres, converted once (integer depth times the
  camera's ``depth_scale``, float depth as metres); see :func:`load_depth`.

The writers (atomic files and folders) are :mod:`affcorrs.outputs`.
"""

from __future__ import annotations

import contextlib
import io as _io
import logging
import os
import stat
import struct
import threading
import warnings
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Union

import numpy as np
from PIL import Image, ImageFile, ImageOps, UnidentifiedImageError

from affcorrs.errors import InputError

logger = logging.getLogger(__name__)

__all__ = [
    "MAX_FILE_BYTES",
    "MAX_JSON_BYTES",
    "MAX_PIXELS",
    "ImageSource",
    "check_inside",
    "decode_image_bytes",
    "read_file",
    "load_image",
    "load_mask",
    "load_depth",
    "depth_units",
    "DEFAULT_DEPTH_SCALE",
    "DepthSource",
    "PLAUSIBLE_DEPTH_M",
]

#: Default upper limit on ``width * height`` of any loaded image / mask / depth map.
MAX_PIXELS: int = 40_000_000
#: Default upper limit on the size of any file read (:func:`read_file`), checked before reading.
MAX_FILE_BYTES: int = 256 * 2**20
#: Upper limit on the size of a JSON file read (support.json, camera.json, configs).
MAX_JSON_BYTES: int = 4 * 2**20

ImageSource = Union[str, os.PathLike, Image.Image, np.ndarray]
#: What a depth argument may be (:func:`load_depth`): a 16-bit PNG path (millimetres, or units of
#: the camera's ``depth_scale``), a float ``.npy`` / TIFF path (metres), a PIL image or an ``(H, W)``
#: array (integers: raw units; floats: metres).
DepthSource = ImageSource
#: Metres per unit of an integer depth image when no camera says otherwise: a 16-bit PNG in millimetres.
DEFAULT_DEPTH_SCALE: float = 0.001
#: The median valid depth (metres) a depth map must have: outside it, its units are wrong.
PLAUSIBLE_DEPTH_M: tuple[float, float] = (0.1, 10.0)
#: An integer depth map of more than this many valid pixels ...
_DEPTH_LEVELS_MIN_PIXELS = 1000
#: ... needs at least this many distinct valid values: a sensor's or a renderer's depth has
#: hundreds, depth in metres saved as integers (0 and 1) has one.
_DEPTH_MIN_LEVELS = 2

#: Fraction of pixels that must be near 0 or near the maximum for a mask to count as a
#: JPEG-compressed binary mask (and be thresholded rather than refused).
_NEAR_BINARY_FRACTION = 0.98
#: "Near" tolerance, as a fraction of the mask's full scale (32 grey levels out of 255).
_NEAR_BINARY_TOL = 32.0 / 255.0

_PIL_ERRORS: tuple[type[BaseException], ...] = (
    OSError,
    SyntaxError,
    ValueError,
    EOFError,
    zlib.error,
    struct.error,
    Image.DecompressionBombError,
)
_pil_lock = threading.Lock()


# --------------------------------------------------------------------------- helpers


def _describe(name: str, src: Any) -> str:
    """Human label for an input, e.g. ``"part mask 'grasp' (handle.png)"``."""
    if isinstance(src, (str, os.PathLike)):
        return f"{name} ({Path(src).name})"
    return name


def _size_str(h: int, w: int) -> str:
    return f"{w}x{h} px (width x height)"


@contextlib.contextmanager
def _strict_pil() -> Iterator[None]:
    """Make PIL refuse truncated files and leave bomb checks to us for the duration."""
    with _pil_lock:
        old = ImageFile.LOAD_TRUNCATED_IMAGES
        ImageFile.LOAD_TRUNCATED_IMAGES = False
        try:
            with warnings.catch_warnings():
                # We check the pixel count ourselves; PIL's warning would only be noise.
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                yield
        finally:
            ImageFile.LOAD_TRUNCATED_IMAGES = old


def _check_pixels(label: str, h: int, w: int, max_pixels: int) -> None:
    if h <= 0 or w <= 0:
        raise InputError(
            f"{label} has no pixels ({_size_str(h, w)})",
            "pass a non-empty image",
        )
    if h * w > max_pixels:
        raise InputError(
            f"{label} is {_size_str(h, w)} = {h * w:,} pixels, over the limit of {max_pixels:,}",
            "downscale the image first, or raise max_pixels if you really need it",
        )


def _regular_file_bytes(path: Path, label: str, max_bytes: int, confined: bool) -> bytes:
    """Open ``path`` without blocking (a FIFO must not hang us), insist on a regular file
    (and, when ``confined``, no symbolic link as its last component and a single hard link),
    check its size before reading and read at most ``max_bytes``."""
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    if confined:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise InputError(f"{label}: file not found: {path}", "check the path and its spelling") from None
    except IsADirectoryError:
        raise InputError(f"{label}: {path} is a directory, not a file", "pass the path of a file") from None
    except PermissionError:
        raise InputError(f"{label}: permission denied reading {path}", "check the file's permissions") from None
    except OSError as exc:
        if confined and path.is_symlink():
            raise InputError(f"{label}: {path} is a symbolic link", _LINK_HINT) from None
        raise InputError(
            f"{label}: cannot open {path} ({exc.strerror or exc})", "check the path and its permissions"
        ) from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"{label}: {path} is a directory, not a file", "pass the path of a file")
        if not stat.S_ISREG(st.st_mode):
            kind = (
                "a FIFO (named pipe)"
                if stat.S_ISFIFO(st.st_mode)
                else "a device"
                if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                else "a socket"
                if stat.S_ISSOCK(st.st_mode)
                else "not a regular file"
            )
            raise InputError(
                f"{label}: {path} is {kind}, not a regular file", "pass a regular file (copy the data into one first)"
            )
        if confined and st.st_nlink > 1:
            raise InputError(f"{label}: {path} is a hard link ({st.st_nlink} names for one file)", _LINK_HINT)
        if st.st_size > max_bytes:
            raise InputError(
                f"{label}: {path} is {st.st_size:,} bytes, over the limit of {max_bytes:,}",
                "pass a smaller file (downscale or re-compress the image)",
            )
        chunks, size = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
            if size > max_bytes:  # the file grew while we read it
                raise InputError(
                    f"{label}: {path} is over the limit of {max_bytes:,} bytes",
                    "pass a smaller file that is not being written to",
                )
        return b"".join(chunks)
    except OSError as exc:
        raise InputError(
            f"{label}: cannot read {path} ({exc.strerror or exc})",
            "check the file is readable (not a broken disk or a stale network mount)",
        ) from None
    finally:
        os.close(fd)


_LINK_HINT = (
    "files inside an imported folder must be plain files in that folder: copy the file in instead of linking it"
)


def check_inside(path: str | os.PathLike, root: str | os.PathLike, label: str) -> None:
    """Refuse ``path`` unless it lies inside ``root`` with no symbolic link between them."""
    root_abs = os.path.abspath(root)
    p_abs = os.path.abspath(path)
    rel = os.path.relpath(p_abs, root_abs)
    if rel == os.curdir or rel == os.pardir or rel.startswith(os.pardir + os.sep) or os.path.isabs(rel):
        raise InputError(f"{label}: {path} lies outside {root}", _LINK_HINT)
    real_parent = os.path.realpath(os.path.dirname(p_abs))
    expected_parent = os.path.join(os.path.realpath(root_abs), os.path.dirname(rel))
    if os.path.normpath(real_parent) != os.path.normpath(expected_parent):
        raise InputError(
            f"{label}: {path} is reached through a symbolic link (it resolves to {real_parent})", _LINK_HINT
        )


def read_file(
    path: str | os.PathLike,
    name: str = "file",
    *,
    max_bytes: int = MAX_FILE_BYTES,
    root: str | os.PathLike | None = None,
    timeout: float | None = None,
) -> bytes:
    """The one reader of files that come from outside: every loader of images, masks, depth,
    cameras, configs, library entries and imports reads its bytes here.

    A file is read only when it is a regular file (never a FIFO, device or socket: the open
    does not block) of at most ``max_bytes`` bytes (checked on its size before reading).

    Args:
        path: the file.
        name: how to refer to it in messages.
        max_bytes: the largest file accepted.
        root: when given, ``path`` must lie inside this folder, reached without any symbolic
            link (its own name included) and with a single hard link: an imported folder
            never makes us read a file from elsewhere.
        timeout: seconds; a file not read by then raises InputError (the read runs on a
            helper thread, which is left behind if the file system never answers).

    Returns:
        The file's bytes.

    Raises:
        InputError: missing, not a regular file, too large, a link out of ``root``,
            unreadable, or not read within ``timeout``.
    """
    p = Path(path)
    label = name
    if root is not None:
        check_inside(p, root, label)
    if timeout is None:
        return _regular_file_bytes(p, label, max_bytes, root is not None)
    box: dict[str, Any] = {}

    def work() -> None:
        try:
            box["data"] = _regular_file_bytes(p, label, max_bytes, root is not None)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            box["error"] = exc

    t = threading.Thread(target=work, name="affcorrs-read", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        raise InputError(
            f"{label}: {p} could not be read within {timeout:g} s",
            "check the file is on a working disk or mount (a stale network share hangs reads)",
        )
    if "error" in box:
        raise box["error"]
    return box["data"]


def decode_image_bytes(data: bytes, label: str, max_pixels: int = MAX_PIXELS) -> Image.Image:
    """The one image decoder: a decoded PIL image of ``data``, its pixel count read from the
    header and checked against ``max_pixels`` before any pixel is decoded.

    Raises:
        InputError: not an image, too many pixels, truncated or corrupt.
    """
    try:
        with _strict_pil():
            try:
                img = Image.open(_io.BytesIO(data))
            except UnidentifiedImageError:
                raise InputError(
                    f"{label} is not a readable image file",
                    "use a PNG or JPEG image (check the file is not empty, text, or "
                    "a different format with an image extension)",
                ) from None
            w, h = img.size
            _check_pixels(label, h, w, max_pixels)  # header size, before decoding
            if img.format == "PNG":
                img.verify()  # chunk CRCs and IEND; the object is unusable afterwards
                img = Image.open(_io.BytesIO(data))
            img.load()
    except InputError:
        raise
    except Image.DecompressionBombError as exc:
        raise InputError(
            f"{label} is too large to decode safely ({exc}); the limit is {max_pixels:,} pixels",
            "downscale the image first",
        ) from None
    except _PIL_ERRORS as exc:
        raise InputError(
            f"{label} is truncated or corrupt ({exc})",
            "re-export or re-download the file",
        ) from None
    return img


def _open_path(src: str | os.PathLike, label: str, max_pixels: int, timeout: float | None = None) -> Image.Image:
    """Read (:func:`read_file`) and decode (:func:`decode_image_bytes`) an image file."""
    path = Path(src)
    return decode_image_bytes(read_file(path, label, timeout=timeout), f"{label}: {path}", max_pixels)


def _decode_pil(img: Image.Image, label: str, max_pixels: int) -> Image.Image:
    """Make sure an in-memory PIL image is decoded and within the pixel limit."""
    w, h = img.size
    _check_pixels(label, h, w, max_pixels)
    try:
        with _strict_pil():
            img.load()
    except _PIL_ERRORS as exc:
        raise InputError(
            f"{label}: the PIL image cannot be decoded ({exc})",
            "re-open the source file; it may be truncated or corrupt",
        ) from None
    return img


def _exif_transpose(img: Image.Image, label: str) -> Image.Image:
    try:
        out = ImageOps.exif_transpose(img)
    except Exception as exc:  # malformed EXIF must not make an image unusable
        logger.warning("%s: could not apply EXIF orientation (%s); using pixels as stored", label, exc)
        return img
    return img if out is None else out


def _scale_by_max(arr: np.ndarray) -> np.ndarray:
    """Scale a non-negative numeric array to uint8 by its own maximum (0 stays 0)."""
    a = np.clip(arr.astype(np.float64), 0.0, None)
    peak = float(a.max()) if a.size else 0.0
    if peak <= 0.0:
        return np.zeros(a.shape, dtype=np.uint8)
    return np.floor(a * (255.0 / peak) + 0.5).astype(np.uint8)


def _composite_white(rgb: np.ndarray, alpha: np.ndarray, label: str) -> np.ndarray:
    """Composite ``H x W x 3`` uint8 ``rgb`` with ``H x W`` uint8 ``alpha`` on white."""
    if alpha.min() == 255:
        return rgb
    n = int(np.count_nonzero(alpha < 255))
    logger.warning(
        "%s has transparency (%d of %d pixels not opaque); composited on white",
        label,
        n,
        alpha.size,
    )
    a = alpha.astype(np.float32)[..., None] / 255.0
    out = rgb.astype(np.float32) * a + 255.0 * (1.0 - a)
    return np.floor(out + 0.5).astype(np.uint8)


def _gray_to_rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[..., None], 3, axis=2)


def _pil_to_rgb(img: Image.Image, label: str) -> np.ndarray:
    """Convert a decoded PIL image of any mode to ``H x W x 3`` uint8 RGB."""
    mode = img.mode
    if mode == "RGB":
        return np.asarray(img, dtype=np.uint8)
    if mode in ("1", "L"):
        logger.info("%s is grayscale (mode %s); converted to RGB", label, mode)
        return _gray_to_rgb(np.asarray(img.convert("L"), dtype=np.uint8))
    if mode.startswith("I") or mode == "F":
        logger.warning(
            "%s is a %s image (mode %s); scaled to 8 bit by its maximum and converted to RGB",
            label,
            "float" if mode == "F" else "16/32-bit",
            mode,
        )
        arr = np.asarray(img)
        if arr.ndim == 3:  # e.g. I;16 RGB variants (rare)
            return _scale_by_max(arr[..., :3])
        return _gray_to_rgb(_scale_by_max(arr))
    if mode == "P":
        if "transparency" in img.info:
            img = img.convert("RGBA")
            mode = "RGBA"
        else:
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    if mode == "PA":
        img, mode = img.convert("RGBA"), "RGBA"
    if mode in ("LA", "La"):
        arr = np.asarray(img.convert("LA"), dtype=np.uint8)
        logger.info("%s is grayscale (mode %s); converted to RGB", label, mode)
        return _composite_white(_gray_to_rgb(arr[..., 0]), arr[..., 1], label)
    if mode in ("RGBA", "RGBa"):
        arr = np.asarray(img.convert("RGBA"), dtype=np.uint8)
        return _composite_white(np.ascontiguousarray(arr[..., :3]), arr[..., 3], label)
    logger.info("%s has mode %s; converted to RGB", label, mode)
    try:
        return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except (ValueError, OSError) as exc:
        raise InputError(
            f"{label} has unsupported image mode {mode!r} ({exc})", "convert it to an 8-bit RGB PNG or JPEG"
        ) from None


def _array_to_rgb(arr: np.ndarray, label: str, max_pixels: int) -> np.ndarray:
    """Convert a user array to ``H x W x 3`` uint8 RGB following the module rules."""
    shape = tuple(arr.shape)
    hint_shape = "pass an H x W x 3 uint8 RGB array (H x W grayscale and H x W x 4 RGBA also work)"
    if arr.ndim == 3 and arr.shape[0] in (1, 3, 4) and arr.shape[2] not in (1, 3, 4):
        raise InputError(
            f"{label} has shape {shape}, which looks channels-first",
            "transpose it to H x W x C, e.g. arr.transpose(1, 2, 0)",
        )
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (1, 3, 4)):
        raise InputError(f"{label} has shape {shape}; expected H x W, H x W x 3 or H x W x 4", hint_shape)
    h, w = shape[:2]
    _check_pixels(label, h, w, max_pixels)

    dt = arr.dtype
    if dt == np.uint8:
        a8 = arr
    elif dt == np.bool_:
        raise InputError(
            f"{label} is a boolean array of shape {shape}, not an image",
            "did you pass a mask as the image? " + hint_shape,
        )
    elif dt == np.uint16:
        logger.warning("%s is a uint16 array; scaled to 8 bit by its maximum", label)
        a8 = _scale_by_max(arr)
    elif np.issubdtype(dt, np.integer):
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > 255:
            raise InputError(
                f"{label} is a {dt} array of shape {shape} with values in [{lo}, {hi}], outside [0, 255]",
                "convert it to uint8 (0..255) or to float in [0, 1]",
            )
        a8 = arr.astype(np.uint8)
    elif np.issubdtype(dt, np.floating):
        if not np.all(np.isfinite(arr)):
            raise InputError(
                f"{label} (float array of shape {shape}) contains NaN or inf",
                "replace non-finite values before passing the image",
            )
        flo, fhi = float(arr.min()), float(arr.max())
        if flo < 0.0 or fhi > 1.0:
            raise InputError(
                f"{label} is a float array of shape {shape} with values in "
                f"[{flo:.4g}, {fhi:.4g}]; float images must lie in [0, 1]",
                "divide by 255 (if it holds 0..255 values) or convert it to uint8",
            )
        a8 = np.floor(arr.astype(np.float64) * 255.0 + 0.5).astype(np.uint8)
    else:
        raise InputError(f"{label} has unsupported dtype {dt} (shape {shape})", hint_shape)

    if a8.ndim == 2 or a8.shape[2] == 1:
        logger.info("%s is grayscale (shape %s); converted to RGB", label, shape)
        return _gray_to_rgb(a8.reshape(h, w))
    if a8.shape[2] == 4:
        return _composite_white(np.ascontiguousarray(a8[..., :3]), a8[..., 3], label)
    return np.array(a8, dtype=np.uint8, order="C", copy=True)


# --------------------------------------------------------------------------- images


def load_image(
    src: ImageSource, name: str = "image", max_pixels: int = MAX_PIXELS, read_timeout: float | None = None
) -> np.ndarray:
    """Load an image as ``H x W x 3`` ``uint8`` RGB.

    Args:
        src: a file path, a :class:`PIL.Image.Image`, or an array (``H x W x 3`` uint8;
            ``H x W`` / ``H x W x 1`` grayscale, ``H x W x 4`` RGBA, ``uint16`` and float
            in ``[0, 1]`` are converted — see the module docstring).
        name: how to refer to the input in messages, e.g. ``"support image"``.
        max_pixels: refuse images with more than this many pixels (checked on the file
            header, before decoding).  PIL's own decompression-bomb guard
            (``2 * Image.MAX_IMAGE_PIXELS``, ~179 M by default) still applies above that.
        read_timeout: seconds to wait for a file's bytes (:func:`read_file`); None waits.

    Returns:
        ``H x W x 3`` ``uint8`` C-contiguous array (a new array, never a view of ``src``).

    Raises:
        InputError: missing / unreadable / truncated file, too many pixels, bad array.
    """
    label = _describe(name, src)
    if isinstance(src, np.ndarray):
        return _array_to_rgb(src, label, max_pixels)
    if isinstance(src, Image.Image):
        img = _decode_pil(src, label, max_pixels)
    elif isinstance(src, (str, os.PathLike)):
        img = _open_path(src, label, max_pixels, read_timeout)
    else:
        raise InputError(
            f"{label} has unsupported type {type(src).__name__}", "pass a file path, a PIL image or a numpy array"
        )
    img = _exif_transpose(img, label)
    rgb = _pil_to_rgb(img, label)
    return np.array(rgb, dtype=np.uint8, order="C", copy=True)


# --------------------------------------------------------------------------- masks


def _pil_mask_array(img: Image.Image, label: str) -> np.ndarray:
    """Raw mask values of a PIL image: ``H x W`` or ``H x W x C`` (alpha dropped / used)."""
    mode = img.mode
    if mode == "1":
        return np.asarray(img, dtype=bool)
    if mode == "P":
        # Palette masks are label maps: use the indices, not the palette colours.
        return np.asarray(img)
    if mode == "PA":
        img, mode = img.convert("LA"), "LA"
    if mode in ("LA", "La", "RGBA", "RGBa"):
        arr = np.asarray(img.convert("LA" if mode.startswith("L") else "RGBA"))
        return _drop_alpha(arr, label)
    if mode not in ("L", "RGB", "F") and not mode.startswith("I"):
        img = img.convert("RGB")
    return np.asarray(img)


def _drop_alpha(arr: np.ndarray, label: str) -> np.ndarray:
    """Drop the alpha channel of ``H x W x 2|4`` mask data, or use it if colour is flat."""
    colour, alpha = arr[..., :-1], arr[..., -1]
    if colour.min() == colour.max() and alpha.min() != alpha.max():
        logger.warning("%s: colour channels are constant; using the alpha channel as the mask", label)
        return alpha
    return colour


def _to_single_channel(arr: np.ndarray, label: str) -> np.ndarray:
    """``H x W x C`` -> ``H x W``: the first channel if all are equal, else the channel max."""
    if arr.ndim == 2:
        return arr
    if arr.shape[2] == 1:
        return arr[..., 0]
    first = arr[..., 0]
    if all(np.array_equal(first, arr[..., c]) for c in range(1, arr.shape[2])):
        return first
    logger.info("%s has %d differing channels; using the maximum over channels", label, arr.shape[2])
    return arr.max(axis=2)


def _binarize(values: np.ndarray, label: str) -> np.ndarray:
    """Turn ``H x W`` numeric / bool mask values into a bool mask (see :func:`load_mask`)."""
    if values.dtype == np.bool_:
        return values.copy()
    if not (np.issubdtype(values.dtype, np.integer) or np.issubdtype(values.dtype, np.floating)):
        raise InputError(
            f"{label} has unsupported dtype {values.dtype}", "pass a bool array or a 0/255 (or 0/1) uint8 image"
        )
    if np.issubdtype(values.dtype, np.floating) and not np.all(np.isfinite(values)):
        raise InputError(f"{label} contains NaN or inf", "pass a finite 0/1 mask")
    lo = values.min()
    if lo < 0:
        raise InputError(f"{label} has negative values (min {lo})", "pass a 0/1 or 0/255 mask")
    peak = values.max()
    if peak == 0:
        return np.zeros(values.shape, dtype=bool)
    nonzero = values != 0
    if np.all(values[nonzero] == peak):
        return nonzero  # exactly two levels: {0, v}, e.g. {0, 1} or {0, 255}
    tol = _NEAR_BINARY_TOL * float(peak)
    v = values.astype(np.float64)
    near = (v <= tol) | (v >= float(peak) - tol)
    frac = float(np.count_nonzero(near)) / near.size
    if frac >= _NEAR_BINARY_FRACTION:
        logger.warning(
            "%s is not strictly binary (%.1f%% of pixels near 0 or %s, e.g. JPEG artefacts); "
            "thresholded at half the maximum",
            label,
            100.0 * frac,
            peak,
        )
        return v > float(peak) / 2.0
    raise InputError(
        f"{label} looks like a grey-level image, not a binary mask (only {100.0 * frac:.1f}% "
        f"of pixels are near 0 or the maximum {peak})",
        "save the part mask as a black/white PNG (0 = background, 255 = part)",
    )


def _aspect_matches(h: int, w: int, eh: int, ew: int) -> bool:
    """Whether sizes ``(h, w)`` and ``(eh, ew)`` are one image at two scales: the larger scaled to
    the smaller's height has the smaller's width, and scaled to its width its height, each to the
    nearest pixel.  A size a few pixels off at the same scale is another aspect ratio."""
    (H, W), (sh, sw) = sorted([(h, w), (eh, ew)], key=lambda s: s[0] * s[1], reverse=True)
    return abs(W * sh / H - sw) <= 0.5 and abs(H * sw / W - sh) <= 0.5


def load_mask(
    src: ImageSource,
    shape: tuple[int, int],
    name: str = "mask",
    allow_full: bool = False,
) -> np.ndarray:
    """Load a binary part mask as ``H x W`` ``bool`` matching ``shape = (H, W)``.

    Rules, in order:

    1. **Channels.**  PIL ``1`` masks are bool; ``P`` masks use palette *indices*; alpha is
       dropped (``LA`` / ``RGBA`` / ``H x W x 2|4`` arrays), unless the colour channels are
       constant and alpha varies, in which case alpha is the mask (warning).  Remaining
       ``H x W x C`` data use the first channel if all channels are equal, else the
       maximum over channels.
    2. **Values.**  Values of exactly two levels ``{0, v}`` (``{0, 1}``, ``{0, 255}``, ...)
       and bool are taken as is (non-zero = part).  Otherwise, if at least 98% of pixels
       lie within ``32/255`` of the full scale of 0 or of the maximum (JPEG-compressed
       masks), the mask is thresholded at half the maximum with a warning; else it is
       refused as a grey-level image.
    3. **Size.**  A mask of another size is resized with nearest neighbour (warning) only
       when it is the image at another scale (the larger size scaled to the smaller's height
       gives its width, and to its width its height, to the nearest pixel); a mask of
       another aspect ratio, even one pixel off, is refused, naming both sizes.
    4. **Content.**  An empty mask is refused; a full mask (every pixel set) is refused
       unless ``allow_full``.

    Args:
        src: a file path, a PIL image, or an ``H x W`` / ``H x W x C`` array.
        shape: ``(H, W)`` of the image the mask belongs to.
        name: label for messages, e.g. ``"part mask 'grasp'"``.
        allow_full: accept a mask covering the whole image.

    Returns:
        ``H x W`` ``bool`` array.

    Raises:
        InputError: unreadable file, grey-level data, size mismatch, empty / full mask.
        ValueError: ``shape`` is not two positive ints (a programming error).
    """
    eh, ew = _check_shape_arg(shape)
    label = _describe(name, src)
    if isinstance(src, np.ndarray):
        raw = src
        if raw.ndim == 3 and raw.shape[2] in (2, 4):
            raw = _drop_alpha(raw, label)
        if raw.ndim not in (2, 3) or (raw.ndim == 3 and raw.shape[2] > 4) or 0 in raw.shape:
            raise InputError(
                f"{label} has shape {tuple(src.shape)}; expected H x W", "pass an H x W bool (or 0/255 uint8) array"
            )
    elif isinstance(src, Image.Image):
        raw = _pil_mask_array(_exif_transpose(_decode_pil(src, label, MAX_PIXELS), label), label)
    elif isinstance(src, (str, os.PathLike)):
        raw = _pil_mask_array(_exif_transpose(_open_path(src, label, MAX_PIXELS), label), label)
    else:
        raise InputError(
            f"{label} has unsupported type {type(src).__name__}", "pass a file path, a PIL image or a numpy array"
        )

    mask = _binarize(_to_single_channel(np.asarray(raw), label), label)

    h, w = mask.shape
    resized = False
    if (h, w) != (eh, ew):
        if not _aspect_matches(h, w, eh, ew):
            raise InputError(
                f"{label} is {_size_str(h, w)} but the image is {_size_str(eh, ew)}: another aspect ratio "
                f"({w / h:.4g} against {ew / eh:.4g}), so it cannot be resized without stretching",
                "save the mask at the image's size (same width and height), or draw it on the image itself",
            )
        logger.warning(
            "%s is %s but the image is %s; resized with nearest neighbour", label, _size_str(h, w), _size_str(eh, ew)
        )
        pil = Image.fromarray(mask.astype(np.uint8) * 255, mode="L")
        mask = np.asarray(pil.resize((ew, eh), Image.Resampling.NEAREST)) > 127
        resized = True

    if not mask.any():
        extra = " after resizing to the image size" if resized else ""
        raise InputError(f"{label} is empty{extra}: nothing to transfer", "mark the part with non-zero (white) pixels")
    if not allow_full and mask.all():
        raise InputError(
            f"{label} covers every pixel of the image",
            "a part mask must mark only the part (white) on a black background; check it is not inverted",
        )
    return np.ascontiguousarray(mask)


def _check_shape_arg(shape: Any) -> tuple[int, int]:
    try:
        eh, ew = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be (H, W), got {shape!r}") from None
    if eh <= 0 or ew <= 0:
        raise ValueError(f"shape must be two positive ints, got {shape!r}")
    return eh, ew


# --------------------------------------------------------------------------- depth


_DEPTH_HINT = "depth must be a 16-bit PNG in millimetres (or a float array / .npy in metres)"
_PLAUSIBLE_HINT = (
    "save depth in millimetres as a 16-bit PNG, or as float metres (.npy / float TIFF), or set the "
    "camera's depth_scale to the metres per unit of the depth image"
)


def load_depth(
    src: DepthSource,
    shape: tuple[int, int] | None,
    name: str = "depth",
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    max_pixels: int = MAX_PIXELS,
    read_timeout: float | None = None,
) -> np.ndarray:
    """Load a depth map as ``H x W`` ``float32`` metres (0 = missing): the package's one
    conversion of depth to metres.

    Accepted inputs and their units:

    * integer images (16-bit PNG, PIL mode ``I;16*``; 32-bit mode ``I``) and integer arrays
      of >= 16 bits (``uint16``, ``int32``, ...): raw units, times ``depth_scale`` (the
      camera's metres per unit, :attr:`affcorrs.camera.Camera.depth_scale`; the default
      0.001 reads millimetres);
    * float TIFF (mode ``F``), a ``.npy`` file of floats and float arrays: metres, taken as
      they are (``depth_scale`` is not applied), so metres loaded again stay the same.

    Refused: 8-bit images / arrays (they cannot hold metric depth), negative values, all-zero
    maps, and implausible depth, the sign of a unit mistake: a median valid depth outside
    0.1-10 m, or an integer map of more than 1000 valid pixels holding a single valid value
    (depth in metres saved as integers: 0 and 1).  Non-finite values become 0 with a warning.

    Args:
        src: path (PNG / TIFF / ``.npy``), PIL image, or ``H x W`` (or ``H x W x 1``) array.
        shape: expected ``(H, W)``; ``None`` skips the check.  A mismatch is refused.
        name: label for messages.
        depth_scale: metres per unit of an integer depth (finite, > 0).
        max_pixels: the largest ``H * W`` accepted (read from the header before decoding).
        read_timeout: seconds to wait for a file's bytes (:func:`read_file`); None waits.

    Returns:
        ``H x W`` ``float32`` depth in metres.

    Raises:
        InputError: see above.
    """
    label = _describe(name, src)
    if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float, np.integer, np.floating)):
        raise InputError(f"{label}: depth_scale {depth_scale!r} is not a number", "set the camera's depth_scale")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"{label}: depth_scale must be a finite number > 0, got {depth_scale}", _PLAUSIBLE_HINT)
    if isinstance(src, (str, os.PathLike)) and Path(src).suffix.lower() == ".npy":
        arr = _npy_from_bytes(read_file(src, label, timeout=read_timeout), f"{label}: {Path(src)}", max_pixels)
    elif isinstance(src, np.ndarray):
        arr = src
    elif isinstance(src, (Image.Image, str, os.PathLike)):
        img = (
            _decode_pil(src, label, max_pixels)
            if isinstance(src, Image.Image)
            else _open_path(src, label, max_pixels, read_timeout)
        )
        mode = img.mode
        if mode.startswith("I;16") or mode == "I":
            arr = np.asarray(img)
            arr = arr.astype(np.int64) if arr.dtype.kind in "iu" else arr
        elif mode == "F":
            arr = np.asarray(img, dtype=np.float32)
        else:
            raise InputError(f"{label} is an 8-bit image (mode {mode}), not a depth map", _DEPTH_HINT)
    else:
        raise InputError(
            f"{label} has unsupported type {type(src).__name__}", "pass a file path, a PIL image or a numpy array"
        )
    out = _depth_from_array(arr, label, float(depth_scale))

    h, w = out.shape
    if shape is not None:
        eh, ew = _check_shape_arg(shape)
        if (h, w) != (eh, ew):
            raise InputError(
                f"{label} is {_size_str(h, w)} but the image is {_size_str(eh, ew)}",
                "the depth map must be registered to the RGB image at the same size",
            )
    return out


def depth_units(depth_m: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """``(H, W)`` metres -> ``(H, W)`` ``uint16`` units of ``depth_scale`` (millimetres by default),
    to save as a 16-bit PNG: the inverse of :func:`load_depth`'s conversion.  Invalid depth (0,
    NaN, negative) becomes 0; depth beyond 65535 units is clipped to 65535."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a finite number > 0, got {depth_scale}")
    z = np.asarray(depth_m, np.float64)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return np.clip(np.rint(z / depth_scale), 0, 65535).astype(np.uint16)


def _npy_from_bytes(data: bytes, label: str, max_items: int) -> np.ndarray:
    """A ``.npy`` array from its bytes: the header's shape and dtype are checked (no object
    dtype, at most ``max_items`` values, the data's length matching) before the array is made."""
    buf = _io.BytesIO(data)
    hint = "save it with numpy.save (a plain numeric array)"
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buf)
        else:
            raise ValueError(f"unknown .npy version {version}")
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:
        raise InputError(f"{label} is not a readable .npy array ({exc})", hint) from None
    if dtype.hasobject or dtype.kind not in "biuf":
        raise InputError(f"{label} holds {dtype} values, not numbers", hint)
    count = 1
    for d in shape:
        count *= int(d)
    if count > max_items:
        raise InputError(
            f"{label} has shape {tuple(shape)} = {count:,} values, over the limit of {max_items:,}",
            "downscale the depth map first",
        )
    if len(data) - buf.tell() != count * dtype.itemsize:
        raise InputError(
            f"{label} is truncated or corrupt (shape {tuple(shape)} needs {count * dtype.itemsize:,} "
            f"bytes of data, the file has {len(data) - buf.tell():,})",
            hint,
        )
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=buf.tell())
    return arr.reshape(shape, order="F" if fortran else "C").copy()


def _depth_from_array(arr: np.ndarray, label: str, depth_scale: float) -> np.ndarray:
    """Validate a depth array and convert it to float32 metres (ints: units x ``depth_scale``;
    floats: metres), refusing implausible depth (:func:`load_depth`)."""
    shape = tuple(arr.shape)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2 or 0 in arr.shape:
        raise InputError(f"{label} has shape {shape}; expected H x W", _DEPTH_HINT)
    dt = arr.dtype
    if dt == np.bool_ or (np.issubdtype(dt, np.integer) and dt.itemsize == 1):
        raise InputError(f"{label} is an 8-bit ({dt}) array, not a depth map", _DEPTH_HINT)
    if np.issubdtype(dt, np.integer):
        if int(arr.min()) < 0:
            raise InputError(f"{label} has negative values (min {int(arr.min())})", _DEPTH_HINT)
        out = (arr.astype(np.float64) * depth_scale).astype(np.float32)
        unit = f" (raw units x depth_scale {depth_scale:g} m)"
    elif np.issubdtype(dt, np.floating):
        out = arr.astype(np.float32, copy=True)
        bad = ~np.isfinite(out)
        if bad.any():
            logger.warning("%s: %d non-finite values set to 0 (missing depth)", label, int(bad.sum()))
            out[bad] = 0.0
        if float(out.min()) < 0.0:
            raise InputError(
                f"{label} has negative depth (min {float(out.min()):.4g} m)",
                "depth must be non-negative metres (0 = missing)",
            )
        unit = " (float depth is read as metres)"
    else:
        raise InputError(f"{label} has unsupported dtype {dt}", _DEPTH_HINT)
    valid = out[out > 0]
    if not valid.size:
        raise InputError(f"{label} is all zero (no valid depth)", "check the depth file")
    med = float(np.median(valid))
    lo, hi = PLAUSIBLE_DEPTH_M
    if not lo <= med <= hi:
        raise InputError(
            f"{label}: the median valid depth is {med:.4g} m{unit}, outside the plausible {lo:g}-{hi:g} m",
            _PLAUSIBLE_HINT,
        )
    if np.issubdtype(dt, np.integer):
        _check_levels(arr, label, med)
    return np.ascontiguousarray(out)


def _check_levels(arr: np.ndarray, label: str, median_m: float) -> None:
    """Refuse an integer depth map of many valid pixels holding fewer than
    ``_DEPTH_MIN_LEVELS`` distinct valid values (depth in whole metres): linear time, no sort."""
    v = arr[arr > 0]
    if v.size <= _DEPTH_LEVELS_MIN_PIXELS:
        return
    levels: list[int] = []
    for _ in range(_DEPTH_MIN_LEVELS):
        if not v.size:
            shown = ", ".join(str(int(x)) for x in levels)
            raise InputError(
                f"{label} has only {len(levels)} distinct valid value{'s' if len(levels) > 1 else ''} ({shown}) "
                f"over {int((arr > 0).sum())} valid pixels (median {median_m:.4g} m): not a depth map "
                "(depth saved in whole metres?)",
                _PLAUSIBLE_HINT,
            )
        levels.append(int(v[0]))
        v = v[v != v[0]]
