"""Removals, imports and replaces killed at every step of their protocol (the store's module doc):
each is undone or finished by ``check --fix``, ``check --rebuild-index`` never restores a removed
support, and an import is all or nothing (a rerun then succeeds).

The kill is ``os._exit`` at one of :data:`affcorrs.library.store.STEPS` in a forked child (no
``finally`` runs, the SQLite transaction is left open: a SIGKILL as far as the library sees it).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

import affcorrs.library.store as store
from affcorrs.library import Library
from helpers.library import add_mug, start_forked, wait_forked

KILLED = 77


def _killed_at(step: str, nth: int, op: Callable[[], object]) -> int:
    """Run ``op`` in a forked child killed the ``nth`` time it reaches ``step``; its exit code."""
    assert step in store.STEPS

    def killed() -> None:
        seen = [0]

        def step_hook(name: str) -> None:
            if name == step:
                seen[0] += 1
                if seen[0] == nth:
                    os._exit(KILLED)

        store._step = step_hook
        op()

    return wait_forked(start_forked(killed))


def _folders(lib: Library) -> list[str]:
    return sorted(p.name for p in lib.entries_dir.iterdir())


#: the repairs after a kill: ``check --fix``, and ``--rebuild-index`` then ``check --fix`` (slow tier:
#: a rebuild is also tested on its own, in tests/library/test_library_hostile.py and below)
REPAIRS = ["fix", pytest.param("rebuild", marks=pytest.mark.slow)]


def _repair(lib: Library, how: str) -> None:
    if how == "fix":
        lib.check(fix=True)
    else:
        lib.rebuild_index()
        lib.check(fix=True)
    assert lib.check() == []


@pytest.fixture(scope="module")
def _templates(tmp_path_factory):
    """A library of a, b and c, and an export of x and y, built once: each test copies them."""
    root = tmp_path_factory.mktemp("templates")
    lib = Library(root / "lib")
    for n in ("a", "b", "c"):
        add_mug(lib, n, notes=n)
    src = Library(root / "src")
    add_mug(src, "x", notes="x")
    add_mug(src, "y", notes="y")
    src.export(["x", "y"], root / "ex")
    return root


@pytest.fixture()
def lib(tmp_path, _templates):
    shutil.copytree(_templates / "lib", tmp_path / "lib")
    return Library(tmp_path / "lib")


# ---------------------------------------------------------------- removal

REMOVAL_STEPS = [("remove:marked", 1), ("remove:committed", 1), ("discard:renamed", 1), ("discard:renamed", 2)]


@pytest.mark.slow
@pytest.mark.parametrize("how", REPAIRS)
@pytest.mark.parametrize("step,nth", REMOVAL_STEPS)
def test_a_killed_removal_is_undone_or_finished(lib, step, nth, how):
    before = {n: lib.get(n).path.name for n in ("a", "b", "c")}
    assert _killed_at(step, nth, lambda: Library(lib.root).remove_many(["a", "b"])) == KILLED
    lib = Library(lib.root)
    committed = step != "remove:marked"
    assert lib.names() == (["c"] if committed else ["a", "b", "c"])
    problems = lib.check()
    assert problems and all(p.fixable and not p.rebuild for p in problems), problems
    if not committed:
        assert sorted(p.entry for p in problems) == [f"entries/{before[n]}" for n in ("a", "b")]
        assert all("not committed (the support stays)" in p.message for p in problems)
    _repair(lib, how)
    if committed:  # finished: never restored, nothing of a or b left
        assert lib.names() == ["c"] and _folders(lib) == [before["c"]]
    else:  # undone: both supports as they were
        assert lib.names() == ["a", "b", "c"] and _folders(lib) == sorted(before.values())
        for n in ("a", "b"):
            lib.get(n).verify()
            assert lib.get(n).meta["notes"] == n
    assert list((lib.root / ".staging").iterdir()) == []


def test_a_committed_removal_is_never_restored_even_by_a_rebuild_of_a_lost_index(lib):
    keep = lib.get("c").path.name
    assert _killed_at("remove:committed", 1, lambda: Library(lib.root).remove_many(["a", "b"])) == KILLED
    lib.db_path.unlink()
    lib = Library(lib.root)
    assert lib.rebuild_index() == {"kept": [], "added": ["c"], "dropped": []}
    lib.check(fix=True)
    assert lib.names() == ["c"] and _folders(lib) == [keep] and lib.check() == []


def test_check_fix_of_a_removal_reports_each_folder(lib):
    paths = {n: lib.get(n).path.name for n in ("a", "b")}
    assert _killed_at("remove:committed", 1, lambda: Library(lib.root).remove_many(["a", "b"])) == KILLED
    lib = Library(lib.root)
    problems = lib.check(fix=True)
    assert sorted((p.entry, p.message) for p in problems) == [
        (f"entries/{paths[n]}", "folder of a removed support (its removal was interrupted after its commit)")
        for n in ("a", "b")
    ]


# ---------------------------------------------------------------- replace


@pytest.mark.slow
@pytest.mark.parametrize("how", REPAIRS)
@pytest.mark.parametrize(
    "step", ["commit:staged", "commit:marked", "commit:renamed", "commit:committed", "commit:unmarked"]
)
def test_a_killed_replace_keeps_one_version_and_never_brings_the_old_back(lib, step, how):
    old = lib.get("a").path.name
    assert _killed_at(step, 1, lambda: add_mug(Library(lib.root), "a", replace=True, notes="new")) == KILLED
    lib = Library(lib.root)
    committed = step in ("commit:committed", "commit:unmarked")
    assert lib.get("a").meta["notes"] == ("new" if committed else "a")
    _repair(lib, how)
    e = lib.get("a")
    assert e.meta["notes"] == ("new" if committed else "a")
    assert (e.path.name == old) is not committed
    assert lib.names() == ["a", "b", "c"] and len(_folders(lib)) == 3
    lib.remove("a")  # and a removal after the repair is final
    lib.rebuild_index()
    assert lib.names() == ["b", "c"]


# ---------------------------------------------------------------- import


@pytest.fixture()
def exported(lib, tmp_path, _templates):
    shutil.copytree(_templates / "ex", tmp_path / "ex")
    return tmp_path / "ex"


IMPORT_STEPS = [
    ("commit:staged", 1),
    ("commit:renamed", 1),  # one of the two folders in entries/
    ("commit:renamed", 2),
    ("commit:committed", 1),
    ("commit:unmarked", 1),
]


@pytest.mark.slow
@pytest.mark.parametrize("how", REPAIRS)
@pytest.mark.parametrize("step,nth", IMPORT_STEPS)
def test_a_killed_import_is_all_or_nothing_and_a_rerun_succeeds(lib, exported, step, nth, how):
    before = _folders(lib)
    assert _killed_at(step, nth, lambda: Library(lib.root).import_dir(exported)) == KILLED
    lib = Library(lib.root)
    committed = step in ("commit:committed", "commit:unmarked")
    assert lib.names() == (["a", "b", "c", "x", "y"] if committed else ["a", "b", "c"])
    assert all(p.fixable for p in lib.check())
    _repair(lib, how)
    # a rebuild may finish an uncommitted import, but only whole (both folders were renamed)
    finished = committed or (how == "rebuild" and step == "commit:renamed" and nth == 2)
    assert lib.names() == (["a", "b", "c", "x", "y"] if finished else ["a", "b", "c"])
    if not finished:
        assert _folders(lib) == before
    assert lib.import_dir(exported) == ["x", "y"]  # the rerun
    assert lib.names() == ["a", "b", "c", "x", "y"] and lib.check() == []
    assert lib.get("x").meta["notes"] == "x" and lib.get("y").meta["notes"] == "y"


def test_a_killed_import_leaves_no_part_even_without_any_repair(lib, exported):
    generation = lib.generation()
    assert _killed_at("commit:renamed", 1, lambda: Library(lib.root).import_dir(exported)) == KILLED
    lib = Library(lib.root)
    assert lib.names() == ["a", "b", "c"] and lib.generation() == generation
    assert [e.name for e in lib.state().entries] == ["a", "b", "c"]
    assert lib.import_dir(exported) == ["x", "y"]  # leftovers do not block the rerun
    lib.check(fix=True)
    assert lib.check() == [] and lib.names() == ["a", "b", "c", "x", "y"]


def test_an_import_of_a_bad_folder_adds_nothing(lib, exported):
    shutil.copytree(exported / "x", exported / "z")
    (exported / "z" / "image.png").write_bytes(b"not a png")
    with pytest.raises(Exception, match="image"):
        lib.import_dir(exported)
    assert lib.names() == ["a", "b", "c"] and lib.check() == []
    assert list(Path(lib.root / ".staging").iterdir()) == []
