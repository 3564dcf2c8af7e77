"""The affordance memory: the library as a memory of supports, retrieved, re-ranked and fused.

- :mod:`~affcorrs.memory.settings`: :class:`MemorySettings`, every option defined once, and the
  allowed values;
- :mod:`~affcorrs.memory.rules`: the pure rules (ranking, fusion, the vote, re-ranking scores);
- :mod:`~affcorrs.memory.evidence`: what the model says (global descriptors, a transfer's
  evidence, the cycle check);
- :mod:`~affcorrs.memory.index`: the descriptor store a build reads without decoding images;
- :mod:`~affcorrs.memory.core`: :class:`Memory` and its records (:class:`MemoryTransfer`,
  :class:`FusedSupport`, :class:`Ranking`).

The scene step's use of the memory is :func:`affcorrs.scenes.scene_transfer`.
"""

from __future__ import annotations

from .core import (
    AUTO,
    FusedSupport,
    Memory,
    MemoryTarget,
    MemoryTransfer,
    PartFusion,
    Ranking,
    RerankedView,
    Retrieved,
    fused_mask,
    is_negative,
    retrieve,
)
from .evidence import (
    class_token_descriptor,
    cycle_consistency,
    part_place,
    placement_evidence,
    pooled_descriptor,
    support_descriptor,
    support_share,
    target_descriptor,
    transfer_evidence,
    transferred_patches,
)
from .index import DescriptorStore, store_material
from .presence import FEATURES, PresenceRule, balanced_accuracy, fit_rule, load_rules, presence_features, rule_for
from .rules import (
    agreement,
    fuse_scores,
    fusion_weights,
    mirror,
    per_entry_depth,
    rank,
    rank_scores,
    ranks01,
    rerank,
    rerank_score,
    take_per_entry,
    vote_masks,
)
from .settings import (
    AGREE_RULES,
    CYCLE_RULES,
    DESCRIPTORS,
    FUSION_RULES,
    MEMORY_VERSION,
    PLACE_RULES,
    RANK_SUM_RULES,
    RERANK_RULES,
    VIEW_SETS,
    VIEWS,
    MemorySettings,
    setting_name,
)

__all__ = [
    "FEATURES",
    "PresenceRule",
    "balanced_accuracy",
    "fit_rule",
    "load_rules",
    "presence_features",
    "rule_for",
    "AGREE_RULES",
    "AUTO",
    "CYCLE_RULES",
    "DESCRIPTORS",
    "FUSION_RULES",
    "MEMORY_VERSION",
    "PLACE_RULES",
    "RANK_SUM_RULES",
    "RERANK_RULES",
    "VIEWS",
    "VIEW_SETS",
    "DescriptorStore",
    "FusedSupport",
    "Memory",
    "MemorySettings",
    "MemoryTarget",
    "MemoryTransfer",
    "PartFusion",
    "Ranking",
    "RerankedView",
    "Retrieved",
    "agreement",
    "class_token_descriptor",
    "cycle_consistency",
    "fuse_scores",
    "fused_mask",
    "fusion_weights",
    "is_negative",
    "mirror",
    "part_place",
    "per_entry_depth",
    "placement_evidence",
    "pooled_descriptor",
    "rank",
    "rank_scores",
    "ranks01",
    "rerank",
    "rerank_score",
    "retrieve",
    "setting_name",
    "store_material",
    "support_descriptor",
    "support_share",
    "take_per_entry",
    "target_descriptor",
    "transfer_evidence",
    "transferred_patches",
    "vote_masks",
]
