"""Reading rosbag2 (sqlite3, MCAP): topics, encodings, sizes, pairing, and bad bags' errors."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.camera import Camera
from affcorrs.errors import InputError
from affcorrs.stream import Topics, index_bag
from affcorrs.stream.bag import iter_frames, write_bag
from affcorrs.stream.messages import Stamp, camera_info_message, decode_colour, decode_depth
from helpers.bags import FRAME_ID, TOPICS, _ts, image_msg, read_bag, write_rgbd_bag

CAM = Camera(40.0, 40.0, 15.5, 11.5, 0.001)
T = Topics(TOPICS["image"], TOPICS["depth"], TOPICS["info"])


def frames(n: int = 3, h: int = 24, w: int = 32) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [
        (rng.integers(0, 256, (h, w, 3), dtype=np.uint8), np.round(rng.uniform(0.5, 0.6, (h, w)), 3)) for _ in range(n)
    ]


@pytest.mark.slow
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("colour,depth", [("rgb8", "16UC1"), ("bgr8", "32FC1")])
def test_frames_decode_to_rgb_and_metres(tmp_path, storage, colour, depth):
    fr = frames()
    stamps = write_rgbd_bag(tmp_path / "bag", fr, CAM, storage=storage, colour=colour, depth=depth)
    idx = index_bag(tmp_path / "bag", T, 0.02)
    assert idx.storage == storage and idx.shape == (24, 32) and idx.n_depth == 3
    assert [f.stamp.ns for f in idx.frames] == stamps and not idx.unpaired
    got = list(iter_frames(tmp_path / "bag", T, idx, [0, 2]))
    assert [f.ref.index for f in got] == [0, 2]
    for f in got:
        rgb, z = fr[f.ref.index]
        np.testing.assert_array_equal(f.rgb, rgb)
        metres = f.depth * (f.depth_scale or 1.0)
        np.testing.assert_allclose(metres, z, atol=1e-6)
        assert f.depth_scale == (0.001 if depth == "16UC1" else None)
        assert f.camera.fx == 40.0 and f.camera.cy == 11.5 and f.camera.frame_id == FRAME_ID
        assert f.camera.output_frame == FRAME_ID


def test_colour_pairs_with_the_nearest_depth_within_the_tolerance(tmp_path):
    offsets = [0, 15_000_000, 45_000_000, -5_000_000]
    write_rgbd_bag(tmp_path / "bag", frames(4), CAM, depth_offset_ns=offsets, skip_depth=[3])
    idx = index_bag(tmp_path / "bag", T, 0.02)
    assert [f.depth_index for f in idx.frames] == [0, 1, None, None]
    assert idx.frames[1].dt == pytest.approx(-0.015)
    # frame 3 has no depth of its own and frame 2's (stamped 45 ms after frame 2) is 55 ms away
    assert [f.index for f in idx.unpaired] == [2, 3]
    wide = index_bag(tmp_path / "bag", T, 0.06)
    assert [f.depth_index for f in wide.frames] == [0, 1, 2, 2]


def test_a_missing_or_wrong_topic_is_named_with_the_fix(tmp_path):
    write_rgbd_bag(tmp_path / "bag", frames(1), CAM)
    with pytest.raises(InputError) as e:
        index_bag(tmp_path / "bag", Topics("/cam/rgb", T.depth, T.camera_info), 0.02)
    assert "/cam/rgb (--image-topic) is not in the bag" in e.value.message and TOPICS["image"] in e.value.message
    assert "--image-topic" in e.value.hint
    with pytest.raises(InputError, match="carries sensor_msgs/msg/CameraInfo, not sensor_msgs/msg/Image"):
        index_bag(tmp_path / "bag", Topics(T.camera_info, T.depth, T.image), 0.02)
    with pytest.raises(InputError, match="three different topics"):
        Topics(T.image, T.image, T.camera_info)
    with pytest.raises(InputError, match="not a rosbag2 folder"):
        index_bag(tmp_path / "nothing", T, 0.02)


@pytest.mark.parametrize(
    "colour,depth,match",
    [("mono8", "16UC1", "colour encoding 'mono8' is not read"), ("rgb8", "8UC1", "depth encoding '8UC1' is not read")],
)
def test_a_wrong_encoding_is_refused_before_any_pixel(tmp_path, colour, depth, match):
    ts = _ts()
    rgb, z = frames(1)[0]
    img = rgb[..., 0] if colour == "mono8" else rgb
    d = np.rint(z * 1000).astype(np.uint16) if depth == "16UC1" else np.zeros(z.shape, np.uint8)
    msgs = [
        (T.image, "sensor_msgs/msg/Image", 1, ts.serialize_cdr(image_msg(ts, 1, img, colour), "sensor_msgs/msg/Image")),
        (T.depth, "sensor_msgs/msg/Image", 1, ts.serialize_cdr(image_msg(ts, 1, d, depth), "sensor_msgs/msg/Image")),
    ]
    write_bag(tmp_path / "bag", "sqlite3", msgs + _info(ts))
    with pytest.raises(InputError, match=match) as e:
        index_bag(tmp_path / "bag", T, 0.02)
    assert "--depth-topic" in e.value.hint or "--image-topic" in e.value.hint


def _info(ts):
    info = camera_info_message(Stamp(0, 1, FRAME_ID), CAM, 24, 32)
    return [(T.camera_info, "sensor_msgs/msg/CameraInfo", 1, info)]


def test_mismatched_sizes_are_named(tmp_path):
    ts = _ts()
    rgb, z = frames(1)[0]
    small = np.rint(z[:12, :16] * 1000).astype(np.uint16)
    msgs = [
        (T.image, "sensor_msgs/msg/Image", 1, ts.serialize_cdr(image_msg(ts, 1, rgb, "rgb8"), "sensor_msgs/msg/Image")),
        (
            T.depth,
            "sensor_msgs/msg/Image",
            1,
            ts.serialize_cdr(image_msg(ts, 1, small, "16UC1"), "sensor_msgs/msg/Image"),
        ),
    ]
    write_bag(tmp_path / "bag", "mcap", msgs + _info(ts))
    with pytest.raises(InputError, match=r"depth frames are 16x12 px, the colour frames of /cam/color/image_raw 32x24"):
        index_bag(tmp_path / "bag", T, 0.02)
    # an Image whose step and height promise more bytes than it carries
    short = image_msg(ts, 1, rgb, "rgb8", step=200)
    with pytest.raises(InputError, match="carries 2304 bytes"):
        decode_colour(short, T.image)
    with pytest.raises(InputError, match="needs step >= 32"):
        decode_depth(image_msg(ts, 1, small, "16UC1", step=20), T.depth)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_truncated_bag_is_an_error_naming_the_bag(tmp_path, storage):
    write_rgbd_bag(tmp_path / "bag", frames(3), CAM, storage=storage)
    (f,) = [p for p in (tmp_path / "bag").iterdir() if p.suffix in (".db3", ".mcap")]
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as e:
        index_bag(tmp_path / "bag", T, 0.02)
    assert str(tmp_path / "bag") in e.value.message or "topic" in e.value.message
    assert "truncated" in e.value.hint


def test_written_bags_read_back(tmp_path):
    ts = _ts()
    msgs = [
        (
            T.image,
            "sensor_msgs/msg/Image",
            5,
            ts.serialize_cdr(image_msg(ts, 5, frames(1)[0][0], "rgb8"), "sensor_msgs/msg/Image"),
        )
    ]
    assert write_bag(tmp_path / "out", "mcap", msgs) == 1
    back = read_bag(tmp_path / "out")
    assert list(back) == [T.image] and back[T.image][0][0] == 5
