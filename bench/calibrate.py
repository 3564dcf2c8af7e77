"""Calibrate a backbone's matching constants on UMD_i (a script, not a test).

The paper's temperatures (0.2, 0.02) and background energy K_Q / (2 K_T) were chosen
for DINO's similarity distribution.  This script measures, for a backbone, the
intra-class mean IoU of a grid of (geometry_weight, K_T, tau_qt, tau_tr,
background_energy) on UMD_i without the CRF (score maps thresholded at the background
energy; scored at quarter resolution for speed), and reports

* the best setting fitted on ALL intra-class pairs (what goes in the registry),
* a leave-one-class-out (LOCO) estimate: for each class, the setting is chosen on the
  other classes' intra pairs and scored on this class's pairs -- the honest intra number,
* the inter-class IoU of the fitted setting (inter pairs are never used for fitting).

Usage:
    python bench/calibrate.py --backbone vgg16_hed [--target-mask object|saliency] [--data DIR]
        [--geometry 0,0.5,1,2] [--kt 10,20] [--out runs/calibrate_vgg16_hed.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import time
from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

from affcorrs import AffCorrs  # noqa: E402
from affcorrs.descriptors import patch_to_pixels  # noqa: E402
from affcorrs.eval import umdi  # noqa: E402
from affcorrs.matching import apply_flip, best_flip, patch_scores, scores_from_similarities, similarity  # noqa: E402

log = logging.getLogger("calibrate")
SCALE = 1  # score at 1/SCALE resolution (UMD_i crops are small: full resolution)


def floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",")]


def downsample(mask: np.ndarray) -> np.ndarray:
    t = torch.from_numpy(mask.astype(np.float32))[None, None]
    return (F.avg_pool2d(t, SCALE)[0, 0] > 0.5).numpy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights")
    ap.add_argument("--data")
    ap.add_argument("--target-mask", default="object", choices=["object", "saliency"])
    ap.add_argument("--geometry", default="0,0.5,1,2")
    ap.add_argument("--kt", default="10,20")
    ap.add_argument("--tau-qt", default="0.05,0.1,0.2")
    ap.add_argument("--tau-tr", default="0.005,0.01,0.02,0.05")
    ap.add_argument("--bg-factors", default="0.25,0.5,0.75,1,1.5,2,3",
                    help="background energy = factor * K_Q / (2 K_T)")
    ap.add_argument("--config", default="{}", help="extra config as JSON")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(os.cpu_count() or 1)

    samples = umdi.load_dataset(args.data)
    presence = umdi.affordance_presence(samples)
    pairs = {sp: umdi.enumerate_pairs(samples, sp, presence) for sp in ("intra", "inter")}
    by_name = {s.name: s for s in samples}
    base = AffCorrs.from_pretrained(args.backbone, weights=args.weights,
                                    config={**json.loads(args.config), "crf": False})
    t0 = time.perf_counter()
    feats, objm, gts, gts_small = {}, {}, {}, {}
    for s in samples:
        rgb = s.load_rgb()
        feats[s.name] = base.describe(rgb)
        labels = s.load_labels()
        gts[s.name] = {a: s.gt(a, labels) for a in presence[s.name]}
        gts_small[s.name] = {a: downsample(m) for a, m in gts[s.name].items()}
        if args.target_mask == "object":
            objm[s.name] = s.load_object_mask()
        else:
            objm[s.name] = None
    log.info("described %d images in %.1f s", len(samples), time.perf_counter() - t0)

    tau_qts, tau_trs, bgf = floats(args.tau_qt), floats(args.tau_tr), floats(args.bg_factors)
    combos = []  # (geometry, kt, tau_qt, tau_tr, bg_factor)
    results = {sp: [] for sp in pairs}  # per split: list over settings of (n_pairs, n_bg) IoU arrays
    for gw, kt in itertools.product(floats(args.geometry), [int(v) for v in args.kt.split(",")]):
        cfg = base.config.replace(geometry_weight=gw, n_target_clusters=kt)
        model = AffCorrs(base.backbone, cfg, args.backbone)
        t1 = time.perf_counter()
        supports = {n: model.prepare_support(feats[n], parts=gts[n], object_mask=objm[n],
                                             depth=by_name[n].depth if objm[n] is None else None)
                    for n in feats if gts[n]}
        targets = {n: model.prepare_target(feats[n], target_mask=objm[n],
                                           depth=by_name[n].depth if objm[n] is None else None) for n in feats}
        g = dict(geometry_weight=gw, n_geo=model.n_geo)
        bgs = torch.tensor(bgf) * cfg.n_query_clusters / (2 * kt)
        for sp, plist in pairs.items():
            per = np.zeros((len(tau_qts) * len(tau_trs), len(plist), len(bgf)), np.float32)
            sim_tr_cache: dict = {}
            for pi, p in enumerate(plist):
                sup, tgt = supports[p.support.name], targets[p.target.name]
                F_T = tgt.fg_centroids
                if model.n_geo and cfg.geometry_flip:
                    F_T = apply_flip(F_T, best_flip(F_T, sup.desc[sup.object_patches], **g))
                pq = sup.parts[p.affordance]
                gt = torch.from_numpy(gts_small[p.target.name][p.affordance])
                sim_qt = similarity(pq.centroids, F_T, **g)  # once per pair; temperatures vary below
                sim_tr = sim_tr_cache.get((p.support.name, p.target.name))
                if sim_tr is None:
                    sim_tr = sim_tr_cache[(p.support.name, p.target.name)] = similarity(F_T, sup.desc, **g)
                for ci, (tq, tr) in enumerate(itertools.product(tau_qts, tau_trs)):
                    S = scores_from_similarities(sim_qt, sim_tr, pq.query, tq, tr)
                    smap = patch_to_pixels(patch_scores(S, tgt.labels), tgt.grid, tuple(gt.shape))
                    pred = smap[None] > bgs[:, None, None]  # (n_bg, h, w)
                    inter = (pred & gt).sum((1, 2)).float()
                    union = (pred | gt).sum((1, 2)).float()
                    per[ci, pi] = torch.where(union > 0, inter / union, torch.ones_like(union)).numpy()
            for ci, (tq, tr) in enumerate(itertools.product(tau_qts, tau_trs)):
                if sp == "intra":
                    combos.append((gw, kt, tq, tr))
                results[sp].append(per[ci])
        log.info("geometry %.2f K_T %d: %.1f s", gw, kt, time.perf_counter() - t1)

    def mean_over_aff(iou: np.ndarray, plist, keep=None) -> np.ndarray:
        """(n_pairs, n_bg) -> (n_bg,) mean over affordances of per-affordance means."""
        groups = defaultdict(list)
        for i, p in enumerate(plist):
            if keep is None or keep(p):
                groups[p.affordance].append(i)
        return np.mean([iou[idx].mean(0) for idx in groups.values()], axis=0)

    intra, inter = pairs["intra"], pairs["inter"]
    grid = np.stack([mean_over_aff(r, intra) for r in results["intra"]])  # (settings, n_bg)
    si, bi = np.unravel_index(np.argmax(grid), grid.shape)
    best = (*combos[si], bgf[bi])
    inter_best = float(mean_over_aff(results["inter"][si], inter)[bi])
    # leave-one-class-out: choose on other classes' intra pairs, score on this class's pairs
    classes = sorted({p.support.cls for p in intra})
    loco = np.zeros(len(intra), np.float32)
    chosen = {}
    for c in classes:
        g = np.stack([mean_over_aff(r, intra, keep=lambda p: p.support.cls != c) for r in results["intra"]])
        s2, b2 = np.unravel_index(np.argmax(g), g.shape)
        chosen[c] = (*combos[s2], bgf[b2])
        idx = [i for i, p in enumerate(intra) if p.support.cls == c]
        loco[idx] = results["intra"][s2][idx, b2]
    loco_mean = float(mean_over_aff(loco[:, None], intra)[0])
    per_aff = {}
    for a in umdi.AFFORDANCES:
        idx = [i for i, p in enumerate(intra) if p.affordance == a]
        jdx = [i for i, p in enumerate(inter) if p.affordance == a]
        per_aff[a] = {"intra_fit": float(results["intra"][si][idx, bi].mean()) if idx else None,
                      "intra_loco": float(loco[idx].mean()) if idx else None,
                      "inter": float(results["inter"][si][jdx, bi].mean()) if jdx else None}
    # the best setting per geometry weight (to see what geometry buys)
    by_geo = {}
    for (gw, kt, tq, tr), row in zip(combos, grid):
        key = f"{gw:g}"
        if key not in by_geo or row.max() > by_geo[key]["intra_fit"]:
            by_geo[key] = {"intra_fit": float(row.max()), "kt": kt, "tau_qt": tq, "tau_tr": tr,
                           "bg_factor": bgf[int(row.argmax())]}
    report = {
        "backbone": args.backbone, "weights": base.provenance()["weights"], "target_mask": args.target_mask,
        "resolution": f"1/{SCALE}", "crf": False,
        "best": dict(zip(["geometry_weight", "n_target_clusters", "tau_qt", "tau_tr", "bg_factor"], best)),
        "best_background_energy": best[4] * base.config.n_query_clusters / (2 * best[1]),
        "intra_fit_mean_iou": float(grid[si, bi]), "intra_loco_mean_iou": loco_mean,
        "inter_mean_iou_with_fit": inter_best, "per_affordance": per_aff, "loco_choices": chosen,
        "best_per_geometry_weight": by_geo, "n_pairs": {k: len(v) for k, v in pairs.items()},
        "seconds": time.perf_counter() - t0,
    }
    print(json.dumps(report, indent=2))
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(report, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
