"""Reading a part cloud's PLY back with plyfile (an independent reader of the format)."""

from __future__ import annotations

import io

import numpy as np
from plyfile import PlyData


def read_ply(data: bytes) -> tuple[np.ndarray, dict[int, str], str]:
    """``(vertices, part id -> name, frame_id)`` of a part cloud's PLY, by plyfile."""
    ply = PlyData.read(io.BytesIO(data))
    assert not ply.text and ply.byte_order == "<"
    names, frame = {}, None
    for c in ply.comments:
        words = c.split()
        if words[:1] == ["part"]:
            names[int(words[1])] = words[2]
        elif words[:1] == ["frame_id"]:
            frame = words[1]
    return ply["vertex"].data, names, frame
