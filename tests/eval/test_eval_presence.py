"""The presence benchmark: leave-one-class-out decisions, the summary's tables, and a small run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from affcorrs import AffCorrs
from affcorrs.cli.main import main
from affcorrs.eval.presence import decide_held_out, run_presence, summarise_presence
from affcorrs.memory import FEATURES, PresenceRule
from helpers.library import TINY_CONFIG
from helpers.models import TINY_VIT


def _row(cls, part, truth, vote, present_score=True, iou=0.5):
    ev = dict.fromkeys(FEATURES, 0.0)
    ev["vote"] = vote
    return {
        "target": f"{cls}_x",
        "class": cls,
        "part": part,
        "truth": truth,
        "present_score": present_score,
        "evidence": ev,
        "iou": iou if truth else None,
    }


def _rows():
    """Three classes; ``vote`` tells presence apart in every class (0.8 present, 0.1 absent)."""
    rows = []
    for cls in ("cup", "knife", "bowl"):
        for part in ("grasp", "cut", "contain"):
            for j in range(3):
                truth = (cls, part) in {("cup", "contain"), ("knife", "cut"), ("knife", "grasp"), ("bowl", "contain")}
                rows.append(_row(cls, part, truth, (0.8 if truth else 0.1) + 0.01 * j))
    return rows


def test_held_out_decisions_never_see_their_class():
    rows = _rows()
    d, folds = decide_held_out(rows)
    assert list(d) == [r["truth"] for r in rows]  # separable: every fold gets them all right
    assert set(folds) == {"cup", "knife", "bowl"}
    # the cup fold was fitted without cup rows: moving every cup row changes nothing of it
    moved = [dict(r, evidence={**r["evidence"], "vote": 0.99}) if r["class"] == "cup" else r for r in rows]
    assert decide_held_out(moved)[1]["cup"] == folds["cup"]
    assert decide_held_out(moved)[1]["knife"] != folds["knife"]
    with pytest.raises(ValueError, match="two classes"):
        decide_held_out([r for r in rows if r["class"] == "cup"])


def test_the_summary_counts_errors_both_ways_and_the_cost_of_absent_in_iou():
    rows = _rows()
    s = summarise_presence(rows, {"split": "memory-inter", "backbone": "b"})
    score = s["rules"]["score"]["overall"]  # the score rule says yes to everything
    assert (score["tp"], score["fp"], score["tn"], score["fn"]) == (12, 15, 0, 0)
    assert score["balanced_accuracy"] == 0.5 and score["specificity"] == 0.0
    held = s["rules"]["memory_held_out"]
    assert held["overall"]["balanced_accuracy"] == 1.0
    assert held["cases"]["cup/grasp"] == {"n": 3, "absent": 1.0}
    assert held["cases"]["knife/contain"] == {"n": 3, "absent": 1.0}
    assert held["cases"]["bowl/cut"] == {"n": 3, "absent": 1.0}
    assert held["per_affordance"]["cut"]["tp"] == 3 and held["per_affordance"]["cut"]["fp"] == 0
    assert s["iou"]["kept"]["mean"] == pytest.approx(0.5) and s["iou"]["memory_held_out"]["mean"] == pytest.approx(0.5)
    rule = PresenceRule.from_dict(s["rule_fitted_on_all"])
    assert rule.fit["held_out_balanced_accuracy"] == 1.0 and rule.fit["split"] == "memory-inter"
    # a rule that says absent to a present part costs its IoU: 0 for that row
    rows[0 + 6]["present_shipped"] = False  # cup/contain, present
    for r in rows[1:]:
        r.setdefault("present_shipped", r["truth"])
    rows[0]["present_shipped"] = False
    s2 = summarise_presence(rows, {"split": "memory-inter"})
    assert s2["iou"]["shipped"]["per_affordance"]["contain"] == pytest.approx(
        0.5 * 5 / 6
    )  # one of the six present contain rows said absent
    assert s2["rules"]["shipped"]["overall"]["fn"] == 1


def test_one_class_only_has_no_held_out_rule():
    rows = [r for r in _rows() if r["class"] == "knife"]
    s = summarise_presence(rows, {})
    assert "memory_held_out" not in s["rules"] and "rule_fitted_on_all" not in s
    assert math.isclose(s["rules"]["score"]["overall"]["recall"], 1.0)


@pytest.mark.slow
def test_run_presence_on_the_small_dataset_resumes_and_asks_every_part_the_memory_holds(
    umdi_small, tiny_vit_file, tmp_path
):
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    out = tmp_path / "p"
    s = run_presence(model, "memory-inter", umdi_small.root, out, limit=2)
    rows = [json.loads(x) for x in (out / "presence_rows.jsonl").read_text().splitlines()]
    assert {r["target"] for r in rows} == {"hammer_01", "knife_01"}  # the first two, by name
    truth = umdi_small.objects
    for r in rows:
        assert r["truth"] == (r["part"] in truth[r["target"]])
        assert set(r["evidence"]) == set(FEATURES)
        assert (r["iou"] is None) == (not r["truth"])
    # the memory of knife_01 without knives: mugs and the hammer (grasp, contain, wrap-grasp, pound)
    assert sorted(r["part"] for r in rows if r["target"] == "knife_01") == ["contain", "grasp", "pound", "wrap-grasp"]
    assert s["n"] == len(rows) and s["limit"] == 2
    # a rerun resumes: nothing is transferred again
    again = run_presence(model, "memory-inter", umdi_small.root, out, limit=2)
    assert again["n"] == s["n"]
    assert len((out / "presence_rows.jsonl").read_text().splitlines()) == len(rows)


def test_cli_presence_is_for_the_memory_splits_only(tmp_path, capsys):
    assert main(["eval", "umdi", "--split", "inter", "--presence", "--out", str(tmp_path / "x")]) == 2
    assert "--presence is for the memory splits" in capsys.readouterr().err
    code = main(["eval", "umdi", "--split", "memory-inter", "--presence", "--top-k", "1", "--out", str(tmp_path)])
    assert code == 2 and "cannot be combined with --presence" in capsys.readouterr().err


def test_decisions_are_bool_arrays():
    d, _ = decide_held_out(_rows())
    assert d.dtype == np.bool_
