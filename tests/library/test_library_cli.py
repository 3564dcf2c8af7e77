"""``affcorrs library ...`` and ``transfer`` / ``skill --support NAME``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from affcorrs.cli import main
from affcorrs.library import Library
from helpers.library import TINY_CONFIG, dump_json, write_pngs
from helpers.models import TINY_VIT


@pytest.fixture()
def files(tmp_path):
    f = write_pngs(tmp_path / "in")
    f["cfg"] = dump_json(tmp_path / "cfg.json", TINY_CONFIG)
    f["lib"] = tmp_path / "lib"
    return f


def _lib(f, *argv):
    return main(["library", "--library", str(f["lib"]), *map(str, argv)])


def test_add_list_show_remove_export_import(files, tmp_path, capsys, monkeypatch):
    assert (
        _lib(
            files,
            "add",
            "mug",
            files["support"],
            "--part",
            f"grasp={files['grasp']}",
            "--part",
            f"body={files['body']}",
            "--class",
            "mug",
            "--skill",
            "body=contain",
        )
        == 0
    )
    monkeypatch.setenv("AFFCORRS_LIBRARY", str(files["lib"]))  # the env var names the same library
    assert main(["library", "list"]) == 0
    assert "mug" in capsys.readouterr().out
    assert main(["library", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["parts"] == {"grasp": "grasp", "body": "contain"} and rows[0]["class"] == "mug"
    assert main(["library", "show", "mug", "--library", str(files["lib"])]) == 0
    assert json.loads(capsys.readouterr().out)["size"] == [96, 128]
    assert _lib(files, "export", "mug", "--to", tmp_path / "ex") == 0
    assert (tmp_path / "ex" / "mug" / "support.json").is_file()
    assert _lib(files, "remove", "mug") == 0
    assert _lib(files, "show", "mug") == 2
    assert "no support 'mug'" in capsys.readouterr().err
    assert _lib(files, "import", tmp_path / "ex") == 0
    assert _lib(files, "check") == 0
    assert "1 support(s) checked; 0 problem(s)" in capsys.readouterr().out


def test_errors_exit_2_with_one_line(files, capsys):
    assert _lib(files, "add", "../evil", files["support"], "--part", f"grasp={files['grasp']}") == 2
    err = capsys.readouterr().err
    assert err.startswith("affcorrs: error: support name '../evil' is not valid") and "fix:" in err
    small = files["grasp"].parent / "small.png"
    Image.fromarray(np.full((10, 30), 255, np.uint8)).save(small)
    assert _lib(files, "add", "m", files["support"], "--part", f"grasp={small}") == 2
    assert "part mask 'grasp'" in capsys.readouterr().err
    assert Library(files["lib"]).names() == []


def test_check_reports_tampered_entry(files, capsys):
    _lib(files, "add", "mug", files["support"], "--part", f"grasp={files['grasp']}")
    e = Library(files["lib"]).get("mug")
    (e.path / "support.json").write_text("[1, 2")
    capsys.readouterr()
    assert _lib(files, "check") == 1
    assert "problem: mug: its support.json was changed outside the library" in capsys.readouterr().out
    assert _lib(files, "show", "mug") == 2
    assert "library entry 'mug': its support.json was changed outside the library" in capsys.readouterr().err


@pytest.mark.slow
def test_transfer_with_support_name_matches_files(files, tmp_path, tiny_vit_file):
    _lib(files, "add", "mug", files["support"], "--part", f"grasp={files['grasp']}")
    common = ["--backbone", TINY_VIT, "--weights", str(tiny_vit_file), "--config", str(files["cfg"])]
    assert (
        main(
            [
                "transfer",
                str(files["support"]),
                str(files["target"]),
                "--part",
                f"grasp={files['grasp']}",
                "--out",
                str(tmp_path / "a"),
                *common,
            ]
        )
        == 0
    )
    for out in ("b", "c"):  # the second run reads the cached features
        assert (
            main(
                [
                    "transfer",
                    "--support",
                    "mug",
                    str(files["target"]),
                    "--library",
                    str(files["lib"]),
                    "--out",
                    str(tmp_path / out),
                    *common,
                ]
            )
            == 0
        )
    a, b, c = (np.asarray(Image.open(tmp_path / o / "grasp.png")) for o in "abc")
    assert np.array_equal(a, b) and np.array_equal(b, c)
    info = json.loads((tmp_path / "c" / "result.json").read_text())
    assert info["support_image"] == "library:mug" and info["seconds"]["support_cached"] == 1.0
    lib = Library(files["lib"])  # the one state the call worked on: its name, generation and size
    assert info["library"] == {"library": lib.name, "generation": lib.generation(), "entries": len(lib.state())}


def test_transfer_support_name_argument_errors(files, capsys):
    assert (
        main(
            [
                "transfer",
                "--support",
                "mug",
                str(files["target"]),
                "--library",
                str(files["lib"]),
                "--part",
                f"grasp={files['grasp']}",
                "--out",
                "x",
            ]
        )
        == 2
    )
    assert "--part cannot be combined with --support mug" in capsys.readouterr().err
    assert (
        main(
            [
                "transfer",
                "--support",
                "nope",
                str(files["target"]),
                "--library",
                str(files["lib"]),
                "--out",
                "x",
                "--weights",
                "random",
            ]
        )
        == 2
    )
    assert "no support 'nope'" in capsys.readouterr().err
    assert main(["transfer", str(files["support"]), str(files["target"]), "--out", "x"]) == 2
    assert "no --part given" in capsys.readouterr().err


@pytest.mark.slow
def test_skill_with_support_name(files, tmp_path, tiny_vit_file):
    from affcorrs.camera import Camera
    from helpers.synth import look_at, render_box

    cam = Camera(400, 400, 79.5, 59.5, 0.001, look_at(0.5, 20.0))
    d1, m1, _ = render_box(cam, 120, 160, centre=(-0.05, 0.0), yaw=0.5, size=(0.08, 0.025, 0.03))
    plane, _, _ = render_box(cam, 120, 160, centre=(5, 5))
    depth = np.where(m1, d1, plane)
    img = np.full((120, 160, 3), (60, 70, 150), np.uint8)
    img[m1] = (200, 80, 40)
    p = tmp_path / "scene"
    p.mkdir()
    Image.fromarray(img).save(p / "img.png")
    Image.fromarray(np.rint(depth * 1000).astype(np.uint16)).save(p / "depth.png")
    Image.fromarray((m1 * 255).astype(np.uint8)).save(p / "mask.png")
    dump_json(p / "cam.json", cam.to_dict())
    _lib(
        files,
        "add",
        "box",
        p / "img.png",
        "--part",
        f"handle={p / 'mask.png'}",
        "--skill",
        "handle=grasp",
        "--depth",
        p / "depth.png",
    )
    argv = [
        "skill",
        "--support",
        "box",
        str(p / "img.png"),
        "--library",
        str(files["lib"]),
        "--depth",
        str(p / "depth.png"),
        "--camera",
        str(p / "cam.json"),
        "--backbone",
        TINY_VIT,
        "--weights",
        str(tiny_vit_file),
        "--config",
        str(files["cfg"]),
        "--out",
        str(tmp_path / "out"),
    ]
    assert main(argv) == 0
    info = json.loads((tmp_path / "out" / "skills.json").read_text())
    assert info["skills"] == {"handle": "grasp"} and info["inputs"]["support"] == "library:box"
    assert (tmp_path / "out" / "handle.png").is_file()


def test_import_umdi(umdi_small, files, capsys):
    assert _lib(files, "import-umdi", "--data", umdi_small.root) == 0
    lib = Library(files["lib"])
    assert lib.names() == sorted(umdi_small.objects)
    e = lib.get("mug_03")
    assert e.cls == "mug" and set(e.parts) == set(umdi_small.objects["mug_03"]) and e.has_depth
    assert np.array_equal(e.load_mask("contain"), umdi_small.truth["mug_03"]["gt"]["contain"])
    assert e.skills == {"contain": "contain", "wrap-grasp": "grasp"}
    capsys.readouterr()
    assert _lib(files, "import-umdi", "--data", umdi_small.root) == 0
    assert "6 already there" in capsys.readouterr().out


def test_import_umdi_excludes_classes_and_refuses_unknown_ones(umdi_small, files, capsys):
    assert _lib(files, "import-umdi", "--data", umdi_small.root, "--exclude-class", "mug") == 0
    assert Library(files["lib"]).names() == ["hammer_01", "knife_01", "knife_02"]
    assert "added 3 UMD_i support(s)" in capsys.readouterr().out
    assert (
        _lib(files, "import-umdi", "--data", umdi_small.root, "--exclude-class", "knife", "--exclude-class", "hammer")
        == 0
    )
    assert Library(files["lib"]).names() == sorted(umdi_small.objects)
    for flag in ("--exclude-class", "--class"):
        assert _lib(files, "import-umdi", "--data", umdi_small.root, flag, "mugg", flag, "knife") == 2
        err = capsys.readouterr().err
        assert f"{flag} mugg: no such UMD_i class" in err and "the classes are hammer, knife, mug" in err


def test_remove_takes_several_names_all_or_nothing(files, capsys):
    for n in ("a", "b", "c"):
        assert _lib(files, "add", n, files["support"], "--part", f"grasp={files['grasp']}") == 0
    capsys.readouterr()
    assert _lib(files, "remove", "a", "nope", "c", "gone") == 2
    err = capsys.readouterr().err
    assert "no supports 'nope', 'gone' in the library" in err and "nothing was removed" in err
    assert Library(files["lib"]).names() == ["a", "b", "c"]
    assert _lib(files, "remove", "a", "c") == 0
    assert capsys.readouterr().out.strip() == "removed 'a', 'c'"
    assert Library(files["lib"]).names() == ["b"]
