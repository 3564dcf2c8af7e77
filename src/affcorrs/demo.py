"""``affcorrs demo``: an offline transfer between generated example images.

Two mugs are drawn procedurally (different size, colour, position and handle
shape, on a textured table); the support mug's handle (``grasp``) and opening
(``contain``) are transferred to the target with the offline ``vgg16_hed``
backbone, and ``demo.png`` (support | target, parts in colours that stand out
from both mugs, with a legend and each part's IoU against the drawn part) and the
transfer's outputs are written.  Nothing is downloaded and no data from outside the
package is read.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from .config import CROPS, PRECISIONS, RUNTIMES
from .eval.metrics import iou
from .pipeline import AffCorrs
from .results import write_transfer
from .viz import contrast_colors, draw_legend, legend_entries, overlay, titled

log = logging.getLogger(__name__)


def render_mug(
    h: int = 480,
    w: int = 640,
    *,
    cx: float = 0.45,
    cy: float = 0.55,
    scale: float = 1.0,
    color: tuple[int, int, int] = (200, 60, 50),
    handle: str = "round",
    seed: int = 0,
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Draw a mug on a table.

    Returns:
        image ``(h, w, 3)`` uint8, parts ``{"grasp", "contain"}`` of ``(h, w)`` bool
        masks, and the object mask ``(h, w)`` bool.
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    # table: warm wood-like gradient with grain and noise
    grain = 12 * np.sin(xx / 9.0 + 3 * np.sin(yy / 40.0)) + 10 * (yy / h)
    base = np.stack([175 + grain, 150 + 0.8 * grain, 115 + 0.5 * grain], -1)
    img = base + rng.normal(0, 4, (h, w, 3))
    bw, bh = 0.16 * w * scale, 0.26 * h * scale  # half width, body height
    x0, x1 = cx * w - bw, cx * w + bw
    top, bottom = cy * h - bh / 2, cy * h + bh / 2
    ry = 0.22 * bw  # ellipse half-height of rim and bottom
    in_x = (xx >= x0) & (xx <= x1)
    ex = ((xx - cx * w) / bw) ** 2
    body = in_x & (yy >= top) & (yy <= bottom) | (ex + ((yy - bottom) / ry) ** 2 <= 1)
    rim = ex + ((yy - top) / ry) ** 2 <= 1
    inner = ((xx - cx * w) / (0.88 * bw)) ** 2 + ((yy - top) / (0.8 * ry)) ** 2 <= 1
    # handle on the right: a thick ring (round) or a squarer loop
    hx, hy = x1 + 0.05 * w * scale, (top + bottom) / 2
    rx, rr = 0.07 * w * scale, 0.09 * h * scale
    if handle == "round":
        d = ((xx - hx) / rx) ** 2 + ((yy - hy) / rr) ** 2
        ring = (d <= 1) & (d >= 0.45)
    else:
        dx, dy = np.abs(xx - hx) / rx, np.abs(yy - hy) / rr
        m = np.maximum(dx, dy)
        ring = (m <= 1) & (m >= 0.62)
    grip = ring & (xx > x1 - 2) & ~body
    shade = 0.55 + 0.45 * np.cos(np.clip((xx - cx * w) / bw, -1, 1) * 1.2)  # cylinder shading
    col = np.asarray(color, np.float32)
    img[body | rim] = (col * shade[..., None])[body | rim]
    img[grip] = (col * 0.8)[None].repeat(grip.sum(), 0)
    img[inner] = (col * 0.35 + 20)[None].repeat(inner.sum(), 0)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    obj = body | rim | grip
    return img, {"grasp": grip, "contain": inner | (rim & ~inner)}, obj


def make_example() -> dict[str, tuple]:
    """The support and target scenes used by the demo (deterministic)."""
    return {
        "support": render_mug(cx=0.42, cy=0.55, scale=1.0, color=(205, 55, 45), handle="round", seed=1),
        "target": render_mug(cx=0.5, cy=0.5, scale=0.85, color=(60, 110, 190), handle="square", seed=2),
    }


#: White gap between the two panels of ``demo.png``, in px.
PANEL_GAP = 8
#: Height of each panel's title strip in ``demo.png``, in px.
TITLE_HEIGHT = 36
#: Opacity of the part fills in ``demo.png``.
FILL_ALPHA = 0.6


def demo_figure(
    s_img: np.ndarray,
    s_parts: dict[str, np.ndarray],
    t_img: np.ndarray,
    t_masks: dict[str, np.ndarray],
    ious: dict[str, float],
    backbone: str,
) -> tuple[np.ndarray, dict[str, tuple[int, int, int]]]:
    """``demo.png``: the support with its annotated parts | the target with the transferred parts.

    Both panels colour each part the same way, in a colour chosen to stand out from both
    objects (:func:`affcorrs.viz.contrast_colors`), with outlines; each panel has a title
    and a legend, the target's with each part's IoU against the drawn part.

    Returns:
        The figure, ``(H + TITLE_HEIGHT, 2 W + PANEL_GAP + the two legend panels, 3)`` uint8
        for two ``(H, W, 3)`` images (each legend a panel to its image's right), and the part
        colours it used.
    """
    if s_img.shape != t_img.shape:
        raise ValueError(f"support and target images differ in size: {s_img.shape} vs {t_img.shape}")
    colors = contrast_colors([(s_img, s_parts), (t_img, t_masks)])
    left = overlay(s_img, s_parts, alpha=FILL_ALPHA, colors=colors)
    left = draw_legend(left, legend_entries(s_parts, colors))
    right = overlay(t_img, t_masks, alpha=FILL_ALPHA, colors=colors)
    entries = legend_entries(t_masks, colors, labels={n: f"{n}   IoU {v:.2f}" for n, v in ious.items()})
    if ious:
        entries.append(("IoU: overlap with the drawn part (1 = exact)", None))
    right = draw_legend(right, entries)
    left = titled(left, "support: annotated parts", height=TITLE_HEIGHT)
    right = titled(right, f"target: transferred parts ({backbone})", height=TITLE_HEIGHT)
    gap = np.full((left.shape[0], PANEL_GAP, 3), 255, np.uint8)
    return np.concatenate([left, gap, right], axis=1), colors


def run_demo(
    out: str | Path,
    backbone: str = "vgg16_hed",
    weights: str | None = None,
    crf: bool = True,
    precision: str | None = None,
    runtime: str | None = None,
    crop: str | None = None,
) -> dict:
    """Run the demo transfer and write its outputs into ``out`` (atomically); ``precision``,
    ``runtime``, ``crop``: the config's (None: the backbone's calibration, else the default)."""
    ex = make_example()
    s_img, s_parts, _ = ex["support"]
    t_img, t_parts, _ = ex["target"]
    t0 = time.perf_counter()
    opts = (("precision", precision), ("runtime", runtime), ("crop", crop))
    config = {"crf": crf, **{k: v for k, v in opts if v is not None}}
    model = AffCorrs.from_pretrained(backbone, weights=weights, config=config)
    t_model = time.perf_counter() - t0
    support = model.prepare_support(s_img, s_parts)
    result = model.transfer(support, t_img)
    scores = {n: iou(result.masks[n], t_parts[n]) for n in t_parts}
    figure, colors = demo_figure(s_img, s_parts, t_img, result.masks, scores, backbone)
    write_transfer(
        out,
        t_img,
        support,
        result,
        {"demo": "generated mugs (affcorrs.demo.make_example)", "iou_vs_drawn_parts": scores},
        t_model,
        extra_files={"support.png": s_img, "target.png": t_img, "demo.png": figure},
        colors=colors,
    )
    return {"iou": scores, "provenance": result.provenance, "seconds": result.seconds}


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="transfer parts between generated example images (offline)",
        description="Draw two different mugs, transfer the support's handle (grasp) and "
        "opening (contain) to the target with the offline vgg16_hed backbone, "
        "and write DIR/demo.png (support | target with transferred parts), "
        "DIR/overlay.png, the masks, score maps and result.json.",
    )
    p.add_argument("--out", default="affcorrs-demo", metavar="DIR", help="output folder (default ./affcorrs-demo)")
    p.add_argument("--backbone", default="vgg16_hed", help="backbone (default vgg16_hed, which works offline)")
    p.add_argument("--weights", metavar="FILE", help="weights file (default: the backbone's own source)")
    p.add_argument("--no-crf", action="store_true", help="threshold instead of the dense CRF")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        help="what the backbone computes in (default: its calibration, else auto: bf16 where the device "
        "computes it natively, else fp32)",
    )
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        help="what runs the backbone forward (default auto: the runtime measured fastest here, else torch)",
    )
    p.add_argument(
        "--crop",
        choices=CROPS,
        help="what the backbone sees: none (default) = the whole image; object = the object's box",
    )
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    info = run_demo(
        args.out,
        args.backbone,
        args.weights,
        crf=not args.no_crf,
        precision=args.precision,
        runtime=args.runtime,
        crop=args.crop,
    )
    w = info["provenance"]["weights"]
    print(f"demo: {args.backbone} ({w['path']}); transferred grasp and contain between two generated mugs")
    for n, v in info["iou"].items():
        print(f"  {n}: IoU {v:.2f} against the drawn part")
    print(f"  see {Path(args.out) / 'demo.png'} (support | target) and {Path(args.out) / 'overlay.png'}")
    return 0
