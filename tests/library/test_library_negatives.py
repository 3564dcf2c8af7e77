"""Negative entries: objects with none of the library's parts (``library add NAME IMAGE --negative``).

They are stored, listed, shown, exported, imported, checked and re-indexed like any entry; a
malformed ``negative`` in support.json is refused; they can never be a support to transfer from.
"""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
from PIL import Image

from affcorrs import AffCorrs
from affcorrs.cli import main
from affcorrs.errors import InputError
from affcorrs.library import Library, LibraryError, prepare_library_support
from helpers.library import TINY_CONFIG, add_mug, depth_mm, dump_json, write_pngs
from helpers.models import TINY_VIT
from helpers.scenes import make_scene

NEG_FIX = "choose a support with parts (affcorrs library list), or --support auto"


@pytest.fixture()
def lib(tmp_path):
    return Library(tmp_path / "lib")


def _ball(h: int = 96, w: int = 128) -> np.ndarray:
    """A plain disc on grey: an object with no parts."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.full((h, w, 3), 90, np.uint8)
    img[(yy - h // 2) ** 2 + (xx - w // 2) ** 2 < (h // 4) ** 2] = (30, 160, 60)
    return img


def add_ball(lib: Library, name: str = "ball", **kw):
    return lib.add(name, _ball(), negative=True, cls="ball", **kw)


# ---------------------------------------------------------------- the store


def test_add_get_list_a_negative(lib):
    e = add_ball(lib, depth=depth_mm(), notes="no handle")
    assert e.negative and e.parts == {} and e.skills == {} and e.keypoints == []
    add_mug(lib)
    got = lib.get("ball")
    assert got.negative and got.cls == "ball" and got.meta["notes"] == "no handle"
    assert np.array_equal(got.load_image(), _ball()) and np.array_equal(
        got.load_depth(), (depth_mm() / 1000.0).astype(np.float32)
    )
    assert got.load_masks() == {}
    got.verify()
    meta = json.loads((got.path / "support.json").read_text())
    assert meta["negative"] is True and meta["parts"] == {}
    assert not lib.get("mug").negative
    assert json.loads((lib.get("mug").path / "support.json").read_text())["negative"] is False
    rows = {e.name: e.summary() for e in lib.entries()}
    assert rows["ball"]["negative"] is True and rows["ball"]["parts"] == {}
    assert rows["mug"]["negative"] is False
    assert lib.names() == ["ball", "mug"] and lib.check() == []


def test_negative_refuses_parts_skills_keypoints(lib):
    img, parts = make_scene(0)
    with pytest.raises(InputError, match="negative .* but parts are given") as ei:
        lib.add("ball", img, parts, negative=True)
    assert "drop the parts (--part)" in ei.value.hint
    with pytest.raises(InputError, match="skills"):
        lib.add("ball", img, negative=True, skills={"grasp": "grasp"})
    with pytest.raises(InputError, match="keypoints"):
        lib.add("ball", img, negative=True, keypoints=[[10, 10]])
    with pytest.raises(InputError, match="negative must be True or False"):
        lib.add("ball", img, negative="yes")
    with pytest.raises(InputError, match="no support parts given") as ei:  # parts stay required otherwise
        lib.add("mug", img)
    assert "--negative" in ei.value.hint
    with pytest.raises(InputError, match="no support parts given"):
        lib.add("mug", img, {})
    assert lib.names() == []


def test_replace_a_support_by_a_negative_and_back(lib):
    add_mug(lib)
    e = lib.add("mug", _ball(), negative=True, replace=True)
    assert lib.get("mug").negative and e.meta["created"] == lib.get("mug").meta["created"]
    add_mug(lib, replace=True)
    assert not lib.get("mug").negative and set(lib.get("mug").parts) == {"grasp", "body"}


def test_export_import_keeps_a_negative(lib, tmp_path):
    add_ball(lib, depth=depth_mm())
    add_mug(lib)
    lib.export(["ball", "mug"], tmp_path / "ex")
    assert json.loads((tmp_path / "ex" / "ball" / "support.json").read_text())["negative"] is True
    assert not (tmp_path / "ex" / "ball" / "parts").exists()  # only the files support.json names
    other = Library(tmp_path / "other")
    assert sorted(other.import_dir(tmp_path / "ex")) == ["ball", "mug"]
    b = other.get("ball")
    assert b.negative and b.parts == {} and b.cls == "ball" and b.has_depth
    assert np.array_equal(b.load_image(), _ball())
    assert not other.get("mug").negative and other.check() == []


def test_check_and_rebuild_index_keep_a_negative(lib):
    add_ball(lib)
    add_mug(lib)
    assert lib.check() == []
    lib.db_path.unlink()
    for suffix in ("-wal", "-shm"):
        lib.db_path.with_name(lib.db_path.name + suffix).unlink(missing_ok=True)
    lib = Library(lib.root)
    assert lib.names() == []
    assert [p.message for p in lib.check()] == [
        "an intact support 'ball' missing from the index",
        "an intact support 'mug' missing from the index",
    ]
    assert lib.rebuild_index()["added"] == ["ball", "mug"]
    assert lib.get("ball").negative and not lib.get("mug").negative and lib.check() == []
    con = sqlite3.connect(lib.db_path)
    assert con.execute("SELECT parts FROM supports WHERE name = 'ball'").fetchone() == ("[]",)
    con.close()


def test_old_support_json_without_negative_is_a_positive(lib, tmp_path):
    """Entries written before negatives have no "negative" key: they stay supports."""
    add_mug(lib)
    lib.export(["mug"], tmp_path / "ex")
    p = tmp_path / "ex" / "mug" / "support.json"
    meta = json.loads(p.read_text())
    del meta["negative"]
    p.write_text(json.dumps(meta))
    other = Library(tmp_path / "other")
    other.import_dir(tmp_path / "ex")
    assert not other.get("mug").negative


def _edited_export(lib, tmp_path, name, edit):
    lib.export([name], tmp_path / "ex")
    p = tmp_path / "ex" / name / "support.json"
    meta = json.loads(p.read_text())
    edit(meta)
    p.write_text(json.dumps(meta))
    return tmp_path / "ex", p


def _set(key, value):
    return lambda m: m.__setitem__(key, value)


@pytest.mark.parametrize(
    ("entry", "edit", "message", "fix"),
    [
        ("ball", _set("negative", "yes"), "has a malformed 'negative'", "re-add the support"),
        ("ball", _set("negative", 1), "has a malformed 'negative'", "re-add the support"),
        ("ball", _set("negative", None), "has a malformed 'negative'", "re-add the support"),
        ("ball", _set("negative", False), "has no 'parts' and is not marked negative", "--negative --replace"),
        ("ball", _set("parts", None), "has no 'parts'", "re-add the support"),
        ("ball", _set("keypoints", [[10, 10]]), "is marked negative but has keypoints", "re-add the support"),
        ("mug", _set("negative", True), "is marked negative but has parts ['body', 'grasp']", "without --negative"),
        ("mug", lambda m: (m.pop("negative"), m.__setitem__("parts", {})), "has no 'parts' and is not", "--part"),
    ],
)
def test_malformed_negative_combos_are_refused(lib, tmp_path, entry, edit, message, fix):
    add_ball(lib)
    add_mug(lib)
    src, path = _edited_export(lib, tmp_path, entry, edit)
    other = Library(tmp_path / "other")
    with pytest.raises(LibraryError, match=f"library entry '{entry}': {path}") as ei:
        other.import_dir(src)
    assert message in ei.value.message and fix in ei.value.hint
    assert other.names() == []


def test_malformed_negative_in_the_library_is_refused_by_check_and_rebuild(lib):
    """An edited support.json is parsed strictly even by --rebuild-index (which trusts edits)."""
    e = add_ball(lib)
    p = e.path / "support.json"
    meta = json.loads(p.read_text())
    meta["negative"] = "true"
    p.write_text(json.dumps(meta))
    assert [str(x) for x in lib.check()] == [
        "ball: its support.json was changed outside the library (sha256 differs from the index)"
    ]
    assert lib.rebuild_index() == {"kept": [], "added": [], "dropped": ["ball"]}
    (problem,) = lib.check()
    assert problem.entry == f"entries/{e.path.name}" and "support.json has a malformed 'negative'" in problem.message
    assert e.path.is_dir()  # reported, never deleted


# ---------------------------------------------------------------- never a support


def test_a_negative_is_never_a_support(lib, tiny_vit_file):
    add_ball(lib)
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    with pytest.raises(LibraryError, match="'ball' is a negative entry \\(an object without parts\\)") as ei:
        prepare_library_support(lib, model, "ball")
    assert "it cannot be a support" in ei.value.message and ei.value.hint == NEG_FIX
    with pytest.raises(LibraryError, match="cannot be a support"):
        lib.get("ball").check_support()
    add_mug(lib)
    assert lib.get("mug").check_support().name == "mug"


def test_service_refuses_a_negative_support_with_400(lib, tiny_vit_file):
    pytest.importorskip("fastapi")
    pytest.importorskip("httpx")
    from fastapi.testclient import TestClient

    from affcorrs.serve.app import ServiceSettings, create_app
    from helpers.server import b64png

    add_ball(lib)
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    app = create_app(ServiceSettings(library=lib.root, model=model, max_request_bytes=2_000_000, max_pixels=200_000))
    target, _ = make_scene(6, seed=1)
    with TestClient(app, base_url="http://127.0.0.1") as client:
        r = client.post("/v1/transfer", json={"support": "ball", "target": b64png(target)})
    assert r.status_code == 400, r.text
    assert "'ball' is a negative entry" in r.json()["error"] and r.json()["hint"] == NEG_FIX


# ---------------------------------------------------------------- the command line


@pytest.fixture()
def files(tmp_path):
    f = write_pngs(tmp_path / "in")
    f["cfg"] = dump_json(tmp_path / "cfg.json", TINY_CONFIG)
    f["lib"] = tmp_path / "lib"
    f["ball"] = tmp_path / "in" / "ball.png"
    Image.fromarray(_ball()).save(f["ball"])
    return f


def _lib(f, *argv):
    return main(["library", "--library", str(f["lib"]), *map(str, argv)])


@pytest.mark.slow
def test_cli_add_negative_list_show(files, tmp_path, capsys):
    assert _lib(files, "add", "ball", files["ball"], "--negative", "--class", "ball") == 0
    assert "added 'ball' (negative: no parts)" in capsys.readouterr().out
    assert _lib(files, "add", "mug", files["support"], "--part", f"grasp={files['grasp']}") == 0
    capsys.readouterr()
    assert _lib(files, "list") == 0
    lines = {ln.split()[0]: ln for ln in capsys.readouterr().out.splitlines()}
    assert lines["ball"].endswith("(negative)") and "ball" in lines["ball"].split()[1]
    assert "(negative)" not in lines["mug"] and lines["mug"].endswith("grasp->grasp")
    assert _lib(files, "list", "--json") == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["ball"]["negative"] is True and rows["ball"]["parts"] == {}
    assert rows["mug"]["negative"] is False
    assert _lib(files, "show", "ball") == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["negative"] is True and shown["class"] == "ball"
    assert _lib(files, "export", "ball", "--to", tmp_path / "ex") == 0
    assert _lib(files, "remove", "ball") == 0
    assert _lib(files, "import", tmp_path / "ex") == 0
    assert Library(files["lib"]).get("ball").negative
    assert _lib(files, "check") == 0
    assert "2 support(s) checked; 0 problem(s)" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--part", "grasp={grasp}"], "--part"),
        (["--skill", "grasp=grasp"], "--skill"),
        (["--keypoint", "10,10"], "--keypoint"),
    ],
)
def test_cli_negative_with_part_is_refused(files, capsys, extra, named):
    argv = [a.format(grasp=files["grasp"]) for a in extra]
    assert _lib(files, "add", "ball", files["ball"], "--negative", *argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"affcorrs: error: --negative cannot be combined with {named}") and "fix:" in err
    assert "Traceback" not in err and Library(files["lib"]).names() == []


def test_cli_add_needs_part_or_negative(files, capsys):
    assert _lib(files, "add", "mug", files["support"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affcorrs: error: no --part given") and "--negative" in err
    assert Library(files["lib"]).names() == []


def test_cli_transfer_refuses_a_negative_support(files, tmp_path, capsys, tiny_vit_file):
    assert _lib(files, "add", "ball", files["ball"], "--negative") == 0
    capsys.readouterr()
    common = ["--backbone", TINY_VIT, "--weights", str(tiny_vit_file), "--config", str(files["cfg"])]
    out = tmp_path / "out"
    argv = ["transfer", "--support", "ball", str(files["target"]), "--library", str(files["lib"]), "--out", str(out)]
    assert main([*argv, *common]) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        "affcorrs: error: 'ball' is a negative entry (an object without parts): it cannot be a support"
    )
    assert f"fix: {NEG_FIX}" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_skill_refuses_a_negative_support(files, tmp_path, capsys):
    assert _lib(files, "add", "ball", files["ball"], "--negative") == 0
    capsys.readouterr()
    cam = dump_json(tmp_path / "cam.json", {"fx": 100.0, "fy": 100.0, "cx": 63.5, "cy": 47.5, "depth_scale": 0.001})
    depth = tmp_path / "d.png"
    Image.fromarray(depth_mm()).save(depth)
    argv = ["skill", "--support", "ball", str(files["target"]), "--library", str(files["lib"])]
    out = tmp_path / "out"
    assert main([*argv, "--depth", str(depth), "--camera", str(cam), "--out", str(out), "--weights", "random"]) == 2
    err = capsys.readouterr().err
    assert "'ball' is a negative entry" in err and f"fix: {NEG_FIX}" in err and "Traceback" not in err
    assert not out.exists()
