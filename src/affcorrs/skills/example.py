"""Inputs for the README's ``affcorrs skill`` example, made from UMD_i.

    python -m affcorrs.skills.example --out skills-example

writes into ``skills-example/``: ``support.png`` (knife_01), ``support_grasp.png`` (its
handle, the dataset's ``grasp`` label), ``support_depth.png``; ``target.png`` /
``target_depth.png`` (hammer_01, bowl_01 and spoon_01 composited side by side with their
depth and tables, :func:`affcorrs.skills.composite.compose`) and ``camera.json`` (the
composite's camera, tilted 35 degrees, world z up).  UMD_i is read from
``$AFFCORRS_UMDI`` or ``../shared/data/UMD_i`` (``--data`` overrides).
"""

from __future__ import annotations

import argparse
import io
import sys

import numpy as np
from PIL import Image

from ..datasets.umdi import load_dataset
from ..errors import AffCorrsError
from ..inputs import depth_units
from ..outputs import AtomicOutputDir, save_json, save_mask_png, save_rgb_png, write_bytes_atomic
from .composite import compose

SUPPORT = "knife_01"
OBJECTS = ("hammer_01", "bowl_01", "spoon_01")


def _png16(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def write_example(out: str, data: str | None = None) -> None:
    s = {x.name: x for x in load_dataset(data)}
    sup = s[SUPPORT]
    c = compose([s[n] for n in OBJECTS])
    with AtomicOutputDir(out) as d:
        save_rgb_png(d / "support.png", sup.load_rgb())
        save_mask_png(d / "support_grasp.png", sup.gt("grasp"))
        write_bytes_atomic(d / "support_depth.png", _png16(depth_units(sup.load_depth())))
        save_rgb_png(d / "target.png", c.rgb)
        write_bytes_atomic(d / "target_depth.png", _png16(c.depth))
        save_json(d / "camera.json", c.camera.to_dict())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="skills-example", help="output folder")
    ap.add_argument("--data", default=None, help="UMD_i folder")
    args = ap.parse_args(argv)
    try:
        write_example(args.out, args.data)
    except AffCorrsError as exc:
        print(f"affcorrs: error: {exc.message}", file=sys.stderr)
        if exc.hint:
            print(f"  fix: {exc.hint}", file=sys.stderr)
        return 2
    print(
        f"wrote support.png, support_grasp.png, support_depth.png, target.png, target_depth.png, camera.json "
        f"to {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
