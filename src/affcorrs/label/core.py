"""Label one image against prepared library supports: the rows every engine writes.

Both engines (:mod:`affcorrs.label.local`, :mod:`affcorrs.label.ray_engine`) hold one
:class:`Labeller` per worker (the model and the prepared supports, built once) and call
:meth:`Labeller.label` per image, so their tables are equal row for row.

Per image: the image is read (:func:`affcorrs.inputs.load_image`, regular files only, within
``read_timeout`` seconds: a FIFO, device or socket, or a file on a hung mount, becomes error
rows at once or after ``read_timeout`` instead of stalling the run) and prepared as a target
once (backbone pass, foreground, clustering), then every support is transferred to it
(``AffCorrs.transfer`` with the prepared :class:`~affcorrs.pipeline.Target`), giving one
row per (support, part):

* ``rle``: the part's mask (COCO RLE, :func:`affcorrs.rle.encode`, as JSON);
* ``score``: :func:`part_score`, the mean of the part's score map over its mask;
* ``fraction``: mask pixels / image pixels;
* ``present``: whether the part was found (the result's ``presence``);
* with ``--camera`` (:class:`LabelSkills`: the corpus' camera, each image's depth beside it),
  ``skill`` (the part's skill, :func:`affcorrs.skillnames.bind`), ``skill_output`` (the skill's
  ``to_dict()`` as JSON, its 6-DoF ``pose`` included: the one shape ``affcorrs skill`` and the
  service write) and ``skill_error`` (why a bound, found part has no output).

With ``--support auto`` (:class:`LabelMemory`) the worker holds a
:class:`~affcorrs.memory.Memory` of the library instead of prepared supports (built once per
worker, with the model): per image the target is prepared once with it, each part's top-K
supports are retrieved and their score maps fused (:meth:`Memory.transfer`), giving one row
per part with the support ``auto`` and, in ``supports``, the supports used (JSON: support,
view, retrieval score, fusion weight).

An image that cannot be read or prepared gives error rows for every (support, part);
a support that fails on an image gives error rows for its parts. Images may be ``s3://`` URLs
(read through :func:`affcorrs.label.storage.load_image`: the same size cap and decoder as a
file). Nothing raises, but for two things: object storage failing (a
:class:`~affcorrs.errors.StorageError`: the store, not the image, is at fault, so the run
stops, resumably), and the library changing under the run. A Labeller works on one state of the library (the
supports it prepared, or its Memory): it checks the library's generation before and after
each image and raises :class:`~affcorrs.errors.LibraryChanged` when it moved (so an image
labelled while the library changed gives no rows at all), as it does when a support's file is
read after the support was removed or replaced; the driver then stops the run, resumably.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..camera import Camera
from ..config import Config
from ..errors import AffCorrsError, InputError, LibraryChanged, StorageError, WorkerSetupError
from ..library import Library, prepare_library_support
from ..library.store import LibraryState, SupportEntry
from ..memory import AUTO, MEMORY_VERSION, Memory, MemorySettings
from ..outputs import to_jsonable
from ..pipeline import AffCorrs
from ..records import Support
from ..rle import encode
from ..skillnames import bind
from ..skills.registry import run_skill
from .storage import Store, load_depth, load_image, open_library
from .table import Row, run_key, support_fingerprint, write_mask_pngs

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_READ_TIMEOUT",
    "Labeller",
    "LabelMemory",
    "LabelSkills",
    "WorkerSetupError",
    "WorkerSpec",
    "error_kind",
    "error_rows",
    "error_text",
    "kind_error",
    "part_rows",
    "part_score",
    "part_skills",
]


#: seconds an image's bytes may take to read (``affcorrs label --read-timeout``)
DEFAULT_READ_TIMEOUT: float = 30.0


@dataclass(frozen=True)
class LabelMemory:
    """``--support auto``: how each image's parts come from the library as a memory (picklable).

    Attributes:
        parts: the parts to look for, in row order.
        settings: the memory's :class:`~affcorrs.memory.MemorySettings` (validated on creation).
    """

    parts: tuple[str, ...]
    settings: MemorySettings = field(default_factory=MemorySettings)

    def key(self) -> dict[str, Any]:
        """The run key's ``memory`` (:func:`affcorrs.label.table.run_key`): what the rows of a part
        depend on besides the model and the library: the settings. The parts are not in it: each
        part's rows depend on that part only, so a rerun may ask for more parts. The library's
        state is not in it either: rows are valid for the state's digest recorded with them
        (:func:`state_fingerprints`), and rows of another state are labelled again."""
        s = self.settings
        key = {
            "version": MEMORY_VERSION,
            "top_k": s.top_k,
            "fusion": s.fusion,
            "views": list(s.view_set),
        }
        if s.reranks:  # (a run key made before re-ranking existed stays the same)
            key["rerank"] = {"rule": s.rerank, "n": s.rerank_n}
        if s.descriptor != "pooled":  # (as for the descriptor)
            key["descriptor"] = s.descriptor
        return key


@dataclass(frozen=True)
class LabelSkills:
    """``--camera``: the skills of each labelled part from the image's depth (picklable).

    Attributes:
        camera: the corpus' camera (intrinsics, ``depth_scale``, optional camera-to-world pose:
            the poses' ``frame_id`` is ``world`` with one, else the optical frame).
        depth_suffix: an image ``NAME.EXT``'s depth is ``NAME`` + this (a 16-bit PNG in units
            of ``depth_scale``, or float metres as ``.npy`` / TIFF); files with it are not images.
    """

    camera: Camera
    depth_suffix: str = "_depth.png"

    def __post_init__(self) -> None:
        if not self.depth_suffix or "/" in self.depth_suffix or "\\" in self.depth_suffix:
            raise InputError(
                f"--depth-suffix {self.depth_suffix!r} is not a file-name ending",
                "give the ending that turns an image's name (without its extension) into its depth's, e.g. _depth.png",
            )

    def depth_of(self, image: str) -> str:
        """The depth file (or ``s3://`` object) of ``image``."""
        stem, _ = os.path.splitext(image)
        return stem + self.depth_suffix

    def key(self) -> dict[str, Any]:
        """The run key's ``skills``: what the skill columns depend on."""
        return {"camera": self.camera.to_dict(), "depth_suffix": self.depth_suffix}


@dataclass(frozen=True)
class WorkerSpec:
    """What a worker process or Ray actor needs to build its :class:`Labeller` (picklable).

    Attributes:
        backbone, weights, config, device: the model (``config`` the resolved Config,
            used exactly as it is).
        library: the library folder; supports: the support names to prepare.
        key: the run key (:func:`affcorrs.label.table.run_key`) the worker's model must
            reproduce (same weights, config and code as the driver's).
        threads: torch threads of the worker.
        masks_dir, image_root: where ``--png`` masks go (None: no PNGs).
        read_timeout: seconds an image's bytes may take to read before the image becomes
            error rows (``--read-timeout``; None waits for ever).
        memory: ``--support auto`` (then ``supports`` is ``("auto",)``): the worker builds a
            Memory of the library once.
        fingerprints: what the driver's rows depend on in its library state
            (:func:`state_fingerprints`): a worker whose state differs refuses to label
            (:class:`~affcorrs.errors.LibraryChanged`); None: not checked.
        store: how to reach object storage (``s3://`` images, library snapshot); it holds no key.
        skills: ``--camera``: each part's skill from the image's depth (None: no skill columns).
    """

    backbone: str
    weights: str | None
    config: Config
    device: str
    library: str
    supports: tuple[str, ...]
    key: dict[str, Any] = field(hash=False)
    threads: int = 1
    masks_dir: str | None = None
    image_root: str = ""
    read_timeout: float | None = DEFAULT_READ_TIMEOUT
    memory: LabelMemory | None = None
    fingerprints: dict[str, str] | None = field(default=None, hash=False)
    store: Store = field(default_factory=Store)
    skills: LabelSkills | None = None


#: the errors a worker passes to the driver by kind (the rest of its errors are set-up errors)
_KINDS: dict[str, type[AffCorrsError]] = {"changed": LibraryChanged, "storage": StorageError}


def error_kind(exc: AffCorrsError) -> str:
    """How a worker names ``exc`` to the driver: ``changed``, ``storage`` or ``setup``."""
    return next((k for k, cls in _KINDS.items() if isinstance(exc, cls)), "setup")


def kind_error(kind: str, message: str, hint: str | None) -> AffCorrsError:
    """The error of a worker's :func:`error_kind`, rebuilt in the driver."""
    return _KINDS.get(kind, WorkerSetupError)(message, hint)


def state_fingerprints(state: LibraryState, prepared: Mapping[str, SupportEntry], auto: bool) -> dict[str, str]:
    """Support -> the fingerprint of what its rows depend on in ``state``: a named support's
    files (:func:`affcorrs.label.table.support_fingerprint` of ``prepared[name]``) and, for
    ``auto``, the whole state (:meth:`LibraryState.digest`)."""
    out = {n: support_fingerprint(e) for n, e in prepared.items()}
    if auto:
        out[AUTO] = state.digest()
    return out


def part_score(mask: np.ndarray, scores: np.ndarray) -> float:
    """Confidence of a transferred part.

    Args:
        mask: ``(H, W)`` bool mask of the part.
        scores: ``(H, W)`` float score map S = V_QT * P_TQ of the part.

    Returns:
        The mean of ``scores`` over the mask's pixels (float64), 0.0 for an empty mask.
    """
    m = np.asarray(mask, dtype=bool)
    if m.shape != np.shape(scores):
        raise ValueError(f"mask {m.shape} and score map {np.shape(scores)} differ in shape")
    if not m.any():
        return 0.0
    return float(np.asarray(scores, dtype=np.float64)[m].mean())


def part_rows(
    image: str,
    support: str,
    masks: Mapping[str, np.ndarray],
    scores: Mapping[str, np.ndarray],
    present: Mapping[str, bool] | None = None,
    used: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
    skills: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[Row]:
    """The rows of one (image, support): one per part, in ``masks``' order.

    Args:
        image: the image's path; support: the support's name.
        masks: part -> ``(H, W)`` bool; scores: part -> ``(H, W)`` float score map.
        present: part -> whether it was found (default: True for every part).
        used: ``--support auto``: part -> the supports fused (``support``, ``view``, ``score``,
            ``weight``), stored as JSON in ``supports``; None: ``supports`` is null.
        skills: part -> its ``skill``, ``skill_output`` (dict, stored as JSON) and
            ``skill_error`` (:func:`part_skills`); None: the skill columns are null.
    """
    rows = []
    for part, m in masks.items():
        m = np.asarray(m, dtype=bool)
        rows.append(
            {
                "image": image,
                "support": support,
                "part": part,
                "rle": json.dumps(encode(m)),
                "score": part_score(m, scores[part]),
                "fraction": float(m.mean()),
                "error": None,
                "present": True if present is None else bool(present[part]),
                "supports": None if used is None else json.dumps([dict(u) for u in used[part]]),
                **_skill_columns(None if skills is None else skills.get(part)),
            }
        )
    return rows


def _skill_columns(got: Mapping[str, Any] | None) -> dict[str, Any]:
    got = got or {}
    out = got.get("skill_output")
    return {
        "skill": got.get("skill"),
        "skill_output": None if out is None else json.dumps(out, allow_nan=False),
        "skill_error": got.get("skill_error"),
    }


def part_skills(
    masks: Mapping[str, np.ndarray],
    present: Mapping[str, bool],
    depth_m: np.ndarray | None,
    camera: Camera,
    depth_error: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Each part's skill on one image, as ``affcorrs skill`` and the service run it.

    Args:
        masks: part -> ``(H, W)`` bool mask; present: part -> found.
        depth_m: ``(H, W)`` metres (0 invalid), or None when it could not be read
            (``depth_error`` says why).
        camera: the image's camera.

    Returns:
        part -> ``{"skill", "skill_output", "skill_error"}``: the bound skill (None for an
        unbound part, whose other two are None), its ``to_dict()`` when it ran, else why not
        (the part not found, no depth, the skill's own error).
    """
    out: dict[str, dict[str, Any]] = {}
    binding = bind(list(masks))
    for part in masks:
        skill = binding.get(part)
        got: dict[str, Any] = {"skill": skill, "skill_output": None, "skill_error": None}
        if not skill:
            pass
        elif not present[part] or not np.asarray(masks[part]).any():
            got["skill_error"] = "the part was not found"
        elif depth_m is None:
            got["skill_error"] = depth_error
        else:
            try:
                raw = run_skill(skill, masks[part], depth_m, camera, part=part).to_dict()
                got["skill_output"] = to_jsonable(raw)  # as the service's skill_output: strict JSON
            except AffCorrsError as exc:
                got["skill_error"] = exc.message
        out[part] = got
    return out


def error_rows(image: str, support: str, parts: Sequence[str], error: str) -> list[Row]:
    """One row per part with ``error`` set and no mask, score, fraction or presence."""
    return [
        {
            "image": image,
            "support": support,
            "part": p,
            "rle": None,
            "score": None,
            "fraction": None,
            "error": error,
            "present": None,
            "supports": None,
            **_skill_columns(None),
        }
        for p in parts
    ]


def error_text(exc: BaseException) -> str:
    """The ``error`` column for ``exc``: an AffCorrsError's message and fix, else its type and text."""
    if isinstance(exc, AffCorrsError):
        return f"{exc.message} (fix: {exc.hint})" if exc.hint else exc.message
    return f"{type(exc).__name__}: {exc}"


class _OnceFilter(logging.Filter):
    """Lets each distinct message through once (the pipeline's per-transfer warnings)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if msg in self.seen:
            return False
        self.seen.add(msg)
        return True


class Labeller:
    """A model and its prepared library supports (or a memory of the library), labelling one
    image at a time.

    Args:
        model: :class:`affcorrs.AffCorrs`.
        supports: support name -> ``(Support, SupportEntry)`` from
            :func:`affcorrs.library.prepare_library_support` with ``model``.
        masks_dir, image_root: write each labelled part as a PNG (see
            :func:`affcorrs.label.table.mask_png_path`); None: no PNGs.
        read_timeout: seconds to wait for an image's bytes (:func:`affcorrs.inputs.read_file`);
            an image not read by then gives error rows ("could not be read within T s"),
            and the read is left behind on a helper thread. None waits for ever.
        memory, settings: ``--support auto``: a :class:`~affcorrs.memory.Memory` of ``model``
            and how to use it; the labeller then has the one support ``auto`` (with
            ``settings.parts``) besides ``supports``.
        library, generation: the library the supports (or the memory) were taken from and the
            generation of that state: checked before and after each image (LibraryChanged when
            it moved); None: not checked.
        store: how to reach object storage for ``s3://`` images.
        skills: ``--camera``: run each found part's skill on the image's depth
            (:class:`LabelSkills`); None: the skill columns are null.
    """

    def __init__(
        self,
        model: AffCorrs,
        supports: Mapping[str, tuple[Support, SupportEntry]],
        masks_dir: str | None = None,
        image_root: str = "",
        read_timeout: float | None = DEFAULT_READ_TIMEOUT,
        memory: Memory | None = None,
        settings: LabelMemory | None = None,
        library: Library | None = None,
        generation: int | None = None,
        store: Store | None = None,
        skills: LabelSkills | None = None,
    ) -> None:
        if (memory is None) != (settings is None):
            raise ValueError("a memory needs its settings, and settings their memory")
        if memory is not None and memory.model is not model:
            raise ValueError("the memory was built for another model")
        self.model = model
        self.supports = {n: s for n, (s, _) in supports.items()}
        self.parts = {n: list(e.parts) for n, (_, e) in supports.items()}
        self.memory, self.settings = memory, settings
        if settings is not None:
            self.parts[AUTO] = list(settings.parts)
        self.masks_dir, self.image_root = masks_dir, image_root
        self.read_timeout = read_timeout
        self.library, self.generation = library, generation
        self.store = store or Store()
        self.skills = skills
        self._once = _OnceFilter()  # the pipeline's per-transfer warnings ("only the support has depth"), once

    @classmethod
    def from_spec(cls, spec: WorkerSpec) -> Labeller:
        """Build the model and prepare the supports in a worker.

        Raises:
            WorkerSetupError: the worker's model differs from the driver's (other weights,
                config or code on this machine), or a support cannot be prepared.
            LibraryChanged: the worker's library state differs from the driver's
                (``spec.fingerprints``), or changed while the worker set up.
        """
        torch.set_num_threads(max(1, spec.threads))
        where = "a worker"
        try:
            model = AffCorrs.from_pretrained(
                spec.backbone, weights=spec.weights, config=spec.config, device=spec.device, apply_calibration=False
            )
            key = run_key(model.provenance())
            # the model alone (the memory and the skills: spec.memory, spec.skills)
            want = {k: v for k, v in spec.key.items() if k not in ("memory", "skills")}
            diff = sorted(k for k in set(key) | set(want) if key.get(k) != want.get(k))
            if diff:
                shown = "; ".join(f"{k}: driver {want.get(k)!r}, worker {key.get(k)!r}" for k in diff)
                raise WorkerSetupError(
                    f"{where} built a model that differs from the driver's in {', '.join(diff)} ({shown[:400]})",
                    "install the same affcorrs, weights and packages on every machine",
                )
            lib = open_library(spec.library, spec.store)
            state = lib.state()
            memory = None
            if spec.memory is not None:
                memory = Memory(state, model, spec.memory.settings)
            supports = {n: prepare_library_support(lib, model, n, state=state) for n in spec.supports if n != AUTO}
            check_state(lib, state)
            if spec.fingerprints is not None:
                have = state_fingerprints(state, {n: e for n, (_, e) in supports.items()}, spec.memory is not None)
                diff = sorted(n for n in set(have) | set(spec.fingerprints) if have.get(n) != spec.fingerprints.get(n))
                if diff:
                    raise LibraryChanged(
                        f"a worker sees the library {lib.name!r} (generation {state.generation}) with other "
                        f"entries than the driver's, for {', '.join(diff)}",
                        "rerun the same command to resume once the library stays as it is; "
                        "on a cluster give every node the same library",
                    )
        except (WorkerSetupError, LibraryChanged, StorageError):
            raise
        except AffCorrsError as exc:
            raise WorkerSetupError(
                f"{where} could not set up: {exc.message}",
                exc.hint or "check the weights and the library on every machine",
            ) from None
        return cls(
            model,
            supports,
            spec.masks_dir,
            spec.image_root,
            spec.read_timeout,
            memory,
            spec.memory,
            library=lib,
            generation=state.generation,
            store=spec.store,
            skills=spec.skills,
        )

    def label(self, image: str, supports: Sequence[str] | None = None) -> list[Row]:
        """Label ``image`` against ``supports`` (default: all).

        Returns:
            One row per (support, part), in support then part order (errors as rows).
        """
        names = list(self.parts) if supports is None else list(supports)
        unknown = [n for n in names if n not in self.parts]
        if unknown:
            raise InputError(f"support(s) {unknown} were not prepared by this labeller", f"use {list(self.parts)}")
        logs = [logging.getLogger(n) for n in ("affcorrs.pipeline", "affcorrs.memory")]
        for lg in logs:  # "top-k 3 is more than the 2 views having 'grasp'" once, not per image
            lg.addFilter(self._once)
        try:
            self._check_library()
            rows = self._label(image, names)
            self._check_library()  # an image labelled while the library changed gives no rows
        finally:
            for lg in logs:
                lg.removeFilter(self._once)
        if self.masks_dir is not None:
            write_mask_pngs(Path(self.masks_dir), self.image_root, rows)
        return rows

    def _check_library(self) -> None:
        """LibraryChanged when the library's generation moved from this labeller's state."""
        if self.library is None or self.generation is None:
            return
        now = self.library.generation()
        if now != self.generation:
            raise LibraryChanged(
                f"library {self.library.name!r} changed during the run (generation {self.generation} -> {now})",
                "rerun the same command to resume with the new state",
            )

    def _label(self, image: str, names: list[str]) -> list[Row]:
        model = self.model
        named = [n for n in names if n != AUTO]
        try:
            rgb = load_image(
                image, self.store, name="image", max_pixels=model.config.max_pixels, read_timeout=self.read_timeout
            )
            kp = any(pq.keypoints is not None for n in named for pq in self.supports[n].parts.values())
            target = model.prepare_target(rgb, keypoints=kp) if named else None
            # the memory's target and its global descriptor (as `affcorrs transfer --support auto`)
            mt = self.memory.prepare_target(rgb) if self.memory is not None and AUTO in names else None
        except (LibraryChanged, StorageError):
            raise
        except Exception as exc:  # noqa: BLE001 - a bad image is a row, never the end of the run
            self._warn(image, None, exc)
            return [r for n in names for r in error_rows(image, n, self.parts[n], error_text(exc))]
        depth_m, depth_error = self._depth(image, rgb.shape[:2])
        rows: list[Row] = []
        for n in names:
            parts = self.parts[n]
            try:
                if n == AUTO:
                    assert self.memory is not None and self.settings is not None and mt is not None
                    out = self.memory.transfer(mt, parts, self.settings.settings)
                    res = out.result
                    used = {p: [f.to_dict() for f in out.supports(p)] for p in parts}
                else:
                    assert target is not None
                    res = model.transfer(self.supports[n], target)
                    used = None
                masks = {p: res.masks[p] for p in parts}
                present = {p: res.present(p) for p in parts}
                skills = None
                if self.skills is not None:
                    skills = part_skills(masks, present, depth_m, self.skills.camera, depth_error)
                rows.extend(part_rows(image, n, masks, res.scores, present, used, skills))
            except LibraryChanged:
                raise
            except Exception as exc:  # noqa: BLE001 - as above, for one support
                self._warn(image, n, exc)
                rows.extend(error_rows(image, n, parts, error_text(exc)))
        return rows

    def _depth(self, image: str, shape: tuple[int, int]) -> tuple[np.ndarray | None, str | None]:
        """``image``'s depth in metres and None, or None and why it cannot be used (no skills)."""
        if self.skills is None:
            return None, None
        src = self.skills.depth_of(image)
        try:
            depth = load_depth(
                src,
                self.store,
                shape,
                depth_scale=self.skills.camera.depth_scale,
                max_pixels=self.model.config.max_pixels,
                read_timeout=self.read_timeout,
            )
        except (LibraryChanged, StorageError):
            raise
        except AffCorrsError as exc:
            log.warning("depth of %s: %s", image, error_text(exc))
            return None, f"depth {src}: {error_text(exc)}"
        return depth, None

    @staticmethod
    def _warn(image: str, support: str | None, exc: BaseException) -> None:
        what = image if support is None else f"{image} with support {support!r}"
        log.warning(
            "failed: %s: %s",
            what,
            error_text(exc),
            exc_info=not isinstance(exc, AffCorrsError) and log.isEnabledFor(logging.DEBUG),
        )


def check_state(library: Library, state: LibraryState) -> None:
    """LibraryChanged when ``library`` moved on from ``state`` (a run's set-up took longer than
    the library stayed as it was)."""
    now = library.generation()
    if now != state.generation:
        raise LibraryChanged(
            f"library {state.name!r} changed while the run set up (generation {state.generation} -> {now})",
            "rerun the same command: it starts from the new state",
        )
