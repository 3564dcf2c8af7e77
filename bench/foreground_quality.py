"""Quality and speed of the mask-free foreground estimators on UMD_i.

Compares :func:`affcorrs.foreground.depth_foreground`,
:func:`affcorrs.foreground.image_foreground` and
:func:`affcorrs.foreground.rgbd_foreground` with the UMD_i object masks
(``*_mask.jpg > 128``) over every sample: mean / median IoU, the worst five and
seconds per image.  Also times ``image_foreground`` and ``rgbd_foreground`` on
640x480 upscaled frames (the size of a raw UMD / Kinect frame).

Usage::

    PYTHONPATH=src python bench/foreground_quality.py [--data DIR] [--show-all]

``--data`` defaults to ``$AFFCORRS_UMDI`` or ``/work/shared/data/UMD_i``.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np

from affcorrs.eval.metrics import iou
from affcorrs.foreground import depth_foreground, image_foreground, rgbd_foreground
from affcorrs.inputs import load_depth

log = logging.getLogger("foreground_quality")


def data_root(arg: str | None) -> Path:
    root = Path(arg or os.environ.get("AFFCORRS_UMDI", "/work/shared/data/UMD_i"))
    return root / "dataset" if (root / "dataset").is_dir() else root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help="UMD_i root (or $AFFCORRS_UMDI)")
    ap.add_argument("--show-all", action="store_true", help="log every sample")
    ap.add_argument("--save", default=None, help="folder for side-by-side PNGs (rgb | gt | depth | image | rgbd)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    root = data_root(args.data)
    methods = ("depth", "image", "rgbd")
    rows: dict[str, list[tuple[str, float]]] = {k: [] for k in methods}
    secs: dict[str, float] = {k: 0.0 for k in methods}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        rgb_path = next(d.glob("*_rgb.jpg"))
        mask_path = next(d.glob("*_mask.jpg"))
        depth_path = next(d.glob("*_depth.png"), None)  # mug_13's depth has another frame id
        rgb = cv2.cvtColor(cv2.imread(str(rgb_path)), cv2.COLOR_BGR2RGB)
        gt = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 128
        preds = {}
        t = time.perf_counter()
        preds["image"] = image_foreground(rgb)
        secs["image"] += time.perf_counter() - t
        if depth_path is not None:
            depth = load_depth(depth_path, None)
            t = time.perf_counter()
            preds["depth"] = depth_foreground(depth)
            secs["depth"] += time.perf_counter() - t
            t = time.perf_counter()
            preds["rgbd"] = rgbd_foreground(rgb, depth)
            secs["rgbd"] += time.perf_counter() - t
        for k, p in preds.items():
            rows[k].append((d.name, iou(p, gt)))
            if args.show_all:
                log.info("%-14s %-5s IoU %.3f", d.name, k, rows[k][-1][1])
        if args.save:
            out = Path(args.save)
            out.mkdir(parents=True, exist_ok=True)
            tiles = [gt] + [preds.get(k, np.zeros_like(gt)) for k in methods]
            vis = np.concatenate(
                [cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)]
                + [np.repeat(t[..., None], 3, 2).astype(np.uint8) * 255 for t in tiles],
                1,
            )
            cv2.imwrite(str(out / f"{d.name}.png"), vis)

    for k, r in rows.items():
        v = np.array([x[1] for x in r])
        worst = sorted(r, key=lambda x: x[1])[:5]
        log.info(
            "%-5s n=%d  mean IoU %.3f  median %.3f  >=0.8: %d  %.4f s/image  worst: %s",
            k,
            len(v),
            v.mean(),
            np.median(v),
            int((v >= 0.8).sum()),
            secs[k] / max(1, len(v)),
            ", ".join(f"{n} {s:.2f}" for n, s in worst),
        )

    frames, depths = [], []
    for d in sorted(p for p in root.iterdir() if p.is_dir())[::10]:
        frames.append(
            cv2.resize(cv2.cvtColor(cv2.imread(str(next(d.glob("*_rgb.jpg")))), cv2.COLOR_BGR2RGB), (640, 480))
        )
        depth = load_depth(next(d.glob("*_depth.png")), None)
        depths.append(cv2.resize(depth, (640, 480), interpolation=cv2.INTER_NEAREST))
    t = time.perf_counter()
    for f in frames:
        image_foreground(f)
    log.info(
        "image_foreground at 640x480: %.3f s/image (%d images)", (time.perf_counter() - t) / len(frames), len(frames)
    )
    t = time.perf_counter()
    for f, z in zip(frames, depths):
        rgbd_foreground(f, z)
    log.info(
        "rgbd_foreground at 640x480: %.3f s/image (%d images)", (time.perf_counter() - t) / len(frames), len(frames)
    )


if __name__ == "__main__":
    main()
