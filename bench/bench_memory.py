"""Speed of the affordance memory (affcorrs.memory): retrieval against the memory's size, and the
cost of top-K fusion against one ordinary transfer (a benchmark script, not a test).

Usage:
    python bench/bench_memory.py --out docs/results/memory_bench.json
        [--sizes 1000,10000,100000] [--queries 30] [--repeats 5] [--dim D] [--threads 2]
        [--library mug_02,knife_01,hammer_01,spoon_01] [--support mug_02] [--target mug_03]
        [--views original] [--no-fusion] [--no-faiss]
    python bench/bench_memory.py --auto-library DIR --out docs/results/memory_auto_bench.json
        [--auto-support cup_01] [--auto-target mug_03] [--auto-part contain] [--repeats 5]

1. Retrieval (synthetic, seeded): for each memory size M (views), M random unit rows of the
   offline backbone's descriptor size (read from its features; ``--dim`` skips the model), the
   median over ``--queries`` random unit queries of (a) :func:`affcorrs.memory.rank` alone
   (k = 3) and (b) the whole :meth:`Memory.retrieve` path (the candidate filter by part, the
   gather of the candidates' rows, the ranking, the Ranking) on a Memory whose internal arrays
   are set to that matrix (half the views have "grasp", a tenth are negatives); with
   faiss-cpu importable, an exact ``IndexFlatIP`` search at the same sizes.  Also the matrix's
   size in MB (10^6 bytes).
2. Fusion (real): ``vgg16_hed`` on UMD_i with depth (its config has ``depth_weight > 0``, so
   depth goes in as the CLI's ``--target-depth`` would), a temporary Library of the
   ``--library`` objects with their ground-truth grasp masks, and one ``--target`` object: the
   medians of ``--repeats`` interleaved runs of (a) one ordinary transfer of "grasp" from the
   prepared ``--support`` (``model.transfer(support, image, depth=...)``: the target prepared
   each time, what a user pays per target) and (b) ``memory.prepare_target`` +
   ``memory.transfer(mt, ["grasp"], top_k=K)`` on a warm Memory (its supports prepared), for
   K = 3 and K = 1; the ratios (b)/(a).  Also the one-time cost of building the Memory
   (describing its entries): cold (empty cache), features cached but not the descriptors,
   and warm (both cached).

3. ``--auto-library DIR`` (instead of 1 and 2): ``transfer --support auto`` against a one-support
   transfer, as the CLI runs them after the model is loaded, on a library built beforehand
   (``AFFCORRS_LIBRARY=DIR affcorrs library import-umdi --data UMD_i --exclude-class mug
   --exclude-class knife``: 64 entries, seven parts).  The library's caches are warmed first (its
   entries described, timed as ``cold_build_s`` when they were not), then the medians of
   ``--repeats`` rounds, the four variants in a rotating order each round: (a) one support, one
   part: ``prepare_library_support`` of ``--auto-support`` and ``model.transfer`` of
   ``--auto-part``; (b) the same, all its parts; (c) ``--support auto`` of ``--auto-part``:
   ``Memory(library, model)`` + ``prepare_target`` + ``transfer`` with the defaults; (d) the
   same, every part of the library.  The ratios (c)/(a) and (d)/(b) are the goals' (1.5 and 3),
   and each variant's work is counted on its last round: backbone passes, support preparations
   (k-means), target matches and CRF calls.

Every number, the machine (CPU, cores, load average before and after), versions, backbone,
weights file and sha256, the date and the command go to ``--out`` (JSON, written whole).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

# --blas-threads must act before numpy loads its BLAS (OpenBLAS reads the variable once, at load)
if "--blas-threads" in sys.argv[:-1]:
    os.environ["OPENBLAS_NUM_THREADS"] = sys.argv[sys.argv.index("--blas-threads") + 1]

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "src"))

from _common import emit  # noqa: E402
from record import git_state, machine, sha256, versions  # noqa: E402

RETRIEVAL_GOAL_S = 0.010  # "retrieval under 10 ms per target for 1,000 entries"
FUSION_GOAL_RATIO = 2.5  # "top-3 fusion under 2.5x one transfer's time"


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, np.float64)
    return {
        "median_s": float(np.median(a)),
        "min_s": float(a.min()),
        "p90_s": float(np.percentile(a, 90)),
        "n": int(a.size),
    }


def _timed(fn, *a, **kw) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    return time.perf_counter() - t0, out


def unit_rows(rng: np.random.Generator, m: int, d: int) -> np.ndarray:
    x = rng.standard_normal((m, d), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def synthetic_memory(matrix: np.ndarray, rng: np.random.Generator, model=None):
    """A Memory whose internal arrays are ``matrix`` (views: half with "grasp", a tenth negative)."""
    from affcorrs.library import Library
    from affcorrs.memory import VIEWS, Memory
    from affcorrs.memory.core import _View

    m = matrix.shape[0]
    has_grasp = rng.random(m) < 0.5
    negative = rng.random(m) < 0.1
    with tempfile.TemporaryDirectory() as tmp:
        mem = Memory(Library(tmp), model, use_cache=False)  # empty library: nothing described
    mem._views = [
        _View(
            f"e{i // 2}",
            VIEWS[i % 2],
            () if negative[i] else (("grasp", "contain") if has_grasp[i] else ("contain",)),
            bool(negative[i]),
        )
        for i in range(m)
    ]
    mem._matrix = matrix  # row i: view i's descriptor
    return mem


def retrieval_bench(sizes: list[int], dim: int, queries: int, k: int, seed: int, use_faiss: bool, model=None) -> dict:
    from affcorrs.memory import MemoryTarget, rank

    faiss = None
    faiss_note = None
    if use_faiss:
        try:
            import faiss  # type: ignore[import-not-found]
        except ImportError as exc:
            faiss_note = f"faiss not importable ({exc}); pip install faiss-cpu to compare"
    else:
        faiss_note = "skipped (--no-faiss)"
    out: dict = {"dim": dim, "k": k, "queries": queries, "seed": seed, "sizes": {}}
    if faiss is None:
        out["faiss"] = faiss_note
    else:
        out["faiss"] = {
            "version": faiss.__version__,
            "index": "IndexFlatIP (exact)",
            "omp_threads": faiss.omp_get_max_threads(),
        }
    for m in sizes:
        rng = np.random.default_rng(seed + m)
        t_gen, matrix = _timed(unit_rows, rng, m, dim)
        qs = unit_rows(rng, queries, dim)
        mem = synthetic_memory(matrix, rng, model)
        cand = mem._candidates("grasp")
        # warm-up (first touch of the matrix, BLAS start)
        rank(qs[0], matrix, k)
        mem.retrieve(MemoryTarget(None, qs[0]), "grasp", k)  # type: ignore[arg-type]
        t_rank, t_ret, t_cand, t_gather = [], [], [], []
        agree = 0
        for q in qs:
            dt_, (idx, _) = _timed(rank, q, matrix, k)
            t_rank.append(dt_)
            dt_, ranking = _timed(mem.retrieve, MemoryTarget(None, q), "grasp", k)  # type: ignore[arg-type]
            t_ret.append(dt_)
            dt_, c = _timed(mem._candidates, "grasp")
            t_cand.append(dt_)
            dt_, _sub = _timed(matrix.__getitem__, c)
            t_gather.append(dt_)
            del _sub
            ref_idx, _ = rank(q, matrix[cand], k)
            agree += [mem._views[cand[i]].entry for i in ref_idx] == [h.entry for h in ranking.hits]
        row = {
            "views": m,
            "candidates_with_grasp": int(cand.size),
            "matrix_mb": matrix.nbytes / 1e6,
            "generate_s": t_gen,
            "rank": _stats(t_rank),
            "retrieve": _stats(t_ret),
            "retrieve_breakdown": {
                "candidates_filter": _stats(t_cand),
                "gather_candidate_rows": _stats(t_gather),
                "gathered_mb": matrix[:1].nbytes * cand.size / 1e6,
            },
            "retrieve_agrees_with_rank_on_candidates": f"{agree}/{len(qs)}",
        }
        if faiss is not None:
            t_build, index = _timed(_faiss_index, faiss, matrix)
            index.search(qs[:1], k)
            t_f, same = [], 0
            for q in qs:
                dt_, (_, fi) = _timed(index.search, q[None, :], k)
                t_f.append(dt_)
                same += set(fi[0].tolist()) == set(rank(q, matrix, k)[0].tolist())
            row["faiss_flat_ip"] = {
                "build_s": t_build,
                "search": _stats(t_f),
                "same_top_k_as_rank": f"{same}/{len(qs)}",
            }
            del index
        out["sizes"][str(m)] = row
        print(
            f"[retrieval] M={m:>7d} D={dim}: rank {1e3 * row['rank']['median_s']:.3f} ms, "
            f"retrieve {1e3 * row['retrieve']['median_s']:.3f} ms "
            f"(filter {1e3 * row['retrieve_breakdown']['candidates_filter']['median_s']:.3f} ms, "
            f"gather {1e3 * row['retrieve_breakdown']['gather_candidate_rows']['median_s']:.3f} ms)"
            + (f", faiss {1e3 * row['faiss_flat_ip']['search']['median_s']:.3f} ms" if "faiss_flat_ip" in row else "")
            + f", matrix {row['matrix_mb']:.1f} MB",
            flush=True,
        )
        del mem, matrix, qs
    return out


def _faiss_index(faiss, matrix: np.ndarray):
    index = faiss.IndexFlatIP(matrix.shape[1])
    index.add(matrix)
    return index


def fusion_bench(
    model, samples: dict, lib_names: list[str], support_name: str, target_name: str, repeats: int, views: str
) -> dict:
    from affcorrs.library import Library
    from affcorrs.library.cache import prepare_library_support
    from affcorrs.memory import Memory, MemorySettings

    part = "grasp"
    for n in [*lib_names, target_name]:
        if n not in samples:
            raise SystemExit(f"no UMD_i object {n!r}")
        if not samples[n].gt(part).any():
            raise SystemExit(f"UMD_i object {n!r} has no {part!r}")
    if support_name not in lib_names:
        raise SystemExit(f"--support {support_name} must be one of --library {lib_names}")
    if target_name in lib_names:
        raise SystemExit(f"--target {target_name} is in the library")
    tgt = samples[target_name]
    t_img, t_depth = tgt.load_rgb(), tgt.load_depth()
    use_depth = model.config.depth_weight > 0
    out: dict = {
        "part": part,
        "library": lib_names,
        "support": support_name,
        "target": target_name,
        "views": views,
        "depth": use_depth,
        "target_mask": None,
        "target_foreground": "the model's own (saliency)",
        "repeats": repeats,
    }
    with tempfile.TemporaryDirectory() as tmp:
        lib = Library(tmp)
        for n in lib_names:
            s = samples[n]
            lib.add(n, s.load_rgb(), {part: s.gt(part)}, cls=s.cls, depth=s.load_depth())
        cache = Path(tmp) / "cache"
        # one-time cost of the Memory: cold, features cached only, warm
        build = {}
        settings = MemorySettings(views=views)
        t, mem = _timed(Memory, lib, model, settings)
        build["cold_s"] = t
        for f in (cache / "memory").glob("*.safetensors"):  # the descriptor store
            f.unlink()
        build["features_cached_s"] = _timed(Memory, lib, model, settings)[0]
        warm = [_timed(Memory, lib, model, settings)[0] for _ in range(3)]
        build["warm_s"] = statistics.median(warm)
        build["warm_runs_s"] = warm
        build["views_described"] = len(mem)
        out["memory_build"] = build
        print(
            f"[memory build] {len(mem)} views: cold {build['cold_s']:.2f} s, features cached "
            f"{build['features_cached_s']:.3f} s, warm {build['warm_s'] * 1e3:.1f} ms",
            flush=True,
        )
        mem = Memory(lib, model, settings)
        t, (support, _) = _timed(prepare_library_support, lib, model, support_name)
        out["support_prepare_s"] = t
        dep = t_depth if use_depth else None

        def plain():
            return model.transfer(support, t_img, parts=[part], depth=dep)

        def fused(k):
            def run():  # retrieval's order, the first defaults' fusion
                mt = mem.prepare_target(t_img, depth=dep)
                return mem.transfer(mt, [part], settings.replace(top_k=k, fusion="weighted", rerank="sim")).result

            return run

        def default():  # MemorySettings(): the top views re-ranked, the first ones fused
            mt = mem.prepare_target(t_img, depth=dep)
            return mem.transfer(mt, [part]).result

        variants = {
            "single_transfer": plain,
            "memory_top3": fused(3),
            "memory_top1": fused(1),
            "memory_default": default,
        }
        # warm-up: prepares the Memory's supports (LRU) and the backbone
        t_first = {}
        for name, fn in variants.items():
            t_first[name] = _timed(fn)[0]
        out["first_call_s"] = t_first
        times: dict[str, list[float]] = {n: [] for n in variants}
        stages: dict[str, dict[str, list[float]]] = {n: {} for n in variants}
        last = {}
        names = list(variants)
        for r in range(repeats):
            for name in names[r % len(names) :] + names[: r % len(names)]:  # rotate the order
                dt_, res = _timed(variants[name])
                times[name].append(dt_)
                for key, v in res.seconds.items():
                    stages[name].setdefault(key, []).append(v)
                last[name] = res
        base = statistics.median(times["single_transfer"])
        for name in names:
            med = statistics.median(times[name])
            res = last[name]
            out[name] = {
                "median_s": med,
                "runs_s": times[name],
                "stage_median_s": {k: statistics.median(v) for k, v in stages[name].items()},
                "mask_pixels": int(res.masks[part].sum()),
                "present": res.presence.get(part) if isinstance(res.presence, dict) else None,
            }
            if name != "single_transfer":
                out[name]["ratio_to_single_transfer"] = med / base
                out[name]["supports"] = res.provenance["memory"]["parts"][part]
            print(
                f"[fusion] {name:16s} median {med:.3f} s over {repeats}"
                + (f"  ({med / base:.2f}x one transfer)" if name != "single_transfer" else ""),
                flush=True,
            )
    return out


AUTO_ONE_PART_GOAL = 1.5  # "--support auto costs at most 1.5x a one-support transfer for one part"
AUTO_ALL_PARTS_GOAL = 3.0  # "... and at most 3x a one-support transfer of all parts for every part"


def _counters():
    """Count backbone passes, support preparations, target matches and CRF calls (wrapping the
    functions the pipeline and the memory call by name); returns the counts dict."""
    import affcorrs.memory.core as core
    import affcorrs.pipeline as pipeline
    import affcorrs.scoring as scoring

    counts = {"backbone": 0, "prepare_support": 0, "match_target": 0, "crf": 0}

    def wrap(owner, name, key):
        real = getattr(owner, name)

        def counted(*a, **kw):
            counts[key] += 1
            return real(*a, **kw)

        setattr(owner, name, counted)

    wrap(pipeline, "describe", "backbone")
    wrap(pipeline.AffCorrs, "prepare_support", "prepare_support")
    wrap(scoring, "match_target", "match_target")  # AffCorrs.transfer's
    wrap(core, "match_target", "match_target")  # the memory's
    wrap(scoring, "refine", "crf")
    return counts


def auto_bench(
    model, samples: dict, library: str, support_name: str, target_name: str, part: str, repeats: int
) -> dict:
    from affcorrs.library import Library
    from affcorrs.library.cache import prepare_library_support
    from affcorrs.memory import Memory

    lib = Library(library)
    tgt = samples[target_name]
    if target_name in set(lib.names()):
        raise SystemExit(f"--auto-target {target_name} is in the library {library}")
    img, depth = tgt.load_rgb(), tgt.load_depth()
    t, mem = _timed(Memory, lib, model)
    all_parts = sorted(mem.parts())
    entry = lib.get(support_name)
    if part not in entry.parts or part not in all_parts:
        raise SystemExit(f"--auto-part {part} is not a part of {support_name} ({sorted(entry.parts)})")
    out: dict = {
        "library": str(library),
        "entries": len(lib.names()),
        "library_parts": all_parts,
        "support": support_name,
        "support_parts": sorted(entry.parts),
        "target": target_name,
        "part": part,
        "repeats": repeats,
        "first_build_s": t,
        "settings": mem.settings.to_dict(),
    }

    def one_support(parts):
        def run():  # what `affcorrs transfer --support NAME` does once the model is loaded
            sup, _ = prepare_library_support(lib, model, support_name)
            return model.transfer(sup, img, parts=parts, depth=depth)

        return run

    def auto(parts):
        def run():  # what `affcorrs transfer --support auto` does once the model is loaded
            memory = Memory(lib, model)
            return memory.transfer(memory.prepare_target(img, depth=depth), parts).result

        return run

    variants = {
        "one_support_one_part": one_support([part]),
        "one_support_all_parts": one_support(None),
        "auto_one_part": auto([part]),
        "auto_all_parts": auto(all_parts),
    }
    out["warm_up_s"] = {n: _timed(fn)[0] for n, fn in variants.items()}  # fills the prepared-support store
    counts = _counters()
    names = list(variants)
    times: dict[str, list[float]] = {n: [] for n in names}
    work: dict[str, dict[str, int]] = {}
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:  # rotate the order
            for k in counts:
                counts[k] = 0
            times[name].append(_timed(variants[name])[0])
            work[name] = dict(counts)
    for name in names:
        out[name] = {"median_s": statistics.median(times[name]), "runs_s": times[name], "work": work[name]}
    out["ratio_one_part"] = out["auto_one_part"]["median_s"] / out["one_support_one_part"]["median_s"]
    out["ratio_all_parts"] = out["auto_all_parts"]["median_s"] / out["one_support_all_parts"]["median_s"]
    for name in names:
        print(f"[auto] {name:22s} median {out[name]['median_s']:.3f} s  work {out[name]['work']}", flush=True)
    print(f"[auto] ratios: one part {out['ratio_one_part']:.2f}x, all parts {out['ratio_all_parts']:.2f}x", flush=True)
    return out


def auto(model, samples: dict, args: argparse.Namespace) -> dict:
    return auto_bench(
        model, samples, args.auto_library, args.auto_support, args.auto_target, args.auto_part, args.repeats
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write the JSON report here (also printed)")
    ap.add_argument("--sizes", default="1000,10000,100000", help="memory sizes M (views), comma-separated")
    ap.add_argument("--queries", type=int, default=30, help="queries per size (median over them)")
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--dim", type=int, help="descriptor size (default: read from the backbone's features)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved runs of each fusion variant")
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="weights file (default: the backbone's own source)")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument("--library", default="mug_02,knife_01,hammer_01,spoon_01", help="UMD_i objects of the library")
    ap.add_argument("--support", default="mug_02", help="the support of the ordinary transfer")
    ap.add_argument("--target", default="mug_03", help="the UMD_i target")
    ap.add_argument(
        "--views", default="original", choices=["original", "both"], help="the Memory's views (CLI default)"
    )
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--blas-threads",
        help="numpy's BLAS threads (sets OPENBLAS_NUM_THREADS before numpy loads; default: its own choice)",
    )
    ap.add_argument("--no-fusion", action="store_true", help="retrieval only (with --dim: no model, no data)")
    ap.add_argument("--no-faiss", action="store_true")
    ap.add_argument("--auto-library", metavar="DIR", help="time --support auto against one support on this library")
    ap.add_argument("--auto-support", default="cup_01", help="the one support (a library entry)")
    ap.add_argument("--auto-target", default="mug_03", help="the UMD_i target (not in the library)")
    ap.add_argument("--auto-part", default="contain", help="the one part (of the support and the library)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if args.queries < 20:
        print(f"note: --queries {args.queries} is under the 20 the report asks for", file=sys.stderr)

    import torch

    torch.set_num_threads(args.threads)
    started = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    report: dict = {
        "benchmark": "memory",
        "command": shlex.join(["python", *(sys.argv if argv is None else ["bench/bench_memory.py", *argv])]),
        "started_utc": started.isoformat(),
        "machine": machine(),
        "threads": torch.get_num_threads(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS") or "default (OpenBLAS: one per core)",
        "load_average_before": [round(x, 2) for x in load0],
        "versions": versions(),
        **git_state(),
        "goals": {
            "retrieval_s_at_1000": RETRIEVAL_GOAL_S,
            "fusion_top3_ratio": FUSION_GOAL_RATIO,
        },
    }
    try:
        import faiss  # type: ignore[import-not-found]

        report["versions"]["faiss"] = faiss.__version__
    except ImportError:
        report["versions"]["faiss"] = None

    model = None
    samples = None
    dim = args.dim
    if not (args.no_fusion and dim) or args.auto_library:
        from affcorrs import AffCorrs
        from affcorrs.datasets.umdi import load_dataset

        t, model = _timed(AffCorrs.from_pretrained, args.backbone, weights=args.weights)
        prov = model.provenance()
        w = prov["weights"] or {}
        report["backbone"] = args.backbone
        report["weights"] = {
            "file": Path(w["path"]).name if w.get("path") else None,
            "path": w.get("path"),
            "sha256": w.get("sha256") or (sha256(w["path"]) if w.get("path") else None),
            "description": prov["weights_description"],
        }
        report["config"] = {
            k: prov["config"][k]
            for k in ("depth_weight", "foreground", "crf", "precision", "load_size")
            if k in prov["config"]
        }
        report["precision"] = prov["precision"]
        report["model_load_s"] = t
        samples = {s.name: s for s in load_dataset(args.data)}
        if args.auto_library:
            report["goals"] = {"auto_one_part_ratio": AUTO_ONE_PART_GOAL, "auto_all_parts_ratio": AUTO_ALL_PARTS_GOAL}
            report["auto"] = auto(model, samples, args)
            report["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
            report["wall_s"] = time.perf_counter() - t_start
            a = report["auto"]
            report["verdict"] = {
                "auto_one_part_ratio": a["ratio_one_part"],
                "auto_one_part_goal_met": a["ratio_one_part"] <= AUTO_ONE_PART_GOAL,
                "auto_all_parts_ratio": a["ratio_all_parts"],
                "auto_all_parts_goal_met": a["ratio_all_parts"] <= AUTO_ALL_PARTS_GOAL,
            }
            emit(report, args.out)
            return 0
        if dim is None:
            s = samples[args.target]
            feats = model.describe(s.load_rgb(), depth=s.load_depth() if model.config.depth_weight > 0 else None)
            dim = int(feats.desc.shape[1])
            report["dim_source"] = f"{args.backbone} features of {args.target}: desc {tuple(feats.desc.shape)}"
    if dim is None:
        raise SystemExit("give --dim with --no-fusion and no model")
    report.setdefault("dim_source", "--dim")
    report["retrieval"] = retrieval_bench(sizes, dim, args.queries, args.k, args.seed, not args.no_faiss, model)
    report["load_average_after_retrieval"] = [round(x, 2) for x in os.getloadavg()]
    if not args.no_fusion:
        lib_names = [n.strip() for n in args.library.split(",") if n.strip()]
        report["fusion"] = fusion_bench(model, samples, lib_names, args.support, args.target, args.repeats, args.views)
    report["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    report["wall_s"] = time.perf_counter() - t_start

    sz = report["retrieval"]["sizes"]
    verdict: dict = {}
    if "1000" in sz:
        r = sz["1000"]["retrieve"]["median_s"]
        verdict["retrieve_1000_median_s"] = r
        verdict["retrieval_goal_met"] = r < RETRIEVAL_GOAL_S
    if "fusion" in report:
        ratio = report["fusion"]["memory_top3"]["ratio_to_single_transfer"]
        verdict["fusion_top3_ratio"] = ratio
        verdict["fusion_goal_met"] = ratio < FUSION_GOAL_RATIO
    report["verdict"] = verdict
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
