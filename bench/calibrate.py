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

import json
import logging
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.dirname(__file__))

from _common import emit, umdi_parser  # noqa: E402
from affcorrs import AffCorrs  # noqa: E402
from affcorrs.backbones.weights import cache_root  # noqa: E402
from affcorrs.datasets import umdi  # noqa: E402
from affcorrs.eval.calibration import fit, leave_one_class_out, run_grid  # noqa: E402

log = logging.getLogger("calibrate")


def floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",")]


def main() -> int:
    ap = umdi_parser(__doc__)
    ap.add_argument(
        "--grid",
        default=None,
        choices=["registry"],
        help="search the backbone's recorded calibration grid (Calibration.grid) instead of the options below",
    )
    ap.add_argument("--color", default=None, help="color_weight values (default: the backbone's)")
    ap.add_argument(
        "--depth",
        default=None,
        help="depth_weight values (default: the backbone's); the depth cue reads each sample's depth image",
    )
    ap.add_argument("--geometry", default="0,0.5,1,2")
    ap.add_argument("--kt", default="10,20")
    ap.add_argument("--tau-qt", default="0.05,0.1,0.2")
    ap.add_argument("--tau-tr", default="0.005,0.01,0.02,0.05")
    ap.add_argument(
        "--bg-factors", default="0.25,0.5,0.75,1,1.5,2,3", help="background energy = factor * K_Q / (2 K_T)"
    )
    ap.add_argument("--extra", default="{}", help='more grid keys as JSON: {"key": [values...]}')
    ap.add_argument("--config", default="{}", help="extra config as JSON")
    ap.add_argument("--no-depth", action="store_true", help="no depth anywhere (depth cue off, image-only foreground)")
    ap.add_argument(
        "--fit",
        default="intra",
        choices=["intra", "both"],
        help="fit on the intra-class pairs only, or on the mean of the intra- and "
        "inter-class means (the leave-one-class-out estimate then holds out "
        "every pair that touches the target's class)",
    )
    ap.add_argument(
        "--feature-cache",
        default=None,
        help="folder keeping each image's backbone pass (default $AFFCORRS_CACHE/grid_features; 'none' = no cache)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 0)) or os.cpu_count() or 1)

    samples = umdi.load_dataset(args.data)
    presence = umdi.affordance_presence(samples)
    pairs = {sp: umdi.enumerate_pairs(samples, sp, presence) for sp in ("intra", "inter")}
    user = {**json.loads(args.config), "crf": False}
    if args.no_depth:
        user["depth_weight"] = 0.0
    base = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config=user)
    if args.grid == "registry":
        cal = base.spec.calibration
        if cal is None or not cal.grid:
            print(f"error: {args.backbone} has no recorded calibration grid", file=sys.stderr)
            return 2
        grid = {k: list(v) for k, v in cal.grid.items()}
    else:
        grid = {
            "color_weight": floats(args.color) if args.color else [base.config.color_weight],
            "depth_weight": floats(args.depth) if args.depth else [base.config.depth_weight],
            "geometry_weight": floats(args.geometry),
            "n_target_clusters": [int(v) for v in args.kt.split(",")],
            "tau_qt": floats(args.tau_qt),
            "tau_tr": floats(args.tau_tr),
            "background_factor": floats(args.bg_factors),
            **json.loads(args.extra),
        }
    if args.no_depth:
        grid["depth_weight"] = [0.0]
    fcache = None if args.feature_cache == "none" else (args.feature_cache or cache_root() / "grid_features")
    res = run_grid(
        base, samples, grid, pairs, target_mask=args.target_mask, use_depth=not args.no_depth, feature_cache=fcache
    )

    splits = ("intra", "inter") if args.fit == "both" else ("intra",)
    (si, bi), objective = fit(res.results, pairs, splits)
    best, fit_mean = res.fitted(splits)
    chosen, loco_mean = res.held_out(splits)
    loco, _ = leave_one_class_out(res.results, pairs, splits)
    per_aff = {}
    for a in umdi.AFFORDANCES:
        per_aff[a] = {}
        for sp, plist in pairs.items():
            idx = [i for i, p in enumerate(plist) if p.affordance == a]
            per_aff[a][f"{sp}_fit"] = float(res.results[sp][si][idx, bi].mean()) if idx else None
            per_aff[a][f"{sp}_loco"] = float(loco[sp][idx].mean()) if idx else None
    # the best setting per combination of the non-temperature keys (to see what each cue buys)
    by_setting = {}
    for st, row in zip(res.settings, objective):
        key = ", ".join(f"{k} {v:g}" for k, v in st.items() if k not in ("tau_qt", "tau_tr"))
        if key not in by_setting or row.max() > by_setting[key]["objective"]:
            by_setting[key] = {
                "objective": float(row.max()),
                **{k: st[k] for k in ("tau_qt", "tau_tr") if k in st},
                "bg_factor": res.bg_factors[int(row.argmax())],
            }
    kt = best.get("n_target_clusters", base.config.n_target_clusters)
    report = {
        "backbone": args.backbone,
        "weights": base.provenance()["weights"],
        "precision": base.provenance()["precision"],
        "target_mask": args.target_mask,
        "crf": False,
        "depth": not args.no_depth,
        "grid": grid,
        "best": best,
        "best_background_energy": best["background_factor"] * base.config.n_query_clusters / (2 * kt),
        "fit_on": args.fit,
        "objective": float(objective[si, bi]),
        "intra_fit_mean_iou": fit_mean["intra"],
        "intra_loco_mean_iou": loco_mean["intra"],
        "inter_fit_mean_iou": fit_mean["inter"],
        "inter_loco_mean_iou": loco_mean["inter"],
        "per_affordance": per_aff,
        "loco_choices": chosen,
        "best_per_setting": by_setting,
        "n_pairs": {k: len(v) for k, v in pairs.items()},
        "seconds": res.seconds,
    }
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
