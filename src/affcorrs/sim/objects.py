"""Procedural objects with labelled parts: each part is one link of a PyBullet multi-body.

An :class:`ObjectSpec` is pure data (no PyBullet): a kind (``screwdriver``, ``mug``, ...),
a category (``tool``, ``container``, ``distractor``), the affordances it has and its parts.
Every part is a list of primitive shapes (boxes, cylinders, spheres) in the object frame
(x along the object's long axis, z up, the object's bottom at z = 0) with one colour, so
that the renderer's segmentation buffer (body id, link index) gives each part's pixels:
the ground-truth part masks.  :func:`build` turns a spec into a body on the table.

Which part carries an affordance: ``grasp`` -> the ``handle`` of a tool, ``contain`` -> the
``inside`` of a container (its floor and the inner face of its wall, a visual liner).
Containers are rings of wall boxes (concave bodies from convex pieces) so that a ball can
come to rest inside.  Sizes are chosen for the Panda gripper (an 8 cm opening): handles
are 1.4-3.2 cm across.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "AFFORDANCE_PART",
    "BuiltObject",
    "KINDS",
    "ObjectSpec",
    "Part",
    "Shape",
    "build",
    "footprint",
    "kinds_with",
    "sample_object",
]

#: affordance -> the part (link name) that carries it
AFFORDANCE_PART = {"grasp": "handle", "contain": "inside"}

TOOLS = ("screwdriver", "spatula", "hammer", "knife", "spoon")
CONTAINERS = ("mug", "cup", "bowl")
DISTRACTORS = ("box", "ball", "plate")
KINDS = TOOLS + CONTAINERS + DISTRACTORS


@dataclass
class Shape:
    """A primitive in the object frame: ``kind`` box (``size`` = half extents), cylinder
    (``size`` = (radius, length), axis along local z) or sphere (``size`` = (radius,));
    ``collide`` False = visual only."""

    kind: str
    size: tuple
    pos: tuple = (0.0, 0.0, 0.0)
    rpy: tuple = (0.0, 0.0, 0.0)
    collide: bool = True


@dataclass
class Part:
    name: str
    shapes: list[Shape]
    rgba: tuple
    mass: float


@dataclass
class ObjectSpec:
    """One object: ``kind``, ``category``, ``affordances`` and ``parts`` (the first is the base link)."""

    kind: str
    category: str
    affordances: frozenset
    parts: list[Part]
    params: dict = field(default_factory=dict)

    def part_names(self) -> list[str]:
        return [p.name for p in self.parts]

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "category": self.category,
            "affordances": sorted(self.affordances),
            "parts": self.part_names(),
            "params": {k: round(float(v), 4) for k, v in self.params.items()},
            "colours": {p.name: [round(float(c), 3) for c in p.rgba[:3]] for p in self.parts},
        }


def kinds_with(affordance: str) -> tuple[str, ...]:
    return TOOLS if affordance == "grasp" else CONTAINERS


# --------------------------------------------------------------------------- colours


def _colour(rng: np.random.Generator, sat=(0.45, 0.9), val=(0.45, 0.95)) -> tuple:
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*sat), rng.uniform(*val))
    return (r, g, b, 1.0)


def _metal(rng: np.random.Generator) -> tuple:
    v = rng.uniform(0.55, 0.8)
    return (v, v, v * rng.uniform(0.95, 1.05), 1.0)


def _shade(rgba: tuple, f: float) -> tuple:
    return (rgba[0] * f, rgba[1] * f, rgba[2] * f, 1.0)


# --------------------------------------------------------------------------- tools (long axis along x)

_ALONG_X = (0.0, math.pi / 2, 0.0)  # a cylinder's axis (local z) turned onto x


def _centre_x(parts: list[Part]) -> list[Part]:
    """Shift every shape so that the object's extent along x is centred on 0."""
    lo, hi = [], []
    for p in parts:
        for s in p.shapes:
            half = _half_extent_x(s)
            lo.append(s.pos[0] - half)
            hi.append(s.pos[0] + half)
    dx = -(min(lo) + max(hi)) / 2
    for p in parts:
        p.shapes = [Shape(s.kind, s.size, (s.pos[0] + dx, s.pos[1], s.pos[2]), s.rpy, s.collide) for s in p.shapes]
    return parts


def _half_extent_x(s: Shape) -> float:
    if s.kind == "box":
        c, sn = abs(math.cos(s.rpy[1])), abs(math.sin(s.rpy[1]))
        return s.size[0] * c + s.size[2] * sn
    if s.kind == "cylinder":
        return s.size[1] / 2 if s.rpy == _ALONG_X else s.size[0]
    return s.size[0]


def _handle(rng, r_range, l_range) -> tuple[Part, float, float]:
    r, L = rng.uniform(*r_range), rng.uniform(*l_range)
    return Part("handle", [Shape("cylinder", (r, L), (L / 2, 0.0, r), _ALONG_X)], _colour(rng), 0.05), r, L


def _screwdriver(rng) -> ObjectSpec:
    h, r, L = _handle(rng, (0.012, 0.016), (0.08, 0.11))
    rs, Ls = rng.uniform(0.003, 0.0045), rng.uniform(0.07, 0.11)
    shaft = Part("shaft", [Shape("cylinder", (rs, Ls), (L + Ls / 2, 0.0, r), _ALONG_X)], _metal(rng), 0.02)
    return ObjectSpec(
        "screwdriver",
        "tool",
        frozenset({"grasp"}),
        _centre_x([h, shaft]),
        {"handle_radius": r, "handle_length": L, "shaft_length": Ls},
    )


def _spatula(rng) -> ObjectSpec:
    h, r, L = _handle(rng, (0.010, 0.013), (0.10, 0.14))
    bl, bw, t = rng.uniform(0.07, 0.10), rng.uniform(0.05, 0.08), 0.004
    neck_l = 0.03
    tilt = math.atan2(r - t / 2, neck_l)
    blade = Part(
        "blade",
        [
            Shape(
                "box",
                (neck_l / 2 / math.cos(tilt), 0.006, 0.002),
                (L + neck_l / 2, 0.0, (r + t / 2) / 2),
                (0.0, tilt, 0.0),
            ),
            Shape("box", (bl / 2, bw / 2, t / 2), (L + neck_l + bl / 2, 0.0, t / 2)),
        ],
        _colour(rng) if rng.uniform() < 0.5 else _metal(rng),
        0.03,
    )
    return ObjectSpec(
        "spatula",
        "tool",
        frozenset({"grasp"}),
        _centre_x([h, blade]),
        {"handle_radius": r, "handle_length": L, "blade_length": bl, "blade_width": bw},
    )


def _hammer(rng) -> ObjectSpec:
    r = rng.uniform(0.011, 0.015)
    L = rng.uniform(0.15, 0.20)
    hx, hy, hz = rng.uniform(0.025, 0.035), rng.uniform(0.08, 0.11), rng.uniform(2 * r + 0.002, 2 * r + 0.01)
    h = Part("handle", [Shape("cylinder", (r, L), (L / 2, 0.0, hz / 2), _ALONG_X)], _colour(rng), 0.05)
    head = Part("head", [Shape("box", (hx / 2, hy / 2, hz / 2), (L + hx / 2, 0.0, hz / 2))], _metal(rng), 0.08)
    return ObjectSpec(
        "hammer",
        "tool",
        frozenset({"grasp"}),
        _centre_x([h, head]),
        {"handle_radius": r, "handle_length": L, "head_width": hy},
    )


def _knife(rng) -> ObjectSpec:
    h, r, L = _handle(rng, (0.010, 0.013), (0.09, 0.12))
    bl, bw, t = rng.uniform(0.10, 0.15), rng.uniform(0.018, 0.028), 0.003
    blade = Part("blade", [Shape("box", (bl / 2, bw / 2, t / 2), (L + bl / 2, 0.0, t / 2))], _metal(rng), 0.03)
    return ObjectSpec(
        "knife",
        "tool",
        frozenset({"grasp"}),
        _centre_x([h, blade]),
        {"handle_radius": r, "handle_length": L, "blade_length": bl},
    )


def _spoon(rng) -> ObjectSpec:
    h, r, L = _handle(rng, (0.007, 0.010), (0.10, 0.13))
    rb = rng.uniform(0.02, 0.028)
    scoop = Part(
        "scoop",
        [Shape("cylinder", (rb, 0.01), (L + rb * 0.9, 0.0, 0.005))],
        _colour(rng) if rng.uniform() < 0.5 else _metal(rng),
        0.02,
    )
    return ObjectSpec(
        "spoon",
        "tool",
        frozenset({"grasp"}),
        _centre_x([h, scoop]),
        {"handle_radius": r, "handle_length": L, "scoop_radius": rb},
    )


# --------------------------------------------------------------------------- containers (centred on 0)


def _ring(r_in: float, t: float, h: float, z0: float, n: int, tilt: float = 0.0, collide: bool = True) -> list[Shape]:
    """``n`` wall boxes of thickness ``t`` around radius ``r_in`` (at the bottom), from z0 to z0 + h,
    leaning outwards by ``tilt`` radians."""
    out = []
    slant = h / math.cos(tilt)
    rc = r_in + t / 2 + (h / 2) * math.tan(tilt)
    chord = 2 * math.tan(math.pi / n) * (rc + t / 2) * 1.04
    for i in range(n):
        a = 2 * math.pi * i / n
        out.append(
            Shape(
                "box",
                (t / 2, chord / 2, slant / 2),
                (rc * math.cos(a), rc * math.sin(a), z0 + h / 2),
                (0.0, tilt, a),
                collide,
            )
        )
    return out


def _container(kind: str, rng, r_in, h, tilt, handle: bool) -> ObjectSpec:
    t, f, n = 0.005, 0.008, 14
    col = _colour(rng)
    body = [Shape("cylinder", (r_in + t, f), (0.0, 0.0, f / 2))] + _ring(r_in, t, h - f, f, n, tilt)
    parts = [Part("body", body, col, 0.08)]
    liner = [Shape("cylinder", (r_in - 0.0005, 0.002), (0.0, 0.0, f + 0.001), collide=False)] + _ring(
        r_in - 0.0025, 0.002, h - f - 0.003, f, n, tilt, collide=False
    )
    parts.append(Part("inside", liner, _shade(col, 0.88), 0.002))
    params = {"inner_radius": r_in, "height": h, "tilt": tilt}
    if handle:
        reach, hw, bar = rng.uniform(0.022, 0.03), 0.006, 0.005
        x0 = r_in + t
        zs = (f + 0.25 * (h - f), f + 0.8 * (h - f))
        hshapes = [Shape("box", (reach / 2, hw, bar / 2), (x0 + reach / 2 - 0.002, 0.0, z)) for z in zs]
        hshapes.append(
            Shape("box", (bar / 2, hw, (zs[1] - zs[0]) / 2 + bar / 2), (x0 + reach - 0.002, 0.0, sum(zs) / 2))
        )
        parts.append(Part("handle", hshapes, col, 0.02))
        params["handle_reach"] = reach
    return ObjectSpec(kind, "container", frozenset({"contain"}), parts, params)


def _mug(rng) -> ObjectSpec:
    return _container("mug", rng, rng.uniform(0.030, 0.038), rng.uniform(0.07, 0.10), 0.0, True)


def _cup(rng) -> ObjectSpec:
    return _container("cup", rng, rng.uniform(0.030, 0.040), rng.uniform(0.06, 0.09), rng.uniform(0.0, 0.12), False)


def _bowl(rng) -> ObjectSpec:
    return _container("bowl", rng, rng.uniform(0.040, 0.050), rng.uniform(0.040, 0.055), rng.uniform(0.45, 0.6), False)


# --------------------------------------------------------------------------- distractors


def _box(rng) -> ObjectSpec:
    hx, hy, hz = rng.uniform(0.02, 0.045), rng.uniform(0.02, 0.045), rng.uniform(0.015, 0.04)
    return ObjectSpec(
        "box",
        "distractor",
        frozenset(),
        [Part("body", [Shape("box", (hx, hy, hz), (0, 0, hz))], _colour(rng), 0.1)],
        {"hx": hx, "hy": hy, "hz": hz},
    )


def _ball(rng) -> ObjectSpec:
    r = rng.uniform(0.025, 0.04)
    return ObjectSpec(
        "ball",
        "distractor",
        frozenset(),
        [Part("body", [Shape("sphere", (r,), (0, 0, r))], _colour(rng), 0.05)],
        {"radius": r},
    )


def _plate(rng) -> ObjectSpec:
    r, t = rng.uniform(0.06, 0.085), rng.uniform(0.008, 0.012)
    return ObjectSpec(
        "plate",
        "distractor",
        frozenset(),
        [Part("body", [Shape("cylinder", (r, t), (0, 0, t / 2))], _colour(rng, sat=(0.0, 0.5), val=(0.6, 0.95)), 0.1)],
        {"radius": r, "thickness": t},
    )


_SAMPLERS = {
    "screwdriver": _screwdriver,
    "spatula": _spatula,
    "hammer": _hammer,
    "knife": _knife,
    "spoon": _spoon,
    "mug": _mug,
    "cup": _cup,
    "bowl": _bowl,
    "box": _box,
    "ball": _ball,
    "plate": _plate,
}


def sample_object(kind: str, rng: np.random.Generator) -> ObjectSpec:
    """A random object of ``kind`` (sizes and colours from ``rng``)."""
    if kind not in _SAMPLERS:
        raise ValueError(f"unknown object kind {kind!r}; the kinds are {list(KINDS)}")
    return _SAMPLERS[kind](rng)


def footprint(spec: ObjectSpec) -> tuple[float, float, float, float]:
    """The object's XY bounding rectangle in its own frame: (xmin, xmax, ymin, ymax), metres."""
    xs, ys = [], []
    for p in spec.parts:
        for s in p.shapes:
            if s.kind == "box":
                ca, sa = abs(math.cos(s.rpy[2])), abs(math.sin(s.rpy[2]))
                ex = _half_extent_x(s) * ca + s.size[1] * sa
                ey = _half_extent_x(s) * sa + s.size[1] * ca
            elif s.kind == "cylinder" and s.rpy == _ALONG_X:
                ex, ey = s.size[1] / 2, s.size[0]
            else:
                ex = ey = s.size[0]
            xs += [s.pos[0] - ex, s.pos[0] + ex]
            ys += [s.pos[1] - ey, s.pos[1] + ey]
    return min(xs), max(xs), min(ys), max(ys)


# --------------------------------------------------------------------------- building


@dataclass
class BuiltObject:
    """A spec on the table: ``body`` id, ``links`` link index (-1 = base) -> part name."""

    spec: ObjectSpec
    body: int
    links: dict[int, str]
    xy: tuple[float, float]
    yaw: float

    def link_of(self, part: str) -> int | None:
        for k, v in self.links.items():
            if v == part:
                return k
        return None


def _shape_arrays(p, shapes: list[Shape], centre: np.ndarray, cid: int, visual: bool) -> int:
    if not shapes:
        return -1
    types = {"box": p.GEOM_BOX, "cylinder": p.GEOM_CYLINDER, "sphere": p.GEOM_SPHERE}
    kw: dict[str, list] = {"shapeTypes": [], "radii": [], "halfExtents": [], "lengths": []}
    pos, orn = [], []
    for s in shapes:
        kw["shapeTypes"].append(types[s.kind])
        kw["radii"].append(float(s.size[0]) if s.kind != "box" else 0.0)
        kw["halfExtents"].append([float(v) for v in s.size] if s.kind == "box" else [0.0, 0.0, 0.0])
        kw["lengths"].append(float(s.size[1]) if s.kind == "cylinder" else 0.0)
        pos.append([float(v) for v in np.asarray(s.pos) - centre])
        orn.append(p.getQuaternionFromEuler(s.rpy))
    if visual:
        return p.createVisualShapeArray(
            visualFramePositions=pos, visualFrameOrientations=orn, physicsClientId=cid, **kw
        )
    return p.createCollisionShapeArray(
        collisionFramePositions=pos, collisionFrameOrientations=orn, physicsClientId=cid, **kw
    )


def build(spec: ObjectSpec, xy: tuple[float, float], yaw: float, cid: int, z: float = 0.0) -> BuiltObject:
    """Create ``spec`` as one multi-body (one link per part, fixed joints) at ``xy``, ``yaw``."""
    import pybullet as p  # pybullet: optional (the sim extra)

    centres = []
    for part in spec.parts:
        c = np.mean([s.pos for s in part.shapes], axis=0)
        centres.append(c)
    col = [
        _shape_arrays(p, [s for s in part.shapes if s.collide], c, cid, False) for part, c in zip(spec.parts, centres)
    ]
    vis = [_shape_arrays(p, part.shapes, c, cid, True) for part, c in zip(spec.parts, centres)]
    q = p.getQuaternionFromEuler((0.0, 0.0, yaw))
    R = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
    base = R @ centres[0] + np.array([xy[0], xy[1], z])
    n = len(spec.parts) - 1
    body = p.createMultiBody(
        baseMass=spec.parts[0].mass,
        baseCollisionShapeIndex=col[0],
        baseVisualShapeIndex=vis[0],
        basePosition=base.tolist(),
        baseOrientation=q,
        linkMasses=[pt.mass for pt in spec.parts[1:]],
        linkCollisionShapeIndices=col[1:],
        linkVisualShapeIndices=vis[1:],
        linkPositions=[(c - centres[0]).tolist() for c in centres[1:]],
        linkOrientations=[[0, 0, 0, 1]] * n,
        linkInertialFramePositions=[[0, 0, 0]] * n,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
        linkParentIndices=[0] * n,
        linkJointTypes=[p.JOINT_FIXED] * n,
        linkJointAxis=[[0, 0, 1]] * n,
        physicsClientId=cid,
    )
    links = {-1: spec.parts[0].name}
    for i, part in enumerate(spec.parts):
        li = i - 1
        links[li] = part.name
        p.changeVisualShape(body, li, rgbaColor=list(part.rgba), physicsClientId=cid)
        p.changeDynamics(
            body,
            li,
            lateralFriction=1.0,
            spinningFriction=0.002,
            rollingFriction=0.0005,
            restitution=0.05,
            physicsClientId=cid,
        )
    if spec.kind == "ball":
        p.changeDynamics(body, -1, rollingFriction=0.02, spinningFriction=0.02, physicsClientId=cid)
    return BuiltObject(spec, body, links, (float(xy[0]), float(xy[1])), float(yaw))
