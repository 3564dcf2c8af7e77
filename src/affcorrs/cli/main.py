"""Command line: ``affcorrs transfer | eval | demo | backbones``.

Every user error (bad image, mask, config, missing weights ...) is printed as one
message with its fix and exits with code 2; nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from .. import backbones
from ..demo import add_demo_parser
from ..errors import AffCorrsError, InputError
from ..inputs import load_image
from ..library import prepare_library_support
from ..memory import AUTO, Memory
from ..provenance import __version__
from ..records import TransferResult
from ..results import write_transfer
from .args import add_memory_args, add_model_args, keypoint, memory_settings, model_from_args, part_pair
from .eval import add_eval_parser
from .info import add_info_parser
from .label import add_label_parser
from .library import add_library_arg, add_library_parser, library_support_args, memory_library
from .multitarget import add_arguments, run_many, targets_in
from .serve import add_serve_parser
from .sim import add_sim_parser
from .skill import add_skill_parser
from .stream import add_stream_parser

log = logging.getLogger("affcorrs")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="affcorrs",
        description="One-shot transfer of affordance regions (AffCorrs, CoRL 2022): segment, in a target "
        "image, the parts that correspond to annotated parts of a support image.",
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser(
        "transfer",
        help="transfer part masks from a support image to target images",
        description="Transfer each --part mask of SUPPORT_IMAGE to TARGET_IMAGE. Writes "
        "DIR/<NAME>.png (0/255 mask, target resolution), DIR/<NAME>_score.npy "
        "(float32 score map), DIR/overlay.png and DIR/result.json, atomically. "
        "With several targets (TARGET_IMAGE ... and/or --targets FOLDER) each one's "
        "files go into DIR/<target stem>/, DIR/summary.json lists them all, and the "
        "exit status is 1 when any target failed (the others are still written).",
    )
    t.add_argument(
        "support", metavar="SUPPORT_IMAGE", nargs="?", help="support (reference) image (left out with --support NAME)"
    )
    t.add_argument("target", metavar="TARGET_IMAGE", nargs="*", help="target image(s)")
    t.add_argument(
        "--part",
        action="append",
        type=part_pair("--part", "MASK.png", bare=True),
        metavar="NAME=MASK.png",
        help="a support part mask (repeatable), e.g. --part grasp=handle.png; with --support auto a bare "
        "NAME: a part to look for (default: every part of the library)",
    )
    t.add_argument(
        "--support",
        dest="support_name",
        metavar="NAME",
        help="a support from the library (`affcorrs library list`) instead of SUPPORT_IMAGE and --part: "
        "its masks, depth, keypoints, and its cached features; `auto`: the library as a memory (each part "
        "from its --top-k best-retrieved supports, their scores fused; docs/memory.md)",
    )
    add_memory_args(t)
    add_library_arg(t)
    t.add_argument(
        "--target-mask",
        metavar="MASK.png",
        help="target foreground mask (default: the backbone's saliency, or an image-based foreground)",
    )
    t.add_argument(
        "--target-depth",
        metavar="DEPTH.png",
        help="16-bit depth (mm) of the target, for a depth foreground when the backbone has no saliency "
        "and for the depth cue (config depth_weight > 0)",
    )
    t.add_argument(
        "--support-depth",
        metavar="DEPTH.png",
        help="16-bit depth (mm) of the support: its object frame and the depth cue (give both depths "
        "for the cue to count)",
    )
    t.add_argument(
        "--keypoint",
        action="append",
        type=keypoint,
        metavar="ROW,COL",
        help="support keypoint to transfer (repeatable); it must lie in a part mask",
    )
    t.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --support auto, a progress bar while the library's entries are described (a cold feature "
        "cache; default: when stderr is a terminal)",
    )
    add_model_args(t)
    add_arguments(t)
    t.add_argument("--out", required=True, metavar="DIR", help="output folder")

    b = sub.add_parser(
        "backbones",
        help="list the registered backbones",
        description="List backbone names, their weight sources and whether they have saliency.",
    )
    del b

    add_eval_parser(sub)  # the benchmark harness adds its own subcommand
    add_demo_parser(sub)
    add_skill_parser(sub)
    add_stream_parser(sub)  # rosbags is imported only when `affcorrs stream` runs
    add_sim_parser(sub)  # pybullet is imported only when `affcorrs sim` runs
    add_library_parser(sub)
    add_serve_parser(sub)
    add_label_parser(sub)  # pyarrow and Ray are imported only when `affcorrs label` runs
    add_info_parser(sub)
    return ap


def cmd_transfer(args: argparse.Namespace) -> int:
    if args.support_name == AUTO:
        return cmd_transfer_auto(args)
    bare = [n for n, v in args.part or [] if v is None]
    if bare:
        raise InputError(
            f"--part {bare[0]} names no mask",
            f"give --part {bare[0]}=MASK.png, or --support auto to take the part from the library",
        )
    targets = list(args.target)
    if args.support_name is not None and args.support is not None:  # --support NAME: every positional is a target
        targets.insert(0, args.support)
        args.support = None
    if args.targets is not None:
        targets += [str(p) for p in targets_in(args.targets)]
    many = len(targets) > 1 or args.targets is not None
    if many and (args.target_mask or args.target_depth):
        raise InputError(
            "--target-mask and --target-depth name one target's files, and several targets are given",
            "transfer those targets one at a time, or use AffCorrs.transfer_many(..., target_masks=..., "
            "depths=...) from Python",
        )
    if args.batch_size < 1:
        raise InputError(f"--batch-size must be >= 1, got {args.batch_size}", "use e.g. --batch-size 4")
    if args.support_name is not None:
        args.support, args.target = (targets[0] if targets else None), None
    else:
        args.target = targets[0] if targets else None
    lib, args.support, args.target = library_support_args(args, "SUPPORT_IMAGE", "TARGET_IMAGE")
    if lib is not None:
        lib.get(args.support_name).check_support().verify()  # a missing, broken or negative support fails first
    else:
        parts = dict(args.part)
        if len(parts) != len(args.part):
            raise InputError("a part name is given twice", "give each --part a distinct NAME")
    model, t_model = model_from_args(args)
    library = None
    if lib is not None:  # the support, its files and its features from one state of the library
        state = lib.state()
        support, entry = prepare_library_support(lib, model, args.support_name, state=state)
        library = state.provenance()
        parts = {n: f"library:{args.support_name}/{n}" for n in entry.parts}
        args.support = f"library:{args.support_name}"
    else:
        support = model.prepare_support(args.support, parts=parts, keypoints=args.keypoint, depth=args.support_depth)
    if many:
        inputs = {
            "support_image": str(args.support),
            "parts": {n: str(p) for n, p in parts.items()},
            "support_depth": args.support_depth,
            "library": library,
        }
        return run_many(model, support, targets, args.out, inputs=inputs, t_model=t_model, batch_size=args.batch_size)
    result = model.transfer(support, args.target, target_mask=args.target_mask, depth=args.target_depth)
    target = load_image(args.target, name="target image", max_pixels=model.config.max_pixels)
    inputs = {
        "support_image": str(args.support),
        "target_image": str(args.target),
        "parts": {n: str(p) for n, p in parts.items()},
        "target_mask": args.target_mask,
        "support_depth": args.support_depth,
        "target_depth": args.target_depth,
        "library": library,
    }
    write_transfer(args.out, target, support, result, inputs, t_model)
    print(f"wrote {', '.join(f'{n}.png' for n in parts)}, overlay.png, result.json to {args.out}")
    for n, f in result.foreground_fraction().items():
        print(f"  {part_line(result, n, f)}")
    return 0


def part_line(result: TransferResult, part: str, fraction: float) -> str:
    """The console's line of one part: ``PART: 12.3% of the target``, or ``PART: not found``
    (with the kept mask's share when ``--keep-absent`` kept it)."""
    if result.present(part):
        return f"{part}: {100 * fraction:.1f}% of the target"
    kept = bool(result.presence.get(part, {}).get("kept"))
    return f"{part}: not found" + (f" (mask kept: {100 * fraction:.1f}% of the target)" if kept else "")


def cmd_transfer_auto(args: argparse.Namespace) -> int:
    """``affcorrs transfer --support auto TARGET_IMAGE``: the library as a memory (:mod:`affcorrs.memory`)."""
    targets = [t for t in [args.support, *args.target] if t is not None]
    if args.targets is not None:
        targets += [str(p) for p in targets_in(args.targets)]
    if len(targets) != 1:
        raise InputError(
            f"--support auto takes one TARGET_IMAGE, got {len(targets)}",
            "run one target at a time (a shell loop), or name a support (--support NAME) for many targets",
        )
    clash = [f for f, v in (("--keypoint", args.keypoint), ("--support-depth", args.support_depth)) if v]
    if clash:
        raise InputError(
            f"{', '.join(clash)} cannot be combined with --support auto",
            "the library's supports bring their own keypoints and depth; drop " + ", ".join(clash),
        )
    given = [n for n, v in args.part or []]
    if any(v is not None for _, v in args.part or []):
        raise InputError(
            "with --support auto, --part names a part to look for, not a mask",
            "give --part NAME (e.g. --part grasp), or drop --support auto to use your own mask",
        )
    target_path = targets[0]
    settings = memory_settings(args)  # every option checked before the model loads
    lib, parts = memory_library(args.library, given, settings.top_k)
    model, t_model = model_from_args(args)
    memory = Memory(lib, model, settings, progress=sys.stderr.isatty() if args.progress is None else args.progress)
    # the target is loaded once, by the memory's describe; its pixels come back in the Target
    mt = memory.prepare_target(target_path, target_mask=args.target_mask, depth=args.target_depth)
    target = mt.target.image
    out = memory.transfer(mt, parts)
    result = out.result
    inputs = {
        "support_image": "auto",
        "target_image": str(target_path),
        "parts": {n: "auto" for n in parts},
        "target_mask": args.target_mask,
        "target_depth": args.target_depth,
    }
    write_transfer(args.out, target, None, result, inputs, t_model + memory.seconds.get("describe_entries", 0.0))
    print(f"wrote {', '.join(f'{n}.png' for n in parts)}, overlay.png, result.json to {args.out}")
    for n, f in result.foreground_fraction().items():
        hits = ", ".join(
            f"{h.entry}{'' if h.view == 'original' else ' (mirror)'} {h.score:.3f}" for h in out.supports(n)
        )
        print(f"  {part_line(result, n, f)}; from {hits}")
    return 0


def cmd_backbones(args: argparse.Namespace) -> int:  # noqa: ARG001
    for name in backbones.available():
        s = backbones.get_spec(name)
        print(f"{name:20s} {s.description}")
        print(f"{'':20s} saliency: {'CLS attention' if s.has_saliency else 'none (mask / depth / image foreground)'}")
        for src in s.weight_sources:
            print(f"{'':20s} weights: {src}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    if args.version:
        print(__version__)
        return 0
    if args.command is None:
        ap.print_help()
        return 2
    handlers = {"transfer": cmd_transfer, "backbones": cmd_backbones}
    try:
        code = handlers[args.command](args) if args.command in handlers else args.func(args)
        sys.stdout.flush()  # a closed pipe (`affcorrs library show X | head`) surfaces here, not at exit
        return code
    except BrokenPipeError:
        # the reader went away: stop quietly, as other command-line tools do (128 + SIGPIPE)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 141
    except AffCorrsError as exc:
        print(f"affcorrs: error: {exc.message}", file=sys.stderr)
        if exc.hint:
            print(f"  fix: {exc.hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        print("affcorrs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
