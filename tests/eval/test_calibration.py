"""The calibration's scoring is the benchmark's: a pair's IoU in calibrate equals eval --no-crf's."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from helpers.models import TINY_VIT

from affcorrs import AffCorrs
from affcorrs.eval import umdi
from affcorrs.eval.calibration import fit, leave_one_class_out, mean_over_affordances, score_grid
from affcorrs.eval.harness import read_pairs_csv, run_umdi

TINY = {"load_size": 64, "stride": 8, "crf": False, "kmeans_iters": 5, "bf16": False}


@pytest.mark.parametrize("target_mask", ["object", "saliency"])
def test_calibrate_iou_equals_eval_no_crf(umdi_small: SimpleNamespace, tiny_vit_file: Path, tmp_path: Path,
                                          target_mask: str) -> None:
    samples = umdi.load_dataset(umdi_small.root)
    presence = umdi.affordance_presence(samples)
    pairs = umdi.enumerate_pairs(samples, "intra", presence)
    model = AffCorrs.from_pretrained(TINY_VIT, weights=str(tiny_vit_file), config=TINY)
    cfg = model.config
    feats = {s.name: model.describe(s.load_rgb(), name=s.name) for s in samples}
    gts = {s.name: {a: s.gt(a) for a in presence[s.name]} for s in samples}
    fg = {s.name: s.load_object_mask() if target_mask == "object" else None for s in samples}
    factor = cfg.resolved_background_energy / (cfg.n_query_clusters / (2 * cfg.n_target_clusters))
    grid = score_grid(model, feats, gts, fg, pairs, [cfg.tau_qt, 1.0], [cfg.tau_tr], [factor, 3.0])
    assert grid.shape == (2, len(pairs), 2)

    run_umdi(tmp_path / "e", "intra", data_root=umdi_small.root, backbone=TINY_VIT, weights=str(tiny_vit_file),
             config=TINY, target_mask=target_mask)
    rows = {(r["support"], r["target"], r["affordance"]): r["iou"] for r in read_pairs_csv(tmp_path / "e" / "pairs.csv")[0]}
    assert len(rows) == len(pairs)
    ours = np.array([rows[p.key] for p in pairs])
    np.testing.assert_allclose(grid[0, :, 0], ours, atol=1e-6)  # pairs.csv keeps 6 decimals
    assert np.abs(grid[1, :, 1] - ours).max() > 0  # other constants are other numbers


def test_fit_and_leave_one_class_out_by_hand() -> None:
    def pair(s: str, t: str, a: str) -> SimpleNamespace:
        return SimpleNamespace(support=SimpleNamespace(cls=s), target=SimpleNamespace(cls=t), affordance=a)

    pairs = {"intra": [pair("mug", "mug", "grasp"), pair("cup", "cup", "contain"), pair("knife", "knife", "cut")]}
    # 2 settings x 3 pairs x 1 background energy: setting 1 wins on all pairs only thanks to the mug pair
    iou = np.array([[[0.2], [0.9], [0.8]], [[1.0], [0.8], [0.3]]])
    (si, bi), objective = fit({"intra": iou}, pairs, ("intra",))
    assert (si, bi) == (1, 0)
    np.testing.assert_allclose(objective[:, 0], [1.9 / 3, 2.1 / 3])
    held, chosen = leave_one_class_out({"intra": iou}, pairs, ("intra",))
    # without the mug pair the fit prefers setting 0 (0.85 vs 0.55), so the held-out mug gets 0.2
    assert chosen == {"cup": (1, 0), "knife": (1, 0), "mug": (0, 0)}
    np.testing.assert_allclose(held["intra"], [0.2, 0.8, 0.3])
    np.testing.assert_allclose(mean_over_affordances(iou, pairs["intra"]), [[1.9 / 3], [2.1 / 3]])
