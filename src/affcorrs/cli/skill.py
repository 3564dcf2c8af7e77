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
import logging

import numpy as np

from ..camera import load_camera
from ..errors import InputError
from ..inputs import load_depth, load_image, load_mask
from ..library import Library, support_features
from ..memory import AUTO, Memory, MemorySettings
from ..outputs import AtomicOutputDir, save_json, save_mask_png, save_rgb_png, write_bytes_atomic
from ..scenes import (
    SHAPE_REFERENCES,
    SceneConfig,
    decision_model,
    prepare_scene_support,
    scene_transfer,
    transfer_scene,
)
from ..skillnames import bind
from ..skills.draw import draw_skills
from .args import add_memory_args, add_model_args, memory_settings, model_from_args, parse_object_rule, part_pair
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
        required=True,
        metavar="T_DEPTH.png",
        help="depth of TARGET registered to it: a 16-bit PNG (metres = value * the camera's depth_scale, 0.001 for millimetres) or float metres (.npy, float TIFF)",
    )
    p.add_argument(
        "--camera",
        required=True,
        metavar="CAM.json",
        help="camera of TARGET: JSON/YAML with fx, fy, cx, cy, depth_scale, pose (4x4 camera-to-world, world z up)",
    )
    p.add_argument("--support-depth", metavar="S.png", help="16-bit depth (mm) of SUPPORT (object frame, depth cue)")
    p.add_argument(
        "--skill",
        action="append",
        type=part_pair("--skill", "SKILL"),
        default=[],
        metavar="PART=SKILL",
        help="bind PART to SKILL (grasp, contain or none), overriding the defaults",
    )
    p.add_argument("--target-mask", metavar="MASK.png", help="scene foreground (default: RGB-D foreground)")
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
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_skill)


def cmd_skill(args: argparse.Namespace) -> int:
    auto = args.support_name == AUTO
    bare = [n for n, v in args.part or [] if v is None]
    if bare and not auto:
        raise InputError(
            f"--part {bare[0]} names no mask",
            f"give --part {bare[0]}=MASK.png, or --support auto to take the part from the library",
        )
    settings = memory_settings(args, MemorySettings.scene())
    if auto:
        lib, parts = _auto_parts(args, settings)
        args.support = "auto"
    else:
        lib, args.support, args.target = library_support_args(args, "SUPPORT", "TARGET")
    entry = None
    if auto:
        pass
    elif lib is not None:
        entry = lib.get(args.support_name).check_support()
        parts = {n: f"library:{entry.name}/{n}" for n in entry.parts}
        args.support = f"library:{entry.name}"
    else:
        parts = dict(args.part)
        if len(parts) != len(args.part):
            raise InputError("a part name is given twice", "give each --part a distinct NAME")
    rules = {**parse_object_rule(args.object_rule), "shape_reference": args.shape_reference}
    overrides = dict(args.skill)
    if len(overrides) != len(args.skill):
        raise InputError("a part is given two --skill bindings", "give each part one --skill")
    # every input is read and checked before the model is built and anything is written
    camera = load_camera(args.camera)
    target = load_image(args.target, name="target image")
    H, W = target.shape[:2]
    depth_m = load_depth(args.depth, (H, W), name="target depth", depth_scale=camera.depth_scale)
    if auto:
        support_img, masks, s_depth = None, {}, None
    elif entry is not None:
        support_img = entry.load_image()
        masks = entry.load_masks()
        s_depth = entry.load_depth()
        overrides = {**{p: (entry.parts[p].get("skill") or "none") for p in entry.parts}, **overrides}
    else:
        support_img = load_image(args.support, name="support image")
        masks = {n: load_mask(m, support_img.shape[:2], name=f"part mask {n!r}") for n, m in parts.items()}
        s_depth = None
    if entry is None and not auto and args.support_depth:
        s_depth = load_depth(args.support_depth, support_img.shape[:2], name="support depth")
    fg = load_mask(args.target_mask, (H, W), name="target mask") if args.target_mask else None
    binding = bind(list(parts), overrides)

    model, t_model = model_from_args(args)
    if auto:
        assert lib is not None  # _auto_parts opened it
        memory = Memory(lib, model, settings)
        dmodel = decision_model(model) if args.decision == "appearance" else model
        dmem = None if dmodel is model else memory.derived(dmodel)
        ot = scene_transfer(memory, list(parts), decision=dmem)
        scene = transfer_scene(
            model,
            None,
            target,
            depth_m,
            camera,
            foreground=fg,
            skills=binding,
            config=SceneConfig(**rules),
            object_transfer=ot,
            parts=list(parts),
        )
    else:
        support_src = support_img
        if entry is not None:  # the library's cached features: no backbone pass for the support
            support_src = support_features(lib, model, entry)
        sup = prepare_scene_support(model, support_src, masks, depth=s_depth, decision=args.decision)
        scene = transfer_scene(
            model, sup, target, depth_m, camera, foreground=fg, skills=binding, config=SceneConfig(**rules)
        )
    figure = draw_skills(target, scene, camera)
    cloud = scene.part_cloud(target, depth_m, camera, list(parts))

    objects = [o.to_dict() for o in scene.objects]
    info = {
        "inputs": {
            "support": args.support,
            "target": args.target,
            "parts": parts,
            "depth": args.depth,
            "camera": args.camera,
            "support_depth": args.support_depth,
            "target_mask": args.target_mask,
        },
        "camera": camera.to_dict(),
        "skills": binding,
        "decision": {
            "mode": args.decision,
            "object_rule": rules["object_rule"],
            "rule_by_skill": [list(r) for r in rules["rule_by_skill"]],
            "shape_reference": rules["shape_reference"],
            "rule": "a part matches an object when one of the object's target clusters scores above the "
            "background energy (the CRF's threshold), its mask on the object is non-empty and it "
            "passes the object-level rule (shape: the region's elongation within a factor of the "
            "support part's; buddies: its joint best-buddy share); an object matching no part is "
            "rejected",
        },
        "memory": ({"library": memory.state.provenance(), **settings.to_dict()} if auto else None),
        "order": [o.instance.id for o in scene.accepted],
        "cloud": cloud.summary("parts.ply"),
        "objects": objects,
        "provenance": model.provenance(),
        "seconds": {"load_model": t_model, **scene.seconds},
        "frame_id": camera.output_frame,
        "units": "positions in metres in frame_id (world when the camera has a pose, else the camera's optical "
        "frame), angles in radians (axis_yaw from +x towards +y, in (-pi/2, pi/2]); each skill output's pose "
        "(position, orientation as a unit quaternion x y z w, approach, opening) is "
        "docs/schemas/skill_pose.schema.json",
    }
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
