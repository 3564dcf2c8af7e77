"""Fitting a backbone's constants on UMD_i, through the pipeline's own scoring path.

:func:`score_grid` scores every pair of a split for a grid of temperatures and
background-energy factors, without the CRF (score maps thresholded at the background
energy), with exactly the functions the harness and ``transfer`` use
(:func:`affcorrs.scoring.match_target`, :func:`~affcorrs.scoring.part_similarities`,
the equations of :func:`affcorrs.matching.scores_from_similarities` (with A_TR computed once
per target and tau_tr), :func:`~affcorrs.scoring.score_map`,
:func:`~affcorrs.scoring.mask_from_scores`, :func:`affcorrs.eval.metrics.iou`): a pair's
IoU here equals ``affcorrs eval umdi --no-crf``'s for the same constants.
:func:`fit` and :func:`leave_one_class_out` choose a grid point on all pairs and,
held out, on the pairs that involve the target's class neither as support nor as
target.  :func:`run_grid` scores a whole search space (a backbone's
:attr:`~affcorrs.backbones.calibration.Calibration.grid`) with one backbone pass per image,
and :func:`loco_folds` turns it into each target class's held-out constants, cached,
for ``affcorrs eval umdi --calibration loco``.  ``bench/calibrate.py`` is the command
line around them.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import DESCRIBE_KEYS
from ..datasets import umdi
from ..features import ImageFeatures, color_cue, relief_embedding, with_cues
from ..library.cache import cache_key, key_material, load_features, save_features
from ..matching import affinity, query_probability, votes
from ..outputs import save_json
from ..pipeline import AffCorrs
from ..provenance import json_sha256
from ..scoring import mask_from_scores, match_target, part_similarities, score_map
from . import metrics

__all__ = ["GridResult", "fit", "leave_one_class_out", "loco_folds", "mean_over_affordances", "run_grid", "score_grid"]

log = logging.getLogger(__name__)

#: grid keys scored inside :func:`score_grid` (no new target preparation)
SCORE_KEYS = ("tau_qt", "tau_tr")
#: grid key thresholded inside :func:`score_grid`
BG_KEY = "background_factor"
#: descriptor keys re-weighted without a new backbone pass (:func:`affcorrs.features.with_cues`)
CUE_KEYS = ("color_weight", "depth_weight")


def score_grid(
    model: AffCorrs,
    feats: Mapping[str, ImageFeatures],
    gts: Mapping[str, Mapping[str, np.ndarray]],
    fg: Mapping[str, np.ndarray | None],
    pairs: Sequence[umdi.Pair],
    tau_qts: Sequence[float],
    tau_trs: Sequence[float],
    bg_factors: Sequence[float],
) -> np.ndarray:
    """IoU of every pair at every grid point, without the CRF.

    Args:
        model: the AffCorrs model whose config gives every other constant.
        feats: sample name -> ImageFeatures (``model.describe``).
        gts: sample name -> affordance -> ``(H, W)`` bool ground truth.
        fg: sample name -> ``(H, W)`` bool target foreground (the dataset object mask,
            or the pipeline's own pixel foreground), or None to let the model choose.
        pairs: the pairs to score.
        tau_qts, tau_trs: temperatures (every combination, ``tau_qt`` major).
        bg_factors: background energies as multiples of K_Q / (2 K_T).

    Returns:
        ``(len(tau_qts) * len(tau_trs), len(pairs), len(bg_factors))`` float32.
    """
    cfg = model.config
    names = {p.support.name for p in pairs} | {p.target.name for p in pairs}
    supports = {
        n: model.prepare_support(feats[n], parts=dict(gts[n]), object_mask=fg[n])
        for n in sorted({p.support.name for p in pairs})
    }
    targets = {n: model.prepare_target(feats[n], target_mask=fg[n]) for n in sorted(names)}
    bgs = [f * cfg.n_query_clusters / (2 * cfg.n_target_clusters) for f in bg_factors]
    temps = list(itertools.product(tau_qts, tau_trs))
    out = np.zeros((len(temps), len(pairs), len(bgs)), np.float32)
    # pairs of one (support, target) share match_target and, per tau_tr, A_TR (Eq. 3): visit them
    # together; Eqs. (1)-(4) as matching.scores_from_similarities computes them
    order = sorted(range(len(pairs)), key=lambda i: (pairs[i].support.name, pairs[i].target.name))
    key, matched, a_tr = None, None, {}
    for pi in order:
        p = pairs[pi]
        sup, tgt = supports[p.support.name], targets[p.target.name]
        if key != (p.support.name, p.target.name):
            key, matched = (p.support.name, p.target.name), match_target(sup, tgt)
            a_tr = {tr: affinity(matched.sim_tr, tr) for tr in tau_trs}
        sim_qt, _ = part_similarities(sup, p.affordance, matched)
        query = sup.part(p.affordance).query
        gt = gts[p.target.name][p.affordance]
        p_tq = {tr: query_probability(a, query) for tr, a in a_tr.items()}
        for ci, (tq, tr) in enumerate(temps):
            smap = score_map((votes(affinity(sim_qt, tq)) * p_tq[tr]).float(), tgt)
            for bi, b in enumerate(bgs):
                out[ci, pi, bi] = metrics.iou(mask_from_scores(smap, b), gt)
    return out


def mean_over_affordances(
    iou: np.ndarray, pairs: Sequence[umdi.Pair], keep: Callable[[umdi.Pair], bool] | None = None
) -> np.ndarray:
    """``(..., n_pairs, n_bg)`` -> ``(..., n_bg)``: mean over affordances of the per-affordance
    means, over the pairs ``keep`` accepts (all by default)."""
    groups: dict[str, list[int]] = defaultdict(list)
    for i, p in enumerate(pairs):
        if keep is None or keep(p):
            groups[p.affordance].append(i)
    return np.mean([iou[..., idx, :].mean(-2) for idx in groups.values()], axis=0)


def fit(
    results: Mapping[str, np.ndarray],
    pairs: Mapping[str, Sequence[umdi.Pair]],
    splits: Sequence[str],
    keep: Callable[[umdi.Pair], bool] | None = None,
) -> tuple[tuple[int, int], np.ndarray]:
    """The grid point maximising the mean over ``splits`` of each split's mean IoU.

    Args:
        results: split -> ``(settings, n_pairs, n_bg)`` IoUs.
        pairs: split -> its pairs.
        splits: the splits of the objective (``("intra",)`` or ``("intra", "inter")``).
        keep: the pairs the objective may see.

    Returns:
        ``(setting, bg)`` indices and the ``(settings, n_bg)`` objective.
    """
    objective = np.mean([mean_over_affordances(results[sp], pairs[sp], keep) for sp in splits], axis=0)
    si, bi = np.unravel_index(int(np.argmax(objective)), objective.shape)
    return (int(si), int(bi)), objective


def leave_one_class_out(
    results: Mapping[str, np.ndarray], pairs: Mapping[str, Sequence[umdi.Pair]], splits: Sequence[str]
) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, int]]]:
    """Held-out IoU of every pair: for each class c, the grid point is chosen (:func:`fit`)
    on the pairs that involve c neither as support nor as target, and read off for the
    pairs whose *target* is of class c.

    Returns:
        split -> ``(n_pairs,)`` held-out IoUs, and class -> its chosen ``(setting, bg)``.
    """
    classes = sorted({p.target.cls for ps in pairs.values() for p in ps})
    held = {sp: np.zeros(len(ps), np.float32) for sp, ps in pairs.items()}
    chosen = {}
    for c in classes:
        (si, bi), _ = fit(results, pairs, splits, keep=lambda p, c=c: c not in (p.support.cls, p.target.cls))
        chosen[c] = (si, bi)
        for sp, ps in pairs.items():
            idx = [i for i, p in enumerate(ps) if p.target.cls == c]
            held[sp][idx] = results[sp][si, idx, bi]
    return held, chosen


@dataclass
class GridResult:
    """The IoUs of a search space.

    Attributes:
        settings: one dict per setting: every grid key but ``background_factor``.
        bg_factors: the ``background_factor`` candidates.
        results: split -> ``(len(settings), n_pairs, len(bg_factors))`` IoUs.
        pairs: split -> its pairs (the order of ``results``' second axis).
        seconds: wall time of :func:`run_grid`.
    """

    settings: list[dict[str, Any]]
    bg_factors: list[float]
    results: dict[str, np.ndarray]
    pairs: dict[str, list[umdi.Pair]]
    seconds: float = 0.0

    def values(self, si: int, bi: int) -> dict[str, Any]:
        """The Config values of grid point ``(setting, bg)``."""
        return {**self.settings[si], BG_KEY: self.bg_factors[bi]}

    def fitted(self, splits: Sequence[str]) -> tuple[dict[str, Any], dict[str, float]]:
        """The values fitted on all pairs, and each split's mean IoU at them (in-sample)."""
        (si, bi), _ = fit(self.results, self.pairs, splits)
        means = {sp: float(mean_over_affordances(self.results[sp][si], ps)[bi]) for sp, ps in self.pairs.items()}
        return self.values(si, bi), means

    def held_out(self, splits: Sequence[str]) -> tuple[dict[str, dict[str, Any]], dict[str, float]]:
        """Each target class's values fitted leave-one-class-out, and each split's held-out mean IoU."""
        held, chosen = leave_one_class_out(self.results, self.pairs, splits)
        means = {sp: float(mean_over_affordances(held[sp][:, None], ps)[0]) for sp, ps in self.pairs.items()}
        return {c: self.values(si, bi) for c, (si, bi) in chosen.items()}, means


def _grid_stages(grid: Mapping[str, Sequence[Any]]) -> tuple[list[dict], list[dict], list[dict], list]:
    """Split a grid into its stages: the combinations of the describe keys that need a
    backbone pass, of the cue weights, of the target-preparation keys (each in grid
    order), and the background factors.  The temperatures are :func:`score_grid`'s."""

    def combos(keys: Sequence[str]) -> list[dict[str, Any]]:
        return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]

    keys = list(grid)
    backbone_keys = [k for k in keys if k in DESCRIBE_KEYS and k not in CUE_KEYS]
    cue_keys = [k for k in keys if k in CUE_KEYS]
    prepare_keys = [k for k in keys if k not in DESCRIBE_KEYS and k not in SCORE_KEYS and k != BG_KEY]
    bgs = list(grid.get(BG_KEY, ()))
    return combos(backbone_keys), combos(cue_keys), combos(prepare_keys), bgs


def _described(model: AffCorrs, sample: umdi.Sample, cache: Path | None) -> ImageFeatures:
    """``model.describe`` of a sample's RGB, from / into ``cache`` (the library's feature cache,
    keyed by :func:`affcorrs.library.cache.key_material`)."""
    img = sample.load_rgb()
    material = key_material(model, img) if cache is not None else None
    if material is None:
        return model.describe(img, name=sample.name)
    path = Path(cache) / f"{cache_key(material)}.safetensors"
    if path.is_file():
        found = load_features(path, material, img, model)
        if found is not None:
            return found
    feats = model.describe(img, name=sample.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_features(path, feats, material)
    return feats


def run_grid(
    model: AffCorrs,
    samples: Sequence[umdi.Sample],
    grid: Mapping[str, Sequence[Any]],
    pairs: Mapping[str, Sequence[umdi.Pair]],
    target_mask: str = "object",
    use_depth: bool = True,
    feature_cache: str | Path | None = None,
) -> GridResult:
    """Score every pair of ``pairs`` at every point of ``grid``, without the CRF.

    One backbone pass per image and per combination of the grid's backbone keys: the
    colour and depth cue weights re-weight the same layer descriptors
    (:func:`affcorrs.features.with_cues`, exactly what ``describe`` computes).

    Args:
        model: the AffCorrs model whose config gives every value the grid leaves out
            (its ``background_factor`` too, when the grid has none).
        samples: the UMD_i samples (every support and target of ``pairs``).
        grid: Config key -> candidates (a :attr:`Calibration.grid`).
        pairs: split -> pairs.
        target_mask: ``object`` (the dataset object masks) or ``saliency`` (the
            pipeline's own pixel foreground, for backbones without saliency).
        use_depth: False: no depth anywhere (no depth cue, image-only foreground).
        feature_cache: folder keeping the backbone pass of each image (safetensors), so a
            rerun of a grid with the same descriptor settings skips the network.

    Returns:
        a :class:`GridResult`.
    """
    t0 = time.perf_counter()
    grid = {k: tuple(v) for k, v in grid.items()}
    if not grid.get(BG_KEY):
        grid[BG_KEY] = (model.config.background_factor,)
    if not use_depth and any(v > 0 for v in grid.get("depth_weight", (model.config.depth_weight,))):
        raise ValueError("use_depth=False with a depth_weight > 0 in the grid or the config")
    backbone_combos, cue_combos, prepare_combos, bgs = _grid_stages(grid)
    by_name = {s.name: s for s in samples}
    names = sorted(
        {p.support.name for ps in pairs.values() for p in ps} | {p.target.name for ps in pairs.values() for p in ps}
    )
    gts, fgs = {}, {}
    for n in names:
        s = by_name[n]
        labels = s.load_labels()
        gts[n] = {a: s.gt(a, labels) for a in umdi.AFFORDANCES if (labels[..., umdi.AFFORDANCES.index(a)] == 1).any()}
        fgs[n] = s.load_object_mask() if target_mask == "object" else None
    settings: list[dict[str, Any]] = []
    results: dict[str, list[np.ndarray]] = {sp: [] for sp in pairs}
    for bk in backbone_combos:
        base_cfg = model.config.replace(**bk)
        plain = AffCorrs(model.backbone, base_cfg.replace(color_weight=0.0, depth_weight=0.0), model.backbone_name)
        t1 = time.perf_counter()
        base = {n: _described(plain, by_name[n], Path(feature_cache) if feature_cache else None) for n in names}
        any_color = any(c.get("color_weight", base_cfg.color_weight) > 0 for c in cue_combos)
        any_depth = any(c.get("depth_weight", base_cfg.depth_weight) > 0 for c in cue_combos)
        colors = {n: color_cue(f.image, f.grid, base_cfg) for n, f in base.items()} if any_color else {}
        depths = {n: by_name[n].depth if use_depth else None for n in names}
        reliefs = (
            {n: relief_embedding(depths[n], f.grid, f.size, base_cfg, n) for n, f in base.items()} if any_depth else {}
        )
        log.info(
            "grid %s: one backbone pass over %d images in %.1f s", bk or "(base)", len(names), time.perf_counter() - t1
        )
        for ck in cue_combos:
            cue_cfg = base_cfg.replace(**ck)
            feats = {
                n: dataclasses.replace(
                    f,
                    desc=with_cues(f.desc, colors.get(n), reliefs.get(n), cue_cfg),
                    config=cue_cfg,
                    has_depth_cue=cue_cfg.depth_weight > 0 and depths[n] is not None,
                )
                for n, f in base.items()
            }
            fg = dict(fgs)
            if target_mask == "saliency":
                for n, f in feats.items():
                    if f.saliency is None:
                        fg[n] = plain.pixel_foreground(f, depths[n])[0]
            for pk in prepare_combos:
                cfg = cue_cfg.replace(**pk)
                m = AffCorrs(model.backbone, cfg, model.backbone_name)
                t1 = time.perf_counter()
                tau_qts, tau_trs = grid.get("tau_qt", (cfg.tau_qt,)), grid.get("tau_tr", (cfg.tau_tr,))
                for sp, ps in pairs.items():
                    results[sp].extend(score_grid(m, feats, gts, fg, ps, tau_qts, tau_trs, bgs))
                for tq, tr in itertools.product(tau_qts, tau_trs):  # score_grid's order: tau_qt major
                    taus = {k: v for k, v in (("tau_qt", tq), ("tau_tr", tr)) if k in grid}
                    settings.append({**bk, **ck, **pk, **taus})
                log.info("grid %s: %.1f s", {**bk, **ck, **pk}, time.perf_counter() - t1)
    return GridResult(
        settings,
        [float(b) for b in bgs],
        {sp: np.stack(v) for sp, v in results.items()},
        {sp: list(ps) for sp, ps in pairs.items()},
        time.perf_counter() - t0,
    )


def loco_folds(
    model: AffCorrs,
    samples: Sequence[umdi.Sample],
    grid: Mapping[str, Sequence[Any]],
    splits: Sequence[str],
    target_mask: str = "object",
    use_depth: bool = True,
    cache: str | Path | None = None,
    key: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Each target class's constants fitted leave-one-class-out on ``grid`` (:func:`run_grid`
    over both splits, objective over ``splits``), with the fit's figures; cached.

    Args:
        model, samples, grid, target_mask, use_depth: as for :func:`run_grid`.
        splits: the splits of the objective.
        cache: folder of the JSON cache (None: no cache).
        key: everything else that changes the result (weights, code, data), for the cache key.

    Returns:
        ``{"folds": {class: values}, "fitted": values, "in_sample": {split: mean IoU},
        "held_out": {split: mean IoU}, "grid": ..., "splits": ..., "seconds": ...}`` (the
        means without the CRF, with ``target_mask``).
    """
    material = {
        "grid": {k: list(v) for k, v in grid.items()},
        "splits": list(splits),
        "target_mask": target_mask,
        "use_depth": use_depth,
        "config": model.config.to_dict(),
        "backbone": model.backbone_name,
        "samples": sorted(s.name for s in samples),
        **(key or {}),
    }
    digest = json_sha256(material, 20, default=str)
    file = Path(cache) / f"{model.backbone_name}-{digest}.json" if cache is not None else None
    if file is not None and file.is_file():
        try:
            found = json.loads(file.read_text())
            if found.get("material") == json.loads(json.dumps(material, default=str)):
                log.info("held-out calibration folds from the cache %s", file)
                return found
        except (OSError, ValueError):
            log.warning("ignoring the unreadable calibration cache %s", file)
    presence = umdi.affordance_presence(samples)
    pairs = {sp: umdi.enumerate_pairs(samples, sp, presence) for sp in umdi.SPLITS}
    log.info(
        "fitting the held-out constants: %d settings x %d + %d pairs (no CRF) ...",
        int(np.prod([len(v) for v in grid.values()])),
        len(pairs["intra"]),
        len(pairs["inter"]),
    )
    res = run_grid(
        model,
        samples,
        grid,
        pairs,
        target_mask=target_mask,
        use_depth=use_depth,
        feature_cache=Path(cache).parent / "grid_features" if cache is not None else None,
    )
    fitted, in_sample = res.fitted(splits)
    folds, held = res.held_out(splits)
    out = {
        "folds": folds,
        "fitted": fitted,
        "in_sample": in_sample,
        "held_out": held,
        "grid": material["grid"],
        "splits": list(splits),
        "target_mask": target_mask,
        "seconds": round(res.seconds, 1),
        "material": json.loads(json.dumps(material, default=str)),
    }
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        save_json(file, out)
    return out
