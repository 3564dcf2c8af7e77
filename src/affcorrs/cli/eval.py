"""``affcorrs eval umdi``: the UMD_i one-shot affordance benchmark from the command line."""

from __future__ import annotations

import argparse
import logging
import math
import shlex
import sys
from typing import Any

from ..backbones.weights import cache_root
from ..config import VARIANTS
from ..datasets.umdi import ENV_VAR, MEMORY_SPLITS, SPLITS
from ..errors import InputError
from ..eval.baselines import FOOTPRINTS
from ..eval.harness import run_umdi
from ..eval.memory import DEFAULT_KS, DEFAULT_RERANK_RULES, grid_rerank_rules, run_memory
from ..eval.methods import METHODS
from ..eval.presence import run_presence
from ..eval.settings import CALIBRATIONS, TARGET_MASKS
from ..memory import DESCRIPTORS
from .args import add_model_args, config_from_args, model_from_args, resolve_backbone

__all__ = ["add_eval_parser", "cmd_eval_umdi"]


def add_eval_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``eval`` (with its ``umdi`` benchmark) to the top-level subparsers ``sub``."""
    e = sub.add_parser(
        "eval",
        help="run a benchmark (UMD_i)",
        description="Evaluate on a benchmark. `affcorrs eval umdi --help` for the UMD_i options.",
    )
    esub = e.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    e.set_defaults(func=lambda args: (e.print_help(), 2)[1])

    u = esub.add_parser(
        "umdi",
        help="UMD_i one-shot affordance transfer (paper Section 4.1)",
        description="Transfer each support object's ground-truth affordance part to every target of the "
        "split and score it (IoU, weighted F-beta). Writes pairs.csv (row by row), summary.json, "
        "report.md, hist_<affordance>.png and confusion.csv into --out; rerunning with the same "
        "--out resumes (settings must match).",
    )
    u.add_argument(
        "--split",
        required=True,
        choices=(*SPLITS, *MEMORY_SPLITS),
        help="intra-class or inter-class pairs; memory-inter / memory-intra: the memory protocol (each "
        "target's supports retrieved and fused among its inter- / intra-class supports; docs/memory.md)",
    )
    u.add_argument(
        "--top-k",
        default=None,
        metavar="K[,K...]",
        help="memory splits: the fusion sizes of the grid, chosen held out (default 1,2,3,5)",
    )
    u.add_argument(
        "--rerank-rules",
        default=None,
        metavar="RULE[,RULE...]",
        help="memory splits: the re-ranking rules of the grid, or all (default: every rule but sim and the "
        "placement and agreement rules; docs/memory.md)",
    )
    u.add_argument(
        "--descriptors",
        default=None,
        metavar="D[,D...]",
        help="memory splits: the global descriptors ranked over the whole grid, side by side on the same "
        f"transfers ({', '.join(DESCRIPTORS)}; cls: a ViT's class token; default pooled)",
    )
    add_model_args(
        u,
        weights_help="weights file, or `random` (explicit random init: numbers say nothing about "
        "accuracy); default $AFFCORRS_WEIGHTS, else the backbone's own source",
    )
    u.add_argument(
        "--target-mask",
        choices=TARGET_MASKS,
        default="saliency",
        help="target foreground: the backbone's own (saliency; depth/image fallback for backbones "
        "without saliency) or the dataset object mask (default saliency)",
    )
    u.add_argument(
        "--calibration",
        choices=CALIBRATIONS,
        default="registry",
        help="a calibrated backbone's constants: registry (default: the stored values, fitted on all "
        "of UMD_i, so in-sample figures) or loco (refitted on the backbone's calibration grid for "
        "each target class without the pairs that involve it: held-out figures; the fit is "
        "cached under $AFFCORRS_CACHE/loco)",
    )
    u.add_argument(
        "--no-depth",
        action="store_true",
        help="RGB only, as the paper: no depth cue and the image-only target foreground",
    )
    u.add_argument(
        "--method",
        choices=METHODS,
        default="affcorrs",
        help="affcorrs (default) or a baseline: whole-object (predict the whole target foreground), "
        "nearest-neighbour (per-descriptor nearest neighbours), copart (co-part segmentation of "
        "support and target, Amir et al. 2021, as the paper's Section 4.1 runs it)",
    )
    u.add_argument(
        "--variant",
        choices=VARIANTS,
        default="full",
        help="AffCorrs variant (Appendix A): full, ptq-only, vqt-only; the one-sided variants sweep "
        "the background threshold on the reported pairs (no CRF)",
    )
    u.add_argument(
        "--nn-footprint",
        choices=FOOTPRINTS,
        default="cell",
        help="nearest-neighbour, copart: marked patch -> pixels as its stride cell (default) or its full patch",
    )
    u.add_argument("--limit", type=int, metavar="N", help="only the first N pairs (round-robin over affordances)")
    u.add_argument("--workers", type=int, default=1, metavar="N", help="processes (default 1: in-process)")
    u.add_argument("--data", metavar="DIR", help=f"UMD_i folder (default ${ENV_VAR} or ../shared/data/UMD_i)")
    u.add_argument(
        "--compare",
        nargs="+",
        default=[],
        metavar="DIR",
        help="other `affcorrs eval umdi` output folders to add as rows of report.md",
    )
    u.add_argument(
        "--presence",
        action="store_true",
        help="memory splits: the presence benchmark instead of the IoU grid: for every target and each of the "
        "seven affordances the memory holds, present or absent against the ground truth, with the presence "
        "rule fitted leave-one-class-out (docs/memory.md)",
    )
    u.add_argument("--out", required=True, metavar="DIR", help="output folder (resumed if it exists)")
    u.set_defaults(func=cmd_eval_umdi)
    return e


def cmd_eval_umdi(args: argparse.Namespace) -> int:
    """Run the benchmark; prints the headline numbers.  Returns the exit code."""
    logging.getLogger("affcorrs.eval").setLevel(min(logging.getLogger("affcorrs").getEffectiveLevel(), logging.INFO))
    cfg = config_from_args(args)
    if args.split in MEMORY_SPLITS:
        return _presence(args) if args.presence else _memory(args)
    if args.presence:
        raise InputError("--presence is for the memory splits", "use --split memory-inter or memory-intra")
    memory_only = {"--top-k": args.top_k, "--descriptors": args.descriptors, "--rerank-rules": args.rerank_rules}
    given = [flag for flag, value in memory_only.items() if value is not None]
    if given:
        raise InputError(f"{given[0]} is for the memory splits", "use --split memory-inter or memory-intra, or drop it")
    s = run_umdi(
        args.out,
        args.split,
        data_root=args.data,
        method=args.method,
        variant=args.variant,
        backbone=resolve_backbone(args.backbone, args.weights),
        weights=args.weights,
        config=cfg,
        target_mask=args.target_mask,
        limit=args.limit,
        workers=args.workers,
        device=args.device,
        footprint=args.nn_footprint,
        calibration=args.calibration,
        depth=not args.no_depth,
        compare=args.compare,
    )
    w = s.get("weights")
    wdesc = "none" if w is None else ("RANDOM-INIT (not pretrained)" if not w.get("pretrained") else w.get("path"))
    print(
        f"umdi {s['split']}: {s['method']}"
        + (f" {s['variant']}" if s.get("variant") else "")
        + f" | backbone {s['backbone']} | weights {wdesc} | target mask {s['target_mask']}"
        + ("" if s.get("depth", True) else " | RGB only")
        + (
            f" | constants {'held out (loco)' if s.get('calibration') == 'loco' else 'in-sample (registry)'}"
            if s.get("constants_fitted_on_umdi")
            else ""
        )
    )
    for a, v in (s.get("per_affordance") or {}).items():
        print(f"  {a:11s} n={v['n']:5d}  IoU {v['iou']:.3f}  Fw {v['fw']:.3f}")
    m = s.get("mean") or {}
    mi, mf = m.get("iou"), m.get("fw")
    if mi is not None and not math.isnan(mi):
        print(f"  {'mean':11s} n={s['n_pairs']:5d}  IoU {mi:.3f}  Fw {mf:.3f}")
    if s.get("sweep"):
        print(f"  swept threshold {s['sweep']['threshold']:g} (chosen on these pairs)")
    print(f"  {s['seconds']:.1f} s; wrote pairs.csv, summary.json, report.md to {args.out}")
    return 0


def _memory(args: argparse.Namespace) -> int:
    """``--split memory-inter | memory-intra`` (:func:`affcorrs.eval.memory.run_memory`)."""
    ks = DEFAULT_KS
    if args.top_k is not None:
        try:
            ks = tuple(sorted({int(v) for v in str(args.top_k).split(",") if v.strip()}))
        except ValueError:
            raise InputError(f"--top-k {args.top_k!r} is not a list of integers", "e.g. --top-k 1,3") from None
        if not ks or ks[0] < 1:
            raise InputError(f"--top-k must list integers >= 1, got {args.top_k!r}", "e.g. --top-k 1,3")
    descriptors: tuple[str, ...] = ("pooled",)
    if args.descriptors is not None:
        descriptors = tuple(dict.fromkeys(v.strip() for v in str(args.descriptors).split(",") if v.strip()))
        bad = [d for d in descriptors if d not in DESCRIPTORS]
        if bad or not descriptors:
            raise InputError(
                f"--descriptors {args.descriptors!r} names unknown descriptors {bad}",
                f"choose among {', '.join(DESCRIPTORS)}, e.g. --descriptors pooled,cls",
            )
    rules = DEFAULT_RERANK_RULES if args.rerank_rules is None else grid_rerank_rules(str(args.rerank_rules))
    _refuse_pair_flags(
        args,
        ("--limit",),
        f"--split {args.split}",
        "the memory protocol runs AffCorrs with the model's constants, in one process",
    )
    model, _ = model_from_args(args)
    s = run_memory(
        model,
        args.split,
        args.data,
        args.out,
        target_mask=args.target_mask,
        ks=ks,
        progress=print,
        cache_dir=cache_root() / "umdi-features",
        descriptors=descriptors,
        rerank_rules=rules,
    )
    w = s.get("weights") or {}
    print(f"umdi {s['split']} | backbone {s['backbone']} | weights {w.get('path')} | target mask {s['target_mask']}")
    cols = s["per_affordance"]
    head = ("paper", "top1_held_out", "memory_held_out", *(f"memory_{d}_held_out" for d in descriptors[1:]),
            "oracle", "whole_object")  # fmt: skip
    head = tuple(h for h in head if h in cols)
    print(f"  {'':11s} " + " ".join(f"{h:>15s}" for h in head))
    for a in cols["paper"]:
        print(f"  {a:11s} " + " ".join(f"{cols[h].get(a, float('nan')):15.3f}" for h in head))
    print(f"  {'mean':11s} " + " ".join(f"{s['mean'][h]:15.3f}" for h in head))
    print(f"  (oracle: the best single support chosen with the ground truth, a ceiling; {s['seconds']:.0f} s; wrote "
          f"rows.jsonl, summary.json to {args.out})")  # fmt: skip
    return 0


def _presence(args: argparse.Namespace) -> int:
    """``--split memory-* --presence`` (:func:`affcorrs.eval.presence.run_presence`)."""
    _refuse_pair_flags(
        args,
        ("--top-k", "--descriptors", "--rerank-rules"),
        "--presence",
        "the presence benchmark runs --support auto's defaults in one process",
    )
    model, _ = model_from_args(args)
    s = run_presence(
        model,
        args.split,
        args.data,
        args.out,
        target_mask=args.target_mask,
        cache_dir=cache_root() / "umdi-features",
        limit=args.limit,
        progress=print,
        command="affcorrs " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print(f"umdi {s['split']} presence | backbone {s['backbone']} | target mask {s['target_mask']} | {s['n']} rows")
    for name, t in s["rules"].items():
        o = t["overall"]
        print(
            f"  {name:16s} balanced accuracy {o['balanced_accuracy']:.3f}  recall {o['recall']:.3f}  "
            f"specificity {o['specificity']:.3f}  (tp {o['tp']}, fp {o['fp']}, tn {o['tn']}, fn {o['fn']})"
        )
    print(f"  {s['seconds']:.0f} s; wrote presence_rows.jsonl, presence_summary.json to {args.out}")
    return 0


def _refuse_pair_flags(args: argparse.Namespace, also: tuple[str, ...], what: str, why: str) -> None:
    """Refuse the pair protocol's options (``--method``, ``--variant``, ``--calibration``,
    ``--workers``, ``--compare``, ``--no-depth``) and those of ``also`` (``--limit``,
    ``--top-k``, ``--descriptors``) where they mean nothing: an InputError naming them."""
    given = {
        "--method": args.method != "affcorrs",
        "--variant": args.variant != "full",
        "--calibration": args.calibration != "registry",
        "--limit": "--limit" in also and args.limit is not None,
        "--workers": args.workers != 1,
        "--compare": bool(args.compare),
        "--no-depth": args.no_depth,
        "--top-k": "--top-k" in also and args.top_k is not None,
        "--descriptors": "--descriptors" in also and args.descriptors is not None,
        "--rerank-rules": "--rerank-rules" in also and args.rerank_rules is not None,
    }
    other = [f for f, v in given.items() if v]
    if other:
        raise InputError(f"{', '.join(other)} cannot be combined with {what}", f"{why}; drop " + ", ".join(other))
