"""The engines agree: Ray Data (2 actors on a local Ray of 2 CPUs) and 2 local processes
give the local in-process table row for row."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from affcorrs.label import read_labels
from affcorrs.label.run import label_corpus
from helpers.depth import CORPUS_CAMERA, write_depth_beside

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _run(c: SimpleNamespace, model: dict, out: Path, **kw):
    return label_corpus(c.lib.root, ["mug"], c.listing, out, progress=False, threads=1, **model, **kw)


@pytest.fixture()
def in_process(corpus: SimpleNamespace, random_vit: dict, tmp_path: Path):
    """The local engine in this process, one torch thread (as each of two workers on 2 cores)."""
    return _run(corpus, random_vit, tmp_path / "one")


def test_ray_table_equals_local_row_for_row(
    local_ray, corpus: SimpleNamespace, random_vit: dict, tmp_path: Path, in_process
) -> None:
    out = tmp_path / "ray"
    s = _run(corpus, random_vit, out, engine="ray", workers=2)
    assert s.n_labelled == 5 and s.table.num_rows == 10
    assert s.table.to_pylist() == in_process.table.to_pylist()
    assert set(s.failed) == {str(corpus.bad), str(corpus.missing)}
    prov = read_labels(out)[1]
    assert prov["run"]["engine"] == "ray" and prov["run"]["workers"] == 2 and prov["run"]["threads"] == 1
    assert not (out / "chunks").exists()
    again = _run(corpus, random_vit, out, engine="ray", workers=2)  # resumes like the local engine
    assert (again.n_labelled, again.n_skipped) == (2, 3) and again.table.equals(s.table)


def test_ray_worker_setup_error_is_reported(
    local_ray, corpus: SimpleNamespace, random_vit: dict, tmp_path: Path
) -> None:
    from affcorrs import AffCorrs
    from affcorrs.label.core import WorkerSetupError, WorkerSpec
    from affcorrs.label.ray_engine import run_ray
    from affcorrs.label.table import run_key

    model = AffCorrs.from_pretrained(random_vit["backbone"], weights="random", config=random_vit["config"])
    key = {**run_key(model.provenance()), "code": "0123456789abcdef"}  # as if the driver ran other code
    spec = WorkerSpec(random_vit["backbone"], "random", model.config, "cpu", str(corpus.lib.root), ("mug",), key, 1)
    with pytest.raises(WorkerSetupError) as ei:
        run_ray([(str(corpus.good[0]), ["mug"])], spec, tmp_path / "o", workers=1, threads=1)
    assert "differs from the driver's in code" in ei.value.message and "every machine" in ei.value.hint


def test_local_workers_equal_in_process(corpus: SimpleNamespace, random_vit: dict, tmp_path: Path, in_process) -> None:
    s = _run(corpus, random_vit, tmp_path / "two", workers=2)
    assert s.table.to_pylist() == in_process.table.to_pylist()
    assert read_labels(tmp_path / "two")[1]["run"]["workers"] == 2


def test_ray_writes_a_rows_file_per_flush_every_images_and_a_fifo_is_error_rows(
    local_ray, corpus: SimpleNamespace, random_vit: dict, tmp_path: Path
) -> None:
    import os

    import pyarrow.parquet as pq

    from affcorrs import AffCorrs
    from affcorrs.label.core import WorkerSpec
    from affcorrs.label.ray_engine import run_ray
    from affcorrs.label.table import CHUNKS_DIR, run_key

    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    model = AffCorrs.from_pretrained(random_vit["backbone"], weights="random", config=random_vit["config"])
    spec = WorkerSpec(
        random_vit["backbone"],
        "random",
        model.config,
        "cpu",
        str(corpus.lib.root),
        ("mug",),
        run_key(model.provenance()),
        1,
        read_timeout=5.0,
    )
    images = [str(p) for p in corpus.good] + [str(fifo), str(corpus.missing)]
    out = tmp_path / "o"
    stats = run_ray([(p, ["mug"]) for p in images], spec, out, workers=1, threads=1, flush_every=1)
    files = sorted((out / CHUNKS_DIR).rglob("*.parquet"))
    assert stats["blocks"] == 5 and len(files) == 5  # one block, so one rows file, per image (4 by default)
    per_file = [sorted(set(pq.read_table(f).column("image").to_pylist())) for f in files]
    assert sorted(i for imgs in per_file for i in imgs) == sorted(images) and all(len(i) == 1 for i in per_file)
    rows = [r for f in files for r in pq.read_table(f).to_pylist() if r["image"] == str(fifo)]
    assert len(rows) == 2 and all("FIFO" in r["error"] and "not a regular file" in r["error"] for r in rows)


def test_every_engine_writes_the_same_skill_columns(
    local_ray, corpus: SimpleNamespace, random_vit: dict, tmp_path: Path
) -> None:
    from affcorrs.label.core import LabelSkills

    for p in corpus.good:
        write_depth_beside(p)
    skills = LabelSkills(CORPUS_CAMERA)
    one = _run(corpus, random_vit, tmp_path / "one", skills=skills).table.to_pylist()
    assert any(r["skill_output"] for r in one) or all(r["skill_error"] for r in one if r["skill"])
    assert {r["skill"] for r in one if r["part"] == "grasp" and r["error"] is None} == {"grasp"}
    for kw in ({"engine": "ray", "workers": 2}, {"workers": 2}):
        got = _run(corpus, random_vit, tmp_path / kw.get("engine", "local"), skills=skills, **kw)
        assert got.table.to_pylist() == one
