"""Calibrate a backbone's matching constants on UMD_i (a script, not a test).

The paper's temperatures (0.2, 0.02) and background energy K_Q / (2 K_T) were chosen
for DINO's similarity distribution.  This script measures, for a backbone, the
intra- and inter-class mean IoU of a grid of (color_weight, depth_weight, geometry_weight,
K_T, tau_qt, tau_tr, background_energy) on UMD_i without the CRF (score maps thresholded at the
background energy), and reports

* the best setting fitted on ALL pairs of the fitting objective (what goes in the
  registry): ``--fit intra`` (default) the intra-class mean IoU, ``--fit both`` the mean
  of the intra- and inter-class means,
* a leave-one-class-out (LOCO) estimate: for each class c, the setting is chosen on the
  pairs that involve c neither as support nor as target, and scored on the pairs whose
  target is of class c -- the honest number for a class never seen in calibration,
* the fitted and LOCO means of both splits (with ``--fit intra`` the inter-class pairs
  are never used for fitting).

Usage:
    python bench/calibrate.py --backbone vgg16_hed [--target-mask object|saliency] [--data DIR]
        [--color 0,0.5] [--depth 0,1] [--geometry 0,0.5,1,2] [--kt 10,20] [--out runs/calibrate_vgg16_hed.json]
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.dirname(__file__))

from _common import emit, umdi_parser  # noqa: E402
from affcorrs import AffCorrs  # noqa: E402
from affcorrs.eval import umdi  # noqa: E402
from affcorrs.eval.calibration import fit, leave_one_class_out, mean_over_affordances, score_grid  # noqa: E402

log = logging.getLogger("calibrate")


def floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",")]


def main() -> int:
    ap = umdi_parser(__doc__)
    ap.add_argument("--color", default=None, help="color_weight values (default: the backbone's)")
    ap.add_argument("--depth", default=None, help="depth_weight values (default: the backbone's); the "
                                                  "depth cue reads each sample's depth image")
    ap.add_argument("--geometry", default="0,0.5,1,2")
    ap.add_argument("--kt", default="10,20")
    ap.add_argument("--tau-qt", default="0.05,0.1,0.2")
    ap.add_argument("--tau-tr", default="0.005,0.01,0.02,0.05")
    ap.add_argument("--bg-factors", default="0.25,0.5,0.75,1,1.5,2,3",
                    help="background energy = factor * K_Q / (2 K_T)")
    ap.add_argument("--config", default="{}", help="extra config as JSON")
    ap.add_argument("--fit", default="intra", choices=["intra", "both"],
                    help="fit on the intra-class pairs only, or on the mean of the intra- and "
                         "inter-class means (the leave-one-class-out estimate then holds out "
                         "every pair that touches the target's class)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(os.cpu_count() or 1)

    samples = umdi.load_dataset(args.data)
    presence = umdi.affordance_presence(samples)
    pairs = {sp: umdi.enumerate_pairs(samples, sp, presence) for sp in ("intra", "inter")}
    base = AffCorrs.from_pretrained(args.backbone, weights=args.weights,
                                    config={**json.loads(args.config), "crf": False})
    t0 = time.perf_counter()
    gts, objm = {}, {}
    for s in samples:
        labels = s.load_labels()
        gts[s.name] = {a: s.gt(a, labels) for a in presence[s.name]}
        objm[s.name] = s.load_object_mask() if args.target_mask == "object" else None

    tau_qts, tau_trs, bgf = floats(args.tau_qt), floats(args.tau_tr), floats(args.bg_factors)
    colors = floats(args.color) if args.color else [base.config.color_weight]
    depths = floats(args.depth) if args.depth else [base.config.depth_weight]
    combos = []  # (color, depth, geometry, kt, tau_qt, tau_tr)
    results = {sp: [] for sp in pairs}  # per split: list over settings of (n_pairs, n_bg) IoU arrays
    for cw, dw in itertools.product(colors, depths):
        t1 = time.perf_counter()
        described = AffCorrs(base.backbone, base.config.replace(color_weight=cw, depth_weight=dw), args.backbone)
        feats = {s.name: described.describe(s.load_rgb(), depth=s.depth) for s in samples}
        log.info("color %.2f depth %.2f: described %d images in %.1f s", cw, dw, len(samples),
                 time.perf_counter() - t1)
        if args.target_mask == "saliency" and any(v is None for v in objm.values()):
            # a backbone without saliency: its RGB-D foreground depends on the image alone, so
            # compute it once here instead of twice per image and grid point in score_grid
            for s in samples:
                if feats[s.name].saliency is None:
                    objm[s.name] = base.pixel_foreground(feats[s.name], s.depth)[0]
        for gw, kt in itertools.product(floats(args.geometry), [int(v) for v in args.kt.split(",")]):
            cfg = base.config.replace(color_weight=cw, depth_weight=dw, geometry_weight=gw, n_target_clusters=kt)
            model = AffCorrs(base.backbone, cfg, args.backbone)
            t1 = time.perf_counter()
            for sp, plist in pairs.items():
                results[sp].extend(score_grid(model, feats, gts, objm, plist, tau_qts, tau_trs, bgf))
            combos.extend((cw, dw, gw, kt, tq, tr) for tq, tr in itertools.product(tau_qts, tau_trs))
            log.info("color %.2f depth %.2f geometry %.2f K_T %d: %.1f s", cw, dw, gw, kt, time.perf_counter() - t1)

    splits = ("intra", "inter") if args.fit == "both" else ("intra",)
    results = {sp: np.stack(v) for sp, v in results.items()}  # (settings, n_pairs, n_bg)
    (si, bi), grid = fit(results, pairs, splits)
    best = (*combos[si], bgf[bi])
    fit_mean = {sp: float(mean_over_affordances(results[sp][si], pairs[sp])[bi]) for sp in pairs}
    loco, chosen_idx = leave_one_class_out(results, pairs, splits)
    chosen = {c: (*combos[s2], bgf[b2]) for c, (s2, b2) in chosen_idx.items()}
    loco_mean = {sp: float(mean_over_affordances(loco[sp][:, None], pairs[sp])[0]) for sp in pairs}
    per_aff = {}
    for a in umdi.AFFORDANCES:
        per_aff[a] = {}
        for sp, plist in pairs.items():
            idx = [i for i, p in enumerate(plist) if p.affordance == a]
            per_aff[a][f"{sp}_fit"] = float(results[sp][si][idx, bi].mean()) if idx else None
            per_aff[a][f"{sp}_loco"] = float(loco[sp][idx].mean()) if idx else None
    # the best setting per (colour, depth, geometry) weight (to see what each cue buys)
    by_geo = {}
    for (cw, dw, gw, kt, tq, tr), row in zip(combos, grid):
        key = f"color {cw:g} depth {dw:g} geometry {gw:g}"
        if key not in by_geo or row.max() > by_geo[key]["objective"]:
            by_geo[key] = {"objective": float(row.max()), "kt": kt, "tau_qt": tq, "tau_tr": tr,
                           "bg_factor": bgf[int(row.argmax())]}
    report = {
        "backbone": args.backbone, "weights": base.provenance()["weights"], "target_mask": args.target_mask,
        "crf": False,
        "best": dict(zip(["color_weight", "depth_weight", "geometry_weight", "n_target_clusters", "tau_qt", "tau_tr",
                          "bg_factor"], best)),
        "best_background_energy": best[6] * base.config.n_query_clusters / (2 * best[3]),
        "fit_on": args.fit, "objective": float(grid[si, bi]),
        "intra_fit_mean_iou": fit_mean["intra"], "intra_loco_mean_iou": loco_mean["intra"],
        "inter_fit_mean_iou": fit_mean["inter"], "inter_loco_mean_iou": loco_mean["inter"],
        "per_affordance": per_aff, "loco_choices": chosen,
        "best_per_cue_weights": by_geo, "n_pairs": {k: len(v) for k, v in pairs.items()},
        "seconds": time.perf_counter() - t0,
    }
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
