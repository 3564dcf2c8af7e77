"""The simulated affordance memory of ``--method affcorrs-memory``: a support library of
rendered tools, containers and negatives, never holding a trial's own objects.

Entries.  For every object kind (:data:`affcorrs.sim.objects.KINDS`) ``per_kind`` objects
(default :data:`MEMORY_PER_KIND`): tools with their ``handle`` as the part ``grasp``,
containers with their ``inside`` as the part ``contain`` (the part names the simulator's
supports use), and the distractor kinds (box, ball, plate) as negative entries
(``Library.add(..., negative=True)``), each with its class (the kind) and its depth.  They
are rendered exactly as the simulator's two supports are (:func:`render_alone`: the trial
camera, the object alone on the support scene's plain table and light, cropped as
:func:`affcorrs.scenes.transfer_scene` crops objects, the part mask the segmentation of
its link).

The disjointness rule.  Entry ``j`` of kind ``k`` is drawn from its own generator
``SeedSequence([MEMORY_SEED, KINDS.index(k), j, 0, 1])``: five words, while every trial's
scene comes from a four-word key ``[seed, skill, setting, trial]``
(:func:`affcorrs.sim.worlds.scene_rng`) and the supports from ``[20220901, skill]``, so no
trial (of any seed) draws from a memory object's stream; sizes and colours are continuous
draws, so an equal object would need an identical draw.  On top of that,
:meth:`SimMemory.for_scene` drops from the memory, per trial, every entry equal
(:func:`same_object`: same kind and parameters) to an object of the trial's scene, and the
trial records what it dropped (always nothing so far; ``tests/sim/test_sim_memory.py`` checks
the scenes of seeds 0, 1, 2, 7 and 13).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..library.store import Library
from ..memory import Memory, MemorySettings
from ..pipeline import AffCorrs
from ..scenes import SceneConfig, crop_box, decision_model
from .camera import Render, SimCamera
from .objects import AFFORDANCE_PART, CONTAINERS, DISTRACTORS, KINDS, TOOLS, ObjectSpec, sample_object
from .worlds import Placed, SceneSpec, SimWorld, support_scene

__all__ = [
    "MEMORY_PER_KIND",
    "MEMORY_SEED",
    "MemoryObject",
    "SimMemory",
    "build_library",
    "excluded_entries",
    "memory_objects",
    "memory_scene",
    "render_alone",
    "same_object",
]

#: The reserved root of the memory objects' generators (see the module docstring).
MEMORY_SEED = 20230901
#: Objects of each kind in the memory (``affcorrs sim ... --memory-per-kind``).
MEMORY_PER_KIND = 2


@dataclass(frozen=True)
class MemoryObject:
    """One memory entry: ``name``, ``kind``, its ``index`` within the kind, its ``spec``, the
    ``yaw`` it is rendered at, and its part (``grasp`` / ``contain``; None = a negative)."""

    name: str
    kind: str
    index: int
    spec: ObjectSpec
    yaw: float
    part: str | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "part": self.part,
            "negative": self.part is None,
            "yaw": round(self.yaw, 4),
            "params": self.spec.to_dict()["params"],
        }


def _part_of(kind: str) -> str | None:
    if kind in TOOLS:
        return "grasp"
    if kind in CONTAINERS:
        return "contain"
    assert kind in DISTRACTORS, kind
    return None


def memory_objects(per_kind: int = MEMORY_PER_KIND, kinds: Sequence[str] = KINDS) -> list[MemoryObject]:
    """The memory's objects: ``per_kind`` of every kind, each from its reserved generator."""
    if per_kind < 1:
        raise ValueError(f"per_kind must be at least 1, got {per_kind}")
    out = []
    for kind in kinds:
        for j in range(per_kind):
            rng = np.random.default_rng(np.random.SeedSequence([MEMORY_SEED, KINDS.index(kind), j, 0, 1]))
            spec = sample_object(kind, rng)
            yaw = float(rng.uniform(-math.pi, math.pi))
            out.append(MemoryObject(f"sim_{kind}_{j:02d}", kind, j, spec, yaw, _part_of(kind)))
    return out


def same_object(a: ObjectSpec, b: ObjectSpec) -> bool:
    """Whether two object specs are the same object: same kind and parameters exactly, or the
    same as recorded (parameters and colours rounded as in the trial records; the parameters
    alone, rounded, would make two balls of one radius in 0.1 mm the same object)."""
    if a.kind != b.kind:
        return False
    da, db = a.to_dict(), b.to_dict()
    return a.params == b.params or (da["params"] == db["params"] and da["colours"] == db["colours"])


def excluded_entries(objects: Iterable[MemoryObject], specs: Iterable[ObjectSpec]) -> list[str]:
    """Names of the memory entries equal (:func:`same_object`) to one of ``specs``."""
    specs = list(specs)
    return [o.name for o in objects if any(same_object(o.spec, s) for s in specs)]


def memory_scene(obj: MemoryObject) -> SceneSpec:
    """The scene an entry is rendered in: the support scene's table, texture, light and place,
    with the entry's object at its yaw."""
    base = support_scene("grasp")
    return SceneSpec(
        "memory",
        "support",
        [MEMORY_SEED, KINDS.index(obj.kind), obj.index, 0, 1],
        [Placed(obj.spec, base.objects[0].xy, obj.yaw, "target")],
        base.table_rgb,
        base.table_texture_seed,
        None,
        base.light,
    )


def render_alone(
    world: SimWorld, camera: SimCamera, scene: SceneSpec, part: str | None
) -> tuple[Render, np.ndarray, tuple[int, int, int, int]]:
    """A one-object scene rendered as the simulator's supports are: the render, the mask of the
    object's link ``part`` (None: the whole object) and the crop box of the object
    (:func:`affcorrs.scenes.crop_box` with the default crop margin)."""
    world.reset(scene)
    r = camera.render(world.cid, scene.light)
    obj = world.objects[0]
    whole = r.mask(obj.body)
    mask = whole if part is None else r.mask(obj.body, obj.link_of(part))
    rows, cols = np.nonzero(whole)
    box = crop_box((rows.min(), cols.min(), rows.max() + 1, cols.max() + 1), whole.shape, SceneConfig().crop_margin)
    return r, mask, box


def build_library(
    world: SimWorld, camera: SimCamera, root: str | Path, objects: Sequence[MemoryObject]
) -> tuple[Library, dict[str, str]]:
    """Render ``objects`` and add them to the library at ``root`` (replacing entries of the same
    name; the feature cache stays valid where the pixels are the same).

    Returns:
        The library and, per entry, the sha256 of its image.
    """
    lib = Library(root)
    shas = {}
    for o in objects:
        part_link = None if o.part is None else AFFORDANCE_PART[o.part]
        r, mask, (r0, c0, r1, c1) = render_alone(world, camera, memory_scene(o), part_link)
        img = np.ascontiguousarray(r.rgb[r0:r1, c0:c1])
        depth = np.ascontiguousarray(r.depth[r0:r1, c0:c1]).astype(np.float32)
        if o.part is None:
            e = lib.add(o.name, img, negative=True, cls=o.kind, depth=depth, replace=True)
        else:
            e = lib.add(o.name, img, {o.part: mask[r0:r1, c0:c1]}, cls=o.kind, depth=depth, replace=True)
        shas[o.name] = e.image_sha256
    return lib, shas


@dataclass
class SimMemory:
    """The memory of a simulation run: the library, the :class:`~affcorrs.memory.Memory` of the
    model, the decision model's (None when the model itself decides), the entries' objects and
    the scene step's settings (default :meth:`~affcorrs.memory.MemorySettings.scene`)."""

    library: Library
    memory: Memory
    decision: Memory | None
    objects: list[MemoryObject]
    settings: MemorySettings
    image_sha256: dict[str, str] = field(default_factory=dict)
    _tmp: Any = None

    @classmethod
    def build(
        cls,
        world: SimWorld,
        camera: SimCamera,
        model: AffCorrs,
        root: str | Path | None = None,
        per_kind: int = MEMORY_PER_KIND,
        settings: MemorySettings | None = None,
    ) -> SimMemory:
        """Render the entries into the library at ``root`` (None: a temporary folder, removed by
        :meth:`close`) and describe them with ``model`` (features cached in ``root/cache``)."""
        opts = settings or MemorySettings.scene()
        tmp = None
        if root is None:
            tmp = tempfile.TemporaryDirectory(prefix="affcorrs-sim-memory-")
            root = tmp.name
        objs = memory_objects(per_kind)
        lib, shas = build_library(world, camera, root, objs)
        names = {o.name for o in objs}
        if set(lib.names()) != names:  # a reused folder holding other entries: keep only ours
            for n in set(lib.names()) - names:
                lib.remove(n)
        mem = Memory(lib, model, opts)
        dmodel = decision_model(model)
        dmem = None if dmodel is model else mem.derived(dmodel)
        return cls(lib, mem, dmem, objs, opts, shas, tmp)

    def for_scene(self, specs: Iterable[ObjectSpec]) -> tuple[Memory, Memory | None, list[str]]:
        """The memories a trial uses: without any entry equal to one of the scene's objects
        (:func:`excluded_entries`), and the names dropped."""
        drop = set(excluded_entries(self.objects, specs))
        if not drop:
            return self.memory, self.decision, []

        def keep(name: str, _cls: str | None) -> bool:
            return name not in drop

        dmem = None if self.decision is None else self.decision.derived(keep=keep)
        return self.memory.derived(keep=keep), dmem, sorted(drop)

    def info(self) -> dict[str, Any]:
        """What the run's provenance records about the memory."""
        return {
            **self.settings.to_dict(),
            "library": str(self.library.root),
            "entries": len(self.objects),
            "per_kind": len(self.objects) // len(KINDS),
            "positives": sum(o.part is not None for o in self.objects),
            "negatives": sum(o.part is None for o in self.objects),
            "seed_rule": f"entry j of kind k from SeedSequence([{MEMORY_SEED}, KINDS.index(k), j, 0, 1]); "
            "entries equal to a trial's object are dropped for that trial",
            "objects": [o.to_dict() for o in self.objects],
        }

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
