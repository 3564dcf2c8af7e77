"""The affordance memory: choose the supports of a target from the library, fuse their scores,
and say whether a part is there at all.

The library's entries are the memory.  Each entry is kept under one or more *views*
(:data:`~affcorrs.memory.settings.VIEWS`: the image as annotated and its mirror image, so that
a handle drawn on the left can answer for a handle on the right); each view has a global
descriptor (:func:`~affcorrs.memory.evidence.pooled_descriptor`: the mean of the backbone's
patch descriptors over the object, unit length), computed once from the cached features and
kept in the descriptor store (:mod:`affcorrs.memory.index`), so a warm build reads one file and
decodes no image.

>>> memory = Memory(library, model)                     # MemorySettings(): descriptors from the store
>>> target = memory.prepare_target(image, depth=depth)  # one backbone pass; Target + descriptor
>>> memory.retrieve(target, part="grasp", k=3)          # Ranking: entries with "grasp", best first
>>> out = memory.transfer(target, parts=["grasp"])      # MemoryTransfer: re-ranked, top 2 fused
>>> out.result.masks["grasp"], out.supports("grasp")    # the fused mask; its FusedSupport records

A Memory is built for one library state (:attr:`Memory.state`: its entries as read once; a
:class:`~affcorrs.library.Library` given is read once) and never reads the library again: its
supports are prepared from that state's entries, and every transfer's provenance names it
(``provenance["memory"]["library"]``).

:meth:`Memory.transfer` transfers every part from the top-K views of the entries that have it
and fuses their score maps into one per part (:func:`~affcorrs.memory.rules.fuse_scores`, rule
``fusion``), with one CRF on the fused map; its :class:`MemoryTransfer` lists, per part, the
supports that took part (:class:`FusedSupport`: retrieval score, re-ranking evidence, weight),
from which ``provenance["memory"]`` is written (:meth:`MemoryTransfer.to_dict`).  Negative
entries (objects with none of the library's parts, ``affcorrs library add NAME IMAGE
--negative``) are never transferred from; they take part in :meth:`Memory.vote` (the k-NN rule
of the scene step, :func:`affcorrs.scenes.scene_transfer`).

Retrieval is brute force (one ``(M, D) @ (D,)`` product): ``bench/bench_memory.py`` times it
to 100k views, ``bench/bench_memory_scale.py`` the build.
"""

from __future__ import annotations

import logging
import sys
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..config import DESCRIBE_KEYS
from ..crf import CRFParams
from ..errors import InputError, LibraryError
from ..features import ImageFeatures
from ..inputs import DepthSource, ImageSource, load_depth
from ..library.cache import cache_key, cached_features, key_material
from ..library.store import RESERVED_SUPPORT, Library, LibraryState, SupportEntry
from ..pipeline import AffCorrs, MaskLike
from ..records import Support, Target, TransferResult
from ..scoring import check_pair, mask_from_scores, match_target, part_presence, score_part
from .evidence import (
    class_token_descriptor,
    cycle_consistency,
    placement_evidence,
    support_descriptor,
    support_share,
    target_descriptor,
    transfer_evidence,
    transferred_patches,
)
from .index import DescriptorStore, StoredRow, StoreRead, store_material
from .prepared import PreparedStore, prepared_material
from .presence import DEFAULT_K, presence_features, rule_for
from .rules import (
    agreement,
    fuse_scores,
    fusion_weights,
    mirror,
    per_entry_depth,
    rank,
    rank_scores,
    rerank,
    take_per_entry,
    vote_masks,
)
from .settings import AGREE_RULES, CYCLE_RULES, PLACE_RULES, MemorySettings

log = logging.getLogger("affcorrs.memory")

__all__ = [
    "AUTO",
    "FusedSupport",
    "Memory",
    "MemoryTarget",
    "MemoryTransfer",
    "PartFusion",
    "Ranking",
    "RerankedView",
    "Retrieved",
    "fused_mask",
    "is_negative",
    "retrieve",
]

#: The support name that asks for the memory (``--support auto``, ``"support": "auto"``; no
#: library entry may have it).
AUTO = RESERVED_SUPPORT


# --------------------------------------------------------------------------- the library state


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Retrieved:
    """One retrieved view: ``entry`` (library name), ``view`` (``VIEWS``), cosine ``score``."""

    entry: str
    view: str
    score: float

    def to_dict(self) -> dict[str, Any]:
        return {"support": self.entry, "view": self.view, "score": round(float(self.score), 6)}


@dataclass(frozen=True)
class Ranking:
    """What :meth:`Memory.retrieve` returns: the best ``k`` views having ``part``, best first,
    out of ``candidates`` views."""

    part: str
    hits: tuple[Retrieved, ...]
    candidates: int

    def to_dict(self) -> dict[str, Any]:
        return {"part": self.part, "candidates": self.candidates, "hits": [h.to_dict() for h in self.hits]}


@dataclass(frozen=True)
class FusedSupport:
    """One view fused into a part: ``entry`` and ``view``, its retrieval ``score`` (cosine), its
    fusion ``weight`` and, when the views were re-ranked, the ``evidence`` the rule read
    (``sim``, ``qt``, ``tr``, ``best``, ``cover``, and ``support_cover`` / ``cycle`` for the
    rules that need them)."""

    entry: str
    view: str
    score: float
    weight: float
    evidence: Mapping[str, float] | None = field(default=None, hash=False)

    def to_dict(self) -> dict[str, Any]:
        """``support``, ``view``, ``score``, ``weight`` (6 places): a label row's and a service
        response's record of it."""
        return {
            "support": self.entry,
            "view": self.view,
            "score": round(float(self.score), 6),
            "weight": round(float(self.weight), 6),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FusedSupport:
        """The record of :meth:`to_dict` (the evidence is not in it)."""
        return cls(str(d["support"]), str(d["view"]), float(d["score"]), float(d["weight"]))


@dataclass(frozen=True)
class RerankedView:
    """One view a re-ranking rule ordered: ``entry``, ``view`` and its ``evidence``."""

    entry: str
    view: str
    evidence: Mapping[str, float] = field(hash=False)

    def to_dict(self) -> dict[str, Any]:
        return {"support": self.entry, "view": self.view, **{k: round(float(v), 6) for k, v in self.evidence.items()}}


@dataclass(frozen=True)
class PartFusion:
    """How one part was fused: ``candidates`` (the views having it), the fused ``supports``
    (best first, each naming the view of its entry that was used), the ``fusion`` rule, when
    re-ranked the ``rerank_rule`` with every view it ordered (``reranked``, in retrieval
    order), and the ``(entry, view)`` pairs ``skipped`` on the way to the K fused because their
    entry already had its views taken (``views_per_entry``)."""

    part: str
    candidates: int
    supports: tuple[FusedSupport, ...]
    fusion: str
    rerank_rule: str | None = None
    reranked: tuple[RerankedView, ...] = ()
    skipped: tuple[tuple[str, str], ...] = ()

    def ranking(self) -> Ranking:
        """The fused views as a :class:`Ranking` (a transfer from exactly these views)."""
        return Ranking(self.part, tuple(Retrieved(s.entry, s.view, s.score) for s in self.supports), self.candidates)

    def to_dict(self) -> dict[str, Any]:
        """``provenance["memory"]["parts"][part]``: the ranking of the fused views (each hit's
        ``support`` and ``view``), the rule, the weights, the views skipped as their entry's
        second (when any) and (re-ranked) every candidate's evidence."""
        out: dict[str, Any] = {
            **self.ranking().to_dict(),
            "fusion": self.fusion,
            "weights": [round(float(s.weight), 6) for s in self.supports],
        }
        if self.skipped:
            out["skipped"] = [{"support": e, "view": v} for e, v in self.skipped]
        if self.rerank_rule is not None:
            out["rerank"] = {
                "rule": self.rerank_rule,
                "n": len(self.reranked),
                "candidates": [r.to_dict() for r in self.reranked],
            }
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PartFusion:
        """The record of :meth:`to_dict` (a result.json's, a label run's, a response's); the
        fused supports' evidence is taken from the re-ranking candidates."""
        rr = d.get("rerank")
        reranked = tuple(
            RerankedView(
                str(c["support"]), str(c["view"]), {k: float(v) for k, v in c.items() if k not in ("support", "view")}
            )
            for c in (rr or {}).get("candidates", [])
        )
        ev = {(r.entry, r.view): r.evidence for r in reranked}
        sups = tuple(
            FusedSupport(
                str(h["support"]), str(h["view"]), float(h["score"]), float(w), ev.get((h["support"], h["view"]))
            )
            for h, w in zip(d["hits"], d["weights"])
        )
        skipped = tuple((str(x["support"]), str(x["view"])) for x in d.get("skipped", ()))
        return cls(
            str(d["part"]), int(d["candidates"]), sups, str(d["fusion"]), rr["rule"] if rr else None, reranked, skipped
        )


@dataclass(frozen=True)
class MemoryTransfer:
    """What :meth:`Memory.transfer` returns: the fused ``result`` (a TransferResult whose
    ``provenance["memory"]`` is :meth:`to_dict`), per part its :class:`PartFusion`, the
    ``settings`` used and the library state's provenance (``library``)."""

    result: TransferResult
    parts: Mapping[str, PartFusion]
    settings: MemorySettings
    library: Mapping[str, Any]

    def supports(self, part: str) -> tuple[FusedSupport, ...]:
        """The views fused for ``part``, best first."""
        return self.parts[part].supports

    def to_dict(self) -> dict[str, Any]:
        """``provenance["memory"]``: the library state, the views, the settings' top-K, views
        per entry and re-ranking, and per part :meth:`PartFusion.to_dict`."""
        s = self.settings
        return {
            "library": dict(self.library),
            "views": list(s.view_set),
            "top_k": s.top_k,
            "views_per_entry": s.views_per_entry,
            "rerank": {"rule": s.rerank, "n": s.rerank_n},
            "parts": {p: f.to_dict() for p, f in self.parts.items()},
        }


@dataclass
class MemoryTarget:
    """A prepared target with its global descriptor (:meth:`Memory.prepare_target`).

    Attributes:
        target: the pipeline's Target.
        descriptor: ``(D,)`` float32 unit global descriptor of its foreground.
        features: its ImageFeatures (the cycle re-ranking rules transfer back from them).
    """

    target: Target
    descriptor: np.ndarray
    features: ImageFeatures | None = None


@dataclass(frozen=True)
class _View:
    """One candidate view: row ``i`` of :attr:`Memory._matrix` is its descriptor."""

    entry: str
    view: str
    parts: tuple[str, ...]
    negative: bool
    cls: str | None = None
    content: str = ""
    features: str = ""


def fused_mask(
    maps: Sequence[np.ndarray],
    weights: Sequence[float] | np.ndarray,
    rule: str,
    background_energy: float,
    crf: CRFParams | None,
    image: np.ndarray,
    view_mask: Callable[[int], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The part mask of K fused views, and their fused score map (:func:`fuse_scores`): one CRF
    on the fused map, or for ``vote`` (K > 1) :func:`vote_masks` of each view's own CRF mask.

    Args:
        maps: K ``(H, W)`` score maps; weights: :func:`fusion_weights`.
        crf, image: :func:`affcorrs.scoring.mask_from_scores`'s.
        view_mask: ``i ->`` view i's own mask when the caller has it (default: its CRF here).

    Returns:
        ``((H, W)`` bool mask, ``(H, W)`` float32 fused scores``)``.
    """
    fused = fuse_scores(maps, weights, rule)
    if rule != "vote" or len(maps) == 1:
        return mask_from_scores(fused, background_energy, crf, image), fused
    own = view_mask or (lambda i: mask_from_scores(maps[i], background_energy, crf, image))
    return vote_masks([own(i) for i in range(len(maps))], weights), fused


class _Decoded:
    """An entry's decoded files ``(image, masks, depth)`` kept while views of it remain to be
    visited in one call (an entry and its mirror are decoded once), dropped after its last."""

    def __init__(self, visits: Counter[str]) -> None:
        self._left = visits  # entry -> views of it still to visit
        self._kept: dict[str, tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]] = {}

    def get(self, entry: str) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None] | None:
        return self._kept.get(entry)

    def keep(self, entry: str, inputs: tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]) -> None:
        self._kept[entry] = inputs

    def visited(self, entry: str) -> None:
        self._left[entry] -= 1
        if self._left[entry] <= 0:
            self._kept.pop(entry, None)


def is_negative(entry: SupportEntry) -> bool:
    """Whether a library entry is a negative (an object without any of the library's parts)."""
    return entry.negative


# --------------------------------------------------------------------------- the memory


class Memory:
    """The library, in one state, as a memory for one model (descriptors of every entry's views).

    Args:
        library: a :class:`~affcorrs.library.Library` (its entries are read once, here) or a
            library state (:class:`LibraryState`).
        model: the :class:`~affcorrs.AffCorrs` whose descriptors are compared; entries are
            described with it (features and descriptors are stored per backbone, weights and
            config, so entries described with another backbone are described again, never mixed).
        settings: :class:`~affcorrs.memory.settings.MemorySettings`; its ``views`` and
            ``descriptor`` choose the descriptors, the rest are the transfers' defaults.
        use_cache: read and write the feature cache and the descriptor store.
        max_supports: prepared supports (and back targets) kept in memory (LRUs).
        cache_dir: the feature cache folder (default: the library's ``cache/``).
        progress: show a progress bar (tqdm, on stderr, with a time estimate) while entries
            are described (the views missing from the descriptor store: a cold cache).

    Raises:
        InputError: the ``cls`` descriptor with a backbone without a class token.
        LibraryError: the descriptors differ in length even when described again.
    """

    def __init__(
        self,
        library: Library | LibraryState,
        model: AffCorrs,
        settings: MemorySettings | None = None,
        *,
        use_cache: bool = True,
        max_supports: int = 8,
        cache_dir: str | Path | None = None,
        progress: bool = False,
    ) -> None:
        self.model = model
        self.settings = MemorySettings() if settings is None else settings
        if not isinstance(self.settings, MemorySettings):
            raise TypeError(f"settings must be MemorySettings, not {type(self.settings).__name__}")
        if self.descriptor == "cls" and not model.spec.has_cls:
            raise InputError(
                f"backbone {model.backbone_name} has no class token for the cls descriptor",
                "use descriptor='pooled', or a ViT backbone (dinov2_vits14_focus)",
            )
        t0 = time.perf_counter()
        self.state: LibraryState = library.state() if isinstance(library, Library) else library
        self.seconds: dict[str, float] = {"read_library": time.perf_counter() - t0}
        self.use_cache = use_cache
        self.max_supports = max_supports
        self.cache_dir = Path(cache_dir) if cache_dir is not None else Path(self.state.root) / "cache"
        self.progress = progress
        self._prepared = PreparedStore(self.cache_dir, model) if use_cache else None
        self._supports: OrderedDict[tuple[str, str], Support] = OrderedDict()
        self._backs: OrderedDict[tuple[str, str], Target] = OrderedDict()
        self._by_part: dict[str, np.ndarray] = {}
        self._views: list[_View] = []
        self._matrix = np.zeros((0, 0), np.float32)
        t1 = time.perf_counter()
        self._build()
        self.seconds["describe_entries"] = time.perf_counter() - t1

    @property
    def views(self) -> tuple[str, ...]:
        """The candidate views of each entry (the settings' view set)."""
        return self.settings.view_set

    @property
    def descriptor(self) -> str:
        """The global descriptor retrieval compares (``pooled`` or ``cls``)."""
        return self.settings.descriptor

    # ------------------------------------------------------------------ building
    def _build(self) -> None:
        """Every entry's views, from the descriptor store where it has them, else described
        (the store is then written back whole)."""
        material = store_material(self.model, self.views, self.descriptor) if self.use_cache else None
        store = None if material is None else DescriptorStore(self.cache_dir, material)
        read = store.read() if store is not None else StoreRead(np.zeros((0, 0), np.float32), {})
        views: list[_View] = []
        stored: list[int] = []  # per view: its row in read.matrix, or -1 when described here
        fresh: dict[int, np.ndarray] = {}
        entries: dict[str, SupportEntry] = {}
        missing = sum(1 for e in self.state.entries for v in self.views if (e.content_sha256, v) not in read.rows)
        bar = tqdm(
            total=missing,
            desc=f"describing {self.state.name!r}",
            unit="view",
            file=sys.stderr,
            disable=not self.progress or not missing,
            dynamic_ncols=True,
        )
        for entry in self.state.entries:
            entries[entry.name] = entry
            content = entry.content_sha256
            for view in self.views:
                hit = read.rows.get((content, view))
                if hit is None:
                    g, features = self._describe(entry, view)
                    bar.update(1)
                    fresh[len(views)] = g
                    stored.append(-1)
                else:
                    features = hit[1]
                    stored.append(hit[0])
                views.append(_View(entry.name, view, tuple(entry.parts), entry.negative, entry.cls, content, features))
        bar.close()
        # one backbone and config give every view one length: stored rows of another length than
        # the views described now are described again
        dims = {g.shape[0] for g in fresh.values()}
        if dims and read.dim is not None and read.dim not in dims:
            log.warning("memory store %s has another descriptor length; describing it again", store and store.path)
            for i, v in enumerate(views):
                if stored[i] >= 0:
                    fresh[i], _ = self._describe(entries[v.entry], v.view)
                    stored[i] = -1
            dims = {g.shape[0] for g in fresh.values()}
        if len(dims) > 1:
            raise LibraryError(
                f"the memory's descriptors differ in length even when described again ({sorted(dims)})",
                f"delete the cache folder {self.cache_dir} and build the Memory again",
            )
        d = next(iter(dims)) if dims else (read.dim or 0)
        if not fresh and stored == list(range(read.matrix.shape[0])):
            matrix = read.matrix  # the store's rows in the store's order: no copy
        else:
            matrix = np.empty((len(views), d), np.float32)
            pos = np.array([i for i, r in enumerate(stored) if r >= 0], np.int64)
            if pos.size:
                matrix[pos] = read.matrix[np.array([stored[i] for i in pos], np.int64)]
            for i, g in fresh.items():
                matrix[i] = g
        self._views, self._matrix, self._by_part = views, matrix, {}
        used = {(v.content, v.view) for v in views}
        if store is not None and (fresh or read.rejected or len(read.rows) != len(used)):
            store.write(
                StoredRow(v.entry, v.view, v.parts, v.negative, v.cls, v.content, v.features, matrix[i])
                for i, v in enumerate(views)
            )

    def _describe(self, entry: SupportEntry, view: str) -> tuple[np.ndarray, str]:
        """One view's global descriptor, pooled from its (cached) features, and their cache key."""
        image, masks, depth = self._view_inputs(entry, view)
        dep = depth if self.model.config.depth_weight > 0 else None
        material = key_material(self.model, image, dep, False)
        features = "" if material is None else cache_key(material)
        cls = self.descriptor == "cls"
        feats = self._cached(image, dep, f"support {entry.name!r} ({view})", cls=cls)
        g = class_token_descriptor(feats) if cls else support_descriptor(self.model, feats, masks, depth)
        return g, features

    def derived(self, model: AffCorrs | None = None, keep: Callable[[str, str | None], bool] | None = None) -> Memory:
        """This memory with another model of the same backbone and descriptor config (e.g. the
        scene step's decision model: its descriptors are the same) and/or only the entries
        ``keep(name, cls)`` accepts (e.g. never a trial's own objects); the descriptors are
        shared, not recomputed.  Prepared supports and back targets are shared when the model
        is the same."""
        m = model or self.model
        if m.backbone_name != self.model.backbone_name or m.config.differing(self.model.config, keys=DESCRIBE_KEYS):
            raise InputError(
                "a derived memory needs the same backbone and descriptor settings",
                "build a new Memory(library, model) for another backbone or descriptor config",
            )
        out = object.__new__(Memory)
        out.model, out.settings, out.state = m, self.settings, self.state
        out.use_cache, out.max_supports, out.cache_dir = self.use_cache, self.max_supports, self.cache_dir
        out.progress = self.progress
        out._prepared = None if self._prepared is None else PreparedStore(self.cache_dir, m)
        idx = [i for i, v in enumerate(self._views) if keep is None or keep(v.entry, v.cls)]
        out._views = [self._views[i] for i in idx]
        out._matrix = self._matrix if keep is None else self._matrix[np.array(idx, np.int64)]
        same = m is self.model
        out._supports = self._supports if same else OrderedDict()
        out._backs = self._backs if same else OrderedDict()
        out._by_part = {}
        out.seconds = dict(self.seconds)
        return out

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return len(self._views)

    def parts(self) -> set[str]:
        """Every part some (positive) entry has."""
        return {p for v in self._views if not v.negative for p in v.parts}

    def _candidates(self, part: str) -> np.ndarray:
        """Rows of the views of positive entries having ``part`` (computed once per part)."""
        got = self._by_part.get(part)
        if got is None:
            got = np.array([i for i, v in enumerate(self._views) if not v.negative and part in v.parts], np.int64)
            self._by_part[part] = got
        return got

    # ------------------------------------------------------------------ entries' views
    def _view_inputs(
        self, entry: SupportEntry, view: str, decoded: _Decoded | None = None
    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
        """``(image, masks, depth in metres)`` of one entry's view, decoded from its files (once
        per entry with ``decoded``, its views' visits of one call sharing the decode)."""
        got = None if decoded is None else decoded.get(entry.name)
        if got is None:
            # depth in metres, checked against the entry's size by the library
            got = entry.load_image(), entry.load_masks(), entry.load_depth()
            if decoded is not None:
                decoded.keep(entry.name, got)
        image, masks, depth = got[0], dict(got[1]), got[2]
        if view == "mirror":
            image, depth = mirror(image), None if depth is None else mirror(depth)
            masks = {k: mirror(m) for k, m in masks.items()}
        return image, masks, depth

    def _cached(self, image: np.ndarray, depth: np.ndarray | None, name: str, cls: bool = False) -> ImageFeatures:
        return cached_features(self.cache_dir, self.model, image, depth, False, name, self.use_cache, cls=cls)

    def _features(
        self, entry: SupportEntry, view: str, decoded: _Decoded | None = None
    ) -> tuple[ImageFeatures, dict[str, np.ndarray], Any]:
        image, masks, depth = self._view_inputs(entry, view, decoded)
        dep = depth if self.model.config.depth_weight > 0 else None
        return self._cached(image, dep, f"support {entry.name!r} ({view})"), masks, depth

    def support(self, entry: str, view: str = "original") -> Support:
        """The prepared Support of one entry's view (LRU-cached; with the cache on, its clusters
        are read back from the prepared-support store, :mod:`affcorrs.memory.prepared`, after
        the first call of this model set-up)."""
        return self._support(entry, view, None)

    def _support(self, entry: str, view: str, decoded: _Decoded | None) -> Support:
        key = (entry, view)
        sup = self._supports.get(key)
        if sup is not None:
            self._supports.move_to_end(key)
            return sup
        e = self.state.get(entry)
        if is_negative(e):
            raise LibraryError(
                f"{entry!r} is a negative entry (an object without parts): it cannot be a support",
                "choose a support with parts (affcorrs library list), or --support auto",
            )
        feats, masks, depth = self._features(e, view, decoded)
        material = prepared_material(self.model, e.content_sha256, view) if self._prepared is not None else None
        sup = None if material is None or self._prepared is None else self._prepared.load(material, feats, list(masks))
        if sup is None:
            sup = self.model.prepare_support(feats, parts=masks, depth=depth)
            if material is not None and self._prepared is not None:
                self._prepared.save(material, sup)
        self._supports[key] = sup
        while len(self._supports) > self.max_supports:
            self._supports.popitem(last=False)
        return sup

    def back_target(self, entry: str, view: str = "original") -> Target:
        """One entry's view prepared as a target (LRU-cached): where the re-ranking's cycle check
        brings a part back, and whose foreground gives the part's share."""
        return self._back_target(entry, view, None)

    def _back_target(self, entry: str, view: str, decoded: _Decoded | None) -> Target:
        key = (entry, view)
        back = self._backs.get(key)
        if back is not None:
            self._backs.move_to_end(key)
            return back
        feats, _, depth = self._features(self.state.get(entry), view, decoded)
        back = self.model.prepare_target(feats, depth=depth)
        self._backs[key] = back
        while len(self._backs) > self.max_supports:
            self._backs.popitem(last=False)
        return back

    def _ranking(self, target: MemoryTarget, part: str, s: MemorySettings) -> Ranking:
        """The views of ``part`` a transfer under ``s`` retrieves, in one retrieval: with
        re-ranking its :meth:`rerank_depth` views, else the first ``top_k``; when at most
        ``per_entry`` views of an entry are fused, deep enough that ``top_k`` views can be taken
        (where the candidates allow: ``top_k`` times the views per entry always is), cut to the
        shortest such prefix when that is deeper."""
        depth = self.rerank_depth(part, s.top_k, s.rerank_n) if s.reranks else s.top_k
        if s.per_entry >= len(s.view_set):
            return self.retrieve(target, part, depth)
        cand = int(self._candidates(part).size)
        ranking = self.retrieve(target, part, max(depth, min(cand, s.top_k * len(s.view_set))) if cand else depth)
        need = per_entry_depth([h.entry for h in ranking.hits], min(s.top_k, ranking.candidates), s.per_entry)
        return Ranking(part, ranking.hits[: max(depth, need or len(ranking.hits))], ranking.candidates)

    @staticmethod
    def _taken(hits: Sequence[Retrieved], k: int, s: MemorySettings) -> list[int]:
        """The positions of ``hits`` (in the order walked) that are fused: the first ``k``,
        skipping a view whose entry already has ``s.per_entry`` views taken."""
        return take_per_entry([h.entry for h in hits], k, s.per_entry)

    def rerank_depth(self, part: str, top_k: int, rerank_n: int) -> int:
        """How many views a re-ranking of ``part`` retrieves: ``rerank_n`` (at least ``top_k``),
        clamped to the views having the part (at least 1)."""
        return max(1, min(max(rerank_n, top_k), int(self._candidates(part).size)))

    def _transferred(
        self, target: MemoryTarget, rankings: Mapping[str, Ranking], rule: str | None
    ) -> dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray, dict[str, float]]]:
        """Every retrieved view's transfer of every part it was retrieved for, each view visited
        once: its Support prepared (or read back) once, the target matched against it once
        (:func:`match_target`, shared by its parts), then each part scored; with a re-ranking
        ``rule``, each transfer's evidence (:func:`transfer_evidence`, and the support part's
        share and the cycle check for the rules that read them).  The transfer's own evidence
        is always taken (it is cheap, and the presence rule reads it).

        Returns:
            ``(part, entry, view) -> ((H, W)`` score map, ``(K_T,)`` cluster scores, evidence``)``.
        """
        bg = self.model.config.resolved_background_energy
        tgt = target.target
        need: dict[tuple[str, str], list[tuple[str, float]]] = {}
        for part, ranking in rankings.items():
            for h in ranking.hits:
                need.setdefault((h.entry, h.view), []).append((part, h.score))
        out: dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray, dict[str, float]]] = {}
        memo: dict[tuple[str, bytes], Support | None] = {}  # the target as a support, per query (cycle rules)
        decoded = _Decoded(Counter(e for e, _ in need))
        for (entry, view), wanted in need.items():
            sup = self._support(entry, view, decoded)
            check_pair(sup, tgt)
            m = match_target(sup, tgt)
            for part, sim in wanted:
                ps = score_part(sup, part, tgt, m)
                cl = ps.clusters.numpy()
                ev: dict[str, float] = {"sim": sim, **transfer_evidence(sup, part, tgt, m, cl, bg)}
                if rule is not None:
                    if rule in CYCLE_RULES or rule in PLACE_RULES or "shape" in rule:
                        back = self._back_target(entry, view, decoded)
                        ev["support_cover"] = support_share(back, sup.part(part).query)
                        if rule in PLACE_RULES:
                            ev.update(
                                placement_evidence(back, sup.part(part).query, tgt, transferred_patches(tgt, cl, bg))
                            )
                        if rule in CYCLE_RULES:
                            if target.features is None:
                                raise InputError(
                                    f"the re-ranking rule {rule!r} needs the target's features",
                                    "prepare the target with Memory.prepare_target",
                                )
                            ev.update(
                                cycle_consistency(
                                    self.model,
                                    target.features,
                                    part,
                                    ps.scores > bg,
                                    back,
                                    sup.part(part).query,
                                    memo=memo,
                                )
                            )
                out[part, entry, view] = (ps.scores, cl, ev)
            decoded.visited(entry)
        return out

    # ------------------------------------------------------------------ targets
    def prepare_target(
        self, image: ImageSource | ImageFeatures, target_mask: MaskLike | None = None, depth: DepthSource | None = None
    ) -> MemoryTarget:
        """Describe and prepare a target (as :meth:`AffCorrs.prepare_target`) and take its global
        descriptor (:attr:`descriptor`: pooled over its foreground, or its class token).  The
        image is loaded once (by the describe), the depth once, in metres."""
        cls = self.descriptor == "cls"
        dep = None if depth is None else load_depth(depth, None, name="target depth")
        if isinstance(image, ImageFeatures):
            feats = image
        else:
            feats = self.model.describe(image, name="target image", depth=dep, cls=cls)
        if dep is not None and dep.shape != tuple(feats.size):
            raise InputError(
                f"target depth is {dep.shape[1]}x{dep.shape[0]} px, the target image {feats.size[1]}x{feats.size[0]} px",
                "the depth map must be registered to the image",
            )
        tgt = self.model.prepare_target(feats, target_mask=target_mask, depth=dep)
        return MemoryTarget(tgt, class_token_descriptor(feats) if cls else target_descriptor(feats, tgt), feats)

    # ------------------------------------------------------------------ retrieval
    def retrieve(self, target: MemoryTarget, part: str, k: int = 3) -> Ranking:
        """The ``k`` views most similar to ``target`` among the positive entries having ``part``.

        Raises:
            InputError: ``k < 1``; LibraryError: no entry has ``part`` (the message names it and
            how to add one).  ``k`` above the number of candidates is clamped (a warning).
        """
        if k < 1:
            raise InputError(f"top-k must be at least 1, got {k}", "use e.g. --top-k 3")
        cand = self._candidates(part)
        if cand.size == 0:
            have = sorted(self.parts())
            raise LibraryError(
                f"no support in the library {self.state.name!r} has the part {part!r}"
                + (f" (its parts: {', '.join(have)})" if have else " (the library has no supports)"),
                f"add one: affcorrs library add NAME IMAGE --part {part}=MASK.png",
            )
        if k > cand.size:
            log.warning("top-k %d is more than the %d views having %r: using %d", k, cand.size, part, cand.size)
            k = int(cand.size)
        if self._matrix.shape[1] != target.descriptor.shape[0]:
            raise InputError(
                f"the target's descriptor has {target.descriptor.shape[0]} dimensions, the memory's "
                f"{self._matrix.shape[1]}",
                "prepare the target with this memory's model (Memory.prepare_target)",
            )
        # one product over the whole matrix, then the candidates' scores (no copy of their rows)
        idx, sims = rank_scores(self._matrix @ target.descriptor, cand, k)
        hits = tuple(
            Retrieved(self._views[cand[i]].entry, self._views[cand[i]].view, float(s)) for i, s in zip(idx, sims)
        )
        return Ranking(part, hits, int(cand.size))

    def vote(self, target: MemoryTarget, part: str, k: int = 5) -> dict[str, Any]:
        """The k-NN vote of the memory on ``target`` for ``part``: among the ``k`` views nearest
        to it (positives of any part and negatives), the share of views of entries having
        ``part``, with the neighbours."""
        n = len(self._views)
        if n == 0:
            raise LibraryError("the memory is empty", "add supports: affcorrs library add NAME IMAGE --part P=MASK.png")
        k = max(1, min(int(k), n))
        idx, sims = rank(target.descriptor, self._matrix, k)
        nb = [self._views[i] for i in idx]
        share = sum(1 for v in nb if not v.negative and part in v.parts) / k
        return {
            "part": part,
            "k": k,
            "share": share,
            "neighbours": [
                {"support": v.entry, "view": v.view, "negative": v.negative, "score": round(float(s), 6)}
                for v, s in zip(nb, sims)
            ],
        }

    # ------------------------------------------------------------------ transfer
    def settings_for(self, settings: MemorySettings | None) -> MemorySettings:
        """``settings`` (default: the memory's) when a transfer can use them: their ``views`` and
        ``descriptor`` are the memory's (InputError otherwise)."""
        if settings is None:
            return self.settings
        for name in ("views", "descriptor"):
            if getattr(settings, name) != getattr(self.settings, name):
                raise InputError(
                    f"the transfer's {name} {getattr(settings, name)!r} differ from the memory's "
                    f"{getattr(self.settings, name)!r}, which its descriptors were made for",
                    "build a Memory with these settings: Memory(library, model, settings=...)",
                )
        return settings

    def transfer(
        self,
        target: MemoryTarget,
        parts: Sequence[str],
        settings: MemorySettings | None = None,
        rankings: Mapping[str, Ranking] | None = None,
    ) -> MemoryTransfer:
        """Transfer each part from its top-K views and fuse their score maps (one CRF per part).

        Each part is retrieved once: its top ``top_k`` views, or with a re-ranking rule
        (``settings.rerank`` other than ``sim``) its top ``rerank_n`` (clamped to the
        candidates), each transferred, ordered by the rule (:func:`rerank_score` of their own
        evidence) and the first ``top_k`` fused.  At most ``views_per_entry`` views of one entry
        are fused (default 1: an entry and its own mirror are one teacher): the order is walked
        and a view whose entry is taken is skipped (``PartFusion.skipped``), the retrieval made
        deep enough to fill ``top_k`` when the candidates allow.  ``rankings`` (part ->
        :class:`Ranking`) reuses a retrieval made before (e.g. the views the scene step's full
        model fused, for its decision model): in retrieval's order all its views are fused
        (at most ``views_per_entry`` per entry).

        Whether each part is there is :meth:`presence`'s decision; a part the memory's rule
        judges absent has an empty mask unless ``settings.keep_absent`` (its presence then says
        ``kept``).  Without a rule for the backbone the masks are as fused.

        Args:
            settings: the transfer's settings (default: the memory's); their ``views`` and
                ``descriptor`` must be the memory's.

        Returns:
            :class:`MemoryTransfer`: the TransferResult as :meth:`AffCorrs.transfer` gives it
            (its ``presence`` the memory's decision with its evidence, ``provenance["memory"]``
            the records' :meth:`MemoryTransfer.to_dict`) and per part the fused supports.
        """
        s = self.settings_for(settings)
        if not parts:
            raise InputError("no parts asked for", "name at least one part, e.g. --part grasp")
        cfg = self.model.config
        tgt = target.target
        t_all = time.perf_counter()
        bg = cfg.resolved_background_energy
        crf = cfg.crf_params()
        masks, scores, cscores, fusions, fused_ev = {}, {}, {}, {}, {}
        secs = {**tgt.seconds, "matching": 0.0, "crf": 0.0}
        ranked: dict[str, Ranking] = {}
        fused_k: dict[str, int] = {}  # how many views each part fuses at most
        for part in parts:
            ranking = None if rankings is None else rankings.get(part)
            ranked[part] = self._ranking(target, part, s) if ranking is None else ranking
            fused_k[part] = s.top_k if ranking is None or s.reranks else len(ranking.hits)
        # in retrieval's order only the views fused are transferred; re-ranked, every view retrieved
        todo = {
            p: r
            if s.reranks
            else Ranking(p, tuple(r.hits[i] for i in self._taken(r.hits, fused_k[p], s)), r.candidates)
            for p, r in ranked.items()
        }
        t0 = time.perf_counter()
        done = self._transferred(target, todo, s.rerank if s.reranks else None)
        secs["matching"] += time.perf_counter() - t0
        for part in parts:
            ranking = ranked[part]
            t0 = time.perf_counter()
            hits = list(ranking.hits)
            reranked: list[RerankedView] | None = None
            if s.reranks:
                outs = [done[part, h.entry, h.view] for h in hits]
                if s.top_k > ranking.candidates:
                    log.warning(
                        "top-k %d is more than the %d views having %r: using %d",
                        s.top_k,
                        ranking.candidates,
                        part,
                        ranking.candidates,
                    )
                evs = [o[2] for o in outs]
                if s.rerank in AGREE_RULES:
                    regions = np.stack([transferred_patches(tgt, o[1], bg).numpy() for o in outs])
                    ag = agreement(regions, [h.entry for h in hits])
                    evs = [{**ev, "agree": float(a)} for ev, a in zip(evs, ag)]
                walk = rerank(evs, s.rerank)
                reranked = [RerankedView(h.entry, h.view, ev) for h, ev in zip(ranking.hits, evs)]
            else:
                walk = list(range(len(hits)))
            taken = self._taken([hits[i] for i in walk], fused_k[part], s)
            kept, walked = set(taken), len(walk) if len(taken) < fused_k[part] else taken[-1]
            skipped = tuple((hits[walk[j]].entry, hits[walk[j]].view) for j in range(walked) if j not in kept)
            order = [walk[j] for j in taken]
            if len(order) < min(fused_k[part], len(hits)):
                log.warning(
                    "top-k %d: only %d entries having %r were found with at most %d view(s) each: fusing %d "
                    "(--views-per-entry %d fuses an entry's views together)",
                    s.top_k,
                    len(order),
                    part,
                    s.per_entry,
                    len(order),
                    len(s.view_set),
                )
            hits = [ranking.hits[i] for i in order]
            outs = [done[part, h.entry, h.view] for h in hits]
            evidence: list[Mapping[str, float] | None] = [
                None if reranked is None else reranked[i].evidence for i in order
            ]
            maps = [o[0] for o in outs]
            clusters = [o[1] for o in outs]
            fused_ev[part] = [o[2] for o in outs]
            w = fusion_weights([h.score for h in hits], s.fusion)
            t1 = time.perf_counter()
            masks[part], fused = fused_mask(maps, w, s.fusion, bg, crf, tgt.image)
            secs["matching"] += t1 - t0
            secs["crf"] += time.perf_counter() - t1
            scores[part] = fused
            cscores[part] = fuse_scores([c.reshape(1, -1) for c in clusters], w, s.fusion).reshape(-1)
            fusions[part] = PartFusion(
                part,
                ranking.candidates,
                tuple(FusedSupport(h.entry, h.view, h.score, float(x), ev) for h, x, ev in zip(hits, w, evidence)),
                s.fusion,
                s.rerank if reranked is not None else None,
                tuple(reranked or ()),
                skipped,
            )
        fg = tgt.foreground_pixels()
        t0 = time.perf_counter()
        presence = self.presence(target, masks, cscores, fused_ev, fg, s)
        if not s.keep_absent:
            for p in parts:
                if presence[p]["rule"] == "memory" and not presence[p]["present"] and masks[p].any():
                    masks[p] = np.zeros_like(masks[p])
        for p in parts:
            presence[p]["kept"] = bool(s.keep_absent and presence[p]["rule"] == "memory" and not presence[p]["present"])
        secs["presence"] = time.perf_counter() - t0
        secs["transfer_total"] = time.perf_counter() - t_all
        prov: dict[str, Any] = {**self.model.provenance(), "target_foreground": tgt.foreground_source}
        out = MemoryTransfer(
            TransferResult(masks, scores, cscores, {}, fg, bg, secs, prov, presence),
            fusions,
            s,
            self.state.provenance(),
        )
        prov["memory"] = out.to_dict()
        return out

    def presence(
        self,
        target: MemoryTarget,
        masks: Mapping[str, np.ndarray],
        cluster_scores: Mapping[str, np.ndarray],
        evidence: Mapping[str, Sequence[Mapping[str, float]]],
        foreground: np.ndarray,
        settings: MemorySettings | None = None,
    ) -> dict[str, dict[str, Any]]:
        """Whether each part is on the target: the backbone's presence rule fitted with these
        memory ``settings`` (:func:`~affcorrs.memory.presence.rule_for`) on the memory's evidence
        (:func:`~affcorrs.memory.presence.presence_features`), or, for a backbone without one,
        the pipeline's rule (:func:`affcorrs.scoring.part_presence`).

        A part whose fused mask is empty is absent whatever the rule says.

        Args:
            masks: part -> ``(H, W)`` bool fused mask;
            cluster_scores: part -> ``(K_T,)`` fused cluster scores; evidence: part -> the
            fused supports' transfer evidence; foreground: ``(H, W)`` bool target foreground;
            settings: the transfer's memory settings (default: the memory's own).

        Returns:
            part -> :func:`~affcorrs.scoring.part_presence`'s record with ``rule`` (``memory``
            or ``score``), and for ``memory`` the ``probability``, ``threshold`` and
            ``evidence``.
        """
        bg = self.model.config.resolved_background_energy
        rule = rule_for(self.model.backbone_name, (settings or self.settings).protocol_name())
        sims = self._matrix @ target.descriptor if len(self._views) else np.zeros(0, np.float32)
        order = np.argsort(-sims, kind="stable")
        fg_px = int(np.count_nonzero(foreground))
        out: dict[str, dict[str, Any]] = {}
        for p, mask in masks.items():
            rec: dict[str, Any] = part_presence(cluster_scores[p], bg, mask)
            if sims.size == 0:
                out[p] = {**rec, "rule": "score"}
                continue
            k = min(DEFAULT_K if rule is None else rule.k, sims.size)
            near = [self._views[i] for i in order[:k]]
            vote = sum(1 for v in near if not v.negative and p in v.parts) / k
            cand = self._candidates(p)
            best_part = float(sims[cand].max()) if cand.size else float(sims.min())
            ev = presence_features(
                vote,
                best_part,
                float(sims[order[0]]),
                float(np.max(cluster_scores[p])) if np.size(cluster_scores[p]) else 0.0,
                bg,
                int(np.count_nonzero(mask)),
                fg_px,
                evidence[p],
            )
            if rule is None:
                out[p] = {**rec, "rule": "score", "evidence": {k2: round(v, 6) for k2, v in ev.items()}}
                continue
            ok, prob = rule.decide(ev)
            reason = (
                rec["reason"]
                if ok
                else f"the memory's evidence says absent (probability {prob:.2f} < {rule.threshold:.2f})"
            )
            ok = ok and bool(rec["present"])
            out[p] = {
                **rec,
                "present": bool(ok),
                "reason": reason,
                "rule": "memory",
                "probability": round(prob, 6),
                "threshold": round(rule.threshold, 6),
                "evidence": {k2: round(v, 6) for k2, v in ev.items()},
            }
        return out


def retrieve(
    library: Library | Memory,
    model: AffCorrs,
    target: ImageSource | MemoryTarget,
    part: str,
    k: int = 3,
    depth: DepthSource | None = None,
    target_mask: MaskLike | None = None,
) -> Ranking:
    """Rank the library's entries having ``part`` by the cosine similarity of their views'
    global descriptors to the target's (:class:`Memory` does the work; pass a Memory to reuse
    its descriptors across calls).

    Args:
        library: a :class:`~affcorrs.library.Library` or a :class:`Memory` of ``model``.
        target: an image (path, PIL, ``(H, W, 3)`` uint8) or a :class:`MemoryTarget`.
        part: the part the supports must have.
        k: how many views to return (clamped to the candidates, with a warning).

    Returns:
        :class:`Ranking`, best first, with the scores.
    """
    mem = library if isinstance(library, Memory) else Memory(library, model)
    if mem.model is not model:
        raise InputError("the Memory was built for another model", "pass the library itself, or a Memory of this model")
    tgt = target if isinstance(target, MemoryTarget) else mem.prepare_target(target, target_mask, depth)
    return mem.retrieve(tgt, part, k)
