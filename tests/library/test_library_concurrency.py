"""Two processes writing at once lose nothing; a writer killed mid-write leaves the library consistent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from affcorrs.library import Library

_WRITER = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from helpers.library import add_mug
    from affcorrs.library import Library
    lib = Library({root!r})
    tag, n = sys.argv[1], int(sys.argv[2])
    i = 0
    while n < 0 or i < n:
        add_mug(lib, f"{{tag}}{{i}}")
        add_mug(lib, "shared", replace=True, notes=tag)
        i += 1
    print("done", flush=True)
""")


def _writer(tmp_path, root, tag, n):
    script = tmp_path / "writer.py"
    script.write_text(_WRITER.format(tests=os.path.join(os.path.dirname(__file__), ".."), root=str(root)))
    return subprocess.Popen(
        [sys.executable, str(script), tag, str(n)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


@pytest.mark.slow
def test_two_concurrent_writers_lose_nothing(tmp_path):
    root = tmp_path / "lib"
    Library(root)
    procs = [_writer(tmp_path, root, tag, 8) for tag in ("a", "b")]
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    lib = Library(root)
    assert lib.names() == sorted([f"a{i}" for i in range(8)] + [f"b{i}" for i in range(8)] + ["shared"])
    assert lib.get("shared").meta["notes"] in ("a", "b")
    assert lib.check() == []
    assert len(list((root / "entries").iterdir())) == 17


@pytest.mark.slow
def test_killed_writer_leaves_library_consistent(tmp_path):
    root = tmp_path / "lib"
    lib = Library(root)
    p = _writer(tmp_path, root, "k", -1)
    deadline = time.time() + 60
    while len(lib.names()) < 6 and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.037)  # somewhere inside a write
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    names = lib.names()
    assert len(names) >= 6 and "shared" in names
    for n in names:
        lib.get(n).verify()
    assert [x for x in lib.check() if not x.fixable] == []
    lib.check(fix=True)
    assert lib.check() == []
    assert len(list((root / "entries").iterdir())) == len(names)
