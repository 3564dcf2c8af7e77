"""argparse value types shared by the subcommands (no heavy imports)."""

from __future__ import annotations

import argparse


def keypoint(text: str) -> tuple[float, float]:
    """``ROW,COL`` pixel coordinates (``--keypoint``)."""
    try:
        r, c = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--keypoint expects ROW,COL pixels, got {text!r}") from None
    return r, c


def add_backbone_arg(p: argparse.ArgumentParser) -> None:
    """``--backbone NAME|auto`` (default ``auto``: :func:`affcorrs.backbones.resolve_auto`)."""
    p.add_argument("--backbone", default="auto",
                   help="backbone registry name (`affcorrs backbones` lists them); default auto: dino_vits8 (the "
                        "paper's) when its weights can be had (--weights, $AFFCORRS_WEIGHTS, the hub cache, a "
                        "reachable hub), else the offline backbone the README recommends")


def resolve_backbone(name: str, weights: str | None) -> str:
    """The registry name ``--backbone`` stands for; ``auto`` is resolved here, and what it chose
    (and why) goes to stderr, so every output names a real backbone."""
    import sys

    from .backbones import AUTO, resolve_auto

    if name != AUTO:
        return name
    chosen, why = resolve_auto(weights)
    print(f"affcorrs: --backbone auto -> {chosen} ({why})", file=sys.stderr)
    return chosen


def parse_object_rule(text: str) -> dict:
    """``--object-rule``: ``RULE[,SKILL=RULE...]`` -> SceneConfig's ``object_rule`` and ``rule_by_skill``.

    Raises:
        InputError: an unknown rule, or more than one rule without a skill.
    """
    from .errors import InputError
    from .scenes import OBJECT_RULES

    default, by = "shape", []
    bare = 0
    for item in (t.strip() for t in str(text).split(",")):
        skill, _, rule = item.rpartition("=")
        if rule not in OBJECT_RULES or (skill == "" and "=" in item):
            raise InputError(f"--object-rule: {item!r} is not RULE or SKILL=RULE with a known rule",
                             f"the rules are {list(OBJECT_RULES)}, e.g. --object-rule shape,contain=shape+buddies")
        if skill:
            by.append((skill, rule))
        else:
            bare += 1
            default = rule
    if bare > 1:
        raise InputError(f"--object-rule: {text!r} names more than one rule for every part",
                         "give one RULE, then SKILL=RULE entries")
    return {"object_rule": default, "rule_by_skill": tuple(by)}
