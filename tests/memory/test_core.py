"""The affordance memory: retrieval, fusion, views, presence, and the CLI's --support auto."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
import torch
from PIL import Image

from affcorrs import AffCorrs
from affcorrs.cli.main import main
from affcorrs.errors import InputError, LibraryError
from affcorrs.library import Library
from affcorrs.memory import (
    MEMORY_DEFAULTS,
    RERANK_RULES,
    Memory,
    class_token_descriptor,
    cycle_consistency,
    fuse_scores,
    fusion_weights,
    mirror,
    pooled_descriptor,
    rank,
    rerank,
    rerank_score,
    retrieve,
    scene_transfer,
    transfer_evidence,
    vote_masks,
)
from affcorrs.records import load_tensors, save_tensors
from affcorrs.scoring import match_target, part_presence, score_part
from affcorrs.skills.camera import Camera
from affcorrs.scenes import (
    SceneConfig,
    concavity,
    elongation,
    fused_elongation,
    object_decision,
    transfer_scene,
)
from helpers.library import TINY_CONFIG, write_pngs
from helpers.models import TINY_VIT
from helpers.scenes import make_scene, rgbd_scene


@pytest.fixture(scope="module")
def model(tiny_vit_file):
    return AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)


def _other_scene(seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    img, parts = make_scene(3 * seed, seed=seed)
    img = np.clip(img.astype(int) + rng.integers(-60, 60, 3), 0, 255).astype(np.uint8)  # another colour
    return img, parts


# --------------------------------------------------------------------------- pure functions


def test_pooled_descriptor_is_the_unit_mean_of_the_object_patches():
    desc = torch.tensor([[3.0, 0.0], [1.0, 0.0], [0.0, 100.0]])
    g = pooled_descriptor(desc, torch.tensor([True, True, False]))
    assert np.allclose(g, [1.0, 0.0])
    with pytest.raises(InputError, match="covers no patch"):
        pooled_descriptor(desc, torch.zeros(3, dtype=torch.bool))


def test_rank_puts_a_copy_of_the_query_first_and_orders_by_cosine():
    m = np.array([[1, 0, 0], [0.6, 0.8, 0], [0, 0, 1], [0.8, 0.6, 0]], np.float32)
    idx, s = rank(np.array([0.8, 0.6, 0], np.float32), m, 3)
    assert idx.tolist() == [3, 1, 0] and s[0] == pytest.approx(1.0)
    assert s.tolist() == sorted(s.tolist(), reverse=True)
    idx, _ = rank(m[2], m, 4)  # k = M: a full sort
    assert idx[0] == 2
    with pytest.raises(ValueError):
        rank(m[0], m, 5)


def test_fusion_of_identical_maps_is_that_map_and_weights_sum_to_one():
    rng = np.random.default_rng(0)
    s = rng.random((5, 7)).astype(np.float32)
    for rule in ("weighted", "mean", "max"):
        w = fusion_weights([0.9, 0.5, 0.7], rule)
        assert w.sum() == pytest.approx(1.0)
        np.testing.assert_allclose(fuse_scores([s, s, s], w, rule), s, rtol=1e-6)
    assert fusion_weights([0.6, 0.2], "weighted").tolist() == pytest.approx([0.75, 0.25])
    assert fusion_weights([-0.5, -0.1], "weighted").tolist() == [0.5, 0.5]  # all floored to 0: equal
    a, b = np.zeros((2, 2), np.float32), np.ones((2, 2), np.float32)
    np.testing.assert_allclose(fuse_scores([a, b], [0.25, 0.75], "weighted"), 0.75)
    np.testing.assert_allclose(fuse_scores([a, b], [0.25, 0.75], "max"), 1.0)
    with pytest.raises(InputError, match="fusion rule"):
        fusion_weights([1.0], "median")


def test_part_presence_is_the_likely_match_rule_with_its_evidence():
    m = np.zeros((4, 4), bool)
    m[1, 1] = True
    p = part_presence(np.array([0.01, 0.2]), 0.1, m)
    assert p["present"] is True and p["best_score"] == 0.2 and p["mask_pixels"] == 1 and p["reason"] is None
    p = part_presence(np.array([0.01, 0.05]), 0.1, m)
    assert p["present"] is False and "background energy" in p["reason"]
    assert part_presence(np.array([0.5]), 0.1, np.zeros((4, 4), bool))["present"] is False


# --------------------------------------------------------------------------- the memory


@pytest.fixture()
def lib(tmp_path):
    lib = Library(tmp_path / "lib")
    img, parts = make_scene(0)
    lib.add("mug", img, parts, cls="mug")
    for i in (1, 2):
        o, p = _other_scene(i + 3)
        lib.add(f"other{i}", o, {"grasp": p["grasp"]}, cls="thing")
    return lib


def test_retrieval_ranks_a_copy_of_the_target_first(lib, model):
    img, _ = make_scene(0)
    r = retrieve(lib, model, img, part="grasp", k=3)
    assert r.hits[0].entry == "mug" and r.hits[0].view == "original"
    # not exactly 1: a support pools over its foreground joined with its part masks
    assert r.hits[0].score > 0.99 and r.hits[0].score > r.hits[1].score
    assert r.candidates == 6  # 3 entries x 2 views
    assert [h.score for h in r.hits] == sorted((h.score for h in r.hits), reverse=True)
    # the mirror of the target finds the mug's mirror view first
    r = retrieve(lib, model, mirror(img), part="grasp", k=1)
    assert (r.hits[0].entry, r.hits[0].view) == ("mug", "mirror")


def test_cls_retrieval_ranks_a_copy_of_the_target_and_of_its_mirror_first(lib, model):
    img, _ = make_scene(0)
    mem = Memory(lib, model, descriptor="cls")
    mt = mem.prepare_target(img)
    assert np.allclose(mt.descriptor, class_token_descriptor(model.describe(img, cls=True)), atol=1e-6)
    r = mem.retrieve(mt, part="grasp", k=3)
    # the class token is of the whole image: a copy's is the same token
    assert (r.hits[0].entry, r.hits[0].view) == ("mug", "original") and r.hits[0].score == pytest.approx(1.0, abs=1e-5)
    r = mem.retrieve(mem.prepare_target(mirror(img)), part="grasp", k=1)
    assert (r.hits[0].entry, r.hits[0].view) == ("mug", "mirror") and r.hits[0].score == pytest.approx(1.0, abs=1e-5)
    # the two descriptors are cached apart, and a second memory reads them back
    pooled = Memory(lib, model)
    assert mem._matrix.shape == (6, 48) and pooled._matrix.shape[0] == 6 and pooled._matrix.shape[1] != 48
    np.testing.assert_array_equal(Memory(lib, model, descriptor="cls")._matrix, mem._matrix)
    with pytest.raises(InputError, match="class token"):
        mem.prepare_target(model.describe(img))  # features described without the token


@pytest.mark.parametrize("damage", ["another length", "not unit length"])
def test_a_damaged_memory_cache_file_is_described_again(lib, model, damage, caplog):
    good = Memory(lib, model)._matrix.copy()
    f = sorted((lib.root / "cache").glob("*.memory.safetensors"))[0]
    t, meta = load_tensors(f)
    t["descriptor"] = torch.full((5,), 5**-0.5) if damage == "another length" else t["descriptor"] * 3
    save_tensors(f, t, meta)
    with caplog.at_level(logging.WARNING):
        again = Memory(lib, model)
    np.testing.assert_array_equal(again._matrix, good)
    assert ("has another length" in caplog.text) == (damage == "another length")
    assert load_tensors(f)[0]["descriptor"].shape == (good.shape[1],)  # rewritten


def test_the_cls_descriptor_is_refused_where_it_cannot_work(lib, model, tiny_vit_file):
    with pytest.raises(InputError, match="unknown memory descriptor"):
        Memory(lib, model, descriptor="mean")
    no_cls = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    no_cls.spec = dataclasses.replace(no_cls.spec, has_cls=False)
    with pytest.raises(InputError, match="no class token") as exc:
        Memory(lib, no_cls, descriptor="cls")
    assert "pooled" in exc.value.hint
    with pytest.raises(InputError, match="pooled descriptor"):
        scene_transfer(Memory(lib, model, descriptor="cls"), ["grasp"])
    with pytest.raises(InputError, match="no class token"):
        class_token_descriptor(model.describe(make_scene(0)[0]))


def test_retrieval_only_offers_entries_with_the_part_and_clamps_k(lib, model, caplog):
    img, _ = make_scene(0)
    mem = Memory(lib, model, views=("original",))
    mt = mem.prepare_target(img)
    with caplog.at_level(logging.WARNING):
        r = mem.retrieve(mt, part="body", k=5)
    assert [h.entry for h in r.hits] == ["mug"] and "using 1" in caplog.text
    with pytest.raises(LibraryError, match="'spout'.*") as exc:
        mem.retrieve(mt, part="spout", k=1)
    assert "library add" in exc.value.hint
    with pytest.raises(InputError, match="at least 1"):
        mem.retrieve(mt, part="grasp", k=0)


def test_fusion_of_k_identical_supports_equals_the_single_support(tmp_path, model):
    lib = Library(tmp_path / "same")
    img, parts = make_scene(0)
    for n in ("a", "b", "c"):
        lib.add(n, img, parts)
    target, _ = make_scene(6, seed=1)
    single = model.transfer(model.prepare_support(img, parts=parts), target)
    mem = Memory(lib, model, views=("original",))
    mt = mem.prepare_target(target)
    for rule in ("weighted", "mean", "max"):
        fused = mem.transfer(mt, ["grasp", "body"], top_k=3, fusion=rule)
        for p in ("grasp", "body"):
            np.testing.assert_allclose(fused.scores[p], single.scores[p], rtol=1e-6, atol=1e-7)
            assert np.array_equal(fused.masks[p], single.masks[p])
            assert fused.presence[p] == single.presence[p]
        used = fused.provenance["memory"]["parts"]["grasp"]
        assert sorted(h["support"] for h in used["hits"]) == ["a", "b", "c"]
        assert sum(used["weights"]) == pytest.approx(1.0, abs=1e-5)  # rounded to 6 places


def test_rerank_orders_the_retrieved_views_by_their_evidence_and_sim_changes_nothing(lib, model):
    target, _ = make_scene(6, seed=1)
    mem = Memory(lib, model, views=("original", "mirror"))
    mt = mem.prepare_target(target)
    plain = mem.transfer(mt, ["grasp"], top_k=1, rerank_rule=None)
    same = mem.transfer(mt, ["grasp"], top_k=1, rerank_rule="sim")
    np.testing.assert_array_equal(plain.scores["grasp"], same.scores["grasp"])
    for rule in ("qt", "tr", "shape", "cycle", "cycle+shape"):
        res = mem.transfer(mt, ["grasp"], top_k=2, rerank_rule=rule, rerank_n=4)
        used = res.provenance["memory"]["parts"]["grasp"]
        cands = used["rerank"]["candidates"]
        assert used["rerank"]["rule"] == rule and len(cands) == 4  # the 4 best-retrieved views
        assert [c["sim"] for c in cands] == sorted((c["sim"] for c in cands), reverse=True)
        # the fused views are the first two by the rule's score, in that order
        best = sorted(cands, key=lambda c: -rerank_score(c, rule))[:2]
        assert [(h["support"], h["view"]) for h in used["hits"]] == [(c["support"], c["view"]) for c in best]
        assert len(used["weights"]) == 2 and used["candidates"] == 6
        assert all({"qt", "tr", "best", "cover"} <= set(c) for c in cands)
    # a depth beyond the candidates is clamped; bad rules and depths are refused
    res = mem.transfer(mt, ["grasp"], top_k=1, rerank_rule="qt", rerank_n=50)
    assert res.provenance["memory"]["parts"]["grasp"]["rerank"]["n"] == 6
    with pytest.raises(InputError, match="unknown re-ranking rule"):
        mem.transfer(mt, ["grasp"], rerank_rule="votes")
    with pytest.raises(InputError, match="at least 1"):
        mem.transfer(mt, ["grasp"], rerank_rule="qt", rerank_n=0)


def test_a_transfer_records_presence_per_part(model):
    img, parts = make_scene(0)
    target, _ = make_scene(6, seed=1)
    res = model.transfer(model.prepare_support(img, parts=parts), target)
    assert set(res.presence) == {"grasp", "body"}
    for p, ev in res.presence.items():
        assert ev["present"] == (ev["best_score"] > ev["background_energy"] and ev["mask_pixels"] > 0)
        assert ev["mask_pixels"] == int(res.masks[p].sum())


def test_vote_of_masks_on_hand_built_masks():
    a = np.array([[1, 1, 0, 0]], bool)
    b = np.array([[1, 0, 1, 0]], bool)
    c = np.array([[0, 0, 1, 1]], bool)
    half = fusion_weights([0.9, 0.1], "vote")  # equal weights, whatever the scores
    assert np.allclose(half, [0.5, 0.5])
    assert vote_masks([a, b], half).tolist() == [[True, True, True, False]]  # K = 2: either view
    third = fusion_weights([1.0, 1.0, 1.0], "vote")
    assert vote_masks([a, b, c], third).tolist() == [[True, False, True, False]]  # two of three
    assert np.array_equal(vote_masks([a, a, a], third), a)
    with pytest.raises(ValueError, match="masks but"):
        vote_masks([a, b], third)


def test_rerank_scores_on_hand_built_views():
    v = {"sim": 0.9, "cycle": 0.25, "qt": 0.5, "tr": 0.7, "cover": 0.09, "support_cover": 0.19}
    assert rerank_score(v, "sim") == 0.9
    assert rerank_score(v, "cycle") == 0.25
    assert rerank_score(v, "sim+cycle") == pytest.approx(1.15)
    assert rerank_score(v, "qt") == 0.5 and rerank_score(v, "tr") == 0.7
    assert rerank_score(v, "shape") == pytest.approx(-np.log(2.0))  # (0.19 + 0.01) / (0.09 + 0.01)
    assert rerank_score(v, "cycle+shape") == pytest.approx(0.25 - np.log(2.0))
    with pytest.raises(InputError, match="unknown re-ranking rule"):
        rerank_score(v, "votes")
    views = [dict(v, cycle=0.1), dict(v, cycle=0.6), dict(v, cycle=0.6), dict(v, cycle=0.3)]
    assert rerank(views, "cycle") == [1, 2, 3, 0]  # a tie keeps the retrieval order
    assert rerank(views, "sim") == [0, 1, 2, 3]
    assert set(RERANK_RULES) >= {"sim", "cycle", "shape"}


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


# --------------------------------------------------------------------------- command line


def _run(argv, capsys):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out + out.err


def _model_args(tiny_vit_file, tmp_path):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY_CONFIG))
    return ["--backbone", TINY_VIT, "--weights", str(tiny_vit_file), "--config", str(cfg)]


def test_cli_auto_writes_the_fused_result_with_its_supports(lib, tiny_vit_file, tmp_path, capsys):
    files = write_pngs(tmp_path / "in")
    out = tmp_path / "out"
    code, text = _run(
        ["transfer", "--support", "auto", str(files["target"]), "--library", str(lib.root), "--top-k", "2",
         "--part", "grasp", "--out", str(out), *_model_args(tiny_vit_file, tmp_path)],
        capsys,
    )  # fmt: skip
    assert code == 0, text
    info = json.loads((out / "result.json").read_text())
    used = info["memory"]["parts"]["grasp"]
    hits = used["hits"]
    # the defaults: the 10 best-retrieved views (here all 6) re-ranked by qt, the first two fused
    assert info["memory"]["rerank"] == {"rule": MEMORY_DEFAULTS["rerank"], "n": MEMORY_DEFAULTS["rerank_n"]}
    cands = used["rerank"]["candidates"]
    assert len(cands) == 6 and [c["sim"] for c in cands] == sorted((c["sim"] for c in cands), reverse=True)
    best = sorted(cands, key=lambda c: -c["qt"])[:2]
    assert [(h["support"], h["view"]) for h in hits] == [(c["support"], c["view"]) for c in best]
    assert set(info["present"]) == {"grasp"} and isinstance(info["present"]["grasp"], bool)
    assert info["presence"]["grasp"]["mask_pixels"] == int(np.count_nonzero(np.array(Image.open(out / "grasp.png"))))
    assert (out / "overlay.png").is_file() and not (out / "body.png").exists()


def test_cli_auto_rerank_records_the_rule_and_its_candidates(lib, tiny_vit_file, tmp_path, capsys):
    files = write_pngs(tmp_path / "in")
    out = tmp_path / "out"
    code, text = _run(
        ["transfer", "--support", "auto", str(files["target"]), "--library", str(lib.root), "--top-k", "1",
         "--rerank", "qt", "--rerank-n", "3", "--part", "grasp", "--out", str(out), *_model_args(tiny_vit_file, tmp_path)],
        capsys,
    )  # fmt: skip
    assert code == 0, text
    mem = json.loads((out / "result.json").read_text())["memory"]
    assert mem["rerank"] == {"rule": "qt", "n": 3}
    assert len(mem["parts"]["grasp"]["rerank"]["candidates"]) == 3 and len(mem["parts"]["grasp"]["hits"]) == 1
    code, text = _run(
        ["transfer", "--support", "auto", str(files["target"]), "--library", str(lib.root), "--rerank", "qt",
         "--rerank-n", "0", "--part", "grasp", "--out", str(tmp_path / "o2"), *_model_args(tiny_vit_file, tmp_path)],
        capsys,
    )  # fmt: skip
    assert code == 2 and "re-ranking depth must be at least 1" in text
    assert not (tmp_path / "o2" / "result.json").exists()


def test_cli_auto_with_an_empty_library_or_a_missing_part_exits_2(tmp_path, tiny_vit_file, lib, capsys):
    files = write_pngs(tmp_path / "in")
    args = [str(files["target"]), "--out", str(tmp_path / "o"), *_model_args(tiny_vit_file, tmp_path)]
    code, text = _run(["transfer", "--support", "auto", "--library", str(tmp_path / "empty"), *args], capsys)
    assert code == 2 and "empty" in text and "library add" in text and "Traceback" not in text
    code, text = _run(["transfer", "--support", "auto", "--library", str(lib.root), "--part", "spout", *args], capsys)
    assert code == 2 and "'spout'" in text and "--part spout=" in text
    code, text = _run(["transfer", "--support", "auto", "--library", str(lib.root), "--top-k", "0", *args], capsys)
    assert code == 2 and "--top-k" in text
    assert not (tmp_path / "o").exists()


def test_cli_bare_part_without_auto_is_refused(tmp_path, tiny_vit_file, capsys):
    files = write_pngs(tmp_path / "in")
    code, text = _run(
        ["transfer", str(files["support"]), str(files["target"]), "--part", "grasp", "--out", str(tmp_path / "o"),
         *_model_args(tiny_vit_file, tmp_path)],
        capsys,
    )  # fmt: skip
    assert code == 2 and "names no mask" in text


# --------------------------------------------------------------------------- scenes


def test_concavity_tells_a_hollow_from_a_dome():
    h = np.array([[0.10, 0.10, 0.10], [0.10, 0.02, 0.02], [0.10, 0.02, 0.02]])
    valid = np.ones((3, 3), bool)
    inside = np.zeros((3, 3), bool)
    inside[1:, 1:] = True
    assert concavity(inside, h, valid, 0.10) == pytest.approx(0.8)  # a bowl's inside: near the table
    top = np.zeros((3, 3), bool)
    top[0, :] = True
    assert concavity(top, h, valid, 0.10) == pytest.approx(0.0)  # a ball's top: its highest point
    assert concavity(top, h, valid, None) is None and concavity(top, h, ~valid, 0.1) is None


def test_memory_and_concave_object_rules():
    yes = (True, None)
    assert object_decision("memory", yes, None, None, 2.5, 0.025, 0.6, 0.5) == (True, None)
    ok, why = object_decision("memory", yes, None, None, 2.5, 0.025, 0.4, 0.5)
    assert not ok and "share 0.40 < 0.5" in why
    ok, why = object_decision("memory", yes, None, None, 2.5, 0.025, None, 0.5)
    assert not ok and "--support auto" in why
    ok, why = object_decision("shape+concave", yes, 1.0, None, 2.5, 0.025, None, 0.5, 0.1, 0.2)
    assert not ok and "concavity 0.10 < 0.2" in why
    assert object_decision("shape+memory+concave", yes, 1.0, None, 2.5, 0.025, 0.8, 0.5, 0.5, 0.2) == (True, None)
    no = (False, "no cluster scores above the background energy")
    assert object_decision("memory", no, None, None, 2.5, 0.025, 1.0, 0.5) == no  # the likely match first


def _scene_with_camera():
    """The RGB-D test scene, its two part masks and a camera for it."""
    rgb, depth, flat, tall = rgbd_scene()
    h, w = rgb.shape[:2]
    return rgb, depth, flat, tall, Camera(300.0, 300.0, w / 2, h / 2, depth_scale=1.0)


def test_scene_in_memory_mode_records_votes_and_supports_and_applies_the_rule(tmp_path, model):
    rgb, depth, flat, tall, cam = _scene_with_camera()
    lib = Library(tmp_path / "scene")
    lib.add("box", rgb, {"contain": tall})
    lib.add("plate", rgb * np.uint8(0) + np.uint8(120), negative=True)
    mem = Memory(lib, model)
    ot = scene_transfer(mem, ["contain"], top_k=2, vote_k=3)
    res = transfer_scene(
        model, None, rgb, depth, cam, config=SceneConfig(object_rule="memory"), object_transfer=ot, parts=["contain"]
    )
    assert res.objects
    for o in res.objects:
        p = o.parts["contain"]
        assert p.memory_share is not None and 0.0 <= p.memory_share <= 1.0
        assert [s["support"] for s in p.supports] == ["box", "box"]  # the negative is never a support
        assert sum(s["weight"] for s in p.supports) == pytest.approx(1.0, abs=1e-5)
        if p.likely_match:
            assert p.accepted == (p.memory_share >= 0.5)
        d = o.to_dict()["parts"]["contain"]
        assert d["memory_share"] == p.memory_share and d["supports"] == p.supports
    with pytest.raises(InputError, match="memory mode"):
        transfer_scene(model, None, rgb, depth, cam, object_transfer=ot)


def test_the_fused_shape_reference_is_the_weighted_mean_of_the_fused_supports_shapes(tmp_path, model):
    rgb, depth, flat, tall, cam = _scene_with_camera()
    lib = Library(tmp_path / "shapes")
    lib.add("tall", rgb, {"contain": tall})
    lib.add("flat", rgb, {"contain": flat})
    mem = Memory(lib, model, views=("original",))

    def part_elongation(name):
        sup = mem.support(name)
        c = sup.features.grid.centers().numpy()[sup.parts["contain"].query.numpy()]
        return elongation(c[:, 0], c[:, 1])

    own = {n: part_elongation(n) for n in ("tall", "flat")}
    assert own["tall"] != pytest.approx(own["flat"])
    got = {}
    for ref in ("first", "fused"):
        res = transfer_scene(
            model, None, rgb, depth, cam, config=SceneConfig(object_rule="likely-match", shape_reference=ref),
            object_transfer=scene_transfer(mem, ["contain"], top_k=2), parts=["contain"],
        )  # fmt: skip
        got[ref] = [o.parts["contain"] for o in res.objects]
    for first, fused in zip(got["first"], got["fused"]):
        assert first.support_elongation == pytest.approx(own[first.supports[0]["support"]])
        want = fused_elongation([(own[s["support"]], s["weight"]) for s in fused.supports])
        assert fused.support_elongation == pytest.approx(want, rel=1e-4)  # weights are rounded to 6 places
        assert fused.elongation == first.elongation  # the region is the same; only its reference differs


def test_auto_is_not_a_support_name(tmp_path):
    img, parts = make_scene(0)
    with pytest.raises(InputError, match="reserved"):
        Library(tmp_path / "l").add("auto", img, parts)
