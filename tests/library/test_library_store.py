"""The library store: round trips, exchange folders, names, tampered entries, interrupted writes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from affcorrs.errors import InputError, SkillError
from affcorrs.library import ExistsError, Library, LibraryError, NotFoundError
from helpers.library import add_mug, camera_dict, depth_mm
from helpers.scenes import make_scene


@pytest.fixture()
def lib(tmp_path):
    return Library(tmp_path / "lib")


def test_round_trip_keeps_everything(lib):
    img, parts = make_scene(0)
    e = lib.add(
        "mug",
        img,
        parts,
        cls="mug",
        depth=depth_mm(),
        camera=camera_dict(),
        notes="a red mug",
        keypoints=[[50, 90]],
        skills={"body": "contain"},
    )
    got = lib.get("mug")
    assert np.array_equal(got.load_image(), img)
    masks = got.load_masks()
    assert set(masks) == {"grasp", "body"}
    assert all(np.array_equal(masks[k], parts[k]) for k in parts)
    depth = got.load_depth()  # metres, from the PNG's millimetres
    assert depth.dtype == np.float32 and np.array_equal(depth, (depth_mm() / 1000.0).astype(np.float32))
    assert got.load_camera().to_dict() == camera_dict()
    assert got.skills == {"grasp": "grasp", "body": "contain"}
    assert got.cls == "mug" and got.keypoints == [[50.0, 90.0]] and got.meta["notes"] == "a red mug"
    assert got.meta["created"] == e.meta["created"] and got.meta["updated"] >= got.meta["created"]
    assert lib.names() == ["mug"] and lib.check() == []
    # plain files: the JSON names PNGs any program can read
    meta = json.loads((got.path / "support.json").read_text())
    assert meta["parts"]["grasp"]["mask"] == "parts/grasp.png"
    assert np.asarray(Image.open(got.path / "depth.png")).dtype == np.uint16
    assert not list(lib.root.rglob("*.pkl")) and not list(lib.root.rglob("*.pickle"))


def test_add_existing_needs_replace_and_keeps_created(lib):
    first = add_mug(lib)
    with pytest.raises(ExistsError, match="already in the library"):
        add_mug(lib)
    second = add_mug(lib, replace=True, notes="again")
    assert second.meta["created"] == first.meta["created"] and second.meta["notes"] == "again"
    assert not first.path.exists() and len(list((lib.root / "entries").iterdir())) == 1


def test_remove_and_not_found(lib):
    add_mug(lib)
    lib.remove("mug")
    assert lib.names() == [] and list((lib.root / "entries").iterdir()) == []
    with pytest.raises(NotFoundError, match="no support 'mug'"):
        lib.get("mug")
    with pytest.raises(NotFoundError):
        lib.remove("mug")


@pytest.mark.parametrize("name", ["", "../x", "a/b", ".hidden", "x" * 65, "sp ace"])
def test_bad_names_are_refused(lib, name):
    img, parts = make_scene(0)
    with pytest.raises(InputError, match="support name"):
        lib.add(name, img, parts)


def test_long_names_are_cut_in_the_message():
    from affcorrs.library.store import check_name, check_part_name

    for check, what in ((check_name, "support"), (check_part_name, "part")):
        with pytest.raises(InputError) as e:
            check("n" * 5000)
        assert e.value.message == f"{what} name '" + "n" * 76 + "... is not valid"


def test_bad_parts_are_refused(lib):
    img, parts = make_scene(0)
    with pytest.raises(InputError, match="part name 'overlay'"):
        lib.add("m", img, {"overlay": parts["grasp"]})
    with pytest.raises(InputError, match="part mask 'grasp' is empty"):
        lib.add("m", img, {"grasp": np.zeros_like(parts["grasp"])})
    with pytest.raises(SkillError, match="unknown skill"):
        lib.add("m", img, parts, skills={"grasp": "poke"})
    assert lib.names() == []


def test_export_import_round_trip(lib, tmp_path):
    add_mug(lib, camera=camera_dict())
    add_mug(lib, "mug2", depth=depth_mm())
    lib.export(["mug", "mug2"], tmp_path / "ex")
    assert sorted(p.name for p in (tmp_path / "ex").iterdir()) == ["mug", "mug2"]
    other = Library(tmp_path / "other")
    assert other.import_dir(tmp_path / "ex") == ["mug", "mug2"]
    a, b = lib.get("mug2"), other.get("mug2")
    assert np.array_equal(a.load_depth(), b.load_depth())
    assert all(np.array_equal(a.load_mask(p), b.load_mask(p)) for p in a.parts)
    assert other.get("mug").load_camera().to_dict() == camera_dict()
    # a rerun of a finished import succeeds and leaves the equal supports as they are
    folders = sorted(p.name for p in other.entries_dir.iterdir())
    generation = other.generation()
    assert other.import_dir(tmp_path / "ex") == ["mug", "mug2"]
    assert sorted(p.name for p in other.entries_dir.iterdir()) == folders and other.generation() == generation
    # a support of another content under a name the library has is refused, and nothing is imported
    meta = json.loads((tmp_path / "ex" / "mug2" / "support.json").read_text())
    (tmp_path / "ex" / "mug2" / "support.json").write_text(json.dumps({**meta, "notes": "other"}))
    with pytest.raises(ExistsError, match="'mug2' is already in the library") as ei:
        other.import_dir(tmp_path / "ex")
    assert "--replace" in ei.value.hint and other.get("mug2").meta["notes"] == ""
    assert other.import_dir(tmp_path / "ex", replace=True) == ["mug", "mug2"]
    assert other.get("mug2").meta["notes"] == "other"


def _tamper(path, kind):
    if kind == "missing":
        (path / "parts" / "grasp.png").unlink()
    elif kind == "wrong-size":
        Image.fromarray(np.full((10, 10), 255, np.uint8)).save(path / "parts" / "grasp.png")
    elif kind == "bad-json":
        (path / "support.json").write_text("{not json")
    elif kind == "changed":
        img = np.asarray(Image.open(path / "image.png")).copy()
        img[0, 0] ^= 1
        Image.fromarray(img).save(path / "image.png")


@pytest.mark.parametrize(
    "kind,match",
    [
        ("missing", "its part 'grasp' mask file parts/grasp.png is missing"),
        ("wrong-size", "changed outside the library"),
        ("bad-json", "its support.json was changed outside the library"),
        ("changed", "its image file image.png was changed outside the library"),
    ],
)
def test_tampered_entry_is_named(lib, kind, match):
    add_mug(lib)
    add_mug(lib, "fine")
    _tamper(lib.get("mug").path, kind)
    with pytest.raises(LibraryError, match="library entry 'mug'") as ei:
        lib.get("mug").verify()
    assert match in ei.value.message
    problems = lib.check()
    assert [p.entry for p in problems] == ["mug"] and match in problems[0].message
    lib.get("fine").verify()


def test_wrong_size_mask_without_sha_is_named(lib, tmp_path):
    """A foreign folder whose support.json was edited to drop a mask's sha256 still fails on the size."""
    add_mug(lib)
    lib.export(["mug"], tmp_path / "x")
    folder = tmp_path / "x" / "mug"
    Image.fromarray(np.full((10, 10), 255, np.uint8)).save(folder / "parts" / "grasp.png")
    meta = json.loads((folder / "support.json").read_text())
    del meta["parts"]["grasp"]["sha256"]
    (folder / "support.json").write_text(json.dumps(meta))
    with pytest.raises(LibraryError, match=r"part 'grasp' mask parts/grasp.png is 10x10 px, the image is 128x96"):
        Library(tmp_path / "other").import_dir(folder)


def test_interrupted_write_leaves_index_consistent(lib, monkeypatch):
    add_mug(lib)
    import affcorrs.library.store as store

    def boom(*a, **k):
        raise KeyboardInterrupt  # a kill between the files and the index

    monkeypatch.setattr(store.os, "rename", boom)
    with pytest.raises(KeyboardInterrupt):
        add_mug(lib, "mug2")
    with pytest.raises(KeyboardInterrupt):
        add_mug(lib, replace=True, notes="lost")
    monkeypatch.undo()
    assert lib.names() == ["mug"] and lib.get("mug").meta["notes"] == ""
    lib.get("mug").verify()
    assert [p for p in lib.check() if not p.fixable] == []


def test_raw_depth_is_read_with_its_cameras_depth_scale(tmp_path):
    """Raw depth in units of 0.1 mm with a camera saying so: the entry keeps millimetres, its camera
    says millimetres, and the depth reads back as the same metres."""
    lib = Library(tmp_path / "lib")
    cam = {**camera_dict(), "depth_scale": 0.0001}
    raw = (depth_mm().astype(np.uint32) * 10).astype(np.uint16)  # 6000..6950 units of 0.1 mm
    entry = add_mug(lib, depth=raw, camera=cam)
    z = entry.load_depth()
    assert z.dtype == np.float32
    np.testing.assert_allclose(z, depth_mm().astype(np.float64) / 1000.0, atol=1e-6)
    assert entry.load_camera().depth_scale == 0.001
