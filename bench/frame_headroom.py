"""How much the object-frame mirror choice costs (a diagnostic, not a test).

With the object-relative geometry on (``geometry_weight > 0``), each target's
principal-axes frame is mirrored into the support's by
:func:`affcorrs.matching.best_flip`, which tries the four sign combinations of the two
axes.  This script scores every UMD_i pair under each of the four mirrors (no CRF:
score maps thresholded at the background energy, as in ``bench/calibrate.py``) and
reports, per split and affordance, the mean IoU of

* ``chosen``   -- the mirror ``best_flip`` picks (what the pipeline runs),
* ``identity`` -- no mirror (the third-moment orientation of
  :func:`affcorrs.descriptors.object_coordinates` alone),
* ``oracle``   -- the best mirror per pair, picked on the ground truth.  It is an upper
  bound on what a better mirror choice could give, NOT a result,
* ``whole``    -- predicting the whole target foreground (the floor to beat),

and how often ``chosen`` equals ``oracle``.

Usage:
    python bench/frame_headroom.py [--backbone vgg16_hed] [--target-mask object|saliency]
        [--data DIR] [--out runs/frame_headroom.json]
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections import defaultdict

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.dirname(__file__))

from _common import emit, umdi_parser  # noqa: E402
from affcorrs import AffCorrs  # noqa: E402
from affcorrs.datasets import umdi  # noqa: E402
from affcorrs.descriptors import patch_to_pixels  # noqa: E402
from affcorrs.eval.metrics import iou  # noqa: E402
from affcorrs.matching import FLIPS, best_flip, scores_from_similarities, similarity  # noqa: E402
from affcorrs.scoring import mask_from_scores, score_map  # noqa: E402

log = logging.getLogger("frame_headroom")
WAYS = ("chosen", "identity", "oracle", "whole")


def main() -> int:
    ap = umdi_parser(__doc__)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(os.cpu_count() or 1)
    t0 = time.perf_counter()

    model = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config={"crf": False})
    cfg = model.config
    if cfg.geometry_weight <= 0:
        log.error("%s has geometry_weight 0: there is no object frame to mirror", args.backbone)
        return 2
    samples = umdi.load_dataset(args.data)
    presence = umdi.affordance_presence(samples)
    supports, targets, gts, wholes = {}, {}, {}, {}
    for s in samples:
        feats = model.describe(s.load_rgb(), depth=s.depth)  # depth: for the depth cue, if on
        labels = s.load_labels()
        gts[s.name] = {a: s.gt(a, labels) for a in presence[s.name]}
        if args.target_mask == "object":
            fg = s.load_object_mask()
        else:  # the pipeline's own foreground: RGB-D for a backbone without saliency, else its saliency (None)
            fg = model.pixel_foreground(feats, s.depth)[0] if feats.saliency is None else None
        if gts[s.name]:
            supports[s.name] = model.prepare_support(feats, parts=gts[s.name], object_mask=fg)
        tgt = targets[s.name] = model.prepare_target(feats, target_mask=fg)
        # the whole-object baseline as the eval harness computes it
        wholes[s.name] = (
            fg
            if args.target_mask == "object"
            else (patch_to_pixels(tgt.foreground.float(), tgt.grid, tuple(tgt.image.shape[:2])) > 0.5).numpy()
        )
    log.info("prepared %d images in %.1f s", len(samples), time.perf_counter() - t0)

    bg, w = cfg.resolved_background_energy, cfg.geometry_weight
    report: dict = {
        "backbone": args.backbone,
        "weights": model.provenance()["weights"],
        "precision": model.provenance()["precision"],
        "target_mask": args.target_mask,
        "crf": False,
        "background_energy": bg,
    }
    for split in ("intra", "inter"):
        per = defaultdict(lambda: defaultdict(list))  # affordance -> way -> IoUs
        agree = []
        flips: dict = {}
        for p in umdi.enumerate_pairs(samples, split, presence):
            sup, tgt = supports[p.support.name], targets[p.target.name]
            key = (p.support.name, p.target.name)
            if key not in flips:
                pick = best_flip(tgt.fg_centroids, sup.desc[sup.object_patches], cfg.geometry_weight)
                F_Ts = [tgt.fg_centroids.flipped(f) for f in FLIPS]
                # sim(F_T, F_R) per mirror, shared by the pair's affordances
                flips = {key: (FLIPS.index(pick), [(F_T, similarity(F_T, sup.desc, w)) for F_T in F_Ts])}
            pick, F_Ts = flips[key]
            gt = gts[p.target.name][p.affordance]
            pq = sup.part(p.affordance)
            ious = []
            for F_T, sim_tr in F_Ts:
                S = scores_from_similarities(
                    similarity(pq.centroids, F_T, w), sim_tr, pq.query, cfg.tau_qt, cfg.tau_tr, cfg.variant
                )
                ious.append(iou(mask_from_scores(score_map(S, tgt), bg), gt))
            for way, v in zip(WAYS, (ious[pick], ious[0], max(ious), iou(wholes[p.target.name], gt))):
                per[p.affordance][way].append(v)
            agree.append(ious[pick] == max(ious))
        table = {
            a: {w: float(np.mean(per[a][w])) for w in WAYS} | {"n": len(per[a]["chosen"])}
            for a in umdi.AFFORDANCES
            if a in per
        }
        mean = {w: float(np.mean([t[w] for t in table.values()])) for w in WAYS}
        report[split] = {
            "per_affordance": table,
            "mean": mean,
            "chosen_is_oracle": float(np.mean(agree)),
            "n_pairs": len(agree),
        }
        log.info("%s: %s", split, "  ".join(f"{w} {v:.3f}" for w, v in mean.items()))
    report["seconds"] = time.perf_counter() - t0
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
