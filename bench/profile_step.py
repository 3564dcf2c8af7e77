"""Where the per-target step's time goes: each stage's share, the backbone's against the rest.

Usage:
    python bench/profile_step.py [--backbone vgg16_hed] [--weights random|FILE] [--runs 5]
        [--size 480x640] [--object-scale 1.3] [--umdi mug_01:mug_02 ...] [--no-crf]
        [--config FILE] [--threads N] [--cprofile 25] [--json FILE]

For each scene -- bench/bench_transfer.py's generated one (support and target drawn at
``--size``, the object sized by ``--object-scale`` as there, the target's object mask
given, the CRF as the config says) and, with ``--umdi``, UMD_i pairs ``SUPPORT:TARGET``
(the support's affordance masks, the target's object mask) -- the support is prepared
once, one transfer warms up, and ``--runs`` transfers are timed.  Printed per stage
(``TransferResult.seconds``): the median seconds and its share of the median step, then
the backbone's share against the rest (everything after the forward pass: descriptor
assembly, clustering, matching and painting, CRF, keypoints).  The goal of issue 28
item 5 is ``rest <= 25%`` for both offline backbones.

``--cprofile N`` adds a cProfile of the timed runs (the N functions with the most own time).
Timings taken on a loaded machine are only relative; the load average is printed.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.dirname(__file__))

from affcorrs import AffCorrs  # noqa: E402
from affcorrs.config import read_config_file  # noqa: E402
from bench_transfer import scene  # noqa: E402

STAGES = ("backbone", "descriptors", "target_clustering", "matching", "crf", "keypoints")


def generated(h: int, w: int, scale: float = 1.3) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """bench_transfer's scene: support image and parts, target image and its object mask."""
    s_img, s_parts = scene(h, w, 0.0, 0, scale)
    t_img, t_parts = scene(h, w, 0.05, 1, scale)
    return s_img, s_parts, t_img, t_parts["grasp"] | t_parts["contain"]


def umdi_pair(spec: str, data: str | None) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """A UMD_i pair ``SUPPORT:TARGET`` (folder names): support parts, target and its object mask."""
    from affcorrs.datasets.umdi import AFFORDANCES, load_dataset

    by_name = {s.name: s for s in load_dataset(data)}
    try:
        sup, tgt = (by_name[n] for n in spec.split(":"))
    except (KeyError, ValueError):
        raise SystemExit(f"--umdi {spec!r}: give SUPPORT:TARGET folder names of UMD_i, e.g. mug_01:mug_02") from None
    labels = sup.load_labels()
    parts = {a: sup.gt(a, labels) for a in AFFORDANCES if sup.gt(a, labels).any()}
    return sup.load_rgb(), parts, tgt.load_rgb(), tgt.load_object_mask()


def profile_scene(model: AffCorrs, name: str, inputs: tuple, runs: int, prof: cProfile.Profile | None) -> dict:
    s_img, parts, t_img, t_mask = inputs
    support = model.prepare_support(s_img, parts)
    model.transfer(support, t_img, target_mask=t_mask)  # warm-up
    per: dict[str, list[float]] = {}
    for _ in range(runs):
        if prof is not None:
            prof.enable()
        t0 = time.perf_counter()
        res = model.transfer(support, t_img, target_mask=t_mask)
        wall = time.perf_counter() - t0
        if prof is not None:
            prof.disable()
        secs = dict(res.seconds)
        secs["step"] = wall
        for k, v in secs.items():
            per.setdefault(k, []).append(float(v))
    med = {k: statistics.median(v) for k, v in per.items()}
    step = med["step"]
    rest = statistics.median([s - b for s, b in zip(per["step"], per.get("backbone", [0.0] * runs))])
    print(f"\n[{name}] {t_img.shape[1]}x{t_img.shape[0]} px, {len(parts)} part(s), median of {runs}: {step:.3f} s")
    for k in STAGES:
        if k in med:
            print(f"    {k:18s} {med[k]:7.3f} s  {100 * med[k] / step:5.1f} %")
    other = step - sum(med.get(k, 0.0) for k in STAGES)
    print(f"    {'(unattributed)':18s} {other:7.3f} s  {100 * other / step:5.1f} %")
    print(
        f"  backbone {med.get('backbone', 0.0):.3f} s ({100 * med.get('backbone', 0.0) / step:.1f} %), "
        f"rest {rest:.3f} s ({100 * rest / step:.1f} %; goal <= 25 %)"
    )
    return {"scene": name, "parts": sorted(parts), "step_seconds": step, "rest_seconds": rest, "stages": med}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", default=None, help="'random' or a file (default: the backbone's own source)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--size", default="480x640", help="HxW of the generated scene; 'none' to skip it")
    ap.add_argument(
        "--object-scale", type=float, default=1.3, help="size of the generated object (as bench_transfer's)"
    )
    ap.add_argument("--umdi", nargs="*", default=[], metavar="SUPPORT:TARGET", help="UMD_i pairs to profile too")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument("--no-crf", action="store_true")
    ap.add_argument("--config", help="extra config overrides (YAML/JSON file)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--cprofile", type=int, default=0, metavar="N", help="print the N functions with most own time")
    ap.add_argument("--json", help="write the numbers to this file")
    args = ap.parse_args(argv)
    if args.runs < 1:
        raise SystemExit("--runs must be >= 1")
    torch.set_num_threads(args.threads)
    cfg = dict(read_config_file(args.config)) if args.config else {}
    if args.no_crf:
        cfg["crf"] = False
    model = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config=cfg)
    print(
        f"{args.backbone} ({model.provenance()['weights_description']}), {torch.get_num_threads()} threads, "
        f"CRF {'on' if model.config.crf else 'off'}, load average {os.getloadavg()[0]:.2f}"
    )
    scenes = []
    if args.size != "none":
        h, w = (int(v) for v in args.size.split("x"))
        scenes.append((f"generated {args.size}", generated(h, w, args.object_scale)))
    scenes += [(f"UMD_i {p}", umdi_pair(p, args.data)) for p in args.umdi]
    prof = cProfile.Profile() if args.cprofile else None
    report = {
        "backbone": args.backbone,
        "threads": torch.get_num_threads(),
        "load_average_before": os.getloadavg()[0],
        "scenes": [profile_scene(model, name, inputs, args.runs, prof) for name, inputs in scenes],
        "load_average_after": os.getloadavg()[0],
    }
    if prof is not None:
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(args.cprofile)
        print(out.getvalue())
    print(f"load average after: {report['load_average_after']:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
