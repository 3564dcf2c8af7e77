"""The local engine's worker pool survives a worker that dies on an image."""

from __future__ import annotations

import os

import pytest

from affcorrs.label.core import WorkerSetupError
from affcorrs.label.local import DIED, _in_workers

pytestmark = pytest.mark.slow  # a few pools of spawned processes


def _no_setup(spec) -> None:  # noqa: ARG001 - the pool's initializer
    return None


def _die_at_setup(spec) -> None:  # noqa: ARG001
    os._exit(3)


def _task(image: str, supports) -> list[dict]:
    """Rows without a model; the image 'poison' kills its worker, as a crash in native code would."""
    if "poison" in image:
        os._exit(3)
    return [
        {"image": image, "support": s, "part": "p", "rle": None, "score": 1.0, "fraction": 0.5, "error": None}
        for s in supports
    ]


def test_a_killing_image_becomes_error_rows_and_the_rest_is_labelled() -> None:
    images = [f"/c/{k}.png" for k in range(7)]
    images.insert(3, "/c/poison.png")
    rows: list[dict] = []
    _in_workers(
        None,
        [(i, ["mug", "cup"]) for i in images],
        2,
        rows.extend,
        {"mug": ["p"], "cup": ["p", "q"]},
        init=_no_setup,
        task=_task,
    )
    by_image: dict[str, list[dict]] = {}
    for r in rows:
        by_image.setdefault(r["image"], []).append(r)
    assert sorted(by_image) == sorted(images)  # every image once, none lost with the dead worker
    poison = by_image.pop("/c/poison.png")
    assert [(r["support"], r["part"]) for r in poison] == [("mug", "p"), ("cup", "p"), ("cup", "q")]
    assert all(r["error"] == DIED and r["rle"] is None for r in poison)
    assert all(len(rs) == 2 and all(r["error"] is None and r["score"] == 1.0 for r in rs) for rs in by_image.values())


def test_workers_that_never_start_stop_the_run() -> None:
    with pytest.raises(WorkerSetupError, match="die while setting up"):
        _in_workers(None, [("/c/a.png", ["mug"])], 2, lambda rows: None, {"mug": ["p"]}, init=_die_at_setup, task=_task)


def _changed_task(image: str, supports) -> list[dict] | tuple[str, str, str]:
    """Rows, until the image 'late': the library changed under the worker (a LibraryChanged)."""
    if "late" in image:
        return ("changed", "library 'lib' changed during the run (generation 1 -> 2)", "rerun")
    return _task(image, supports)


def _changed_setup(spec) -> None:  # noqa: ARG001
    from affcorrs.errors import LibraryChanged
    from affcorrs.label import local

    local._STATE["error"] = local._failure(LibraryChanged("a worker sees the library 'lib' with other entries", "x"))


def test_a_worker_whose_library_changed_stops_the_run_with_library_changed() -> None:
    from affcorrs.errors import LibraryChanged

    rows: list[dict] = []
    images = ["/c/0.png", "/c/late.png"]
    with pytest.raises(LibraryChanged, match=r"changed during the run \(generation 1 -> 2\)"):
        _in_workers(
            None, [(i, ["mug"]) for i in images], 1, rows.extend, {"mug": ["p"]}, init=_no_setup, task=_changed_task
        )
    assert {r["image"] for r in rows} <= {"/c/0.png"}  # never a row of the image labelled under the change
    with pytest.raises(LibraryChanged, match="other entries"):
        _in_workers(None, [("/c/0.png", ["mug"])], 1, rows.extend, {"mug": ["p"]}, init=_changed_setup, task=_task)
