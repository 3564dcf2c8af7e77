"""The presence benchmark on UMD_i (``affcorrs eval umdi --split memory-inter|memory-intra
--presence``): is the part there, yes or no, against the ground truth.

Every UMD_i object has only some of the seven affordances, so the benchmark holds the negatives
a presence test needs.  The memory is the UMD_i library (every object as a support, its
ground-truth affordance masks as its parts; :func:`affcorrs.datasets.umdi.support_records`)
without the target's class (``memory-inter``) or without the target object itself
(``memory-intra``).  For every target and each affordance that memory holds,
:meth:`affcorrs.memory.Memory.transfer` (the defaults of ``--support auto``, masks kept) gives
the decision of each rule and the memory's evidence (:func:`affcorrs.memory.presence_features`);
the truth is whether the affordance has labelled pixels in the target.

Rules compared, with their errors both ways (precision, recall, specificity, balanced accuracy)
per affordance and overall:

- ``score``: the pipeline's rule (:func:`affcorrs.scoring.part_match`), what the memory said
  before it had a rule of its own;
- ``memory_held_out``: a :class:`~affcorrs.memory.PresenceRule` fitted leave-one-class-out: the
  rows of each target class are decided by a rule fitted on the other classes' rows (the
  headline);
- ``shipped``: the backbone's shipped rule, when it has one (in-sample when it was fitted on
  these rows: the summary says which).

The rule fitted on every row (``presence_rule.json``, with its fit: data, command, commit, the
held-out figures) is what ships as the backbone's rule (``affcorrs/memory/rules/presence.json``).
Beside the decisions, each row keeps the IoU of the kept mask where the part is there, so the
cost of a wrong "absent" in mean IoU is reported too (an absent part's mask is empty: IoU 0).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets import umdi
from ..errors import InputError
from ..library.cache import cached_features
from ..library.store import Library
from ..memory import FEATURES, Memory, MemorySettings, MemoryTarget, balanced_accuracy, fit_rule, rule_for
from ..memory.presence import DEFAULT_K, PresenceRule
from ..outputs import save_json
from ..pipeline import AffCorrs
from ..provenance import code_fingerprint
from ..scoring import part_match
from . import metrics
from .runner import ground_truths

log = logging.getLogger(__name__)

__all__ = ["CASES", "L2", "decide_held_out", "pooled_rule", "run_presence", "summarise_presence"]

#: The named absences the goals read: (class, affordance) pairs no object of the class has.
CASES: tuple[tuple[str, str], ...] = (("cup", "grasp"), ("knife", "contain"), ("bowl", "cut"))
#: The L2 penalty of every fit.
L2 = 1.0
#: Bumped when the rows' meaning changes (a resumed run with another version starts over).
VERSION = 1


def _features(row: Mapping[str, Any]) -> list[float]:
    return [float(row["evidence"][f]) for f in FEATURES]


def decide_held_out(rows: Sequence[Mapping[str, Any]], l2: float = L2) -> tuple[np.ndarray, dict[str, PresenceRule]]:
    """Leave-one-class-out decisions: each target class's rows decided by a rule fitted on the
    other classes' rows.

    Returns:
        ``((N,)`` bool decisions in ``rows``' order, class -> the rule that decided it``)``.

    Raises:
        ValueError: fewer than two classes, or a fold whose training rows are all one answer.
    """
    classes = sorted({r["class"] for r in rows})
    if len(classes) < 2:
        raise ValueError("leave-one-class-out needs targets of two classes at least")
    x = np.array([_features(r) for r in rows], np.float64).reshape(len(rows), len(FEATURES))
    y = np.array([bool(r["truth"]) for r in rows])
    cls = np.array([r["class"] for r in rows])
    out = np.zeros(len(rows), bool)
    fitted: dict[str, PresenceRule] = {}
    for c in classes:
        test = cls == c
        rule = fit_rule(x[~test], y[~test], FEATURES, l2=l2)
        fitted[c] = rule
        out[test] = rule.probabilities(x[test]) >= rule.threshold
    return out, fitted


def _table(rows: Sequence[Mapping[str, Any]], decided: np.ndarray) -> dict[str, Any]:
    """Errors both ways of ``decided`` per affordance and overall, and the named cases' share
    judged absent."""
    y = np.array([bool(r["truth"]) for r in rows])
    affs = np.array([r["part"] for r in rows])
    cls = np.array([r["class"] for r in rows])
    per = {a: balanced_accuracy(decided[affs == a], y[affs == a]) for a in umdi.AFFORDANCES if (affs == a).any()}
    cases = {}
    for c, a in CASES:
        sel = (cls == c) & (affs == a) & ~y
        cases[f"{c}/{a}"] = {"n": int(sel.sum()), "absent": float((~decided[sel]).mean()) if sel.any() else math.nan}
    return {"overall": balanced_accuracy(decided, y), "per_affordance": per, "cases": cases}


def _iou(rows: Sequence[Mapping[str, Any]], decided: np.ndarray) -> dict[str, Any]:
    """Mean IoU over the rows whose part is there, each row's kept-mask IoU or 0 where
    ``decided`` says absent, per affordance and the mean of the per-affordance means."""
    per: dict[str, list[float]] = defaultdict(list)
    for r, d in zip(rows, decided):
        if r["truth"]:
            per[r["part"]].append(float(r["iou"]) if d else 0.0)
    means = {a: float(np.mean(v)) for a, v in per.items()}
    return {"per_affordance": means, "mean": float(np.mean(list(means.values()))) if means else math.nan}


def summarise_presence(rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any], l2: float = L2) -> dict[str, Any]:
    """The summary of a presence run's rows: every rule's errors both ways and the IoU each
    leaves, the held-out rule's folds, and the rule fitted on every row (in-sample)."""
    n = len(rows)
    score = np.array([bool(r["present_score"]) for r in rows])
    kept = np.ones(n, bool)
    rules: dict[str, Any] = {"score": score}
    out: dict[str, Any] = {**meta, "n": n, "rules": {}, "iou": {}}
    truth = np.array([bool(r["truth"]) for r in rows])
    if n and truth.any() and not truth.all() and len({r["class"] for r in rows}) >= 2:
        held, folds = decide_held_out(rows, l2)
        rules["memory_held_out"] = held
        out["folds"] = {c: r.to_dict() for c, r in folds.items()}
    if any("present_shipped" in r for r in rows):
        rules["shipped"] = np.array([bool(r.get("present_shipped", True)) for r in rows])
    for name, d in rules.items():
        out["rules"][name] = _table(rows, d)
        out["iou"][name] = _iou(rows, d)
    out["iou"]["kept"] = _iou(rows, kept)
    if "memory_held_out" in rules:
        x = np.array([_features(r) for r in rows], np.float64)
        fitted = fit_rule(x, truth, FEATURES, l2=l2, k=int(meta.get("k", DEFAULT_K)))
        inner = _table(rows, fitted.probabilities(x) >= fitted.threshold)["overall"]
        held = out["rules"]["memory_held_out"]["overall"]
        fit = {
            "data": f"UMD_i {meta.get('split')}: {n} (target, affordance) rows, {int(truth.sum())} present",
            "split": meta.get("split"),
            "backbone": meta.get("backbone"),
            "settings": meta.get("settings"),
            "target_mask": meta.get("target_mask"),
            "command": meta.get("command"),
            "code": meta.get("code"),
            "l2": l2,
            "in_sample_balanced_accuracy": inner["balanced_accuracy"],
            "held_out_balanced_accuracy": held["balanced_accuracy"],
            "held_out": "leave-one-class-out over the target classes",
        }
        out["rule_fitted_on_all"] = PresenceRule(
            fitted.features, fitted.mean, fitted.scale, fitted.weights, fitted.bias, fitted.threshold, fitted.k, fit
        ).to_dict()
    return out


def _library(path: Path, samples: Sequence[umdi.Sample], presence: Mapping[str, frozenset[str]]) -> Library:
    """The UMD_i library under ``path``: made once, reused when it holds every sample."""
    lib = Library(path)
    want = {s.name for s in samples if presence[s.name]}
    have = set(lib.names())
    if have != want:
        if have:
            raise InputError(
                f"{path} holds a library of other entries than UMD_i's {len(want)} objects",
                "remove that folder, or use another --out",
            )
        lib.add_many(umdi.support_records(samples, presence))
    return lib


def run_presence(
    model: AffCorrs,
    split: str,
    root: Path | str | None,
    out_dir: Path | str,
    target_mask: str = "saliency",
    cache_dir: Path | None = None,
    limit: int | None = None,
    progress: Callable[[str], None] | None = None,
    settings: MemorySettings | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Run the presence benchmark; write ``presence_rows.jsonl``, ``presence_summary.json`` and
    ``presence_rule.json`` under ``out_dir`` (a rerun with the same ``out_dir`` resumes).

    Args:
        model: the AffCorrs model.
        split: ``memory-inter`` (the memory lacks the target's class) or ``memory-intra`` (it
            lacks only the target object).
        root: the UMD_i folder (None: ``$AFFCORRS_UMDI`` / the default).
        target_mask: ``saliency`` (the model's own foreground with depth) or ``object``.
        cache_dir: the feature cache folder (None: ``OUT/library/cache``).
        limit: only the first ``limit`` targets (a smoke run; the summary says so).
        settings: the memory's (default: ``--support auto``'s).
        command: the command line, recorded with the fit.

    Returns:
        The summary (also written).
    """
    if split not in umdi.MEMORY_SPLITS:
        raise InputError(f"--presence needs a memory split, not {split!r}", "use --split memory-inter or memory-intra")
    if target_mask not in ("saliency", "object"):
        raise InputError(f"unknown target mask {target_mask!r}", "use --target-mask saliency or object")
    say = progress or (lambda m: log.info("%s", m))
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    samples = umdi.load_dataset(root)
    presence = umdi.affordance_presence(samples)
    lib = _library(out / "library", samples, presence)
    s = settings or MemorySettings()
    mem = Memory(lib, model, s, cache_dir=cache_dir, max_supports=4 * len(samples), progress=progress is not None)
    shipped = rule_for(model.backbone_name, s.protocol_name())
    cfg = model.config
    use_depth = target_mask == "saliency"
    meta = {
        "version": VERSION,
        "split": split,
        "backbone": model.backbone_name,
        "weights": model.provenance().get("weights"),
        "target_mask": target_mask,
        "settings": s.protocol_name(),
        "k": DEFAULT_K if shipped is None else shipped.k,
        "shipped_rule": None if shipped is None else dict(shipped.fit),
        "config": cfg.to_dict(),
        "limit": limit,
        "command": command,
        "code": code_fingerprint(),
    }
    rows_path, meta_path = out / "presence_rows.jsonl", out / "presence_meta.json"
    rows: list[dict[str, Any]] = []
    if rows_path.exists() and meta_path.exists():
        old = json.loads(meta_path.read_text(encoding="utf-8"))
        same = {k: old.get(k) for k in ("version", "split", "backbone", "target_mask", "settings", "config", "k")}
        if same == {k: meta[k] for k in same}:
            rows = [json.loads(line) for line in rows_path.read_text(encoding="utf-8").splitlines() if line.strip()]
        else:
            raise InputError(f"{out} holds a presence run with other settings", "use another --out, or remove it")
    save_json(meta_path, meta)
    done = {r["target"] for r in rows}
    targets = sorted(samples, key=lambda x: x.name)
    if limit is not None:
        targets = targets[:limit]
    with rows_path.open("a", encoding="utf-8") as fh:
        for i, t in enumerate(targets):
            if t.name in done:
                continue
            t0 = time.perf_counter()
            keep = (
                (lambda name, c, t=t: c != t.cls) if split == "memory-inter" else (lambda name, c, t=t: name != t.name)
            )
            dm = mem.derived(keep=keep)
            parts = sorted(p for p in dm.parts() if p in umdi.AFFORDANCES)
            if not parts:
                continue
            img, dep = t.load_rgb(), t.load_depth()
            labels = t.load_labels()
            gts = ground_truths(t, labels)
            obj = t.load_object_mask() if target_mask == "object" else None
            feats = cached_features(
                mem.cache_dir, model, img, dep if cfg.depth_weight > 0 else None, False, t.name, True
            )
            mt: MemoryTarget = dm.prepare_target(feats, target_mask=obj, depth=dep if use_depth else None)
            res = dm.transfer(mt, parts, s.replace(keep_absent=True)).result
            for p in parts:
                pr = res.presence[p]
                truth = p in presence[t.name]
                row = {
                    "target": t.name,
                    "class": t.cls,
                    "part": p,
                    "truth": truth,
                    "present_score": part_match(pr["best_score"], pr["background_energy"], pr["mask_pixels"])[0],
                    "evidence": pr["evidence"],
                    "iou": metrics.iou(res.masks[p], gts[p]) if truth else None,
                }
                if shipped is not None:
                    row["present_shipped"] = bool(pr["present"])
                    row["probability_shipped"] = pr.get("probability")
                fh.write(json.dumps(row) + "\n")
                rows.append(row)
            fh.flush()
            say(f"presence {split}: {i + 1}/{len(targets)} {t.name} ({time.perf_counter() - t0:.1f} s)")
    summary = summarise_presence(rows, {**meta, "seconds": time.perf_counter() - t_start})
    save_json(out / "presence_summary.json", summary)
    if "rule_fitted_on_all" in summary:
        save_json(out / "presence_rule.json", summary["rule_fitted_on_all"])
    return summary


def pooled_rule(
    runs: Mapping[str, tuple[Mapping[str, Any], Sequence[Mapping[str, Any]]]], l2: float = L2
) -> dict[str, Any]:
    """The rule that ships: fitted on every row of the runs given (``split -> (meta, rows)``, e.g.
    memory-inter and memory-intra of one backbone), with its held-out figures: each target class's
    rows of every split decided by a rule fitted on the other classes' rows of all the splits.

    Returns:
        ``{"rule": PresenceRule.to_dict(), "splits": {split: {"rules": {"score", "memory_held_out",
        "memory_held_out_within"}, "iou": ...}}}`` (``memory_held_out_within``: folds fitted
        within that split alone, as :func:`summarise_presence`).

    Raises:
        ValueError: runs of different backbones, settings or target masks.
    """
    metas = [m for m, _ in runs.values()]
    for key in ("backbone", "settings", "target_mask", "config"):
        if len({json.dumps(m.get(key), sort_keys=True) for m in metas}) > 1:
            raise ValueError(f"the runs differ in {key}: pool runs of one backbone and one setting")
    tagged = [dict(r, _split=sp) for sp, (_, rows) in runs.items() for r in rows]
    held, _ = decide_held_out(tagged, l2)
    x = np.array([_features(r) for r in tagged], np.float64)
    y = np.array([bool(r["truth"]) for r in tagged])
    meta = metas[0]
    out: dict[str, Any] = {"splits": {}}
    figures: dict[str, float] = {}
    for sp, (m, rows) in runs.items():
        sel = np.array([r["_split"] == sp for r in tagged])
        within, _ = decide_held_out(rows, l2)
        score = np.array([bool(r["present_score"]) for r in rows])
        decided = {"score": score, "memory_held_out": held[sel], "memory_held_out_within": within}
        out["splits"][sp] = {
            "n": len(rows),
            "code": m.get("code"),
            "command": m.get("command"),
            "rules": {k: _table(rows, d) for k, d in decided.items()},
            "iou": {**{k: _iou(rows, d) for k, d in decided.items()}, "kept": _iou(rows, np.ones(len(rows), bool))},
        }
        figures[sp] = out["splits"][sp]["rules"]["memory_held_out"]["overall"]["balanced_accuracy"]
    rule = fit_rule(x, y, FEATURES, l2=l2, k=int(meta.get("k", DEFAULT_K)))
    fit = {
        "data": "UMD_i, "
        + ", ".join(f"{sp} ({len(rows)} rows)" for sp, (_, rows) in runs.items())
        + f": {int(y.sum())} of {len(y)} (target, affordance) rows present",
        "backbone": meta.get("backbone"),
        "weights": meta.get("weights"),
        "settings": meta.get("settings"),
        "target_mask": meta.get("target_mask"),
        "command": "python bench/fit_presence_rule.py " + " ".join(str(m.get("out", "")) for m in metas),
        "runs": {sp: m.get("command") for sp, m in zip(runs, metas)},
        "code": meta.get("code"),
        "l2": l2,
        "in_sample_balanced_accuracy": _table(tagged, rule.probabilities(x) >= rule.threshold)["overall"][
            "balanced_accuracy"
        ],
        "held_out_balanced_accuracy": figures,
        "held_out": "leave-one-class-out over the target classes, the splits pooled",
    }
    out["rule"] = PresenceRule(
        rule.features, rule.mean, rule.scale, rule.weights, rule.bias, rule.threshold, rule.k, fit
    ).to_dict()
    return out
