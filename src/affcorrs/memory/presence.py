"""Whether a part is there: the memory's presence rule, its evidence and its fit.

The pipeline's own rule (:func:`affcorrs.scoring.part_match`: the best cluster score beats the
background energy and the mask is not empty) says yes to nearly every part the memory is asked
for, because some support of every part always finds *something* that looks like it.  What the
memory knows beyond one transfer decides better:

- ``vote``: the share of the target's nearest views (:attr:`PresenceRule.k` of them, every
  entry's, negatives included) whose entry has the part: entries that lack it count against it;
- ``sim_gap``: the retrieval score of the best view having the part minus that of the best view
  of all (0 when the nearest object has the part, negative when it does not);
- ``margin``: the fused best cluster score minus the background energy;
- ``cover``: the fused mask's share of the target's foreground;
- ``qt`` and ``tr``: the fused supports' mean transfer evidence
  (:func:`affcorrs.memory.evidence.transfer_evidence`: does the part find itself in the target,
  does the support explain the target).

:func:`presence_features` computes them (one place, for :meth:`Memory.transfer` and the
presence benchmark alike); a :class:`PresenceRule` (a logistic model of the standardised
features and a threshold on its probability) decides; :func:`fit_rule` fits one on labelled
rows.  The shipped rules are data (``rules/presence.json``, one per backbone, with the data,
command, commit and held-out figures of their fit); a backbone without one keeps the
pipeline's rule, and the decision says which rule made it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from types import MappingProxyType
from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = [
    "FEATURES",
    "PresenceRule",
    "balanced_accuracy",
    "fit_rule",
    "load_rules",
    "presence_features",
    "rule_for",
]

#: The evidence a presence rule reads, in the order of its weights.
FEATURES: tuple[str, ...] = ("vote", "sim_gap", "margin", "cover", "qt", "tr")
#: The nearest views that vote (``vote``) unless a rule says otherwise.
DEFAULT_K = 10


def presence_features(
    vote: float,
    best_part_sim: float,
    best_sim: float,
    best_score: float,
    background_energy: float,
    mask_pixels: int,
    foreground_pixels: int,
    evidence: Sequence[Mapping[str, float]],
) -> dict[str, float]:
    """The evidence of one part's presence (:data:`FEATURES`), as floats.

    Args:
        vote: share in [0, 1] of the nearest views whose entry has the part.
        best_part_sim, best_sim: retrieval scores of the best view having the part, and of
            the best view of all.
        best_score: the fused per-cluster scores' maximum; background_energy: its threshold.
        mask_pixels, foreground_pixels: the fused mask's and the target foreground's pixels.
        evidence: the fused supports' :func:`~affcorrs.memory.evidence.transfer_evidence`
            (at least ``qt`` and ``tr``); empty gives 0 for both.
    """
    if not 0.0 <= vote <= 1.0:
        raise ValueError(f"vote must be a share in [0, 1], got {vote}")
    qt = [float(e["qt"]) for e in evidence]
    tr = [float(e["tr"]) for e in evidence]
    return {
        "vote": float(vote),
        "sim_gap": float(best_part_sim) - float(best_sim),
        "margin": float(best_score) - float(background_energy),
        "cover": float(mask_pixels) / foreground_pixels if foreground_pixels > 0 else 0.0,
        "qt": float(np.mean(qt)) if qt else 0.0,
        "tr": float(np.mean(tr)) if tr else 0.0,
    }


def balanced_accuracy(decided: np.ndarray, truth: np.ndarray) -> dict[str, float | int]:
    """A yes/no decision's errors both ways.

    Args:
        decided, truth: ``(N,)`` bool.

    Returns:
        ``{"n", "positives", "negatives", "tp", "fp", "tn", "fn", "precision", "recall",
        "specificity", "balanced_accuracy"}`` (a rate over an empty set is NaN).
    """
    d = np.asarray(decided, bool).reshape(-1)
    t = np.asarray(truth, bool).reshape(-1)
    if d.shape != t.shape:
        raise ValueError(f"decided and truth differ in length: {d.shape} and {t.shape}")
    tp, fp = int((d & t).sum()), int((d & ~t).sum())
    tn, fn = int((~d & ~t).sum()), int((~d & t).sum())

    def rate(a: int, b: int) -> float:
        return a / (a + b) if a + b else math.nan

    rec, spec = rate(tp, fn), rate(tn, fp)
    both = [x for x in (rec, spec) if not math.isnan(x)]
    return {
        "n": int(d.size),
        "positives": tp + fn,
        "negatives": tn + fp,
        "tp": tp,
        "fp": fp,
        "tn": tn,
        "fn": fn,
        "precision": rate(tp, fp),
        "recall": rec,
        "specificity": spec,
        "balanced_accuracy": float(np.mean(both)) if both else math.nan,
    }


@dataclass(frozen=True)
class PresenceRule:
    """A fitted presence rule: present when ``sigmoid(w . (x - mean) / scale + bias) >=
    threshold``.

    Attributes:
        features: the evidence names, in the order of the other vectors (:data:`FEATURES`).
        mean, scale: each feature's standardisation (scale > 0).
        weights, bias: the logistic model.
        threshold: the probability at and above which a part is present.
        k: how many nearest views vote (``vote``).
        fit: what it was fitted on and how (data, command, commit, sizes, held-out figures).
    """

    features: tuple[str, ...]
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    threshold: float
    k: int = DEFAULT_K
    fit: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        n = len(self.features)
        if not n or any(len(v) != n for v in (self.mean, self.scale, self.weights)):
            raise ConfigError(
                "a presence rule needs one mean, scale and weight per feature",
                "refit it: affcorrs eval umdi --split memory-inter --presence",
            )
        unknown = sorted(set(self.features) - set(FEATURES))
        values = (*self.mean, *self.scale, *self.weights, self.bias, self.threshold)
        if (
            unknown
            or not all(math.isfinite(float(v)) for v in values)
            or min(self.scale) <= 0
            or not 0.0 <= self.threshold <= 1.0
            or self.k < 1
        ):
            raise ConfigError(
                f"a malformed presence rule (unknown features {unknown}, or values not finite, a scale <= 0, "
                "a threshold outside [0, 1] or k < 1)",
                "refit it: affcorrs eval umdi --split memory-inter --presence",
            )

    def probability(self, evidence: Mapping[str, float]) -> float:
        """The rule's probability that the part is present, from :func:`presence_features`."""
        missing = [f for f in self.features if f not in evidence]
        if missing:
            raise ValueError(f"the evidence lacks {missing}")
        x = np.array([float(evidence[f]) for f in self.features])
        z = (x - np.array(self.mean)) / np.array(self.scale)
        return float(_sigmoid(float(z @ np.array(self.weights)) + self.bias))

    def probabilities(self, x: np.ndarray) -> np.ndarray:
        """``(N,)`` probabilities of ``(N, F)`` rows in :attr:`features` order."""
        z = (np.asarray(x, np.float64) - np.array(self.mean)) / np.array(self.scale)
        return _sigmoid(z @ np.array(self.weights) + self.bias)

    def decide(self, evidence: Mapping[str, float]) -> tuple[bool, float]:
        """``(present, probability)``."""
        p = self.probability(evidence)
        return p >= self.threshold, p

    def to_dict(self) -> dict[str, Any]:
        return {
            "features": list(self.features),
            "mean": list(self.mean),
            "scale": list(self.scale),
            "weights": list(self.weights),
            "bias": self.bias,
            "threshold": self.threshold,
            "k": self.k,
            "fit": dict(self.fit),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PresenceRule:
        """Read a rule back (ConfigError naming the problem when it is malformed)."""
        try:
            return cls(
                tuple(str(f) for f in d["features"]),
                tuple(float(v) for v in d["mean"]),
                tuple(float(v) for v in d["scale"]),
                tuple(float(v) for v in d["weights"]),
                float(d["bias"]),
                float(d["threshold"]),
                int(d.get("k", DEFAULT_K)),
                MappingProxyType(dict(d.get("fit", {}))),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(
                f"a malformed presence rule: {e}", "refit it: affcorrs eval umdi --split memory-inter --presence"
            ) from None


def _sigmoid(z: Any) -> Any:
    return 1.0 / (1.0 + np.exp(-np.clip(z, -60.0, 60.0)))


def fit_rule(
    x: np.ndarray,
    y: np.ndarray,
    features: Sequence[str] = FEATURES,
    l2: float = 1.0,
    k: int = DEFAULT_K,
    fit: Mapping[str, Any] | None = None,
) -> PresenceRule:
    """Fit a presence rule: an L2-regularised logistic model of the standardised features
    (Newton's method, deterministic), then the threshold with the best balanced accuracy on
    the same rows (the midpoint between neighbouring probabilities, ties to the lower).

    Args:
        x: ``(N, F)`` evidence rows in ``features`` order; y: ``(N,)`` bool, present.
        l2: the penalty on the weights (not the bias).

    Raises:
        ValueError: shapes that differ, fewer than two rows, or one class only.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, bool).reshape(-1)
    if x.ndim != 2 or x.shape != (y.size, len(features)):
        raise ValueError(f"x must be (N, {len(features)}) with N = len(y) = {y.size}, got {x.shape}")
    if y.size < 2 or y.all() or not y.any():
        raise ValueError("a presence rule needs present and absent rows")
    if not np.isfinite(x).all():
        raise ValueError("the evidence holds values that are not finite")
    mean = x.mean(0)
    scale = x.std(0)
    scale[scale < 1e-12] = 1.0
    z = np.hstack([(x - mean) / scale, np.ones((y.size, 1))])
    w = np.zeros(z.shape[1])
    reg = np.full(z.shape[1], float(l2))
    reg[-1] = 0.0
    t = y.astype(np.float64)
    for _ in range(100):
        p = _sigmoid(z @ w)
        grad = z.T @ (p - t) + reg * w
        hess = (z * (p * (1 - p))[:, None]).T @ z + np.diag(reg) + 1e-9 * np.eye(z.shape[1])
        step = np.linalg.solve(hess, grad)
        w -= step
        if float(np.abs(step).max()) < 1e-10:
            break
    prob = _sigmoid(z @ w)
    threshold = best_threshold(prob, y)
    return PresenceRule(
        tuple(features),
        tuple(float(v) for v in mean),
        tuple(float(v) for v in scale),
        tuple(float(v) for v in w[:-1]),
        float(w[-1]),
        threshold,
        k,
        MappingProxyType(dict(fit or {})),
    )


def best_threshold(prob: np.ndarray, y: np.ndarray) -> float:
    """The probability threshold with the best balanced accuracy of ``prob >= threshold``
    against ``y``: candidates are the midpoints between neighbouring distinct probabilities
    (and the ends); ties go to the one nearest 0.5."""
    p = np.asarray(prob, np.float64).reshape(-1)
    y = np.asarray(y, bool).reshape(-1)
    u = np.unique(p)
    cands = np.concatenate([[0.0], (u[1:] + u[:-1]) / 2, [1.0]]) if u.size > 1 else np.array([0.0, 1.0])
    best, best_t = -1.0, 0.5
    for c in cands:
        ba = balanced_accuracy(p >= c, y)["balanced_accuracy"]
        if ba > best + 1e-12 or (abs(ba - best) <= 1e-12 and abs(c - 0.5) < abs(best_t - 0.5)):
            best, best_t = float(ba), float(c)
    return best_t


_RULES_FILE = "presence.json"


def load_rules(text: str | None = None) -> dict[str, PresenceRule]:
    """The shipped presence rules by backbone name (``affcorrs/memory/rules/presence.json``; or
    ``text``, a JSON object of the same shape: ``{"rules": {backbone: rule}}``).

    Raises:
        ConfigError: the file is not a JSON object of rules.
    """
    if text is None:
        ref = resources.files("affcorrs.memory").joinpath("rules", _RULES_FILE)
        if not ref.is_file():
            return {}
        text = ref.read_text(encoding="utf-8")
    try:
        data = json.loads(text)
        rules = data["rules"]
        if not isinstance(rules, dict):
            raise TypeError("rules is not an object")
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"the presence rules file is malformed: {e}", "reinstall affcorrs") from None
    return {str(name): PresenceRule.from_dict(r) for name, r in rules.items()}


_SHIPPED: dict[str, PresenceRule] | None = None


def rule_for(backbone: str, settings: str | None = None) -> PresenceRule | None:
    """The shipped presence rule of ``backbone`` (read once), or None: that backbone keeps the
    pipeline's rule (:func:`affcorrs.scoring.part_match`).

    Args:
        settings: the memory settings of the transfer to decide, as the protocol names them
            (:meth:`~affcorrs.memory.settings.MemorySettings.protocol_name`). The rule's evidence
            (the fused supports, their ``qt`` and ``tr``) depends on them, so a rule applies only
            to the settings it was fitted with (its ``fit["settings"]``): other settings get None.
            None: the backbone's rule whatever it was fitted with.
    """
    global _SHIPPED
    if _SHIPPED is None:
        _SHIPPED = load_rules()
    rule = _SHIPPED.get(backbone)
    if rule is None or settings is None or rule.fit.get("settings") in (None, settings):
        return rule
    return None
