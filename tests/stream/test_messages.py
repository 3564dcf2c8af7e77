"""ROS messages out and back: images, clouds, poses, topic names."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.errors import ConfigError, InputError
from affcorrs.skills.cloud import POINT_DTYPE, PartCloud
from affcorrs.skills.pose import Pose
from affcorrs.stream import StreamSettings, output_topics
from affcorrs.stream.messages import (
    MSG_CLOUD,
    MSG_IMAGE,
    MSG_POSE,
    Stamp,
    cloud_message,
    decode_colour,
    decode_depth,
    image_message,
    mask_message,
    pose_message,
    topic_token,
    typestore,
)

ST = Stamp(12, 345, "cam_optical")


def test_images_round_trip():
    ts = typestore()
    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    back = ts.deserialize_cdr(image_message(ST, rgb, "rgb8"), MSG_IMAGE)
    np.testing.assert_array_equal(decode_colour(back, "/c"), rgb)
    assert Stamp.of(back) == ST
    mm = np.arange(35, dtype=np.uint16).reshape(5, 7) + 500
    d, scale = decode_depth(ts.deserialize_cdr(image_message(ST, mm, "16UC1"), MSG_IMAGE), "/d")
    np.testing.assert_array_equal(d, mm)
    assert scale == 0.001
    m = ts.deserialize_cdr(mask_message(ST, mm > 520), MSG_IMAGE)
    assert m.encoding == "mono8" and set(np.unique(m.data)) == {0, 255}
    np.testing.assert_array_equal(np.asarray(m.data).reshape(5, 7) == 255, mm > 520)


def test_cloud_and_pose_messages():
    ts = typestore()
    pts = np.zeros(3, POINT_DTYPE)
    pts["x"], pts["y"], pts["z"] = [0.1, 0.2, 0.3], [1, 2, 3], [0.5, 0.5, 0.6]
    pts["part"], pts["object"], pts["score"] = 1, [4, 4, 7], [0.25, 0.5, 0.75]
    c = ts.deserialize_cdr(cloud_message(ST, PartCloud(pts, ("a", "b"), "f"), "f"), MSG_CLOUD)
    assert (c.width, c.height, c.point_step, c.row_step, c.header.frame_id) == (3, 1, 24, 72, "f")
    raw = np.asarray(c.data, np.uint8).reshape(3, 24)
    np.testing.assert_array_equal(raw[:, 16:20].copy().view("<u4").ravel(), [4, 4, 7])
    np.testing.assert_allclose(raw[:, 20:24].copy().view("<f4").ravel(), [0.25, 0.5, 0.75])
    pose = Pose.from_axes(np.array([0.1, 0.2, 0.3]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), "cam_optical", 0.03)
    m = ts.deserialize_cdr(pose_message(ST, pose), MSG_POSE)
    assert m.header.frame_id == "cam_optical" and m.header.stamp.sec == 12
    q = m.pose.orientation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], pose.orientation, atol=0)


def test_topic_names_and_settings():
    assert topic_token("wrap-grasp") == "wrap_grasp" and topic_token("2nd") == "p_2nd"
    t = output_topics(["grasp", "wrap-grasp"], "/affcorrs")
    assert t["wrap-grasp"] == {k: f"/affcorrs/wrap_grasp/{k}" for k in ("mask", "points", "pose")}
    with pytest.raises(InputError, match="same topic name"):
        output_topics(["a-b", "a_b"], "/affcorrs")
    for bad in ({"every": 0}, {"tolerance_s": -1.0}, {"storage": "bag"}, {"prefix": "affcorrs"}, {"prefix": "/a-b"}):
        with pytest.raises(ConfigError):
            StreamSettings(**bad)
