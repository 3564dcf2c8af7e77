"""Images per second of many targets per support: one `affcorrs transfer` call for all of them
against one call per image (a benchmark script, not a test).

Usage:
    python bench/bench_batch.py [--backbone vgg16_hed] [--weights random|FILE] [--targets 8]
        [--runs 3] [--size 480x640] [--batch-size 4] [--json out.json]

Both ways run the real command line in a fresh process, so the per-call way pays what a
user pays for each image: the Python start, ``import torch``, the model load and the
support preparation.  The batched way pays them once and sends the targets through the
backbone ``--batch-size`` at a time.  Reported: the median wall-clock seconds over
``--runs`` runs of each way (interleaved, baseline = one call per image), images per
second, the ratio, and the batched process's own targets-only throughput (its
``summary.json``).  It also checks that both ways wrote the same masks.  Images are
generated (bench_transfer.scene); dino_vits8 has no reachable real weights here, so use
``--weights random`` for it (timings only).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(__file__))
from bench_transfer import _cpu_name, scene  # noqa: E402


def _write_inputs(d: Path, n: int, h: int, w: int) -> tuple[list[str], list[Path]]:
    img, parts = scene(h, w, 0.0, 0)
    Image.fromarray(img).save(d / "support.png")
    part_args = []
    for name, m in parts.items():
        Image.fromarray(m.astype(np.uint8) * 255).save(d / f"{name}.png")
        part_args += ["--part", f"{name}={d / f'{name}.png'}"]
    targets = []
    for i in range(n):
        t, _ = scene(h, w, 0.02 * (i % 5) - 0.04, i + 1)
        targets.append(d / f"target_{i:03d}.png")
        Image.fromarray(t).save(targets[-1])
    return part_args, targets


def _run(cmd: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {' '.join(cmd)}\n{done.stderr[-2000:]}")
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="'random' or a file (default: the backbone's own source)")
    ap.add_argument("--targets", type=int, default=8, help="number of target images")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--size", default="480x640", help="HxW of the generated images")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads of each process")
    ap.add_argument("--json", help="write the numbers to this file")
    args = ap.parse_args()

    h, w = (int(v) for v in args.size.split("x"))
    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PYTHONPATH": str(root / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
        "OMP_NUM_THREADS": str(args.threads),
    }
    exe = [sys.executable, "-m", "affcorrs.cli", "transfer"]
    model = ["--backbone", args.backbone] + (["--weights", args.weights] if args.weights else [])
    per_call, batched, inner = [], [], []
    precision = None
    with tempfile.TemporaryDirectory(prefix="bench_batch.") as tmp:
        d = Path(tmp)
        part_args, targets = _write_inputs(d, args.targets, h, w)
        for r in range(args.runs):  # interleaved, so both ways see the same machine load
            t = 0.0
            for tgt in targets:
                t += _run(
                    exe
                    + [str(d / "support.png"), str(tgt), *part_args, *model, "--out", str(d / f"one_{r}" / tgt.stem)],
                    env,
                )
            per_call.append(t)
            out = d / f"many_{r}"
            batched.append(
                _run(
                    exe
                    + [
                        str(d / "support.png"),
                        *map(str, targets),
                        *part_args,
                        *model,
                        "--batch-size",
                        str(args.batch_size),
                        "--out",
                        str(out),
                    ],
                    env,
                )
            )
            inner.append(json.loads((out / "summary.json").read_text())["images_per_second"])
            precision = json.loads((out / targets[0].stem / "result.json").read_text()).get("precision")
            print(
                f"run {r + 1}/{args.runs}: one call per image {t:.1f} s, one call for all {batched[-1]:.1f} s",
                flush=True,
            )
        same = all(
            np.array_equal(
                np.array(Image.open(d / "one_0" / t.stem / f"{p}.png")),
                np.array(Image.open(d / "many_0" / t.stem / f"{p}.png")),
            )
            for t in targets
            for p in ("grasp", "contain")
        )
    n = args.targets
    med_one, med_many = statistics.median(per_call), statistics.median(batched)
    report = {
        "backbone": args.backbone,
        "weights": args.weights or "the backbone's own source",
        "precision": precision,  # requested, used, device, why (a result.json's provenance)
        "targets": n,
        "size": [h, w],
        "runs": args.runs,
        "batch_size": args.batch_size,
        "threads": args.threads,
        "cpu": _cpu_name(),
        "load_average_at_end": os.getloadavg()[0],
        "one_call_per_image": {"median_seconds": med_one, "images_per_second": n / med_one, "all_seconds": per_call},
        "one_call_for_all": {
            "median_seconds": med_many,
            "images_per_second": n / med_many,
            "all_seconds": batched,
            "targets_only_images_per_second_median": statistics.median(inner),
        },
        "speedup": med_one / med_many,
        "same_masks": bool(same),
    }
    print(f"{args.backbone} ({report['weights']}), {n} targets {h}x{w}, median of {args.runs}:")
    print(f"  one call per image: {med_one:.1f} s = {n / med_one:.3f} images/s (process start + model load each)")
    print(
        f"  one call for all:   {med_many:.1f} s = {n / med_many:.3f} images/s "
        f"(targets alone {statistics.median(inner):.3f} images/s, batch {args.batch_size})"
    )
    print(f"  ratio {report['speedup']:.2f}x; same masks both ways: {same}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
