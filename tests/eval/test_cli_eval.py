"""End-to-end tests of ``affcorrs eval umdi`` on a generated dataset (random-weight tiny ViT)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from affcorrs.cli import main
from affcorrs.eval.harness import PAIRS_HEADER

SUMMARY_KEYS = {
    "split",
    "n_pairs",
    "method",
    "variant",
    "backbone",
    "weights",
    "target_mask",
    "config",
    "per_affordance",
    "mean",
    "seconds",
    "stage_seconds",
}


def _eval(root: Path, out: Path, *extra: str) -> int:
    return main(["eval", "umdi", "--data", str(root), "--out", str(out), *extra])


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "pairs.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _tiny(cfg: Path) -> list[str]:
    return ["--backbone", "dino_vits8", "--weights", "random", "--config", str(cfg)]


@pytest.mark.slow
def test_end_to_end_affcorrs_outputs(
    umdi_small: SimpleNamespace, tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    assert (
        _eval(umdi_small.root, out, "--split", "intra", "--target-mask", "object", "--limit", "5", *_tiny(tiny_config))
        == 0
    )
    printed = capsys.readouterr().out
    assert "RANDOM" in printed and "mean" in printed
    rows = _rows(out)
    assert len(rows) == 5
    assert list(rows[0]) == list(PAIRS_HEADER)
    for r in rows:
        assert 0.0 <= float(r["iou"]) <= 1.0 and 0.0 <= float(r["fw"]) <= 1.0 and float(r["seconds"]) >= 0
    s = _summary(out)
    assert SUMMARY_KEYS <= set(s)
    assert s["split"] == "intra" and s["method"] == "affcorrs" and s["variant"] == "full"
    assert s["n_pairs"] == 5 and s["target_mask"] == "object" and s["complete"] is False
    assert s["weights"]["source"] == "random" and s["weights"]["pretrained"] is False
    assert s["config"]["load_size"] == 64 and s["config"]["crf"] is False
    assert set(s["per_affordance"]) == {r["affordance"] for r in rows}
    assert sum(v["n"] for v in s["per_affordance"].values()) == 5
    assert s["mean"]["iou"] == pytest.approx(np.mean([v["iou"] for v in s["per_affordance"].values()]))
    assert s["stage_seconds"]["backbone"] > 0 and "matching" in s["stage_seconds"]
    assert s["target_foreground_sources"] == {"mask": len({r["target"] for r in rows})}
    report = (out / "report.md").read_text()
    assert "NOT PRETRAINED" in report and "grasp IoU" in report and "object" in report
    for a in {r["affordance"] for r in rows}:
        assert (out / f"hist_{a}.png").read_bytes()[:4] == b"\x89PNG"
    conf = (out / "confusion.csv").read_text().splitlines()
    assert conf[0].startswith("support_class")


@pytest.mark.slow
def test_resume_only_computes_new_pairs(umdi_small: SimpleNamespace, tiny_config: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["--split", "intra", "--target-mask", "object", *_tiny(tiny_config)]
    assert _eval(umdi_small.root, out, *args, "--limit", "4") == 0
    first = (out / "pairs.csv").read_text().splitlines()
    assert len(first) == 1 + 4
    assert _eval(umdi_small.root, out, *args, "--limit", "9") == 0
    second = (out / "pairs.csv").read_text().splitlines()
    assert len(second) == 1 + 9
    assert second[:5] == first  # earlier rows untouched, byte for byte
    s = _summary(out)
    assert s["counts"]["new_pairs"] == 5 and s["counts"]["resumed_pairs"] == 4
    assert s["n_pairs"] == 9 and sum(v["n"] for v in s["per_affordance"].values()) == 9
    keys = [tuple(r[k] for k in ("support", "target", "affordance")) for r in _rows(out)]
    assert len(set(keys)) == 9
    # a third identical run computes nothing
    assert _eval(umdi_small.root, out, *args, "--limit", "9") == 0
    assert _summary(out)["counts"]["new_pairs"] == 0
    assert (out / "pairs.csv").read_text().splitlines() == second


def test_resume_after_crash_keeps_finished_rows(umdi_small: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "wo"
    args = ["--split", "intra", "--method", "whole-object", "--target-mask", "object"]
    assert _eval(umdi_small.root, out, *args, "--limit", "6") == 0
    text = (out / "pairs.csv").read_text()
    (out / "pairs.csv").write_text(text + "mug_03,mug_01,wrap-gr")  # a half-written row
    assert _eval(umdi_small.root, out, *args) == 0
    lines = (out / "pairs.csv").read_text().splitlines()
    assert lines[:7] == text.splitlines()
    assert len(lines) == 1 + umdi_small.n_intra
    s = _summary(out)
    assert s["complete"] is True and s["counts"]["resumed_pairs"] == 6


def test_mismatched_settings_refused(
    umdi_small: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "wo"
    base = ["--method", "whole-object", "--target-mask", "object", "--limit", "3"]
    assert _eval(umdi_small.root, out, "--split", "intra", *base) == 0
    before = (out / "pairs.csv").read_text()
    capsys.readouterr()
    assert _eval(umdi_small.root, out, "--split", "inter", *base) == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "split" in err
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"n_query_clusters": 3}))
    assert _eval(umdi_small.root, out, "--split", "intra", *base, "--config", str(cfg)) == 2
    assert "n_query_clusters" in capsys.readouterr().err
    assert (out / "pairs.csv").read_text() == before  # nothing mixed in


def test_whole_object_cli_and_report_rows(
    umdi_small: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    tables = tmp_path / "paper_tables.json"  # next to the UMD_i folder, where the report looks
    tables.write_text(
        json.dumps(
            {"umdi_intra_class": {"AffCorrs": {"grasp": {"iou": 0.55, "fw": 0.65}, "cut": {"iou": 0.72, "fw": 0.81}}}}
        )
    )
    a, b = tmp_path / "a", tmp_path / "b"
    assert _eval(umdi_small.root, a, "--split", "intra", "--method", "whole-object", "--target-mask", "object") == 0
    text = (a / "report.md").read_text()
    assert "paper: AffCorrs" in text and "0.55" in text and "whole-object" in text
    s = _summary(a)
    assert s["weights"] is None and s["n_pairs"] == umdi_small.n_intra
    # a second run lists the first as a comparison row; a missing paper table is a note
    tables.unlink()
    assert (
        _eval(
            umdi_small.root,
            b,
            "--split",
            "intra",
            "--method",
            "whole-object",
            "--target-mask",
            "object",
            "--limit",
            "4",
            "--compare",
            str(a),
        )
        == 0
    )
    text_b = (b / "report.md").read_text()
    assert "paper tables not found" in text_b
    assert text_b.count("whole-object · no backbone · object fg") >= 2


@pytest.mark.slow
def test_sweep_variant_and_nearest_neighbour(umdi_small: SimpleNamespace, tiny_config: Path, tmp_path: Path) -> None:
    out = tmp_path / "ptq"
    assert (
        _eval(
            umdi_small.root,
            out,
            "--split",
            "intra",
            "--target-mask",
            "object",
            "--variant",
            "ptq-only",
            "--limit",
            "4",
            *_tiny(tiny_config),
        )
        == 0
    )
    s = _summary(out)
    sw = s["sweep"]
    assert sw["threshold"] in sw["grid"] and "reported pairs" in sw["note"]
    assert s["variant"] == "ptq-only" and s["config"]["variant"] == "ptq-only" and s["config"]["crf"] is False
    assert len(_rows(out)) == 4
    recs = [json.loads(x) for x in (out / "sweep.jsonl").read_text().splitlines()]
    assert len(recs) == 4 and all(len(r["iou_curve"]) == len(sw["grid"]) for r in recs)
    best = sw["grid"].index(sw["threshold"])
    assert max(sw["mean_iou_curve"]) == pytest.approx(sw["mean_iou_curve"][best])
    for row in _rows(out):
        rec = next(
            r
            for r in recs
            if (r["support"], r["target"], r["affordance"]) == (row["support"], row["target"], row["affordance"])
        )
        assert float(row["iou"]) == pytest.approx(rec["iou_curve"][best], abs=1e-6)
    assert "swept" in (out / "report.md").read_text()

    nn = tmp_path / "nn"
    assert (
        _eval(
            umdi_small.root,
            nn,
            "--split",
            "intra",
            "--target-mask",
            "object",
            "--method",
            "nearest-neighbour",
            "--limit",
            "3",
            *_tiny(tiny_config),
        )
        == 0
    )
    s = _summary(nn)
    assert s["method"] == "nearest-neighbour" and s["variant"] is None and s["n_pairs"] == 3
    assert "nn_matching" in s["stage_seconds"]


@pytest.mark.slow
def test_workers_match_in_process(umdi_small: SimpleNamespace, tiny_config: Path, tmp_path: Path) -> None:
    import torch

    one, two = tmp_path / "w1", tmp_path / "w2"
    args = ["--split", "intra", "--target-mask", "object", "--limit", "6", *_tiny(tiny_config)]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each of the 2 workers on 2 cores: same float reductions
    try:
        assert _eval(umdi_small.root, one, *args) == 0
    finally:
        torch.set_num_threads(threads)
    assert _eval(umdi_small.root, two, *args, "--workers", "2") == 0
    r1 = {(r["support"], r["target"], r["affordance"]): float(r["iou"]) for r in _rows(one)}
    r2 = {(r["support"], r["target"], r["affordance"]): float(r["iou"]) for r in _rows(two)}
    assert r1.keys() == r2.keys() and len(r1) == 6
    for k in r1:
        assert r1[k] == pytest.approx(r2[k], abs=1e-3)
    s = _summary(two)
    assert s["workers"] == 2 and s["stage_seconds"]["backbone"] > 0
    assert s["counts"]["pairs"] == 6


@pytest.mark.slow
def test_saliency_mode_recorded(umdi_small: SimpleNamespace, tiny_config: Path, tmp_path: Path) -> None:
    out = tmp_path / "sal"
    assert _eval(umdi_small.root, out, "--split", "intra", "--limit", "3", *_tiny(tiny_config)) == 0
    s = _summary(out)
    assert s["target_mask"] == "saliency" and s["settings"]["target_mask"] == "saliency"
    # the ViT has saliency: every target's foreground comes from it, and none is empty
    n_targets = len({r["target"] for r in _rows(out)})
    assert s["target_foreground_sources"] == {"saliency": n_targets} and s["failed_pairs"] == 0
    assert "saliency" in (out / "report.md").read_text()


def test_eval_without_benchmark_and_bad_data(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("AFFCORRS_UMDI", raising=False)
    assert main(["eval"]) == 2
    assert (
        main(
            [
                "eval",
                "umdi",
                "--split",
                "intra",
                "--method",
                "whole-object",
                "--target-mask",
                "object",
                "--data",
                str(tmp_path / "nowhere"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "umdi", "--split", "sideways", "--out", str(tmp_path / "o")])


@pytest.mark.slow
def test_copart_method_equals_the_pure_functions(
    umdi_small: SimpleNamespace, tiny_vit_file: Path, tmp_path: Path
) -> None:
    """`--method copart` through the CLI: each pair's IoU is what the baseline's pure functions give."""
    import torch

    from affcorrs import AffCorrs
    from affcorrs.datasets import umdi
    from affcorrs.descriptors import pixel_to_patch_mask
    from affcorrs.eval import baselines, metrics
    from helpers.models import TINY_VIT

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"load_size": 64, "stride": 8, "kmeans_iters": 5}))
    out = tmp_path / "cp"
    assert (
        _eval(
            umdi_small.root,
            out,
            "--split",
            "inter",
            "--target-mask",
            "object",
            "--method",
            "copart",
            "--limit",
            "4",
            "--backbone",
            TINY_VIT,
            "--weights",
            str(tiny_vit_file),
            "--config",
            str(cfg),
        )
        == 0
    )
    s = _summary(out)
    assert s["method"] == "copart" and s["n_pairs"] == 4 and "copart" in s["stage_seconds"]
    model = AffCorrs.from_pretrained(TINY_VIT, weights=str(tiny_vit_file), config=json.loads(cfg.read_text()))
    samples = {x.name: x for x in umdi.load_dataset(umdi_small.root)}
    for row in _rows(out):
        sup, tgt = samples[row["support"]], samples[row["target"]]
        fs, ft = model.describe(sup.load_rgb()), model.describe(tgt.load_rgb())
        fg_s = pixel_to_patch_mask(torch.from_numpy(sup.load_object_mask()), fs.grid)
        queries = {
            a: pixel_to_patch_mask(torch.from_numpy(sup.gt(a)), fs.grid)
            for a in umdi.affordance_presence([sup])[sup.name]
        }
        for q in queries.values():
            fg_s = fg_s | q
        fg_t = pixel_to_patch_mask(torch.from_numpy(tgt.load_object_mask()), ft.grid)
        s_lab, t_lab, _ = baselines.co_part_segments(fs.desc[fg_s], ft.desc[fg_t], iters=5)
        pred = baselines.co_part_mask(
            s_lab, queries[row["affordance"]][fg_s], t_lab, fg_t, ft.grid, tgt.load_object_mask().shape
        )
        assert float(row["iou"]) == pytest.approx(metrics.iou(pred, tgt.gt(row["affordance"])), abs=1e-6)
