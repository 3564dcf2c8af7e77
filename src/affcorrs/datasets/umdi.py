"""The UMD_i one-shot affordance benchmark: samples, affordance presence and pairs.

Layout (``UMD_i/dataset/<class>_<NN>/``), one folder per object, each holding exactly
one of each of::

    *_rgb.jpg          H x W RGB image
    *_mask.jpg         H x W object mask (JPEG, thresholded at 128)
    *_depth.png        H x W 16-bit depth in millimetres
    *_label_rank.npy   H x W x 7 uint8; channel k is affordance AFFORDANCES[k],
                       and its ground truth is ``label_rank[..., k] == 1``

Pairs follow the dataset README: for each affordance, *intra*-class pairs are all
ordered pairs of distinct objects of the same class that both have the affordance,
*inter*-class pairs all ordered pairs of objects of different classes that both
have it.  An object "has" an affordance when its ground-truth mask for it is
non-empty (decided per object, from the label files).
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from affcorrs.errors import DatasetError, InputError
from affcorrs.inputs import load_depth

__all__ = [
    "AFFORDANCES",
    "ENV_VAR",
    "MEMORY_SPLITS",
    "SPLITS",
    "Pair",
    "Sample",
    "affordance_presence",
    "default_data_root",
    "enumerate_pairs",
    "load_dataset",
    "memory_candidates",
    "support_records",
]

logger = logging.getLogger(__name__)

#: Affordances in label-channel order.
AFFORDANCES: tuple[str, ...] = (
    "grasp",
    "cut",
    "scoop",
    "contain",
    "pound",
    "support",
    "wrap-grasp",
)
#: Environment variable that overrides the data root.
ENV_VAR = "AFFCORRS_UMDI"
#: Evaluation protocols understood by :func:`enumerate_pairs`.
SPLITS: tuple[str, ...] = ("intra", "inter")

_SUFFIXES: dict[str, str] = {
    "rgb": "_rgb.jpg",
    "mask": "_mask.jpg",
    "depth": "_depth.png",
    "labels": "_label_rank.npy",
}
_NAME_RE = re.compile(r"^(?P<cls>.+)_(?P<num>\d+)$")
_ROOT_HINT = f"pass --data DIR or set {ENV_VAR} to the UMD_i folder (or its dataset/ subfolder)"
_CACHE_FILE = "umdi_presence.json"
_CACHE_VERSION = 1
_IMAGE_HINT = "replace the file with a valid image"


def default_data_root() -> Path:
    """Where the UMD_i data is looked for when no root is given.

    Order: ``$AFFCORRS_UMDI`` if set (returned even if it does not exist, so a wrong
    value produces a clear error later); else ``../shared/data/UMD_i`` relative to
    the current directory if it exists; else the same path relative to the
    repository root (``<repo>/../shared/data/UMD_i``).

    Returns:
        The candidate root (a ``UMD_i`` folder or its ``dataset`` subfolder).
    """
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    cwd_candidate = Path.cwd() / ".." / "shared" / "data" / "UMD_i"
    if cwd_candidate.is_dir():
        return cwd_candidate.resolve()
    return (Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "UMD_i").resolve()


def _dataset_dir(root: Path, given: bool = True) -> Path:
    """Resolve ``root`` (``UMD_i`` or ``UMD_i/dataset``) to the folder of sample dirs; ``given``:
    it was passed in (else it is :func:`default_data_root`'s, which the message says)."""
    if not root.is_dir():
        origin = (
            ""
            if given
            else f" (from ${ENV_VAR})"
            if os.environ.get(ENV_VAR)
            else " (the default: ../shared/data/UMD_i beside the current folder or the checkout)"
        )
        raise DatasetError(f"UMD_i data root {str(root)!r}{origin} does not exist or is not a folder", _ROOT_HINT)
    sub = root / "dataset"
    return sub if sub.is_dir() else root


@dataclass(frozen=True)
class Sample:
    """One UMD_i object: its folder name, class and the paths of its four files.

    Attributes:
        name: folder name, e.g. ``"mug_03"``.
        cls: object class, the folder name minus its trailing ``_NN``, e.g. ``"mug"``.
        rgb: path of the ``*_rgb.jpg`` image.
        mask: path of the ``*_mask.jpg`` object mask.
        depth: path of the ``*_depth.png`` 16-bit depth map (millimetres).
        labels: path of the ``*_label_rank.npy`` affordance array.
    """

    name: str
    cls: str
    rgb: Path
    mask: Path
    depth: Path
    labels: Path

    @staticmethod
    def _read_image(path: Path, mode: str | None) -> np.ndarray:
        """Decode an image file (converted to ``mode`` unless ``None``) into an array."""
        try:
            with Image.open(path) as img:
                return np.asarray(img if mode is None else img.convert(mode))
        except (OSError, ValueError) as exc:
            raise DatasetError(f"cannot read image {str(path)!r}: {exc}", _IMAGE_HINT) from exc

    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the RGB image, read from its header only."""
        try:
            with Image.open(self.rgb) as img:
                w, h = img.size
        except (OSError, ValueError) as exc:
            raise DatasetError(f"cannot read image {str(self.rgb)!r}: {exc}", _IMAGE_HINT) from exc
        return h, w

    def load_rgb(self) -> np.ndarray:
        """The RGB image.

        Returns:
            ``H x W x 3`` uint8 array in RGB order.
        """
        return self._read_image(self.rgb, "RGB").astype(np.uint8, copy=False)

    def load_object_mask(self) -> np.ndarray:
        """The object mask (JPEG, so thresholded: grey level ``>= 128`` is object).

        Returns:
            ``H x W`` bool array.
        """
        grey = self._read_image(self.mask, "L")
        return grey >= 128

    def load_depth(self) -> np.ndarray:
        """The depth map in metres (the PNG stores millimetres; 0 means no reading).

        Returns:
            ``H x W`` float32 array.
        """
        try:
            return load_depth(self.depth, None, name=f"depth image of {self.name}")  # millimetres -> metres
        except InputError as exc:
            raise DatasetError(exc.message, exc.hint) from None

    def load_labels(self) -> np.ndarray:
        """The affordance label array, validated against the RGB image size.

        Returns:
            ``H x W x 7`` uint8 array; channel ``k`` is ``AFFORDANCES[k]``.

        Raises:
            DatasetError: the file is unreadable, not ``H x W x 7``, not integer, or its
                ``H x W`` differs from the RGB image's.
        """
        path = self.labels
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DatasetError(
                f"cannot read label file {str(path)!r}: {exc}",
                "replace it with a plain (non-pickled) H x W x 7 uint8 .npy array",
            ) from exc
        hint = f"the label file must be an H x W x {len(AFFORDANCES)} uint8 array matching the RGB image"
        if not isinstance(arr, np.ndarray) or arr.ndim != 3 or arr.shape[2] != len(AFFORDANCES):
            shape = getattr(arr, "shape", None)
            raise DatasetError(f"label file {str(path)!r} has shape {shape}, expected H x W x {len(AFFORDANCES)}", hint)
        if not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_):
            raise DatasetError(f"label file {str(path)!r} has dtype {arr.dtype}, expected uint8", hint)
        if arr.dtype != np.uint8:
            if arr.size and (arr.min() < 0 or arr.max() > 255):
                raise DatasetError(f"label file {str(path)!r} has values outside 0..255", hint)
            arr = arr.astype(np.uint8)
        hw = self.image_size()
        if arr.shape[:2] != hw:
            raise DatasetError(
                f"label file {str(path)!r} is {arr.shape[0]}x{arr.shape[1]} but the RGB image "
                f"{str(self.rgb)!r} is {hw[0]}x{hw[1]}",
                hint,
            )
        return arr

    def gt(self, aff: str, labels: np.ndarray | None = None) -> np.ndarray:
        """Ground-truth mask of one affordance.

        Args:
            aff: one of :data:`AFFORDANCES`.
            labels: the already loaded ``H x W x 7`` label array (loaded when omitted).

        Returns:
            ``H x W`` bool array, ``labels[..., k] == 1`` for ``k = AFFORDANCES.index(aff)``.

        Raises:
            ValueError: ``aff`` is not a known affordance.
        """
        k = _affordance_index(aff)
        lab = self.load_labels() if labels is None else labels
        return lab[..., k] == 1


def _affordance_index(aff: str) -> int:
    try:
        return AFFORDANCES.index(aff)
    except ValueError:
        raise ValueError(f"unknown affordance {aff!r}; expected one of {', '.join(AFFORDANCES)}") from None


def _find_one(folder: Path, suffix: str) -> Path:
    matches = sorted(p for p in folder.iterdir() if p.is_file() and p.name.endswith(suffix))
    if not matches:
        raise DatasetError(
            f"sample folder {str(folder)!r} has no '*{suffix}' file",
            f"every UMD_i sample folder needs one each of {', '.join('*' + s for s in _SUFFIXES.values())}",
        )
    if len(matches) > 1:
        raise DatasetError(
            f"sample folder {str(folder)!r} has {len(matches)} '*{suffix}' files: {', '.join(p.name for p in matches)}",
            "keep exactly one file of each kind per sample folder",
        )
    return matches[0]


def load_dataset(root: Path | str | None = None) -> list[Sample]:
    """List the UMD_i samples under ``root``.

    Args:
        root: the ``UMD_i`` folder or its ``dataset`` subfolder; defaults to
            :func:`default_data_root`.

    Returns:
        The samples, sorted by name.  Files are not opened.

    Raises:
        DatasetError: the root is missing, holds no sample folders, a folder name is
            not ``<class>_<NN>``, or a folder lacks (or duplicates) one of its files.
    """
    base = _dataset_dir(Path(root) if root is not None else default_data_root(), given=root is not None)
    samples: list[Sample] = []
    for folder in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith((".", "_"))):
        m = _NAME_RE.match(folder.name)
        if m is None:
            raise DatasetError(
                f"sample folder {str(folder)!r} is not named <class>_<NN>",
                "rename it (e.g. mug_03) or move it out of the dataset folder",
            )
        paths = {field: _find_one(folder, suffix) for field, suffix in _SUFFIXES.items()}
        samples.append(Sample(name=folder.name, cls=m.group("cls"), **paths))
    if not samples:
        raise DatasetError(f"no UMD_i sample folders found under {str(base)!r}", _ROOT_HINT)
    logger.debug("loaded %d UMD_i samples from %s", len(samples), base)
    return samples


def _presence_of(labels: np.ndarray) -> frozenset[str]:
    """Affordances with a non-empty GT in an ``H x W x 7`` label array."""
    present = (labels == 1).any(axis=(0, 1))  # (7,)
    return frozenset(AFFORDANCES[k] for k in np.flatnonzero(present))


def _cache_key(path: Path) -> str:
    try:
        st = path.stat()
    except OSError as exc:
        raise DatasetError(
            f"cannot read label file {str(path)!r}: {exc}", "restore the file or reload the dataset"
        ) from exc
    return f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"


def _read_cache(file: Path) -> dict[str, list[str]]:
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("version") != _CACHE_VERSION:
        return {}
    if not isinstance(data.get("entries"), dict):
        return {}
    known = set(AFFORDANCES)
    return {
        k: v
        for k, v in data["entries"].items()
        if isinstance(v, list) and all(isinstance(a, str) and a in known for a in v)
    }


def affordance_presence(samples: Iterable[Sample], cache_dir: Path | str | None = None) -> dict[str, frozenset[str]]:
    """Which affordances each sample has (non-empty ground truth).

    Args:
        samples: the samples to inspect; each label file is loaded at most once.
        cache_dir: optional folder for a small JSON cache (``umdi_presence.json``)
            keyed by each label file's resolved path, size and mtime; stale or
            unreadable entries are recomputed.  No cache when omitted.

    Returns:
        Sample name -> frozenset of affordance names.

    Raises:
        ValueError: two samples share a name.
        DatasetError: a label file is unreadable or malformed.
    """
    samples = list(samples)
    _check_unique(samples)
    cache_file = Path(cache_dir) / _CACHE_FILE if cache_dir is not None else None
    cached = _read_cache(cache_file) if cache_file is not None else {}
    entries: dict[str, list[str]] = {}
    out: dict[str, frozenset[str]] = {}
    for s in samples:
        key = _cache_key(s.labels) if cache_file is not None else ""
        if key in cached:
            affs = frozenset(cached[key])
        else:
            affs = _presence_of(s.load_labels())
        out[s.name] = affs
        if cache_file is not None:
            entries[key] = [a for a in AFFORDANCES if a in affs]
    if cache_file is not None and any(cached.get(k) != v for k, v in entries.items()):
        merged = {**cached, **entries}
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache_file.with_suffix(f".tmp{os.getpid()}")
            payload = {"version": _CACHE_VERSION, "entries": merged}
            tmp.write_text(json.dumps(payload, indent=0, sort_keys=True), encoding="utf-8")
            tmp.replace(cache_file)
        except OSError as exc:
            logger.warning("could not write presence cache %s: %s", cache_file, exc)
    return out


def _check_unique(samples: Sequence[Sample]) -> None:
    names = [s.name for s in samples]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate sample names: {', '.join(dup)}")


@dataclass(frozen=True)
class Pair:
    """One benchmark pair: transfer ``affordance`` from ``support`` onto ``target``."""

    support: Sample
    target: Sample
    affordance: str

    @property
    def key(self) -> tuple[str, str, str]:
        """``(support.name, target.name, affordance)``, a stable identifier."""
        return (self.support.name, self.target.name, self.affordance)


def enumerate_pairs(
    samples: Iterable[Sample],
    split: str,
    presence: Mapping[str, frozenset[str]] | None = None,
) -> list[Pair]:
    """All benchmark pairs of one protocol.

    ``intra``: every ordered pair of distinct objects of the same class that both
    have the affordance.  ``inter``: every ordered pair of objects of different
    classes that both have it.

    Args:
        samples: the dataset samples (names must be unique).
        split: ``"intra"`` or ``"inter"``.
        presence: sample name -> affordances present, as from
            :func:`affordance_presence` (computed when omitted).

    Returns:
        Pairs ordered by affordance (in :data:`AFFORDANCES` order), then support
        name, then target name.

    Raises:
        ValueError: unknown split, duplicate sample names, or ``presence`` lacks a sample.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    ordered = sorted(samples, key=lambda s: s.name)
    _check_unique(ordered)
    if presence is None:
        presence = affordance_presence(ordered)
    missing = [s.name for s in ordered if s.name not in presence]
    if missing:
        raise ValueError(f"presence has no entry for samples: {', '.join(missing)}")
    same_class = split == "intra"
    pairs: list[Pair] = []
    for aff in AFFORDANCES:
        having = [s for s in ordered if aff in presence[s.name]]
        for sup in having:
            for tgt in having:
                if sup.name != tgt.name and (sup.cls == tgt.cls) == same_class:
                    pairs.append(Pair(support=sup, target=tgt, affordance=aff))
    logger.debug("enumerated %d %s-class pairs", len(pairs), split)
    return pairs


#: The memory protocols (:mod:`affcorrs.eval.memory`): a target's memory is its inter- or
#: intra-class supports.
MEMORY_SPLITS: tuple[str, ...] = ("memory-inter", "memory-intra")


def memory_candidates(
    samples: Iterable[Sample],
    split: str,
    presence: Mapping[str, frozenset[str]] | None = None,
) -> dict[tuple[str, str], list[str]]:
    """The memory of each (target, affordance) of a memory protocol: the support names the
    paper's protocol pairs with that target (``memory-inter``: the objects of other classes
    having the affordance; ``memory-intra``: the other objects of its class having it), never
    the target itself.

    Returns:
        ``(target name, affordance) -> sorted support names``, for every target and affordance
        with at least one candidate.
    """
    if split not in MEMORY_SPLITS:
        raise ValueError(f"unknown memory split {split!r}; expected one of {', '.join(MEMORY_SPLITS)}")
    out: dict[tuple[str, str], list[str]] = {}
    for p in enumerate_pairs(samples, split.removeprefix("memory-"), presence):
        out.setdefault((p.target.name, p.affordance), []).append(p.support.name)
    return {k: sorted(v) for k, v in out.items()}


def support_records(
    samples: Iterable[Sample], presence: Mapping[str, frozenset[str]] | None = None
) -> Iterable[dict[str, object]]:
    """Each sample as a library support (the keyword arguments of
    :meth:`affcorrs.library.Library.add`): its image, depth, class and ground-truth affordance
    masks as parts; a sample without any affordance is skipped.  Lazy: one sample is decoded at
    a time."""
    samples = list(samples)
    if presence is None:
        presence = affordance_presence(samples)
    for s in samples:
        labels = s.load_labels()
        parts = {a: s.gt(a, labels) for a in AFFORDANCES if a in presence[s.name]}
        if parts:
            yield dict(
                name=s.name,
                image=s.load_rgb(),
                parts=parts,
                cls=s.cls,
                depth=s.load_depth(),
                notes="UMD_i (Hadjivelichkov et al. 2022): ground-truth affordance masks",
            )
