"""What an eval run leaves in its folder, and how a rerun resumes from it.

``pairs.csv`` (or ``sweep.jsonl`` for the swept variants) is appended and flushed pair
by pair; a rerun into the same folder keeps every complete row and computes the rest.
It does so only when the recorded settings match: the split, method, backbone, config,
weights, the options, and the *result key* -- the affcorrs version, a fingerprint of
the package's source code, the backbone's calibration record and the foreground
constants -- so results of other code or other constants are never mixed in.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..datasets import umdi
from ..errors import EvalSettingsError
from ..outputs import write_bytes_atomic
from ..provenance import code_fingerprint, weights_id

__all__ = [
    "PAIRS_HEADER",
    "EvalSettingsError",
    "check_settings",
    "code_fingerprint",
    "format_row",
    "previous_summary",
    "read_jsonl",
    "read_pairs_csv",
    "weights_id",
    "write_text_atomic",
]

PAIRS_HEADER: tuple[str, ...] = ("support", "target", "affordance", "iou", "fw", "seconds")
SETTINGS_KEYS = (
    "split",
    "method",
    "variant",
    "backbone",
    "target_mask",
    "config",
    "weights_id",
    "options",
    "result_key",
)


def read_pairs_csv(path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows of a ``pairs.csv`` and their original lines (malformed lines are dropped).

    Returns:
        ``(rows, lines)``: rows as dicts with float ``iou``/``fw``/``seconds``; lines the
        exact text of each kept row (without newline), for byte-stable rewriting.
    """
    if not path.is_file():
        return [], []
    rows, lines, seen = [], [], set()
    with open(path, newline="", encoding="utf-8") as fh:
        text = fh.read()
    raw = text.split("\n")
    if text and not text.endswith("\n"):
        raw = raw[:-1]  # an unterminated last line is a partial write
    for line in raw[1:]:
        if not line.strip():
            continue
        vals = next(csv.reader([line]))
        if len(vals) != len(PAIRS_HEADER):
            continue
        try:
            r = {
                "support": vals[0],
                "target": vals[1],
                "affordance": vals[2],
                "iou": float(vals[3]),
                "fw": float(vals[4]),
                "seconds": float(vals[5]),
            }
        except ValueError:
            continue
        key = (r["support"], r["target"], r["affordance"])
        if key in seen or r["affordance"] not in umdi.AFFORDANCES:
            continue
        seen.add(key)
        rows.append(r)
        lines.append(line)
    return rows, lines


def read_jsonl(path: Path, required: Sequence[str]) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out, seen = [], set()
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if not line.endswith("\n"):
                break  # partial last write
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if not isinstance(d, dict) or not all(k in d for k in required):
                continue
            key = tuple(d.get(k) for k in ("support", "target", "affordance"))
            if key in seen:
                continue
            seen.add(key)
            out.append(d)
    return out


def format_row(r: Mapping[str, Any]) -> str:
    return f"{r['support']},{r['target']},{r['affordance']},{r['iou']:.6f},{r['fw']:.6f},{r['seconds']:.4f}"


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def previous_summary(out: Path) -> dict[str, Any]:
    """The summary.json an earlier run left in ``out`` ({} when none or unreadable)."""
    try:
        return json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def check_settings(out: Path, settings: Mapping[str, Any]) -> None:
    """Refuse to resume into a folder whose recorded settings differ."""
    path = out / "summary.json"
    if not path.is_file():
        if (out / "pairs.csv").is_file() or (out / "sweep.jsonl").is_file():
            raise EvalSettingsError(
                f"{out} holds pairs.csv/sweep.jsonl but no summary.json, so the "
                "settings that produced them are unknown",
                "use a fresh --out folder, or delete the old results",
            )
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        old_settings = old["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        raise EvalSettingsError(
            f"{path} is unreadable or was not written by `affcorrs eval umdi`",
            "use a fresh --out folder, or delete the old results",
        ) from None
    diffs = []
    for k in SETTINGS_KEYS:
        a, b = old_settings.get(k), settings.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            sub = sorted(kk for kk in set(a) | set(b) if a.get(kk) != b.get(kk))
            diffs.append(f"{k}: " + ", ".join(f"{kk} {a.get(kk)!r} -> {b.get(kk)!r}" for kk in sub))
        else:
            diffs.append(f"{k}: {a!r} -> {b!r}")
    if diffs:
        raise EvalSettingsError(
            f"{out} holds results of a run with other settings ({'; '.join(diffs)}); refusing to mix them",
            "rerun with the same settings to resume, or choose another --out folder",
        )
