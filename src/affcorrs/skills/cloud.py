"""Labelled part point clouds: every depth point of the parts, with colour, object, part and
score, written as binary PLY (``parts.ply`` of ``affcorrs skill``, the service's ``cloud``).

The PLY has one ``vertex`` element with the properties :data:`PLY_FIELDS` (``x y z`` float
metres in the output frame, ``red green blue`` uchar, ``object`` uint, ``part`` uint, ``score``
float) and, in its header comments, ``comment frame_id <frame>`` and one ``comment part <id>
<name>`` per part: the part-name table, also in ``skills.json``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..camera import Camera
from ..errors import InputError

__all__ = ["labelled_points", "PLY_FIELDS", "POINT_DTYPE", "CloudPart", "PartCloud", "part_cloud"]

#: the vertex properties of a part cloud: (name, numpy little-endian dtype, PLY type)
PLY_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("x", "<f4", "float"),
    ("y", "<f4", "float"),
    ("z", "<f4", "float"),
    ("red", "u1", "uchar"),
    ("green", "u1", "uchar"),
    ("blue", "u1", "uchar"),
    ("object", "<u4", "uint"),
    ("part", "<u4", "uint"),
    ("score", "<f4", "float"),
)
POINT_DTYPE = np.dtype([(n, t) for n, t, _ in PLY_FIELDS])
_HEADER_WORD = re.compile(r"[!-~]{1,256}")  # printable ASCII, no white space: one word of a header line


@dataclass(frozen=True)
class CloudPart:
    """One part on one object: ``object`` id, ``part`` name, ``mask`` ``(H, W)`` bool and the
    part's ``scores`` ``(H, W)`` float score map on the full image."""

    object: int
    part: str
    mask: np.ndarray
    scores: np.ndarray


@dataclass(frozen=True)
class PartCloud:
    """Labelled points.

    Attributes:
        points: ``(n,)`` structured array of :data:`POINT_DTYPE` (the fields of :data:`PLY_FIELDS`).
        part_names: the part-name table: ``part_names[i]`` is the name of part id ``i``.
        frame_id: the frame of ``x y z`` (``world``, or the camera's optical frame).
    """

    points: np.ndarray
    part_names: tuple[str, ...]
    frame_id: str

    def __len__(self) -> int:
        return len(self.points)

    def xyz(self) -> np.ndarray:
        """``(n, 3)`` float64 positions."""
        return np.stack([self.points[k].astype(np.float64) for k in "xyz"], axis=1)

    def to_ply(self) -> bytes:
        """The cloud as a binary little-endian PLY (header comments: frame and part-name table)."""
        lines = ["ply", "format binary_little_endian 1.0", "comment affcorrs part cloud"]
        lines.append(f"comment frame_id {_word(self.frame_id, 'frame_id')}")
        lines += [f"comment part {i} {_word(n, 'part name')}" for i, n in enumerate(self.part_names)]
        lines.append(f"element vertex {len(self.points)}")
        lines += [f"property {ply} {name}" for name, _, ply in PLY_FIELDS]
        lines.append("end_header")
        return ("\n".join(lines) + "\n").encode("ascii") + np.ascontiguousarray(self.points, POINT_DTYPE).tobytes()

    def summary(self, file: str | None = None) -> dict[str, Any]:
        """What ``skills.json`` says of the cloud: file, frame, point count, fields and the part table."""
        counts = np.bincount(self.points["part"], minlength=len(self.part_names)) if len(self.points) else None
        return {
            "file": file,
            "frame_id": self.frame_id,
            "points": len(self.points),
            "fields": [n for n, _, _ in PLY_FIELDS],
            "parts": [
                {"id": i, "name": n, "points": 0 if counts is None else int(counts[i])}
                for i, n in enumerate(self.part_names)
            ],
        }


def _word(text: str, what: str) -> str:
    if not _HEADER_WORD.fullmatch(text):
        raise InputError(f"the {what} {text!r} cannot be written in a PLY header", "use letters, digits, '_', '-', '.'")
    return text


def labelled_points(
    xyz: np.ndarray, rgb: np.ndarray, obj: int | np.ndarray, part: int | np.ndarray, score: np.ndarray
) -> np.ndarray:
    """``(n,)`` :data:`POINT_DTYPE` points from ``(n, 3)`` metres, ``(n, 3)`` uint8 colours, the
    object and part ids (scalars or ``(n,)``) and ``(n,)`` scores."""
    pts = np.zeros(len(xyz), POINT_DTYPE)
    for k, name in enumerate("xyz"):
        pts[name] = xyz[:, k]
    pts["red"], pts["green"], pts["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    pts["object"], pts["part"], pts["score"] = obj, part, score
    return pts


def part_cloud(
    rgb: np.ndarray, depth_m: np.ndarray, camera: Camera, parts: Sequence[CloudPart], part_names: Sequence[str]
) -> PartCloud:
    """Every pixel of each part's mask with valid depth (finite, > 0), as a labelled point.

    Args:
        rgb: ``(H, W, 3)`` uint8 image the colours come from.
        depth_m: ``(H, W)`` metres registered to it (0 / NaN invalid).
        camera: back-projects the pixels into its output frame (``world`` with a pose).
        parts: the parts, in the order their points are written (each part's pixels row-major).
        part_names: the part-name table; every ``CloudPart.part`` must be in it.

    Raises:
        InputError: a part not in ``part_names``, or shapes that differ.
    """
    names = tuple(part_names)
    ids = {n: i for i, n in enumerate(names)}
    z = np.asarray(depth_m, np.float64)
    img = np.asarray(rgb)
    if img.shape[:2] != z.shape:
        raise InputError(f"cloud: image {img.shape[:2]} and depth {z.shape} differ in shape", "register them")
    chunks = []
    for p in parts:
        if p.part not in ids:
            raise InputError(f"cloud: part {p.part!r} is not in the part table {list(names)}", "add it to part_names")
        if p.mask.shape != z.shape or p.scores.shape != z.shape:
            raise InputError(
                f"cloud: part {p.part!r} of object {p.object}: mask {p.mask.shape} / scores {p.scores.shape}, "
                f"depth {z.shape}",
                "give full-image masks and score maps",
            )
        xyz, rc = camera.world_points(z, np.asarray(p.mask, bool))
        col = img[rc[:, 0], rc[:, 1]]
        chunks.append(labelled_points(xyz, col, p.object, ids[p.part], np.asarray(p.scores)[rc[:, 0], rc[:, 1]]))
    points = np.concatenate(chunks) if chunks else np.zeros(0, POINT_DTYPE)
    return PartCloud(points, names, camera.output_frame)
