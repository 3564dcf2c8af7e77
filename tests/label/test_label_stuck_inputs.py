"""What one bad file can cost ``affcorrs label``: a FIFO or a read that hangs gives error rows
(``--read-timeout``), the finished rows reach disk every few images while a read hangs
(``--flush-every``), and the outputs get the usual file permissions (0666 less the umask)."""

from __future__ import annotations

import os
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pyarrow.parquet as pq
import pytest
from PIL import Image

import affcorrs.inputs as aio
from affcorrs.cli import main
from affcorrs.label import read_labels
from affcorrs.label import table as T
from affcorrs.label.core import Labeller
from helpers.library import dump_json
from helpers.scenes import make_scene

pytestmark = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs os.mkfifo (POSIX)")


@pytest.fixture()
def umask022() -> Iterator[int]:
    """The process' umask set to 0o022 for the test (restored after): new files get 0o644."""
    old = os.umask(0o022)
    try:
        yield 0o666 & ~0o022
    finally:
        os.umask(old)


def write_corpus(folder: Path, n: int) -> None:
    """``n`` generated mugs ``img_<k>.png`` under ``folder`` (as the corpus fixture's)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        Image.fromarray(make_scene(2 * k, seed=10 + k)[0]).save(folder / f"img_{k}.png")


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def _args(c: SimpleNamespace, tmp_path: Path) -> list[str]:
    cfg = dump_json(tmp_path / "cfg.json", c.model["config"])
    return [
        "--library",
        str(c.lib.root),
        "--backbone",
        c.model["backbone"],
        "--weights",
        c.model["weights"],
        "--config",
        str(cfg),
        "--no-progress",
    ]


def _in_thread(fn: Callable[[], Any]) -> tuple[threading.Thread, dict[str, Any]]:
    box: dict[str, Any] = {}

    def work() -> None:
        try:
            box["rc"] = fn()
        except BaseException as exc:  # noqa: BLE001 - shown by the test
            box["error"] = exc

    t = threading.Thread(target=work, name="affcorrs-label-test", daemon=True)
    t.start()
    return t, box


def _unblock_fifo(fifo: Path) -> None:
    """Let a reader stuck opening or reading ``fifo`` go on (it then reads end of file)."""
    try:
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
    except OSError:  # no reader: nobody is stuck on it
        return
    os.close(fd)


def _hold_reads(monkeypatch: pytest.MonkeyPatch, name: str) -> threading.Event:
    """Make every read of a file called ``name`` (through affcorrs.inputs.read_file) wait until the
    returned event is set, as a read on a hung network mount would; other files read as usual."""
    real = aio._regular_file_bytes
    release = threading.Event()

    def held(path, *a, **kw):
        if Path(path).name == name:
            release.wait(60)
        return real(path, *a, **kw)

    monkeypatch.setattr(aio, "_regular_file_bytes", held)
    return release


def _by_image(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(Path(r["image"]).name, []).append(r)
    return out


# --------------------------------------------------------------------------- end to end


def test_fifo_in_the_corpus_folder_gives_error_rows_and_the_run_finishes(
    corpus: SimpleNamespace, tmp_path: Path, capsys
) -> None:
    images = tmp_path / "fifo_corpus"
    write_corpus(images, n=2)
    fifo = images / "pipe.png"  # an image suffix: the folder scan picks it up
    os.mkfifo(fifo)
    out = tmp_path / "out"
    argv = ["label", "--support", "mug", "--images", str(images), "--out", str(out), *_args(corpus, tmp_path)]
    t, box = _in_thread(lambda: main(argv))
    t.join(120)
    try:
        assert not t.is_alive(), "affcorrs label hangs on a FIFO in the corpus"
    finally:
        _unblock_fifo(fifo)
    assert box.get("rc") == 0, box
    assert "labelled 3 image(s) (0 done before) of 3" in capsys.readouterr().out
    by = _by_image(read_labels(out)[0].to_pylist())
    assert sorted(by) == ["img_0.png", "img_1.png", "pipe.png"]
    assert len(by["pipe.png"]) == 2 and all(
        "FIFO" in r["error"] and "not a regular file" in r["error"] and r["rle"] is None for r in by["pipe.png"]
    )
    assert all(r["error"] is None and r["rle"] for k in ("img_0.png", "img_1.png") for r in by[k])


@pytest.mark.slow
def test_a_read_that_hangs_times_out_into_error_rows(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    images = tmp_path / "c"
    write_corpus(images, n=3)
    release = _hold_reads(monkeypatch, "img_1.png")
    out = tmp_path / "out"
    argv = [
        "label",
        "--support",
        "mug",
        "--images",
        str(images),
        "--out",
        str(out),
        "--read-timeout",
        "0.5",
        *_args(corpus, tmp_path),
    ]
    t, box = _in_thread(lambda: main(argv))
    t.join(120)
    release.set()
    assert not t.is_alive(), "affcorrs label waits for ever on a read that hangs"
    assert box.get("rc") == 0, box
    table, prov = read_labels(out)
    by = _by_image(table.to_pylist())
    assert all("could not be read within 0.5 s" in r["error"] for r in by["img_1.png"])
    assert all(r["error"] is None for k in ("img_0.png", "img_2.png") for r in by[k])
    assert prov["run"]["read_timeout"] == 0.5 and prov["run"]["flush_every"] == 50


def test_finished_rows_reach_disk_every_n_images_while_a_read_hangs(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, umask022: int
) -> None:
    images = tmp_path / "c"
    write_corpus(images, n=3)
    release = _hold_reads(monkeypatch, "img_2.png")  # the last image (a folder is labelled in sorted order)
    out = tmp_path / "out"
    argv = [
        "label",
        "--support",
        "mug",
        "--images",
        str(images),
        "--out",
        str(out),
        "--flush-every",
        "1",
        *_args(corpus, tmp_path),
    ]
    t, box = _in_thread(lambda: main(argv))
    seen: set[str] = set()
    files: list[Path] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and t.is_alive() and seen != {"img_0.png", "img_1.png"}:
            files = sorted((out / T.CHUNKS_DIR).glob("local-*.parquet")) if (out / T.CHUNKS_DIR).is_dir() else []
            seen = {Path(i).name for f in files for i in pq.read_table(f).column("image").to_pylist()}
            time.sleep(0.05)
        assert t.is_alive(), box  # still held on img_2.png ...
        assert seen == {"img_0.png", "img_1.png"}  # ... while the two images before it are on disk
        assert len(files) == 2 and all(_mode(f) == umask022 for f in files)
    finally:
        release.set()
        t.join(120)
    assert box.get("rc") == 0, box
    assert read_labels(out)[0].num_rows == 6 and not (out / T.CHUNKS_DIR).exists()


def test_outputs_get_0666_less_the_umask(corpus: SimpleNamespace, tmp_path: Path, umask022: int) -> None:
    from affcorrs.label.run import label_corpus

    out = tmp_path / "out"
    label_corpus(corpus.lib.root, ["mug"], corpus.listing, out, png=True, progress=False, **corpus.model)
    assert umask022 == 0o644
    masks = sorted(p for p in (out / T.MASKS_DIR).rglob("*.png") if p.is_file())
    assert len(masks) == 3 * 2  # three good images, two parts
    written = [out / T.LABELS_FILE, out / T.PROVENANCE_FILE, *masks]
    written += sorted((out / T.CHUNKS_DIR).rglob("*.parquet")) if (out / T.CHUNKS_DIR).is_dir() else []
    assert {str(p.relative_to(out)): oct(_mode(p)) for p in written} == {
        str(p.relative_to(out)): oct(0o644) for p in written
    }


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--read-timeout", "0"], "--read-timeout must be a number of seconds above 0"),
        (["--read-timeout", "-1"], "--read-timeout must be a number of seconds above 0"),
        (["--read-timeout", "nan"], "--read-timeout must be a number of seconds above 0"),
        (["--flush-every", "0"], "--flush-every must be at least 1"),
    ],
)
def test_bad_option_values_exit_2_with_one_line(corpus: SimpleNamespace, tmp_path: Path, capsys, extra, needle) -> None:
    argv = [
        "label",
        "--support",
        "mug",
        "--images",
        str(corpus.listing),
        "--out",
        str(tmp_path / "o"),
        *_args(corpus, tmp_path),
        *extra,
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"affcorrs: error: {needle}") and "fix:" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_cli_defaults_are_the_drivers() -> None:
    from affcorrs.cli import label as cli
    from affcorrs.label import run

    assert (cli.DEFAULT_READ_TIMEOUT, cli.DEFAULT_FLUSH_EVERY) == (run.DEFAULT_READ_TIMEOUT, run.DEFAULT_FLUSH_EVERY)


# --------------------------------------------------------------------------- units


@pytest.fixture()
def labeller(corpus: SimpleNamespace) -> Labeller:
    from affcorrs import AffCorrs
    from affcorrs.library import prepare_library_support

    model = AffCorrs.from_pretrained(
        corpus.model["backbone"], weights=corpus.model["weights"], config=corpus.model["config"]
    )
    return Labeller(model, {"mug": prepare_library_support(corpus.lib, model, "mug")}, read_timeout=0.3)


@pytest.mark.slow
def test_labeller_read_timeout_gives_error_rows(
    labeller: Labeller, corpus: SimpleNamespace, monkeypatch: pytest.MonkeyPatch
) -> None:
    release = _hold_reads(monkeypatch, corpus.good[0].name)
    try:
        t0 = time.monotonic()
        rows = labeller.label(str(corpus.good[0]))
        took = time.monotonic() - t0
    finally:
        release.set()
    assert [r["part"] for r in rows] == ["body", "grasp"]
    assert all("could not be read within 0.3 s" in r["error"] and r["rle"] is None and r["score"] is None for r in rows)
    assert took < 5.0
    assert all(r["error"] is None for r in labeller.label(str(corpus.good[1])))  # other images as usual


def test_labeller_refuses_a_fifo_at_once(labeller: Labeller, tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    labeller.read_timeout = None  # no timeout to fall back on: the refusal itself must not block
    t, box = _in_thread(lambda: labeller.label(str(fifo)))
    t.join(30)
    try:
        assert not t.is_alive(), "reading a FIFO blocks"
    finally:
        _unblock_fifo(fifo)
    rows = box["rc"]
    assert len(rows) == 2 and all("FIFO" in r["error"] and "not a regular file" in r["error"] for r in rows)


def test_worker_spec_carries_the_read_timeout() -> None:
    from affcorrs.label.core import DEFAULT_READ_TIMEOUT, WorkerSpec

    spec = WorkerSpec("b", None, None, "cpu", "/lib", ("mug",), {}, 1)
    assert spec.read_timeout == DEFAULT_READ_TIMEOUT == 30.0
    assert WorkerSpec("b", None, None, "cpu", "/lib", ("mug",), {}, read_timeout=2.5).read_timeout == 2.5


def test_chunk_writer_writes_a_chunk_every_n_images(tmp_path: Path, umask022: int) -> None:
    from affcorrs.label.core import error_rows

    w = T.ChunkWriter(tmp_path, every_rows=10_000, every_seconds=3600.0, every_images=2)
    chunks = tmp_path / T.CHUNKS_DIR

    def files() -> list[Path]:
        return sorted(chunks.glob("local-*.parquet")) if chunks.is_dir() else []

    w.add(error_rows("/a.png", "mug", ["body", "grasp"], "x"))
    assert files() == []
    w.add(error_rows("/b.png", "mug", ["body", "grasp"], "x"))
    (first,) = files()
    assert pq.read_table(first).column("image").to_pylist() == ["/a.png"] * 2 + ["/b.png"] * 2
    assert _mode(first) == umask022
    w.add(error_rows("/c.png", "mug", ["body"], "x"))
    assert len(files()) == 1  # the count starts again after a flush
    w.add([])  # an image with no rows still counts
    assert len(files()) == 2 and pq.read_table(files()[1]).column("image").to_pylist() == ["/c.png"]
    with pytest.raises(ValueError, match="every_images"):
        T.ChunkWriter(tmp_path, every_images=0)


def test_ray_blocks_hold_at_most_flush_every_images() -> None:
    from affcorrs.label.ray_engine import BLOCK_IMAGES, MAX_BLOCKS, n_blocks_for

    assert BLOCK_IMAGES == 4
    assert n_blocks_for(5, 1, 50) == 4 and n_blocks_for(5, 1, 1) == 5  # one image per block
    assert n_blocks_for(100, 2, 50) == 25 and n_blocks_for(100, 2, 2) == 50
    assert n_blocks_for(10**6, 1, 50) == MAX_BLOCKS and n_blocks_for(10**6, 1, 10) == 10**5
    assert n_blocks_for(3, 4, 50) == 3 and n_blocks_for(0, 1, 50) == 1
