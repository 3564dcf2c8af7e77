"""``skills.png``: the scene with instance outlines, part overlays, grasp axes and contain points."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage

from ..camera import Camera
from ..viz import overlay

__all__ = ["draw_skills"]

_ACCEPTED = (255, 255, 255)
_REJECTED = (150, 150, 150)
_AXIS = (255, 255, 0)
_CLOSE = (0, 255, 0)
_CONTAIN = (0, 255, 255)


def _outline(img: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int], dashed: bool) -> None:
    edge = mask & ~ndimage.binary_erosion(mask, iterations=2, border_value=1)
    if dashed:
        r, c = np.nonzero(edge)
        keep = ((r + c) // 6) % 2 == 0
        edge = np.zeros_like(mask)
        edge[r[keep], c[keep]] = True
    img[edge] = colour


def _px(camera: Camera, p: np.ndarray) -> tuple[int, int] | None:
    uv = camera.project(np.asarray(p, np.float64)[None])[0]
    if not np.isfinite(uv).all() or np.abs(uv).max() > 1e5:
        return None
    return int(round(uv[0])), int(round(uv[1]))


def draw_skills(image: np.ndarray, scene, camera: Camera | None) -> np.ndarray:
    """Draw a :class:`affcorrs.scenes.SceneResult` on its ``(H, W, 3)`` uint8 scene image.

    Accepted objects: white outline, part overlays (:func:`affcorrs.viz.overlay`), the
    execution order as ``#k``; grasps: the grasp axis as a yellow line through the grasp
    point (the part's length along it) and the closing direction as a green line (the
    gripper width); contain points: a cyan cross at the release point and a line down to the
    region's top.  Rejected objects: grey dashed outline and ``x``.

    Returns:
        ``(H, W, 3)`` uint8.
    """
    out = overlay(np.asarray(image, np.uint8), scene.part_masks(), alpha=0.45)
    for o in scene.objects:
        _outline(out, o.instance.mask, _ACCEPTED if o.accepted else _REJECTED, dashed=not o.accepted)
    for o in scene.objects:
        r0, c0 = o.instance.bbox[0], o.instance.bbox[1]
        label = f"#{o.order}" if o.accepted else "x"
        cv2.putText(out, label, (c0, max(12, r0 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(
            out,
            label,
            (c0, max(12, r0 - 4)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            _ACCEPTED if o.accepted else _REJECTED,
            1,
            cv2.LINE_AA,
        )
        if camera is None:
            continue
        for p in o.parts.values():
            s = p.skill_output
            if not s:
                continue
            pos = np.asarray(s["position"])
            if s["skill"] == "grasp":
                yaw = s["axis_yaw"]
                a = np.array([math.cos(yaw), math.sin(yaw), 0.0])
                b = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
                half = max(s.get("length", 0.0) / 2, 0.02)
                end0, end1 = _px(camera, pos - half * a), _px(camera, pos + half * a)
                close0 = _px(camera, pos - max(s["width"], 0.01) / 2 * b)
                close1 = _px(camera, pos + max(s["width"], 0.01) / 2 * b)
                if end0 is not None and end1 is not None:
                    cv2.line(out, end0, end1, (0, 0, 0), 4, cv2.LINE_AA)
                    cv2.line(out, end0, end1, _AXIS, 2, cv2.LINE_AA)
                if close0 is not None and close1 is not None:
                    cv2.line(out, close0, close1, _CLOSE, 2, cv2.LINE_AA)
                c = _px(camera, pos)
                if c is not None:
                    cv2.circle(out, c, 3, _AXIS, -1, cv2.LINE_AA)
            else:
                c, top = _px(camera, pos), _px(camera, np.array([pos[0], pos[1], s.get("top", pos[2])]))
                if c is not None:
                    if top is not None:
                        cv2.line(out, c, top, _CONTAIN, 1, cv2.LINE_AA)
                    cv2.drawMarker(out, c, (0, 0, 0), cv2.MARKER_CROSS, 16, 4, cv2.LINE_AA)
                    cv2.drawMarker(out, c, _CONTAIN, cv2.MARKER_CROSS, 14, 2, cv2.LINE_AA)
                    cv2.circle(out, c, 7, _CONTAIN, 1, cv2.LINE_AA)
    return out
