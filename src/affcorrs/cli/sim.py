"""``affcorrs sim run`` and ``affcorrs sim table``: the paper's robot experiment in PyBullet.

``run`` writes ``DIR/summary.json`` and per trial ``DIR/trials/trial_NNN.json`` (scene, accepted
and rejected objects, poses, outcome and why) and ``DIR/trials/trial_NNN.png`` (the view with
masks and the planned grasps / contain points; the scene after execution).  ``table`` runs
the 4 cells x the methods into ``DIR/<skill>-<setting>-<method>/`` and writes ``DIR/table.md``
(the paper's rows beside ours) and ``DIR/table.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from PIL import Image

from ..errors import InputError
from ..memory import MemorySettings
from ..pipeline import AffCorrs
from ..scenes import OBJECT_RULES, SHAPE_REFERENCES, SceneConfig
from ..sim.memory import MEMORY_PER_KIND
from ..sim.report import ALL_CELLS, summary, trial_picture, write_json, write_table
from ..sim.trials import METHODS, MODEL_METHODS, SIM_OBJECT_RULE, SimContext, run_trial
from ..sim.worlds import SETTINGS
from ..skills.fusion import FusionConfig
from .args import add_memory_args, add_model_args, add_voxel_arg, config_from_args, memory_settings, parse_object_rule

__all__ = ["add_sim_parser"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=10, help="trials per cell (default 10)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the scenes (default 0); the same seed gives the same scenes for every method",
    )
    p.add_argument(
        "--backbone", default="vgg16_hed", help="backbone of the affcorrs method (default vgg16_hed, offline)"
    )
    add_model_args(p, backbone=False, crf=False)
    p.add_argument(
        "--object-rule",
        default=SIM_OBJECT_RULE,
        metavar="RULE[,SKILL=RULE...]",
        help="affcorrs' object-level decision: a rule for every part (SceneConfig.object_rule), then "
        f"optional per-skill rules (rule_by_skill); default {SIM_OBJECT_RULE}: the likely-match rule and "
        "the support part's shape, and for contain also the region's concavity (chosen on the "
        f"development seeds 1 and 2); rules: {', '.join(OBJECT_RULES)}",
    )
    p.add_argument(
        "--grasp-region",
        default="standing",
        choices=("standing", "whole"),
        help="pixels of an affcorrs grasp region the grasp acts on (SceneConfig.grasp_standing; default "
        "standing: those above the table plane; whole: all, as before)",
    )
    p.add_argument(
        "--shape-reference",
        default="fused",
        choices=SHAPE_REFERENCES,
        help="affcorrs-memory: whose elongation the shape test compares an object's fused region with "
        "(SceneConfig.shape_reference; fused, the default: the fusion-weighted geometric mean of "
        "the fused supports' parts; first: the first support's part, as before)",
    )
    g = p.add_argument_group("affcorrs-memory (the simulated memory, affcorrs.sim.memory)")
    g.add_argument(
        "--memory-dir",
        metavar="DIR",
        help="folder of the memory's library and its feature cache (default: a temporary folder); "
        "reusing one skips describing the entries again",
    )
    g.add_argument(
        "--memory-per-kind",
        type=int,
        default=MEMORY_PER_KIND,
        metavar="N",
        help=f"memory objects of every kind (tools, containers, negatives; default {MEMORY_PER_KIND})",
    )
    add_memory_args(p, g, MemorySettings.scene(), scene=True)  # the scene step's defaults, and --vote-k
    p.add_argument(
        "--cameras",
        type=int,
        default=1,
        metavar="N",
        help="views per trial, fused in 3D (default 1: the fixed observation camera alone; N > 1 adds "
        "N - 1 cameras around the table, seeded by the trial; affcorrs.sim.camera.trial_cameras)",
    )
    add_voxel_arg(p)
    p.add_argument("--no-pictures", action="store_true", help="do not write the per-trial pictures")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")


def add_sim_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs sim run|table``."""
    s = sub.add_parser(
        "sim",
        help="the paper's robot experiment in simulation (PyBullet, Panda, seeded scenes)",
        description="Seeded table-top scenes with procedurally built objects whose parts are "
        "labelled links, a Franka Panda executing the grasp / contain skills, the paper's "
        "success rule.",
    )
    ss = s.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    r = ss.add_parser("run", help="one cell: a skill, a setting, a method, N seeded trials")
    r.add_argument("--skill", required=True, choices=("grasp", "contain"))
    r.add_argument(
        "--setting",
        required=True,
        choices=SETTINGS,
        help="single, multiple, or occluded (single's scene with a board hiding the part from the first camera)",
    )
    r.add_argument(
        "--method",
        default="affcorrs",
        choices=METHODS,
        help="affcorrs (default), affcorrs-memory (the scene step in memory mode, with the simulated "
        "memory), whole-object (the whole instance mask), oracle (ground-truth part masks)",
    )
    _common(r)
    r.set_defaults(func=cmd_sim_run)
    t = ss.add_parser("table", help="all 4 cells x the methods, and table.md beside the paper's rows")
    t.add_argument(
        "--methods",
        default="affcorrs,whole-object,oracle",
        help="comma-separated methods (default affcorrs,whole-object,oracle; also affcorrs-memory)",
    )
    t.add_argument(
        "--cells",
        default="grasp-single,grasp-multiple,contain-single,contain-multiple",
        help="comma-separated SKILL-SETTING cells (default the paper's four; also grasp-occluded, contain-occluded; a subset lets a long run be split "
        "over processes, merged with `python -m affcorrs.sim.report DIR... --out DIR`)",
    )
    _common(t)
    t.set_defaults(func=cmd_sim_table)
    s.set_defaults(func=lambda a: (s.print_help(), 2)[1])


def _model(args):
    return AffCorrs.from_pretrained(
        args.backbone, weights=args.weights, config=config_from_args(args), device=args.device
    )


def _context(args, model):
    """The SimContext of a run: the model and affcorrs' scene config from the flags."""
    if args.memory_per_kind < 1:
        raise InputError(
            f"--memory-per-kind must be at least 1, got {args.memory_per_kind}", "e.g. --memory-per-kind 2"
        )
    settings = memory_settings(args, MemorySettings.scene())
    if args.cameras < 1:
        raise InputError(f"--cameras must be at least 1, got {args.cameras}", "e.g. --cameras 3")
    fusion = FusionConfig(voxel_m=args.voxel)
    return SimContext.create(
        model=model,
        scene_config=SceneConfig(
            **parse_object_rule(args.object_rule),
            grasp_standing=args.grasp_region == "standing",
            shape_reference=args.shape_reference,
        ),
        memory_dir=args.memory_dir,
        memory_per_kind=args.memory_per_kind,
        memory_settings=settings,
        views=args.cameras,
        fusion=fusion,
    )


def _provenance(ctx, model, methods=()) -> dict | None:
    from dataclasses import asdict

    if model is None:
        return None
    prov = {**model.provenance(), "scene_config": asdict(ctx.scene_config)}
    if "affcorrs-memory" in methods:
        prov["memory"] = {**ctx.memory_settings.to_dict(), "per_kind": ctx.memory_per_kind, "dir": ctx.memory_dir}
    return prov


def run_cell(
    ctx,
    skill: str,
    setting: str,
    method: str,
    trials: int,
    seed: int,
    out: Path,
    backbone: str | None,
    pictures: bool = True,
    provenance: dict | None = None,
) -> dict:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    (out / "trials").mkdir(exist_ok=True)
    records = []
    t0 = time.perf_counter()
    bar = tqdm(range(trials), desc=f"{skill} {setting} {method}", unit="trial", leave=True)
    for i in bar:
        res = run_trial(ctx, skill, setting, method, seed, i)
        records.append(res.record)
        write_json(out / "trials" / f"trial_{i:03d}.json", res.record)
        if pictures:
            Image.fromarray(trial_picture(res, ctx.camera)).save(out / "trials" / f"trial_{i:03d}.png", optimize=True)
        bar.set_postfix(successes=f"{sum(r['outcome']['success'] for r in records)}/{len(records)}")
    s = summary(
        skill,
        setting,
        method,
        backbone if method in MODEL_METHODS else None,
        seed,
        records,
        time.perf_counter() - t0,
        _method_provenance(ctx, provenance, method),
        ctx.camera.intrinsics(),
    )
    write_json(out / "summary.json", s)
    return s


def _method_provenance(ctx, provenance: dict | None, method: str) -> dict | None:
    """The provenance a cell's summary keeps: the model's for the model methods, with the
    memory's (library, entries, settings) for ``affcorrs-memory``."""
    if method not in MODEL_METHODS or provenance is None:
        return None
    prov = {k: v for k, v in provenance.items() if k != "memory"}
    if method == "affcorrs-memory" and ctx.memory is not None:
        prov["memory"] = ctx.memory.info()
    return prov


def cmd_sim_run(args: argparse.Namespace) -> int:
    try:
        import pybullet  # noqa: F401
    except ImportError:
        raise InputError(
            "affcorrs sim needs PyBullet", "pip install 'affcorrs[sim]' (or pip install pybullet)"
        ) from None
    model = _model(args) if args.method in MODEL_METHODS else None
    ctx = _context(args, model)
    try:
        s = run_cell(
            ctx,
            args.skill,
            args.setting,
            args.method,
            args.trials,
            args.seed,
            Path(args.out),
            args.backbone,
            not args.no_pictures,
            _provenance(ctx, model, (args.method,)),
        )
    finally:
        ctx.close()
    print(
        f"{args.skill} {args.setting} {args.method}: {s['successes']}/{s['trials']} = {s['rate']:.2f} "
        f"[{s['wilson95'][0]:.2f}, {s['wilson95'][1]:.2f}] in {s['seconds']:.0f} s -> {args.out}/summary.json"
    )
    return 0


def cmd_sim_table(args: argparse.Namespace) -> int:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise InputError(f"--methods: unknown method(s) {bad}", f"the methods are {list(METHODS)}")
    cells = [tuple(c.strip().split("-", 1)) for c in args.cells.split(",") if c.strip()]
    if not cells or any(c not in ALL_CELLS for c in cells):
        raise InputError(
            f"--cells: {args.cells!r} names an unknown cell", f"the cells are {[f'{a}-{b}' for a, b in ALL_CELLS]}"
        )
    t0 = time.perf_counter()
    model = _model(args) if any(m in MODEL_METHODS for m in methods) else None
    ctx = _context(args, model)
    prov = _provenance(ctx, model, methods)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = []
    try:
        for skill, setting in cells:
            for m in methods:
                summaries.append(
                    run_cell(
                        ctx,
                        skill,
                        setting,
                        m,
                        args.trials,
                        args.seed,
                        out / f"{skill}-{setting}-{m}",
                        args.backbone,
                        not args.no_pictures,
                        prov,
                    )
                )
    finally:
        ctx.close()
    secs = time.perf_counter() - t0
    write_json(
        out / "table.json",
        {
            "seconds": round(secs, 1),
            "trials": args.trials,
            "seed": args.seed,
            "methods": methods,
            "summaries": summaries,
        },
    )
    print(write_table(out, summaries, secs, provenance=prov))
    return 0
