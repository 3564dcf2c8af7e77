"""A generated 6-object dataset in the UMD_i layout.

Every mask edge lies on the 8-pixel JPEG block grid, so the JPEG object masks decode
back exactly and expected metrics can be computed by hand from the arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from affcorrs.datasets.umdi import AFFORDANCES

H, W = 64, 80

#: object -> affordances with ground truth.
OBJECTS: dict[str, tuple[str, ...]] = {
    "mug_01": ("grasp", "contain", "wrap-grasp"),
    "mug_02": ("grasp", "contain", "wrap-grasp"),
    "mug_03": ("contain", "wrap-grasp"),
    "knife_01": ("grasp", "cut"),
    "knife_02": ("grasp", "cut"),
    "hammer_01": ("grasp", "pound"),
}
# intra: grasp 2 (mugs) + 2 (knives); contain 6; wrap-grasp 6; cut 2  -> 18
# inter: grasp 5*4 - 4 = 16; nothing else crosses classes             -> 16
N_INTRA, N_INTER = 18, 16


def object_mask(i: int) -> np.ndarray:
    """Object ``i``'s mask: rows 8..55, columns 8 .. 8 + 8 * (5 + i % 3)."""
    m = np.zeros((H, W), bool)
    m[8:56, 8 : 8 + 8 * (5 + i % 3)] = True
    return m


def part_mask(i: int, aff: str) -> np.ndarray:
    """GT of ``aff`` on object ``i``: a 16-row band inside the object."""
    k = AFFORDANCES.index(aff)
    m = np.zeros((H, W), bool)
    r0 = 8 + 8 * (k % 3)
    m[r0 : r0 + 16, 8 : 8 + 8 * (2 + i % 2)] = True
    return m


def write_umdi(root: Path, objects: dict[str, tuple[str, ...]] = OBJECTS) -> dict[str, dict]:
    """Write the dataset under ``root/dataset``; returns name -> {"object": mask, "gt": {aff: mask}}."""
    truth: dict[str, dict] = {}
    for i, (name, affs) in enumerate(sorted(objects.items())):
        folder = root / "dataset" / name
        folder.mkdir(parents=True)
        stem = f"{name}_0000{i:04d}"
        rng = np.random.default_rng(i)
        obj = object_mask(i)
        rgb = rng.integers(0, 60, (H, W, 3)).astype(np.uint8)
        rgb[obj] = np.array([180, 90 + 20 * i, 40], np.uint8) + rng.integers(0, 30, (int(obj.sum()), 3)).astype(
            np.uint8
        )
        labels = np.zeros((H, W, len(AFFORDANCES)), np.uint8)
        gts = {}
        for a in affs:
            g = part_mask(i, a)
            labels[..., AFFORDANCES.index(a)][g] = 1
            rgb[g] = rgb[g] // 2 + np.array([0, 0, 120], np.uint8)
            gts[a] = g
        labels[0, 0, AFFORDANCES.index("scoop")] = 2  # rank 2 is not ground truth
        Image.fromarray(rgb).save(folder / f"{stem}_rgb.jpg", quality=95)
        Image.fromarray(obj.astype(np.uint8) * 255).save(folder / f"{stem}_mask.jpg")
        Image.fromarray(np.where(obj, 600, 900).astype(np.uint16)).save(folder / f"{stem}_depth.png")
        np.save(folder / f"{stem}_label_rank.npy", labels)
        truth[name] = {"object": obj, "gt": gts}
    return truth
