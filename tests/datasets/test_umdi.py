"""Tests for affcorrs.datasets.umdi: the UMD_i layout, loaders, presence and pairs."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affcorrs.datasets import umdi
from affcorrs.datasets.umdi import (
    AFFORDANCES,
    Pair,
    Sample,
    affordance_presence,
    default_data_root,
    enumerate_pairs,
    load_dataset,
)
from affcorrs.errors import DatasetError
from helpers.require import missing

H, W = 12, 16

# Synthetic objects and the affordances whose GT channel holds 1s.
OBJECTS: dict[str, tuple[str, ...]] = {
    "mug_01": ("grasp", "contain", "wrap-grasp"),
    "mug_02": ("contain", "wrap-grasp"),
    "mug_03": ("grasp", "contain", "wrap-grasp"),
    "cup_01": ("contain", "wrap-grasp"),
    "cup_02": ("contain", "wrap-grasp"),
    "knife_01": ("grasp", "cut"),
    "knife_02": ("grasp", "cut"),
    "hammer_01": ("grasp", "pound"),
}
# Hand count, per affordance.  grasp: {mug_01, mug_03, knife_01, knife_02, hammer_01}
# -> intra 2 (mugs) + 2 (knives) = 4, inter 5*4 - 4 = 16.  cut: the two knives -> 2/0.
# contain and wrap-grasp: 3 mugs + 2 cups -> intra 3*2 + 2*1 = 8, inter 5*4 - 8 = 12.
# pound: one hammer -> 0/0.  scoop, support: nobody.
INTRA = {"grasp": 4, "cut": 2, "scoop": 0, "contain": 8, "pound": 0, "support": 0, "wrap-grasp": 8}
INTER = {"grasp": 16, "cut": 0, "scoop": 0, "contain": 12, "pound": 0, "support": 0, "wrap-grasp": 12}


def _write_sample(folder: Path, affs: tuple[str, ...], frame: str = "00000001") -> None:
    folder.mkdir(parents=True)
    stem = f"{folder.name}_{frame}"
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200
    Image.fromarray(rgb).save(folder / f"{stem}_rgb.jpg")
    mask = np.zeros((H, W), np.uint8)
    mask[2:10, 3:13] = 255
    Image.fromarray(mask).save(folder / f"{stem}_mask.jpg")
    Image.fromarray(np.full((H, W), 1234, np.uint16)).save(folder / f"{stem}_depth.png")
    labels = np.zeros((H, W, len(AFFORDANCES)), np.uint8)
    for a in affs:
        k = AFFORDANCES.index(a)
        labels[2 + k % 3 : 5 + k % 3, 3:6, k] = 1
    # Rank values other than 1 are not ground truth: "scoop" holds only 2s.
    labels[0, 0, AFFORDANCES.index("scoop")] = 2
    np.save(folder / f"{stem}_label_rank.npy", labels)


@pytest.fixture()
def fake_root(tmp_path: Path) -> Path:
    root = tmp_path / "UMD_i"
    for name, affs in OBJECTS.items():
        _write_sample(root / "dataset" / name, affs)
    (root / "README.md").write_text("fake\n")
    (root / "dataset" / "notes.txt").write_text("not a sample\n")
    return root


def test_load_dataset_sorted_with_classes(fake_root: Path) -> None:
    samples = load_dataset(fake_root)
    assert [s.name for s in samples] == sorted(OBJECTS)
    assert Counter(s.cls for s in samples) == {"mug": 3, "cup": 2, "knife": 2, "hammer": 1}
    s = samples[0]
    assert s.rgb.name.endswith("_rgb.jpg") and s.labels.name.endswith("_label_rank.npy")
    # The dataset/ folder itself is accepted as root too.
    assert load_dataset(fake_root / "dataset") == samples
    assert load_dataset(str(fake_root)) == samples


def test_sample_loaders(fake_root: Path) -> None:
    s = {x.name: x for x in load_dataset(fake_root)}["knife_01"]
    rgb = s.load_rgb()
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    mask = s.load_object_mask()
    assert mask.shape == (H, W) and mask.dtype == np.bool_
    assert mask[5, 7] and not mask[0, 0] and mask.sum() == 8 * 10
    depth = s.load_depth()
    assert depth.shape == (H, W) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 1.234, rtol=1e-6)
    labels = s.load_labels()
    assert labels.shape == (H, W, 7) and labels.dtype == np.uint8
    g = s.gt("cut")
    assert g.dtype == np.bool_ and g.sum() == 9
    assert not s.gt("scoop").any()  # only rank 2 there
    assert np.array_equal(s.gt("grasp", labels=labels), labels[..., 0] == 1)
    with pytest.raises(ValueError, match="unknown affordance"):
        s.gt("throw")


def test_presence(fake_root: Path) -> None:
    pres = affordance_presence(load_dataset(fake_root))
    assert pres == {k: frozenset(v) for k, v in OBJECTS.items()}


def test_presence_cache(fake_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    samples = load_dataset(fake_root)
    cache = tmp_path / "cache"
    first = affordance_presence(samples, cache_dir=cache)
    data = json.loads((cache / "umdi_presence.json").read_text())
    assert len(data["entries"]) == len(OBJECTS)

    def boom(self: Sample) -> np.ndarray:
        raise AssertionError("label file loaded despite the cache")

    with monkeypatch.context() as m:
        m.setattr(Sample, "load_labels", boom)
        assert affordance_presence(samples, cache_dir=cache) == first

    # A changed label file is recomputed (size and mtime change).
    s = next(x for x in samples if x.name == "hammer_01")
    lab = np.zeros((H, W, 7), np.int64)
    lab[1, 1, AFFORDANCES.index("support")] = 1
    np.save(s.labels, lab)
    st = s.labels.stat()
    os.utime(s.labels, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    again = affordance_presence(samples, cache_dir=cache)
    assert again["hammer_01"] == frozenset({"support"})
    assert {k: v for k, v in again.items() if k != "hammer_01"} == {k: v for k, v in first.items() if k != "hammer_01"}


def test_presence_cache_garbage_ignored(fake_root: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "umdi_presence.json").write_text("{not json")
    samples = load_dataset(fake_root)
    assert affordance_presence(samples, cache_dir=cache) == affordance_presence(samples)
    assert json.loads((cache / "umdi_presence.json").read_text())["version"] == 1


@pytest.mark.parametrize("split,expected", [("intra", INTRA), ("inter", INTER)])
def test_pair_counts(fake_root: Path, split: str, expected: dict[str, int]) -> None:
    pairs = enumerate_pairs(load_dataset(fake_root), split)
    assert Counter(p.affordance for p in pairs) == {a: n for a, n in expected.items() if n}
    assert len(pairs) == sum(expected.values())
    keys = [p.key for p in pairs]
    assert len(set(keys)) == len(keys)
    order = [(AFFORDANCES.index(a), s, t) for s, t, a in keys]
    assert order == sorted(order)
    for p in pairs:
        assert p.support.name != p.target.name
        assert (p.support.cls == p.target.cls) == (split == "intra")


def test_pair_details(fake_root: Path) -> None:
    samples = load_dataset(fake_root)
    intra = [p.key for p in enumerate_pairs(samples, "intra")]
    assert intra[:4] == [
        ("knife_01", "knife_02", "grasp"),
        ("knife_02", "knife_01", "grasp"),
        ("mug_01", "mug_03", "grasp"),
        ("mug_03", "mug_01", "grasp"),
    ]
    inter = enumerate_pairs(samples, "inter")
    assert inter[0] == Pair(
        support=next(s for s in samples if s.name == "hammer_01"),
        target=next(s for s in samples if s.name == "knife_01"),
        affordance="grasp",
    )
    # An explicit presence map is used as given.
    pres = {s.name: frozenset() for s in samples} | {"mug_01": frozenset({"pound"})}
    assert [p.key for p in enumerate_pairs(samples, "inter", presence=pres)] == []
    pres["hammer_01"] = frozenset({"pound"})
    assert [p.key for p in enumerate_pairs(samples, "inter", presence=pres)] == [
        ("hammer_01", "mug_01", "pound"),
        ("mug_01", "hammer_01", "pound"),
    ]


def test_enumerate_pairs_errors(fake_root: Path) -> None:
    samples = load_dataset(fake_root)
    with pytest.raises(ValueError, match="unknown split"):
        enumerate_pairs(samples, "cross")
    with pytest.raises(ValueError, match="presence"):
        enumerate_pairs(samples, "intra", presence={})
    with pytest.raises(ValueError, match="duplicate"):
        enumerate_pairs(samples + samples[:1], "intra")


def test_missing_root(tmp_path: Path) -> None:
    with pytest.raises(DatasetError) as exc:
        load_dataset(tmp_path / "nope")
    assert "nope" in exc.value.message
    assert "AFFCORRS_UMDI" in (exc.value.hint or "") and "--data" in (exc.value.hint or "")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no UMD_i sample folders"):
        load_dataset(tmp_path / "empty")


def test_missing_default_root_says_where_it_looked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No --data and no $AFFCORRS_UMDI in a fresh clone: the error names the default path it
    looked at, says it is the default, and gives the fix."""
    monkeypatch.delenv("AFFCORRS_UMDI", raising=False)
    monkeypatch.setattr(umdi, "default_data_root", lambda: tmp_path / "shared" / "data" / "UMD_i")
    with pytest.raises(DatasetError) as exc:
        load_dataset()
    msg = exc.value.message
    assert str(tmp_path / "shared" / "data" / "UMD_i") in msg and "(the default: ../shared/data/UMD_i" in msg
    assert exc.value.hint == "pass --data DIR or set AFFCORRS_UMDI to the UMD_i folder (or its dataset/ subfolder)"
    monkeypatch.setenv("AFFCORRS_UMDI", str(tmp_path / "typo"))
    monkeypatch.setattr(umdi, "default_data_root", lambda: tmp_path / "typo")
    with pytest.raises(DatasetError, match=r"typo' \(from \$AFFCORRS_UMDI\) does not exist"):
        load_dataset()


def test_depth_of_another_unit_is_a_dataset_error(fake_root: Path) -> None:
    """The depth goes through the one loader: a 0 / 1 depth (metres as integers) names the sample."""
    s = {x.name: x for x in load_dataset(fake_root)}["mug_02"]
    Image.fromarray(np.ones((H, W), np.uint16)).save(s.depth)
    with pytest.raises(DatasetError, match=r"depth image of mug_02 .*median valid depth is 0.001 m") as exc:
        s.load_depth()
    assert "depth_scale" in (exc.value.hint or "")


def test_missing_file_named(fake_root: Path) -> None:
    next((fake_root / "dataset" / "cup_02").glob("*_depth.png")).unlink()
    with pytest.raises(DatasetError) as exc:
        load_dataset(fake_root)
    assert "cup_02" in exc.value.message and "_depth.png" in exc.value.message


def test_bad_folder_name(fake_root: Path) -> None:
    (fake_root / "dataset" / "mystery").mkdir()
    with pytest.raises(DatasetError, match="mystery"):
        load_dataset(fake_root)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((H, W, 6), np.uint8),
        np.zeros((H, W), np.uint8),
        np.zeros((H + 1, W, 7), np.uint8),
        np.zeros((H, W, 7), np.float32),
    ],
)
def test_bad_label_file(fake_root: Path, bad: np.ndarray) -> None:
    s = {x.name: x for x in load_dataset(fake_root)}["mug_02"]
    np.save(s.labels, bad)
    with pytest.raises(DatasetError) as exc:
        s.load_labels()
    assert s.labels.name in exc.value.message
    with pytest.raises(DatasetError):
        affordance_presence([s])


def test_pickled_label_file_rejected(fake_root: Path) -> None:
    s = {x.name: x for x in load_dataset(fake_root)}["mug_02"]
    np.save(s.labels, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match="cannot read label file"):
        s.load_labels()


def test_env_var_override(fake_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AFFCORRS_UMDI", str(fake_root))
    assert default_data_root() == fake_root
    assert [s.name for s in load_dataset()] == sorted(OBJECTS)


def test_default_root_cwd_then_repo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("AFFCORRS_UMDI", raising=False)
    (tmp_path / "shared" / "data" / "UMD_i").mkdir(parents=True)
    (tmp_path / "proj").mkdir()
    monkeypatch.chdir(tmp_path / "proj")
    assert default_data_root() == (tmp_path / "shared" / "data" / "UMD_i").resolve()
    (tmp_path / "lonely" / "deep").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "lonely" / "deep")
    repo = Path(umdi.__file__).resolve().parents[3]
    assert default_data_root() == (repo.parent / "shared" / "data" / "UMD_i").resolve()


# ------------------------------------------------------------------------ real data

# Pair counts of the real UMD_i (per-object presence from the label files; totals
# intra 1606, inter 6040).  E.g. cut: knife 11, scissors 7, shears 2 -> intra
# 11*10 + 7*6 + 2*1 = 154, inter 20*19 - 154 = 226.
REAL_INTRA = {"grasp": 450, "cut": 154, "scoop": 78, "contain": 466, "pound": 26, "support": 58, "wrap-grasp": 374}
REAL_INTER = {"grasp": 4242, "cut": 226, "scoop": 132, "contain": 1016, "pound": 64, "support": 32, "wrap-grasp": 328}


def test_real_umdi(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    root = default_data_root()
    if not root.is_dir():
        missing(f"real UMD_i data not found at {root} (set AFFCORRS_UMDI to run this test)")
    samples = load_dataset(root)
    assert len(samples) == 94
    assert len({s.cls for s in samples}) == 16
    pres = affordance_presence(samples)
    for split, expected in (("intra", REAL_INTRA), ("inter", REAL_INTER)):
        counts = Counter(p.affordance for p in enumerate_pairs(samples, split, presence=pres))
        assert {a: counts.get(a, 0) for a in AFFORDANCES} == expected
    s = samples[0]
    assert s.load_rgb().shape[:2] == s.load_labels().shape[:2] == s.load_depth().shape == s.load_object_mask().shape
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""
