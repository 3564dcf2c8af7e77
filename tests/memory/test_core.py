"""The memory: retrieval, fusion, views, presence, its typed records, one library state, and the
CLI's --support auto."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
from PIL import Image

import affcorrs.features as features_mod
import affcorrs.memory.core as core_mod
import affcorrs.pipeline as pipeline_mod
from affcorrs import AffCorrs
from affcorrs.cli.main import main
from affcorrs.errors import InputError, LibraryError, NotFoundError
from affcorrs.library import Library, LibraryState
from affcorrs.library.store import SupportEntry
from affcorrs.memory import (
    AGREE_RULES,
    PLACE_RULES,
    RERANK_RULES,
    FusedSupport,
    Memory,
    MemorySettings,
    MemoryTransfer,
    PartFusion,
    class_token_descriptor,
    cycle_consistency,
    fuse_scores,
    fused_mask,
    fusion_weights,
    mirror,
    per_entry_depth,
    rerank,
    retrieve,
    support_share,
    take_per_entry,
    transfer_evidence,
)
from affcorrs.scoring import match_target, part_presence, score_part
from helpers.library import TINY_CONFIG, write_pngs
from helpers.models import TINY_VIT
from helpers.scenes import make_scene

ORIGINAL = MemorySettings(views="original")


def test_part_presence_is_the_likely_match_rule_with_its_evidence():
    m = np.zeros((4, 4), bool)
    m[1, 1] = True
    p = part_presence(np.array([0.01, 0.2]), 0.1, m)
    assert p["present"] is True and p["best_score"] == 0.2 and p["mask_pixels"] == 1 and p["reason"] is None
    p = part_presence(np.array([0.01, 0.05]), 0.1, m)
    assert p["present"] is False and "background energy" in p["reason"]
    assert part_presence(np.array([0.5]), 0.1, np.zeros((4, 4), bool))["present"] is False


# --------------------------------------------------------------------------- retrieval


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
    cls = MemorySettings(descriptor="cls")
    mem = Memory(lib, model, cls)
    mt = mem.prepare_target(img)
    assert np.allclose(mt.descriptor, class_token_descriptor(model.describe(img, cls=True)), atol=1e-6)
    r = mem.retrieve(mt, part="grasp", k=3)
    # the class token is of the whole image: a copy's is the same token
    assert (r.hits[0].entry, r.hits[0].view) == ("mug", "original") and r.hits[0].score == pytest.approx(1.0, abs=1e-5)
    r = mem.retrieve(mem.prepare_target(mirror(img)), part="grasp", k=1)
    assert (r.hits[0].entry, r.hits[0].view) == ("mug", "mirror") and r.hits[0].score == pytest.approx(1.0, abs=1e-5)
    # the two descriptors are stored apart, and a second memory reads them back
    pooled = Memory(lib, model)
    assert mem._matrix.shape == (6, 48) and pooled._matrix.shape[0] == 6 and pooled._matrix.shape[1] != 48
    np.testing.assert_array_equal(Memory(lib, model, cls)._matrix, mem._matrix)
    with pytest.raises(InputError, match="class token"):
        mem.prepare_target(model.describe(img))  # features described without the token


def test_the_cls_descriptor_is_refused_where_it_cannot_work(lib, model, tiny_vit_file):
    from affcorrs.scenes import scene_transfer

    no_cls = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    no_cls.spec = dataclasses.replace(no_cls.spec, has_cls=False)
    with pytest.raises(InputError, match="no class token") as exc:
        Memory(lib, no_cls, MemorySettings(descriptor="cls"))
    assert "pooled" in exc.value.hint
    with pytest.raises(InputError, match="pooled descriptor"):
        scene_transfer(Memory(lib, model, MemorySettings(descriptor="cls")), ["grasp"])


def test_retrieval_only_offers_entries_with_the_part_and_clamps_k(lib, model, caplog):
    img, _ = make_scene(0)
    mem = Memory(lib, model, ORIGINAL)
    mt = mem.prepare_target(img)
    with caplog.at_level(logging.WARNING):
        r = mem.retrieve(mt, part="body", k=5)
    assert [h.entry for h in r.hits] == ["mug"] and "using 1" in caplog.text
    with pytest.raises(LibraryError, match="'spout'.*") as exc:
        mem.retrieve(mt, part="spout", k=1)
    assert "library add" in exc.value.hint and str(lib.root) not in exc.value.message  # named, not a path
    with pytest.raises(InputError, match="at least 1"):
        mem.retrieve(mt, part="grasp", k=0)


# --------------------------------------------------------------------------- transfer and its records


def test_fusion_of_k_identical_supports_equals_the_single_support(tmp_path, model):
    lib = Library(tmp_path / "same")
    img, parts = make_scene(0)
    for n in ("a", "b", "c"):
        lib.add(n, img, parts)
    target, _ = make_scene(6, seed=1)
    single = model.transfer(model.prepare_support(img, parts=parts), target)
    mem = Memory(lib, model, ORIGINAL)
    mt = mem.prepare_target(target)
    for rule in ("weighted", "mean", "max"):
        out = mem.transfer(mt, ["grasp", "body"], ORIGINAL.replace(top_k=3, fusion=rule, rerank="sim"))
        fused = out.result
        for p in ("grasp", "body"):
            np.testing.assert_allclose(fused.scores[p], single.scores[p], rtol=1e-6, atol=1e-7)
            assert np.array_equal(fused.masks[p], single.masks[p])
            assert {k: fused.presence[p][k] for k in single.presence[p]} == single.presence[p]
            assert fused.presence[p]["rule"] == "score" and fused.presence[p]["kept"] is False
        assert sorted(s.entry for s in out.supports("grasp")) == ["a", "b", "c"]
        assert sum(s.weight for s in out.supports("grasp")) == pytest.approx(1.0, abs=1e-9)
        used = fused.provenance["memory"]["parts"]["grasp"]
        assert sorted(h["support"] for h in used["hits"]) == ["a", "b", "c"]
        assert sum(used["weights"]) == pytest.approx(1.0, abs=1e-5)  # rounded to 6 places


def test_rerank_orders_the_retrieved_views_by_their_evidence_and_sim_changes_nothing(lib, model):
    target, _ = make_scene(6, seed=1)
    both = MemorySettings(views="both", views_per_entry=2)  # every view, an entry's two as well
    mem = Memory(lib, model, both)
    mt = mem.prepare_target(target)
    plain = mem.transfer(mt, ["grasp"], both.replace(top_k=1, rerank="sim"))
    assert plain.parts["grasp"].rerank_rule is None and plain.supports("grasp")[0].evidence is None
    for rule in [r for r in RERANK_RULES if r != "sim"]:
        out = mem.transfer(mt, ["grasp"], both.replace(top_k=2, rerank=rule, rerank_n=4))
        used = out.result.provenance["memory"]["parts"]["grasp"]
        cands = used["rerank"]["candidates"]
        assert used["rerank"]["rule"] == rule and len(cands) == 4  # the 4 best-retrieved views
        assert [c["sim"] for c in cands] == sorted((c["sim"] for c in cands), reverse=True)
        # the fused views are the first two by the rule's score, in that order
        best = [cands[i] for i in rerank(cands, rule)[:2]]
        assert [(h["support"], h["view"]) for h in used["hits"]] == [(c["support"], c["view"]) for c in best]
        assert len(used["weights"]) == 2 and used["candidates"] == 6
        assert ("place" in cands[0]) == (rule in PLACE_RULES) and ("agree" in cands[0]) == (rule in AGREE_RULES)
        if rule in PLACE_RULES:
            assert all(c["place"] <= 0 and {"place_us", "place_vs", "place_ut", "place_vt"} <= set(c) for c in cands)
        if rule in AGREE_RULES:  # each view's mean IoU with the other entries' views: in [0, 1]
            assert all(0.0 <= c["agree"] <= 1.0 for c in cands)
        assert all({"qt", "tr", "best", "cover"} <= set(c) for c in cands)
        # the records carry what the provenance says, the evidence unrounded
        sups = out.supports("grasp")
        assert [(s.entry, s.view) for s in sups] == [(c["support"], c["view"]) for c in best]
        assert [round(s.evidence["sim"], 6) for s in sups] == [c["sim"] for c in best]
    # a depth beyond the candidates is clamped; bad rules and depths are refused
    out = mem.transfer(mt, ["grasp"], both.replace(top_k=1, rerank="qt", rerank_n=50))
    assert out.result.provenance["memory"]["parts"]["grasp"]["rerank"]["n"] == 6
    with pytest.raises(InputError, match="unknown re-ranking rule"):
        both.replace(rerank="votes")
    with pytest.raises(InputError, match="at least 1"):
        both.replace(rerank="qt", rerank_n=0)
    with pytest.raises(InputError, match="views 'original' differ from the memory's 'both'"):
        mem.transfer(mt, ["grasp"], ORIGINAL)


def test_the_provenance_is_written_from_the_records_and_reads_back_into_them(lib, model):
    mem = Memory(lib, model)
    mt = mem.prepare_target(make_scene(6, seed=1)[0])
    out = mem.transfer(mt, ["grasp", "body"])
    assert isinstance(out, MemoryTransfer) and out.settings == MemorySettings()
    prov = out.result.provenance["memory"]
    assert prov == out.to_dict()
    assert prov["library"] == {"library": "lib", "generation": lib.generation(), "entries": 3} == mem.state.provenance()
    assert (prov["views"], prov["top_k"], prov["rerank"]) == (["original", "mirror"], 2, {"rule": "qt", "n": 10})
    assert prov["views_per_entry"] == 1
    again = json.loads(json.dumps(prov))  # what result.json, a label run and a response hold
    for p in ("grasp", "body"):
        back = PartFusion.from_dict(again["parts"][p])
        assert back.to_dict() == prov["parts"][p]
        assert [s.to_dict() for s in back.supports] == [s.to_dict() for s in out.supports(p)]
        for s, hit, w in zip(out.supports(p), prov["parts"][p]["hits"], prov["parts"][p]["weights"]):
            assert s.to_dict() == {**hit, "weight": w}
            assert FusedSupport.from_dict(s.to_dict()).entry == s.entry
    # the one entry with a body: one teacher, one of its views (the other skipped, and said so)
    assert [s.entry for s in out.supports("body")] == ["mug"]
    assert [(x["support"], x["view"]) for x in prov["parts"]["body"]["skipped"]] == [
        ("mug", {"original": "mirror", "mirror": "original"}[out.supports("body")[0].view])
    ]


def test_the_fused_supports_are_distinct_entries_not_an_entry_and_its_own_mirror(lib, model, caplog):
    # a copy of the mug as the target: retrieval's two best views are the mug and its mirror
    mem = Memory(lib, model)
    mt = mem.prepare_target(make_scene(0)[0])
    top2 = mem.retrieve(mt, "grasp", 2).hits
    assert [h.entry for h in top2] == ["mug", "mug"]
    for rerank_rule in ("sim", "qt"):
        s = MemorySettings(rerank=rerank_rule)
        out = mem.transfer(mt, ["grasp"], s)
        sups = out.supports("grasp")
        assert len(sups) == 2 and len({f.entry for f in sups}) == 2  # two teachers, not one twice
        prov = out.result.provenance["memory"]
        assert prov["views_per_entry"] == 1
        hits = prov["parts"]["grasp"]["hits"]
        assert [(h["support"], h["view"]) for h in hits] == [(f.entry, f.view) for f in sups]  # the view of each
        skipped = prov["parts"]["grasp"]["skipped"]
        assert {x["support"] for x in skipped} == {sups[0].entry}  # its other view, passed over
        assert (
            PartFusion.from_dict(json.loads(json.dumps(prov["parts"]["grasp"]))).skipped == out.parts["grasp"].skipped
        )
        # the setting off: exactly the old fusion (the first two views, the mug with its mirror)
        old = mem.transfer(mt, ["grasp"], s.replace(views_per_entry=2))
        assert "skipped" not in old.result.provenance["memory"]["parts"]["grasp"]
        if rerank_rule == "sim":
            assert [(f.entry, f.view) for f in old.supports("grasp")] == [(h.entry, h.view) for h in top2]
            ref = _per_view_transfer(mem, mt, ["grasp"], MemorySettings(rerank="sim", views_per_entry=2))["grasp"]
            assert np.array_equal(old.result.masks["grasp"], ref[0])
            assert np.array_equal(old.result.scores["grasp"], ref[1])
    # fewer entries than K: all of them, with a warning
    with caplog.at_level(logging.WARNING, logger="affcorrs.memory"):
        out = mem.transfer(mt, ["body"], MemorySettings(top_k=2))
    assert [f.entry for f in out.supports("body")] == ["mug"]
    assert "only 1 entries having 'body'" in caplog.text


def test_a_transfer_retrieves_each_part_once_and_the_target_is_loaded_once(lib, model, monkeypatch, tmp_path):
    calls = {"retrieve": 0, "load_image": 0}
    real_retrieve, real_load = Memory.retrieve, features_mod.load_image

    def counting_retrieve(self, *a, **kw):
        calls["retrieve"] += 1
        return real_retrieve(self, *a, **kw)

    def counting_load(*a, **kw):
        calls["load_image"] += 1
        return real_load(*a, **kw)

    mem = Memory(lib, model)
    monkeypatch.setattr(Memory, "retrieve", counting_retrieve)
    monkeypatch.setattr(features_mod, "load_image", counting_load)
    path = tmp_path / "t.png"
    Image.fromarray(make_scene(6, seed=1)[0]).save(path)
    mt = mem.prepare_target(str(path))
    assert calls["load_image"] == 1
    for settings in (MemorySettings(), MemorySettings(rerank="sim"), MemorySettings(rerank="cycle", rerank_n=3)):
        calls["retrieve"] = 0
        mem.transfer(mt, ["grasp", "body"], settings)
        assert calls["retrieve"] == 2  # once per part, re-ranked or not
    assert calls["load_image"] == 1  # the transfers load nothing


def test_the_target_depth_is_loaded_once_and_checked_against_the_image(lib, model):
    mem = Memory(lib, model)
    img = make_scene(6, seed=1)[0]
    depth = (700 + np.mgrid[0 : img.shape[0], 0 : img.shape[1]][0]).astype(np.uint16)  # a tilted plane, mm
    mt = mem.prepare_target(img, depth=depth)
    assert mt.target.image.shape == img.shape
    with pytest.raises(InputError, match="registered to the image"):
        mem.prepare_target(img, depth=depth[:-1])


def test_a_derived_memory_reranks_with_shape_and_cycle(lib, model, tiny_vit_file):
    mem = Memory(lib, model)
    mt = mem.prepare_target(make_scene(6, seed=1)[0])
    other = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)  # another model object
    for derived in (mem.derived(), mem.derived(other), mem.derived(keep=lambda name, cls: name != "other2")):
        for rule in ("shape", "cycle"):
            out = derived.transfer(
                derived.prepare_target(mt.features) if derived.model is not model else mt,
                ["grasp"],
                derived.settings.replace(rerank=rule, rerank_n=3),
            )
            cands = out.result.provenance["memory"]["parts"]["grasp"]["rerank"]["candidates"]
            assert len(cands) == 3 and all("support_cover" in c for c in cands)
            assert ("cycle" in cands[0]) == (rule == "cycle")
    kept = mem.derived(keep=lambda name, cls: name != "other2")
    assert len(kept) == 4 and {v.entry for v in kept._views} == {"mug", "other1"}
    np.testing.assert_array_equal(
        kept._matrix, mem._matrix[[i for i, v in enumerate(mem._views) if v.entry != "other2"]]
    )
    assert mem.derived()._backs is mem._backs and mem.derived(other)._backs is not mem._backs
    none = mem.derived(keep=lambda name, cls: False)
    assert len(none) == 0 and none._matrix.shape == (0, mem._matrix.shape[1])
    with pytest.raises(LibraryError, match="has the part 'grasp'"):
        none.retrieve(mt, "grasp", 1)
    assert len({*mem.transfer(mt, ["grasp"]).supports("grasp")}) == 2  # records are hashable


def test_the_memory_never_reads_the_library_again_after_its_build(lib, model):
    mem = Memory(lib, model)
    assert isinstance(mem.state, LibraryState) and [e.name for e in mem.state.entries] == ["mug", "other1", "other2"]
    lib.remove("other1")  # the library changes after the build: the memory keeps its own state
    assert mem.state.get("other1").name == "other1"
    with pytest.raises(NotFoundError, match=f"in library 'lib' \\(generation {mem.state.generation}\\)"):
        mem.state.get("spoon")
    mt = mem.prepare_target(make_scene(0)[0])
    out = mem.transfer(mt, ["grasp"], MemorySettings(rerank="sim", top_k=1))
    assert out.supports("grasp")[0].entry == "mug"
    # a state given directly is used as it is: only the entries it holds
    state = LibraryState("lib", 7, tuple(e for e in mem.state.entries if e.name == "mug"), lib.root)
    small = Memory(state, model)
    assert len(small) == 2 and small.state.provenance() == {"library": "lib", "generation": 7, "entries": 1}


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
    d = MemorySettings()
    assert info["memory"]["rerank"] == {"rule": d.rerank, "n": d.rerank_n}
    cands = used["rerank"]["candidates"]
    assert len(cands) == 6 and [c["sim"] for c in cands] == sorted((c["sim"] for c in cands), reverse=True)
    best = sorted(cands, key=lambda c: -c["qt"])[:2]
    assert [(h["support"], h["view"]) for h in hits] == [(c["support"], c["view"]) for c in best]
    assert set(info["present"]) == {"grasp"} and isinstance(info["present"]["grasp"], bool)
    assert info["presence"]["grasp"]["mask_pixels"] == int(np.count_nonzero(np.array(Image.open(out / "grasp.png"))))
    assert (out / "overlay.png").is_file() and not (out / "body.png").exists()
    assert f"from {hits[0]['support']}" in text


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


def test_a_transfer_records_presence_per_part(model):
    img, parts = make_scene(0)
    target, _ = make_scene(6, seed=1)
    res = model.transfer(model.prepare_support(img, parts=parts), target)
    assert set(res.presence) == {"grasp", "body"}
    for p, ev in res.presence.items():
        assert ev["present"] == (ev["best_score"] > ev["background_energy"] and ev["mask_pixels"] > 0)
        assert ev["mask_pixels"] == int(res.masks[p].sum())


def test_auto_is_not_a_support_name(tmp_path):
    img, parts = make_scene(0)
    with pytest.raises(InputError, match="reserved"):
        Library(tmp_path / "l").add("auto", img, parts)


# --------------------------------------------------------------------------- the cost of a transfer


def _counting(monkeypatch, *targets):
    """Count the calls of ``(owner, name)`` functions (monkeypatched for the test)."""
    calls = {name: 0 for _, name in targets}

    def wrap(owner, name):
        real = getattr(owner, name)

        def counted(*a, **kw):
            calls[name] += 1
            return real(*a, **kw)

        monkeypatch.setattr(owner, name, counted)

    for owner, name in targets:
        wrap(owner, name)
    return calls


def test_an_auto_transfer_prepares_and_matches_each_view_once_and_runs_one_crf_per_part(lib, model, monkeypatch):
    mem = Memory(lib, model, max_supports=1)  # an LRU too small to hold a part's views
    calls = _counting(
        monkeypatch,
        (pipeline_mod, "describe"),
        (AffCorrs, "prepare_support"),
        (core_mod, "match_target"),
        (core_mod, "mask_from_scores"),
        (SupportEntry, "load_image"),
    )
    mt = mem.prepare_target(make_scene(6, seed=1)[0])
    assert calls["describe"] == 1  # the target's one backbone pass
    out = mem.transfer(mt, ["grasp", "body"])
    # grasp: all 6 views re-ranked; body: the mug's 2 views, which grasp's candidates include
    views = {(c.entry, c.view) for f in out.parts.values() for c in f.reranked}
    assert len(views) == 6
    # each of the 3 entries' files decoded once for its two views
    assert calls == {"describe": 1, "prepare_support": 6, "match_target": 6, "mask_from_scores": 2, "load_image": 3}
    # a later call (another process's Memory): the prepared supports are read back, no k-means
    again = Memory(lib, model, max_supports=1)
    for k in calls:
        calls[k] = 0
    out2 = again.transfer(again.prepare_target(make_scene(6, seed=1)[0]), ["grasp", "body"])
    assert calls == {"describe": 1, "prepare_support": 0, "match_target": 6, "mask_from_scores": 2, "load_image": 3}
    assert out2.to_dict() == out.to_dict()
    for p in ("grasp", "body"):
        assert np.array_equal(out2.result.masks[p], out.result.masks[p])
        assert np.array_equal(out2.result.scores[p], out.result.scores[p])


def _per_view_transfer(mem, mt, parts, s):
    """The memory's transfer as it was computed view by view, part by part (the reference the
    shared pass must equal exactly)."""
    cfg = mem.model.config
    bg, crf, tgt = cfg.resolved_background_energy, cfg.crf_params(), mt.target
    out = {}
    for part in parts:
        # every candidate, best first; as deep as the re-ranking (or the top K) and the views per entry need
        full = mem.retrieve(mt, part, mem.retrieve(mt, part, 1).candidates).hits
        want = min(s.top_k, len(full))
        need = per_entry_depth([h.entry for h in full], want, s.per_entry) or len(full)
        depth = max(mem.rerank_depth(part, s.top_k, s.rerank_n), need) if s.reranks else need
        rows = []
        for h in full[:depth]:
            sup = mem.support(h.entry, h.view)
            m = match_target(sup, tgt)
            ps = score_part(sup, part, tgt, m)
            cl = ps.clusters.numpy()
            ev = {"sim": h.score, **transfer_evidence(sup, part, tgt, m, cl, bg)}
            if s.rerank in ("cycle", "sim+cycle", "cycle+shape", "shape"):
                back = mem.back_target(h.entry, h.view)
                ev["support_cover"] = support_share(back, sup.part(part).query)
                if "cycle" in s.rerank:
                    ev.update(
                        cycle_consistency(mem.model, mt.features, part, ps.scores > bg, back, sup.part(part).query)
                    )
            rows.append((h, ps.scores, cl, ev))
        walk = rerank([r[3] for r in rows], s.rerank) if s.reranks else list(range(len(rows)))
        chosen = [rows[walk[j]] for j in take_per_entry([rows[i][0].entry for i in walk], s.top_k, s.per_entry)]
        w = fusion_weights([r[0].score for r in chosen], s.fusion)
        mask, fused = fused_mask([r[1] for r in chosen], w, s.fusion, bg, crf, tgt.image)
        cs = fuse_scores([r[2].reshape(1, -1) for r in chosen], w, s.fusion).reshape(-1)
        out[part] = (mask, fused, cs, [(r[0].entry, r[0].view) for r in chosen], [r[3] for r in rows])
    return out


@pytest.mark.slow
@pytest.mark.parametrize(
    "settings",
    [MemorySettings(), MemorySettings(rerank="sim", top_k=3, fusion="weighted"),
     MemorySettings(rerank="cycle+shape", rerank_n=4, fusion="vote"), MemorySettings(views="original", top_k=1),
     MemorySettings(views_per_entry=2), MemorySettings(rerank="sim", views_per_entry=2)],
)  # fmt: skip
def test_the_shared_pass_equals_the_per_view_transfer_exactly(lib, model, settings):
    mem = Memory(lib, model, settings, max_supports=2)
    mt = mem.prepare_target(make_scene(6, seed=1)[0])
    got = mem.transfer(mt, ["grasp", "body"])
    ref = _per_view_transfer(Memory(lib, model, settings, use_cache=False), mt, ["grasp", "body"], settings)
    for p, (mask, fused, cs, chosen, evs) in ref.items():
        assert np.array_equal(got.result.masks[p], mask)
        assert np.array_equal(got.result.scores[p], fused)
        assert np.array_equal(got.result.cluster_scores[p], cs)
        assert [(s.entry, s.view) for s in got.supports(p)] == chosen
        if settings.reranks:
            assert [dict(r.evidence) for r in got.parts[p].reranked] == evs


def test_describing_the_entries_shows_a_progress_bar_only_when_asked_and_cold(lib, model, tmp_path, capsys):
    Memory(lib, model, cache_dir=tmp_path / "quiet")
    assert capsys.readouterr().err == ""  # cold, not asked
    Memory(lib, model, cache_dir=tmp_path / "shown", progress=True)
    err = capsys.readouterr().err
    assert "describing 'lib'" in err and "6/6" in err and "view" in err
    Memory(lib, model, cache_dir=tmp_path / "shown", progress=True)
    assert capsys.readouterr().err == ""  # warm: nothing to describe, no bar


@pytest.mark.slow
def test_cli_auto_progress_flag(lib, tiny_vit_file, tmp_path, capsys):
    files = write_pngs(tmp_path / "in")
    base = ["transfer", "--support", "auto", str(files["target"]), "--library", str(lib.root), "--part", "grasp",
            *_model_args(tiny_vit_file, tmp_path)]  # fmt: skip
    code, text = _run([*base, "--out", str(tmp_path / "a")], capsys)
    assert code == 0 and "describing" not in text  # stderr is not a terminal: quiet
    (lib.root / "cache").rename(tmp_path / "old-cache")  # cold again
    code, text = _run([*base, "--out", str(tmp_path / "b"), "--progress"], capsys)
    assert code == 0 and "describing 'lib'" in text and "6/6" in text
