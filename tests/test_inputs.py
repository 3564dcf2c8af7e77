"""Tests for affcorrs.inputs and affcorrs.outputs: every bad input gives an InputError; conversions are exact."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affcorrs.errors import InputError
from affcorrs.inputs import depth_units, load_depth, load_image, load_mask
from affcorrs.outputs import AtomicOutputDir, save_json, save_mask_png, save_npy, save_rgb_png

RNG = np.random.default_rng(0)


def _rgb(h: int = 32, w: int = 48) -> np.ndarray:
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _save(tmp_path: Path, name: str, arr: np.ndarray, mode: str | None = None, **kw) -> Path:
    p = tmp_path / name
    Image.fromarray(arr, mode=mode).save(p, **kw) if mode else Image.fromarray(arr).save(p, **kw)
    return p


# ----------------------------------------------------------------------------- images


def test_load_rgb_png_roundtrip(tmp_path: Path) -> None:
    a = _rgb()
    out = load_image(_save(tmp_path, "a.png", a))
    assert out.dtype == np.uint8 and out.shape == a.shape
    np.testing.assert_array_equal(out, a)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found") as ei:
        load_image(tmp_path / "nope.png", name="support image")
    assert "support image (nope.png)" in str(ei.value)
    assert ei.value.hint


def test_directory_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="directory"):
        load_image(tmp_path)


def test_text_file_renamed_png(tmp_path: Path) -> None:
    p = tmp_path / "notes.png"
    p.write_text("this is not an image\n")
    with pytest.raises(InputError, match="not a readable image"):
        load_image(p)


def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "empty.jpg"
    p.write_bytes(b"")
    with pytest.raises(InputError):
        load_image(p)


@pytest.mark.parametrize("fmt,ext", [("PNG", "png"), ("JPEG", "jpg")])
@pytest.mark.parametrize("keep", [0.5, 0.9])
def test_truncated_file(tmp_path: Path, fmt: str, ext: str, keep: float) -> None:
    p = tmp_path / f"full.{ext}"
    Image.fromarray(_rgb(64, 64)).save(p, format=fmt)
    data = p.read_bytes()
    cut = tmp_path / f"cut.{ext}"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match="truncated or corrupt"):
        load_image(cut)


def test_png_missing_iend_detected(tmp_path: Path) -> None:
    p = tmp_path / "full.png"
    Image.fromarray(_rgb(64, 64)).save(p)
    cut = tmp_path / "cut.png"
    cut.write_bytes(p.read_bytes()[:-12])  # drop the IEND chunk only
    with pytest.raises(InputError, match="truncated or corrupt"):
        load_image(cut)


def test_corrupt_png_crc(tmp_path: Path) -> None:
    p = tmp_path / "full.png"
    Image.fromarray(_rgb(64, 64)).save(p)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(InputError, match="truncated or corrupt"):
        load_image(p)


def test_too_many_pixels_file_and_array(tmp_path: Path) -> None:
    p = _save(tmp_path, "big.png", _rgb(40, 50))
    with pytest.raises(InputError, match="over the limit"):
        load_image(p, max_pixels=1999)
    assert load_image(p, max_pixels=2000).shape == (40, 50, 3)
    with pytest.raises(InputError, match="over the limit"):
        load_image(_rgb(40, 50), max_pixels=1999)
    with pytest.raises(InputError, match="over the limit"):
        load_image(Image.fromarray(_rgb(40, 50)), max_pixels=1999)


def test_decompression_bomb_guard(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = _save(tmp_path, "bomb.png", _rgb(40, 50))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 500)  # PIL refuses > 2 * 500 pixels
    with pytest.raises(InputError):
        load_image(p)


def test_grayscale_file(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    g = np.array([[0, 10, 200], [255, 3, 7]], dtype=np.uint8)
    with caplog.at_level(logging.INFO, logger="affcorrs.inputs"):
        out = load_image(_save(tmp_path, "g.png", g, "L"))
    assert out.shape == (2, 3, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], g)
    assert "grayscale" in caplog.text


def test_rgba_composited_on_white(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    a = np.zeros((1, 3, 4), dtype=np.uint8)
    a[0, 0] = (10, 20, 30, 255)  # opaque: unchanged
    a[0, 1] = (10, 20, 30, 0)  # transparent: white
    a[0, 2] = (0, 100, 200, 128)  # half: v * 128/255 + 255 * 127/255
    with caplog.at_level(logging.WARNING, logger="affcorrs.inputs"):
        out = load_image(_save(tmp_path, "a.png", a, "RGBA"))
    expect = np.array([[[10, 20, 30], [255, 255, 255], [127, 177, 227]]], dtype=np.uint8)
    np.testing.assert_array_equal(out, expect)
    assert "composited on white" in caplog.text
    # the same rule for arrays
    np.testing.assert_array_equal(load_image(a), expect)


def test_opaque_rgba_no_warning(caplog: pytest.LogCaptureFixture) -> None:
    a = np.full((2, 2, 4), 255, dtype=np.uint8)
    a[..., 0] = 7
    with caplog.at_level(logging.WARNING, logger="affcorrs.inputs"):
        out = load_image(a)
    assert (out[..., 0] == 7).all() and caplog.text == ""


def test_la_image(tmp_path: Path) -> None:
    a = np.array([[[100, 255], [100, 0]]], dtype=np.uint8)
    out = load_image(_save(tmp_path, "la.png", a, "LA"))
    np.testing.assert_array_equal(out[0, :, 0], [100, 255])


def test_palette_with_transparency(tmp_path: Path) -> None:
    p = Image.new("P", (2, 1))
    p.putpalette([0, 0, 255, 255, 0, 0] + [0] * 762)
    p.putpixel((0, 0), 0)
    p.putpixel((1, 0), 1)
    p.info["transparency"] = 0
    path = tmp_path / "p.png"
    p.save(path, transparency=0)
    out = load_image(path)
    np.testing.assert_array_equal(out[0], [[255, 255, 255], [255, 0, 0]])


def test_16bit_scaled_by_max(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    a = np.array([[0, 1000], [2000, 4000]], dtype=np.uint16)
    with caplog.at_level(logging.WARNING, logger="affcorrs.inputs"):
        out = load_image(_save(tmp_path, "d.png", a))
    # round(v * 255 / 4000): 0, 63.75 -> 64, 127.5 -> 128, 255
    np.testing.assert_array_equal(out[..., 0], [[0, 64], [128, 255]])
    assert (out[..., 0] == out[..., 2]).all()
    assert "scaled to 8 bit" in caplog.text
    np.testing.assert_array_equal(load_image(a)[..., 1], [[0, 64], [128, 255]])


def test_cmyk_converted(tmp_path: Path) -> None:
    img = Image.new("CMYK", (2, 2), (0, 255, 255, 0))  # pure red
    p = tmp_path / "c.jpg"
    img.save(p, quality=100)
    out = load_image(p)
    assert out.shape == (2, 2, 3)
    assert out[0, 0, 0] > 200 and out[0, 0, 1] < 60 and out[0, 0, 2] < 60


def test_exif_orientation_applied(tmp_path: Path) -> None:
    a = np.zeros((2, 3, 3), dtype=np.uint8)
    a[0, 0] = 255  # top-left white
    img = Image.fromarray(a)
    exif = img.getexif()
    exif[0x0112] = 6  # rotate 90 CW to display
    p = tmp_path / "o.png"
    img.save(p, exif=exif)
    out = load_image(p)
    assert out.shape == (3, 2, 3)
    assert out[0, 1, 0] == 255 and out.sum() == 255 * 3


def test_float_array_rules() -> None:
    f = np.array([[0.0, 0.5], [1.0, 0.25]], dtype=np.float32)
    np.testing.assert_array_equal(load_image(f)[..., 0], [[0, 128], [255, 64]])
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        load_image(f * 255)
    with pytest.raises(InputError, match="NaN"):
        load_image(np.full((2, 2, 3), np.nan))


@pytest.mark.parametrize(
    "arr,pattern",
    [
        (np.zeros((4, 4, 5), np.uint8), r"\(4, 4, 5\)"),
        (np.zeros((4,), np.uint8), r"\(4,\)"),
        (np.zeros((3, 40, 50), np.uint8), "channels-first"),
        (np.zeros((4, 4, 3), bool), "boolean"),
        (np.zeros((4, 4, 3), np.complex64), "dtype"),
        (np.full((4, 4, 3), 300, np.int64), "outside"),
        (np.zeros((0, 4, 3), np.uint8), "no pixels"),
    ],
)
def test_bad_arrays(arr: np.ndarray, pattern: str) -> None:
    with pytest.raises(InputError, match=pattern):
        load_image(arr, name="target image")


def test_int_array_accepted_and_copy() -> None:
    a = np.array([[[1, 2, 3]]], dtype=np.int64)
    np.testing.assert_array_equal(load_image(a), [[[1, 2, 3]]])
    b = _rgb(2, 2)
    out = load_image(b)
    out[0, 0, 0] ^= 1
    assert out[0, 0, 0] != b[0, 0, 0]  # never a view of the caller's array


def test_bad_type() -> None:
    with pytest.raises(InputError, match="unsupported type"):
        load_image(12345)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- masks


def _mask(h: int = 20, w: int = 30) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[5:15, 10:20] = True
    return m


@pytest.mark.parametrize("scale", [1, 255])
def test_mask_binary_png(tmp_path: Path, scale: int) -> None:
    m = _mask()
    p = _save(tmp_path, "m.png", m.astype(np.uint8) * scale, "L")
    np.testing.assert_array_equal(load_mask(p, (20, 30)), m)


def test_mask_sources() -> None:
    m = _mask()
    np.testing.assert_array_equal(load_mask(m, (20, 30)), m)
    np.testing.assert_array_equal(load_mask(Image.fromarray(m), (20, 30)), m)
    rgb = np.repeat(m[..., None].astype(np.uint8) * 255, 3, axis=2)
    np.testing.assert_array_equal(load_mask(rgb, (20, 30)), m)


def test_mask_multichannel_max() -> None:
    m = _mask()
    rgb = np.zeros((20, 30, 3), dtype=np.uint8)
    rgb[..., 1][m] = 255  # part painted green only
    np.testing.assert_array_equal(load_mask(rgb, (20, 30)), m)


def test_mask_rgba_alpha_rules() -> None:
    m = _mask()
    rgba = np.zeros((20, 30, 4), dtype=np.uint8)
    rgba[..., 0][m] = 255
    rgba[..., 3] = 255  # opaque everywhere: alpha must be dropped, not make it full
    np.testing.assert_array_equal(load_mask(rgba, (20, 30)), m)
    cut = np.zeros((20, 30, 4), dtype=np.uint8)
    cut[..., 3][m] = 255  # mask stored in alpha only
    np.testing.assert_array_equal(load_mask(cut, (20, 30)), m)


def test_mask_resized_when_aspect_matches(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    m = _mask(40, 60)
    p = _save(tmp_path, "m.png", m.astype(np.uint8) * 255, "L")
    with caplog.at_level(logging.WARNING, logger="affcorrs.inputs"):
        out = load_mask(p, (20, 30), name="part mask 'grasp'")
    assert out.shape == (20, 30)
    np.testing.assert_array_equal(out, m[1::2, 1::2])  # nearest samples pixel centres
    assert "resized with nearest neighbour" in caplog.text
    assert "part mask 'grasp' (m.png)" in caplog.text


def test_mask_size_mismatch_refused(tmp_path: Path) -> None:
    p = _save(tmp_path, "m.png", _mask(20, 20).astype(np.uint8) * 255, "L")
    with pytest.raises(InputError) as ei:
        load_mask(p, (20, 30), name="part mask 'grasp'")
    msg = str(ei.value)
    assert "20x20" in msg and "30x20" in msg and "part mask 'grasp' (m.png)" in msg


def test_mask_one_pixel_off_is_another_aspect_and_refused(tmp_path: Path) -> None:
    """A 127 x 96 mask for a 128 x 96 image would be stretched by 0.8%: refused, naming both sizes."""
    m = np.zeros((96, 127), np.uint8)
    m[30:60, 40:90] = 255
    p = _save(tmp_path, "m.png", m, "L")
    with pytest.raises(InputError) as ei:
        load_mask(p, (96, 128), name="part mask 'grasp'")
    msg = str(ei.value)
    assert "part mask 'grasp' (m.png) is 127x96 px" in msg and "the image is 128x96 px" in msg
    assert "another aspect ratio" in msg and "save the mask at the image's size" in ei.value.hint


@pytest.mark.parametrize("size", [(240, 320), (962, 1282)])
def test_mask_at_another_scale_is_resized_despite_rounding(size: tuple[int, int]) -> None:
    """The image halved (641 / 2 rounds to 320) or doubled: the same aspect at another size."""
    m = np.zeros(size, bool)
    m[size[0] // 4 : size[0] // 2, size[1] // 4 : size[1] // 2] = True
    out = load_mask(m, (481, 641))
    assert out.shape == (481, 641) and 0.05 < out.mean() < 0.08


def test_mask_empty_and_full() -> None:
    with pytest.raises(InputError, match="mask 'grasp' is empty: nothing to transfer"):
        load_mask(np.zeros((20, 30), np.uint8), (20, 30), name="mask 'grasp'")
    full = np.full((20, 30), 255, np.uint8)
    with pytest.raises(InputError, match="every pixel"):
        load_mask(full, (20, 30))
    assert load_mask(full, (20, 30), allow_full=True).all()


def test_mask_grey_level_refused(tmp_path: Path) -> None:
    grey = np.tile(np.arange(30, dtype=np.uint8) * 8, (20, 1))
    p = _save(tmp_path, "photo.png", grey, "L")
    with pytest.raises(InputError, match="looks like a grey-level image, not a binary mask"):
        load_mask(p, (20, 30))


def test_mask_jpeg_like_thresholded(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    m = _mask(64, 96)
    p = tmp_path / "m.jpg"
    Image.fromarray(m.astype(np.uint8) * 255, mode="L").save(p, quality=90)
    raw = np.asarray(Image.open(p))
    assert not np.isin(raw, (0, 255)).all()  # JPEG really introduced grey levels
    with caplog.at_level(logging.WARNING, logger="affcorrs.inputs"):
        out = load_mask(p, (64, 96))
    assert "thresholded at half the maximum" in caplog.text
    assert (out != m).mean() < 0.01


def test_mask_synthetic_near_binary_threshold() -> None:
    v = np.zeros((10, 100), dtype=np.uint8)  # 1000 pixels
    v[:, 50:] = 250
    v[0, :10] = 140  # 1% grey (> 32 from both 0 and 250), 99% near-binary
    v[0, 10] = 20  # near 0
    out = load_mask(v, (10, 100))
    assert out[0, :10].all() and not out[0, 10] and out[:, 50:].all()  # threshold 125
    v[1:4, :10] = 100  # now 4% grey: refused
    with pytest.raises(InputError, match="grey-level"):
        load_mask(v, (10, 100))


def test_mask_missing_and_corrupt(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        load_mask(tmp_path / "x.png", (2, 2))
    p = tmp_path / "m.png"
    p.write_text("hello")
    with pytest.raises(InputError):
        load_mask(p, (2, 2))


def test_mask_bad_shape_arg() -> None:
    with pytest.raises(ValueError):
        load_mask(_mask(), (20,))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- depth


def test_depth_16bit_png_mm(tmp_path: Path) -> None:
    d = np.array([[0, 1000], [1500, 65535]], dtype=np.uint16)
    p = _save(tmp_path, "d.png", d)
    out = load_depth(p, (2, 2))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[0.0, 1.0], [1.5, 65.535]], rtol=1e-6)


def test_depth_float_array_and_npy(tmp_path: Path) -> None:
    d = np.array([[0.5, 1.25]], dtype=np.float64)
    np.testing.assert_allclose(load_depth(d, None), d)
    p = tmp_path / "d.npy"
    np.save(p, d.astype(np.float32))
    np.testing.assert_allclose(load_depth(p, (1, 2)), d)


def test_depth_reads_within_the_pixel_cap_and_timeout_it_is_given(tmp_path: Path, monkeypatch) -> None:
    import affcorrs.inputs as inputs_mod

    d = np.full((6, 8), 700, np.uint16)
    d[0, 0] = 650
    Image.fromarray(d).save(tmp_path / "d.png")
    np.save(tmp_path / "d.npy", d.astype(np.float32) / 1000)
    for name in ("d.png", "d.npy"):
        assert load_depth(tmp_path / name, (6, 8), max_pixels=48).shape == (6, 8)
        with pytest.raises(InputError, match=r"= 48 (pixels|values), over the limit of 47"):
            load_depth(tmp_path / name, (6, 8), max_pixels=47)
    seen = []
    real = inputs_mod.read_file
    monkeypatch.setattr(inputs_mod, "read_file", lambda *a, **kw: seen.append(kw.get("timeout")) or real(*a, **kw))
    load_depth(tmp_path / "d.png", (6, 8), read_timeout=2.5)
    load_depth(tmp_path / "d.npy", (6, 8), read_timeout=3.5)
    assert seen == [2.5, 3.5]


def test_depth_8bit_refused(tmp_path: Path) -> None:
    p = _save(tmp_path, "d.png", np.full((2, 2), 9, np.uint8), "L")
    with pytest.raises(InputError, match="8-bit") as ei:
        load_depth(p, (2, 2))
    assert "16-bit PNG in millimetres" in ei.value.hint
    with pytest.raises(InputError, match="8-bit"):
        load_depth(np.full((2, 2), 9, np.uint8), None)


def test_depth_size_mismatch_and_bad_values() -> None:
    d = np.ones((2, 3), np.float32)
    with pytest.raises(InputError, match="3x2"):
        load_depth(d, (3, 2))
    with pytest.raises(InputError, match="negative"):
        load_depth(-d, None)
    with pytest.raises(InputError, match="all zero"):
        load_depth(np.zeros((2, 2), np.uint16), None)
    with pytest.raises(InputError, match="shape"):
        load_depth(np.ones((2, 2, 3), np.float32), None)


def test_depth_nonfinite_zeroed(caplog: pytest.LogCaptureFixture) -> None:
    d = np.array([[1.0, np.nan]], np.float32)
    with caplog.at_level(logging.WARNING, logger="affcorrs.inputs"):
        out = load_depth(d, None)
    np.testing.assert_array_equal(out, [[1.0, 0.0]])
    assert "non-finite" in caplog.text


def test_depth_scale_applies_to_integer_depth_only(tmp_path: Path) -> None:
    """Integers are raw units times the camera's depth_scale; floats are metres as they are, so
    metres loaded again stay metres (one conversion, wherever the loader is called)."""
    raw = np.full((10, 12), 700, np.uint16)
    raw[0, 0] = 0
    p = _save(tmp_path, "d.png", raw)
    z = load_depth(p, (10, 12), depth_scale=0.0005)
    assert z.dtype == np.float32 and z[1, 1] == pytest.approx(0.35) and z[0, 0] == 0
    assert load_depth(raw, None)[1, 1] == pytest.approx(0.7)  # millimetres by default
    np.testing.assert_array_equal(load_depth(z, None, depth_scale=0.0005), z)
    np.testing.assert_array_equal(load_depth(z, None), z)
    with pytest.raises(InputError, match="12x10"):
        load_depth(p, (10, 13), depth_scale=0.0005)


@pytest.mark.parametrize("bad", [0, -0.001, float("nan"), float("inf"), "0.001", True])
def test_depth_scale_must_be_a_positive_number(bad) -> None:
    with pytest.raises(InputError, match="depth_scale"):
        load_depth(np.full((4, 4), 700, np.uint16), None, depth_scale=bad)


def test_depth_saved_in_whole_metres_is_refused_with_the_fix(tmp_path: Path) -> None:
    """A 16-bit PNG of 0 / 1 (metres as integers) read as millimetres: median 1 mm, refused."""
    d = np.zeros((96, 128), np.uint16)
    d[:, 20:] = 1
    p = _save(tmp_path, "scene_depth.png", d)
    with pytest.raises(InputError) as ei:
        load_depth(p, (96, 128), name="target depth")
    msg = str(ei.value)
    assert "target depth (scene_depth.png)" in msg and "median valid depth is 0.001 m" in msg
    assert "16-bit PNG" in ei.value.hint and "float metres" in ei.value.hint and "depth_scale" in ei.value.hint


def test_depth_of_one_level_is_refused_even_at_a_plausible_median() -> None:
    """Metres saved as integers with the camera's depth_scale set to 1: a median of 1 m, but one
    valid value over the whole map: no sensor or renderer makes that."""
    d = np.ones((64, 64), np.uint16)
    d[:, 40:] = 0
    with pytest.raises(InputError, match=r"only 1 distinct valid value \(1\) over 2560 valid pixels \(median 1 m\)"):
        load_depth(d, None, depth_scale=1.0)
    d[0, 0] = 2  # two levels: coarse, but not that mistake
    assert load_depth(d, None, depth_scale=1.0).max() == 2.0
    assert load_depth(np.full((30, 30), 700, np.uint16), None).min() == pytest.approx(0.7)  # small: not judged


@pytest.mark.parametrize("value,median", [(700.0, "700 m"), (0.05, "0.05 m"), (15.0, "15 m")])
def test_float_depth_of_an_implausible_median_is_refused(value: float, median: str) -> None:
    """Float depth is metres: millimetres saved as floats (median 700 m) is refused, not warned about."""
    d = np.full((8, 8), value, np.float32)
    with pytest.raises(InputError, match=f"median valid depth is {median} .float depth is read as metres."):
        load_depth(d, None)
    assert load_depth(np.full((8, 8), 9.5, np.float32), None).max() == pytest.approx(9.5)


def test_depth_units_inverts_the_loader() -> None:
    for scale, top in ((0.001, 12_000), (0.0001, 65_536)):  # every unit up to 12 m / 6.5 m
        raw = np.arange(0, top, dtype=np.uint16).reshape(-1, 16 if top == 65_536 else 8)
        metres = load_depth(raw, None, depth_scale=scale)
        np.testing.assert_array_equal(depth_units(metres, scale), raw)
    assert depth_units(np.array([[np.nan, -1.0, 0.0, 70.0]])).tolist() == [[0, 0, 0, 65535]]


# ----------------------------------------------------------------------------- outputs


def test_atomic_dir_success_moves_files(tmp_path: Path) -> None:
    out = tmp_path / "nested" / "res"
    m = _mask()
    with AtomicOutputDir(out) as staging:
        assert staging.parent == tmp_path  # nearest existing ancestor (same filesystem)
        save_mask_png(staging / "grasp.png", m)
        save_npy(staging / "scores.npy", np.arange(3))
        save_json(staging / "sub" / "info.json", {"k": np.int64(3)})
        assert not out.exists()
    assert sorted(p.name for p in out.rglob("*")) == ["grasp.png", "info.json", "scores.npy", "sub"]
    assert not staging.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["nested"]
    np.testing.assert_array_equal(np.asarray(Image.open(out / "grasp.png")) == 255, m)


def test_atomic_dir_overwrites_and_keeps_others(tmp_path: Path) -> None:
    out = tmp_path / "res"
    out.mkdir()
    (out / "a.txt").write_text("old")
    (out / "keep.txt").write_text("keep")
    with AtomicOutputDir(out) as staging:
        (staging / "a.txt").write_text("new")
    assert (out / "a.txt").read_text() == "new"
    assert (out / "keep.txt").read_text() == "keep"


def test_atomic_dir_exception_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "res"
    with pytest.raises(RuntimeError):
        with AtomicOutputDir(out) as staging:
            (staging / "half.png").write_bytes(b"x")
            raise RuntimeError("boom")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_exception_keeps_existing(tmp_path: Path) -> None:
    out = tmp_path / "res"
    out.mkdir()
    (out / "a.txt").write_text("old")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError):
        with AtomicOutputDir(out) as staging:
            (staging / "a.txt").write_text("new")
            (staging / "b.txt").write_text("new")
            raise ValueError("fail")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["res"]


def test_atomic_dir_out_is_file(tmp_path: Path) -> None:
    f = tmp_path / "res"
    f.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        with AtomicOutputDir(f):
            pass


def test_save_helpers(tmp_path: Path) -> None:
    img = _rgb(4, 5)
    save_rgb_png(tmp_path / "i.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "i.png")), img)
    save_npy(tmp_path / "a.bin", np.eye(2))  # name kept verbatim
    np.testing.assert_array_equal(np.load(tmp_path / "a.bin"), np.eye(2))
    save_json(
        tmp_path / "j.json",
        {"z": np.float32(0.5), "a": [np.bool_(True)], "arr": np.arange(2), "nan": float("nan"), "p": tmp_path},
    )
    text = (tmp_path / "j.json").read_text()
    assert json.loads(text) == {"z": 0.5, "a": [True], "arr": [0, 1], "nan": None, "p": str(tmp_path)}
    assert text.index('"z"') < text.index('"a"')  # key order kept
    assert '\n  "z"' in text  # indent 2
    with pytest.raises(ValueError):
        save_mask_png(tmp_path / "m.png", np.full((2, 2), 3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "i.png", "j.json"]


# ----------------------------------------------------------------------------- the one reader


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
def test_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    fifo = tmp_path / "image.png"
    os.mkfifo(fifo)
    code = (
        "import sys\nfrom affcorrs.inputs import load_image\nfrom affcorrs.errors import InputError\n"
        "try:\n    load_image(sys.argv[1])\nexcept InputError as e:\n    print(e.message)\n"
    )
    r = subprocess.run([sys.executable, "-c", code, str(fifo)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "is a FIFO (named pipe), not a regular file" in r.stdout, r


def test_device_and_symlink_to_device_refused(tmp_path: Path) -> None:
    import os

    link = tmp_path / "zero.png"
    os.symlink("/dev/zero", link)
    for p in ("/dev/zero", link):
        with pytest.raises(InputError, match="is a device, not a regular file"):
            load_image(p)


def test_read_file_caps_bytes_and_confines(tmp_path: Path) -> None:
    import os

    from affcorrs.inputs import read_file

    (tmp_path / "root").mkdir()
    f = tmp_path / "root" / "a.bin"
    f.write_bytes(b"x" * 100)
    assert read_file(f, max_bytes=100) == b"x" * 100
    with pytest.raises(InputError, match="is 101 bytes, over the limit of 100"):
        f.write_bytes(b"x" * 101)
        read_file(f, max_bytes=100)
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"secret")
    os.symlink(outside, tmp_path / "root" / "link.bin")
    assert read_file(tmp_path / "root" / "link.bin") == b"secret"  # a user's own path may be a link
    with pytest.raises(InputError, match="symbolic link"):
        read_file(tmp_path / "root" / "link.bin", root=tmp_path / "root")
    with pytest.raises(InputError, match="lies outside"):
        read_file(outside, root=tmp_path / "root")
    os.link(outside, tmp_path / "root" / "hard.bin")
    with pytest.raises(InputError, match="hard link"):
        read_file(tmp_path / "root" / "hard.bin", root=tmp_path / "root")


def test_read_timeout(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    import affcorrs.inputs as aio

    f = tmp_path / "a.png"
    Image.fromarray(_rgb()).save(f)
    real = aio._regular_file_bytes

    def slow(*a, **k):
        time.sleep(2.0)
        return real(*a, **k)

    monkeypatch.setattr(aio, "_regular_file_bytes", slow)
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="could not be read within 0.2 s"):
        load_image(f, read_timeout=0.2)
    assert time.perf_counter() - t0 < 1.5


def test_huge_image_is_too_large_not_unreadable(tmp_path: Path, huge_png_bytes: bytes) -> None:
    """20000 x 20000 is over PIL's own bomb limit: still reported as too large, not unreadable."""
    p = tmp_path / "huge.png"
    p.write_bytes(huge_png_bytes)
    with pytest.raises(InputError, match="over the limit|too large"):
        load_image(p)
    with pytest.raises(InputError, match="over the limit|too large"):
        load_mask(p, (20000, 20000))


def test_npy_header_checked_before_the_array(tmp_path: Path) -> None:
    p = tmp_path / "d.npy"
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }"
    header += " " * (63 - len(header) % 64) + "\n"
    p.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + b"\0" * 16)
    with pytest.raises(InputError, match="over the limit"):
        load_depth(p, None)
    np.save(p, np.ones((4, 5), np.float32))
    p.write_bytes(p.read_bytes()[:-8])
    with pytest.raises(InputError, match="truncated or corrupt"):
        load_depth(p, None)
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="not a readable .npy|not numbers"):
        load_depth(p, None)


def test_written_files_get_the_umask_mode(tmp_path: Path) -> None:
    import os

    old = os.umask(0o022)
    try:
        paths = [
            save_json(tmp_path / "a.json", {"a": 1}),
            save_npy(tmp_path / "a.npy", np.zeros(3)),
            save_mask_png(tmp_path / "m.png", np.ones((2, 2), bool)),
        ]
    finally:
        os.umask(old)
    assert [oct(p.stat().st_mode & 0o777) for p in paths] == ["0o644"] * 3
