"""The skills' names and the part -> skill binding (:mod:`affcorrs.skillnames`), below the library."""

from __future__ import annotations

import pytest

from affcorrs import SkillError
from affcorrs.skillnames import BUILTIN_SKILLS, DEFAULT_BINDINGS, add_skill_name, bind, remove_skill_name, skill_names


def test_default_bindings_and_overrides():
    assert bind(["grasp", "wrap_grasp", "contain", "cut"]) == {
        "grasp": "grasp",
        "wrap_grasp": "grasp",
        "contain": "contain",
    }
    assert bind(["grasp", "opening"], {"opening": "contain", "grasp": "none"}) == {"opening": "contain"}
    with pytest.raises(SkillError, match="unknown skill 'poke'"):
        bind(["grasp"], {"grasp": "poke"})
    with pytest.raises(SkillError, match="no part 'lid'"):
        bind(["grasp"], {"lid": "grasp"})


def test_a_registered_name_binds_until_it_is_removed():
    add_skill_name("poke")
    try:
        assert bind(["grasp"], {"grasp": "poke"}) == {"grasp": "poke"}
        assert "poke" in skill_names()
    finally:
        remove_skill_name("poke")
    with pytest.raises(SkillError, match=r"(?s)unknown skill 'poke'.*the skills are \['contain', 'grasp'\]"):
        bind(["grasp"], {"grasp": "poke"})


@pytest.mark.parametrize("name", ["", "  ", "none", 3])
def test_bad_skill_names_are_refused(name):
    with pytest.raises(SkillError, match="is not valid"):
        add_skill_name(name)


def test_builtins_stay():
    with pytest.raises(SkillError, match="built in"):
        remove_skill_name("grasp")
    assert set(BUILTIN_SKILLS) <= set(skill_names())
    assert set(DEFAULT_BINDINGS.values()) <= set(BUILTIN_SKILLS)


@pytest.mark.slow  # a Python subprocess (imports torch): seconds; the layers contract (tests/test_layout.py) checks the imports statically in the fast tier
def test_the_library_binds_without_the_skills_package():
    """library/store.py checks bindings with this module: nothing of affcorrs.skills is imported."""
    import subprocess
    import sys

    code = (
        "import sys; import affcorrs.library.store; "
        "bad = sorted(m for m in sys.modules if m.startswith('affcorrs.skills')); print(bad); assert not bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
