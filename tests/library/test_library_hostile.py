"""The library under a hostile or damaged folder: edited index rows, a lost or corrupt index,
tampered support.json files, linked and special files in imports, image bombs, odd names."""

from __future__ import annotations

import io
import json
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affcorrs.errors import InputError
from affcorrs.library import Library, LibraryError
from helpers.library import add_mug
from helpers.scenes import make_scene


@pytest.fixture()
def lib(tmp_path):
    return Library(tmp_path / "lib")


@pytest.fixture()
def outside(tmp_path):
    """A folder beside the library that nothing may touch."""
    d = tmp_path / "x"
    d.mkdir()
    (d / "keep.txt").write_text("precious")
    return d


def _set_dir(lib: Library, name: str, value: str) -> None:
    con = sqlite3.connect(lib.db_path)
    con.execute("UPDATE supports SET dir = ? WHERE name = ?", (value, name))
    con.commit()
    con.close()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "affcorrs.cli", *args], capture_output=True, text=True, timeout=120)


# ---------------------------------------------------------------- index rows naming folders elsewhere


@pytest.mark.parametrize("how", ["relative", "absolute", "nested"])
def test_index_dir_outside_entries_is_never_read_or_deleted(lib, outside, how):
    add_mug(lib)
    value = {"relative": "../../x", "absolute": str(outside), "nested": "mug.0123456789ab/../../../x"}[how]
    _set_dir(lib, "mug", value)
    with pytest.raises(LibraryError, match="not a folder directly under entries/"):
        lib.get("mug")
    with pytest.raises(LibraryError, match="not a folder directly under entries/"):
        add_mug(lib, replace=True)
    assert (outside / "keep.txt").read_text() == "precious"
    lib.remove("mug")  # the row goes; nothing outside the library is deleted
    assert lib.names() == [] and (outside / "keep.txt").read_text() == "precious"


def test_entry_folder_that_is_a_link_out_is_refused(lib, outside):
    e = add_mug(lib)
    real = e.path.name
    import shutil

    shutil.rmtree(e.path)
    os.symlink(outside, lib.entries_dir / real)
    with pytest.raises(LibraryError, match="link out of the library"):
        lib.get("mug")
    lib.remove("mug")
    assert (outside / "keep.txt").read_text() == "precious"


def test_service_delete_with_an_edited_index_deletes_nothing_outside(tmp_path, outside, tiny_vit_file):
    from fastapi.testclient import TestClient

    from affcorrs import AffCorrs
    from affcorrs.serve.app import ServiceSettings, create_app
    from helpers.library import TINY_CONFIG
    from helpers.models import TINY_VIT

    tiny_model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)

    lib = Library(tmp_path / "lib")
    add_mug(lib)
    _set_dir(lib, "mug", "../../x")
    app = create_app(ServiceSettings(library=lib.root, model=tiny_model))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        assert c.get("/v1/supports/mug").status_code == 400
        assert c.delete("/v1/supports/mug").status_code == 200
    assert (outside / "keep.txt").read_text() == "precious"


# ---------------------------------------------------------------- a lost, emptied or corrupt index


@pytest.mark.parametrize("how", ["deleted", "emptied"])
def test_lost_index_is_rebuilt_and_never_wiped(tmp_path, how):
    lib = Library(tmp_path / "lib")
    add_mug(lib)
    add_mug(lib, "mug2", notes="second")
    folders = sorted(p.name for p in lib.entries_dir.iterdir())
    if how == "deleted":
        lib.db_path.unlink()
    else:
        lib.db_path.write_bytes(b"")
    lib = Library(tmp_path / "lib")
    problems = lib.check(fix=True)
    assert sorted(p.entry for p in problems) == [f"entries/{f}" for f in folders]
    assert all(p.rebuild and not p.fixable and "missing from the index" in p.message for p in problems)
    assert sorted(p.name for p in lib.entries_dir.iterdir()) == folders  # --fix deleted nothing
    changed = lib.rebuild_index()
    assert changed == {"kept": [], "added": ["mug", "mug2"], "dropped": []}
    assert lib.names() == ["mug", "mug2"] and lib.check() == []
    assert lib.get("mug2").meta["notes"] == "second"
    lib.get("mug").verify()


def test_check_fix_removes_an_unused_copy_but_rebuild_keeps_the_indexed_one(lib):
    e1 = add_mug(lib)
    # a kill after a replace's commit leaves the old folder: simulate it with a copy under a new id
    import shutil

    copy = lib.entries_dir / "mug.aaaaaaaaaaaa"
    shutil.copytree(e1.path, copy)
    assert lib.rebuild_index() == {"kept": ["mug"], "added": [], "dropped": []}
    assert lib.get("mug").path == e1.path
    problems = lib.check(fix=True)
    assert [(p.entry, p.fixable) for p in problems] == [("entries/mug.aaaaaaaaaaaa", True)]
    assert not copy.exists() and e1.path.exists() and lib.check() == []


def _corrupt(path: Path, where: str) -> None:
    data = bytearray(path.read_bytes())
    if where == "header":
        data[0:100] = b"\x5a" * 100
    else:  # a damaged page: every page after the first overwritten
        page = int.from_bytes(data[16:18], "big") or 65536
        for i in range(page, len(data)):
            data[i] = 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("where", ["header", "page"])
def test_corrupt_index_gives_clear_errors_and_is_rebuilt(tmp_path, where, files_for_cli, capsys):
    from affcorrs.cli import main

    root = tmp_path / "lib"
    lib = Library(root)
    for i in range(3):
        add_mug(lib, f"mug{i}")
    _corrupt(lib.db_path, where)
    capsys.readouterr()
    for args in (["check"], ["list"], ["show", "mug0"], ["remove", "mug0"]):
        code = main(["library", "--library", str(root), *args])  # an escaping sqlite3 error fails the test
        out = capsys.readouterr()
        assert code in (1, 2), (args, out)
        assert "sqlite3." not in out.err, (args, out.err)
        assert "damaged" in out.out + out.err and "--rebuild-index" in out.out + out.err, (args, out)
    code = main(
        [
            "transfer",
            "--support",
            "mug0",
            str(files_for_cli["target"]),
            "--library",
            str(root),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 2 and "--rebuild-index" in capsys.readouterr().err
    assert main(["library", "--library", str(root), "check", "--rebuild-index"]) == 0
    assert "3 support(s) checked; 0 problem(s)" in capsys.readouterr().out
    assert list(root.glob("index.sqlite.damaged-*")), "the damaged index is kept"
    assert Library(root).names() == ["mug0", "mug1", "mug2"]


@pytest.fixture()
def files_for_cli(tmp_path):
    from helpers.library import write_pngs

    return write_pngs(tmp_path / "in")


# ---------------------------------------------------------------- support.json covered by the index's digest


@pytest.mark.parametrize("edit", ["skill", "class"])
def test_edited_support_json_is_detected(lib, edit, tmp_path):
    e = add_mug(lib)
    meta = json.loads((e.path / "support.json").read_text())
    if edit == "skill":
        meta["parts"]["grasp"]["skill"] = "contain"
    else:
        meta["class"] = "knife"
    (e.path / "support.json").write_text(json.dumps(meta, indent=2) + "\n")
    with pytest.raises(LibraryError, match="support.json was changed outside the library"):
        lib.get("mug")
    assert [p.entry for p in lib.check()] == ["mug"]
    # a deliberate edit can be accepted: the rebuilt index trusts the entry as it is now
    lib.rebuild_index()
    assert lib.get("mug").cls == ("knife" if edit == "class" else "mug")


def test_index_written_before_digests_is_upgraded(lib):
    add_mug(lib)
    con = sqlite3.connect(lib.db_path)
    con.execute("ALTER TABLE supports DROP COLUMN meta_sha256")
    con.commit()
    con.close()
    lib = Library(lib.root)
    assert lib.get("mug").cls == "mug"
    e = lib.get("mug")
    meta = json.loads((e.path / "support.json").read_text())
    meta["class"] = "knife"
    (e.path / "support.json").write_text(json.dumps(meta))
    with pytest.raises(LibraryError, match="changed outside the library"):
        lib.get("mug")


# ---------------------------------------------------------------- import: links, special files, bombs, archives


@pytest.fixture()
def exported(lib, tmp_path):
    add_mug(lib)
    lib.export(["mug"], tmp_path / "ex")
    return tmp_path / "ex" / "mug"


def _import(folder: Path, tmp_path: Path, **kw):
    return Library(tmp_path / "other", **kw).import_dir(folder)


def test_import_refuses_a_symlink_to_dev_zero(exported, tmp_path):
    (exported / "image.png").unlink()
    os.symlink("/dev/zero", exported / "image.png")
    t0 = time.perf_counter()
    with pytest.raises(LibraryError, match="symbolic link"):
        _import(exported, tmp_path)
    assert time.perf_counter() - t0 < 5


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
def test_import_of_a_fifo_does_not_hang(exported, tmp_path):
    (exported / "image.png").unlink()
    os.mkfifo(exported / "image.png")
    code = (
        "import sys; from affcorrs.library import Library; from affcorrs.errors import AffCorrsError\n"
        "try:\n    Library(sys.argv[2]).import_dir(sys.argv[1])\n"
        "except AffCorrsError as e:\n    print(e.message); sys.exit(3)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(exported), str(tmp_path / "other")], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 3 and "FIFO" in r.stdout, r


def test_import_refuses_a_linked_folder_out(exported, tmp_path):
    import shutil

    shutil.rmtree(exported / "parts")
    os.symlink("/etc", exported / "parts")
    meta = json.loads((exported / "support.json").read_text())
    meta["parts"]["grasp"]["mask"] = "parts/passwd"
    (exported / "support.json").write_text(json.dumps(meta))
    with pytest.raises(LibraryError, match="symbolic link"):
        _import(exported, tmp_path)


def test_import_refuses_a_hard_link_to_a_file_outside(exported, tmp_path):
    outside = tmp_path / "secret.png"
    os.replace(exported / "parts" / "grasp.png", outside)
    os.link(outside, exported / "parts" / "grasp.png")
    with pytest.raises(LibraryError, match="hard link"):
        _import(exported, tmp_path)


def test_import_refuses_a_linked_support_folder(exported, tmp_path):
    holder = tmp_path / "holder"
    holder.mkdir()
    os.symlink(exported, holder / "mug")
    with pytest.raises(InputError, match="symbolic link"):
        _import(holder, tmp_path)


@pytest.fixture(scope="module")
def png_13000() -> bytes:
    """A 13000 x 13000 one-bit PNG of a few hundred KB: under PIL's own bomb limit, so only the
    library's checks refuse it."""
    buf = io.BytesIO()
    Image.new("1", (13000, 13000)).save(buf, format="PNG")
    return buf.getvalue()


@pytest.mark.slow
def test_import_checks_the_pixel_count_before_decoding(exported, tmp_path, png_13000):
    """A 13000 x 13000 PNG of a few hundred KB, with matching sizes in support.json."""
    (exported / "image.png").write_bytes(png_13000)
    meta = json.loads((exported / "support.json").read_text())
    meta["image"].update(height=13000, width=13000)
    meta["image"].pop("sha256")
    (exported / "support.json").write_text(json.dumps(meta))
    t0 = time.perf_counter()
    with pytest.raises(LibraryError, match="over the limit of 40,000,000 pixels"):
        _import(exported, tmp_path)
    assert time.perf_counter() - t0 < 2


def test_import_checks_a_mask_header_against_the_image(exported, tmp_path, png_13000):
    """A mask whose header is larger than the support's image is refused before it is decoded."""
    (exported / "parts" / "grasp.png").write_bytes(png_13000)
    meta = json.loads((exported / "support.json").read_text())
    meta["parts"]["grasp"].pop("sha256")
    (exported / "support.json").write_text(json.dumps(meta))
    with pytest.raises(LibraryError, match="over the limit of 12,288"):
        _import(exported, tmp_path)


def test_import_of_an_archive_says_a_folder_is_expected(exported, tmp_path):
    import tarfile

    tar = tmp_path / "mug.tar"
    with tarfile.open(tar, "w") as t:
        t.add(exported, arcname="mug")
    with pytest.raises(InputError, match="is a file, not a folder") as ei:
        _import(tar, tmp_path)
    assert "tar -xf" in ei.value.hint
    with pytest.raises(InputError, match="does not exist"):
        _import(tmp_path / "nothing", tmp_path)


def test_export_writes_only_the_files_the_entry_names(lib, tmp_path):
    e = add_mug(lib)
    (tmp_path / "secret").write_text("secret")
    os.symlink(tmp_path / "secret", e.path / "extra.txt")
    lib.export(["mug"], tmp_path / "ex")
    got = sorted(
        str(p.relative_to(tmp_path / "ex" / "mug")) for p in (tmp_path / "ex" / "mug").rglob("*") if p.is_file()
    )
    assert got == ["image.png", "parts/body.png", "parts/grasp.png", "support.json"]


# ---------------------------------------------------------------- names


@pytest.mark.parametrize("name", ["evil\n", "mug\n", "a\nb", "x\r"])
def test_names_ending_in_a_newline_are_refused(lib, name):
    img, parts = make_scene(0)
    with pytest.raises(InputError, match="support name"):
        lib.add(name, img, parts)
    with pytest.raises(InputError, match="part name"):
        lib.add("m", img, {name: parts["grasp"]})
    with pytest.raises(InputError, match="object class"):
        lib.add("m", img, parts, cls=name)
    assert lib.names() == [] and list(lib.entries_dir.iterdir()) == []


@pytest.mark.parametrize(
    "argv",
    [
        ["transfer", "s.png", "t.png", "--part", "grasp\n=m.png"],
        ["skill", "s.png", "t.png", "--part", "grasp\n=m.png", "--depth", "d.png"],
    ],
)
def test_cli_part_names_are_matched_whole(argv, capsys):
    from affcorrs.cli import main

    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 2 and "part name" in capsys.readouterr().err


# ---------------------------------------------------------------- output to a closed pipe


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
def test_show_into_a_closed_pipe_prints_no_traceback(lib):
    add_mug(lib)
    r, w = os.pipe()
    os.close(r)
    p = subprocess.run(
        [sys.executable, "-m", "affcorrs.cli", "library", "--library", str(lib.root), "show", "mug"],
        stdout=w,
        stderr=subprocess.PIPE,
        text=True,
        timeout=60,
    )
    os.close(w)
    assert p.returncode == 141 and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr


def test_many_supports_round_trip_after_rebuild(lib):
    for i in range(4):
        add_mug(lib, f"m{i}")
    lib.db_path.unlink()
    lib = Library(lib.root)
    lib.rebuild_index()
    assert lib.names() == [f"m{i}" for i in range(4)]
    img, parts = make_scene(0)
    assert all(np.array_equal(lib.get(f"m{i}").load_image(), img) for i in range(4))


def test_a_write_killed_before_its_commit_is_a_fixable_leftover(lib):
    """A SIGKILL between the rename into entries/ and the index commit leaves a complete folder
    still marked pending: --fix removes it; an intact folder without the marker is kept."""
    import shutil

    from affcorrs.library.store import PENDING

    e = add_mug(lib)
    assert not (e.path / PENDING).exists()  # removed once committed
    killed = lib.entries_dir / "mug2.bbbbbbbbbbbb"
    shutil.copytree(e.path, killed)
    meta = json.loads((killed / "support.json").read_text())
    (killed / "support.json").write_text(json.dumps({**meta, "name": "mug2"}))
    (killed / PENDING).write_bytes(b"")
    (p,) = lib.check()
    assert p.entry == f"entries/{killed.name}" and p.fixable and "interrupted write" in p.message
    # a lost index then: the committed entry is restored, the pending one is taken only for want of another
    lib.db_path.unlink()
    lib = Library(lib.root)
    assert lib.rebuild_index()["added"] == ["mug", "mug2"]
    assert not (killed / PENDING).exists() and lib.check() == []


def test_a_delete_killed_midway_leaves_no_half_folder_in_entries(lib, monkeypatch):
    """A replace or remove killed while deleting the old folder: the folder was moved into
    .staging/ first, so entries/ holds only intact folders and --fix cleans the rest."""
    import affcorrs.library.store as store

    first = add_mug(lib)

    def killed(path, ignore_errors=False):  # the kill lands inside the deletion of the old folder
        if not (Path(path) / "support.json").exists():
            return  # the write's own staging folder, already renamed away
        (Path(path) / "support.json").unlink()
        raise KeyboardInterrupt

    monkeypatch.setattr(store.shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        add_mug(lib, replace=True, notes="new")
    monkeypatch.undo()
    assert not first.path.exists()
    assert [p.name for p in lib.entries_dir.iterdir()] == [lib.get("mug").path.name]
    assert lib.get("mug").meta["notes"] == "new"
    problems = lib.check()
    assert problems and all(p.fixable and p.entry.startswith(".staging/") for p in problems)
    lib.check(fix=True)
    assert lib.check() == []
