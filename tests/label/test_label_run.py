"""``label_corpus`` on the local engine: errors as rows, resume, provenance, PNGs."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.compute as pc
import pytest
from PIL import Image

from affcorrs.errors import InputError
from affcorrs.label import read_labels
from affcorrs.label.run import label_corpus
from affcorrs.label.table import LabelSettingsError, mask_png_path
from affcorrs.memory import MemorySettings
from affcorrs.rle import decode
from helpers.library import add_mug


def _run(c: SimpleNamespace, out: Path, supports=("mug",), images=None, **kw):
    return label_corpus(c.lib.root, list(supports), images or c.listing, out, progress=False, **{**c.model, **kw})


def test_corpus_with_bad_images_is_labelled_whole(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    s = _run(corpus, out, png=True)
    assert (s.n_images, s.n_labelled, s.n_skipped) == (5, 5, 0)
    rows = s.table.to_pylist()
    assert len(rows) == 5 * 2  # one row per image, support and part, failed images too
    keys = [(r["image"], r["support"], r["part"]) for r in rows]
    assert keys == sorted(keys)
    by_image = {}
    for r in rows:
        by_image.setdefault(r["image"], []).append(r)
    assert set(s.failed) == {str(corpus.bad), str(corpus.missing)}
    assert all("not a readable image" in r["error"] for r in by_image[str(corpus.bad)])
    assert all(
        "file not found" in r["error"] and r["rle"] is None and r["score"] is None and r["fraction"] is None
        for r in by_image[str(corpus.missing)]
    )
    for p in corpus.good:
        for r in by_image[str(p)]:
            m = decode(json.loads(r["rle"]))
            assert r["error"] is None and m.shape == (96, 128) and r["fraction"] == pytest.approx(m.mean())
            png = mask_png_path(out / "masks", str(corpus.root / "images"), str(p), "mug", r["part"])
            np.testing.assert_array_equal(np.asarray(Image.open(png)) > 0, m)
    table, prov = read_labels(out / "labels.parquet")
    assert table.equals(s.table)
    on_disk = json.loads((out / "provenance.json").read_text())
    assert prov["key"] == on_disk["key"] and prov["key"]["backbone"] == corpus.model["backbone"]
    assert on_disk["run"]["status"] == "complete" and on_disk["run"]["n_todo"] == 5
    assert on_disk["supports"]["mug"]["parts"] == ["body", "grasp"] and on_disk["model"]["weights"]["sha256"]
    assert not (out / "chunks").exists()


@pytest.mark.slow
def test_rerun_skips_what_is_done_and_retries_failures(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = _run(corpus, out)
    again = _run(corpus, out)
    assert (again.n_labelled, again.n_skipped) == (2, 3)  # only the two failed images are tried again
    assert again.table.equals(first.table)
    new = corpus.root / "images" / "img_new.png"
    Image.open(corpus.good[0]).transpose(Image.FLIP_LEFT_RIGHT).save(new)
    corpus.listing.write_text(corpus.listing.read_text() + "images/img_new.png\n")
    third = _run(corpus, out)
    assert (third.n_labelled, third.n_skipped, third.n_images) == (3, 3, 6)
    assert third.table.num_rows == 12
    # a second support: every image is labelled against it only
    add_mug(corpus.lib, "mug2")
    fourth = _run(corpus, out, supports=("mug", "mug2"))
    assert fourth.n_labelled == 6 and fourth.table.num_rows == 24
    same = fourth.table.filter(pc.equal(fourth.table.column("support"), "mug"))
    assert same.equals(third.table)


@pytest.mark.slow
def test_changed_support_is_labelled_again(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    _run(corpus, out)
    add_mug(corpus.lib, replace=True)  # the same files: nothing to redo
    assert _run(corpus, out).n_skipped == 3
    from helpers.scenes import make_scene

    img, parts = make_scene(0)
    parts["grasp"] = parts["grasp"] | np.roll(parts["grasp"], 3, axis=0)
    corpus.lib.add("mug", img, parts, replace=True)
    s = _run(corpus, out)
    assert s.n_skipped == 0 and s.n_labelled == 5


def test_other_setup_is_refused_unless_overwrite(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    _run(corpus, out)
    other = {**corpus.model["config"], "n_target_clusters": 4}
    with pytest.raises(LabelSettingsError, match="config.n_target_clusters"):
        _run(corpus, out, config=other)
    s = _run(corpus, out, config=other, overwrite=True)
    assert s.n_labelled == 5 and read_labels(out)[1]["key"]["config"]["n_target_clusters"] == 4


def test_bad_inputs_name_the_problem(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    cases = [
        (dict(supports=("knife",)), "no support 'knife' in the library"),
        (dict(supports=("mug", "mug")), "--support mug is given twice"),
        (dict(supports=()), "no --support given"),
        (dict(images=tmp_path / "nothing"), "no such file or folder"),
        (dict(engine="spark"), "unknown engine"),
        (dict(workers=0), "--workers must be at least 1"),
        (dict(address="auto"), "--address is for --engine ray"),
    ]
    for kw, needle in cases:
        with pytest.raises(InputError) as ei:
            _run(corpus, out, **kw)
        assert needle in ei.value.message, (kw, ei.value.message)
    with pytest.raises(InputError, match="no library at"):
        label_corpus(tmp_path / "nolib", ["mug"], corpus.listing, out, **corpus.model)
    assert not (tmp_path / "nolib").exists()  # never created
    assert not (out / "labels.parquet").exists()


# --------------------------------------------------------------------------- the library changing mid-run


def _after_images(monkeypatch: pytest.MonkeyPatch, k: int, change) -> list[int]:
    """Call ``change()`` once, right after the rows of the ``k``-th image reached the chunk
    writer (between two images of a one-worker local run); returns the images' count."""
    from affcorrs.label import table

    seen = [0]
    add = table.ChunkWriter.add

    def hooked(self, rows):
        add(self, rows)
        seen[0] += 1
        if seen[0] == k:
            change()

    monkeypatch.setattr(table.ChunkWriter, "add", hooked)
    return seen


def _auto(c: SimpleNamespace, out: Path, **kw):
    return _run(c, out, supports=("auto",), memory=MemorySettings(top_k=2), **kw)


def _used(table) -> set[str]:
    return {u["support"] for r in table.to_pylist() if r["supports"] for u in json.loads(r["supports"])}


@pytest.mark.slow
@pytest.mark.parametrize("change", ["remove", "add", "replace"])
def test_auto_run_stops_when_the_library_changes_and_the_rerun_relabels_the_old_state(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, change: str
) -> None:
    from affcorrs.errors import LibraryChanged

    monkeypatch.setattr("affcorrs.label.table.source_fingerprint", lambda: "steady")
    c = corpus
    add_mug(c.lib, "mug2")
    out = tmp_path / "out"
    do = {
        "remove": lambda: c.lib.remove("mug2"),
        "add": lambda: add_mug(c.lib, "mug3"),
        "replace": lambda: add_mug(c.lib, "mug2", replace=True, notes="other notes"),
    }[change]
    seen = _after_images(monkeypatch, 2, do)
    with pytest.raises(LibraryChanged) as ei:
        _auto(c, out, flush_every=1)
    assert seen[0] == 2  # no image after the change
    assert ei.value.message == (
        f"the library 'lib' changed during the run (generation 2 -> 3): labelling stopped; "
        f"the rows of the 2 image(s) labelled are kept in {out / 'chunks'}"
    )
    assert ei.value.hint.startswith("rerun the same command to resume with the new state")
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["run"]["status"] == "stopped" and prov["library"]["generation"] == 2
    assert len(list((out / "chunks").glob("*.parquet"))) == 2  # the chunks are kept
    monkeypatch.undo()
    monkeypatch.setattr("affcorrs.label.table.source_fingerprint", lambda: "steady")
    s = _auto(c, out)  # the same command again
    assert (s.n_labelled, s.n_skipped) == (5, 0)
    assert s.relabelled == {"rows": 4, "images": 2, "generation": 2}
    entries = {"remove": 1, "add": 3, "replace": 2}[change]
    assert s.library == {"library": "lib", "generation": 3, "entries": entries}
    assert s.table.num_rows == 10 and set(s.failed) == {str(c.bad), str(c.missing)}  # no other error row
    if change == "remove":
        assert _used(s.table) == {"mug"}
    assert read_labels(out)[1]["supports"]["auto"]["fingerprint"] == c.lib.state().digest()


@pytest.mark.slow
def test_named_run_stops_and_the_rerun_relabels_only_the_changed_support(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from affcorrs.errors import LibraryChanged
    from helpers.scenes import make_scene

    monkeypatch.setattr("affcorrs.label.table.source_fingerprint", lambda: "steady")
    c = corpus
    add_mug(c.lib, "mug2")
    out = tmp_path / "out"
    img, parts = make_scene(0)
    parts["grasp"] = parts["grasp"] | np.roll(parts["grasp"], 3, axis=0)
    _after_images(monkeypatch, 2, lambda: c.lib.add("mug2", img, parts, replace=True))
    with pytest.raises(LibraryChanged, match="the rows of the supports that changed are labelled again"):
        _run(c, out, supports=("mug", "mug2"), flush_every=1)
    monkeypatch.undo()
    monkeypatch.setattr("affcorrs.label.table.source_fingerprint", lambda: "steady")
    s = _run(c, out, supports=("mug", "mug2"))
    assert s.relabelled == {"rows": 4, "images": 2, "generation": 2}  # mug2's rows of the 2 images
    assert s.n_labelled == 5 and s.table.num_rows == 20
    whole = _run(c, tmp_path / "fresh", supports=("mug", "mug2"))  # what one run of the new state gives
    ok = [r for r in whole.table.to_pylist() if r["error"] is None]
    assert [r for r in s.table.to_pylist() if r["error"] is None] == ok


def test_a_change_while_the_run_sets_up_stops_before_any_image(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from affcorrs.errors import LibraryChanged
    from affcorrs.label import run as run_mod

    prepare = run_mod.prepare_library_support

    def racing(lib, model, name, **kw):
        add_mug(corpus.lib, "late")
        return prepare(lib, model, name, **kw)

    monkeypatch.setattr(run_mod, "prepare_library_support", racing)
    with pytest.raises(LibraryChanged, match=r"\(generation 1 -> 2\): labelling stopped; nothing was labelled"):
        _run(corpus, tmp_path / "out")
    monkeypatch.undo()
    assert _run(corpus, tmp_path / "out").n_labelled == 5


@pytest.mark.slow
def test_cli_run_that_the_library_changes_under_exits_2_with_one_line(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from affcorrs.cli import main
    from helpers.library import dump_json

    cfg = dump_json(tmp_path / "cfg.json", corpus.model["config"])
    argv = [
        "label",
        "--support",
        "auto",
        "--images",
        str(corpus.listing),
        "--out",
        str(tmp_path / "o"),
        "--library",
        str(corpus.lib.root),
        "--backbone",
        corpus.model["backbone"],
        "--weights",
        corpus.model["weights"],
        "--config",
        str(cfg),
        "--no-progress",
        "--flush-every",
        "1",
    ]
    _after_images(monkeypatch, 1, lambda: add_mug(corpus.lib, "mug2"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 2
    assert err.startswith("affcorrs: error: the library 'lib' changed during the run (generation 1 -> 2)")
    assert "fix: rerun the same command to resume" in err
    monkeypatch.undo()
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "the library changed since the last run: 2 row(s) of 1 image(s) labelled under generation 1" in out
    assert "with library 'lib' generation 2" in out


# --------------------------------------------------------------------------- the last write


@pytest.mark.slow
@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_labels_that_cannot_be_written_keep_the_chunks(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, err: int
) -> None:
    import pyarrow.parquet as pq

    from affcorrs.errors import LabelWriteError
    from affcorrs.label import table

    out = tmp_path / "out"
    write = table.write_bytes_atomic
    calls = [0]

    def failing(path, data):
        if Path(path).name == "labels.parquet":
            calls[0] += 1
            if calls[0] > 1:  # the last write of the run (the first merged the earlier chunks)
                raise OSError(err, os.strerror(err), str(path))
        return write(path, data)

    monkeypatch.setattr(table, "write_bytes_atomic", failing)
    with pytest.raises(LabelWriteError) as ei:
        _run(corpus, out)
    assert ei.value.message == f"cannot write {out / 'labels.parquet'} ({os.strerror(err)})"
    assert "free space" in ei.value.hint and f"kept in {out / 'chunks'}" in ei.value.hint
    assert "rerun the same command" in ei.value.hint
    kept = [pq.read_table(p) for p in (out / "chunks").glob("*.parquet")]
    assert sum(t.num_rows for t in kept) == 10  # every row labelled
    monkeypatch.undo()
    s = _run(corpus, out)
    assert (s.n_labelled, s.n_skipped) == (2, 3) and s.table.num_rows == 10 and not (out / "chunks").exists()


def test_cli_labels_that_cannot_be_written_exit_2_with_the_fix(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from affcorrs.cli import main
    from affcorrs.label import table
    from helpers.library import dump_json

    def full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    cfg = dump_json(tmp_path / "cfg.json", corpus.model["config"])
    argv = ["label", "--support", "mug", "--images", str(corpus.good[0]), "--out", str(tmp_path / "o")]
    argv += ["--library", str(corpus.lib.root), "--backbone", corpus.model["backbone"]]
    argv += ["--weights", corpus.model["weights"], "--config", str(cfg), "--no-progress"]
    monkeypatch.setattr(table, "write_bytes_atomic", full)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "No space left on device" in err and "fix: free space" in err
