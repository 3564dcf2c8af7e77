"""ROS 2 messages as numpy: ``sensor_msgs/Image`` and ``CameraInfo`` in, ``Image`` (mono8),
``PointCloud2``, ``PoseStamped`` and ``std_msgs/String`` out, through ``rosbags``' pure-Python
type store (no ROS install).

Colour images: ``rgb8`` and ``bgr8``; depth (REP 118): ``16UC1`` (and its alias ``mono16``) in
millimetres, ``32FC1`` in metres. Every decoder checks the message's sizes (``step``, the data
length) and names the topic and the fix when they do not fit.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..camera import Camera
from ..errors import ConfigError, InputError
from ..skills.cloud import PartCloud
from ..skills.pose import Pose

if TYPE_CHECKING:  # rosbags is imported where a bag is read or written (the `ros` extra)
    from rosbags.typesys.store import Typestore

__all__ = [
    "COLOUR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "MSG_CAMERA_INFO",
    "MSG_IMAGE",
    "Stamp",
    "camera_from_info",
    "camera_info_message",
    "cloud_message",
    "decode_colour",
    "decode_depth",
    "image_message",
    "mask_message",
    "pose_message",
    "string_message",
    "topic_token",
    "typestore",
]

MSG_IMAGE = "sensor_msgs/msg/Image"
MSG_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
MSG_CLOUD = "sensor_msgs/msg/PointCloud2"
MSG_POSE = "geometry_msgs/msg/PoseStamped"
MSG_STRING = "std_msgs/msg/String"
#: colour encodings read, and the channel order that gives RGB
COLOUR_ENCODINGS = {"rgb8": (0, 1, 2), "bgr8": (2, 1, 0)}
#: depth encodings read: numpy type and metres per unit (None: float metres)
DEPTH_ENCODINGS: dict[str, tuple[str, float | None]] = {
    "16UC1": ("u2", 0.001),
    "mono16": ("u2", 0.001),
    "32FC1": ("f4", None),
}
#: the PointCloud2 fields written: name, offset, PointField datatype (7 FLOAT32, 6 UINT32)
CLOUD_FIELDS = (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("part", 12, 6), ("object", 16, 6), ("score", 20, 7))
_CLOUD_DTYPE = np.dtype(
    {
        "names": [f[0] for f in CLOUD_FIELDS],
        "formats": ["<f4", "<f4", "<f4", "<u4", "<u4", "<f4"],
        "offsets": [f[1] for f in CLOUD_FIELDS],
        "itemsize": 24,
    }
)
_TOPIC_BAD = re.compile(r"[^A-Za-z0-9_]")


@functools.cache
def typestore() -> Typestore:
    """``rosbags``' ROS 2 Humble type store (ConfigError with the install line without rosbags)."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ConfigError(
            "affcorrs stream needs the rosbags package", 'pip install -e ".[ros]" (or pip install rosbags)'
        ) from None
    return get_typestore(Stores.ROS2_HUMBLE)


@dataclass(frozen=True)
class Stamp:
    """A message header's ``stamp`` (``sec``, ``nanosec``) and ``frame_id``."""

    sec: int
    nanosec: int
    frame_id: str

    @property
    def ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec

    @classmethod
    def of(cls, msg: Any) -> Stamp:
        h = msg.header
        return cls(int(h.stamp.sec), int(h.stamp.nanosec), str(h.frame_id))

    def header(self, frame_id: str | None = None) -> Any:
        t = typestore().types
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=self.sec, nanosec=self.nanosec),
            frame_id=self.frame_id if frame_id is None else frame_id,
        )


def topic_token(part: str) -> str:
    """A part name as one token of a ROS topic name (letters, digits, ``_``; not starting with a digit)."""
    tok = _TOPIC_BAD.sub("_", part)
    return f"p_{tok}" if tok[:1].isdigit() else tok


def _pixels(msg: Any, topic: str, channels: int, itemsize: int) -> np.ndarray:
    """``(h, step)`` uint8 rows of an Image, checked: ``step >= width * bytes per pixel`` and the
    data holds ``height * step`` bytes."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if h <= 0 or w <= 0 or step < w * channels * itemsize or data.size < h * step:
        raise InputError(
            f"topic {topic}: an {msg.encoding} image of {w}x{h} px with step {step} carries {data.size} bytes "
            f"(needs step >= {w * channels * itemsize} and {h} x step bytes)",
            "the message's sizes do not fit its data: re-record the topic, or check the driver's settings",
        )
    return data[: h * step].reshape(h, step)


def decode_colour(msg: Any, topic: str) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an ``rgb8`` / ``bgr8`` Image."""
    enc = str(msg.encoding)
    if enc not in COLOUR_ENCODINGS:
        raise InputError(
            f"topic {topic}: colour encoding {enc!r} is not read (affcorrs stream reads {sorted(COLOUR_ENCODINGS)})",
            "give --image-topic a colour topic in rgb8 or bgr8 (e.g. the driver's color/image_raw), or "
            "republish it converted (image_proc, cv_bridge)",
        )
    rows = _pixels(msg, topic, 3, 1)
    img = rows[:, : int(msg.width) * 3].reshape(int(msg.height), int(msg.width), 3)
    return np.ascontiguousarray(img[..., list(COLOUR_ENCODINGS[enc])])


def decode_depth(msg: Any, topic: str) -> tuple[np.ndarray, float | None]:
    """The raw ``(H, W)`` depth of a ``16UC1`` / ``mono16`` (uint16 mm) or ``32FC1`` (float32 m)
    Image and its metres per unit (None: already metres)."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise InputError(
            f"topic {topic}: depth encoding {enc!r} is not read (affcorrs stream reads {sorted(DEPTH_ENCODINGS)}: "
            "16UC1 in millimetres, 32FC1 in metres, REP 118)",
            "give --depth-topic the depth registered to colour (e.g. aligned_depth_to_color/image_raw)",
        )
    kind, scale = DEPTH_ENCODINGS[enc]
    itemsize = np.dtype(kind).itemsize
    rows = _pixels(msg, topic, 1, itemsize)
    w = int(msg.width)
    dt = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    depth = np.ascontiguousarray(rows[:, : w * itemsize]).view(dt).reshape(int(msg.height), w)
    return depth.astype(dt.newbyteorder("=")), scale


def camera_from_info(msg: Any, topic: str, depth_scale: float | None) -> Camera:
    """The pinhole camera of a ``CameraInfo`` (``K`` row-major: fx 0 cx / 0 fy cy / 0 0 1), in its
    ``header.frame_id``, without a pose (outputs in the optical frame); distortion is taken as
    rectified away."""
    k = np.asarray(msg.k, np.float64).reshape(-1)
    if k.size != 9 or not np.isfinite(k).all() or k[0] <= 0 or k[4] <= 0:
        raise InputError(
            f"topic {topic}: CameraInfo K {k.tolist()} has no positive focal lengths",
            "give --camera-info-topic the calibrated camera_info of the colour camera",
        )
    frame = str(msg.header.frame_id) or None
    try:
        return Camera(k[0], k[4], k[2], k[5], depth_scale or 0.001, frame_id=frame)
    except InputError as exc:
        raise InputError(f"topic {topic}: {exc.message}", exc.hint) from None


def image_message(stamp: Stamp, img: np.ndarray, encoding: str) -> memoryview:
    """A ``(H, W)`` or ``(H, W, C)`` array as a CDR ``sensor_msgs/Image`` of ``encoding`` (its
    bytes as they are: RGB for ``rgb8``, uint16 millimetres for ``16UC1``, ...), little-endian."""
    t = typestore().types
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    msg = t[MSG_IMAGE](
        header=stamp.header(),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * ch * img.dtype.itemsize,
        data=np.ascontiguousarray(img, img.dtype.newbyteorder("<")).view(np.uint8).reshape(-1),
    )
    return typestore().serialize_cdr(msg, MSG_IMAGE)


def camera_info_message(stamp: Stamp, camera: Camera, h: int, w: int) -> memoryview:
    """A camera's intrinsics as a CDR ``CameraInfo`` of an ``h x w`` image (no distortion)."""
    t = typestore().types
    k = np.array([camera.fx, 0, camera.cx, 0, camera.fy, camera.cy, 0, 0, 1.0])
    msg = t[MSG_CAMERA_INFO](
        header=stamp.header(),
        height=h,
        width=w,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=k,
        r=np.eye(3).reshape(-1),
        p=np.array([camera.fx, 0, camera.cx, 0, 0, camera.fy, camera.cy, 0, 0, 0, 1.0, 0]),
        binning_x=0,
        binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    return typestore().serialize_cdr(msg, MSG_CAMERA_INFO)


def mask_message(stamp: Stamp, mask: np.ndarray) -> memoryview:
    """A ``(H, W)`` bool mask as a CDR ``mono8`` Image (0 / 255) with the colour frame's header."""
    return image_message(stamp, np.where(mask, 255, 0).astype(np.uint8), "mono8")


def cloud_message(stamp: Stamp, cloud: PartCloud, frame_id: str) -> memoryview:
    """A :class:`~affcorrs.skills.cloud.PartCloud` as a CDR PointCloud2 (x y z float32, part
    object uint32, score float32; unordered, ``height`` 1)."""
    t = typestore().types
    pts = np.zeros(len(cloud), _CLOUD_DTYPE)
    for k in ("x", "y", "z", "part", "object", "score"):
        pts[k] = cloud.points[k]
    fields = [t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in CLOUD_FIELDS]
    msg = t[MSG_CLOUD](
        header=stamp.header(frame_id),
        height=1,
        width=len(pts),
        fields=fields,
        is_bigendian=False,
        point_step=_CLOUD_DTYPE.itemsize,
        row_step=_CLOUD_DTYPE.itemsize * len(pts),
        data=pts.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(cloud.xyz()).all()) if len(pts) else True,
    )
    return typestore().serialize_cdr(msg, MSG_CLOUD)


def pose_message(stamp: Stamp, pose: Pose) -> memoryview:
    """A :class:`~affcorrs.skills.pose.Pose` as a CDR PoseStamped in the pose's frame (the
    approach is the orientation's z axis; the opening travels in the String topic)."""
    t = typestore().types
    x, y, z = (float(v) for v in pose.position)
    qx, qy, qz, qw = (float(v) for v in pose.orientation)
    msg = t[MSG_POSE](
        header=stamp.header(pose.frame_id),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )
    return typestore().serialize_cdr(msg, MSG_POSE)


def string_message(text: str) -> memoryview:
    """A CDR ``std_msgs/String``."""
    return typestore().serialize_cdr(typestore().types[MSG_STRING](data=text), MSG_STRING)
