"""The library's state: a generation number moved by every committed change (never by a read),
states read in one transaction and cached per generation, and LibraryChanged when an entry of
an old state is read after it was removed or replaced."""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3

import numpy as np
import pytest

import affcorrs.library.store as store
from affcorrs.errors import InputError, LibraryChanged, LibraryError, NotFoundError
from affcorrs.library import Library
from helpers.library import add_mug, poll_forked, start_forked, wait_forked
from helpers.scenes import make_scene


@pytest.fixture()
def lib(tmp_path):
    return Library(tmp_path / "lib")


def _sql(lib: Library, *statements: str) -> None:
    con = sqlite3.connect(lib.db_path)
    for s in statements:
        con.execute(s)
    con.commit()
    con.close()


# ---------------------------------------------------------------- the generation


def test_every_kind_of_change_moves_the_generation_and_no_read_does(lib, tmp_path):
    seen = [lib.generation()]
    assert seen == [0]

    def moved() -> bool:
        seen.append(lib.generation())
        return seen[-1] > seen[-2]

    def still() -> bool:
        seen.append(lib.generation())
        return seen[-1] == seen[-2]

    add_mug(lib)
    assert moved()
    add_mug(lib, "mug2")
    assert moved()
    # reads of every kind
    lib.state(), lib.entries(), lib.names(), "mug" in lib, lib.get("mug").verify(), lib.check()
    lib.export(["mug"], tmp_path / "ex")
    assert still()
    add_mug(lib, replace=True, notes="again")
    assert moved()
    lib.remove("mug2")
    assert moved()
    # refused changes change nothing
    with pytest.raises(LibraryError):
        add_mug(lib)
    with pytest.raises(NotFoundError):
        lib.remove_many(["mug", "nope"])
    assert still() and lib.names() == ["mug"]
    Library(tmp_path / "other").import_dir(tmp_path / "ex")
    lib.remove("mug")
    assert moved()
    lib.import_dir(tmp_path / "ex")
    assert moved()
    lib.check(fix=True)  # nothing to repair
    assert still()
    (lib.root / ".staging" / "left.tmp").write_text("x")  # a leftover: the repair moves it
    lib.check(fix=True)
    assert moved()
    lib.rebuild_index()
    assert moved()
    _sql(lib, "UPDATE supports SET class = 'cup' WHERE name = 'mug'")  # even an edit by hand
    assert moved()


def test_a_new_library_and_an_upgraded_index_have_a_generation(lib):
    add_mug(lib)
    add_mug(lib, "mug2")
    # an index written before the generation and the support.json copies existed
    _sql(
        lib,
        "DROP TRIGGER supports_insert",
        "DROP TRIGGER supports_update",
        "DROP TRIGGER supports_delete",
        "DROP TABLE state",
        "ALTER TABLE supports DROP COLUMN meta",
    )
    old = Library(lib.root)
    state = old.state()
    assert state.names() == ("mug", "mug2") and old.generation() == state.generation
    con = sqlite3.connect(lib.db_path)
    copies = dict(con.execute("SELECT name, meta FROM supports").fetchall())
    con.close()
    for e in state.entries:  # the copies are the files' bytes
        assert copies[e.name] == (e.path / "support.json").read_bytes()
    g = old.generation()
    add_mug(old, "mug3")
    assert old.generation() > g


# ---------------------------------------------------------------- the state


def test_state_fields_and_lookups(lib):
    add_mug(lib, "b")
    add_mug(lib, "a", notes="first")
    state = lib.state()
    assert state.name == "lib" and state.generation == lib.generation() == 2
    assert state.names() == ("a", "b") and [e.name for e in state.entries] == ["a", "b"]
    assert state.get("a").meta["notes"] == "first" and state.get("a").path == lib.get("a").path
    assert state.provenance() == {"library": "lib", "generation": 2, "entries": 2}
    assert len(state) == 2 and "a" in state and "zz" not in state
    for e in state.entries:
        assert e.library == "lib" and e.generation == 2
        assert state.fingerprints()[e.name] == hashlib.sha256((e.path / "support.json").read_bytes()).hexdigest()
    with pytest.raises(NotFoundError, match=r"no support 'zz' in library 'lib' \(generation 2\)"):
        state.get("zz")
    assert str(lib.root) not in json.dumps(state.provenance())
    assert [e.name for e in lib.entries()] == ["a", "b"]
    with pytest.raises(AttributeError):
        state.generation = 3  # frozen


def test_state_is_read_from_the_index_alone(lib, monkeypatch):
    add_mug(lib)
    add_mug(lib, "mug2", notes="two")
    store._STATES.clear()

    def refuse(*a, **k):
        raise AssertionError("state() read an entry file")

    monkeypatch.setattr(store, "read_file", refuse)
    monkeypatch.setattr(store, "decode_image_bytes", refuse)
    state = lib.state()  # a cold read
    assert state.names() == ("mug", "mug2") and state.get("mug2").meta["notes"] == "two"


def test_state_is_cached_per_generation_and_sees_other_processes(lib):
    add_mug(lib)
    first = lib.state()
    assert lib.state() is first and Library(lib.root).state() is first
    assert wait_forked(start_forked(lambda: add_mug(Library(lib.root), "other"))) == 0  # another process
    second = lib.state()
    assert second is not first and second.names() == ("mug", "other") and second.generation > first.generation
    assert first.names() == ("mug",)  # a state never changes
    # an entry that did not change keeps its parsed support.json
    assert second.get("mug").meta is first.get("mug").meta


def test_a_new_index_file_is_a_new_state_even_at_the_same_generation(lib):
    add_mug(lib)
    before = lib.state()
    lib.db_path.unlink()
    fresh = Library(lib.root)
    fresh.rebuild_index()
    after = fresh.state()
    assert after is not before and after.names() == ("mug",)


def test_rows_without_a_copy_or_with_a_damaged_one_are_read_from_their_files(lib):
    add_mug(lib, "a")
    add_mug(lib, "b", notes="bee")
    _sql(lib, "UPDATE supports SET meta = NULL WHERE name = 'a'", "UPDATE supports SET meta = x'00' WHERE name = 'b'")
    state = lib.state()
    assert state.names() == ("a", "b") and state.get("b").meta["notes"] == "bee"


def test_a_broken_row_is_left_out_with_a_warning(lib, caplog):
    add_mug(lib, "a")
    add_mug(lib, "b")
    _sql(lib, "UPDATE supports SET dir = '../../x' WHERE name = 'a'")
    assert lib.state().names() == ("b",)
    assert "not a folder directly under entries/" in caplog.text


# ---------------------------------------------------------------- an old state's entries


def test_reading_a_removed_or_replaced_entry_of_an_old_state_raises_library_changed(lib):
    add_mug(lib)
    add_mug(lib, "kept")
    state = lib.state()
    old = state.get("mug")
    lib.remove("mug")
    for read in (old.load_image, lambda: old.load_mask("grasp"), old.verify):
        with pytest.raises(LibraryChanged) as ei:
            read()
        assert ei.value.message == "support 'mug' changed in library 'lib' (generation 2 -> 3) while in use"
        assert ei.value.hint == "retry: the request/run will use the new state"
        assert isinstance(ei.value, LibraryError)
    state.get("kept").verify()  # the others of the state are still there
    add_mug(lib)
    replaced = lib.state().get("mug")
    add_mug(lib, replace=True, notes="new")
    with pytest.raises(LibraryChanged, match=r"\(generation 4 -> 5\)"):
        replaced.load_masks()
    lib.get("mug").verify()


def test_a_damaged_file_of_a_current_entry_is_a_plain_library_error(lib):
    e = add_mug(lib)
    (e.path / "parts" / "grasp.png").unlink()
    with pytest.raises(LibraryError, match="mask file parts/grasp.png is missing") as ei:
        lib.state().get("mug").load_mask("grasp")
    assert not isinstance(ei.value, LibraryChanged)


def test_an_entry_folder_replaced_by_a_link_is_refused_when_read(lib, tmp_path):
    import shutil

    add_mug(lib)
    e = lib.state().get("mug")
    outside = tmp_path / "x"
    shutil.copytree(e.path, outside)
    shutil.rmtree(e.path)
    os.symlink(outside, e.path)
    with pytest.raises(LibraryError, match="link out of the library"):
        e.load_image()


# ---------------------------------------------------------------- a concurrent writer


def _writer(root, n: int) -> None:
    """``n`` writes of x and y together (replaced, and every third write both removed)."""
    lib = Library(root)
    img, parts = make_scene(0)
    for i in range(n):
        lib.add_many([dict(name=k, image=img, parts=parts, notes=str(i)) for k in ("x", "y")], replace=True)
        if i % 3 == 2:
            lib.remove_many(["x", "y"])  # and go together


@pytest.mark.slow
def test_states_never_mix_two_generations_under_a_concurrent_writer(lib):
    img, parts = make_scene(0)
    lib.add_many([dict(name=n, image=img, parts=parts, notes="start") for n in ("x", "y")])
    pid = start_forked(lambda: _writer(lib.root, 24))  # another process, writing while this one reads
    by_generation: dict[int, dict[str, str]] = {}
    taken, code = 0, None
    while code is None or taken < 5:
        if code is None:
            code = poll_forked(pid)
        store._STATES.clear()  # a cold read every time
        state = Library(lib.root).state()
        taken += 1
        names = state.names()
        assert names in ((), ("x", "y")), names
        if names:  # both of one write
            assert state.get("x").meta["notes"] == state.get("y").meta["notes"]
        assert by_generation.setdefault(state.generation, state.fingerprints()) == state.fingerprints()
    assert code == 0
    assert len(by_generation) > 1


# ---------------------------------------------------------------- removing several at once


def test_remove_many_is_all_or_nothing(lib):
    for n in ("a", "b", "c"):
        add_mug(lib, n)
    with pytest.raises(NotFoundError) as ei:
        lib.remove_many(["a", "nope", "b", "gone"])
    assert ei.value.message == f"no supports 'nope', 'gone' in the library {lib.root}"
    assert "nothing was removed" in ei.value.hint
    assert lib.names() == ["a", "b", "c"]
    assert lib.remove_many(["c", "a", "c"]) == ["c", "a"]
    assert lib.names() == ["b"] and len(list(lib.entries_dir.iterdir())) == 1 and lib.check() == []


def test_add_many_is_all_or_nothing(lib):
    img, parts = make_scene(0)
    add_mug(lib, "b")
    with pytest.raises(LibraryError, match=r"'b' is already in the library"):
        lib.add_many([dict(name=n, image=img, parts=parts) for n in ("a", "b", "c")])
    with pytest.raises(InputError, match="part mask 'grasp' is empty"):
        lib.add_many(
            [dict(name="a", image=img, parts=parts), dict(name="c", image=img, parts={"grasp": np.zeros((96, 128))})]
        )
    with pytest.raises(InputError, match="given twice"):
        lib.add_many([dict(name="a", image=img, parts=parts)] * 2)
    assert lib.names() == ["b"] and lib.check() == [] and list((lib.root / ".staging").iterdir()) == []
