"""Cost of reading the library's state (affcorrs.library.Library.state) against its size (a
benchmark script, not a test).

Usage:
    python bench/bench_library_state.py [--entries 2000] [--runs 7] [--size 16] [--out FILE.json]

A temporary library of ``--entries`` synthetic supports (``--size`` px square images, one part
each, added in one ``add_many``; the build is not timed), then the medians (and minima) over
``--runs`` runs of:

* ``cold``: ``state()`` with this process's state caches emptied first (the index read in one
  transaction, every support.json copy checked and parsed);
* ``warm``: ``state()`` again at an unchanged generation (one SQLite read);
* ``generation``: ``generation()`` alone;
* ``after_one_change``: ``state()`` after one support was replaced (the unchanged entries'
  parsed metas are reused);
* ``get_each``: ``[lib.get(n) for n in lib.names()]``, each entry's support.json read from its
  folder and hashed: how the entries were listed before the state existed (for comparison);
* with ``--memory-backbone NAME``, the Memory of the same library (real entries, their real
  descriptors): ``memory_first_build`` (every view described and the descriptor store written,
  once) and ``memory_warm_build``, ``Memory(library, model)`` with this process's state caches
  emptied first: the library's state read cold and the store read, what a new process or a
  changed library pays (``--memory-load-size`` px images, so describing stays short).

Prints one JSON object (seconds; the machine, versions and the command); ``--out`` also writes it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import shlex
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import affcorrs  # noqa: E402
import affcorrs.library.store as store  # noqa: E402
from _common import emit  # noqa: E402
from affcorrs import AffCorrs  # noqa: E402
from affcorrs.library import Library  # noqa: E402
from affcorrs.memory import Memory  # noqa: E402
from record import machine  # noqa: E402


def _supports(n: int, size: int):
    rng = np.random.default_rng(0)
    mask = np.zeros((size, size), bool)
    mask[size // 4 : 3 * size // 4, size // 4 : 3 * size // 4] = True
    for i in range(n):
        yield dict(
            name=f"s{i:06d}",
            image=rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            parts={"grasp": mask},
            cls=f"c{i % 17}",
        )


def _timed(fn: Callable[[], object], runs: int, before: Callable[[], object] | None = None) -> dict[str, float]:
    times = []
    for _ in range(runs):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median": statistics.median(times), "min": min(times), "runs": runs}


def _cold() -> None:
    store._STATES.clear()
    store._METAS.clear()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--entries", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--size", type=int, default=16, help="image side in pixels")
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--memory-backbone", help="also time a Memory build of the library with this backbone")
    ap.add_argument("--memory-load-size", type=int, default=32, help="the model's load_size for --memory-backbone")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="affcorrs-bench-state-") as tmp:
        lib = Library(Path(tmp) / "lib")
        t0 = time.perf_counter()
        lib.add_many(_supports(args.entries, args.size))
        build = time.perf_counter() - t0
        assert len(lib.state()) == args.entries
        results = {
            "cold": _timed(lib.state, args.runs, before=_cold),
            "warm": _timed(lib.state, args.runs, before=lib.state),
            "generation": _timed(lib.generation, args.runs),
        }
        rng = np.random.default_rng(1)
        mask = np.zeros((args.size, args.size), bool)
        mask[: args.size // 2] = True

        def one_change() -> None:
            image = rng.integers(0, 256, (args.size, args.size, 3), dtype=np.uint8)
            lib.add("s000000", image, {"grasp": mask}, replace=True)

        results["after_one_change"] = _timed(lib.state, args.runs, before=one_change)
        results["get_each"] = _timed(lambda: [lib.get(n) for n in lib.names()], max(1, min(args.runs, 3)))
        if args.memory_backbone:
            model = AffCorrs.from_pretrained(args.memory_backbone, config={"load_size": args.memory_load_size})
            t0 = time.perf_counter()
            first = Memory(lib, model)
            results["memory_first_build"] = {"median": time.perf_counter() - t0, "runs": 1}
            results["memory_warm_build"] = _timed(lambda: Memory(lib, model), args.runs, before=_cold)
            memory = {
                "backbone": args.memory_backbone,
                "weights_sha256": model.provenance().get("weights", {}).get("sha256"),
                "load_size": args.memory_load_size,
                "views": len(first),
                "dim": int(first._matrix.shape[1]),
            }
    report = {
        "what": "Library.state() against the library's size (seconds)",
        "entries": args.entries,
        "image_size": args.size,
        "build_seconds": build,
        "results": results,
        "memory": memory if args.memory_backbone else None,
        "machine": {**machine(), "load_average_after": [round(x, 2) for x in os.getloadavg()]},
        "versions": {"affcorrs": affcorrs.__version__, "python": platform.python_version()},
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "command": shlex.join([sys.executable, *sys.argv]),
    }
    emit(report, args.out)


if __name__ == "__main__":
    main()
