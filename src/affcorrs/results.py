"""Writing a transfer's outputs: masks, score maps, overlay and result.json, atomically.

Shared by ``affcorrs transfer`` (:mod:`affcorrs.cli`) and ``affcorrs demo``
(:mod:`affcorrs.demo`), which therefore need not import each other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .outputs import AtomicOutputDir, save_json, save_mask_png, save_npy, save_rgb_png
from .viz import overlay

__all__ = ["write_transfer"]


def write_transfer(
    out_dir: str | Path,
    target,
    support,
    result,
    inputs: dict,
    t_model: float,
    extra_files: dict | None = None,
    colors: dict | None = None,
) -> None:
    """Write one transfer's outputs atomically: masks, score maps, overlay, result.json.

    Args:
        target: ``(H, W, 3)`` uint8 target image.
        support, result: from ``prepare_support`` / ``transfer`` (support None for a memory
            transfer, :meth:`affcorrs.memory.Memory.transfer`, whose supports are in the result's
            provenance).
        inputs: what the user gave (paths), copied into result.json.
        extra_files: file name -> ``(H, W, 3)`` uint8 image to save beside (e.g. a figure).
        colors: part name -> RGB for overlay.png (default: chosen to stand out from the
            target, :func:`affcorrs.viz.contrast_colors`); overlay.png has a legend panel to
            the target's right, a part not found listed as such (:func:`affcorrs.viz.overlay`).
    """
    with AtomicOutputDir(out_dir) as out:
        for name, mask in result.masks.items():
            save_mask_png(out / f"{name}.png", mask)
            save_npy(out / f"{name}_score.npy", result.scores[name].astype(np.float32))
        picture = overlay(target, result.masks, colors=colors, legend=True, presence=result.presence)
        save_rgb_png(out / "overlay.png", picture)
        for fname, img in (extra_files or {}).items():
            save_rgb_png(out / fname, img)
        info = {
            **result.provenance,
            **inputs,
            "background_energy": result.background_energy,
            "foreground_fraction": result.foreground_fraction(),
            "present": {n: result.present(n) for n in result.masks},
            "presence": result.presence,
            "keypoints": {k: v.tolist() for k, v in result.keypoints.items()},
            "seconds": {
                "load_model": t_model,
                **({f"support_{k}": v for k, v in support.seconds.items()} if support is not None else {}),
                **result.seconds,
            },
        }
        save_json(out / "result.json", info)
