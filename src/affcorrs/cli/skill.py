"""``affcorrs skill``: transfer parts to every object of an RGB-D scene and run their skills.

Writes, atomically (nothing on any error): ``skills.json`` (per object: id, bbox, accepted
or rejected with the reason, per part its skill output in metres and radians with its 6-DoF
pose, :class:`affcorrs.skills.pose.Pose`, in ``world`` or the camera's optical frame),
``<part>.png`` (0/255, the part on every accepted object), ``instances.png`` (0 = background,
k = object k - 1's label, 8 bit), ``object<id>_<part>.png`` per accepted object and part, and
``skills.png`` (:func:`affcorrs.skills.draw.draw_skills`) and ``parts.ply``: every valid depth
point of every accepted object's accepted parts (:mod:`affcorrs.skills.cloud`; its part-name
table is ``skills.json``'s ``cloud.parts``).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import Camera, load_camera
from ..errors import InputError
from ..inputs import MAX_JSON_BYTES, load_depth, load_image, load_mask, read_file
from ..library import Library, support_features
from ..memory import AUTO, Memory, MemorySettings
from ..outputs import AtomicOutputDir, save_json, save_mask_png, save_rgb_png, write_bytes_atomic
from ..pipeline import AffCorrs
from ..scenes import (
    SHAPE_REFERENCES,
    ObjectTransfer,
    SceneConfig,
    SceneResult,
    SceneSupport,
    SceneView,
    decision_model,
    fuse_scenes,
    prepare_scene_support,
    scene_transfer,
    transfer_scene,
)
from ..skillnames import bind
from ..skills.cloud import PartCloud
from ..skills.draw import draw_skills
from ..skills.fusion import FusionConfig
from .args import (
    add_memory_args,
    add_model_args,
    add_voxel_arg,
    memory_settings,
    model_from_args,
    parse_object_rule,
    part_pair,
)
from .library import add_library_arg, library_support_args, memory_library

log = logging.getLogger(__name__)


def add_skill_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs skill``."""
    p = sub.add_parser(
        "skill",
        help="transfer parts to every object of an RGB-D scene and run their skills (grasp, contain)",
        description="Split TARGET into objects, transfer each --part of SUPPORT to each object on its own, "
        "reject objects with no likely match, and run the skill bound to each part (grasp, wrap-grasp "
        "-> grasp: 3D centroid, largest XY principal axis, width; contain -> contain: release point "
        "above the region). Writes DIR/skills.json, DIR/skills.png, the masks and DIR/parts.ply (the "
        "parts' labelled 3D points), atomically.",
    )
    p.add_argument("support", metavar="SUPPORT", nargs="?", help="support image (left out with --support NAME)")
    p.add_argument("target", metavar="TARGET", nargs="?", help="target scene image")
    p.add_argument(
        "--part",
        action="append",
        type=part_pair("--part", "MASK.png", bare=True),
        metavar="NAME=MASK.png",
        help="a support part mask (repeatable), e.g. --part grasp=handle.png",
    )
    p.add_argument(
        "--support",
        dest="support_name",
        metavar="NAME",
        help="a support from the library instead of SUPPORT and --part: its masks, depth, skill bindings "
        "and cached features",
    )
    add_library_arg(p)
    p.add_argument(
        "--depth",
        metavar="T_DEPTH.png",
        help="depth of TARGET registered to it: a 16-bit PNG (metres = value * the camera's depth_scale, 0.001 for millimetres) or float metres (.npy, float TIFF)",
    )
    p.add_argument(
        "--camera",
        metavar="CAM.json",
        help="camera of TARGET: JSON/YAML with fx, fy, cx, cy, depth_scale, pose (4x4 camera-to-world, world z up)",
    )
    add_view_args(p)
    p.add_argument("--support-depth", metavar="S.png", help="16-bit depth (mm) of SUPPORT (object frame, depth cue)")
    p.add_argument("--target-mask", metavar="MASK.png", help="scene foreground (default: RGB-D foreground)")
    add_scene_options(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_skill)


def add_scene_options(p: argparse.ArgumentParser) -> None:
    """The scene step's options shared by ``affcorrs skill`` and ``affcorrs stream``: ``--skill``,
    ``--decision``, the model and memory options, ``--object-rule``, ``--shape-reference``."""
    p.add_argument(
        "--skill",
        action="append",
        type=part_pair("--skill", "SKILL"),
        default=[],
        metavar="PART=SKILL",
        help="bind PART to SKILL (grasp, contain or none), overriding the defaults",
    )
    p.add_argument(
        "--decision",
        choices=("appearance", "scores"),
        default="appearance",
        help="scores that decide whether an object matches (default appearance: the geometry term off "
        "for the decision; see affcorrs.scenes)",
    )
    add_model_args(p)
    add_memory_args(p, defaults=MemorySettings.scene(), scene=True)  # the scene step's own defaults
    p.add_argument(
        "--object-rule",
        default="shape",
        metavar="RULE[,SKILL=RULE...]",
        help="the object-level decision (SceneConfig.object_rule, then per-skill rules), e.g. "
        "'shape,contain=shape+buddies'; rules: shape (default), likely-match, buddies, shape+buddies",
    )
    p.add_argument(
        "--shape-reference",
        default="fused",
        choices=SHAPE_REFERENCES,
        help="--support auto: whose elongation the shape test compares an object's fused region with "
        "(SceneConfig.shape_reference; fused, the default: the fusion-weighted geometric mean of "
        "the fused supports' parts; first: the first support's part, as before)",
    )


@dataclass
class ScenePlan:
    """What ``affcorrs skill`` (and ``affcorrs stream``) transfer, checked before any image is read
    or the model loads: the support (``label``), the library and entry (named / auto), the parts
    (name -> where its mask comes from), the ``--skill`` overrides, the object rules and the memory
    settings."""

    auto: bool
    label: str
    lib: Library | None
    entry: Any
    parts: dict[str, str]
    overrides: dict[str, str]
    rules: dict[str, Any]
    settings: MemorySettings


def plan_scene(args: argparse.Namespace) -> ScenePlan:
    """The :class:`ScenePlan` of the options; ``args.support`` / ``args.target`` end up as the
    support's and the target's paths (``--support auto`` / ``NAME``: the one positional is the target)."""
    auto = args.support_name == AUTO
    bare = [n for n, v in args.part or [] if v is None]
    if bare and not auto:
        raise InputError(
            f"--part {bare[0]} names no mask",
            f"give --part {bare[0]}=MASK.png, or --support auto to take the part from the library",
        )
    settings = memory_settings(args, MemorySettings.scene())
    entry = None
    if auto:
        lib, parts = _auto_parts(args, settings)
        label = "auto"
    else:
        lib, args.support, args.target = library_support_args(args, "SUPPORT", "TARGET")
        label = args.support
    if auto:
        pass
    elif lib is not None:
        entry = lib.get(args.support_name).check_support()
        parts = {n: f"library:{entry.name}/{n}" for n in entry.parts}
        label = f"library:{entry.name}"
    else:
        parts = dict(args.part)
        if len(parts) != len(args.part):
            raise InputError("a part name is given twice", "give each --part a distinct NAME")
    rules = {**parse_object_rule(args.object_rule), "shape_reference": args.shape_reference}
    overrides = dict(args.skill)
    if len(overrides) != len(args.skill):
        raise InputError("a part is given two --skill bindings", "give each part one --skill")
    return ScenePlan(auto, label, lib, entry, parts, overrides, rules, settings)


@dataclass
class SceneRun:
    """The scene step of ``affcorrs skill``, prepared once (model loaded, support prepared or the
    library's memory built) for any number of targets: ``run(target, depth_m, camera, fg)``."""

    plan: ScenePlan
    model: AffCorrs
    binding: dict[str, str]
    support: SceneSupport | None = None
    object_transfer: ObjectTransfer | None = None
    memory: Memory | None = None
    decision: str = "appearance"
    seconds_model: float = 0.0

    def __call__(
        self, target: np.ndarray, depth_m: np.ndarray, camera: Camera, foreground: np.ndarray | None = None
    ) -> SceneResult:
        """:func:`affcorrs.scenes.transfer_scene` of ``(H, W, 3)`` uint8 ``target`` with ``(H, W)``
        ``depth_m`` metres and its camera."""
        cfg = SceneConfig(**self.plan.rules)
        if self.object_transfer is not None:
            return transfer_scene(
                self.model,
                None,
                target,
                depth_m,
                camera,
                foreground=foreground,
                skills=self.binding,
                config=cfg,
                object_transfer=self.object_transfer,
                parts=list(self.plan.parts),
            )
        return transfer_scene(
            self.model, self.support, target, depth_m, camera, foreground=foreground, skills=self.binding, config=cfg
        )

    def info(self) -> dict[str, Any]:
        """The run's part of ``skills.json``: bindings, decision, memory, provenance."""
        rules = self.plan.rules
        return {
            "skills": self.binding,
            "decision": {
                "mode": self.decision,
                "object_rule": rules["object_rule"],
                "rule_by_skill": [list(r) for r in rules["rule_by_skill"]],
                "shape_reference": rules["shape_reference"],
                "rule": "a part matches an object when one of the object's target clusters scores above the "
                "background energy (the CRF's threshold), its mask on the object is non-empty and it "
                "passes the object-level rule (shape: the region's elongation within a factor of the "
                "support part's; buddies: its joint best-buddy share); an object matching no part is "
                "rejected",
            },
            "memory": (
                {"library": self.memory.state.provenance(), **self.plan.settings.to_dict()}
                if self.memory is not None
                else None
            ),
            "provenance": self.model.provenance(),
        }


def load_support_inputs(
    plan: ScenePlan, args: argparse.Namespace
) -> tuple[np.ndarray | None, dict[str, np.ndarray], np.ndarray | None, dict[str, str]]:
    """The support's image, part masks, depth (metres) and the skill overrides with the library
    entry's bindings (``--support auto``: none; the memory reads its own)."""
    overrides = plan.overrides
    if plan.auto:
        return None, {}, None, overrides
    if plan.entry is not None:
        e = plan.entry
        overrides = {**{p: (e.parts[p].get("skill") or "none") for p in e.parts}, **overrides}
        return e.load_image(), e.load_masks(), e.load_depth(), overrides
    support_img = load_image(args.support, name="support image")
    masks = {n: load_mask(m, support_img.shape[:2], name=f"part mask {n!r}") for n, m in plan.parts.items()}
    s_depth = None
    if getattr(args, "support_depth", None):
        s_depth = load_depth(args.support_depth, support_img.shape[:2], name="support depth")
    return support_img, masks, s_depth, overrides


def prepare_scene_run(
    plan: ScenePlan,
    args: argparse.Namespace,
    support: tuple[np.ndarray | None, dict[str, np.ndarray], np.ndarray | None, dict[str, str]],
) -> SceneRun:
    """Load the model and prepare the support (or build the memory) once."""
    support_img, masks, s_depth, overrides = support
    binding = bind(list(plan.parts), overrides)
    model, t_model = model_from_args(args)
    if plan.auto:
        assert plan.lib is not None  # _auto_parts opened it
        memory = Memory(plan.lib, model, plan.settings)
        dmodel = decision_model(model) if args.decision == "appearance" else model
        dmem = None if dmodel is model else memory.derived(dmodel)
        ot = scene_transfer(memory, list(plan.parts), decision=dmem)
        return SceneRun(
            plan, model, binding, object_transfer=ot, memory=memory, decision=args.decision, seconds_model=t_model
        )
    support_src: Any = support_img
    if plan.entry is not None:  # the library's cached features: no backbone pass for the support
        support_src = support_features(plan.lib, model, plan.entry)
    sup = prepare_scene_support(model, support_src, masks, depth=s_depth, decision=args.decision)
    return SceneRun(plan, model, binding, support=sup, decision=args.decision, seconds_model=t_model)


def add_view_args(p: argparse.ArgumentParser) -> None:
    """``--view IMAGE DEPTH CAMERA`` (repeatable), ``--views-dir DIR`` and the fusion's constants."""
    g = p.add_argument_group(
        "several views (instead of TARGET, --depth and --camera; fused in 3D, affcorrs.skills.fusion)"
    )
    g.add_argument(
        "--view",
        nargs=3,
        action="append",
        dest="view_files",
        metavar=("IMAGE", "DEPTH", "CAMERA"),
        help="one RGB-D view of the scene: its image, its depth and its camera file with a pose (4x4 "
        "camera-to-world, one world frame for all views); repeatable",
    )
    g.add_argument(
        "--views-dir",
        dest="views_dir",
        metavar="DIR",
        help='a folder with views.json: {"views": [{"image": ..., "depth": ..., "camera": ...}, ...]}, '
        "paths relative to the folder",
    )
    add_voxel_arg(g)
    d = FusionConfig()
    g.add_argument(
        "--depth-tol",
        type=float,
        default=d.depth_tol_m,
        metavar="M",
        help=f"a view sees a voxel when its depth there agrees within this, in metres (default {d.depth_tol_m:g})",
    )


def _view_files(args: argparse.Namespace) -> list[tuple[str, str, str]] | None:
    """The ``(image, depth, camera)`` paths of ``--view`` / ``--views-dir DIR``; None without them."""
    if args.view_files and args.views_dir:
        raise InputError(
            "--view and --views-dir are both given", "give the views one way: --view ... or --views-dir DIR"
        )
    if args.views_dir:
        root = Path(args.views_dir)
        f = root / "views.json"
        if not f.is_file():
            raise InputError(f"--views-dir: {f} not found", "give a folder holding views.json")
        try:
            data = json.loads(read_file(f, "views.json", max_bytes=MAX_JSON_BYTES).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"--views-dir: {f} is not valid JSON ({exc})", "fix the file's syntax") from None
        items = data.get("views") if isinstance(data, dict) else None
        if not isinstance(items, list) or not items:
            raise InputError(
                f"--views-dir: {f} has no list 'views'", '{"views": [{"image": ..., "depth": ..., "camera": ...}]}'
            )
        out = []
        for k, it in enumerate(items):
            if not (isinstance(it, dict) and all(isinstance(it.get(x), str) for x in ("image", "depth", "camera"))):
                raise InputError(f"--views-dir: view {k} of {f} lacks image, depth or camera", "give all three paths")
            out.append((str(root / it["image"]), str(root / it["depth"]), str(root / it["camera"])))
        return out
    return [tuple(v) for v in args.view_files] if args.view_files else None  # type: ignore[misc]


def _load_views(
    args: argparse.Namespace, files: list[tuple[str, str, str]] | None
) -> list[tuple[np.ndarray, np.ndarray, Camera]]:
    """Every view's image, depth (metres) and camera, checked before the model loads."""
    if files is None:
        camera = load_camera(args.camera)
        target = load_image(args.target, name="target image")
        depth = load_depth(args.depth, target.shape[:2], name="target depth", depth_scale=camera.depth_scale)
        return [(target, depth, camera)]
    out = []
    for k, (img, dep, cam) in enumerate(files, start=1):
        for what, path in (("image", img), ("depth", dep), ("camera", cam)):
            if not Path(path).is_file():
                raise InputError(f"view {k}: {what} file not found: {path}", "check the --view / views.json paths")
        camera = load_camera(cam)
        if camera.pose is None and len(files) > 1:
            raise InputError(
                f"view {k}: camera {cam} has no pose",
                "give each view's camera its 4x4 camera-to-world pose (one world frame) to fuse the views",
            )
        image = load_image(img, name=f"view {k} image")
        depth = load_depth(dep, image.shape[:2], name=f"view {k} depth", depth_scale=camera.depth_scale)
        out.append((image, depth, camera))
    return out


def cmd_skill(args: argparse.Namespace) -> int:
    files = _view_files(args)
    if files is not None:
        given = [f for f, v in (("--depth", args.depth), ("--camera", args.camera)) if v]
        slot = "support" if args.support_name is not None else "target"
        if given or getattr(args, slot) is not None:
            raise InputError(
                f"{', '.join(given) or 'TARGET'} cannot be combined with --view / --views",
                "the views bring the target's images, depths and cameras: drop TARGET, --depth and --camera",
            )
        setattr(args, slot, files[0][0])  # the first view stands for TARGET (drawn, and in skills.json)
        args.depth, args.camera = files[0][1], files[0][2]
    elif args.depth is None or args.camera is None:
        raise InputError(
            "--depth and --camera are needed", "give TARGET's depth and camera, or --view IMAGE DEPTH CAMERA"
        )
    fusion = FusionConfig(voxel_m=args.voxel, depth_tol_m=args.depth_tol)
    plan = plan_scene(args)
    parts = plan.parts
    # every input is read and checked before the model is built and anything is written
    views = _load_views(args, files)
    target, depth_m, camera = views[0]
    H, W = target.shape[:2]
    support = load_support_inputs(plan, args)
    fg = load_mask(args.target_mask, (H, W), name="target mask") if args.target_mask else None
    run = prepare_scene_run(plan, args, support)
    scenes = [run(img, dm, cam, fg if k == 0 else None) for k, (img, dm, cam) in enumerate(views)]
    # one view: its scene step as it is; several: fused in 3D, drawn in the first view
    scene = (
        scenes[0]
        if len(scenes) == 1
        else fuse_scenes(
            [SceneView(sc, dm, cam, f"view {k}") for k, (sc, (_, dm, cam)) in enumerate(zip(scenes, views), start=1)],
            run.binding,
            fusion,
        )
    )
    figure = draw_skills(target, scene, camera)
    cloud = scene.part_cloud(target, depth_m, camera, list(parts))

    info = {
        "inputs": {
            "support": plan.label,
            "target": args.target,
            "parts": parts,
            "depth": args.depth,
            "camera": args.camera,
            "support_depth": args.support_depth,
            "target_mask": args.target_mask,
        },
        "camera": camera.to_dict(),
        "views": None
        if files is None
        else {
            "files": [{"image": i, "depth": d, "camera": c} for i, d, c in files],
            "fusion": None if scene.fused is None else scene.fused.summary(),
        },
        **scene_info(run, scene, camera, cloud),
    }
    info["seconds"] = {"load_model": run.seconds_model, **scene.seconds}
    with AtomicOutputDir(args.out) as out:
        for n, m in scene.part_masks().items():
            save_mask_png(out / f"{n}.png", m)
        inst = np.zeros((H, W), np.uint8)
        for o in scene.objects:
            inst[o.instance.mask] = min(255, o.instance.id + 1)
            for n, p in o.parts.items():
                if p.accepted:
                    save_mask_png(out / f"object{o.instance.id}_{n}.png", p.mask)
        import io as _io

        from PIL import Image

        buf = _io.BytesIO()
        Image.fromarray(inst, mode="L").save(buf, format="PNG")
        write_bytes_atomic(out / "instances.png", buf.getvalue())
        save_rgb_png(out / "skills.png", figure)
        write_bytes_atomic(out / "parts.ply", cloud.to_ply())
        save_json(out / "skills.json", info)
    acc = scene.accepted
    print(
        f"{len(scene.objects)} object(s), {len(acc)} accepted; wrote skills.json, skills.png, masks and "
        f"parts.ply ({len(cloud)} points in {cloud.frame_id}) to {args.out}"
    )
    for o in acc:
        for n, p in o.parts.items():
            if p.skill_output:
                s = p.skill_output
                extra = (
                    f", axis {s['axis_yaw_deg']:.1f} deg, width {100 * s['width']:.1f} cm"
                    if s["skill"] == "grasp"
                    else ""
                )
                pose = s.get("pose")  # a registered skill may set none
                at = ""
                if pose:
                    q = " ".join(f"{pose['orientation'][k]:.3f}" for k in "xyzw")
                    at = f" in {pose['frame_id']}, q (x y z w) ({q})"
                print(
                    f"  #{o.order} object {o.instance.id} {n} -> {s['skill']} at "
                    f"({', '.join(f'{v:.3f}' for v in s['position'])}) m{at}{extra}"
                )
            elif p.skill_error:
                print(f"  #{o.order} object {o.instance.id} {n}: {p.skill_error}")
    for o in scene.objects:
        if not o.accepted:
            print(f"  object {o.instance.id} rejected: {o.reason}")
    return 0


def scene_info(run: SceneRun, scene: SceneResult, camera: Camera, cloud: PartCloud) -> dict[str, Any]:
    """``skills.json`` less its inputs and camera: the run's bindings, decision, memory and
    provenance, the execution order, the objects with their skill outputs and poses, the cloud."""
    return {
        **run.info(),
        "order": [o.instance.id for o in scene.accepted],
        "cloud": cloud.summary("parts.ply"),
        "objects": [o.to_dict() for o in scene.objects],
        "frame_id": camera.output_frame,
        "units": "positions in metres in frame_id (world when the camera has a pose, else the camera's optical "
        "frame), angles in radians (axis_yaw from +x towards +y, in (-pi/2, pi/2]); each skill output's pose "
        "(position, orientation as a unit quaternion x y z w, approach, opening) is "
        "docs/schemas/skill_pose.schema.json",
    }


def _auto_parts(args: argparse.Namespace, settings: MemorySettings) -> tuple[Library, dict[str, str]]:
    """``--support auto``: the library and the parts to look for (the bare ``--part`` names, or
    every part of its positive entries), checked before the model loads."""
    if args.target is not None or args.support is None:
        raise InputError("with --support auto give only TARGET", "drop SUPPORT: the library's supports are used")
    args.target, args.support = args.support, None
    clash = [f for f, v in (("--support-depth", args.support_depth),) if v]
    if clash:
        raise InputError(f"{clash[0]} cannot be combined with --support auto", f"drop {clash[0]}")
    if any(v is not None for _, v in args.part or []):
        raise InputError(
            "with --support auto, --part names a part to look for, not a mask",
            "give --part NAME (e.g. --part grasp), or drop --support auto to use your own mask",
        )
    lib, wanted = memory_library(args.library, [n for n, _ in args.part or []], settings.top_k)
    return lib, {p: "auto" for p in wanted}
