"""Trials: perceive (affcorrs | affcorrs-memory | whole-object | oracle), execute the skills on the Panda, judge.

One trial = one seeded scene (:func:`affcorrs.sim.worlds.sample_scene`), one rendered RGB-D
view, one :class:`affcorrs.scenes.SceneResult` from the method, the accepted objects executed
in its order, and the paper's success rule (:func:`judge`).  The three methods differ only in
the masks the same skills act on:

- ``affcorrs``: :func:`affcorrs.scenes.transfer_scene` (instances, per-object transfer from the
  rendered support, distractor rejection, order);
- ``affcorrs-memory``: the same scene step in memory mode (:func:`affcorrs.scenes.scene_transfer`):
  each object retrieves its own top-K supports from the simulated memory
  (:mod:`affcorrs.sim.memory`: rendered tools, containers and negatives, never a trial's own
  objects), their score maps fused, the memory's k-NN vote recorded;
- ``whole-object``: every instance of :func:`affcorrs.scenes.find_instances` accepted, its part
  mask the whole instance mask;
- ``oracle``: the ground-truth part masks (the segmentation of the part's link) of the objects
  that have the affordance; the others rejected.  The skills' own ceiling.

Executors.  Grasp: the TCP is teleported 15 cm above the grasp point (top grasp across the
axis, fingers open), descends (simulated) to ``max(z - 5 mm, 12 mm)``, closes with 40 N per
finger, lifts 18 cm; the object is *used* when it is then 8 cm or more above where it lay and
touches a finger.  It is then put away (off the table, out of view).  Contain: the gripper,
holding a 1.5 cm ball (a fixed constraint; no finger-ball collisions), is placed at the
contain point and opens; the object is *used* when the ball comes to rest touching it, not
the table, below its top.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, SkillError
from ..memory import MemorySettings
from ..pipeline import AffCorrs
from ..scenes import (
    Instance,
    ObjectResult,
    PartMatch,
    SceneConfig,
    SceneResult,
    SceneSupport,
    SceneView,
    find_instances,
    fuse_scenes,
    prepare_scene_support,
    scene_transfer,
    transfer_scene,
)
from ..skills.fusion import FusedCloud, FusionConfig
from ..skills.registry import run_skill
from .camera import DEFAULT_CAMERA, Render, SimCamera, trial_cameras
from .memory import MEMORY_PER_KIND, SimMemory, render_alone
from .objects import AFFORDANCE_PART
from .robot import Panda
from .worlds import SceneSpec, SimWorld, add_occluder, sample_scene, support_scene

__all__ = [
    "METHODS",
    "SimContext",
    "TrialResult",
    "execute_contain",
    "execute_grasp",
    "judge",
    "part_iou_3d",
    "perceive",
    "perceive_views",
    "prepare_support",
    "run_trial",
    "sim_memory",
]

METHODS = ("affcorrs", "affcorrs-memory", "whole-object", "oracle")
#: the simulator's default object rule (``affcorrs sim --object-rule``): ``shape`` for every part,
#: and for contain also the region's concavity, which rejects a ball's or a box's top taken for a
#: container's inside (chosen on the development seeds 1 and 2; docs/simulator.md)
SIM_OBJECT_RULE = "shape,contain=shape+concave"
#: the methods that run the AffCorrs model
MODEL_METHODS = ("affcorrs", "affcorrs-memory")
BALL_RADIUS = 0.015
_LIFT_OK = 0.08
_PUT_AWAY = (-0.6, 0.8)


# --------------------------------------------------------------------------- the success rule


def judge(targets: set[int], used: set[int], distractors: set[int], touched: set[int]) -> tuple[bool, list[str]]:
    """The paper's rule: success iff every corresponding object is used and no distractor touched.

    Args:
        targets: bodies that correspond to the query (have the affordance).
        used: bodies whose affordance was used (lifted and held; the ball at rest inside).
        distractors: bodies that do not correspond.
        touched: bodies the robot (or its ball) acted on or came into contact with.

    Returns:
        (success, reasons of the failure; empty on success).
    """
    reasons = [f"object {b} (corresponding) not used" for b in sorted(targets - used)]
    reasons += [f"object {b} (distractor) touched" for b in sorted(distractors & (touched | used))]
    return not reasons, reasons


# --------------------------------------------------------------------------- context


@dataclass
class SimContext:
    """What trials share: the world, the camera, and (for ``affcorrs``) the model and supports."""

    world: SimWorld
    camera: SimCamera = DEFAULT_CAMERA
    model: AffCorrs | None = None
    supports: dict[str, SceneSupport] = field(default_factory=dict)
    support_renders: dict[str, tuple[Render, np.ndarray]] = field(default_factory=dict)
    scene_config: SceneConfig = field(default_factory=SceneConfig)  # of affcorrs' transfer_scene
    memory_dir: str | None = None  # affcorrs-memory: the library's folder (None: a temporary one)
    memory_per_kind: int = MEMORY_PER_KIND
    memory_settings: MemorySettings = field(default_factory=MemorySettings.scene)  # of affcorrs-memory
    memory: SimMemory | None = None  # built on the first affcorrs-memory trial
    views: int = 1  # cameras per trial (trial_cameras): the first is ``camera``, the others seeded
    fusion: FusionConfig = field(default_factory=FusionConfig)  # of several views (fuse_scenes)

    @classmethod
    def create(
        cls,
        model: AffCorrs | None = None,
        camera: SimCamera = DEFAULT_CAMERA,
        scene_config: SceneConfig | None = None,
        memory_dir: str | None = None,
        memory_per_kind: int = MEMORY_PER_KIND,
        memory_settings: MemorySettings | None = None,
        views: int = 1,
        fusion: FusionConfig | None = None,
    ) -> SimContext:
        return cls(
            SimWorld.create(),
            camera,
            model,
            scene_config=scene_config or SceneConfig(),
            memory_dir=memory_dir,
            memory_per_kind=memory_per_kind,
            memory_settings=memory_settings or MemorySettings.scene(),
            views=views,
            fusion=fusion or FusionConfig(),
        )

    def the_model(self) -> AffCorrs:
        """The model the AffCorrs methods run (ConfigError when the context was made without one)."""
        if self.model is None:
            raise ConfigError(
                "this simulator context has no model: the affcorrs methods need one",
                "create it with SimContext.create(model=AffCorrs.from_pretrained(...))",
            )
        return self.model

    def close(self) -> None:
        if self.memory is not None:
            self.memory.close()
            self.memory = None
        self.world.close()


def render_support(ctx: SimContext, skill: str) -> tuple[Render, np.ndarray, tuple[int, int, int, int]]:
    """The support of ``skill`` rendered with the trial camera: render, part mask, crop box."""
    if skill not in ctx.support_renders:
        ctx.support_renders[skill] = render_alone(ctx.world, ctx.camera, support_scene(skill), AFFORDANCE_PART[skill])
    return ctx.support_renders[skill]


def sim_memory(ctx: SimContext) -> SimMemory:
    """The simulated memory (built on first use, cached on the context; it renders its entries
    in the world, so before a trial's scene)."""
    if ctx.memory is None:
        ctx.memory = SimMemory.build(
            ctx.world, ctx.camera, ctx.the_model(), ctx.memory_dir, ctx.memory_per_kind, ctx.memory_settings
        )
    return ctx.memory


def prepare_support(ctx: SimContext, skill: str) -> SceneSupport:
    """The prepared scene support (cached on the context): the support object's crop, its
    part mask from the segmentation of the annotated link, its depth."""
    if skill not in ctx.supports:
        r, mask, (r0, c0, r1, c1) = render_support(ctx, skill)
        ctx.supports[skill] = prepare_scene_support(
            ctx.the_model(),
            np.ascontiguousarray(r.rgb[r0:r1, c0:c1]),
            {skill: mask[r0:r1, c0:c1]},
            depth=np.ascontiguousarray(r.depth[r0:r1, c0:c1]).astype(np.float32),
        )
    return ctx.supports[skill]


# --------------------------------------------------------------------------- perception


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.nonzero(mask)
    return int(rows.min()), int(cols.min()), int(rows.max()) + 1, int(cols.max()) + 1


def _skill_part(skill: str, name: str, mask: np.ndarray, depth: np.ndarray, cam) -> PartMatch:
    pm = PartMatch(mask, np.zeros((1, 1), np.float32), 1.0, 0.0, True, None, skill)
    try:
        pm.skill_output = run_skill(skill, mask, depth, cam, part=name).to_dict()
    except SkillError as exc:
        pm.skill_error = exc.message
    return pm


def _order(objects: list[ObjectResult]) -> None:
    acc = sorted((o for o in objects if o.accepted), key=lambda o: -(o.instance.height or 0.0))
    for k, o in enumerate(acc, start=1):
        o.order = k


def perceive(
    ctx: SimContext, method: str, skill: str, render: Render, scene_world: SimWorld, camera: SimCamera | None = None
) -> SceneResult:
    """The method's scene result on a view rendered by ``camera`` (default the context's): the same
    skills, different masks."""
    cam = (camera or ctx.camera).skills_camera()
    depth = render.depth
    if method == "affcorrs":
        return transfer_scene(
            ctx.the_model(),
            prepare_support(ctx, skill),
            render.rgb,
            depth.astype(np.float32),
            cam,
            skills={skill: skill},
            config=ctx.scene_config,
        )
    if method == "affcorrs-memory":
        sm = sim_memory(ctx)
        mem, dmem, _ = sm.for_scene(o.spec for o in scene_world.objects)
        return transfer_scene(
            ctx.the_model(),
            None,
            render.rgb,
            depth.astype(np.float32),
            cam,
            skills={skill: skill},
            config=ctx.scene_config,
            object_transfer=scene_transfer(mem, [skill], sm.settings, dmem),
            parts=[skill],
        )
    t0 = time.perf_counter()
    objects: list[ObjectResult] = []
    if method == "whole-object":
        instances, fg, plane = find_instances(render.rgb, depth, cam)
        for inst in instances:
            objects.append(ObjectResult(inst, {skill: _skill_part(skill, skill, inst.mask, depth, cam)}, True, None))
    elif method == "oracle":
        fg = render.body >= 0
        fg &= ~np.isin(render.body, [scene_world.table])
        plane = None
        W, px = cam.world_points(depth)
        zmap = np.zeros(depth.shape)
        zmap[px[:, 0], px[:, 1]] = W[:, 2]
        for i, (o, _pl) in enumerate(zip(scene_world.objects, scene_world.placed)):
            whole = render.mask(o.body)
            if not whole.any():
                continue
            inst = Instance(i, whole, _bbox(whole), float(np.quantile(zmap[whole], 0.95)), "oracle")
            if skill in o.spec.affordances:
                part = render.mask(o.body, o.link_of(AFFORDANCE_PART[skill]))
                objects.append(ObjectResult(inst, {skill: _skill_part(skill, skill, part, depth, cam)}, True, None))
            else:
                objects.append(ObjectResult(inst, {}, False, f"oracle: a {o.spec.kind} has no {skill} part"))
    else:
        raise ValueError(f"unknown method {method!r}; the methods are {list(METHODS)}")
    _order(objects)
    return SceneResult(objects, plane, fg, {"instances": 0.0, "transfer": time.perf_counter() - t0, "skills": 0.0})


def perceive_views(
    ctx: SimContext, method: str, skill: str, renders: list[Render], cameras: list[SimCamera], scene_world: SimWorld
) -> tuple[SceneResult, list[SceneResult], FusedCloud]:
    """The method on every view, and the views fused (:func:`affcorrs.scenes.fuse_scenes`).

    Returns:
        The scene the robot acts on (one view: that view's scene step, unchanged; several: the fused
        one), each view's scene step, and the fused cloud (of one view too, for the 3D part IoU).
    """
    scenes = [perceive(ctx, method, skill, r, scene_world, c) for r, c in zip(renders, cameras)]
    views = [
        SceneView(sc, r.depth, c.skills_camera(), f"camera {k}")
        for k, (sc, r, c) in enumerate(zip(scenes, renders, cameras), start=1)
    ]
    fused = fuse_scenes(views, {skill: skill}, ctx.fusion)
    assert fused.fused is not None  # fuse_scenes always returns its cloud
    return (scenes[0] if len(scenes) == 1 else fused), scenes, fused.fused


def part_iou_3d(cloud: FusedCloud, renders: list[Render], world: SimWorld, skill: str) -> float:
    """The 3D IoU of the fused cloud's ``skill`` part voxels (of the accepted objects) against the
    simulator's labels: a voxel is of the part when at least half of its points show the part's link
    of a corresponding object in their view's segmentation.  Every scene has such a part, so a
    cloud holding none of it and predicting none scores 0 (an occluded part no view sees)."""
    part = AFFORDANCE_PART[skill]
    links = {(o.body, o.link_of(part)) for o in world.objects if skill in o.spec.affordances}
    m = len(cloud.points)
    hits, total = np.zeros(m), np.zeros(m)
    for r, (px, vox) in zip(renders, cloud.view_points):
        b, li = r.body[px[:, 0], px[:, 1]], r.link[px[:, 0], px[:, 1]]
        on = np.zeros(len(px), bool)
        for body, link in links:
            on |= (b == body) & (li == (-1 if link is None else link))
        hits += np.bincount(vox, on.astype(np.float64), minlength=m)
        total += np.bincount(vox, minlength=m)
    gt = hits >= 0.5 * np.maximum(total, 1)
    gt &= total > 0
    pred = cloud.part_voxels(skill)
    union = int((gt | pred).sum())
    return 0.0 if union == 0 else float((gt & pred).sum() / union)


def _fused_bodies(cloud: FusedCloud, renders: list[Render]) -> dict[int, np.ndarray]:
    """Fused object id -> the segmentation's bodies under its points in every view."""
    return {
        fo.id: np.concatenate(
            [
                r.body[px[:, 0], px[:, 1]]
                for r, px in ((r, cloud.object_pixels(v, fo.id)) for v, r in enumerate(renders))
            ]
        )
        for fo in cloud.objects
    }


def instance_body(render: Render, mask: np.ndarray, bodies: list[int]) -> tuple[int | None, float]:
    """The object body most of an instance's pixels show, and the fraction it covers."""
    return _majority_body(render.body[mask], bodies)


def _majority_body(b: np.ndarray, bodies: list[int]) -> tuple[int | None, float]:
    """The body of ``bodies`` most of the segmentation values ``b`` show, and the fraction it covers."""
    if b.size == 0:
        return None, 0.0
    vals, counts = np.unique(b[np.isin(b, bodies)], return_counts=True)
    if vals.size == 0:
        return None, 0.0
    k = int(np.argmax(counts))
    return int(vals[k]), float(counts[k] / b.size)


def verdict(
    targets: set[int], distractors: set[int], used: set[int], attempted: set[int], mon: _Monitor
) -> tuple[bool, list[str]]:
    """:func:`judge` on what a trial did: a distractor counts as touched when the robot acted
    on it (attempted), or when the robot or the ball came into contact with it (``mon``)."""
    return judge(targets, used, distractors, attempted | mon.robot_contacts | mon.ball_contacts)


# --------------------------------------------------------------------------- execution


class _Monitor:
    """Records every object body the robot (or the ball) touches."""

    def __init__(self, p, cid: int, robot: int, bodies: list[int]) -> None:
        self.p, self.cid, self.robot, self.bodies = p, cid, robot, set(bodies)
        self.ball: int | None = None
        self.robot_contacts: set[int] = set()
        self.ball_contacts: set[int] = set()
        self._n = 0

    def __call__(self) -> None:
        self._n += 1
        if self._n % 2:
            return
        for c in self.p.getContactPoints(bodyA=self.robot, physicsClientId=self.cid):
            if c[2] in self.bodies:
                self.robot_contacts.add(int(c[2]))
        if self.ball is not None:
            for c in self.p.getContactPoints(bodyA=self.ball, physicsClientId=self.cid):
                if c[2] in self.bodies:
                    self.ball_contacts.add(int(c[2]))


def _held(p, cid, robot, bodies, z0: dict[int, float]) -> int | None:
    for b in bodies:
        z = p.getBasePositionAndOrientation(b, physicsClientId=cid)[0][2]
        if z - z0[b] < _LIFT_OK:
            continue
        fingers = {c[3] for c in p.getContactPoints(bodyA=robot, bodyB=b, physicsClientId=cid)}
        if fingers & {9, 10}:
            return b
    return None


def execute_grasp(world: SimWorld, robot, grasp: dict, bodies: list[int]) -> dict:
    import pybullet as p  # pybullet: optional (the sim extra)

    cid = world.cid
    x, y, z = grasp["position"]
    yaw = float(grasp["axis_yaw"])
    zt = max(z - 0.005, 0.012)
    z0 = {b: p.getBasePositionAndOrientation(b, physicsClientId=cid)[0][2] for b in bodies}
    pre = (x, y, zt + 0.15)
    err = robot.teleport(pre, yaw, 0.04)
    robot.step(10)
    e_down = robot.move_linear(pre, (x, y, zt), yaw, speed=0.3)
    robot.gripper(0.0, steps=90, force=40.0)
    closed = robot.finger_opening()
    robot.move_linear((x, y, zt), (x, y, zt + 0.18), yaw, speed=0.25)
    robot.step(60)
    held = _held(p, cid, robot.body, bodies, z0)
    out = {
        "tcp_target": [x, y, zt],
        "yaw": yaw,
        "reach_error_m": round(max(err, e_down), 4),
        "finger_opening_after_close_m": round(closed, 4),
        "held_body": held,
    }
    if held is not None:  # put it away: used
        k = len(world.__dict__.setdefault("_put_away", []))
        world._put_away.append(held)
        p.resetBasePositionAndOrientation(
            held, [_PUT_AWAY[0], _PUT_AWAY[1] + 0.25 * k, 0.1], [0, 0, 0, 1], physicsClientId=cid
        )
        p.resetBaseVelocity(held, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
    robot.gripper(0.04, steps=20)
    robot.park()
    robot.step(30)
    return out


def _ball_inside(p, cid, ball: int, table: int, bodies: list[int]) -> int | None:
    pos = p.getBasePositionAndOrientation(ball, physicsClientId=cid)[0]
    touching = {int(c[2]) for c in p.getContactPoints(bodyA=ball, physicsClientId=cid)}
    if table in touching:
        return None
    for b in bodies:
        if b not in touching:
            continue
        top = max(
            p.getAABB(b, li, physicsClientId=cid)[1][2] for li in range(-1, p.getNumJoints(b, physicsClientId=cid))
        )
        if pos[2] < top:
            return b
    return None


def execute_contain(world: SimWorld, robot, contain: dict, bodies: list[int], monitor: _Monitor) -> dict:
    import pybullet as p  # pybullet: optional (the sim extra)

    cid = world.cid
    pos = [float(v) for v in contain["position"]]
    err = robot.teleport(pos, 0.0, 0.02)
    col = p.createCollisionShape(p.GEOM_SPHERE, radius=BALL_RADIUS, physicsClientId=cid)
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=BALL_RADIUS, rgbaColor=[0.95, 0.95, 0.1, 1], physicsClientId=cid)
    ball = p.createMultiBody(0.02, col, vis, robot.tcp().tolist(), physicsClientId=cid)
    p.changeDynamics(
        ball,
        -1,
        restitution=0.1,
        lateralFriction=0.8,
        rollingFriction=0.002,
        spinningFriction=0.002,
        physicsClientId=cid,
    )
    for j in range(-1, 12):
        p.setCollisionFilterPair(robot.body, ball, j, -1, 0, physicsClientId=cid)
    cons = p.createConstraint(
        robot.body, 11, ball, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=cid
    )
    robot.step(10)
    monitor.ball = ball
    p.removeConstraint(cons, physicsClientId=cid)
    robot.gripper(0.04, steps=20)
    rest = 0
    for _ in range(480):  # at most 2 s to come to rest
        robot.step(1)
        v = np.linalg.norm(p.getBaseVelocity(ball, physicsClientId=cid)[0])
        rest = rest + 1 if v < 0.01 else 0
        if rest >= 24:
            break
    inside = _ball_inside(p, cid, ball, world.table, bodies)
    bpos = p.getBasePositionAndOrientation(ball, physicsClientId=cid)[0]
    robot.park()
    robot.step(5)
    return {
        "release": pos,
        "reach_error_m": round(err, 4),
        "ball_rest": [round(float(v), 4) for v in bpos],
        "ball_at_rest": rest >= 24,
        "ball_inside_body": inside,
        "ball": ball,
    }


# --------------------------------------------------------------------------- one trial


@dataclass
class TrialResult:
    record: dict
    before: Render
    after: Render
    scene: SceneResult


def run_trial(ctx: SimContext, skill: str, setting: str, method: str, seed: int, trial: int) -> TrialResult:
    """Sample, render, perceive, execute and judge one trial (deterministic in its arguments)."""
    import pybullet as p  # pybullet: optional (the sim extra)

    t0 = time.perf_counter()
    if method == "affcorrs":
        prepare_support(ctx, skill)  # renders the support in the world, so before the scene
    elif method == "affcorrs-memory":
        sim_memory(ctx)  # renders the memory's entries in the world, so before the scene
    spec: SceneSpec = sample_scene(skill, setting, seed, trial)
    world = ctx.world
    world.reset(spec)
    world.__dict__["_put_away"] = []
    robot = Panda(world.cid)
    cameras = trial_cameras(ctx.views, spec.seed, ctx.camera)
    if setting == "occluded":
        tgt = next(o for o in world.objects if skill in o.spec.affordances)
        add_occluder(world, cameras[0].eye, tgt, AFFORDANCE_PART[skill])
    renders = [c.render(world.cid, spec.light) for c in cameras]
    before = renders[0]
    t1 = time.perf_counter()
    scene, _, cloud = perceive_views(ctx, method, skill, renders, cameras, world)
    t2 = time.perf_counter()
    bodies = [o.body for o in world.objects]
    targets = {o.body for o in world.objects if skill in o.spec.affordances}
    distractors = set(bodies) - targets
    seen = bodies if world.occluder is None else [*bodies, world.occluder]
    if world.occluder is not None:  # acting on the occluder fails the trial, as on a distractor
        distractors.add(world.occluder)
    fused_b = _fused_bodies(scene.fused, renders) if scene.fused is not None else {}
    mon = _Monitor(p, world.cid, robot.body, bodies)
    robot.monitor = mon
    used: set[int] = set()
    attempted: set[int] = set()
    objects = []
    for o in scene.objects:
        body, purity = (
            _majority_body(fused_b[o.instance.id], seen)
            if scene.fused is not None
            else instance_body(before, o.instance.mask, seen)
        )
        d = o.to_dict()
        d["body"], d["body_fraction"] = body, round(purity, 3)
        bo = world.by_body(body) if body is not None else None
        d["object_kind"] = bo[0].spec.kind if bo else None
        d["object_role"] = bo[1].role if bo else None
        d["execution"] = None
        objects.append((o, d, body))
    for o, d, body in sorted((t for t in objects if t[0].accepted), key=lambda t: t[0].order):
        pm = o.parts.get(skill)
        if pm is None or pm.skill_output is None:
            continue
        if body is not None:
            attempted.add(body)
        if skill == "grasp":
            ex = execute_grasp(world, robot, pm.skill_output, [b for b in bodies if b not in used])
            if ex["held_body"] is not None:
                used.add(ex["held_body"])
        else:
            ex = execute_contain(world, robot, pm.skill_output, bodies, mon)
            if ex["ball_inside_body"] is not None:
                used.add(ex["ball_inside_body"])
        d["execution"] = ex
    robot.monitor = None
    robot.park()
    after = ctx.camera.render(world.cid, spec.light)
    success, reasons = verdict(targets, distractors, used, attempted, mon)
    modes = failure_modes(skill, targets, distractors, used, attempted, mon, objects)
    t3 = time.perf_counter()
    by_body = {o.body: (o, pl) for o, pl in zip(world.objects, world.placed)}
    record = {
        "skill": skill,
        "setting": setting,
        "method": method,
        "seed": seed,
        "trial": trial,
        "scene": spec.to_dict(),
        "bodies": {str(b): {"kind": by_body[b][0].spec.kind, "role": by_body[b][1].role} for b in bodies},
        "objects": [d for _, d, _ in objects],
        "accepted": [d["body"] for o, d, _ in objects if o.accepted],
        "rejected": [d["body"] for o, d, _ in objects if not o.accepted],
        "order": [d["body"] for o, d, _ in sorted((t for t in objects if t[0].accepted), key=lambda t: t[0].order)],
        "memory": None if method != "affcorrs-memory" else memory_record(ctx, world, objects, skill),
        "views": len(cameras),
        "cameras": [c.intrinsics() for c in cameras[1:]],
        "occluder": world.occluder,
        "part_iou_3d": part_iou_3d(cloud, renders, world, skill),
        "fusion": cloud.summary(),
        "outcome": {
            "success": success,
            "why": reasons or ["every corresponding object used, no distractor touched"],
            "targets": sorted(targets),
            "distractors": sorted(distractors),
            "used": sorted(used),
            "attempted": sorted(attempted),
            "robot_contacts": sorted(mon.robot_contacts),
            "ball_contacts": sorted(mon.ball_contacts),
            "failure_modes": modes,
        },
        "seconds": {
            "scene_and_render": round(t1 - t0, 3),
            "perception": round(t2 - t1, 3),
            "execution": round(t3 - t2, 3),
            "total": round(t3 - t0, 3),
        },
    }
    return TrialResult(record, before, after, scene)


def memory_record(ctx: SimContext, world: SimWorld, objects: list, skill: str) -> dict:
    """What an ``affcorrs-memory`` trial records about its memory: the settings, the entries
    dropped as equal to one of the scene's objects (none by the seed rule), and the supports
    that took part (per object in its part's ``supports``; here the union, with the objects)."""
    sm = sim_memory(ctx)
    _, _, dropped = sm.for_scene(o.spec for o in world.objects)
    used: dict[str, list] = {}
    for o, _d, body in objects:
        part = o.parts.get(skill)
        for f in (part.supports if part is not None else None) or ():  # FusedSupport records
            used.setdefault(f.entry, []).append(body)
    return {
        "entries": len(sm.objects),
        **sm.settings.to_dict(),
        "excluded_as_trial_objects": dropped,
        "supports_used": {k: used[k] for k in sorted(used)},
    }


def failure_modes(skill, targets, distractors, used, attempted, mon, objects) -> list[str]:
    """Why a trial failed, one code per object at fault (counted in the report)."""
    modes = []
    found = {}
    for o, d, body in objects:
        if body is not None:
            found.setdefault(body, []).append((o, d))
    for t in sorted(targets - used):
        insts = found.get(t, [])
        if not insts:
            modes.append("target not segmented as an instance")
        elif not any(o.accepted for o, _ in insts):
            lm = [o.parts[skill].likely_match for o, _ in insts if skill in o.parts]
            modes.append("target rejected (object-level test)" if any(lm) else "target rejected (no likely match)")
        elif not any(o.accepted and o.parts.get(skill) is not None and o.parts[skill].skill_output for o, _ in insts):
            modes.append("target's skill could not act (skill error)")
        elif t in attempted:
            modes.append(
                "grasp executed, object not lifted/held" if skill == "grasp" else "ball released, not at rest inside"
            )
        else:
            modes.append("target's instance merged with another object")
    for b in sorted(distractors):
        if b in attempted:
            modes.append("distractor accepted and acted on")
        elif b in mon.robot_contacts or b in mon.ball_contacts or b in used:
            modes.append("distractor contacted during execution")
    return modes
