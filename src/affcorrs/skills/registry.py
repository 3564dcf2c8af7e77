"""Skills by name: the functions behind the names of :mod:`affcorrs.skillnames` (where the
part -> skill binding, :func:`~affcorrs.skillnames.bind`, lives, below the library).

Adding a skill is adding one function ``f(mask, depth_m, camera, part=..., config=...)``
(``depth_m`` in metres) returning an object with ``to_dict()``, with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from ..camera import Camera
from ..errors import SkillError
from ..skillnames import DEFAULT_BINDINGS, add_skill_name, bind, remove_skill_name, skill_names
from .contain import contain_from_points, contain_point
from .grasp import grasp_from_points, grasp_pose
from .points import SkillConfig

__all__ = [
    "DEFAULT_BINDINGS",
    "POINT_SKILLS",
    "SKILLS",
    "SkillFn",
    "SkillResult",
    "bind",
    "register",
    "run_point_skill",
    "run_skill",
    "unregister",
]


class SkillResult(Protocol):
    """What a skill returns (:class:`~affcorrs.skills.grasp.Grasp`, :class:`~affcorrs.skills.contain.Contain`):
    an object with ``to_dict()``."""

    def to_dict(self) -> dict: ...


SkillFn = Callable[..., SkillResult]

#: skill name -> function(mask, depth_m, camera, part=..., config=...); its names are
#: :func:`affcorrs.skillnames.skill_names`
SKILLS: dict[str, SkillFn] = {"grasp": grasp_pose, "contain": contain_point}
#: skill name -> function(points, part=..., config=...) on a part's ``(n, 3)`` world points (the
#: fused cloud of several views, :mod:`affcorrs.skills.fusion`)
POINT_SKILLS: dict[str, SkillFn] = {"grasp": grasp_from_points, "contain": contain_from_points}


def register(name: str, fn: SkillFn, points: SkillFn | None = None) -> None:
    """Add (or replace) a skill: its name for :func:`~affcorrs.skillnames.bind`, its function here,
    and optionally its form on world points (for fused views)."""
    add_skill_name(name)
    SKILLS[name] = fn
    if points is not None:
        POINT_SKILLS[name] = points


def unregister(name: str) -> None:
    """Remove a registered skill (SkillError for a built-in one)."""
    remove_skill_name(name)
    SKILLS.pop(name, None)
    POINT_SKILLS.pop(name, None)


def run_skill(
    skill: str, mask: np.ndarray, depth_m: np.ndarray, camera: Camera, part: str, config: SkillConfig | None = None
) -> SkillResult:
    """Run the skill ``skill`` on ``part``'s ``(H, W)`` bool mask and the ``(H, W)`` depth in metres
    (:func:`affcorrs.inputs.load_depth` with the camera's ``depth_scale``; 0 / NaN invalid)."""
    if skill not in SKILLS:
        raise SkillError(f"unknown skill {skill!r}", f"the skills are {skill_names()}")
    return SKILLS[skill](mask, depth_m, camera, part=part, config=config)


def run_point_skill(skill: str, points: np.ndarray, part: str, config: SkillConfig | None = None) -> SkillResult:
    """Run the skill ``skill`` on ``part``'s ``(n, 3)`` world points (metres, world z up)."""
    if skill not in POINT_SKILLS:
        raise SkillError(
            f"skill {skill!r} has no form on a point cloud, so it cannot act on fused views",
            f"the skills on points are {sorted(POINT_SKILLS)}; register one with register(name, fn, points=...)",
        )
    return POINT_SKILLS[skill](points, part=part, config=config)
