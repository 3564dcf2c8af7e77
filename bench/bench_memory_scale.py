"""How the affordance memory scales: a warm build, retrieval per query and peak memory at 2k, 10k and
100k library entries (a benchmark script, not a test).

Usage:
    python bench/bench_memory_scale.py --out docs/results/memory_scale.json
        [--sizes 2000,10000,100000] [--repeats 5] [--queries 50] [--backbone vgg16_hed]
        [--weights FILE] [--dim D] [--views both] [--threads N] [--no-isolate]

For each size N, a synthetic library state of N entries (:class:`affcorrs.library.LibraryState` of
:class:`affcorrs.library.SupportEntry` records made in memory, seeded: half with the part
``grasp``, every entry with ``body``, a tenth negatives, ten classes; their content digests
random, no file behind them) and its descriptor store (:mod:`affcorrs.memory.index`, N x 2 views
of seeded random unit rows of the backbone's descriptor length, keyed for the model) are written
once; then, in a fresh process per size (unless ``--no-isolate``), the medians over ``--repeats``
runs of:

- the warm build, ``Memory(state, model, MemorySettings(views=...))``: the store read and every
  row validated, no entry described (the script fails if one is) and no image decoded (there
  are none);
- retrieval, ``memory.retrieve(target, "grasp", k)`` with ``k`` the default re-ranking depth,
  median over ``--queries`` random unit queries;
- peak memory: ``tracemalloc``'s peak over one warm build (Python and numpy allocations; torch's
  own are not traced) and the process' maximum resident set (``resource.getrusage``), with the
  resident set before the first build beside it.

The model keys the store (its backbone, weights' sha256 and config) and gives the descriptor
length (its features of one image, unless ``--dim``): ``--backbone`` with ``--weights`` or its own
weights (``vgg16_hed``'s install from PyPI), else a random init of its layout saved to a temporary
file (a ViT; its sha256 recorded, ``weights.random_init`` true).  The JSON record names the CPU (model, ISA flags), the torch and numpy
versions, the backbone key and weights sha256, and every number.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "src"))

from _common import emit  # noqa: E402
from record import git_state, machine, sha256, versions  # noqa: E402

BUILD_GOAL_S = 0.5  # "a warm build of 2000 entries takes at most 0.5 s"


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, np.float64)
    return {"median_s": float(np.median(a)), "min_s": float(a.min()), "max_s": float(a.max()), "n": int(a.size)}


def _rss_mb() -> float:
    """The process' resident set now, MB (10^6 bytes)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6  # Linux: KiB


def synthetic_state(n: int, root: Path, seed: int):
    """A library state of ``n`` entries made in memory (nothing on disk), the same for a seed."""
    from affcorrs.library import SupportEntry
    from affcorrs.library.store import LibraryState

    rng = np.random.default_rng([seed, n])
    digests = rng.integers(0, 256, size=(n, 3, 32), dtype=np.uint8)
    grasp = rng.random(n) < 0.5
    negative = rng.random(n) < 0.1
    entries = []
    for i in range(n):
        img, body, handle = (bytes(d).hex() for d in digests[i])
        parts = {}
        if not negative[i]:
            parts["body"] = {"mask": "body.png", "skill": None, "sha256": body, "pixels": 100}
            if grasp[i]:
                parts["grasp"] = {"mask": "grasp.png", "skill": "grasp", "sha256": handle, "pixels": 50}
        meta = {"name": f"e{i:06d}", "image": {"file": "image.png", "sha256": img}, "parts": parts}
        if negative[i]:
            meta["negative"] = True
        cls = f"class{i % 10}"
        entries.append(SupportEntry(f"e{i:06d}", cls, parts, (480, 640), root / "entries" / f"e{i:06d}", meta))
    return LibraryState("synthetic", 1, tuple(entries), root)


def write_store(state, model, views: tuple[str, ...], dim: int, cache: Path, seed: int) -> Path:
    """The descriptor store of ``state``'s views: seeded random unit rows, as a build would write it."""
    from affcorrs.memory.index import DescriptorStore, StoredRow, store_material

    material = store_material(model, views, "pooled")
    if material is None:
        raise SystemExit("the model's weights have no sha256: the store needs a weights file")
    rng = np.random.default_rng([seed, len(state.entries), dim])
    store = DescriptorStore(cache, material)
    rows = []
    for e in state.entries:
        content = e.content_sha256
        for view in views:
            g = rng.standard_normal(dim).astype(np.float32)
            g /= np.linalg.norm(g)
            features = hashlib.sha256(f"{content}|{view}".encode()).hexdigest()
            rows.append(StoredRow(e.name, view, tuple(e.parts), e.negative, e.cls, content, features, g))
    store.write(rows)
    return store.path


def load_model(args):
    from affcorrs import AffCorrs

    return AffCorrs.from_pretrained(args.backbone, weights=args.weights_file, device="cpu")


def measure(args, n: int) -> dict:
    """One size's numbers in this process: its state and the store written before (by the parent)."""
    import torch

    from affcorrs.memory import Memory, MemorySettings, MemoryTarget

    torch.set_num_threads(args.threads)
    root = Path(args.work) / f"n{n}"
    state = synthetic_state(n, root, args.seed)
    model = load_model(args)
    settings = MemorySettings(views=args.views)

    class WarmOnly(Memory):
        """A Memory whose build may only read the store: describing an entry is a failed run."""

        def _describe(self, entry, view):
            raise RuntimeError(f"a warm build described {entry.name!r} ({view}): the store did not hold it")

    rss_before = _rss_mb()
    builds = []
    mem = None
    for _ in range(args.repeats):
        del mem
        t0 = time.perf_counter()
        mem = WarmOnly(state, model, settings, cache_dir=root / "cache")
        builds.append(time.perf_counter() - t0)
    tracemalloc.start()
    WarmOnly(state, model, settings, cache_dir=root / "cache")
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert mem is not None and len(mem) == n * len(settings.view_set)
    k = settings.rerank_n
    rng = np.random.default_rng([args.seed, n, 1])
    qs = rng.standard_normal((args.queries, mem._matrix.shape[1])).astype(np.float32)
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    mem.retrieve(MemoryTarget(None, qs[0]), "grasp", k)  # type: ignore[arg-type]  # warm-up
    ret = []
    for q in qs:
        t0 = time.perf_counter()
        mem.retrieve(MemoryTarget(None, q), "grasp", k)  # type: ignore[arg-type]
        ret.append(time.perf_counter() - t0)
    return {
        "entries": n,
        "views": len(mem),
        "candidates_with_grasp": int(mem._candidates("grasp").size),
        "matrix_mb": mem._matrix.nbytes / 1e6,
        "store_mb": sum(f.stat().st_size for f in (root / "cache" / "memory").glob("*.safetensors")) / 1e6,
        "build": _stats(builds),
        "build_runs_s": builds,
        "retrieve": {**_stats(ret), "k": k, "queries": len(qs)},
        "tracemalloc_peak_build_mb": traced_peak / 1e6,
        "rss_before_build_mb": rss_before,
        "max_rss_mb": _max_rss_mb(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write the JSON report here (also printed)")
    ap.add_argument("--sizes", default="2000,10000,100000", help="library sizes (entries), comma-separated")
    ap.add_argument("--repeats", type=int, default=5, help="warm builds per size (median over them)")
    ap.add_argument("--queries", type=int, default=50, help="retrieval queries per size (median over them)")
    ap.add_argument("--backbone", default="vgg16_hed", help="the model the store is keyed for (default vgg16_hed)")
    ap.add_argument("--weights", help="its weights file (default: its own, else a random init of its layout)")
    ap.add_argument("--dim", type=int, help="descriptor length (default: read from the model's features)")
    ap.add_argument("--views", default="both", choices=("original", "both"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--no-isolate", action="store_true", help="measure every size in this process")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)  # one size, in a child process
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--weights-file", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args, args.child)))
        return 0
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]

    import torch

    torch.set_num_threads(args.threads)
    started = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="affcorrs-memory-scale-") as work:
        args.work = work
        random_init = False
        if args.weights:
            args.weights_file = args.weights
        else:
            from affcorrs import AffCorrs, WeightsError

            args.weights_file = None  # the backbone's own weights
            try:
                own = AffCorrs.from_pretrained(args.backbone, device="cpu").provenance().get("weights") or {}
                random_init = not own.get("sha256")
            except WeightsError:
                random_init = True
            if random_init:  # a random init of its layout, saved so the store has a weights sha256
                args.weights_file = _random_weights(args.backbone, Path(work))
        model = load_model(args)
        prov = model.provenance()
        w = prov.get("weights") or {}
        dim = args.dim
        if dim is None:
            img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
            dim = int(model.describe(img).desc.shape[1])
        views = {"original": ("original",), "both": ("original", "mirror")}[args.views]
        report: dict = {
            "benchmark": "memory_scale",
            "command": shlex.join(["python", *(sys.argv if argv is None else ["bench/bench_memory_scale.py", *argv])]),
            "started_utc": started.isoformat(),
            "machine": {**machine(), "machine": platform.machine()},
            "threads": args.threads,
            "load_average_before": [round(x, 2) for x in load0],
            "versions": versions(),
            **git_state(),
            "backbone": args.backbone,
            "weights": {
                "file": Path(w["path"]).name if w.get("path") else None,
                "sha256": w.get("sha256") or (sha256(args.weights_file) if args.weights_file else None),
                "random_init": random_init,
            },
            "dim": dim,
            "views": list(views),
            "isolated": not args.no_isolate,
            "goal": {"warm_build_s_at_2000": BUILD_GOAL_S},
            "sizes": {},
        }
        for n in sizes:
            t0 = time.perf_counter()
            state = synthetic_state(n, Path(work) / f"n{n}", args.seed)
            store = write_store(state, model, views, dim, Path(work) / f"n{n}" / "cache", args.seed)
            setup = time.perf_counter() - t0
            del state
            if args.no_isolate:
                row = measure(args, n)
            else:
                cmd = [
                    sys.executable, str(Path(__file__).resolve()), "--child", str(n), "--work", work,
                    *(["--weights-file", args.weights_file] if args.weights_file else []),
                    "--backbone", args.backbone, "--views", args.views,
                    "--repeats", str(args.repeats), "--queries", str(args.queries), "--seed", str(args.seed),
                    "--threads", str(args.threads),
                ]  # fmt: skip
                out = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if out.returncode != 0:
                    raise SystemExit(f"size {n}: the measuring process failed:\n{out.stderr[-4000:]}")
                row = json.loads(out.stdout.strip().splitlines()[-1])
            row["setup_s"] = setup
            row["store_file"] = store.name
            report["sizes"][str(n)] = row
            print(
                f"[memory scale] N={n:>7d}: warm build {row['build']['median_s'] * 1e3:.1f} ms, retrieve "
                f"{row['retrieve']['median_s'] * 1e3:.3f} ms (k={row['retrieve']['k']}), traced peak "
                f"{row['tracemalloc_peak_build_mb']:.0f} MB, max RSS {row['max_rss_mb']:.0f} MB",
                flush=True,
            )
    report["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    report["wall_s"] = time.perf_counter() - t_start
    at = report["sizes"].get("2000")
    report["verdict"] = (
        {"warm_build_2000_median_s": at["build"]["median_s"], "goal_met": at["build"]["median_s"] <= BUILD_GOAL_S}
        if at
        else {}
    )
    emit(report, args.out)
    return 0


def _random_weights(backbone: str, folder: Path) -> str:
    """A random init of ``backbone``'s network saved as a bare state dict (the layout its loader reads)."""
    import torch

    from affcorrs.backbones import get_spec
    from affcorrs.backbones.vit_model import create

    spec = get_spec(backbone)
    timm = (spec.extra or {}).get("timm")
    if not timm:
        raise SystemExit(f"--backbone {backbone} has no timm layout to draw random weights for: pass --weights FILE")
    net = create(timm, seed=0, **((spec.extra or {}).get("timm_kwargs") or {}))
    path = folder / f"{backbone}_random.pth"
    torch.save(net.state_dict(), path)
    return str(path)


if __name__ == "__main__":
    sys.exit(main())
