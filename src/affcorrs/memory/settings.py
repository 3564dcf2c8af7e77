"""Every option of the affordance memory, defined once: :class:`MemorySettings`.

Each field carries its default and its help text (``field(metadata={"help": ...})``); the
command line builds its options from them (:func:`affcorrs.cli.args.add_memory_args`), the
service its request fields' descriptions, the labeller, the simulator and the memory protocol
their records, and the docs renderer the names of the shipped defaults
(:meth:`MemorySettings.protocol_name`).  The allowed values are the constants below.

>>> MemorySettings()                  # --support auto: re-ranked by qt, top 2 entries fused by their mean
>>> MemorySettings.scene()            # the scene step: retrieval's order, top 3 weighted, as annotated
>>> MemorySettings(top_k=0)           # InputError: --top-k must be at least 1, got 0
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..errors import InputError

__all__ = [
    "AGREE_RULES",
    "CYCLE_RULES",
    "DESCRIPTORS",
    "FUSION_RULES",
    "MEMORY_VERSION",
    "MemorySettings",
    "PLACE_RULES",
    "RANK_SUM_RULES",
    "RERANK_RULES",
    "VIEWS",
    "VIEW_SETS",
    "setting_name",
]

#: Bumped when the global descriptor changes (stored descriptors are then recomputed).
MEMORY_VERSION = 1
#: The views of an entry: as annotated, and mirrored left-right.
VIEWS: tuple[str, ...] = ("original", "mirror")
#: The candidate view sets a user chooses among (``--views``).
VIEW_SETS: dict[str, tuple[str, ...]] = {"original": ("original",), "both": VIEWS}
#: The global descriptors retrieval compares: ``pooled``, the mean of the patch descriptors over
#: the object (every backbone, the default); ``cls``, a ViT's class token of the whole image (one
#: object per image only, so never the scene step, whose objects share an image).
DESCRIPTORS: tuple[str, ...] = ("pooled", "cls")
#: Score-map fusion rules (:func:`affcorrs.memory.rules.fuse_scores`).
FUSION_RULES: tuple[str, ...] = ("weighted", "mean", "max", "vote")
#: Re-ranking rules (:func:`affcorrs.memory.rules.rerank_score`): the score each of the top-N
#: retrieved views gets from its retrieval score ``sim`` and its transfer's evidence.
RERANK_RULES: tuple[str, ...] = (
    "sim",
    "cycle",
    "sim+cycle",
    "qt",
    "tr",
    "shape",
    "cycle+shape",
    "place",
    "agree",
    "qt+place",
    "qt+agree",
    "qt+agree+place",
)
#: The rules that read the cycle check (a second transfer per view; the others are free).
CYCLE_RULES: frozenset[str] = frozenset({"cycle", "sim+cycle", "cycle+shape"})
#: The rules that read where the part lies on its object (``place``: the support image prepared
#: as a target, :func:`affcorrs.memory.evidence.placement_evidence`).
PLACE_RULES: frozenset[str] = frozenset({"place", "qt+place", "qt+agree+place"})
#: The rules that read how the re-ranked views agree with each other (``agree``:
#: :func:`affcorrs.memory.rules.agreement`, over the views re-ranked together).
AGREE_RULES: frozenset[str] = frozenset({"agree", "qt+agree", "qt+agree+place"})
#: The rules that add their terms' ranks among the views re-ranked together (each term's rank
#: scaled to [0, 1], ties averaged), so that terms on different scales weigh alike.
RANK_SUM_RULES: dict[str, tuple[str, ...]] = {
    "qt+place": ("qt", "place"),
    "qt+agree": ("qt", "agree"),
    "qt+agree+place": ("qt", "agree", "place"),
}


def _count(flag: str, help: str, example: int, metavar: str = "K", label: str | None = None, **extra: Any) -> Any:
    """A positive integer option: its flag, help, the example its error suggests."""
    return {"help": help, "flag": flag, "example": example, "metavar": metavar, "label": label or flag, **extra}


def _choice(flag: str, help: str, choices: tuple[str, ...], label: str, **extra: Any) -> Any:
    return {"help": help, "flag": flag, "choices": choices, "label": label, **extra}


@dataclass(frozen=True)
class MemorySettings:
    """How the memory chooses and fuses a target's supports (frozen; validated on creation).

    The defaults are those of ``--support auto`` (the re-ranking setting with the best mean of
    UMD_i's two memory protocols, in-sample: docs/memory.md reports the held-out figures beside
    them); :meth:`scene` gives the scene step's.  ``views`` and ``descriptor`` are fixed when a
    :class:`~affcorrs.memory.Memory` is built (they choose its descriptors); the others may
    change per transfer.  ``vote_k`` is read by the scene step only.

    Raises:
        InputError: a count below 1 or not an integer, or a value outside its choices (the
        message names the option and the fix).
    """

    top_k: int = field(
        default=2,
        metadata=_count(
            "--top-k",
            "fuse the K best supports of each part, after re-ranking (more than the candidates is clamped "
            "with a warning)",
            3,
        ),
    )
    fusion: str = field(
        default="mean",
        metadata=_choice("--fusion", "how the K score maps are fused (docs/memory.md)", FUSION_RULES, "fusion rule"),
    )
    views: str = field(
        default="both",
        metadata=_choice(
            "--views",
            "candidate views of each support: as annotated (original), or with their mirror images (both)",
            tuple(VIEW_SETS),
            "view set (--views)",
        ),
    )
    rerank: str = field(
        default="qt",
        metadata=_choice(
            "--rerank",
            "order the --rerank-n best-retrieved views by their own transfer's evidence before the first K "
            f"are fused: {', '.join(RERANK_RULES)} (sim: retrieval's order; docs/memory.md)",
            RERANK_RULES,
            "re-ranking rule",
            metavar="RULE",
        ),
    )
    rerank_n: int = field(
        default=10,
        metadata=_count(
            "--rerank-n",
            "how many retrieved views --rerank orders (clamped to the candidates)",
            10,
            metavar="N",
            label="the re-ranking depth",
        ),
    )
    views_per_entry: int = field(
        default=1,
        metadata=_count(
            "--views-per-entry",
            "fuse at most N views of one library entry (1: the K fused supports are K entries, never an entry "
            "with its own mirror; 2: an entry's two views may both be fused)",
            1,
            metavar="N",
            label="the views per entry",
        ),
    )
    descriptor: str = field(
        default="pooled",
        metadata=_choice(
            "--descriptor",
            "the global descriptor retrieval compares: pooled (the mean of the object's patch descriptors) "
            "or cls (a ViT's class token of the whole image: single-object images only, never scenes)",
            DESCRIPTORS,
            "memory descriptor",
            cli=False,
        ),
    )
    keep_absent: bool = field(
        default=False,
        metadata={
            "help": "keep the masks of parts the memory judges absent (flagged 'kept' in their presence); by "
            "default an absent part's mask is empty",
            "flag": "--keep-absent",
            "label": "--keep-absent",
            "bool": True,
        },
    )
    vote_k: int = field(
        default=5,
        metadata=_count(
            "--vote-k",
            "the memory's nearest views (negatives included) that vote on each object of a scene (the memory "
            "object rules)",
            5,
            scene=True,
        ),
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            md = f.metadata
            if md.get("bool"):
                if not isinstance(v, bool):
                    raise InputError(f"{md['label']} must be true or false, got {v!r}", f"use {md['flag']} or drop it")
            elif "choices" in md:
                if not isinstance(v, str) or v not in md["choices"]:
                    raise InputError(f"unknown {md['label']} {v!r}", f"choose one of {list(md['choices'])}")
            elif isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(
                    f"{md['label']} must be at least 1, got {v!r}", f"use e.g. {md['flag']} {md['example']}"
                )

    # ------------------------------------------------------------------ the two sets of defaults
    @classmethod
    def scene(cls) -> MemorySettings:
        """The scene step's defaults (``affcorrs skill --support auto``, the simulator's
        ``affcorrs-memory``): retrieval's order, top 3 fused by their retrieval scores, as
        annotated.  Re-ranking finds each support's best match of its part in *any* object,
        which is what a transfer to an object known to have the part wants and what deciding
        whether an object has it does not (docs/memory.md, docs/simulator.md)."""
        return cls(top_k=3, fusion="weighted", views="original", rerank="sim")

    # ------------------------------------------------------------------ reading
    @property
    def view_set(self) -> tuple[str, ...]:
        """The views of :attr:`views` (:data:`VIEW_SETS`)."""
        return VIEW_SETS[self.views]

    @property
    def per_entry(self) -> int:
        """The views of one entry a transfer may fuse: :attr:`views_per_entry`, at most the
        entry's views (so a count that cannot bite reads as the count of the views)."""
        return min(self.views_per_entry, len(self.view_set))

    @property
    def reranks(self) -> bool:
        """Whether :attr:`rerank` reorders the retrieved views (``sim`` keeps retrieval's order)."""
        return self.rerank != "sim"

    def replace(self, **changes: Any) -> MemorySettings:
        """A copy with ``changes`` (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Every option by its field name (what a run records of its memory)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], base: MemorySettings | None = None) -> MemorySettings:
        """``base`` (default: the defaults) with the options ``values`` gives; a None value keeps
        the base's (an option a request left out).

        Raises:
            InputError: an unknown option name, or an invalid value.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(f"unknown memory option(s) {unknown}", f"the options are {sorted(names)}")
        return dataclasses.replace(base or cls(), **{k: v for k, v in values.items() if v is not None})

    @classmethod
    def help(cls, name: str) -> str:
        """The help text of the option ``name``."""
        return str(_field(name).metadata["help"])

    @classmethod
    def default(cls, name: str) -> Any:
        """The default of the option ``name`` (of :class:`MemorySettings`, not :meth:`scene`)."""
        return _field(name).default

    def protocol_name(self) -> str:
        """This setting as the memory protocol names it in its results (:func:`setting_name`)."""
        return setting_name(
            self.top_k, self.fusion, self.views, self.rerank, self.rerank_n, self.descriptor, self.views_per_entry
        )


def _field(name: str) -> dataclasses.Field:
    for f in dataclasses.fields(MemorySettings):
        if f.name == name:
            return f
    raise KeyError(name)


def setting_name(
    top_k: int,
    fusion: str,
    views: str,
    rerank: str = "sim",
    rerank_n: int | str = 10,
    descriptor: str = "pooled",
    views_per_entry: int | None = None,
) -> str:
    """The memory protocol's name of a setting (its result files' keys): ``k=K,rule=R,views=V``
    in retrieval's order, ``rerank=RULE,n=N,k=K,views=V[,fuse=R]`` with re-ranking (``fuse``
    only when not ``mean``; ``n`` may be ``all``), ``,distinct`` after the views where at most
    one view per entry is fused and that changes what is fused (K > 1, both views; None: every
    view may be fused, as before the option; ``,per_entry=N`` for another cap that bites), ``,desc=D`` for another descriptor than
    ``pooled``."""
    desc = "" if descriptor == "pooled" else f",desc={descriptor}"
    capped = views_per_entry is not None and top_k > 1 and views_per_entry < len(VIEW_SETS[views])
    distinct = "" if not capped else ",distinct" if views_per_entry == 1 else f",per_entry={views_per_entry}"
    if rerank == "sim":
        return f"k={top_k},rule={fusion},views={views}{distinct}{desc}"
    fuse = "" if fusion == "mean" else f",fuse={fusion}"
    return f"rerank={rerank},n={rerank_n},k={top_k},views={views}{distinct}{fuse}{desc}"
