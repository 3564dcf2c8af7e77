"""Skills by name, and which part name binds to which skill (paper Section 3.2: "a stack of
skills S_i(o_aff) associated with manually annotated parts", transferred with the parts).

Adding a skill is adding one function ``f(mask, depth, camera, part=..., config=...)``
returning an object with ``to_dict()``, with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

import numpy as np

from ..errors import SkillError
from .camera import Camera
from .contain import contain_point
from .grasp import grasp_pose
from .points import SkillConfig

__all__ = ["DEFAULT_BINDINGS", "SKILLS", "SkillFn", "SkillResult", "bind", "register", "run_skill"]


class SkillResult(Protocol):
    """What a skill returns (:class:`~affcorrs.skills.grasp.Grasp`, :class:`~affcorrs.skills.contain.Contain`):
    an object with ``to_dict()``."""

    def to_dict(self) -> dict: ...


SkillFn = Callable[..., SkillResult]

#: skill name -> function(mask, depth, camera, part=..., config=...)
SKILLS: dict[str, SkillFn] = {"grasp": grasp_pose, "contain": contain_point}

#: part name -> skill name (the UMD affordances that have a skill here)
DEFAULT_BINDINGS: dict[str, str] = {"grasp": "grasp", "wrap-grasp": "grasp", "contain": "contain"}


def register(name: str, fn: SkillFn) -> None:
    """Add (or replace) a skill."""
    SKILLS[name] = fn


def bind(parts: list[str] | tuple[str, ...], overrides: Mapping[str, str] | None = None) -> dict[str, str]:
    """Part name -> skill name: the defaults (``grasp``, ``wrap-grasp`` -> grasp; ``contain`` ->
    contain; ``_`` and ``-`` equivalent), with ``overrides`` (``--skill PART=SKILL``) on top.
    Parts bound to nothing get no skill; ``SKILL = none`` unbinds.

    Raises:
        SkillError: an override names an unknown part or skill.
    """
    out: dict[str, str] = {}
    for p in parts:
        key = p.strip().lower().replace("_", "-")
        if key in DEFAULT_BINDINGS:
            out[p] = DEFAULT_BINDINGS[key]
    for p, s in (overrides or {}).items():
        if p not in parts:
            raise SkillError(f"--skill {p}={s}: there is no part {p!r}", f"the parts are {list(parts)}")
        if s == "none":
            out.pop(p, None)
        elif s not in SKILLS:
            raise SkillError(f"--skill {p}={s}: unknown skill {s!r}", f"the skills are {sorted(SKILLS)} (or none)")
        else:
            out[p] = s
    return out


def run_skill(
    skill: str, mask: np.ndarray, depth: np.ndarray, camera: Camera, part: str, config: SkillConfig | None = None
) -> SkillResult:
    """Run the skill ``skill`` on ``part``'s ``(H, W)`` mask and the ``(H, W)`` raw depth."""
    if skill not in SKILLS:
        raise SkillError(f"unknown skill {skill!r}", f"the skills are {sorted(SKILLS)}")
    return SKILLS[skill](mask, depth, camera, part=part, config=config)
