"""The memory's presence rule: its evidence, its fit, its file, and its use by Memory.transfer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from affcorrs.errors import ConfigError
from affcorrs.memory import Memory, MemorySettings, core
from affcorrs.memory.presence import (
    FEATURES,
    PresenceRule,
    balanced_accuracy,
    best_threshold,
    fit_rule,
    load_rules,
    presence_features,
    rule_for,
)
from helpers.scenes import make_scene


def test_presence_features_by_hand():
    ev = presence_features(0.4, 0.7, 0.9, 0.3, 0.0625, 50, 200, [{"qt": 0.5, "tr": 0.2}, {"qt": 0.7, "tr": 0.4}])
    assert ev == pytest.approx(
        {"vote": 0.4, "sim_gap": -0.2, "margin": 0.2375, "cover": 0.25, "qt": 0.6, "tr": 0.3}, abs=1e-12
    )
    assert tuple(ev) == FEATURES
    empty = presence_features(1.0, 0.5, 0.5, 0.0, 0.1, 0, 0, [])
    assert empty["cover"] == 0.0 and empty["qt"] == 0.0 and empty["sim_gap"] == 0.0
    with pytest.raises(ValueError, match="share"):
        presence_features(1.5, 0, 0, 0, 0, 0, 1, [])


def test_balanced_accuracy_counts_both_errors():
    d = np.array([1, 1, 0, 0, 1, 0], bool)
    t = np.array([1, 0, 0, 1, 1, 0], bool)
    r = balanced_accuracy(d, t)
    assert (r["tp"], r["fp"], r["tn"], r["fn"]) == (2, 1, 2, 1)
    assert r["precision"] == pytest.approx(2 / 3) and r["recall"] == pytest.approx(2 / 3)
    assert r["specificity"] == pytest.approx(2 / 3) and r["balanced_accuracy"] == pytest.approx(2 / 3)
    only_pos = balanced_accuracy(np.array([True, False]), np.array([True, True]))
    assert math.isnan(only_pos["specificity"]) and only_pos["balanced_accuracy"] == 0.5
    with pytest.raises(ValueError, match="length"):
        balanced_accuracy(np.ones(2, bool), np.ones(3, bool))


def test_best_threshold_splits_separable_probabilities_at_the_gap():
    p = np.array([0.1, 0.2, 0.6, 0.9])
    y = np.array([False, False, True, True])
    assert best_threshold(p, y) == pytest.approx(0.4)
    # all ties: every threshold is as good; the one nearest 0.5
    assert best_threshold(np.array([0.3, 0.3]), np.array([True, False])) in (0.0, 1.0)


def test_fit_rule_separates_separable_rows_and_is_deterministic():
    rng = np.random.default_rng(0)
    y = np.arange(40) % 2 == 0
    x = rng.normal(size=(40, len(FEATURES)))
    x[:, 0] = np.where(y, 0.8, 0.1) + 0.05 * rng.normal(size=40)  # vote tells them apart
    a, b = fit_rule(x, y), fit_rule(x, y)
    assert a == b
    assert ((a.probabilities(x) >= a.threshold) == y).all()
    assert a.weights[0] > 0  # more votes, more present
    with pytest.raises(ValueError, match="present and absent"):
        fit_rule(x, np.ones(40, bool))
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        fit_rule(x[:, :2], y)


def test_a_rule_round_trips_and_a_malformed_one_is_refused():
    r = PresenceRule(("vote", "margin"), (0.5, 0.0), (0.2, 0.1), (3.0, 1.0), -0.5, 0.4, 8, {"data": "x"})
    back = PresenceRule.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back.to_dict() == r.to_dict()
    assert r.decide({"vote": 0.5, "margin": 0.0}) == (False, pytest.approx(1 / (1 + math.exp(0.5))))  # 0.378 < 0.4
    assert r.decide({"vote": 0.6, "margin": 0.0})[0]
    for bad in (
        {**r.to_dict(), "scale": [0.0, 1.0]},
        {**r.to_dict(), "features": ["vote", "colour"]},
        {**r.to_dict(), "weights": [1.0]},
        {**r.to_dict(), "threshold": 2.0},
        {**r.to_dict(), "bias": "x"},
        {k: v for k, v in r.to_dict().items() if k != "mean"},
    ):
        with pytest.raises(ConfigError, match="presence rule"):
            PresenceRule.from_dict(bad)
    assert load_rules(json.dumps({"rules": {"b": r.to_dict()}}))["b"].to_dict() == r.to_dict()
    for text in ("[]", "{", '{"rules": 3}'):
        with pytest.raises(ConfigError, match="presence rules file"):
            load_rules(text)


def test_the_shipped_rules_file_reads():
    rules = load_rules()
    for name, r in rules.items():
        assert r.features == FEATURES, name
        assert r.fit.get("held_out_balanced_accuracy") is not None


#: present exactly when at least half the nearest views' entries have the part
HALF = PresenceRule(("vote",), (0.0,), (1.0,), (100.0,), -50.0, 0.5, 10)


def test_the_memory_empties_an_absent_part_unless_kept(lib, model, monkeypatch):
    """``grasp``: all three entries have it (vote 1); ``body``: one of three (vote 1/3)."""
    monkeypatch.setattr(core, "rule_for", lambda name, settings=None: HALF)
    s = MemorySettings(top_k=1, rerank="sim")
    mem = Memory(lib, model, s)
    target, _ = make_scene(0)
    mt = mem.prepare_target(target)
    kept = mem.transfer(mt, ["grasp", "body"], s.replace(keep_absent=True)).result
    out = mem.transfer(mt, ["grasp", "body"]).result
    g, b = out.presence["grasp"], out.presence["body"]
    assert set(g["evidence"]) == set(FEATURES) and g["rule"] == "memory"
    # the rule says yes to grasp, but its fused mask is empty (the tiny model finds no cluster
    # above the background energy): absent whatever the rule says, with the score rule's reason
    assert g["evidence"]["vote"] == 1.0 and g["probability"] == 1.0
    assert g["mask_pixels"] == 0 and not g["present"] and "background energy" in g["reason"]
    assert b["evidence"]["vote"] == pytest.approx(1 / 3, abs=1e-6)
    assert not b["present"] and "absent" in b["reason"] and b["probability"] < 0.5
    assert kept.masks["body"].any(), "the generated mug's body transfers from the mug itself"
    assert not out.masks["body"].any() and kept.presence["body"]["kept"] is True and not b["kept"]
    assert kept.presence["body"]["mask_pixels"] == int(kept.masks["body"].sum())
    # a rule that takes a third of the votes finds the body, and keeps its mask as it was
    third = PresenceRule(("vote",), (0.0,), (1.0,), (100.0,), -30.0, 0.5, 10)
    monkeypatch.setattr(core, "rule_for", lambda name, settings=None: third)
    found = mem.transfer(mt, ["body"]).result
    assert found.presence["body"]["present"] and np.array_equal(found.masks["body"], kept.masks["body"])


def test_without_a_rule_the_memory_keeps_the_score_rule_and_records_the_evidence(lib, model, monkeypatch):
    monkeypatch.setattr(core, "rule_for", lambda name, settings=None: None)
    mem = Memory(lib, model, MemorySettings(top_k=1, rerank="sim"))
    mt = mem.prepare_target(make_scene(0)[0])
    p = mem.transfer(mt, ["body"]).result.presence["body"]
    assert p["rule"] == "score" and set(p["evidence"]) == set(FEATURES) and "probability" not in p


def test_the_shipped_rule_applies_only_to_the_settings_it_was_fitted_with() -> None:
    shipped = rule_for("vgg16_hed")
    assert shipped is not None
    fitted = shipped.fit["settings"]
    assert fitted == MemorySettings().protocol_name()  # fitted on the transfer defaults
    assert rule_for("vgg16_hed", fitted) is shipped
    # the scene step's settings fuse other supports (no re-ranking evidence): the rule does not apply
    assert rule_for("vgg16_hed", MemorySettings.scene().protocol_name()) is None
    assert rule_for("no_such_backbone", fitted) is None
