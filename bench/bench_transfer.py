"""Per-stage timing and peak memory of AffCorrs transfers (a benchmark script, not a test).

Usage:
    python bench/bench_transfer.py [--backbone dino_vits8] [--weights random|FILE] [--runs 5]
        [--size 480x640] [--no-crf] [--threads 2] [--precision auto|fp32|bf16] [--fp32-baseline]
        [--target-mask] [--baseline SRC [--rounds 2]]

Prints, for each stage, the median over ``--runs`` runs of the per-target step with a
prepared support (target descriptors, target clustering, matching, CRF), the support
preparation, the peak RSS of the process, the precision the backbone computed in, and -- with
``--fp32-baseline`` -- the same per-target step in fp32 and in bf16 in the same process with the
bf16/fp32 ratio and the descriptor agreement (cosine similarity) between the two.  ``--target-mask`` gives the target's
object mask (no saliency / pixel foreground).  Images are generated (no data needed).

``--baseline SRC`` times another version of affcorrs in the same run: SRC is a checkout
(e.g. ``git archive HEAD~1 | tar -x -C /tmp/base``) whose ``src/`` is put first on the
path of a child process; the baseline and this checkout alternate ``--rounds`` times,
each in its own process (so each peak RSS is its own), and the ratio of the medians of
all their per-target runs is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time

import numpy as np
import torch


def scene(h: int, w: int, shift: int, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(190, 12, (h, w, 3)), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[:h, :w]
    body = ((yy - h * 0.5) / (h * 0.22)) ** 2 + ((xx - w * (0.42 + shift)) / (w * 0.16)) ** 2 < 1
    handle = (np.abs(yy - h * 0.5) < h * 0.08) & (xx > w * (0.55 + shift)) & (xx < w * (0.7 + shift))
    img[body] = (170, 50, 40)
    img[handle] = (40, 50, 170)
    return img, {"grasp": handle, "contain": body}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def per_target(model, support, target, runs: int, target_mask=None) -> tuple[dict[str, float], float, list]:
    stages: dict[str, list[float]] = {}
    totals = []
    results = []
    for _ in range(runs):
        t0 = time.perf_counter()
        res = model.transfer(support, target, target_mask=target_mask)
        totals.append(time.perf_counter() - t0)
        results.append(res)
        for k, v in res.seconds.items():
            stages.setdefault(k, []).append(v)
    return {k: statistics.median(v) for k, v in stages.items()}, statistics.median(totals), results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="dino_vits8")
    ap.add_argument("--weights", default="random", help="'random' (real shapes, random values) or a file")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--size", default="480x640", help="HxW of the generated images (UMD_i is 480x640)")
    ap.add_argument("--no-crf", action="store_true")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--precision", help="config precision of the default run: auto | fp32 | bf16 (default: the config's)"
    )
    ap.add_argument("--fp32-baseline", action="store_true", help="time fp32 and bf16 in this process (ratio)")
    ap.add_argument("--config", help="extra config (YAML/JSON)")
    ap.add_argument("--target-mask", action="store_true", help="give the target's object mask (no foreground step)")
    ap.add_argument("--baseline", metavar="SRC", help="also time the affcorrs checkout SRC in this run (ratio)")
    ap.add_argument("--rounds", type=int, default=1, help="with --baseline: baseline/current alternations")
    ap.add_argument("--json", help="write the numbers to this file")
    args = ap.parse_args()
    if args.baseline:
        return compare(args)

    sys.path.insert(0, os.environ.get(SRC_ENV) or os.path.join(os.path.dirname(__file__), "..", "src"))
    from affcorrs import AffCorrs
    from affcorrs.config import read_config_file

    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    s_img, s_parts = scene(h, w, 0.0, 0)
    t_img, t_parts = scene(h, w, 0.05, 1)
    t_mask = (t_parts["grasp"] | t_parts["contain"]) if args.target_mask else None
    cfg = read_config_file(args.config) if args.config else {}
    if args.no_crf:
        cfg["crf"] = False
    if args.precision:
        cfg.update(_precision_config(args.precision))
    import affcorrs

    report: dict = {
        "backbone": args.backbone,
        "weights": args.weights,
        "size": [h, w],
        "runs": args.runs,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cpu": _cpu_name(),
        "target_mask": bool(args.target_mask),
        "affcorrs": os.path.dirname(affcorrs.__file__),
        "load_average": os.getloadavg()[0],
    }
    variants = [("default", {})]
    if args.fp32_baseline:
        variants = [("fp32", _precision_config("fp32")), ("bf16", _precision_config("bf16"))]
    descs = {}
    for label, extra in variants:
        model = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config={**cfg, **extra})
        t0 = time.perf_counter()
        support = model.prepare_support(s_img, s_parts)
        t_support = time.perf_counter() - t0
        model.transfer(support, t_img, target_mask=t_mask)  # warm-up
        stages, total, results = per_target(model, support, t_img, args.runs, t_mask)
        descs[label] = model.describe(t_img).desc
        report[label] = {
            "support_seconds": t_support,
            "per_target_median_seconds": total,
            "per_target_seconds": [r.seconds["transfer_total"] for r in results],
            "mask_pixels": {n: int(m.sum()) for n, m in results[-1].masks.items()},
            "stage_median_seconds": stages,
            "precision": _precision_used(model),
            "crf": model.config.crf,
            "grid": list(support.features.grid.shape),
            "descriptor_dim": int(support.features.desc.shape[1]),
        }
        print(
            f"[{label}] {args.backbone} weights={model.provenance()['weights_description']} "
            f"precision={report[label]['precision']}"
        )
        print(
            f"  support preparation: {t_support:.3f} s; grid {support.features.grid.shape}, "
            f"D = {support.features.desc.shape[1]}"
        )
        print(f"  per-target step, median of {args.runs}: {total:.3f} s")
        for k, v in stages.items():
            print(f"    {k:20s} {v:.3f} s")
    if args.fp32_baseline:
        cos = torch.nn.functional.cosine_similarity(descs["fp32"], descs["bf16"], dim=1)
        ratio = report["fp32"]["per_target_median_seconds"] / report["bf16"]["per_target_median_seconds"]
        report["bf16_vs_fp32"] = {
            "speedup": ratio,
            "desc_cos_min": float(cos.min()),
            "desc_cos_median": float(cos.median()),
        }
        print(
            f"  bf16 speed-up over fp32 (same process): {ratio:.2f}x; descriptor cosine bf16 vs fp32: "
            f"min {cos.min():.5f}, median {cos.median():.5f}"
        )
    report["peak_rss_mb"] = peak_rss_mb()
    print(f"  peak RSS of this process: {report['peak_rss_mb']:.0f} MB")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    return 0


SRC_ENV = "AFFCORRS_BENCH_SRC"  # the affcorrs source folder a --baseline child imports


def compare(args: argparse.Namespace) -> int:
    """Time the baseline checkout and this one in alternating child processes; print the ratio."""
    import subprocess
    import tempfile

    here = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "src"))
    base = os.path.abspath(os.path.join(args.baseline, "src"))
    if not os.path.isdir(os.path.join(base, "affcorrs")):
        raise SystemExit(f"--baseline {args.baseline}: no src/affcorrs in it (give a checkout of the repository)")
    fwd = (
        [
            "--backbone",
            args.backbone,
            "--weights",
            args.weights,
            "--runs",
            str(args.runs),
            "--size",
            args.size,
            "--threads",
            str(args.threads),
        ]
        + (["--no-crf"] if args.no_crf else [])
        + (["--target-mask"] if args.target_mask else [])
        + (["--config", args.config] if args.config else [])
        + (["--precision", args.precision] if args.precision else [])
    )
    runs: dict[str, list[dict]] = {"baseline": [], "current": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for label, src in (("baseline", base), ("current", here)):
                out = os.path.join(tmp, f"{label}_{r}.json")
                env = {**os.environ, SRC_ENV: src, "PYTHONPATH": src}
                subprocess.run(
                    [sys.executable, os.path.abspath(__file__), *fwd, "--json", out],
                    env=env,
                    check=True,
                    stdout=subprocess.DEVNULL,
                )
                runs[label].append(json.load(open(out)))
    summary: dict = {"baseline_src": base, "current_src": here, "rounds": args.rounds, "runs_per_round": args.runs}
    for label, reps in runs.items():
        totals = [t for rep in reps for t in rep["default"]["per_target_seconds"]]
        stages = {
            k: statistics.median([rep["default"]["stage_median_seconds"][k] for rep in reps])
            for k in reps[0]["default"]["stage_median_seconds"]
        }
        summary[label] = {
            "per_target_median_seconds": statistics.median(totals),
            "per_target_seconds": totals,
            "stage_median_seconds": stages,
            "peak_rss_mb": max(rep["peak_rss_mb"] for rep in reps),
            "mask_pixels": reps[0]["default"]["mask_pixels"],
            "precision": reps[0]["default"]["precision"],
            "load_average": [rep["load_average"] for rep in reps],
        }
    b, c = summary["baseline"], summary["current"]
    summary["speedup"] = b["per_target_median_seconds"] / c["per_target_median_seconds"]
    summary["same_mask_pixels"] = b["mask_pixels"] == c["mask_pixels"]
    print(
        f"{args.backbone} weights={args.weights} {args.size} target mask={bool(args.target_mask)}, "
        f"{args.rounds} x {args.runs} runs each, alternating processes"
    )
    for label in ("baseline", "current"):
        v = summary[label]
        print(
            f"  {label:8s} ({v['precision']}) per-target median {v['per_target_median_seconds']:.3f} s, peak RSS "
            f"{v['peak_rss_mb']:.0f} MB; "
            + ", ".join(f"{k} {x:.3f}" for k, x in v["stage_median_seconds"].items() if k != "transfer_total")
        )
    print(f"  speed-up {summary['speedup']:.2f}x; same mask pixel counts: {summary['same_mask_pixels']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=2)
    return 0


def _precision_config(name: str) -> dict:
    """The config that asks for precision ``name``; for a ``--baseline`` checkout older than the
    ``precision`` key, its ``bf16`` key (``auto`` there: the checkout's default)."""
    from affcorrs.config import Config

    if "precision" in Config.keys():
        return {"precision": name}
    return {} if name == "auto" else {"bf16": name == "bf16"}


def _precision_used(model) -> str:
    """What the model's backbone computed in (its provenance; ``bf16`` from an older checkout's config)."""
    prov = model.provenance()
    if "precision" in prov:
        return prov["precision"]["used"]
    return "bf16" if model.config.bf16 else "fp32"


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    sys.exit(main())
