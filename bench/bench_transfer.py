"""Per-stage timing and peak memory of AffCorrs transfers (a benchmark script, not a test).

Usage:
    python bench/bench_transfer.py [--backbone dino_vits8] [--weights random|FILE] [--runs 5]
        [--size 480x640] [--no-crf] [--threads 2] [--fp32-baseline]

Prints, for each stage, the median over ``--runs`` runs of the per-target step with a
prepared support (target descriptors, target clustering, matching, CRF), the support
preparation, the peak RSS of the process, and -- with ``--fp32-baseline`` -- the same
per-target step in fp32 in the same process with the bf16/fp32 ratio and the descriptor
agreement (cosine similarity) between the two.  Images are generated (no data needed).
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


def per_target(model, support, target, runs: int) -> tuple[dict[str, float], float, list]:
    stages: dict[str, list[float]] = {}
    totals = []
    results = []
    for _ in range(runs):
        t0 = time.perf_counter()
        res = model.transfer(support, target)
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
    ap.add_argument("--fp32-baseline", action="store_true", help="also time fp32 in this process (ratio)")
    ap.add_argument("--config", help="extra config (YAML/JSON)")
    ap.add_argument("--json", help="write the numbers to this file")
    args = ap.parse_args()

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    from affcorrs import AffCorrs
    from affcorrs.config import read_config_file

    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    s_img, s_parts = scene(h, w, 0.0, 0)
    t_img, _ = scene(h, w, 0.05, 1)
    cfg = read_config_file(args.config) if args.config else {}
    if args.no_crf:
        cfg["crf"] = False
    report: dict = {"backbone": args.backbone, "weights": args.weights, "size": [h, w], "runs": args.runs,
                    "threads": torch.get_num_threads(), "torch": torch.__version__,
                    "cpu": _cpu_name()}
    variants = [("default", {})]
    if args.fp32_baseline:
        variants = [("fp32", {"bf16": False}), ("bf16", {"bf16": True})]
    descs = {}
    for label, extra in variants:
        model = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config={**cfg, **extra})
        t0 = time.perf_counter()
        support = model.prepare_support(s_img, s_parts)
        t_support = time.perf_counter() - t0
        model.transfer(support, t_img)  # warm-up
        stages, total, _ = per_target(model, support, t_img, args.runs)
        descs[label] = model.describe(t_img).desc
        report[label] = {"support_seconds": t_support, "per_target_median_seconds": total,
                         "stage_median_seconds": stages, "bf16": model.config.bf16,
                         "crf": model.config.crf, "grid": list(support.features.grid.shape),
                         "descriptor_dim": int(support.features.desc.shape[1])}
        print(f"[{label}] {args.backbone} weights={model.provenance()['weights_description']}")
        print(f"  support preparation: {t_support:.3f} s; grid {support.features.grid.shape}, "
              f"D = {support.features.desc.shape[1]}")
        print(f"  per-target step, median of {args.runs}: {total:.3f} s")
        for k, v in stages.items():
            print(f"    {k:20s} {v:.3f} s")
    if args.fp32_baseline:
        cos = torch.nn.functional.cosine_similarity(descs["fp32"], descs["bf16"], dim=1)
        ratio = report["fp32"]["per_target_median_seconds"] / report["bf16"]["per_target_median_seconds"]
        report["bf16_vs_fp32"] = {"speedup": ratio, "desc_cos_min": float(cos.min()),
                                  "desc_cos_median": float(cos.median())}
        print(f"  bf16 speed-up over fp32 (same process): {ratio:.2f}x; descriptor cosine bf16 vs fp32: "
              f"min {cos.min():.5f}, median {cos.median():.5f}")
    report["peak_rss_mb"] = peak_rss_mb()
    print(f"  peak RSS of this process: {report['peak_rss_mb']:.0f} MB")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    return 0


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
