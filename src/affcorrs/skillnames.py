"""The skills' names, and which part name binds to which skill (paper Section 3.2: "a stack of
skills S_i(o_aff) associated with manually annotated parts", transferred with the parts).

The names live here, below the library that checks a support's bindings against them; the
functions that implement the skills are :data:`affcorrs.skills.registry.SKILLS`, and
:func:`affcorrs.skills.registry.register` adds a skill's name here and its function there.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import MappingProxyType

from .errors import SkillError

__all__ = ["BUILTIN_SKILLS", "DEFAULT_BINDINGS", "NONE", "add_skill_name", "bind", "remove_skill_name", "skill_names"]

#: the skills every install has (:mod:`affcorrs.skills.grasp`, :mod:`affcorrs.skills.contain`)
BUILTIN_SKILLS: tuple[str, ...] = ("grasp", "contain")
#: the override that unbinds a part (``--skill PART=none``)
NONE = "none"
#: part name -> skill name (the UMD affordances that have a skill here); ``_`` and ``-`` equivalent
DEFAULT_BINDINGS: Mapping[str, str] = MappingProxyType({"grasp": "grasp", "wrap-grasp": "grasp", "contain": "contain"})

_names: set[str] = set(BUILTIN_SKILLS)


def skill_names() -> list[str]:
    """Every registered skill's name, sorted."""
    return sorted(_names)


def add_skill_name(name: str) -> None:
    """Register a skill's name (what :func:`affcorrs.skills.registry.register` calls).

    Raises:
        SkillError: ``name`` is not a non-empty string or is ``none``.
    """
    if not isinstance(name, str) or not name.strip() or name == NONE:
        raise SkillError(f"skill name {name!r} is not valid", f"name a skill with a non-empty word other than {NONE!r}")
    _names.add(name)


def remove_skill_name(name: str) -> None:
    """Forget a registered skill's name (the built-in skills stay).

    Raises:
        SkillError: ``name`` is a built-in skill.
    """
    if name in BUILTIN_SKILLS:
        raise SkillError(f"skill {name!r} is built in", "register another function under its name instead")
    _names.discard(name)


def bind(parts: Sequence[str], overrides: Mapping[str, str] | None = None) -> dict[str, str]:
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
        if s == NONE:
            out.pop(p, None)
        elif s not in _names:
            raise SkillError(f"--skill {p}={s}: unknown skill {s!r}", f"the skills are {skill_names()} (or {NONE})")
        else:
            out[p] = s
    return out
