"""The memory protocol on UMD_i (``affcorrs eval umdi --split memory-inter | memory-intra``).

For each target image and each affordance it has, the memory is every other UMD_i object with
that affordance: of other classes (``memory-inter``) or other objects of the same class
(``memory-intra``), i.e. exactly the supports the paper's protocol pairs with that target
(:func:`affcorrs.datasets.umdi.memory_candidates`).  Each candidate is kept as its views
(:data:`affcorrs.memory.VIEWS`).  One pass per target computes, side by side:

- ``paper``: the paper's protocol, every candidate (original view) as the one support: the
  mean over pairs (equal to ``--split inter|intra``'s numbers for the same settings);
- ``oracle``: the best single support for that target, chosen with its ground truth (the
  ceiling of choosing one support; never a result);
- ``top1`` and ``fused``: retrieval (:func:`affcorrs.memory.rank` of the global descriptors)
  and the fusion of the top-K views' score maps (:func:`affcorrs.memory.fuse_scores`), for
  every ``(K, rule, views)`` of the grid; with both views and K > 1 also the K first views of
  distinct objects (a view skipped when its object's other view was taken: the setting's name
  ends its views with ``,distinct``, :data:`affcorrs.memory.MemorySettings.views_per_entry` 1),
  in retrieval's and in each re-ranking's order;
- ``whole``: the whole-object floor (the target's foreground as the part).

The constants of retrieval and fusion (K, rule, views) are chosen held out: for each target
class, the setting with the best mean IoU on the targets of the other classes
(leave-one-class-out over target classes) is the one applied to that class's targets; the
headline is that held-out figure.  The in-sample best setting is reported beside it, labelled.
"""

from __future__ import annotations

import json
import logging
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..crf import CRFParams
from ..datasets import umdi
from ..errors import InputError
from ..inputs import MAX_JSON_BYTES, read_file
from ..library.cache import cached_features
from ..memory import (
    AGREE_RULES,
    CYCLE_RULES,
    DESCRIPTORS,
    FUSION_RULES,
    PLACE_RULES,
    RERANK_RULES,
    VIEW_SETS,
    VIEWS,
    MemorySettings,
    agreement,
    class_token_descriptor,
    cycle_consistency,
    fuse_scores,
    fused_mask,
    fusion_weights,
    mirror,
    per_entry_depth,
    placement_evidence,
    rank,
    rerank,
    setting_name,
    support_descriptor,
    support_share,
    take_per_entry,
    target_descriptor,
    transfer_evidence,
    transferred_patches,
)
from ..outputs import save_json
from ..pipeline import AffCorrs
from ..records import Support, Target
from ..scoring import mask_from_scores, match_target, part_presence, score_part
from . import metrics
from .runner import ground_truths

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_KS",
    "DEFAULT_RERANK_RULES",
    "DETAIL_N",
    "PIECE_RULES",
    "RERANK_FUSIONS",
    "RERANK_KS",
    "RERANK_NS",
    "grid_rerank_rules",
    "held_out_choice",
    "rerank_settings",
    "resummarise",
    "run_memory",
    "summarise",
]

#: Fusion sizes of the grid (K = 1 is retrieval's top-1).
DEFAULT_KS: tuple[int, ...] = (1, 2, 3, 5)
#: Views per view set whose evidence each row records (the re-ranking candidates).
DETAIL_N = 10
#: Re-ranking depths of the grid: the top N retrieved views are re-ranked ("all": every candidate).
RERANK_NS: tuple[int | str, ...] = (3, 5, 10, "all")
#: How many of the re-ranked views are fused (K = 1: the first alone).
RERANK_KS: tuple[int, ...] = (1, 2, 3)
#: How the first K re-ranked views are fused: their score maps' mean, or a vote of their masks.
RERANK_FUSIONS: tuple[str, ...] = ("mean", "vote")
#: The placement and agreement rules: the re-ranking grid's pieces (:data:`RERANK_PIECES`).
PIECE_RULES: frozenset[str] = PLACE_RULES | AGREE_RULES
#: The re-ranking rules the grid scores by default: every rule but ``sim`` (retrieval's own order)
#: and :data:`PIECE_RULES`, which the protocol measures on request (``--rerank-rules all``) and
#: which do not beat the others held out (docs/memory.md).
DEFAULT_RERANK_RULES: tuple[str, ...] = tuple(r for r in RERANK_RULES if r != "sim" and r not in PIECE_RULES)


def grid_rerank_rules(rules: Sequence[str] | str) -> tuple[str, ...]:
    """The re-ranking rules a grid scores, checked: ``"all"`` (every rule but ``sim``), a
    comma-separated list, or a sequence of rule names (duplicates dropped, order kept).

    Raises:
        InputError: an unknown rule, ``sim`` (retrieval's own order, never re-ranked), or none.
    """
    names = [v.strip() for v in rules.split(",") if v.strip()] if isinstance(rules, str) else list(rules)
    if names == ["all"]:
        return tuple(r for r in RERANK_RULES if r != "sim")
    out = tuple(dict.fromkeys(names))
    wrong = [r for r in out if r not in RERANK_RULES or r == "sim"]
    if wrong or not out:
        raise InputError(
            f"re-ranking rules {list(out)}: the grid cannot score {wrong or 'none'}",
            f"choose among {', '.join(r for r in RERANK_RULES if r != 'sim')}, or all (--rerank-rules all)",
        )
    return out


def _desc(descriptor: str) -> str:
    """The suffix of a setting's name for its global descriptor (none for ``pooled``: the names
    from before the ``cls`` descriptor existed stay as they were)."""
    return "" if descriptor == "pooled" else f",desc={descriptor}"


def _setting(k: int, rule: str, views: str, descriptor: str = "pooled", per_entry: int | None = None) -> str:
    """The name of a retrieval-order setting (:func:`affcorrs.memory.setting_name`)."""
    return setting_name(k, rule, views, descriptor=descriptor, views_per_entry=per_entry)


def _per_entry_variants(k: int, views: str, distinct: bool) -> tuple[int | None, ...]:
    """The views-per-entry caps a grid scores for fused K of view set ``views``: None (every view
    may be fused) and, with ``distinct`` where it can change the views fused (K > 1, more than
    one view per object), 1."""
    return (None, 1) if distinct and k > 1 and len(VIEW_SETS[views]) > 1 else (None,)


def _fusion_grid(
    ks: Sequence[int], rules: Sequence[str], view_sets: Sequence[str], descriptors: Sequence[str], distinct: bool
) -> list[tuple[int, str, str, str, int | None]]:
    """The retrieval-order grid, as ``(K, rule, views, descriptor, views per entry)`` (K = 1 once,
    with the first rule: one view fuses to itself under every rule)."""
    return [
        (k, r, v, d, pe)
        for d in descriptors
        for v in view_sets
        for r in rules
        for k in ks
        if not (k == 1 and r != rules[0])
        for pe in _per_entry_variants(k, v, distinct)
    ]


def run_memory(
    model: AffCorrs,
    split: str,
    root: Path | str | None,
    out_dir: Path | str,
    target_mask: str = "saliency",
    ks: Sequence[int] = DEFAULT_KS,
    rules: Sequence[str] = FUSION_RULES,
    view_sets: Sequence[str] = tuple(VIEW_SETS),
    limit: int | None = None,
    progress: Callable[[str], None] | None = None,
    cache_dir: Path | None = None,
    detail_n: int = DETAIL_N,
    rerank_ns: Sequence[int | str] = RERANK_NS,
    rerank_ks: Sequence[int] = RERANK_KS,
    descriptors: Sequence[str] = ("pooled",),
    distinct: bool = True,
    rerank_rules: Sequence[str] = DEFAULT_RERANK_RULES,
) -> dict[str, Any]:
    """Run the memory protocol; write ``rows.jsonl`` and ``summary.json`` under ``out_dir``.

    Args:
        model: the AffCorrs model.
        split: ``memory-inter`` or ``memory-intra``.
        root: the UMD_i folder (None: ``$AFFCORRS_UMDI`` / the default).
        target_mask: ``saliency`` (the model's own foreground) or ``object`` (dataset masks).
        ks, rules, view_sets: the grid of retrieval/fusion settings.
        limit: only the first ``limit`` targets (a smoke run; the summary says so).
        cache_dir: the feature cache folder (:func:`affcorrs.library.cache.cached_features`;
            None: no cache).
        detail_n: the cycle check (:func:`affcorrs.memory.cycle_consistency`, a second transfer)
            is made for the top ``detail_n`` views of every view set; each row's ``detail`` holds
            their evidence (and the IoU of those a setting chose alone).
        rerank_ns, rerank_ks: the re-ranking grid (:func:`rerank_settings`).
        descriptors: the global descriptors ranked (:data:`affcorrs.memory.DESCRIPTORS`), each
            over the whole grid; ``cls`` needs a ViT backbone.  The transfers are the same for
            all, so the descriptors are compared on the same pairs.
        distinct: also score each setting of K > 1 over both views fusing K distinct objects
            (``,distinct`` settings: at most one view per object, the order walked).
        rerank_rules: the re-ranking rules of the grid (:data:`affcorrs.memory.RERANK_RULES`
            but ``sim``).

    Returns:
        The summary (also written).
    """
    if split not in umdi.MEMORY_SPLITS:
        raise ValueError(f"split must be one of {umdi.MEMORY_SPLITS}, not {split!r}")
    rerank_rules = grid_rerank_rules(rerank_rules)
    bad = [d for d in descriptors if d not in DESCRIPTORS]
    if bad or not descriptors:
        raise ValueError(f"descriptors must be among {DESCRIPTORS}, got {list(descriptors)}")
    want_cls = "cls" in descriptors
    if want_cls and not model.spec.has_cls:  # before anything is written under out_dir
        raise InputError(
            f"the cls descriptor: backbone {model.backbone_name} has no class token",
            "use a ViT backbone (--backbone dinov2_vits14_focus), or --descriptors pooled",
        )
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    samples = umdi.load_dataset(root)
    by_name = {s.name: s for s in samples}
    presence = umdi.affordance_presence(samples)
    cands = umdi.memory_candidates(samples, split, presence)
    targets = sorted({t for t, _ in cands})
    if limit is not None:
        targets = targets[:limit]
    needed = sorted({c for (t, _), cs in cands.items() if t in targets for c in cs} | set(targets))
    say = progress or (lambda m: log.info("%s", m))
    cfg = model.config
    bg = cfg.resolved_background_energy
    crf = cfg.crf_params()
    use_depth = target_mask == "saliency"

    # every needed object as a support (each view) and its global descriptors
    supports: dict[tuple[str, str], Support] = {}
    descs: dict[tuple[str, str, str], np.ndarray] = {}
    feats0: dict[str, Any] = {}
    back: dict[tuple[str, str], Target] = {}
    t0 = time.perf_counter()
    for i, name in enumerate(needed):
        s = by_name[name]
        img, dep = s.load_rgb(), s.load_depth()
        masks = ground_truths(s, s.load_labels())
        obj = s.load_object_mask() if target_mask == "object" else None
        for view in VIEWS:
            im, dp, ms, ob = img, dep, masks, obj
            if view == "mirror":
                im, dp = mirror(img), mirror(dep)
                ms = {k: mirror(m) for k, m in masks.items()}
                ob = None if obj is None else mirror(obj)
            f = cached_features(
                cache_dir,
                model,
                im,
                dp if cfg.depth_weight > 0 else None,
                False,
                f"{name} ({view})",
                cache_dir is not None,
                cls=want_cls,
            )
            if view == "original":
                feats0[name] = f
            sup = model.prepare_support(f, parts=ms, object_mask=ob, depth=dp if use_depth else None)
            supports[name, view] = sup
            # the support image as a target: where the cycle check brings each part back
            back[name, view] = model.prepare_target(f, target_mask=ob, depth=dp if use_depth else None)
            descs[name, view, "pooled"] = support_descriptor(model, f, ms, dp if use_depth else None)
            if want_cls:
                descs[name, view, "cls"] = class_token_descriptor(f)
        if (i + 1) % 10 == 0 or i + 1 == len(needed):
            say(f"supports: {i + 1}/{len(needed)} described ({time.perf_counter() - t0:.0f} s)")
    t_supports = time.perf_counter() - t0

    settings = _fusion_grid(ks, rules, view_sets, descriptors, distinct)
    rankings = [(vs, d) for d in descriptors for vs in view_sets]
    rows_path = out / "rows.jsonl"
    n_rows = 0
    t1 = time.perf_counter()
    with rows_path.open("w", encoding="utf-8") as fh:
        for ti, tname in enumerate(targets):
            s = by_name[tname]
            gts = ground_truths(s, s.load_labels())
            obj = s.load_object_mask() if target_mask == "object" else None
            feats = feats0[tname]
            tdepth = s.load_depth() if use_depth else None
            tgt = model.prepare_target(feats, target_mask=obj, depth=tdepth)
            tdesc = {"pooled": target_descriptor(feats, tgt)}
            if want_cls:
                tdesc["cls"] = class_token_descriptor(feats)
            fg_px = tgt.foreground_pixels()
            matched: dict[tuple[str, str], Any] = {}
            cycle_memo: dict[tuple[str, bytes], Support | None] = {}  # the target as a support, per query
            for aff in umdi.AFFORDANCES:
                cs = cands.get((tname, aff))
                if not cs:
                    continue
                gt = gts[aff]
                smaps: dict[tuple[str, str], np.ndarray] = {}
                clus: dict[tuple[str, str], np.ndarray] = {}
                for c in cs:
                    for view in VIEWS:
                        sup = supports[c, view]
                        key = (c, view)
                        if key not in matched:
                            matched[key] = match_target(sup, tgt)
                        ps = score_part(sup, aff, tgt, matched[key])
                        smaps[key], clus[key] = ps.scores, ps.clusters.numpy()
                masks_cache: dict[tuple[str, str], np.ndarray] = {}
                mask_of = _MaskMemo(smaps, masks_cache, bg, crf, tgt.image)
                fused_of = _FusedMemo(mask_of, smaps, clus)
                pair_iou = {c: metrics.iou(mask_of((c, "original")), gt) for c in cs}
                best = max(cs, key=lambda c: (pair_iou[c], c))
                row: dict[str, Any] = {
                    "target": tname,
                    "class": s.cls,
                    "affordance": aff,
                    "candidates": len(cs),
                    "paper_sum": float(sum(pair_iou.values())),
                    "paper_mean": float(np.mean(list(pair_iou.values()))),
                    "oracle": pair_iou[best],
                    "oracle_support": best,
                    "whole": metrics.iou(fg_px, gt),
                    "fused": {},
                    "present": {},
                    "retrieved": {},
                }
                ranked = {}
                for vs, d in rankings:
                    keys = [(c, v) for c in cs for v in VIEW_SETS[vs]]
                    mat = np.stack([descs[(*k, d)] for k in keys])
                    ranked[vs, d] = (keys, *rank(tdesc[d], mat, len(keys)))
                # every view's evidence (transfer_evidence, the support part's share); the cycle
                # check (a second transfer) for the top ``detail_n`` views of each ranking.  ``sim``
                # is the pooled descriptor's cosine (its order is retrieval's), ``sim_cls`` the
                # class token's
                evid: dict[tuple[str, str], dict[str, float]] = {}
                # each view's part as transferred, on the target's patches (placement, agreement)
                regions = {key: transferred_patches(tgt, c, bg) for key, c in clus.items()}
                for (_, d), (keys, idx, sims) in ranked.items():
                    for rank_i, (i, x) in enumerate(zip(idx, sims)):
                        key = keys[i]
                        if key not in evid:
                            sup = supports[key]
                            ev = transfer_evidence(sup, aff, tgt, matched[key], clus[key], bg)
                            ev["support_cover"] = support_share(back[key], sup.part(aff).query)
                            ev.update(placement_evidence(back[key], sup.part(aff).query, tgt, regions[key]))
                            evid[key] = ev
                        evid[key][_sim(d)] = float(x)
                        if rank_i < detail_n and "cycle" not in evid[key]:
                            sup = supports[key]
                            evid[key].update(
                                cycle_consistency(
                                    model,
                                    feats,
                                    aff,
                                    smaps[key] > bg,
                                    back[key],
                                    sup.part(aff).query,
                                    depth=tdepth,
                                    memo=cycle_memo,
                                )
                            )
                # re-ranking: the top N views by retrieval, ordered by a rule; the first K are fused
                for vs, d in rankings:
                    keys, idx, sims = ranked[vs, d]
                    objects = [keys[i][0] for i in idx]  # each view's object, in retrieval order
                    agreed: dict[int, np.ndarray] = {}  # per depth: the top views' agreement
                    for n in rerank_ns:
                        nn = len(keys) if n == "all" else min(int(n), len(keys))
                        for rule in rerank_rules:
                            if not _rerank_scored(rule, n, detail_n):
                                continue
                            # per depth: the top views and their order under the rule
                            walked: dict[int, tuple[list[tuple[str, str]], list[int]]] = {}
                            for k in rerank_ks:
                                for pe in _per_entry_variants(k, vs, distinct):
                                    depth = nn
                                    if pe is not None:  # deep enough for K objects (cycle rules: the checked views)
                                        most = detail_n if rule in CYCLE_RULES else len(keys)
                                        depth = max(nn, min(per_entry_depth(objects, k, pe) or len(keys), most))
                                    if depth not in walked:
                                        top = [keys[i] for i in idx[:depth]]
                                        evs = [{**evid[t], "sim": evid[t][_sim(d)]} for t in top]
                                        if rule in AGREE_RULES:
                                            if depth not in agreed:
                                                agreed[depth] = agreement(
                                                    np.stack([regions[t].numpy() for t in top]), [t[0] for t in top]
                                                )
                                            evs = [{**ev, "agree": float(a)} for ev, a in zip(evs, agreed[depth])]
                                        walked[depth] = (top, rerank(evs, rule))
                                    top, order = walked[depth]
                                    if pe is None:
                                        taken = list(range(min(k, depth)))
                                    else:
                                        taken = take_per_entry([top[j][0] for j in order], k, pe)
                                    chosen = tuple(top[order[j]] for j in taken)
                                    for fuse in RERANK_FUSIONS if k > 1 else RERANK_FUSIONS[:1]:
                                        w = fusion_weights([1.0] * len(chosen), fuse)
                                        mask, cl = fused_of(chosen, w, fuse)
                                        name = _rerank_setting(rule, n, k, vs, fuse, d, pe)
                                        row["fused"][name] = metrics.iou(mask, gt)
                                        row["present"][name] = part_presence(cl, bg, mask)["present"]
                                if k == 1:
                                    evid[chosen[0]].setdefault(
                                        "iou", row["fused"][_rerank_setting(rule, n, k, vs, descriptor=d)]
                                    )
                row["detail"] = [
                    {"support": key[0], "view": key[1], **{k: round(v, 6) for k, v in ev.items()}}
                    for key, ev in evid.items()
                    if "cycle" in ev
                ]
                for vs, d in rankings:
                    keys, idx, sims = ranked[vs, d]
                    kmax = min(max(ks), len(keys))
                    row["retrieved"][vs + _desc(d)] = [
                        [keys[i][0], keys[i][1], round(float(x), 6)] for i, x in zip(idx[:kmax], sims[:kmax])
                    ]
                    for k, rule, v, dd, pe in settings:
                        if v != vs or dd != d:
                            continue
                        if pe is None:
                            pos = list(range(min(k, len(keys))))
                        else:
                            pos = take_per_entry([keys[i][0] for i in idx], k, pe)
                        chosen = tuple(keys[idx[j]] for j in pos)
                        mask, cl = fused_of(chosen, fusion_weights(sims[pos], rule), rule)
                        name = _setting(k, rule, vs, d, pe)
                        row["fused"][name] = metrics.iou(mask, gt)
                        pr = part_presence(cl, bg, mask)
                        row["present"][name] = pr["present"]
                fh.write(json.dumps(row) + "\n")
                n_rows += 1
            if (ti + 1) % 5 == 0 or ti + 1 == len(targets):
                say(f"targets: {ti + 1}/{len(targets)} ({time.perf_counter() - t1:.0f} s)")
    rows = [json.loads(line) for line in rows_path.read_text(encoding="utf-8").splitlines()]
    summary = summarise(
        rows,
        [_setting(*x) for x in settings],
        rerank_settings(view_sets, rerank_ns, rerank_ks, detail_n, descriptors, distinct, rerank_rules),
    )
    summary.update(
        split=split,
        method="affcorrs-memory",
        backbone=model.backbone_name,
        **{k: v for k, v in model.provenance().items() if k in ("weights", "weights_description", "versions")},
        config=cfg.to_dict(),
        target_mask=target_mask,
        crf_applied=crf is not None,
        limit=limit,
        complete=limit is None,
        n_targets=len(targets),
        n_rows=n_rows,
        seconds=round(time.perf_counter() - t_start, 1),
        stage_seconds={"supports": round(t_supports, 1), "targets": round(time.perf_counter() - t1, 1)},
        grid={
            "ks": list(ks),
            "rules": list(rules),
            "view_sets": list(view_sets),
            "rerank_rules": list(rerank_rules),
            "rerank_ns": list(rerank_ns),
            "rerank_ks": list(rerank_ks),
            "cycle_checked_views": detail_n,
            "descriptors": list(descriptors),
            "distinct": distinct,
        },
        # the shipped defaults by the names of the grid (MemorySettings: --support auto, the scene step)
        defaults={"transfer": MemorySettings().protocol_name(), "scene": MemorySettings.scene().protocol_name()},
        held_out_how=(
            "leave-one-class-out over target classes: each class's targets use the setting (K, rule, views) "
            "with the best mean IoU on the other classes' targets"
        ),
    )
    save_json(out / "summary.json", summary)
    return summary


def resummarise(out_dir: Path | str) -> dict[str, Any]:
    """The summary of a finished run computed again from its ``rows.jsonl`` by this version's
    :func:`summarise`, over the grid its ``summary.json`` names; the run's own fields (timing,
    model, config) are kept, and ``resummarised`` notes it.  Rewrites ``summary.json``.

    Raises:
        InputError: the folder lacks the run's files, or the rows do not hold the grid's settings.
    """
    out = Path(out_dir)
    fix = "give the --out folder of a finished memory-protocol run"
    try:  # the run's own files, read as any outside file (regular, bounded), then their shape checked
        old = json.loads(read_file(out / "summary.json", "the run's summary.json", max_bytes=MAX_JSON_BYTES))
        text = read_file(out / "rows.jsonl", "the run's rows.jsonl").decode("utf-8")
        rows = [json.loads(line) for line in text.splitlines()]
        g = old["grid"]
        settings = [
            _setting(*x) for x in _fusion_grid(g["ks"], g["rules"], g["view_sets"], g["descriptors"], g["distinct"])
        ]
        rr = rerank_settings(
            g["view_sets"],
            g["rerank_ns"],
            g["rerank_ks"],
            g["cycle_checked_views"],
            g["descriptors"],
            g["distinct"],
            g["rerank_rules"],
        )
        lacking = [
            i
            for i, r in enumerate(rows)
            if not isinstance(r["fused"], dict) or not set(settings + rr) <= set(r["fused"])
        ]
    except InputError as e:  # a file missing, not regular or too large: read_file says which
        raise InputError(f"{out} holds no finished memory-protocol run ({e.message})", fix) from None
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{out} holds no finished memory-protocol run ({type(e).__name__}: {e})", fix) from None
    if lacking:
        raise InputError(
            f"{len(lacking)} of the {len(rows)} rows (the first: line {lacking[0] + 1}) lack settings of the run's grid",
            "run the protocol again",
        )
    new = {**old, **summarise(rows, settings, rr), "resummarised": True}
    save_json(out / "summary.json", new)
    return new


class _MaskMemo:
    """The CRF mask of each candidate view's score map, computed once."""

    def __init__(
        self, smaps: Mapping[Any, np.ndarray], memo: dict, bg: float, crf: CRFParams | None, image: np.ndarray
    ) -> None:
        self.smaps, self.memo, self.bg, self.crf, self.image = smaps, memo, bg, crf, image

    def __call__(self, key: tuple[str, str]) -> np.ndarray:
        if key not in self.memo:
            self.memo[key] = mask_from_scores(self.smaps[key], self.bg, self.crf, self.image)
        return self.memo[key]


class _FusedMemo:
    """The mask and cluster scores of some views fused by a rule (one view: its own), computed
    once per (views, weights, rule): many settings choose the same views."""

    def __init__(self, mask_of: _MaskMemo, smaps: Mapping[Any, np.ndarray], clus: Mapping[Any, np.ndarray]) -> None:
        self.mask_of, self.smaps, self.clus = mask_of, smaps, clus
        self.memo: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, chosen: tuple, w: np.ndarray, rule: str) -> tuple[np.ndarray, np.ndarray]:
        if len(chosen) == 1:
            return self.mask_of(chosen[0]), self.clus[chosen[0]]
        key = (chosen, tuple(np.round(np.asarray(w, np.float64), 9)), rule)
        if key not in self.memo:
            cl = fuse_scores([self.clus[t].reshape(1, -1) for t in chosen], w, rule).reshape(-1)
            m = self.mask_of
            mask, _ = fused_mask(
                [self.smaps[t] for t in chosen], w, rule, m.bg, m.crf, m.image, view_mask=lambda i: m(chosen[i])
            )
            self.memo[key] = (mask, cl)
        return self.memo[key]


def _per_affordance(rows: Iterable[Mapping[str, Any]], value: Callable[[Mapping[str, Any]], float]) -> dict[str, float]:
    acc: dict[str, list[float]] = defaultdict(list)
    for r in rows:
        acc[r["affordance"]].append(value(r))
    return {a: float(np.mean(acc[a])) for a in umdi.AFFORDANCES if a in acc}


def _mean(per: Mapping[str, float]) -> float:
    return float(np.mean(list(per.values()))) if per else float("nan")


def _rerank_setting(
    rule: str,
    n: int | str,
    k: int,
    views: str,
    fuse: str = "mean",
    descriptor: str = "pooled",
    per_entry: int | None = None,
) -> str:
    """The name of a re-ranking setting (:func:`affcorrs.memory.setting_name`)."""
    return setting_name(k, fuse, views, rule, n, descriptor, per_entry)


def _sim(descriptor: str) -> str:
    """The evidence key of a descriptor's retrieval cosine (the ``sim`` of the re-ranking rules)."""
    return "sim" if descriptor == "pooled" else f"sim_{descriptor}"


def _rerank_scored(rule: str, n: int | str, detail_n: int) -> bool:
    """Whether the grid scores re-ranking ``rule`` at depth ``n``: every rule but ``sim``
    (retrieval's own order), the cycle rules only where the cycle check covers the top ``n``."""
    return rule != "sim" and not (rule in CYCLE_RULES and (n == "all" or int(n) > detail_n))


def rerank_settings(
    view_sets: Sequence[str] = tuple(VIEW_SETS),
    ns: Sequence[int | str] = RERANK_NS,
    ks: Sequence[int] = RERANK_KS,
    detail_n: int = DETAIL_N,
    descriptors: Sequence[str] = ("pooled",),
    distinct: bool = True,
    rules: Sequence[str] = DEFAULT_RERANK_RULES,
) -> list[str]:
    """Names of the re-ranking settings :func:`run_memory` scores: each of ``rules`` (never ``sim``,
    which is retrieval's own order), depth N, fused K and (K > 1) fusion :data:`RERANK_FUSIONS`; the cycle
    rules only where N <= ``detail_n``; with ``distinct`` also the K > 1 of both views fusing
    distinct objects (``,distinct``); for each descriptor."""
    return [
        _rerank_setting(r, n, k, v, f, d, pe)
        for d in descriptors
        for v in view_sets
        for n in ns
        for r in RERANK_RULES
        if r in rules and _rerank_scored(r, n, detail_n)
        for k in ks
        for pe in _per_entry_variants(k, v, distinct)
        for f in (RERANK_FUSIONS if k > 1 else RERANK_FUSIONS[:1])
    ]


def _of(setting: str) -> str:
    """The global descriptor of a setting's name (:func:`_desc`)."""
    tail = setting.rsplit(",desc=", 1)
    return tail[1] if len(tail) == 2 else "pooled"


#: The re-ranking grid's pieces, each measured alone and with the others: the rules before
#: placement and agreement (``rerank``), those and the placement rules (``rerank_place``), those
#: and the agreement rules (``rerank_agree``), every rule (``rerank_both``).  The headline
#: (``memory``) chooses among the fusion grid and the rules before; ``memory_every_rule`` among
#: the fusion grid and every rule.
RERANK_PIECES: dict[str, frozenset[str]] = {
    "rerank_place": frozenset(PLACE_RULES - AGREE_RULES),
    "rerank_agree": frozenset(AGREE_RULES - PLACE_RULES),
    "rerank_both": PIECE_RULES,
}


def _rule_of(setting: str) -> str:
    """The re-ranking rule of a setting's name (``sim`` for retrieval's order)."""
    return setting.split(",", 1)[0].removeprefix("rerank=") if setting.startswith("rerank=") else "sim"


def held_out_choice(rows: Sequence[Mapping[str, Any]], settings: Sequence[str]) -> dict[str, str]:
    """Target class -> the setting with the best mean IoU (mean over affordances) on the rows of
    the other classes' targets."""
    classes = sorted({r["class"] for r in rows})
    out = {}
    for c in classes:
        rest = [r for r in rows if r["class"] != c]
        if not rest:  # a single class: nothing to choose on; the first setting
            out[c] = settings[0]
            continue
        out[c] = max(settings, key=lambda st: (_mean(_per_affordance(rest, lambda r: r["fused"][st])), st))
    return out


def summarise(rows: Sequence[Mapping[str, Any]], settings: Sequence[str], rerank: Sequence[str] = ()) -> dict[str, Any]:
    """Per affordance and mean: the paper's protocol, top-1 retrieval, the fusion grid
    (``settings``), the re-ranking grid (``rerank``) and both grids together (``memory``: the
    headline), each chosen held out; the in-sample best of each grid (labelled); the oracle and
    the whole-object floor."""
    if not rows:
        return {"per_affordance": {}, "mean": {}, "n_pairs": 0}
    # the paper's protocol averages over pairs: weight each row by its candidates
    acc: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    for r in rows:
        acc[r["affordance"]][0] += r["paper_sum"]
        acc[r["affordance"]][1] += r["candidates"]
    paper = {a: acc[a][0] / acc[a][1] for a in umdi.AFFORDANCES if a in acc}
    # one set of grids per descriptor: the pooled one's names are the headline's (``memory``),
    # another's carry its name (``memory_cls``); ``memory_any`` chooses among all of them
    grids: dict[str, list[str]] = {}
    descs = [d for d in DESCRIPTORS if any(_of(st) == d for st in [*settings, *rerank])]
    for d in descs:
        tag = "" if d == "pooled" else f"_{d}"
        fused = [st for st in settings if _of(st) == d]
        rr = [st for st in rerank if _of(st) == d]
        before = [st for st in rr if _rule_of(st) not in PIECE_RULES]
        grids["top1" + tag] = [st for st in fused if st.startswith("k=1,")]
        grids["fused" + tag], grids["rerank" + tag] = fused, before
        for piece, rules in RERANK_PIECES.items():
            with_piece = [st for st in rr if _rule_of(st) not in PIECE_RULES or _rule_of(st) in rules]
            if len(with_piece) > len(before):
                grids[piece + tag] = with_piece
        # the headline: fusion and the rules before the pieces; beside it, every rule
        grids["memory" + tag] = fused + before
        if len(rr) > len(before):
            grids["memory_every_rule" + tag] = fused + rr
    if len(descs) > 1:
        grids["memory_any"] = list(settings) + list(rerank)
    cols: dict[str, dict[str, float]] = {"paper": paper}
    choices: dict[str, dict[str, str]] = {}
    for g, sts in grids.items():
        if sts:
            choices[g] = held_out_choice(rows, sts)
            cols[f"{g}_held_out"] = _per_affordance(rows, lambda r, c=choices[g]: r["fused"][c[r["class"]]])
    cols["oracle"] = _per_affordance(rows, lambda r: r["oracle"])
    cols["whole_object"] = _per_affordance(rows, lambda r: r["whole"])
    # per target class, each held-out column and the oracle (e.g. the knives' grasp from a memory without knives)
    per_class: dict[str, dict[str, dict[str, float]]] = {}
    for c in sorted({r["class"] for r in rows}):
        rc = [r for r in rows if r["class"] == c]
        per_class[c] = {g: _per_affordance(rc, lambda r, st=ch[c]: r["fused"][st]) for g, ch in choices.items()}
        per_class[c]["oracle"] = _per_affordance(rc, lambda r: r["oracle"])
    in_sample = {st: _mean(_per_affordance(rows, lambda r, st=st: r["fused"][st])) for st in [*settings, *rerank]}
    best = {}
    for g in [g for g in grids if g.startswith(("fused", "rerank"))]:
        if grids[g]:
            best[g] = max(grids[g], key=lambda st: (in_sample[st], st))
            cols[f"{g}_best_in_sample"] = _per_affordance(rows, lambda r, b=best[g]: r["fused"][b])
    absent, emptied = {}, {}
    for g in ("fused", "memory"):
        if g in choices:
            c = choices[g]
            absent[f"{g}_held_out"] = float(np.mean([not r["present"][c[r["class"]]] for r in rows]))
            per = _per_affordance(
                rows, lambda r, c=c: r["fused"][c[r["class"]]] if r["present"][c[r["class"]]] else 0.0
            )
            emptied[f"{g}_held_out"] = {"per_affordance": per, "mean": _mean(per)}
    return {
        "per_affordance": cols,
        "mean": {k: _mean(v) for k, v in cols.items()},
        "n_pairs": int(sum(r["candidates"] for r in rows)),
        "n_target_affordances": len(rows),
        "held_out_choice": choices.get("fused", {}),
        "held_out_choice_top1": choices.get("top1", {}),
        "held_out_choice_rerank": choices.get("rerank", {}),
        "held_out_choice_memory": choices.get("memory", {}),
        "held_out_choices": choices,
        "in_sample": {
            "best": best.get("fused"),
            "best_rerank": best.get("rerank"),
            "best_of": best,
            "means": {k: round(v, 6) for k, v in in_sample.items()},
        },
        "per_class_held_out": per_class,
        "absent_fraction": absent,
        "held_out_absent_emptied": emptied,
    }
