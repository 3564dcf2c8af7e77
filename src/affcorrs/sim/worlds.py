"""Seeded scenes: which objects, where, which table; and the PyBullet world that holds them.

A :class:`SceneSpec` is pure data drawn from one ``numpy`` generator: the same seed gives the
same objects (kinds, sizes, colours), poses and table.  Objects are placed by rejection
sampling inside the workspace so that their XY bounding rectangles, grown by
``gap`` on every side, do not intersect (no two objects touch).

- single: one corresponding object, of the support's class (``intra``, half the trials)
  or of another class with the same affordance (``inter``);
- multiple: 2-3 corresponding objects (any class with the affordance) and 1-2 distractors
  (objects without it: boxes, balls, plates, and tools for ``contain``);
- occluded: the scene of ``single`` in the same trial, plus an occluder (:func:`add_occluder`):
  a floating, visual-only board between the first camera and the target's part, which hides the
  part from that camera and leaves it reachable (the robot and the ball pass through it).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from .objects import CONTAINERS, DISTRACTORS, TOOLS, BuiltObject, ObjectSpec, build, footprint, sample_object

__all__ = [
    "Placed",
    "SceneSpec",
    "SimWorld",
    "SUPPORT_CLASS",
    "WORKSPACE",
    "add_occluder",
    "rects_touch",
    "sample_scene",
    "scene_rng",
    "support_scene",
]

#: the support object of each skill (paper: a screwdriver's grasp area, a mug's containment area)
SUPPORT_CLASS = {"grasp": "screwdriver", "contain": "mug"}
#: workspace on the table (world metres): x from, x to, y from, y to; the Panda's base is at the origin
WORKSPACE = (0.33, 0.67, -0.24, 0.24)
_SKILLS = ("grasp", "contain")
_SETTINGS = ("single", "multiple")
#: every setting: the two drawn ones, and ``occluded`` (single's scene with an occluder)
SETTINGS = (*_SETTINGS, "occluded")
#: height (world z, metres) of the occluder's board: above any object and below the pre-grasp pose
OCCLUDER_HEIGHT = 0.3


@dataclass
class Placed:
    spec: ObjectSpec
    xy: tuple[float, float]
    yaw: float
    role: str  # "target" (has the queried affordance) or "distractor"

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.spec.to_dict(),
            "xy": [round(self.xy[0], 4), round(self.xy[1], 4)],
            "yaw": round(self.yaw, 4),
            "role": self.role,
        }


@dataclass
class SceneSpec:
    skill: str
    setting: str
    seed: list[int]
    objects: list[Placed]
    table_rgb: tuple
    table_texture_seed: int
    relation: str | None = None  # single: "intra" / "inter"
    light: tuple = (0.3, -0.4, 1.0)

    def to_dict(self) -> dict[str, Any]:
        return {
            "skill": self.skill,
            "setting": self.setting,
            "seed": self.seed,
            "relation": self.relation,
            "table_rgb": [round(float(c), 3) for c in self.table_rgb],
            "table_texture_seed": self.table_texture_seed,
            "light": [round(float(c), 3) for c in self.light],
            "objects": [o.to_dict() for o in self.objects],
        }


def scene_rng(seed: int, skill: str, setting: str, trial: int) -> tuple[np.random.Generator, list[int]]:
    """The generator of one trial's scene: a function of (seed, skill, setting, trial) only, so
    every method sees the same scene in the same trial (``occluded`` draws ``single``'s)."""
    setting = "single" if setting == "occluded" else setting
    key = [int(seed), _SKILLS.index(skill), _SETTINGS.index(setting), int(trial)]
    return np.random.default_rng(np.random.SeedSequence(key)), key


def _corners(fp: tuple[float, float, float, float], xy, yaw, grow: float) -> np.ndarray:
    """The ``(4, 2)`` corners of footprint ``fp`` (:func:`footprint`) grown by ``grow``, at ``xy``, ``yaw``."""
    x0, x1, y0, y1 = fp
    c = np.array([[x0 - grow, y0 - grow], [x1 + grow, y0 - grow], [x1 + grow, y1 + grow], [x0 - grow, y1 + grow]])
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return c @ R.T + np.asarray(xy)


def rects_touch(a: np.ndarray, b: np.ndarray) -> bool:
    """Do two convex polygons ``(4, 2)`` intersect (separating axis test)?"""
    for poly in (a, b):
        for i in range(len(poly)):
            e = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _place(specs: list[tuple[ObjectSpec, str]], rng: np.random.Generator, gap: float) -> list[Placed] | None:
    xa, xb, ya, yb = WORKSPACE
    placed: list[Placed] = []
    polys: list[np.ndarray] = []
    for spec, role in specs:
        fp = footprint(spec)
        for _ in range(300):
            yaw = float(rng.uniform(-math.pi, math.pi))
            xy = (float(rng.uniform(xa, xb)), float(rng.uniform(ya, yb)))
            poly = _corners(fp, xy, yaw, 0.0)
            if (
                poly[:, 0].min() < xa - 0.03
                or poly[:, 0].max() > xb + 0.03
                or poly[:, 1].min() < ya - 0.03
                or poly[:, 1].max() > yb + 0.03
            ):
                continue
            grown = _corners(fp, xy, yaw, gap / 2)
            if any(rects_touch(grown, q) for q in polys):
                continue
            placed.append(Placed(spec, xy, yaw, role))
            polys.append(grown)
            break
        else:
            return None
    return placed


def sample_scene(skill: str, setting: str, seed: int, trial: int, gap: float = 0.035) -> SceneSpec:
    """The scene of trial ``trial`` of a (skill, setting) cell under ``seed``."""
    if skill not in _SKILLS or setting not in SETTINGS:
        raise ValueError(f"skill must be one of {_SKILLS} and setting one of {SETTINGS}")
    rng, key = scene_rng(seed, skill, setting, trial)
    drawn = "single" if setting == "occluded" else setting
    pool = TOOLS if skill == "grasp" else CONTAINERS
    others = [k for k in pool if k != SUPPORT_CLASS[skill]]
    distractors = DISTRACTORS if skill == "grasp" else DISTRACTORS + TOOLS
    relation = None if drawn != "single" else ("intra" if trial % 2 == 0 else "inter")
    kinds = _draw_kinds(skill, drawn, trial, rng, pool, others, distractors)
    table = tuple(float(c) for c in rng.uniform(0.35, 0.85, 3))
    tex_seed = int(rng.integers(0, 2**31 - 1))
    light = (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), 1.0)
    for redraw in range(_KIND_REDRAWS + 1):
        if redraw:
            # these kinds did not fit the workspace in 50 tries: draw the scene's kinds again from
            # the same generator (only a scene that failed takes this path, so every scene that
            # placed at its first draw is unchanged)
            kinds = _draw_kinds(skill, drawn, trial, rng, pool, others, distractors)
        for _ in range(50):
            specs = [(sample_object(k, rng), role) for k, role in kinds]
            placed = _place(specs, rng, gap)
            if placed is not None:
                return SceneSpec(skill, setting, key, placed, table, tex_seed, relation, light)
    raise RuntimeError(f"could not place the objects of scene {key} without contact")


#: How often :func:`sample_scene` draws a scene's object kinds again when they do not fit.
_KIND_REDRAWS = 10


def _draw_kinds(
    skill: str,
    setting: str,
    trial: int,
    rng: np.random.Generator,
    pool: Sequence[str],
    others: Sequence[str],
    distractors: Sequence[str],
) -> list[tuple[str, str]]:
    """The (kind, role) list of one scene, drawn from ``rng``."""
    if setting == "single":
        relation = "intra" if trial % 2 == 0 else "inter"
        return [(SUPPORT_CLASS[skill] if relation == "intra" else str(rng.choice(others)), "target")]
    n_t, n_d = int(rng.integers(2, 4)), int(rng.integers(1, 3))
    return [(str(rng.choice(pool)), "target") for _ in range(n_t)] + [
        (str(rng.choice(distractors)), "distractor") for _ in range(n_d)
    ]


def support_scene(skill: str) -> SceneSpec:
    """The support scene of a skill: its support class alone, fixed seed, plain table."""
    rng = np.random.default_rng(np.random.SeedSequence([20220901, _SKILLS.index(skill)]))
    spec = sample_object(SUPPORT_CLASS[skill], rng)
    return SceneSpec(
        skill,
        "support",
        [20220901, _SKILLS.index(skill)],
        [Placed(spec, (0.5, 0.02), 0.5, "target")],
        (0.72, 0.68, 0.6),
        7,
        None,
        (0.3, -0.4, 1.0),
    )


def table_texture(rgb: tuple, seed: int, size: int = 128) -> np.ndarray:
    """A wood-like / cloth-like table texture around ``rgb`` (``(size, size, 3)`` uint8)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    kind = rng.integers(0, 3)
    if kind == 0:  # wood grain
        f = rng.uniform(8, 20)
        v = 0.5 + 0.5 * np.sin(2 * math.pi * (f * yy + 0.6 * np.sin(2 * math.pi * rng.uniform(1, 3) * xx)))
    elif kind == 1:  # weave
        f = rng.integers(16, 32)
        v = 0.5 + 0.25 * (np.sin(2 * math.pi * f * xx) + np.sin(2 * math.pi * f * yy))
    else:  # speckle
        v = rng.uniform(0, 1, (size, size))
    v = 0.85 + 0.15 * (v - 0.5) * 2 * rng.uniform(0.3, 1.0)
    img = np.clip(np.asarray(rgb)[None, None, :] * v[..., None], 0, 1)
    return (img * 255).astype(np.uint8)


@dataclass
class SimWorld:
    """One PyBullet client (DIRECT, CPU) holding the table and a scene's objects."""

    cid: int = -1
    table: int = -1
    objects: list[BuiltObject] = field(default_factory=list)
    placed: list[Placed] = field(default_factory=list)
    occluder: int | None = None  # the occluded setting's board (add_occluder)
    _texdir: Any = None

    @classmethod
    def create(cls) -> SimWorld:
        import pybullet as p  # pybullet: optional (the sim extra)

        w = cls(cid=p.connect(p.DIRECT))
        w._texdir = tempfile.TemporaryDirectory(prefix="affcorrs-sim-")
        return w

    def close(self) -> None:
        import pybullet as p  # pybullet: optional (the sim extra)

        if self.cid >= 0:
            p.disconnect(self.cid)
            self.cid = -1
        if self._texdir is not None:
            self._texdir.cleanup()
            self._texdir = None

    def reset(self, scene: SceneSpec, texture: bool = True) -> None:
        """Empty the world and build ``scene`` (table, objects); the objects settle for 0.25 s."""
        import pybullet as p  # pybullet: optional (the sim extra)

        cid = self.cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=1 / 240, numSolverIterations=60, physicsClientId=cid)
        tc = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.7, 0.7, 0.01], physicsClientId=cid)
        tv = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.7, 0.7, 0.01], rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
        self.table = p.createMultiBody(0, tc, tv, [0.5, 0.0, -0.01], physicsClientId=cid)
        p.changeDynamics(self.table, -1, lateralFriction=0.8, restitution=0.05, physicsClientId=cid)
        if texture:
            path = Path(self._texdir.name) / f"table_{scene.table_texture_seed}.png"
            if not path.exists():
                Image.fromarray(table_texture(scene.table_rgb, scene.table_texture_seed)).save(path)
            tex = p.loadTexture(str(path), physicsClientId=cid)
            p.changeVisualShape(self.table, -1, textureUniqueId=tex, physicsClientId=cid)
        else:
            p.changeVisualShape(self.table, -1, rgbaColor=[*scene.table_rgb, 1], physicsClientId=cid)
        self.placed = list(scene.objects)
        self.occluder = None
        self.objects = [build(o.spec, o.xy, o.yaw, cid, z=0.001) for o in scene.objects]
        self.step(60)

    def step(self, n: int) -> None:
        import pybullet as p  # pybullet: optional (the sim extra)

        for _ in range(n):
            p.stepSimulation(physicsClientId=self.cid)

    def by_body(self, body: int) -> tuple[BuiltObject, Placed] | None:
        for o, pl in zip(self.objects, self.placed):
            if o.body == body:
                return o, pl
        return None


def add_occluder(world: SimWorld, eye: Sequence[float], obj: BuiltObject, part: str) -> int:
    """A floating, visual-only board at :data:`OCCLUDER_HEIGHT` that hides ``obj``'s part ``part``
    from a camera at ``eye``: the square covering the shadow of the part's bounding box (of its base
    link for a visual-only part, a container's inside liner), cast from ``eye`` onto the board's
    height, grown by 1 cm.  No collision shape, so the part stays reachable.  Returns the board's
    body id (``world.occluder``)."""
    import pybullet as p  # pybullet: optional (the sim extra)

    cid = world.cid
    spec = next(pt for pt in obj.spec.parts if pt.name == part)
    link = obj.link_of(part) if any(sh.collide for sh in spec.shapes) else None
    lo, hi = p.getAABB(obj.body, -1 if link is None else link, physicsClientId=cid)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    e = np.asarray(eye, np.float64)
    t = (e[2] - OCCLUDER_HEIGHT) / (e[2] - corners[:, 2])
    shadow = e[:2] + t[:, None] * (corners[:, :2] - e[:2])
    c = (shadow.min(0) + shadow.max(0)) / 2
    half = float((shadow.max(0) - shadow.min(0)).max()) / 2 + 0.01
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=[half, half, 0.002], rgbaColor=[0.55, 0.55, 0.58, 1], physicsClientId=cid
    )
    world.occluder = p.createMultiBody(0, -1, vis, [float(c[0]), float(c[1]), OCCLUDER_HEIGHT], physicsClientId=cid)
    return world.occluder
