"""ROS 2 bags of generated RGB-D frames, written with rosbags (the tests of affcorrs stream)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from affcorrs.camera import Camera
from affcorrs.stream.messages import Stamp, camera_info_message

TOPICS = {"image": "/cam/color/image_raw", "depth": "/cam/aligned_depth/image_raw", "info": "/cam/color/camera_info"}
FRAME_ID = "cam_color_optical_frame"


def _ts():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def header(ts, ns: int, frame_id: str = FRAME_ID):
    t = ts.types
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame_id
    )


def image_msg(ts, ns: int, arr: np.ndarray, encoding: str, frame_id: str = FRAME_ID, step: int | None = None):
    h, w = arr.shape[:2]
    data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
    return ts.types["sensor_msgs/msg/Image"](
        header=header(ts, ns, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=step if step is not None else data.size // h,
        data=data,
    )


def write_rgbd_bag(
    path: Path,
    frames: Sequence[tuple[np.ndarray, np.ndarray]],
    cam: Camera,
    storage: str = "sqlite3",
    colour: str = "rgb8",
    depth: str = "16UC1",
    depth_offset_ns: Sequence[int] | None = None,
    skip_depth: Sequence[int] = (),
    period_ns: int = 100_000_000,
) -> list[int]:
    """A rosbag2 of ``frames`` (``(rgb (H, W, 3) uint8, depth (H, W) metres)``): colour in ``colour``
    (``rgb8`` / ``bgr8``), depth in ``depth`` (``16UC1`` mm / ``32FC1`` m) stamped
    ``depth_offset_ns[i]`` after its colour frame, one CameraInfo per frame (affcorrs' own writer; the images are
    written here, independently of the decoders they test); frames in
    ``skip_depth`` have no depth message. Returns the colour stamps (ns)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _ts()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    stamps = []
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin) as w:
        c_img = w.add_connection(TOPICS["image"], "sensor_msgs/msg/Image", typestore=ts)
        c_dep = w.add_connection(TOPICS["depth"], "sensor_msgs/msg/Image", typestore=ts)
        c_inf = w.add_connection(TOPICS["info"], "sensor_msgs/msg/CameraInfo", typestore=ts)
        for i, (rgb, z) in enumerate(frames):
            ns = 1_700_000_000_000_000_000 + i * period_ns
            stamps.append(ns)
            h, wd = z.shape
            img = rgb[..., ::-1] if colour == "bgr8" else rgb
            w.write(c_inf, ns, camera_info_message(Stamp(ns // 10**9, ns % 10**9, FRAME_ID), cam, h, wd))
            w.write(c_img, ns, ts.serialize_cdr(image_msg(ts, ns, img, colour), "sensor_msgs/msg/Image"))
            if i in skip_depth:
                continue
            dns = ns + (depth_offset_ns[i] if depth_offset_ns else 0)
            raw = np.rint(z * 1000).astype(np.uint16) if depth in ("16UC1", "mono16") else z.astype(np.float32)
            w.write(c_dep, dns, ts.serialize_cdr(image_msg(ts, dns, raw, depth), "sensor_msgs/msg/Image"))
    return stamps


def read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    """Topic -> ``[(bag time ns, decoded message)]`` of a rosbag2."""
    from rosbags.rosbag2 import Reader

    ts = _ts()
    out: dict[str, list[tuple[int, object]]] = {}
    with Reader(path) as r:
        for conn, ns, raw in r.messages():
            out.setdefault(conn.topic, []).append((ns, ts.deserialize_cdr(raw, conn.msgtype)))
    return out
