"""The simulated memory of ``--method affcorrs-memory``: its entries, and that it never holds a
trial's own objects; one end-to-end memory trial per skill (slow)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from affcorrs.memory import MemorySettings
from affcorrs.sim.memory import (
    MEMORY_SEED,
    excluded_entries,
    memory_objects,
    same_object,
)
from affcorrs.sim.objects import CONTAINERS, DISTRACTORS, KINDS, TOOLS
from affcorrs.sim.report import CELLS
from affcorrs.sim.worlds import sample_scene, support_scene

#: the reported seed 0, the development seeds 1 and 2, the confirmation seeds 7 and 13
SEEDS = (0, 1, 2, 7, 13)


def _trial_specs(seed: int, trials: int):
    for skill, setting in CELLS:
        for t in range(trials):
            try:
                scene = sample_scene(skill, setting, seed, t)
            except RuntimeError:  # a scene that cannot be placed is never run either
                continue
            for pl in scene.objects:
                yield (skill, setting, t), pl.spec


def test_memory_objects_cover_every_kind_with_their_parts():
    objs = memory_objects(2)
    assert [o.kind for o in objs] == [k for k in KINDS for _ in range(2)]
    assert {o.part for o in objs if o.kind in TOOLS} == {"grasp"}
    assert {o.part for o in objs if o.kind in CONTAINERS} == {"contain"}
    assert {o.part for o in objs if o.kind in DISTRACTORS} == {None}
    assert len({o.name for o in objs}) == len(objs)
    # deterministic, and the same object whatever per_kind says
    again = memory_objects(3)
    assert all(same_object(a.spec, b.spec) and a.yaw == b.yaw for a, b in zip(objs[:2], again[:2]))
    with pytest.raises(ValueError):
        memory_objects(0)


#: (seed, trials per cell): the fast tier draws the first 10 trials of the reported seed; the slow
#: tier the first 50 of every seed (placing the scenes is the cost)
_DISJOINT = [(0, 10)] + [pytest.param(seed, 50, marks=pytest.mark.slow) for seed in SEEDS]


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "trials"), _DISJOINT)
def test_the_memory_never_holds_a_trials_object(seed, trials):
    """No memory entry is the same object (kind and parameters) as any object of the first
    ``trials`` trials of any cell of the seed, nor as the simulator's supports; nor the same size
    alone (params rounded as recorded) together with the same colours."""
    objs = memory_objects(3)
    specs = list(_trial_specs(seed, trials))
    assert len(specs) > 6 * trials
    specs += [(("support", s), support_scene(s).objects[0].spec) for s in ("grasp", "contain")]
    clashes = [(o.name, where) for o in objs for where, s in specs if same_object(o.spec, s)]
    assert clashes == []
    assert excluded_entries(objs, [s for _, s in specs]) == []
    # the exact parameters: no entry shares its size with an object of the trials either
    assert not [o.name for o in objs for _, s in specs if o.kind == s.kind and o.spec.params == s.params]


def test_same_object_and_exclusion():
    a, b = memory_objects(2)[:2]
    assert same_object(a.spec, a.spec) and not same_object(a.spec, b.spec)
    # an object of a trial equal to an entry would be dropped from that trial's memory
    assert excluded_entries([a, b], [b.spec]) == [b.name]
    assert MEMORY_SEED not in SEEDS


#: the kinds rendered: one tool, one container and one distractor in the fast tier, every kind in the
#: slow tier (a render each)
_RENDERED = [
    pytest.param(("screwdriver", "mug", "box"), id="one-per-role"),
    pytest.param(KINDS, id="every-kind", marks=pytest.mark.slow),
]


@pytest.mark.slow
@pytest.mark.parametrize("kinds", _RENDERED)
def test_memory_library_renders_every_entry_with_its_part(tmp_path, kinds):
    """The library (no model needed): every entry rendered as the supports are, positives with
    a non-empty part mask inside the object, negatives flagged, pixels unlike the supports'."""
    pytest.importorskip("pybullet")
    from affcorrs.library.store import Library
    from affcorrs.sim.camera import DEFAULT_CAMERA
    from affcorrs.sim.memory import build_library
    from affcorrs.sim.trials import SimContext, render_support

    assert all(set(kinds) & set(role) for role in (TOOLS, CONTAINERS, DISTRACTORS))  # a part of each kind
    objs = memory_objects(1, kinds)
    ctx = SimContext.create()
    try:
        lib, shas = build_library(ctx.world, ctx.camera, tmp_path / "lib", objs)
        sup_px = set()
        for skill in ("grasp", "contain"):
            r, _, (r0, c0, r1, c1) = render_support(ctx, skill)
            sup_px.add(hashlib.sha256(np.ascontiguousarray(r.rgb[r0:r1, c0:c1]).tobytes()).hexdigest())
    finally:
        ctx.close()
    assert DEFAULT_CAMERA.width == 480
    lib = Library(tmp_path / "lib")
    assert sorted(lib.names()) == sorted(o.name for o in objs)
    pixels = set()
    for o in objs:
        e = lib.get(o.name)
        assert e.cls == o.kind and e.negative == (o.part is None) and e.has_depth
        img = e.load_image()
        pixels.add(hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest())
        if o.part is not None:
            m = e.load_masks()[o.part]
            assert list(e.load_masks()) == [o.part] and 20 < m.sum() < m.size / 2
    assert len(pixels) == len(objs) and not (pixels & sup_px)
    assert len(set(shas.values())) == len(objs)


@pytest.mark.slow
@pytest.mark.parametrize("skill", ["grasp", "contain"])
def test_sim_run_one_memory_trial(tmp_path, skill):
    """``affcorrs sim run --method affcorrs-memory`` end to end on two trials (intra, inter) with a
    one-object-per-kind memory: the record names the supports that took part, all from the memory,
    none excluded."""
    pytest.importorskip("pybullet")
    from affcorrs.cli import main

    out = tmp_path / skill
    args = ["sim", "run", "--skill", skill, "--setting", "single", "--trials", "2", "--seed", "0"]
    args += ["--method", "affcorrs-memory", "--memory-per-kind", "1", "--no-pictures", "--out", str(out)]
    args += ["--memory-dir", str(tmp_path / "mem")]
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (s["method"], s["backbone"], s["trials"]) == ("affcorrs-memory", "vgg16_hed", 2)
    assert s["provenance"]["memory"]["entries"] == len(KINDS)
    names = {o.name for o in memory_objects(1)}
    for i in range(2):
        rec = json.loads((out / "trials" / f"trial_{i:03d}.json").read_text())
        mem = rec["memory"]
        assert mem["top_k"] == 3 and mem["vote_k"] == 5 and mem["excluded_as_trial_objects"] == []
        assert mem["supports_used"] and set(mem["supports_used"]) <= names
        part = "grasp" if skill == "grasp" else "contain"
        kinds = TOOLS if skill == "grasp" else CONTAINERS
        assert all(n.split("_")[1] in kinds for n in mem["supports_used"])
        for o in rec["objects"]:
            if o["parts"]:
                assert o["parts"][part]["memory_share"] is not None
                assert len(o["parts"][part]["supports"]) == 3
    rec0 = json.loads((out / "trials" / "trial_000.json").read_text())
    assert rec0["accepted"] == rec0["outcome"]["targets"]  # the support class alone: found and accepted


def test_memory_flags_and_the_table_row(tmp_path):
    """``--method affcorrs-memory`` and its flags parse; ``sim table`` accepts it among the methods;
    table.md shows its row beside the oracle's."""
    import argparse

    from affcorrs.cli.sim import _context, add_sim_parser
    from affcorrs.sim.report import write_table

    ap = argparse.ArgumentParser()
    add_sim_parser(ap.add_subparsers(dest="cmd"))
    a = ap.parse_args(
        ["sim", "run", "--skill", "grasp", "--setting", "single", "--method", "affcorrs-memory"] + ["--out", "x"]
    )
    d = MemorySettings.scene()  # the scene step's defaults
    assert (a.top_k, a.fusion, a.views, a.rerank, a.rerank_n, a.vote_k, a.memory_per_kind, a.memory_dir) == (
        d.top_k,
        d.fusion,
        d.views,
        d.rerank,
        d.rerank_n,
        5,
        2,
        None,
    )
    t = ap.parse_args(["sim", "table", "--methods", "affcorrs,affcorrs-memory,whole-object,oracle", "--out", "x"])
    assert t.methods.split(",")[1] == "affcorrs-memory"

    def s(method, k, prov=None):
        return {
            "skill": "grasp",
            "setting": "single",
            "method": method,
            "backbone": "vgg16_hed" if method.startswith("affcorrs") else None,
            "seed": 0,
            "trials": 10,
            "successes": k,
            "rate": k / 10,
            "wilson95": [0.0, 1.0],
            "failure_modes": {},
            "provenance": prov,
        }

    mem = {"entries": 22, "top_k": 3, "fusion": "weighted", "views": "original", "vote_k": 5}
    text = write_table(tmp_path, [s("affcorrs-memory", 9, {"memory": mem}), s("oracle", 10)], 1.0)
    rows = [r for r in text.splitlines() if r.startswith("| sim:")]
    assert rows[0].startswith("| sim: AffCorrs memory (vgg16_hed, weights: -, memory of 22 entries, top-3 weighted")
    assert rows[1].startswith("| sim: oracle") and len(rows) == 2
    pytest.importorskip("pybullet")
    ctx = _context(a, None)
    try:
        assert ctx.memory_settings == d
    finally:
        ctx.close()
