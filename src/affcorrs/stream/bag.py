"""rosbag2 in and out (sqlite3 or MCAP, through ``rosbags``): the frames of an RGB-D bag, paired
colour to depth, and the writer of the output bag.

Reading takes two passes. The first (:func:`index_bag`) reads only the message headers (stamp,
frame_id, size, encoding: parsed from the CDR bytes, no pixel decoded) and every CameraInfo,
checks the topics, encodings and sizes before any model loads, and pairs each colour frame with
the depth frame nearest in ``header.stamp`` within a tolerance. The second
(:func:`iter_frames`) decodes the wanted frames as the bag delivers them, holding a message only
until its pair has come.
"""

from __future__ import annotations

import bisect
import hashlib
import logging
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .messages import (
    COLOUR_ENCODINGS,
    DEPTH_ENCODINGS,
    MSG_CAMERA_INFO,
    MSG_IMAGE,
    Stamp,
    camera_from_info,
    decode_colour,
    decode_depth,
    typestore,
)

log = logging.getLogger(__name__)

__all__ = ["BagIndex", "Frame", "FrameRef", "Topics", "bag_storage", "index_bag", "iter_frames", "write_bag"]

_TRUNCATED_FIX = (
    "the bag is truncated or damaged: re-record or copy it again (`ros2 bag reindex` rebuilds a folder's metadata.yaml)"
)


@dataclass(frozen=True)
class Topics:
    """The input topics: colour ``image``, registered ``depth``, ``camera_info``."""

    image: str
    depth: str
    camera_info: str

    def __post_init__(self) -> None:
        if len({self.image, self.depth, self.camera_info}) < 3:
            raise InputError(
                f"--image-topic {self.image}, --depth-topic {self.depth} and --camera-info-topic "
                f"{self.camera_info} must be three different topics",
                "give each its own topic (`ros2 bag info BAG` lists them)",
            )

    def flags(self) -> dict[str, str]:
        return {self.image: "--image-topic", self.depth: "--depth-topic", self.camera_info: "--camera-info-topic"}


@dataclass(frozen=True)
class FrameRef:
    """A colour frame: its ``index`` in the colour topic, header ``stamp``, bag time ``bag_ns``, and
    its depth frame (``depth_index``, ``dt`` seconds colour minus depth; None: no depth within
    the tolerance)."""

    index: int
    stamp: Stamp
    bag_ns: int
    depth_index: int | None
    dt: float | None


@dataclass
class BagIndex:
    """:func:`index_bag`'s result: every colour frame, the CameraInfos ``(stamp ns, message)``,
    the storage (``sqlite3`` / ``mcap``), the size of the frames and the bag's fingerprint."""

    frames: list[FrameRef]
    infos: list[tuple[int, Any]]
    storage: str
    shape: tuple[int, int]
    n_depth: int
    fingerprint: str

    @property
    def unpaired(self) -> list[FrameRef]:
        return [f for f in self.frames if f.depth_index is None]

    def camera(self, stamp_ns: int, depth_scale: float | None, topic: str) -> Camera:
        """The camera of the CameraInfo nearest in stamp."""
        stamps = [s for s, _ in self.infos]
        i = bisect.bisect_left(stamps, stamp_ns)
        near = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - stamp_ns))
        return camera_from_info(self.infos[near][1], topic, depth_scale)


@dataclass
class Frame:
    """A decoded frame: ``rgb`` ``(H, W, 3)`` uint8, raw ``depth`` ``(H, W)`` (uint16 with
    ``depth_scale`` metres per unit, or float32 metres when it is None) and its ``camera``."""

    ref: FrameRef
    rgb: np.ndarray
    depth: np.ndarray
    depth_scale: float | None
    camera: Camera


@contextmanager
def _reader(path: Path) -> Iterator[Any]:
    """An open rosbags Reader; a missing, damaged or truncated bag is an InputError naming it."""
    try:
        from rosbags.rosbag2 import Reader
    except ImportError:
        typestore()  # raises the install line
        raise
    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError:
        raise InputError(
            f"bag {path}: not a rosbag2 folder (no metadata.yaml) nor a .db3 / .mcap file",
            "give --bag the folder `ros2 bag record` wrote",
        ) from None
    except Exception as exc:  # rosbags' ReaderError and what its storages raise on a bad file
        raise InputError(f"bag {path}: cannot be read ({type(exc).__name__}: {exc})", _TRUNCATED_FIX) from None
    try:
        yield reader
    finally:
        reader.close()


def bag_storage(path: str | Path) -> str:
    """``sqlite3`` or ``mcap``: the storage of a rosbag2 folder (or file)."""
    p = Path(path)
    files = [p] if p.is_file() else sorted(p.iterdir())
    return "mcap" if any(f.suffix == ".mcap" for f in files) else "sqlite3"


def _fingerprint(path: Path) -> str:
    """sha256 of the metadata and the storage files' names and sizes (never the whole bag)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(f for f in path.iterdir() if f.is_file())
    for f in files:
        h.update(f"{f.name}:{f.stat().st_size}\n".encode())
        if f.name == "metadata.yaml":
            h.update(f.read_bytes())
    return h.hexdigest()


def _cdr_head(raw: bytes | memoryview, topic: str) -> tuple[Stamp, int, int, str]:
    """Stamp, height, width and encoding of a CDR ``sensor_msgs/Image``, from its first bytes."""
    try:
        end = "<" if raw[1] == 1 else ">"
        body = memoryview(raw)[4:]
        sec, nsec, n = struct.unpack_from(end + "iII", body, 0)
        frame = bytes(body[12 : 12 + n - 1]).decode("utf-8")
        off = (12 + n + 3) // 4 * 4
        h, w, m = struct.unpack_from(end + "III", body, off)
        enc = bytes(body[off + 12 : off + 12 + m - 1]).decode("ascii")
    except (struct.error, UnicodeDecodeError, IndexError) as exc:
        raise InputError(f"topic {topic}: a message is not a sensor_msgs/Image ({exc})", _TRUNCATED_FIX) from None
    return Stamp(sec, nsec, frame), h, w, enc


def _messages(reader: Any, connections: list[Any], path: Path) -> Iterator[tuple[Any, int, bytes]]:
    """The reader's messages; a storage error (a truncated file) is an InputError naming the bag."""
    try:
        yield from reader.messages(connections=connections)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"bag {path}: reading failed ({type(exc).__name__}: {exc})", _TRUNCATED_FIX) from None


def _connections(reader: Any, topics: Topics, path: Path) -> dict[str, list[Any]]:
    """Each input topic's connections, checked: present, of the right type, with messages."""
    have = {c.topic: c.msgtype for c in reader.connections}
    out: dict[str, list[Any]] = {}
    for topic, flag in topics.flags().items():
        want = MSG_CAMERA_INFO if flag == "--camera-info-topic" else MSG_IMAGE
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(have.items()) if m == want) or "none"
        if topic not in have:
            raise InputError(
                f"bag {path}: topic {topic} ({flag}) is not in the bag; its {want} topics: {listing}",
                f"give {flag} one of them (`ros2 bag info {path}` lists every topic)",
            )
        if have[topic] != want:
            raise InputError(
                f"bag {path}: topic {topic} ({flag}) carries {have[topic]}, not {want}",
                f"give {flag} a {want} topic: {listing}",
            )
        conns = [c for c in reader.connections if c.topic == topic]
        if not sum(c.msgcount for c in conns):
            raise InputError(f"bag {path}: topic {topic} ({flag}) has no messages", f"give {flag} a recorded topic")
        out[topic] = conns
    return out


def index_bag(path: str | Path, topics: Topics, tolerance_s: float) -> BagIndex:
    """Pass one: headers, CameraInfos, checks and the colour-depth pairing.

    Raises:
        InputError: no bag at ``path``, a missing topic or one of the wrong type or empty, an
            encoding not read, colour and depth (or CameraInfo) of different sizes, a truncated
            or damaged file; each names the topic and the fix.
    """
    p = Path(path)
    colour: list[tuple[Stamp, int]] = []
    depth: list[int] = []
    infos: list[tuple[int, Any]] = []
    sizes: dict[str, tuple[int, int]] = {}
    ts = typestore()
    with _reader(p) as reader:
        conns = _connections(reader, topics, p)
        for conn, bag_ns, raw in _messages(reader, [c for cs in conns.values() for c in cs], p):
            if conn.topic == topics.camera_info:
                try:
                    msg = ts.deserialize_cdr(raw, conn.msgtype)
                except Exception as exc:
                    raise InputError(
                        f"topic {conn.topic}: a CameraInfo cannot be decoded ({exc})", _TRUNCATED_FIX
                    ) from None
                infos.append((Stamp.of(msg).ns, msg))
                continue
            stamp, h, w, enc = _cdr_head(raw, conn.topic)
            encodings = COLOUR_ENCODINGS if conn.topic == topics.image else DEPTH_ENCODINGS
            if enc not in encodings:
                kind = "colour" if conn.topic == topics.image else "depth"
                raise InputError(
                    f"topic {conn.topic}: {kind} encoding {enc!r} is not read (affcorrs stream reads {sorted(encodings)})",
                    "give --image-topic an rgb8 / bgr8 topic and --depth-topic a 16UC1 (mm) / 32FC1 (m) one, "
                    "the depth registered to colour (e.g. aligned_depth_to_color/image_raw)",
                )
            first = sizes.setdefault(conn.topic, (h, w))
            if first != (h, w):
                raise InputError(
                    f"topic {conn.topic}: frames change size ({first[1]}x{first[0]} then {w}x{h} px)",
                    "split the bag where the camera's resolution changes",
                )
            if conn.topic == topics.image:
                colour.append((stamp, bag_ns))
            else:
                depth.append(stamp.ns)
    if sizes[topics.image] != sizes[topics.depth]:
        (hc, wc), (hd, wd) = sizes[topics.image], sizes[topics.depth]
        raise InputError(
            f"topic {topics.depth}: depth frames are {wd}x{hd} px, the colour frames of {topics.image} {wc}x{hc} px",
            "give --depth-topic the depth registered to colour (e.g. aligned_depth_to_color/image_raw)",
        )
    hc, wc = sizes[topics.image]
    for _, info in infos:
        if (int(info.height), int(info.width)) not in ((hc, wc), (0, 0)):
            raise InputError(
                f"topic {topics.camera_info}: CameraInfo is {info.width}x{info.height} px, the colour frames "
                f"{wc}x{hc} px",
                "give --camera-info-topic the camera_info of the colour camera (the one the depth is registered to)",
            )
    infos.sort(key=lambda x: x[0])
    order = np.argsort(np.array(depth, np.int64), kind="stable")
    dstamps = [depth[i] for i in order]
    tol = int(round(tolerance_s * 1e9))
    frames = []
    for i, (stamp, bag_ns) in enumerate(colour):
        k = bisect.bisect_left(dstamps, stamp.ns)
        near = [j for j in (k - 1, k) if 0 <= j < len(dstamps)]
        j = min(near, key=lambda j: abs(dstamps[j] - stamp.ns))
        d = stamp.ns - dstamps[j]
        ok = abs(d) <= tol
        frames.append(FrameRef(i, stamp, bag_ns, int(order[j]) if ok else None, d / 1e9 if ok else None))
    return BagIndex(frames, infos, bag_storage(p), (hc, wc), len(depth), _fingerprint(p))


def iter_frames(path: str | Path, topics: Topics, index: BagIndex, wanted: Iterable[int]) -> Iterator[Frame]:
    """Pass two: decode the ``wanted`` colour frames (indices of paired frames of ``index``) with
    their depth and camera, in the bag's order of arrival; each message is held only until its
    pair has come."""
    p = Path(path)
    want = {i: index.frames[i] for i in wanted}
    need_depth: dict[int, int] = {}  # depth index -> wanted frames still to come that use it
    for f in want.values():
        assert f.depth_index is not None, "only paired frames are decoded"
        need_depth[f.depth_index] = need_depth.get(f.depth_index, 0) + 1
    by_depth: dict[int, list[int]] = {}
    for i, f in want.items():
        by_depth.setdefault(f.depth_index, []).append(i)  # type: ignore[arg-type]
    colours: dict[int, bytes] = {}
    depths: dict[int, bytes] = {}
    n_colour = n_depth = 0
    ts = typestore()

    def frame(i: int, raw_c: bytes, raw_d: bytes) -> Frame:
        ref = want[i]
        rgb = decode_colour(ts.deserialize_cdr(raw_c, MSG_IMAGE), topics.image)
        dep, scale = decode_depth(ts.deserialize_cdr(raw_d, MSG_IMAGE), topics.depth)
        return Frame(ref, rgb, dep, scale, index.camera(ref.stamp.ns, scale, topics.camera_info))

    def release(j: int) -> None:
        need_depth[j] -= 1
        if not need_depth[j]:
            depths.pop(j, None)

    with _reader(p) as reader:
        conns = _connections(reader, topics, p)
        for conn, _, raw in _messages(reader, conns[topics.image] + conns[topics.depth], p):
            if conn.topic == topics.image:
                i, n_colour = n_colour, n_colour + 1
                if i not in want:
                    continue
                j = want[i].depth_index
                assert j is not None
                if j in depths:
                    yield frame(i, raw, depths[j])
                    release(j)
                else:
                    colours[i] = bytes(raw)
            else:
                j, n_depth = n_depth, n_depth + 1
                if j not in need_depth:
                    continue
                depths[j] = bytes(raw)
                for i in [i for i in by_depth[j] if i in colours]:
                    yield frame(i, colours.pop(i), depths[j])
                    release(j)


def write_bag(path: str | Path, storage: str, messages: Iterable[tuple[str, str, int, bytes | memoryview]]) -> int:
    """Write ``(topic, msgtype, bag time ns, CDR bytes)`` messages into a new rosbag2 folder
    ``path`` (``storage`` ``sqlite3`` or ``mcap``); returns the count."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    ts = typestore()
    n = 0
    with Writer(Path(path), version=Writer.VERSION_LATEST, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, ns, data in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], ns, data)
            n += 1
    return n
