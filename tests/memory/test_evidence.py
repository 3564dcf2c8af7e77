"""What the model says about a support or a transfer: global descriptors, evidence, the cycle check."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from affcorrs.backbones.base import PatchGrid
from affcorrs.descriptors import pixel_to_patch_mask
from affcorrs.errors import InputError
from affcorrs.memory.evidence import (
    EMPTY_PLACE,
    class_token_descriptor,
    cycle_consistency,
    part_place,
    placement_evidence,
    pooled_descriptor,
    transfer_evidence,
    transferred_patches,
)
from affcorrs.scoring import match_target, score_part
from helpers.scenes import make_scene


def test_pooled_descriptor_is_the_unit_mean_of_the_object_patches():
    desc = torch.tensor([[3.0, 0.0], [1.0, 0.0], [0.0, 100.0]])
    g = pooled_descriptor(desc, torch.tensor([True, True, False]))
    assert np.allclose(g, [1.0, 0.0])
    with pytest.raises(InputError, match="covers no patch"):
        pooled_descriptor(desc, torch.zeros(3, dtype=torch.bool))


def test_class_token_descriptor_needs_the_token(model):
    img = make_scene(0)[0]
    g = class_token_descriptor(model.describe(img, cls=True))
    assert g.shape == (48,) and np.linalg.norm(g) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(InputError, match="no class token"):
        class_token_descriptor(model.describe(img))


def test_cycle_brings_a_part_back_onto_its_own_copy_and_evidence_is_in_range(model):
    img, parts = make_scene(0)
    feats = model.describe(img)
    sup = model.prepare_support(feats, parts=parts)
    # the support image itself as the target (the object as its foreground: the random tiny
    # model's saliency does not find it)
    tgt = model.prepare_target(feats, target_mask=parts["grasp"] | parts["body"])
    bg = model.config.resolved_background_energy
    m = match_target(sup, tgt)
    for part in ("grasp", "body"):
        ps = score_part(sup, part, tgt, m)
        ev = transfer_evidence(sup, part, tgt, m, ps.clusters.numpy(), bg)
        assert set(ev) == {"qt", "tr", "best", "cover"}
        assert -1.0 <= ev["qt"] <= 1.0 + 1e-5 and -1.0 <= ev["tr"] <= 1.0 + 1e-5
        assert 0.0 <= ev["cover"] <= 1.0 and ev["best"] == pytest.approx(float(ps.clusters.max()))
        cyc = cycle_consistency(model, feats, part, ps.scores > bg, tgt, sup.part(part).query)
        fg = tgt.labels >= 0
        q = sup.part(part).query
        assert cyc["support_cover"] == pytest.approx(float((q & fg).sum()) / float(fg.sum()))
        assert cyc["cycle"] > 0.5, (part, cyc)
    # a region smaller than one patch brings nothing back, and wrong grids are refused
    none = np.zeros(img.shape[:2], bool)
    assert cycle_consistency(model, feats, "grasp", none, tgt, sup.part("grasp").query)["cycle"] == 0.0
    with pytest.raises(ValueError, match="back target's grid"):
        cycle_consistency(model, feats, "grasp", none, tgt, sup.part("grasp").query[:-1])


def test_the_cycle_memo_prepares_each_query_once_and_changes_nothing(model, monkeypatch):
    img, parts = make_scene(0)
    feats = model.describe(img)
    sup = model.prepare_support(feats, parts=parts)
    tgt = model.prepare_target(feats, target_mask=parts["grasp"] | parts["body"])
    grid = feats.grid
    q = sup.part("grasp").query
    # two pixel masks with the same patches: the part's mask, and it less one pixel off the
    # patch centres' rows and columns (pixel_to_patch_mask keeps a patch by its majority)
    region = parts["grasp"].copy()
    ys, xs = np.nonzero(region)
    region[ys[0], xs[0]] = False
    same = pixel_to_patch_mask(torch.from_numpy(region), grid)
    assert torch.equal(same, pixel_to_patch_mask(torch.from_numpy(parts["grasp"]), grid))
    calls = {"n": 0}
    real = type(model).prepare_support

    def counting(self, *a, **kw):
        calls["n"] += 1
        return real(self, *a, **kw)

    monkeypatch.setattr(type(model), "prepare_support", counting)
    memo: dict = {}
    plain = [cycle_consistency(model, feats, "grasp", m, tgt, q) for m in (parts["grasp"], region)]
    assert calls["n"] == 2
    calls["n"] = 0
    memoed = [cycle_consistency(model, feats, "grasp", m, tgt, q, memo=memo) for m in (parts["grasp"], region)]
    assert calls["n"] == 1 and len(memo) == 1 and memoed == plain
    none = np.zeros(img.shape[:2], bool)  # no patch: remembered as nothing to bring back
    assert cycle_consistency(model, feats, "grasp", none, tgt, q, memo=memo)["cycle"] == 0.0
    assert cycle_consistency(model, feats, "grasp", none, tgt, q, memo=memo)["cycle"] == 0.0
    assert calls["n"] == 2 and len(memo) == 2


class _Obj:
    """What part_place reads of a target: its grid and its labels (-1 off the object)."""

    def __init__(self, obj: np.ndarray) -> None:
        self.grid = PatchGrid(obj.shape[0], obj.shape[1], 1, 1, obj.shape)
        self.labels = torch.from_numpy(np.where(obj.reshape(-1), 0, -1))


def _cols(rows: int, cols: int, on: range) -> torch.Tensor:
    m = np.zeros((rows, cols), bool)
    m[:, list(on)] = True
    return torch.from_numpy(m.reshape(-1))


def test_part_place_is_the_parts_distance_from_the_centre_in_standard_deviations():
    obj = _Obj(np.ones((3, 9), bool))  # 27 patches: columns 0..8 three times, rows 0..2 nine times
    sd_u = np.sqrt(3 * 60 / 26)  # the columns' sample variance: 3 * sum((c - 4)^2) / (27 - 1)
    u, v = part_place(obj, _cols(3, 9, range(7, 9)))  # the last two columns: 3.5 from the centre
    assert u == pytest.approx(3.5 / sd_u) and v == pytest.approx(0.0, abs=1e-6)
    u0, _ = part_place(obj, _cols(3, 9, range(0, 2)))  # the other end: the same distance
    assert u0 == pytest.approx(u)
    assert part_place(obj, _cols(3, 9, range(0))) is None
    with pytest.raises(ValueError, match="target's grid"):
        part_place(obj, torch.zeros(5, dtype=torch.bool))


def test_placement_compares_where_the_part_lies_in_the_support_and_the_target():
    sup, tgt = _Obj(np.ones((3, 9), bool)), _Obj(np.ones((3, 9), bool))
    end = _cols(3, 9, range(7, 9))
    at_end = placement_evidence(sup, end, tgt, _cols(3, 9, range(0, 2)))
    assert at_end["place"] == pytest.approx(0.0, abs=1e-6)  # an end against an end
    middle = placement_evidence(sup, end, tgt, _cols(3, 9, range(4, 5)))
    assert middle["place"] == pytest.approx(-3.5 / np.sqrt(3 * 60 / 26))
    assert middle["place_ut"] == pytest.approx(0.0, abs=1e-6) and middle["place_us"] > 1.3
    empty = placement_evidence(sup, end, tgt, _cols(3, 9, range(0)))
    assert empty["place"] == EMPTY_PLACE and empty["place_ut"] == -1.0


def test_transferred_patches_are_the_foreground_patches_of_clusters_above_the_energy():
    t = _Obj(np.ones((1, 4), bool))
    t.labels = torch.tensor([0, 1, -1, 1])
    assert transferred_patches(t, np.array([0.1, 0.9]), 0.5).tolist() == [False, True, False, True]
