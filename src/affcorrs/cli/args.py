"""argparse value types shared by the subcommands (no heavy imports)."""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from typing import Any

from .. import backbones
from ..config import CROPS, PRECISIONS, RUNTIMES, read_config_file
from ..errors import InputError
from ..library.store import check_part_name
from ..memory import MemorySettings
from ..pipeline import AffCorrs
from ..scenes import OBJECT_RULES
from ..skills.fusion import FusionConfig


def keypoint(text: str) -> tuple[float, float]:
    """``ROW,COL`` pixel coordinates (``--keypoint``)."""
    try:
        r, c = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--keypoint expects ROW,COL pixels, got {text!r}") from None
    return r, c


def part_pair(flag: str, what: str, bare: bool = False) -> Callable[[str], tuple[str, str | None]]:
    """An argparse type for ``PART=VALUE`` options (``--part grasp=handle.png``, ``--skill
    grasp=contain``): the part name passes :func:`affcorrs.library.store.check_part_name` (the one
    part-name rule) and the value is not empty.  With ``bare`` a lone ``PART`` is accepted too,
    as ``(PART, None)`` (``--support auto --part grasp``: which parts to look for)."""

    def parse(text: str) -> tuple[str, str | None]:
        if "=" not in text:
            if bare:
                try:
                    return check_part_name(text), None
                except InputError as exc:
                    raise argparse.ArgumentTypeError(f"{exc.message}: {exc.hint}") from None
            raise argparse.ArgumentTypeError(f"{flag} expects PART={what}, got {text!r}")
        name, val = text.split("=", 1)
        try:
            check_part_name(name)
        except InputError as exc:
            raise argparse.ArgumentTypeError(f"{exc.message}: {exc.hint}") from None
        if not val:
            raise argparse.ArgumentTypeError(f"{flag} {name}= needs a {what}")
        return name, val

    return parse


def add_memory_args(
    p: argparse.ArgumentParser,
    group: argparse._ArgumentGroup | None = None,
    defaults: MemorySettings | None = None,
    scene: bool = False,
) -> None:
    """The options of ``--support auto``, one per :class:`~affcorrs.memory.MemorySettings`
    field with its help (``--top-k``, ``--fusion``, ``--views``, ``--rerank``, ``--rerank-n``,
    ``--keep-absent``;
    ``scene``: also ``--vote-k``), into ``group`` (default: a new group of ``p``), with the
    defaults of ``defaults`` (default ``MemorySettings()``; the scene commands pass
    :meth:`~affcorrs.memory.MemorySettings.scene`).  :func:`memory_settings` reads them back."""
    d = defaults if defaults is not None else MemorySettings()
    g = group if group is not None else p.add_argument_group("memory (--support auto)")
    for f in dataclasses.fields(MemorySettings):
        md = f.metadata
        if md.get("cli") is False or (md.get("scene") and not scene):
            continue
        default = getattr(d, f.name)
        kw: dict[str, Any] = {"dest": f.name, "default": default, "help": f"{md['help']} (default {default})"}
        if md.get("bool"):
            g.add_argument(md["flag"], action=argparse.BooleanOptionalAction, **kw)
            continue
        if "choices" in md:
            kw["choices"] = md["choices"]
        else:
            kw["type"] = int
        if "metavar" in md:
            kw["metavar"] = md["metavar"]
        g.add_argument(md["flag"], **kw)


def memory_settings(args: argparse.Namespace, base: MemorySettings | None = None) -> MemorySettings:
    """The :class:`~affcorrs.memory.MemorySettings` of a command line's :func:`add_memory_args`
    options (the others from ``base``, default ``MemorySettings()``).

    Raises:
        InputError: an option's value is not allowed (it names the option and the fix).
    """
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(MemorySettings) if hasattr(args, f.name)}
    return MemorySettings.from_dict(values, base)


def add_backbone_arg(p: argparse.ArgumentParser) -> None:
    """``--backbone NAME|auto`` (default ``auto``: :func:`affcorrs.backbones.resolve_auto`)."""
    p.add_argument(
        "--backbone",
        default="auto",
        help="backbone registry name (`affcorrs backbones` lists them); default auto: dino_vits8 (the "
        "paper's) when its weights can be had (--weights, $AFFCORRS_WEIGHTS, the hub cache, a "
        "reachable hub), else the offline backbone docs/backbones.md recommends",
    )


def add_endpoint_arg(p: argparse.ArgumentParser) -> None:
    """``--endpoint-url URL``: the S3-compatible store of the command's ``s3://`` URLs (the keys
    come from the AWS environment: docs/labelling.md)."""
    p.add_argument(
        "--endpoint-url",
        metavar="URL",
        help="the S3-compatible object store (MinIO, Ceph, SeaweedFS, e.g. http://127.0.0.1:8333) of the s3:// "
        "URLs; default $AWS_ENDPOINT_URL_S3 or $AWS_ENDPOINT_URL, else AWS. The keys come from "
        "AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY or AWS_PROFILE and are never recorded",
    )


def add_model_args(
    p: argparse.ArgumentParser, backbone: bool = True, crf: bool = True, weights_help: str | None = None
) -> None:
    """The model options every model-loading command shares: ``--backbone`` (unless the command
    has its own default), ``--weights``, ``--config``, ``--device``, ``--precision``, ``--runtime``,
    ``--crop`` and ``--no-crf`` (:func:`config_from_args` folds the last four into the config)."""
    if backbone:
        add_backbone_arg(p)
    p.add_argument(
        "--weights",
        metavar="FILE",
        help=weights_help
        or "local weights file (.pth official DINO/DINOv2 layout, timm state dict or "
        ".safetensors); default $AFFCORRS_WEIGHTS, else the backbone's own source",
    )
    p.add_argument(
        "--config", metavar="FILE", help="YAML/JSON config overriding the defaults (unknown keys are errors)"
    )
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        help="what the backbone computes in (config key precision; default: the config's, else the "
        "backbone's calibration, else auto): auto = bf16 where the device computes it natively (a CPU "
        "with AMX or AVX512-BF16, a CUDA device that supports it), else fp32; fp16 on CUDA only. "
        "`affcorrs info` says what auto picks here",
    )
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        help="what runs the backbone forward (config key runtime; default: the config's, else auto): auto = "
        "the runtime measured fastest for the backbone on this CPU, else torch; onnxruntime / openvino run "
        "an fp32 graph of it exported once and cached in $AFFCORRS_CACHE/graphs, on the CPU (pip install "
        "'affcorrs[onnx]' / 'affcorrs[openvino]'). `affcorrs info` says what auto picks here",
    )
    p.add_argument(
        "--crop",
        choices=CROPS,
        help="what the backbone sees (config key crop; default: the config's, else none): none = the whole "
        "image; object = the object's box plus a margin (a target mask, the depth or image foreground; a "
        "support's object and parts), its descriptors painted back at their places. A target whose "
        "foreground is a ViT's own CLS-attention saliency is seen whole",
    )
    if crf:
        p.add_argument("--no-crf", action="store_true", help="threshold the scores instead of running the dense CRF")


def config_from_args(args: argparse.Namespace) -> dict:
    """The ``--config`` file (if any) with ``--precision``, ``--runtime``, ``--crop`` and ``--no-crf``
    applied, as a mapping for ``resolve_config`` (``--precision`` overrides the file's ``precision``,
    or its retired ``bf16``; ``--runtime`` its ``runtime``; ``--crop`` its ``crop``)."""
    cfg = read_config_file(args.config) if getattr(args, "config", None) else {}
    if getattr(args, "precision", None) is not None:
        cfg = {**{k: v for k, v in cfg.items() if k != "bf16"}, "precision": args.precision}
    if getattr(args, "runtime", None) is not None:
        cfg = {**cfg, "runtime": args.runtime}
    if getattr(args, "crop", None) is not None:
        cfg = {**cfg, "crop": args.crop}
    if getattr(args, "no_crf", False):
        cfg = {**cfg, "crf": False}
    return cfg


def resolve_backbone(name: str, weights: str | None) -> str:
    """The registry name ``--backbone`` stands for; ``auto`` is resolved here, and what it chose
    (and why) goes to stderr, so every output names a real backbone."""
    import sys

    if name != backbones.AUTO:  # backbones.resolve_auto is looked up per call (tests replace it)
        return name
    chosen, why = backbones.resolve_auto(weights)
    print(f"affcorrs: --backbone auto -> {chosen} ({why})", file=sys.stderr)
    return chosen


def parse_object_rule(text: str) -> dict:
    """``--object-rule``: ``RULE[,SKILL=RULE...]`` -> SceneConfig's ``object_rule`` and ``rule_by_skill``.

    Raises:
        InputError: an unknown rule, or more than one rule without a skill.
    """
    default, by = "shape", []
    bare = 0
    for item in (t.strip() for t in str(text).split(",")):
        skill, _, rule = item.rpartition("=")
        if rule not in OBJECT_RULES or (skill == "" and "=" in item):
            raise InputError(
                f"--object-rule: {item!r} is not RULE or SKILL=RULE with a known rule",
                f"the rules are {list(OBJECT_RULES)}, e.g. --object-rule shape,contain=shape+buddies",
            )
        if skill:
            by.append((skill, rule))
        else:
            bare += 1
            default = rule
    if bare > 1:
        raise InputError(
            f"--object-rule: {text!r} names more than one rule for every part", "give one RULE, then SKILL=RULE entries"
        )
    return {"object_rule": default, "rule_by_skill": tuple(by)}


def model_from_args(args: argparse.Namespace) -> tuple[AffCorrs, float]:
    """The model of ``--backbone/--weights/--config/--no-crf/--device`` and the seconds it took to load."""
    t0 = time.perf_counter()
    model = AffCorrs.from_pretrained(
        resolve_backbone(args.backbone, args.weights),
        weights=args.weights,
        config=config_from_args(args),
        device=args.device,
    )
    return model, time.perf_counter() - t0


def add_voxel_arg(p: Any) -> None:
    """``--voxel M``: the side of the fusion's voxels (:class:`~affcorrs.skills.fusion.FusionConfig`)."""
    d = FusionConfig().voxel_m
    p.add_argument(
        "--voxel", type=float, default=d, metavar="M", help=f"side of the fusion's voxels in metres (default {d:g})"
    )
