"""Which foreground should ``dinov2_vits14_focus`` use?  Three candidates against the 94 UMD_i object masks.

* ``cls``  -- the CLS-token attention of the last block (the paper's saliency for DINO,
  :func:`affcorrs.backbones.vit._cls_saliency`; heads and threshold from the config),
  min-max normalised, thresholded;
* ``head`` -- the wheel's own saliency head (:func:`affcorrs.backbones.focus.saliency_head`),
  a sigmoid map, thresholded;
* ``rgbd`` -- the RGB-D foreground of the offline backbones
  (:func:`affcorrs.foreground.rgbd_foreground`; no threshold; uses depth),
  and ``image`` -- its image-only variant (:func:`affcorrs.foreground.image_foreground`).

For the thresholded maps the IoU is reported at every threshold of a grid; the threshold
is chosen leave-one-class-out (for each class, the best mean IoU over the other classes'
images), so the reported mean is held out; the in-sample best is printed beside it.

Usage:
    python bench/focus_saliency.py [--data DIR] [--out runs/focus_saliency.json]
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
from affcorrs.backbones.focus import saliency_head  # noqa: E402
from affcorrs.datasets import umdi  # noqa: E402
from affcorrs.descriptors import patch_to_pixels  # noqa: E402
from affcorrs.eval.metrics import iou  # noqa: E402
from affcorrs.foreground import image_foreground, rgbd_foreground  # noqa: E402
from affcorrs.inputs import load_depth  # noqa: E402

log = logging.getLogger("focus_saliency")
GRIDS = {
    "cls": np.round(np.r_[0.02, 0.04, 0.065, np.arange(0.1, 0.61, 0.05)], 3),
    "head": np.round(np.arange(0.1, 0.91, 0.05), 3),
}


def held_out(ious: np.ndarray, classes: list[str]) -> tuple[float, dict[str, float]]:
    """``(n_images, n_thresholds)`` -> the leave-one-class-out mean IoU and each class's threshold index."""
    cls = np.array(classes)
    out = np.zeros(len(cls))
    chosen = {}
    for c in sorted(set(classes)):
        t = int(np.argmax(ious[cls != c].mean(0)))
        chosen[c] = t
        out[cls == c] = ious[cls == c, t]
    return float(out.mean()), chosen


def main() -> int:
    ap = umdi_parser(__doc__)
    ap.set_defaults(backbone="dinov2_vits14_focus")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(os.cpu_count() or 1)
    t0 = time.perf_counter()
    model = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config={"crf": False})
    samples = umdi.load_dataset(args.data)
    ious: dict[str, list] = defaultdict(list)
    classes = []
    for s in samples:
        rgb, obj = s.load_rgb(), s.load_object_mask()
        classes.append(s.cls)
        f = model.describe(rgb, saliency=True)
        cls_map = patch_to_pixels(f.saliency, f.grid, f.size).numpy()
        head = saliency_head(rgb)
        ious["cls"].append([iou(cls_map > t, obj) for t in GRIDS["cls"]])
        ious["head"].append([iou(head > t, obj) for t in GRIDS["head"]])
        ious["rgbd"].append([iou(rgbd_foreground(rgb, load_depth(s.depth, rgb.shape[:2])), obj)])
        ious["image"].append([iou(image_foreground(rgb), obj)])
    report = {
        "backbone": args.backbone,
        "weights": model.provenance()["weights"],
        "precision": model.provenance()["precision"],
        "n_images": len(samples),
        "config": {
            k: model.config.to_dict()[k] for k in ("load_size", "stride", "saliency_heads", "saliency_threshold")
        },
    }
    for k, v in ious.items():
        a = np.asarray(v)
        entry = {"mean_iou_per_threshold": [round(float(x), 4) for x in a.mean(0)]}
        if k in GRIDS:
            ho, chosen = held_out(a, classes)
            best = int(np.argmax(a.mean(0)))
            entry.update(
                grid=[float(x) for x in GRIDS[k]],
                held_out_mean_iou=ho,
                held_out_thresholds={c: float(GRIDS[k][i]) for c, i in chosen.items()},
                in_sample_best_threshold=float(GRIDS[k][best]),
                in_sample_best_mean_iou=float(a.mean(0)[best]),
            )
        else:
            entry["mean_iou"] = float(a.mean())
        report[k] = entry
        log.info("%s: %s", k, entry.get("held_out_mean_iou", entry.get("mean_iou")))
    report["seconds"] = time.perf_counter() - t0
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
