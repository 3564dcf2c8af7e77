"""``affcorrs transfer SUPPORT T1 T2 ... | --targets DIR``: one support, many targets, one process.

The model is loaded and the support prepared once; the targets go through the backbone
``--batch-size`` at a time (:meth:`affcorrs.pipeline.AffCorrs.transfer_iter`).  Each
target's outputs (the files of a single-target ``affcorrs transfer``) are written,
atomically, as soon as it is done, into ``OUT/<target stem>/`` (a stem met twice gets
``_2``, ``_3`` ...), and ``OUT/summary.json`` lists every target: its folder, ``ok`` or
``failed`` with the message and its fix, the part fractions and seconds, and the totals
(images per second).  A target that fails does not stop the others; the exit status is
then 1 (0 when all succeeded, 2 for an error that stops everything: a bad support,
config, weights, or no target at all).
"""

from __future__ import annotations

import argparse
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..inputs import load_image
from ..outputs import AtomicOutputDir, save_json
from ..pipeline import AffCorrs
from ..records import Support
from ..results import write_transfer

__all__ = ["IMAGE_SUFFIXES", "output_names", "run_many", "targets_in"]

#: file name endings ``--targets DIR`` takes as images
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
_RESERVED = {"summary.json"}
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def targets_in(folder: str | Path) -> list[Path]:
    """The images of ``folder`` (not its subfolders), sorted by name.

    Raises:
        InputError: not a folder, or no image in it.
    """
    d = Path(folder)
    if not d.is_dir():
        raise InputError(f"--targets {d} is not a folder", "give a folder of target images")
    found = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not found:
        raise InputError(
            f"--targets {d} holds no image ({', '.join(IMAGE_SUFFIXES)})",
            "put the target images in it, or list them after SUPPORT_IMAGE",
        )
    return found


def output_names(targets: Sequence[str | Path]) -> list[str]:
    """One output folder name per target: its file stem (characters other than letters,
    digits, ``_``, ``-``, ``.`` become ``_``), ``_2``, ``_3`` ... appended to a stem met
    before (case-insensitively, for case-insensitive file systems)."""
    used: set[str] = set()
    out = []
    for t in targets:
        stem = _UNSAFE.sub("_", Path(str(t)).stem).strip(".") or "target"
        name, k = stem, 1
        while name.lower() in used or name.lower() in _RESERVED:
            k += 1
            name = f"{stem}_{k}"
        used.add(name.lower())
        out.append(name)
    return out


def run_many(
    model: AffCorrs,
    support: Support,
    targets: Sequence[str | Path],
    out: str | Path,
    *,
    inputs: dict[str, Any],
    t_model: float,
    batch_size: int = 4,
    printer: Callable[[str], object] = print,
) -> int:
    """Transfer ``support`` to every target, writing ``out/<name>/`` and ``out/summary.json``.

    Args:
        model: the AffCorrs model; support: its prepared support.
        targets: target image paths.
        inputs: what the user gave (support, parts, ...), copied into every result.json.
        t_model: seconds the model took to load (recorded).
        batch_size: targets per backbone pass.

    Returns:
        The exit status: 0 when every target succeeded, 1 when one or more failed.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output folder {out} exists and is not a folder", "choose another --out")
    names = output_names(targets)
    t_start = time.perf_counter()
    records: list[dict[str, Any]] = [{} for _ in targets]
    n_failed = 0
    for i, res in model.transfer_iter(
        support, [str(t) for t in targets], batch_size=batch_size, names=[f"target image {t}" for t in targets]
    ):
        rec = {"target_image": str(targets[i]), "folder": names[i]}
        if isinstance(res, Exception):
            n_failed += 1
            rec.update(status="failed", error=res.message, fix=res.hint)
            printer(f"  FAILED {targets[i]}: {res.message}" + (f" (fix: {res.hint})" if res.hint else ""))
        else:
            img = load_image(str(targets[i]), name=f"target image {targets[i]}", max_pixels=model.config.max_pixels)
            write_transfer(out / names[i], img, support, res, {**inputs, "target_image": str(targets[i])}, t_model)
            fr = res.foreground_fraction()
            rec.update(status="ok", foreground_fraction=fr, seconds=res.seconds.get("transfer_total"))
            printer(
                f"  ok {targets[i]} -> {out / names[i]}: " + ", ".join(f"{n} {100 * f:.1f}%" for n, f in fr.items())
            )
        records[i] = rec
    seconds = time.perf_counter() - t_start
    summary = {
        "support_image": inputs.get("support_image"),
        "parts": inputs.get("parts"),
        "n_targets": len(targets),
        "n_ok": len(targets) - n_failed,
        "n_failed": n_failed,
        "failed": [r["target_image"] for r in records if r.get("status") == "failed"],
        "batch_size": batch_size,
        "seconds_targets": round(seconds, 3),
        "seconds_load_model": round(t_model, 3),
        "images_per_second": round(len(targets) / seconds, 4) if seconds > 0 else None,
        "targets": records,
        **{k: v for k, v in model.provenance().items() if k in ("backbone", "weights_description")},
    }
    with AtomicOutputDir(out) as staging:
        save_json(staging / "summary.json", summary)
    printer(
        f"{len(targets) - n_failed} of {len(targets)} targets transferred into {out}/<target>/ "
        f"({summary['images_per_second']} images/s); summary.json lists each"
        + (f"; {n_failed} failed" if n_failed else "")
    )
    return 1 if n_failed else 0


def add_arguments(t: argparse.ArgumentParser) -> None:
    """The options of the multi-target form of ``affcorrs transfer``."""
    t.add_argument(
        "--targets",
        metavar="DIR",
        help="transfer to every image in DIR (with or instead of TARGET_IMAGEs); several targets write "
        "OUT/<target stem>/ each and OUT/summary.json",
    )
    t.add_argument(
        "--batch-size",
        type=int,
        default=4,
        metavar="N",
        help="targets per backbone pass with several targets (default 4; memory grows with it)",
    )
