"""Unit tests of the harness pieces: baselines, sweep curves, summaries, pair order, runner.

The generated UMD_i-layout dataset is ``tests/helpers/umdi_small.py``; its fixtures
(``umdi_small``, ``tiny_config``) live in ``tests/conftest.py``.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from affcorrs.backbones.base import PatchGrid
from affcorrs.config import Config
from affcorrs.datasets import umdi
from affcorrs.descriptors import patch_to_pixels
from affcorrs.eval import baselines, harness, metrics, report, sweep
from affcorrs.eval.pairs import split_groups

# --------------------------------------------------------------------------- nearest neighbour


def test_nearest_neighbour_marks_exact() -> None:
    # candidates on the unit circle at 0, 90, 180, 270 degrees
    cand = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    # queries at 10 deg (-> 0), 80 deg (-> 1), 100 deg (-> 1), and a scaled copy of 0 deg
    ang = np.deg2rad([10, 80, 100])
    q = torch.tensor(np.stack([np.cos(ang), np.sin(ang)], 1), dtype=torch.float32)
    q = torch.cat([q, torch.tensor([[5.0, 0.0]])])
    marked = baselines.nearest_neighbour_marks(q, cand, chunk=2)
    assert marked.tolist() == [True, True, False, False]
    assert not baselines.nearest_neighbour_marks(q[:0], cand).any()


def test_nearest_neighbour_mask_exact_pixels() -> None:
    # a 2 x 3 grid of non-overlapping 4 px patches on an 8 x 12 image
    grid = PatchGrid.for_image(8, 12, patch=4, stride=4)
    assert grid.shape == (2, 3)
    tdesc = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1]], dtype=torch.float32)
    fg = torch.tensor([True, True, False, True, True, True])
    sdesc = torch.tensor([[0, 0, 1.0], [1, 0.1, 0], [0, 0, 0.5], [0, 1, 0.05]])
    query = torch.tensor([True, True, False, True])
    # query 0 (0,0,1): best among fg is patch 4 or 5 (cos 0.707 both) -> lowest index, 4
    # query 1 (1,.1,0): patch 0 (cos .995); query 3 (0,1,.05): patch 1
    mask = baselines.nearest_neighbour_mask(sdesc, query, tdesc, fg, grid, (8, 12), footprint="patch")
    expect = np.zeros((8, 12), bool)
    expect[0:4, 0:4] = True  # patch 0
    expect[0:4, 4:8] = True  # patch 1
    expect[4:8, 4:8] = True  # patch 4
    np.testing.assert_array_equal(mask, expect)
    # "cell": the pipeline's bilinear patch -> pixel map of the indicator, thresholded at 1/2
    cell = baselines.nearest_neighbour_mask(sdesc, query, tdesc, fg, grid, (8, 12), footprint="cell")
    ind = torch.tensor([1, 1, 0, 0, 1, 0], dtype=torch.float32)
    np.testing.assert_array_equal(cell, (patch_to_pixels(ind, grid, (8, 12)) > 0.5).numpy())
    centres = [(1, 1), (1, 5), (1, 9), (5, 1), (5, 5), (5, 9)]  # pixel nearest each patch centre
    assert [bool(cell[c]) for c in centres] == [True, True, False, False, True, False]
    # patch 2 is background: never marked even when it would be the nearest
    only_bg = baselines.nearest_neighbour_mask(
        torch.tensor([[0, 0, 1.0]]),
        torch.tensor([True]),
        tdesc,
        torch.tensor([False, False, True, False, False, False]),
        grid,
        (8, 12),
        footprint="patch",
    )
    assert only_bg[0:4, 8:12].all() and only_bg.sum() == 16


# --------------------------------------------------------------------------- co-part segmentation


def test_elbow_by_hand() -> None:
    # inertia falls steeply to k index 2, then flattens: the elbow is index 2
    assert baselines.elbow([100.0, 50.0, 10.0, 8.0, 6.0, 5.0]) == 2
    assert baselines.elbow([3.0, 2.0, 1.0]) == 0  # a straight line has no elbow
    assert baselines.elbow([5.0, 1.0]) == 0
    with pytest.raises(ValueError):
        baselines.elbow(np.zeros((2, 2)))


def test_co_part_segments_share_labels_across_images() -> None:
    # three well-separated directions, present in both images: k = 3 is the elbow, and the
    # support's and the target's rows of one direction carry the same label
    rng = np.random.default_rng(0)
    dirs = np.eye(3, 8, dtype=np.float32)

    def rows(which: list[int]) -> torch.Tensor:
        return torch.tensor(dirs[which] + 0.01 * rng.standard_normal((len(which), 8)), dtype=torch.float32)

    s_ids, t_ids = [0] * 5 + [1] * 5 + [2] * 5, [2] * 4 + [0] * 6 + [1] * 3
    s_lab, t_lab, k = baselines.co_part_segments(rows(s_ids), rows(t_ids), k_range=(2, 6))
    assert k == 3
    to_label = {d: int(s_lab[s_ids.index(d)]) for d in range(3)}
    assert len(set(to_label.values())) == 3
    assert s_lab.tolist() == [to_label[d] for d in s_ids] and t_lab.tolist() == [to_label[d] for d in t_ids]


def test_co_part_mask_selects_parts_half_inside_the_query() -> None:
    grid = PatchGrid.for_image(8, 12, patch=4, stride=4)  # 2 x 3 patches, no overlap
    s_lab = torch.tensor([0, 0, 1, 1, 2, 2, 2])
    # part 0: 1 of 2 inside (50%: chosen); part 1: 0 of 2; part 2: 1 of 3 (33%: not chosen)
    query = torch.tensor([True, False, False, False, True, False, False])
    fg = torch.tensor([True, True, False, True, True, True])  # 5 target foreground patches
    t_lab = torch.tensor([0, 1, 0, 2, 1])  # patches 0, 1, 3, 4, 5
    mask = baselines.co_part_mask(s_lab, query, t_lab, fg, grid, (8, 12), footprint="patch")
    expect = np.zeros((8, 12), bool)
    expect[0:4, 0:4] = True  # patch 0 (part 0)
    expect[4:8, 0:4] = True  # patch 3 (part 0)
    np.testing.assert_array_equal(mask, expect)
    assert not baselines.co_part_mask(s_lab, torch.zeros(7, dtype=torch.bool), t_lab, fg, grid, (8, 12)).any()
    with pytest.raises(ValueError, match="target_fg"):
        baselines.co_part_mask(s_lab, query, t_lab[:4], fg, grid, (8, 12))


def test_patch_footprint_overlapping_and_rescaled() -> None:
    # patch 4, stride 2 on 8 x 8 -> 3 x 3 grid; centre patch covers pixels 2..5
    grid = PatchGrid.for_image(8, 8, patch=4, stride=2)
    marked = torch.zeros(9, dtype=torch.bool)
    marked[4] = True
    m = baselines.marks_to_mask(marked, grid, (8, 8), "patch")
    expect = np.zeros((8, 8), bool)
    expect[2:6, 2:6] = True
    np.testing.assert_array_equal(m, expect)
    # original image twice the resized one: the footprint doubles
    m2 = baselines.marks_to_mask(marked, grid, (16, 16), "patch")
    e2 = np.zeros((16, 16), bool)
    e2[4:12, 4:12] = True
    np.testing.assert_array_equal(m2, e2)
    with pytest.raises(ValueError):
        baselines.marks_to_mask(marked, grid, (8, 8), "blob")


def test_whole_object_mask_copies() -> None:
    fg = np.zeros((3, 4), bool)
    fg[1, 1:3] = True
    out = baselines.whole_object_mask(fg)
    assert out is not fg and np.array_equal(out, fg)


# --------------------------------------------------------------------------- sweep


def test_threshold_curves_match_metrics() -> None:
    rng = np.random.default_rng(0)
    s = rng.random((24, 30)).astype(np.float32)
    s[:, :5] = 0.0  # a block of ties
    gt = np.zeros((24, 30), bool)
    gt[5:15, 3:20] = True
    grid = np.array([0.0, 0.05, 0.3, 0.5, 0.77, 0.99, 1.5])
    iou, fw = harness.threshold_curves(s, gt, grid)
    for i, t in enumerate(grid):
        assert iou[i] == pytest.approx(metrics.iou(s > t, gt), abs=1e-12)
        assert fw[i] == pytest.approx(metrics.weighted_fbeta(s > t, gt), abs=1e-12)
    # empty ground truth: 1 when nothing is predicted, like metrics.iou
    iou0, _ = harness.threshold_curves(s, np.zeros_like(gt), np.array([2.0, 0.5]), with_fw=False)
    assert iou0.tolist() == [1.0, 0.0]


def test_sweep_grids() -> None:
    cfg = Config()
    p = harness.sweep_grid("ptq-only", cfg)
    assert p[0] == 0.01 and p[-1] == 0.95 and np.all(np.diff(p) > 0) and len(p) == 23
    v = harness.sweep_grid("vqt-only", cfg.replace(n_query_clusters=10, n_target_clusters=5))
    assert v[0] == pytest.approx(0.1) and v[-1] == pytest.approx(6.0) and len(v) == 31
    with pytest.raises(ValueError):
        harness.sweep_grid("full", cfg)


def test_choose_threshold_uses_affordance_means() -> None:
    grid = np.array([0.1, 0.2])
    # grasp (3 pairs) prefers t0, cut (1 pair) strongly prefers t1: affordance means, not pair means
    recs = [{"affordance": "grasp", "iou_curve": [0.6, 0.5]}] * 3 + [{"affordance": "cut", "iou_curve": [0.1, 0.9]}]
    best, curve = sweep.choose_threshold(recs, grid)
    assert best == 1
    np.testing.assert_allclose(curve, [0.35, 0.7])


# --------------------------------------------------------------------------- summaries and pairs


def test_summarize_mean_of_affordance_means() -> None:
    rows = [{"affordance": "grasp", "iou": 1.0, "fw": 0.5}] * 3 + [{"affordance": "cut", "iou": 0.0, "fw": 0.1}]
    per, mean = harness.summarize(rows)
    assert per["grasp"] == {"iou": 1.0, "fw": 0.5, "n": 3}
    assert per["cut"]["n"] == 1
    assert mean["iou"] == pytest.approx(0.5)  # not the pair mean 0.75
    assert mean["fw"] == pytest.approx(0.3)
    assert list(per) == ["grasp", "cut"]
    _, empty = harness.summarize([])
    assert np.isnan(empty["iou"])


def test_order_pairs_round_robin_and_prefix(umdi_small: SimpleNamespace) -> None:
    samples = umdi.load_dataset(umdi_small.root)
    pairs = umdi.enumerate_pairs(samples, "intra")
    assert len(pairs) == umdi_small.n_intra
    assert len(umdi.enumerate_pairs(samples, "inter")) == umdi_small.n_inter
    ordered = harness.order_pairs(pairs)
    assert sorted(p.key for p in ordered) == sorted(p.key for p in pairs)
    present = [a for a in umdi.AFFORDANCES if any(p.affordance == a for p in pairs)]
    assert [p.affordance for p in ordered[: len(present)]] == present


def test_split_groups_keeps_classes_together() -> None:
    groups = {
        "mug_01": [("mug_02", "grasp")] * 3,
        "mug_02": [("mug_01", "grasp")] * 3,
        "knife_01": [("knife_02", "cut")] * 2,
        "cup_01": [("cup_02", "contain")],
    }
    classes = {k: k.split("_")[0] for k in groups}
    chunks = split_groups(groups, classes, 2)
    assert len(chunks) == 2
    names = [[s for s, _ in c] for c in chunks]
    assert ["mug_01", "mug_02"] in names
    assert sum(len(c) for c in chunks) == 4


def test_read_pairs_csv_drops_partial_line(tmp_path: Path) -> None:
    p = tmp_path / "pairs.csv"
    p.write_text(
        "support,target,affordance,iou,fw,seconds\n"
        "a_1,a_2,grasp,0.500000,0.400000,0.0100\n"
        "a_1,a_2,grasp,0.900000,0.400000,0.0100\n"  # duplicate key: first wins
        "a_2,a_1,cut,0.1"
    )  # crash mid-line
    rows, lines = harness.read_pairs_csv(p)
    assert len(rows) == 1 and rows[0]["iou"] == 0.5
    assert lines == ["a_1,a_2,grasp,0.500000,0.400000,0.0100"]


def test_confusion_table() -> None:
    rows = [
        {"support": "mug_01", "target": "mug_02", "iou": 0.2},
        {"support": "mug_02", "target": "mug_01", "iou": 0.4},
        {"support": "mug_01", "target": "knife_01", "iou": 1.0},
    ]
    sc, tc, m, n = report.confusion(rows)
    assert sc == ["mug"] and tc == ["knife", "mug"]
    np.testing.assert_allclose(m, [[1.0, 0.3]])
    assert n.tolist() == [[1, 2]]


# --------------------------------------------------------------------------- runner / harness API


def test_run_umdi_whole_object_by_hand(umdi_small: SimpleNamespace, tmp_path: Path) -> None:
    root, truth = umdi_small.root, umdi_small.truth
    out = tmp_path / "wo"
    s = harness.run_umdi(out, "intra", data_root=root, method="whole-object", target_mask="object")
    rows, _ = harness.read_pairs_csv(out / "pairs.csv")
    assert len(rows) == umdi_small.n_intra == s["n_pairs"]
    for r in rows:
        obj = truth[r["target"]]["object"]
        gt = truth[r["target"]]["gt"][r["affordance"]]
        expect = (obj & gt).sum() / (obj | gt).sum()  # gt inside obj: |gt| / |obj|
        assert r["iou"] == pytest.approx(expect, abs=1e-6)
    # hand-computed per-affordance means and the headline mean
    per_hand = {}
    for aff in {r["affordance"] for r in rows}:
        vals = [
            truth[r["target"]]["gt"][aff].sum() / truth[r["target"]]["object"].sum()
            for r in rows
            if r["affordance"] == aff
        ]
        per_hand[aff] = float(np.mean(vals))
        assert s["per_affordance"][aff]["iou"] == pytest.approx(per_hand[aff], abs=1e-6)
    assert s["mean"]["iou"] == pytest.approx(np.mean(list(per_hand.values())), abs=1e-6)
    assert s["weights"] is None and "no model" in s["weights_note"]
    assert s["complete"] is True and s["target_foreground_sources"] == {"mask": len({r["target"] for r in rows})}


def test_runner_failure_gives_empty_prediction(umdi_small: SimpleNamespace) -> None:
    """A support part smaller than one patch predicts nothing (IoU 0) and says why."""
    samples = {s.name: s for s in umdi.load_dataset(umdi_small.root)}

    class FakeModel:
        config = Config(load_size=64, stride=8, crf=False)

        def describe(self, img, name="image", depth=None):  # noqa: ANN001 - a minimal stand-in
            from affcorrs.pipeline import ImageFeatures

            g = PatchGrid.for_image(64, 80, 8, 8)
            return ImageFeatures(
                img,
                g,
                torch.nn.functional.normalize(torch.ones(g.n, 4), dim=1),
                None,
                None,
                {"backbone": 0.0, "descriptors": 0.0},
            )

        def prepare_support(self, feats, parts, object_mask=None, depth=None):  # noqa: ANN001
            raise harness.InputError("part mask is smaller than one patch")

        def prepare_target(self, feats, target_mask=None, depth=None):  # noqa: ANN001
            raise harness.InputError("the target foreground covers no patch")

    runner = harness.PairRunner(samples, "affcorrs", "object", model=FakeModel())
    events = list(runner.run([("mug_01", [("mug_02", "grasp")])]))
    rows = [e[1] for e in events if e[0] == "row"]
    notes = [e[1] for e in events if e[0] == "note"]
    assert len(rows) == 1 and rows[0]["iou"] == 0.0 and rows[0]["fw"] == 0.0 and rows[0]["note"]
    assert notes and "smaller than one patch" in notes[0]["note"]


@pytest.mark.slow
@pytest.mark.needs(umdi.default_data_root().is_dir(), "real UMD_i data not available (../shared/data/UMD_i)")
def test_real_data_whole_object_floor(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("AFFCORRS_PAPER_TABLES", raising=False)
    s = harness.run_umdi(tmp_path / "real", "intra", method="whole-object", target_mask="object", limit=70)
    assert s["n_pairs"] == 70 and not s["complete"]
    assert len(s["per_affordance"]) == 7  # round-robin: every affordance in a short prefix
    assert 0.2 < s["mean"]["iou"] < 0.9
    text = (tmp_path / "real" / "report.md").read_text()
    assert "paper: AffCorrs" in text


def test_support_is_prepared_with_all_its_parts(umdi_small: SimpleNamespace) -> None:
    """The object frame joins a support's parts to its foreground, so the support is prepared
    with every annotated part whatever pairs run: --limit leaves each pair's result unchanged
    (the real-data check is tests/test_golden.py)."""
    samples = {s.name: s for s in umdi.load_dataset(umdi_small.root)}
    seen: list[set[str]] = []

    class RecordingModel:
        config = Config(load_size=64, stride=8, crf=False)

        def describe(self, img, name="image", depth=None):  # noqa: ANN001 - a minimal stand-in
            from affcorrs.features import ImageFeatures

            g = PatchGrid.for_image(64, 80, 8, 8)
            return ImageFeatures(img, g, torch.nn.functional.normalize(torch.ones(g.n, 4), dim=1), None, None)

        def prepare_support(self, feats, parts, object_mask=None, depth=None):  # noqa: ANN001
            seen.append(set(parts))
            raise harness.InputError("stop here")

        def prepare_target(self, feats, target_mask=None, depth=None):  # noqa: ANN001
            raise harness.InputError("no target")

    runner = harness.PairRunner(samples, "affcorrs", "object", model=RecordingModel())
    list(runner.run([("mug_01", [("mug_02", "grasp")])]))  # one pair of one part
    assert seen[0] == set(umdi_small.objects["mug_01"]) == {"grasp", "contain", "wrap-grasp"}


@pytest.mark.parametrize("crop", ["none", "object"])
def test_a_sample_is_described_once_per_role_only_when_cropped(umdi_small: SimpleNamespace, crop: str) -> None:
    """With ``crop: object`` a support's window (its object and parts) and a target's (its
    foreground) differ, so one image is described for each role; with ``none`` once for both."""
    from affcorrs.pipeline import AffCorrs
    from helpers.local_backbone import LOCAL, register_local

    register_local()
    model = AffCorrs.from_pretrained(
        LOCAL, weights="random", config={"load_size": 32, "stride": 4, "log_bin": False, "crf": False, "crop": crop}
    )
    samples = {s.name: s for s in umdi.load_dataset(umdi_small.root)}
    runner = harness.PairRunner(samples, "affcorrs", "object", model=model)
    rows = [e[1] for e in runner.run([("mug_01", [("mug_01", "grasp"), ("mug_02", "grasp")])]) if e[0] == "row"]
    assert len(rows) == 2 and all(0.0 <= r["iou"] <= 1.0 for r in rows)
    assert runner.counts["describes"] == (3 if crop == "object" else 2)
    boxes = [k for k in runner._feats]
    if crop == "object":
        assert set(boxes) == {("mug_01", "support"), ("mug_01", "target"), ("mug_02", "target")}
        tgt = runner.target("mug_02").target
        assert tgt.crop is not None and tgt.crop == model.target_crop(
            samples["mug_02"].load_rgb(), samples["mug_02"].load_object_mask()
        )
    else:
        assert set(boxes) == {"mug_01", "mug_02"}
