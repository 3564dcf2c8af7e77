"""The calibration's scoring is the benchmark's: a pair's IoU in calibrate equals eval --no-crf's."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from affcorrs import AffCorrs
from affcorrs.datasets import umdi
from affcorrs.eval.calibration import fit, leave_one_class_out, loco_folds, mean_over_affordances, run_grid, score_grid
from affcorrs.eval.harness import read_pairs_csv, run_umdi
from helpers.models import TINY_VIT

TINY = {"load_size": 64, "stride": 8, "crf": False, "kmeans_iters": 5, "precision": "fp32"}


@pytest.mark.slow
@pytest.mark.parametrize("target_mask", ["object", "saliency"])
def test_calibrate_iou_equals_eval_no_crf(
    umdi_small: SimpleNamespace, tiny_vit_file: Path, tmp_path: Path, target_mask: str
) -> None:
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

    run_umdi(
        tmp_path / "e",
        "intra",
        data_root=umdi_small.root,
        backbone=TINY_VIT,
        weights=str(tiny_vit_file),
        config=TINY,
        target_mask=target_mask,
    )
    rows = {
        (r["support"], r["target"], r["affordance"]): r["iou"] for r in read_pairs_csv(tmp_path / "e" / "pairs.csv")[0]
    }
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


def _tiny_samples_pairs(root: Path) -> tuple[list, dict]:
    samples = umdi.load_dataset(root)
    presence = umdi.affordance_presence(samples)
    return samples, {sp: umdi.enumerate_pairs(samples, sp, presence) for sp in umdi.SPLITS}


@pytest.mark.slow
def test_run_grid_reweighted_cues_equal_describe(umdi_small: SimpleNamespace, tiny_vit_file: Path) -> None:
    """run_grid re-weights one backbone pass: each grid point scores as features described
    at that point would (the colour and depth cue weights included)."""
    samples, pairs = _tiny_samples_pairs(umdi_small.root)
    model = AffCorrs.from_pretrained(TINY_VIT, weights=str(tiny_vit_file), config=TINY)
    grid = {
        "color_weight": (0.0, 0.5),
        "depth_weight": (0.0, 0.75),
        "n_target_clusters": (4, 6),
        "tau_qt": (0.2, 1.0),
        "background_factor": (0.5, 1.0),
    }
    res = run_grid(model, samples, grid, pairs)
    assert len(res.settings) == 2 * 2 * 2 * 2 and res.results["intra"].shape == (16, len(pairs["intra"]), 2)
    assert res.settings[5] == {"color_weight": 0.0, "depth_weight": 0.75, "n_target_clusters": 4, "tau_qt": 1.0}
    presence = umdi.affordance_presence(samples)
    gts = {s.name: {a: s.gt(a) for a in presence[s.name]} for s in samples}
    fg = {s.name: s.load_object_mask() for s in samples}
    for si in (0, 5, 15):  # a few settings, described from scratch
        st = res.settings[si]
        m = AffCorrs(model.backbone, model.config.replace(**{k: v for k, v in st.items() if k != "tau_qt"}), TINY_VIT)
        feats = {s.name: m.describe(s.load_rgb(), depth=s.depth, name=s.name) for s in samples}
        direct = score_grid(m, feats, gts, fg, pairs["inter"], [st["tau_qt"]], [m.config.tau_tr], [0.5, 1.0])
        np.testing.assert_allclose(res.results["inter"][si], direct[0], atol=1e-6)
    assert len({res.results["intra"][si].tobytes() for si in range(16)}) > 8  # the grid points differ


@pytest.mark.slow
def test_loco_folds_are_leave_one_class_out_and_cached(
    umdi_small: SimpleNamespace, tiny_vit_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from affcorrs.eval import calibration

    samples, pairs = _tiny_samples_pairs(umdi_small.root)
    model = AffCorrs.from_pretrained(TINY_VIT, weights=str(tiny_vit_file), config=TINY)
    grid = {"tau_qt": (0.2, 1.0), "background_factor": (0.5, 1.0, 2.0)}
    info = loco_folds(model, samples, grid, ("intra", "inter"), cache=tmp_path / "loco", key={"k": 1})
    res = run_grid(model, samples, grid, pairs)
    _, chosen = leave_one_class_out(res.results, pairs, ("intra", "inter"))
    assert info["folds"] == {c: res.values(si, bi) for c, (si, bi) in chosen.items()}
    assert set(info["folds"]) == {"mug", "knife", "hammer"}
    assert info["held_out"] == pytest.approx(res.held_out(("intra", "inter"))[1])
    # each image's backbone pass was kept, and a grid run from that cache scores the same
    assert len(list((tmp_path / "grid_features").glob("*.safetensors"))) == len(samples)
    again = run_grid(model, samples, grid, pairs, feature_cache=tmp_path / "grid_features")
    np.testing.assert_array_equal(again.results["inter"], res.results["inter"])

    def boom(*a: object, **k: object) -> None:
        raise AssertionError("the cache was not used")

    monkeypatch.setattr(calibration, "run_grid", boom)
    assert (
        loco_folds(model, samples, grid, ("intra", "inter"), cache=tmp_path / "loco", key={"k": 1})["folds"]
        == info["folds"]
    )
    with pytest.raises(AssertionError, match="cache"):  # another key is another fit
        loco_folds(model, samples, grid, ("intra", "inter"), cache=tmp_path / "loco", key={"k": 2})


@pytest.fixture
def calibrated_tiny_vit() -> str:
    """The tiny ViT registered with a calibration record and a small grid."""
    from affcorrs.backbones import REGISTRY, BackboneSpec, register
    from affcorrs.backbones.calibration import Calibration
    from affcorrs.backbones.vit import FACETS, build_vit
    from helpers.models import TINY_TIMM

    name = "test_vit_tiny_calibrated"
    cal = Calibration(
        values={"tau_qt": 1.0, "background_factor": 1.0},
        data="test",
        objective="test",
        command="test",
        commit="test",
        grid={"tau_qt": (0.2, 1.0), "background_factor": (0.5, 1.0, 2.0)},
    )
    register(
        BackboneSpec(
            name=name,
            builder=build_vit,
            num_layers=12,
            facets=FACETS,
            has_saliency=True,
            extra={"timm": "vit_small_patch8_224", "timm_kwargs": TINY_TIMM},
            description="test-only calibrated tiny ViT",
            calibration=cal,
        ),
        replace=True,
    )
    yield name
    REGISTRY.pop(name, None)


@pytest.mark.slow
def test_eval_loco_runs_each_class_with_its_held_out_constants(
    umdi_small: SimpleNamespace,
    tiny_vit_file: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    calibrated_tiny_vit: str,
) -> None:
    monkeypatch.setenv("AFFCORRS_CACHE", str(tmp_path / "cache"))
    common = dict(
        data_root=umdi_small.root, backbone=calibrated_tiny_vit, weights=str(tiny_vit_file), target_mask="object"
    )
    s = run_umdi(tmp_path / "loco", "inter", calibration="loco", config=TINY, **common)
    cal = s["constants_fitted_on_umdi"]
    assert cal["mode"] == "loco" and s["calibration"] == "loco"
    folds = cal["loco"]["folds"]
    assert set(folds) == {"mug", "knife", "hammer"}
    assert (tmp_path / "cache" / "loco").is_dir()
    rows = {
        r["support"] + r["target"] + r["affordance"]: r["iou"]
        for r in read_pairs_csv(tmp_path / "loco" / "pairs.csv")[0]
    }
    cls = {x.name: x.cls for x in umdi.load_dataset(umdi_small.root)}
    for c, values in folds.items():  # each class's pairs equal a registry run under its fold's values
        ref = run_umdi(tmp_path / f"ref_{c}", "inter", config={**TINY, **values}, **common)
        ref_rows = [r for r in read_pairs_csv(tmp_path / f"ref_{c}" / "pairs.csv")[0] if cls[r["target"]] == c]
        assert ref_rows and ref["calibration"] == "registry"
        for r in ref_rows:
            assert rows[r["support"] + r["target"] + r["affordance"]] == pytest.approx(r["iou"], abs=1e-6)
    report = (tmp_path / "loco" / "report.md").read_text()
    assert "held-out constants (LOCO)" in report and "| held-out target class |" in report
    assert "in-sample constants" in (tmp_path / f"ref_{c}" / "report.md").read_text()


def test_eval_loco_refuses_uncalibrated_backbones(
    umdi_small: SimpleNamespace, tiny_vit_file: Path, tmp_path: Path
) -> None:
    from affcorrs.errors import InputError

    with pytest.raises(InputError, match="no calibration grid"):
        run_umdi(
            tmp_path / "e",
            "intra",
            data_root=umdi_small.root,
            backbone=TINY_VIT,
            weights=str(tiny_vit_file),
            config=TINY,
            calibration="loco",
        )


@pytest.mark.slow
def test_eval_no_depth_reads_no_depth(umdi_small: SimpleNamespace, tiny_vit_file: Path, tmp_path: Path) -> None:
    """--no-depth: the image-only foreground instead of the RGB-D one, and the depth cue refused."""
    from affcorrs.errors import InputError

    cfg = {**TINY, "foreground": "pixel"}
    common = dict(data_root=umdi_small.root, backbone=TINY_VIT, weights=str(tiny_vit_file), limit=6)
    with_depth = run_umdi(tmp_path / "d", "intra", config=cfg, **common)
    rgb = run_umdi(tmp_path / "rgb", "intra", config=cfg, depth=False, **common)
    assert set(with_depth["target_foreground_sources"]) == {"rgbd"}
    assert set(rgb["target_foreground_sources"]) == {"image"} and rgb["depth"] is False
    assert "RGB only" in (tmp_path / "rgb" / "report.md").read_text()
    with pytest.raises(InputError, match="no-depth"):
        run_umdi(tmp_path / "x", "intra", config={**cfg, "depth_weight": 0.5}, depth=False, **common)
