"""The dense CRF at image sizes whose smoothness lattice builds slowly (a benchmark script, not a test).

Usage:
    python bench/bench_crf_lattice.py [--sample 300] [--seed 2] [--repeats 3]
        [--slow-factor 5] [--out docs/results/crf_lattice.json] [--max-load 1.0 --wait S]

Two parts, one run, on a quiet machine (the load gate of ``bench/_common.py``):

1. **The decision, with its errors both ways.**  ``--sample`` image sizes drawn with ``--seed``
   (height 60-500, width 60-650 px, the smoothness kernel's ``sxy`` one of 3, 1.875, 1.5 and
   0.75: the default and the scaled values a ``crf_max_side`` downscale gives).  For each, the
   time pydensecrf takes to build the kernel (``addPairwiseGaussian``) at that size, and
   whether :func:`affcorrs.crf.working_size` moves it.  A size is *slow* when its build time
   per pixel is more than ``--slow-factor`` times the median per pixel of its ``sxy``.  The
   record counts slow sizes moved and kept, fast sizes moved and kept, and the predictor's own
   time per size.
2. **The CRF at the sizes the scan found slow** (``sxy = 3``), with a textured image and a
   two-region score map: :func:`affcorrs.crf.dense_crf` as shipped (moved) and with the move
   turned off, median of ``--repeats``, alternating, and the pixels where their masks differ.

The seed used while the predictor was written (1) is not the default: the sample is held out.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "src"))

import numpy as np  # noqa: E402

from _common import REFUSED, add_load_gate, emit, quiet_or_refuse  # noqa: E402
from affcorrs import crf as crf_mod  # noqa: E402
from affcorrs.crf import CRFParams, dense_crf, lattice_probe_cost, working_size  # noqa: E402
from record import git_state, machine, versions  # noqa: E402

#: the smoothness kernel's spatial std at the default and at the scales a downscaled CRF uses
SXY = (3.0, 1.875, 1.5, 0.75)
#: sizes the scan of 300 sizes around 220 x 291 found slow at sxy 3 (part 2)
SLOW_SIZES = ((220, 291), (110, 291), (130, 291), (143, 291), (260, 291), (286, 291), (220, 582))


def _build_seconds(h: int, w: int, sxy: float) -> float:
    dcrf = crf_mod._import_densecrf()
    crf = dcrf.DenseCRF2D(w, h, 2)
    t0 = time.perf_counter()
    crf.addPairwiseGaussian(sxy=sxy, compat=3.0)
    return time.perf_counter() - t0


def decision(sample: int, seed: int, slow_factor: float) -> dict:
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(sample):
        h, w, sxy = int(rng.integers(60, 501)), int(rng.integers(60, 651)), float(rng.choice(SXY))
        t0 = time.perf_counter()
        lattice_probe_cost.cache_clear()
        moved = working_size(h, w, CRFParams(gaussian_sxy=sxy)) != (h, w)
        predict_s = time.perf_counter() - t0
        rows.append(
            {"h": h, "w": w, "sxy": sxy, "build_s": _build_seconds(h, w, sxy), "moved": moved, "predict_s": predict_s}
        )
    per_px = {s: statistics.median(r["build_s"] / (r["h"] * r["w"]) for r in rows if r["sxy"] == s) for s in SXY}
    for r in rows:
        r["slowdown"] = r["build_s"] / (r["h"] * r["w"]) / per_px[r["sxy"]]
        r["slow"] = r["slowdown"] > slow_factor
    count = {
        f"{'slow' if slow else 'fast'}_{'moved' if moved else 'kept'}": sum(
            1 for r in rows if r["slow"] == slow and r["moved"] == moved
        )
        for slow in (True, False)
        for moved in (True, False)
    }
    return {
        "sample": sample,
        "seed": seed,
        "slow_factor": slow_factor,
        **count,
        "slow_seconds_total": round(sum(r["build_s"] for r in rows if r["slow"]), 3),
        "predict_s_median": round(statistics.median(r["predict_s"] for r in rows), 4),
        "predict_s_max": round(max(r["predict_s"] for r in rows), 4),
        "rows": rows,
    }


def _scene(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    img = np.full((h, w, 3), 90, np.uint8)
    img[h // 5 : 3 * h // 4, w // 6 : 3 * w // 4] = 200
    img = np.clip(img + rng.integers(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)
    s = np.zeros((h, w), np.float32)
    s[h // 4 : 2 * h // 3, w // 5 : 2 * w // 3] = 2.0
    return img, s + rng.random((h, w), dtype=np.float32) * 0.6


def slow_sizes(repeats: int) -> list[dict]:
    limit = crf_mod._PROBE_LIMIT
    rows = []
    for h, w in SLOW_SIZES:
        img, s = _scene(h, w)
        times: dict[str, list[float]] = {"moved": [], "kept": []}
        masks = {}
        for _ in range(repeats):
            for mode in ("moved", "kept"):
                crf_mod._PROBE_LIMIT = limit if mode == "moved" else float("inf")
                t0 = time.perf_counter()
                masks[mode] = dense_crf(img.copy(), s, 0.5)  # a fresh image: no cached kernels
                times[mode].append(time.perf_counter() - t0)
        crf_mod._PROBE_LIMIT = limit
        rows.append(
            {
                "size": [h, w],
                "working_size": list(working_size(h, w, CRFParams())),
                "moved_s": round(statistics.median(times["moved"]), 4),
                "kept_s": round(statistics.median(times["kept"]), 4),
                "pixels_differing": int((masks["moved"] != masks["kept"]).sum()),
                "foreground_pixels": int(masks["kept"].sum()),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sample", type=int, default=300, help="random sizes in the decision part")
    ap.add_argument("--seed", type=int, default=2, help="seed of the random sizes")
    ap.add_argument("--repeats", type=int, default=3, help="timed CRFs per size and mode in part 2")
    ap.add_argument(
        "--slow-factor", type=float, default=5.0, help="a build this many times the median per pixel is slow"
    )
    ap.add_argument("--out", help="write the JSON record here")
    add_load_gate(ap)
    args = ap.parse_args(argv)
    load = quiet_or_refuse(args, "bench_crf_lattice")
    if load is None:
        return REFUSED
    crf_mod._import_densecrf()
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    report = {
        "what": "dense CRF smoothness-lattice builds by image size: the working-size move, its errors, its effect",
        "probe_limit": crf_mod._PROBE_LIMIT,
        "decision": decision(args.sample, args.seed, args.slow_factor),
        "slow_sizes": slow_sizes(args.repeats),
        "machine": machine(),
        "versions": versions(),
        **git_state(),
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
