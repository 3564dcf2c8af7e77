"""Images per second of ``affcorrs label`` on each engine (a benchmark script, not a test).

Usage:
    python bench/label_throughput.py [--images 200] [--size 480x640] [--repeats 3]
        [--supports knife_01,cup_01] [--configs local:1,local:2,ray:1,ray:2]
        [--backbone vgg16_hed] [--weights FILE] [--data UMD_i] [--out runs/label_throughput.json]

Builds, in a temporary folder outside the repository: a library holding the UMD_i samples
named by ``--supports`` (image and affordance masks; no depth, since the corpus has none),
and ``--images`` JPEGs of ``--size`` made from the 94 UMD_i RGB images, cycled (each resized
to the height, centred and padded to the width by replicating its border; ``--size native``
keeps the crops as they are). Then it labels the corpus with
:func:`affcorrs.label.run.label_corpus` for every engine:workers of ``--configs``,
``--repeats`` times, each run into a fresh output folder, the configurations interleaved
(round robin) so that load from other jobs spreads over all of them.

Reports per configuration the median images/s over the repeats (images / wall time of the
whole call: model load, support preparation, Ray start, worker start, labelling, merge),
the median seconds of the labelling itself and of Ray's start, and every ratio against the
baseline (the first configuration, ``local:1``) measured in the same run, with the load
average of the machine before and after. Images that fail (an error row, e.g. a foreground
that covers no patch) count as labelled, as in any corpus; they must be the same images for
every configuration.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import emit  # noqa: E402


def corpus(folder: Path, samples: list, n: int, size: tuple[int, int] | None) -> list[str]:
    """``n`` JPEGs ``img_<k>.jpg`` of ``size`` (H, W) from the UMD_i samples, cycled."""
    import cv2
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n):
        rgb = samples[k % len(samples)].load_rgb()
        if size is not None:
            H, W = size
            h, w = rgb.shape[:2]
            s = min(H / h, W / w)
            rgb = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_CUBIC)
            h, w = rgb.shape[:2]
            top, left = (H - h) // 2, (W - w) // 2
            rgb = cv2.copyMakeBorder(rgb, top, H - h - top, left, W - w - left, cv2.BORDER_REPLICATE)
        p = folder / f"img_{k:04d}.jpg"
        Image.fromarray(np.ascontiguousarray(rgb)).save(p, quality=95)
        paths.append(str(p))
    return paths


def build_library(root: Path, samples: dict, names: list[str]):
    from affcorrs.datasets import umdi
    from affcorrs.library import Library

    lib = Library(root)
    for n in names:
        s = samples[n]
        lab = s.load_labels()
        parts = {a: lab[..., i] == 1 for i, a in enumerate(umdi.AFFORDANCES) if (lab[..., i] == 1).any()}
        lib.add(n, s.load_rgb(), parts, cls=s.cls)
    return lib


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--size", default="480x640", help="HxW of the generated images, or 'native' (UMD_i crops)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--supports", default="knife_01,cup_01")
    ap.add_argument(
        "--configs",
        default="local:1,local:2,ray:1,ray:2",
        help="engine:workers, comma-separated; the first is the baseline",
    )
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="weights file (default: the backbone's own source)")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument("--out", help="write the report as JSON here (e.g. runs/label_throughput.json)")
    args = ap.parse_args()

    from affcorrs.datasets import umdi
    from affcorrs.label import read_labels
    from affcorrs.label.run import label_corpus

    configs = [(c.split(":")[0], int(c.split(":")[1])) for c in args.configs.split(",")]
    size = None if args.size == "native" else tuple(int(v) for v in args.size.lower().split("x"))
    samples = umdi.load_dataset(args.data)
    by_name = {s.name: s for s in samples}
    names = args.supports.split(",")
    meta = {
        "what": "affcorrs label throughput per engine (bench/label_throughput.py)",
        "command": " ".join(["python", *sys.argv]),
        "backbone": args.backbone,
        "weights": args.weights or "the backbone's own source",
        "images": args.images,
        "size": args.size,
        "supports": names,
        "repeats": args.repeats,
        "cpus": os.cpu_count(),
        "load_average_before": os.getloadavg(),
    }
    runs: dict[str, list[dict]] = {f"{e}:{w}": [] for e, w in configs}
    with tempfile.TemporaryDirectory(prefix="label-bench-") as tmp:
        tmp_path = Path(tmp)
        lib = build_library(tmp_path / "lib", by_name, names)
        listing = tmp_path / "corpus.txt"
        listing.write_text("\n".join(corpus(tmp_path / "images", samples, args.images, size)) + "\n")
        for rep in range(args.repeats):
            for engine, workers in configs:
                name = f"{engine}:{workers}"
                load0, t0 = os.getloadavg()[0], time.perf_counter()
                s = label_corpus(
                    lib.root,
                    names,
                    listing,
                    tmp_path / f"out-{engine}{workers}-{rep}",
                    engine=engine,
                    workers=workers,
                    backbone=args.backbone,
                    weights=args.weights,
                    progress=False,
                )
                wall = time.perf_counter() - t0
                if s.n_labelled != args.images:
                    raise SystemExit(f"{name}: labelled {s.n_labelled} of {args.images} images")
                failed = sorted(s.failed)
                if "failed_images" not in meta:
                    model = read_labels(s.out)[1]["model"]
                    meta.update(
                        failed_images=failed,
                        weights_used=model["weights"],
                        config=model["config"],
                        precision=model.get("precision"),  # requested, used, device, why
                        device=s.run["device"],
                    )
                elif failed != meta["failed_images"]:  # every engine labels the same, so fails on the same
                    raise SystemExit(f"{name}: failed on {failed}, the first run on {meta['failed_images']}")
                runs[name].append(
                    {
                        "wall_seconds": wall,
                        "images_per_second": args.images / wall,
                        "labelling_seconds": s.run.get("seconds"),
                        "ray_init_seconds": s.run.get("init_seconds"),
                        "threads": s.run.get("threads"),
                        "setup_seconds": s.run.get("setup_seconds"),
                        "load_average_1min": [load0, os.getloadavg()[0]],
                    }
                )
                print(
                    f"repeat {rep + 1}/{args.repeats} {name}: {args.images / wall:.3f} images/s ({wall:.1f} s)",
                    file=sys.stderr,
                    flush=True,
                )
            report = summarise(
                runs,
                configs,
                {
                    **meta,
                    "repeats_done": rep + 1,
                    "complete": rep + 1 == args.repeats,
                    "load_average_after": os.getloadavg(),
                },
            )
            if rep + 1 < args.repeats and args.out:  # what is done survives a kill
                emit(report, args.out)
    emit(report, args.out)
    return 0


def summarise(runs: dict[str, list[dict]], configs: list[tuple[str, int]], meta: dict) -> dict:
    """Medians per configuration, and ratios against the first (the baseline): of the medians,
    and the median of the per-repeat ratios (each repeat's runs are back to back, so these
    are the robust ones on a shared machine)."""
    med = {
        n: {
            "images_per_second": statistics.median(r["images_per_second"] for r in rs),
            "wall_seconds": statistics.median(r["wall_seconds"] for r in rs),
            "labelling_seconds": statistics.median(r["labelling_seconds"] for r in rs),
            "ray_init_seconds": (
                statistics.median(r["ray_init_seconds"] for r in rs) if rs[0]["ray_init_seconds"] is not None else None
            ),
        }
        for n, rs in runs.items()
    }
    base = next(iter(med))
    for n, m in med.items():
        m["vs_baseline"] = m["images_per_second"] / med[base]["images_per_second"]
        m["vs_baseline_per_repeat_median"] = statistics.median(
            b["wall_seconds"] / r["wall_seconds"] for b, r in zip(runs[base], runs[n])
        )
    overhead = {}
    for _, w in configs:
        loc, ray = runs.get(f"local:{w}"), runs.get(f"ray:{w}")
        if loc and ray:
            overhead[str(w)] = {
                "wall_seconds": med[f"ray:{w}"]["wall_seconds"] - med[f"local:{w}"]["wall_seconds"],
                "relative": med[f"ray:{w}"]["wall_seconds"] / med[f"local:{w}"]["wall_seconds"] - 1.0,
                "relative_per_repeat_median": statistics.median(
                    r["wall_seconds"] / lo["wall_seconds"] - 1.0 for lo, r in zip(loc, ray)
                ),
            }
    return {**meta, "baseline": base, "medians": med, "ray_overhead_vs_local_same_workers": overhead, "runs": runs}


if __name__ == "__main__":
    sys.exit(main())
