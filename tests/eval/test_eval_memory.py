"""The memory protocol on UMD_i: its pair enumeration, the held-out choice, and a small run."""

from __future__ import annotations

import json

import pytest

from affcorrs import AffCorrs
from affcorrs.cli.main import main
from affcorrs.datasets import umdi
from affcorrs.errors import InputError
from affcorrs.eval.memory import (
    DEFAULT_RERANK_RULES,
    DETAIL_N,
    grid_rerank_rules,
    held_out_choice,
    rerank_settings,
    resummarise,
    run_memory,
    summarise,
)
from affcorrs.memory import RERANK_RULES
from helpers.library import TINY_CONFIG
from helpers.models import TINY_VIT


def test_memory_candidates_never_hold_the_target_or_leak_its_class(umdi_small):
    samples = umdi.load_dataset(umdi_small.root)
    cls = {s.name: s.cls for s in samples}
    inter = umdi.memory_candidates(samples, "memory-inter")
    intra = umdi.memory_candidates(samples, "memory-intra")
    for (t, aff), cs in inter.items():
        assert t not in cs and all(cls[c] != cls[t] for c in cs)
        assert all(aff in umdi_small.objects[c] for c in cs)
    for (t, aff), cs in intra.items():
        assert t not in cs and all(cls[c] == cls[t] and aff in umdi_small.objects[c] for c in cs)
    # exactly the paper protocol's pairs, grouped by target
    assert sum(len(v) for v in inter.values()) == umdi_small.n_inter
    assert sum(len(v) for v in intra.values()) == umdi_small.n_intra
    assert inter[("knife_01", "grasp")] == ["hammer_01", "mug_01", "mug_02"]
    assert intra[("mug_03", "contain")] == ["mug_01", "mug_02"]
    with pytest.raises(ValueError, match="memory split"):
        umdi.memory_candidates(samples, "inter")


def _row(cls, aff, a, b):
    return {"class": cls, "affordance": aff, "fused": {"A": a, "B": b}, "present": {"A": True, "B": True}}


def test_held_out_choice_ignores_the_held_out_class():
    rows = [_row("mug", "grasp", 0.9, 0.1), _row("knife", "grasp", 0.2, 0.6), _row("bowl", "grasp", 0.3, 0.5)]
    # mug's setting is chosen on knife + bowl (B: 0.55 > A: 0.25); knife's on mug + bowl (A: 0.6 > 0.3)
    assert held_out_choice(rows, ["A", "B"]) == {"bowl": "A", "knife": "A", "mug": "B"}


def test_summary_measures_placement_and_agreement_alone_and_together():
    qt, ag, pl = (
        "rerank=qt,n=10,k=1,views=original",
        "rerank=agree,n=10,k=1,views=original",
        "rerank=place,n=10,k=1,views=original",
    )
    top1 = "k=1,rule=weighted,views=original"
    vals = {"mug": (0.5, 0.8, 0.6, 0.4), "knife": (0.4, 0.7, 0.2, 0.3), "bowl": (0.6, 0.9, 0.7, 0.5)}
    rows = [
        {"class": c, "affordance": "grasp", "candidates": 1, "paper_sum": 0.1, "oracle": 1.0, "whole": 0.2,
         "fused": dict(zip((qt, ag, pl, top1), v)), "present": dict.fromkeys((qt, ag, pl, top1), True)}
        for c, v in vals.items()
    ]  # fmt: skip
    s = summarise(rows, [top1], [qt, ag, pl])
    m = s["mean"]
    assert m["rerank_held_out"] == pytest.approx(0.5)  # the rules before: qt alone
    assert m["rerank_agree_held_out"] == pytest.approx(0.8)  # agree wins on every other class
    # placement against qt on the other classes: mug 0.45 < 0.5, knife 0.65 > 0.55, bowl 0.4 < 0.45
    assert s["held_out_choices"]["rerank_place"] == {"bowl": qt, "knife": pl, "mug": qt}
    assert m["rerank_place_held_out"] == pytest.approx((0.5 + 0.2 + 0.6) / 3)
    assert m["rerank_both_held_out"] == pytest.approx(0.8) and m["memory_every_rule_held_out"] == pytest.approx(0.8)
    assert m["memory_held_out"] == pytest.approx(0.5)  # the headline: fusion and the rules before
    assert s["per_class_held_out"]["knife"]["rerank_agree"]["grasp"] == pytest.approx(0.7)
    assert s["per_class_held_out"]["knife"]["oracle"]["grasp"] == 1.0


def test_grid_rerank_rules_reads_all_a_list_or_names_and_refuses_sim():
    assert grid_rerank_rules("all") == tuple(r for r in RERANK_RULES if r != "sim")
    assert grid_rerank_rules("qt, agree,qt") == ("qt", "agree") == grid_rerank_rules(["qt", "agree"])
    assert "place" not in DEFAULT_RERANK_RULES and "qt" in DEFAULT_RERANK_RULES
    for bad in ("sim", "qt,votes", ""):
        with pytest.raises(InputError, match="the grid cannot score"):
            grid_rerank_rules(bad)


def test_resummarise_refuses_a_folder_without_a_run(tmp_path):
    with pytest.raises(InputError, match="no finished memory-protocol run"):
        resummarise(tmp_path)
    # files of the wrong shape: a list for the summary, rows that are not objects
    (tmp_path / "summary.json").write_text("[1, 2]")
    (tmp_path / "rows.jsonl").write_text("{}\n")
    with pytest.raises(InputError, match="no finished memory-protocol run .TypeError"):
        resummarise(tmp_path)
    grid = {"ks": [1], "rules": ["mean"], "view_sets": ["original"], "descriptors": ["pooled"], "distinct": True,
            "rerank_ns": [3], "rerank_ks": [1], "cycle_checked_views": 10, "rerank_rules": ["qt"]}  # fmt: skip
    (tmp_path / "summary.json").write_text(json.dumps({"grid": grid}))
    (tmp_path / "rows.jsonl").write_text("[1]\n")
    with pytest.raises(InputError, match="no finished memory-protocol run"):
        resummarise(tmp_path)
    # a row that lacks a setting of the grid is named by its line; nothing is rewritten
    full = {"k=1,rule=mean,views=original": 0.5, "rerank=qt,n=3,k=1,views=original": 0.6}
    row = {"class": "mug", "affordance": "grasp", "fused": full}
    lines = [json.dumps(row), json.dumps({**row, "fused": {"k=1,rule=mean,views=original": 0.5}})]
    (tmp_path / "rows.jsonl").write_text("\n".join(lines))
    with pytest.raises(InputError, match=r"1 of the 2 rows \(the first: line 2\) lack settings"):
        resummarise(tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text()) == {"grid": grid}


@pytest.mark.slow
def test_run_memory_writes_rows_whose_columns_agree(umdi_small, tiny_vit_file, tmp_path):
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    s = run_memory(model, "memory-inter", umdi_small.root, tmp_path / "out", ks=(1, 2), rules=("weighted", "max"))
    rows = [json.loads(x) for x in (tmp_path / "out" / "rows.jsonl").read_text().splitlines()]
    assert s["n_pairs"] == umdi_small.n_inter == sum(r["candidates"] for r in rows)
    for r in rows:
        # the oracle is the best single support: at least top-1 on the annotated views
        assert r["fused"]["k=1,rule=weighted,views=original"] <= r["oracle"] + 1e-12
        assert r["oracle"] >= r["paper_mean"] - 1e-12
        assert set(r["fused"]) == set(r["present"])
        assert r["retrieved"]["both"][0][2] >= r["retrieved"]["both"][-1][2]
        # the re-ranking grid: every rule but "sim", N, K and view set; the cycle rules only
        # where N <= the views the cycle check covered
        rr = [k for k in r["fused"] if k.startswith("rerank=")]
        assert set(rr) == set(rerank_settings(detail_n=DETAIL_N))
        assert all("n=all" not in k for k in rr if k.startswith("rerank=cycle"))
        # each cycle-checked view is recorded with its evidence
        for d in r["detail"]:
            assert {"sim", "qt", "tr", "best", "cover", "support_cover", "cycle"} <= set(d)
            assert 0.0 <= d["cycle"] <= 1.0 and 0.0 <= d["cover"] <= 1.0
        assert len(r["detail"]) >= min(2 * r["candidates"], DETAIL_N)  # the cycle-checked views
    # the distinct-entry variants: K > 1 over both views only; the old names are all there
    names = set(rows[0]["fused"])
    assert {"k=2,rule=weighted,views=both,distinct", "k=2,rule=max,views=both,distinct"} <= names
    assert not any(",distinct" in k for k in names if "views=original" in k or "k=1," in k)
    assert {k for k in rr if ",distinct" not in k} == set(rerank_settings(detail_n=DETAIL_N, distinct=False))
    assert s["grid"]["distinct"] is True
    fusion = [k for k in rows[0]["fused"] if not k.startswith("rerank=")]
    rerank = [k for k in rows[0]["fused"] if k.startswith("rerank=")]
    assert s == {**s, **summarise(rows, fusion, rerank)}  # the summary is the rows' summary
    assert resummarise(tmp_path / "out") == {**s, "resummarised": True}
    # the default grid leaves the placement and agreement rules out (measured on request)
    assert s["grid"]["rerank_rules"] == list(DEFAULT_RERANK_RULES)
    assert not {"rerank_place", "rerank_agree", "rerank_both"} & set(s["in_sample"]["best_of"])
    # the headline grid is both grids: its held-out figure is one of theirs per class
    assert set(s["held_out_choice_memory"].values()) <= set(fusion + rerank)
    assert set(s["per_affordance"]["paper"]) == {"grasp"}  # inter: only grasp crosses classes here


@pytest.mark.slow
def test_run_memory_scores_the_placement_and_agreement_rules_asked_for(umdi_small, tiny_vit_file, tmp_path):
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    kw = {"ks": (1,), "rules": ("mean",), "rerank_ns": (3,), "rerank_ks": (1, 2)}
    with pytest.raises(InputError, match="cannot score"):
        run_memory(model, "memory-intra", umdi_small.root, tmp_path / "bad", rerank_rules=("sim",), **kw)
    assert not (tmp_path / "bad").exists()
    rules = ("qt", "agree", "qt+place")
    s = run_memory(model, "memory-intra", umdi_small.root, tmp_path / "o", rerank_rules=rules, **kw)
    rows = [json.loads(x) for x in (tmp_path / "o" / "rows.jsonl").read_text().splitlines()]
    want = set(rerank_settings(ns=(3,), ks=(1, 2), rules=rules))
    assert {k for k in rows[0]["fused"] if k.startswith("rerank=")} == want
    assert {k.split(",")[0] for k in want} == {"rerank=qt", "rerank=agree", "rerank=qt+place"}
    for r in rows:  # every view's placement is recorded with its evidence
        assert all(d["place"] <= 0.0 and d["place_us"] >= 0.0 for d in r["detail"])
    best = s["in_sample"]["best_of"]
    assert {"rerank", "rerank_place", "rerank_agree", "rerank_both"} <= set(best)
    assert best["rerank"].startswith("rerank=qt,")  # the rules before: qt alone here
    assert s["grid"]["rerank_rules"] == list(rules)
    assert resummarise(tmp_path / "o") == {**s, "resummarised": True}


@pytest.mark.slow
def test_run_memory_ranks_both_descriptors_on_the_same_transfers(umdi_small, tiny_vit_file, tmp_path):
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    kw = {"ks": (1, 2), "rules": ("mean",), "rerank_ns": (3,), "rerank_ks": (1,)}
    s = run_memory(model, "memory-intra", umdi_small.root, tmp_path / "b", descriptors=("pooled", "cls"), **kw)
    p = run_memory(model, "memory-intra", umdi_small.root, tmp_path / "p", **kw)
    rows = [json.loads(x) for x in (tmp_path / "b" / "rows.jsonl").read_text().splitlines()]
    alone = [json.loads(x) for x in (tmp_path / "p" / "rows.jsonl").read_text().splitlines()]
    for r, q in zip(rows, alone):
        # the pooled settings are the run without cls, value for value; cls adds its own
        assert {k: v for k, v in r["fused"].items() if ",desc=" not in k} == q["fused"]
        cls = {k[: -len(",desc=cls")]: v for k, v in r["fused"].items() if k.endswith(",desc=cls")}
        assert set(cls) == set(q["fused"])
        assert r["oracle"] == q["oracle"] and r["paper_mean"] == q["paper_mean"]
        assert cls["k=1,rule=mean,views=both"] <= r["oracle"] + 1e-12
        assert r["retrieved"]["both,desc=cls"][0][2] >= r["retrieved"]["both,desc=cls"][-1][2]
        assert all("sim_cls" in d for d in r["detail"])
    # pooled keeps its column names; cls gets its own grids, and one choice spans both
    assert s["mean"]["memory_held_out"] == p["mean"]["memory_held_out"]
    assert {"top1_cls_held_out", "memory_cls_held_out", "memory_any_held_out"} <= set(s["mean"])
    assert all(st.endswith(",desc=cls") for st in s["held_out_choices"]["memory_cls"].values())
    assert s["grid"]["descriptors"] == ["pooled", "cls"]
    with pytest.raises(ValueError, match="descriptors"):
        run_memory(model, "memory-intra", umdi_small.root, tmp_path / "x", descriptors=("token",))


def test_cli_memory_split_refuses_options_it_does_not_take(tmp_path, capsys):
    assert main(["eval", "umdi", "--split", "memory-intra", "--workers", "2", "--out", str(tmp_path / "o")]) == 2
    assert "--workers cannot be combined" in capsys.readouterr().err
    assert main(["eval", "umdi", "--split", "inter", "--top-k", "3", "--out", str(tmp_path / "o")]) == 2
    assert "memory splits" in capsys.readouterr().err
    assert main(["eval", "umdi", "--split", "inter", "--descriptors", "cls", "--out", str(tmp_path / "o")]) == 2
    assert "--descriptors is for the memory splits" in capsys.readouterr().err
    argv = ["eval", "umdi", "--split", "memory-intra", "--descriptors", "pooled,token", "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "unknown descriptors ['token']" in err and "pooled,cls" in err
    assert main(["eval", "umdi", "--split", "inter", "--rerank-rules", "all", "--out", str(tmp_path / "o")]) == 2
    assert "--rerank-rules is for the memory splits" in capsys.readouterr().err
    argv = ["eval", "umdi", "--split", "memory-intra", "--rerank-rules", "qt,sim,votes", "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "the grid cannot score ['sim', 'votes']" in capsys.readouterr().err
    argv = ["eval", "umdi", "--split", "memory-intra", "--descriptors", "cls", "--backbone", "vgg16_hed"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    assert "vgg16_hed has no class token" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything is written


@pytest.mark.slow
@pytest.mark.parametrize("split", ["inter", pytest.param("intra", marks=pytest.mark.slow)])  # two protocol runs each
def test_the_paper_column_equals_the_harness_on_the_same_pairs(umdi_small, tiny_vit_file, tmp_path, split):
    # one scoring path: the memory protocol's mean over every support is the paper protocol's result
    from affcorrs.eval import harness

    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    m = run_memory(model, f"memory-{split}", umdi_small.root, tmp_path / f"m{split}", ks=(1,), rules=("weighted",))
    h = harness.run_umdi(
        tmp_path / f"h{split}", split, data_root=umdi_small.root, backbone=TINY_VIT, weights=str(tiny_vit_file),
        config=TINY_CONFIG,
    )  # fmt: skip
    assert m["n_pairs"] == h["n_pairs"]
    for aff, v in h["per_affordance"].items():
        # the harness keeps each pair's IoU to 6 decimals (pairs.csv)
        assert m["per_affordance"]["paper"][aff] == pytest.approx(v["iou"], abs=1e-6), (split, aff)
