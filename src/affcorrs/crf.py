"""Post-processing of AffCorrs score maps into binary part masks (paper Section 3.1).

The paper feeds a 2-label dense CRF with the per-pixel score map ``S`` (= ``V_QT * P_TQ``
of the centroid each pixel belongs to) as the foreground "energy" and a constant
background "energy" ``b`` (the score threshold ``K_Q / (2 K_T)``).  We turn the two
energies into per-pixel label probabilities

    p_fg = S / (S + b),    p_bg = b / (S + b)        (S clipped to >= 0)

and use ``unary = -log(p)``.  Without pairwise terms the mean-field solution is just
``softmax(-unary) = p``, so ``argmax`` reduces exactly to ``S > b`` — the CRF-free
:func:`threshold_mask` mode.  The pairwise Gaussian (smoothness) and bilateral
(appearance) kernels then make the mask follow image edges and remove isolated pixels.

Label order in the CRF is ``[background, foreground]``; exact ties go to background,
matching the strict ``S > b``.

The pairwise kernels depend on the image and the kernel parameters only, and building
them (the permutohedral lattices) is about 40% of a CRF.  :func:`dense_crf` therefore keeps
the CRF object of each image it has seen, with its kernels, while that image array lives
(a byte-bounded LRU, ``$AFFCORRS_CRF_CACHE_MB``, default 768; 0 = off): the UMD_i
benchmark refines every target image once per pair, and a new score map only replaces the
unary term.  Mean-field inference starts from the unary term alone, so a cached object
gives bit-identical marginals (``tests/test_crf.py`` checks it).

pydensecrf's lattice is a hash table with linear probing, and its hash is linear in the
lattice key.  The smoothness kernel's keys depend on the image size alone, so at some
sizes (220 x 291 at ``sxy = 3``, about one in a few hundred) they pile into a few runs of
the table and building that kernel takes a hundred times longer.  :func:`lattice_probe_cost`
reproduces the keys and the table's probing from the size, and :func:`working_size` moves
such a size to the nearest one a pixel or two larger, where the CRF runs on the image and
scores extended by their edge values; the marginals are cut back to the image.  Every
other size is left as it is, so its masks are unchanged.
"""

from __future__ import annotations

import logging
import math
import os
import time
import weakref
from collections import OrderedDict
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from affcorrs.errors import CRFUnavailableError, InputError

logger = logging.getLogger(__name__)

__all__ = [
    "CRFParams",
    "CRFUnavailableError",
    "crf_available",
    "threshold_mask",
    "unary_energies",
    "background_everywhere",
    "dense_crf",
    "refine",
    "lattice_probe_cost",
    "probe_displacement",
    "working_size",
]

#: Probability floor, so that ``-log(p)`` stays finite where ``S == 0``.
_EPS = 1e-8

_CRF_HINT = "pip install pydensecrf2, or pass --no-crf / crf: false"


@dataclass(frozen=True)
class CRFParams:
    """The dense CRF's pairwise kernels and inference settings (Krähenbühl and Koltun 2011).

    The defaults are the DINO-era values of the paper's post-processing; a backbone's
    calibration may override them through the ``crf_*`` keys of
    :class:`affcorrs.config.Config` (:meth:`affcorrs.config.Config.crf_params`).
    """

    iterations: int = 10  # mean-field iterations (>= 0)
    gaussian_sxy: float = 3.0  # smoothness kernel: spatial std (px, > 0)
    gaussian_compat: float = 3.0  # smoothness kernel weight (>= 0; 0 = kernel left out)
    bilateral_sxy: float = 80.0  # appearance kernel: spatial std (px, > 0)
    bilateral_srgb: float = 13.0  # appearance kernel: colour std (0-255 units, > 0)
    bilateral_compat: float = 10.0  # appearance kernel weight (>= 0; 0 = kernel left out)
    max_side: int = 0  # > 0: run at this longer side, marginals upsampled; 0 = full size

    def __post_init__(self) -> None:
        if int(self.iterations) != self.iterations or self.iterations < 0:
            raise InputError(f"CRF iterations must be a non-negative integer, got {self.iterations}", "use e.g. 10")
        for label in ("gaussian_sxy", "gaussian_compat", "bilateral_sxy", "bilateral_srgb", "bilateral_compat"):
            v = float(getattr(self, label))
            if not math.isfinite(v) or v < 0 or (label.endswith(("sxy", "srgb")) and v == 0):
                raise InputError(
                    f"CRF parameter {label} = {v} is invalid", "standard deviations must be > 0 and weights >= 0"
                )
        if int(self.max_side) != self.max_side or self.max_side < 0:
            raise InputError(
                f"CRF max_side must be a non-negative integer, got {self.max_side}",
                "use 0 (full resolution) or a longer side in pixels",
            )

    def scaled(self, f: float) -> CRFParams:
        """The same CRF on an image resized by ``f`` (spatial stds scaled, floored at 0.5 px)."""
        return CRFParams(
            self.iterations,
            max(self.gaussian_sxy * f, 0.5),
            self.gaussian_compat,
            max(self.bilateral_sxy * f, 0.5),
            self.bilateral_srgb,
            self.bilateral_compat,
            0,
        )

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def crf_available() -> bool:
    """Whether :mod:`pydensecrf` (package ``pydensecrf2``) can be imported."""
    try:
        import pydensecrf.densecrf  # noqa: F401
    except Exception:  # ImportError, or a broken binary wheel (OSError / ValueError)
        return False
    return True


def _import_densecrf() -> Any:
    try:
        import pydensecrf.densecrf as dcrf
    except Exception as exc:
        raise CRFUnavailableError(
            f"dense CRF post-processing needs the 'pydensecrf' package, which cannot be imported ({exc})",
            _CRF_HINT,
        ) from None
    return dcrf


def _check_scores(scores: np.ndarray) -> np.ndarray:
    s = np.asarray(scores)
    if s.ndim != 2 or 0 in s.shape:
        raise InputError(
            f"score map has shape {s.shape}; expected H x W", "pass the per-pixel score map of the target image"
        )
    if not (np.issubdtype(s.dtype, np.floating) or np.issubdtype(s.dtype, np.integer)):
        raise InputError(f"score map has dtype {s.dtype}; expected float", "pass a float32 score map")
    if not np.all(np.isfinite(s)):
        raise InputError("score map contains NaN or inf", "check the scoring step")
    return s


def _check_background(background_energy: float) -> float:
    b = float(background_energy)
    if not math.isfinite(b) or b <= 0.0:
        raise InputError(
            f"background energy must be a finite positive number, got {b}",
            "use the paper's K_Q / (2 K_T), e.g. 0.05 for K_Q = K_T = 10",
        )
    return b


def _check_image(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(
            f"CRF image has shape {img.shape} and dtype {img.dtype}; expected H x W x 3 uint8",
            "pass the RGB target image as loaded by affcorrs.inputs.load_image",
        )
    if img.shape[:2] != shape:
        raise InputError(
            f"score map is {shape[1]}x{shape[0]} px but the CRF image is "
            f"{img.shape[1]}x{img.shape[0]} px (width x height)",
            "upsample the scores to the target image size before refining",
        )
    return img


def threshold_mask(scores: np.ndarray, background_energy: float) -> np.ndarray:
    """CRF-free mode: foreground wherever the score beats the background energy.

    Args:
        scores: ``H x W`` float score map ``S``.
        background_energy: constant background energy ``b > 0``.

    Returns:
        ``H x W`` bool, ``scores > background_energy``.
    """
    s = _check_scores(scores)
    b = _check_background(background_energy)
    return s > b


def unary_energies(scores: np.ndarray, background_energy: float) -> np.ndarray:
    """Unary energies ``-log p`` for labels ``[background, foreground]``.

    Args:
        scores: ``H x W`` score map ``S`` (negative values clipped to 0).
        background_energy: ``b > 0``.

    Returns:
        ``2 x (H*W)`` C-contiguous float32: row 0 ``-log(b / (S + b))``, row 1
        ``-log(S / (S + b))``, probabilities floored at ``1e-8``.
    """
    s = np.clip(_check_scores(scores).astype(np.float64), 0.0, None).ravel()
    b = _check_background(background_energy)
    denom = s + b
    p = np.stack([b / denom, s / denom])
    np.clip(p, _EPS, 1.0, out=p)
    return np.ascontiguousarray(-np.log(p), dtype=np.float32)


#: How far below the background energy every score must lie for :func:`background_everywhere`
#: (a relative margin: a unary gap of about 1e-3 nats, far above the float32 rounding of a step).
_NO_WIN_MARGIN = 1e-3


def background_everywhere(scores: np.ndarray, background_energy: float) -> bool:
    """Whether the dense CRF must give no pixel to the part: every score lies below the
    background energy (by a relative margin of :data:`_NO_WIN_MARGIN`).

    Then each pixel's unary favours the background, and a Potts mean-field step adds to each
    label only a non-negative, kernel-weighted sum of the current marginals of that label,
    so ``Q_bg > Q_fg`` holds after every step (each rounding in the filtering is monotone; the
    margin covers the exponential's): :func:`dense_crf` is then the empty mask without running.

    Args:
        scores: ``H x W`` score map at the CRF's resolution (checked).
        background_energy: ``b > 0`` (checked).
    """
    return bool(float(np.max(scores)) < background_energy * (1.0 - _NO_WIN_MARGIN))


def dense_crf(
    image: np.ndarray, scores: np.ndarray, background_energy: float, params: CRFParams = CRFParams()
) -> np.ndarray:
    """Refine a score map into a binary mask with a 2-label fully connected CRF.

    Uses :class:`pydensecrf.densecrf.DenseCRF2D` with Potts compatibilities.  A kernel whose
    ``compat`` is 0 is not added (it would contribute nothing), so with both compats 0 the
    result equals :func:`threshold_mask` exactly.  With ``params.max_side > 0`` and a longer
    image side above it, the CRF runs on the image and scores resized to that side (spatial
    stds scaled alike) and its foreground-minus-background marginal is upsampled bilinearly.
    A score map with no pixel that could win (:func:`background_everywhere`) is the empty
    mask at once, with no CRF built.

    Args:
        image: ``H x W x 3`` uint8 RGB target image (drives the bilateral kernel).
        scores: ``H x W`` float score map ``S`` (foreground energy).
        background_energy: constant background energy ``b > 0``.
        params: kernels and inference settings.

    Returns:
        ``H x W`` bool foreground mask.

    Raises:
        InputError: bad shapes / values.
        CRFUnavailableError: ``pydensecrf`` is not installed.
    """
    if not isinstance(params, CRFParams):
        raise TypeError(f"params must be a CRFParams, not {type(params).__name__}")
    s = _check_scores(scores)
    h, w = s.shape
    img = np.ascontiguousarray(_check_image(image, (h, w)))
    b = _check_background(background_energy)
    _import_densecrf()  # a missing library is reported whatever the scores
    if params.max_side and max(h, w) > params.max_side:
        return _dense_crf_downscaled(img, s, b, params, key=image)
    if background_everywhere(s, b):
        return np.zeros((h, w), dtype=bool)
    q = _marginals(img, s, b, params, key=image)
    mask = q[1] > q[0]
    ties = q[1] == q[0]
    if ties.any():  # float ties: decide as the threshold rule does (strict S > b)
        mask[ties] = (s > b)[ties]
    return mask


def _marginals(img: np.ndarray, s: np.ndarray, b: float, params: CRFParams, key: Any = None) -> np.ndarray:
    """``(2, h, w)`` float32 mean-field marginals ``[background, foreground]`` (arguments checked).

    ``key``: the caller's image array, whose CRF object (with its pairwise kernels) is
    cached while it lives (:class:`_KernelCache`); None = build a fresh one.  The CRF runs
    at :func:`working_size`, on the image and scores extended by their last row and column.
    """
    h, w = s.shape
    t0 = time.perf_counter()
    wh, ww = working_size(h, w, params)
    if (wh, ww) != (h, w):  # a size whose lattice builds slowly: run a little larger
        logger.debug("dense CRF: %dx%d builds a slow lattice, run at %dx%d", w, h, ww, wh)
        pad = ((0, wh - h), (0, ww - w))
        img = np.ascontiguousarray(np.pad(img, (*pad, (0, 0)), mode="edge"))
        s = np.pad(s, pad, mode="edge")
    crf = _KERNELS.get(key, img, params) if key is not None else None
    if crf is None:
        crf = _new_crf(img, params)
        if key is not None:
            _KERNELS.put(key, img, params, crf)
    crf.setUnaryEnergy(unary_energies(s, b))
    q = np.asarray(crf.inference(int(params.iterations)), dtype=np.float32).reshape(2, wh, ww)
    logger.debug("dense CRF on %dx%d, %d iterations: %.3f s", ww, wh, params.iterations, time.perf_counter() - t0)
    return q[:, :h, :w]


def _new_crf(img: np.ndarray, params: CRFParams) -> Any:
    """A 2-label ``DenseCRF2D`` over ``img`` with the pairwise kernels of ``params`` (no unary yet)."""
    dcrf = _import_densecrf()
    h, w = img.shape[:2]
    crf = dcrf.DenseCRF2D(w, h, 2)
    if params.gaussian_compat > 0:
        crf.addPairwiseGaussian(sxy=float(params.gaussian_sxy), compat=float(params.gaussian_compat))
    if params.bilateral_compat > 0:
        crf.addPairwiseBilateral(
            sxy=float(params.bilateral_sxy),
            srgb=float(params.bilateral_srgb),
            # pydensecrf takes a writable C-contiguous buffer; a read-only image (np.asarray of a
            # PIL image, cached features) is copied
            rgbim=np.require(img, np.uint8, ["C", "W"]),
            compat=float(params.bilateral_compat),
        )
    return crf


#: pydensecrf's lattice hash: ``r = (r + key[i]) * 1664525`` over the key, modulo 2**64
_LATTICE_HASH = np.uint64(1664525)
#: mean probes past its slot per lattice vertex above which a size is moved (a random hash
#: at the table's load gives under 1; the slow sizes give hundreds)
_PROBE_LIMIT = 16.0
#: pixels a working size may add to each side, tried in order of added area
_PAD_STEPS = 4
#: above this many pixels the size is kept unpredicted (the prediction's arrays grow with the
#: image; ``crf_max_side`` keeps the CRF's own size far below it by default)
_PREDICT_MAX_PIXELS = 4_000_000


@lru_cache(maxsize=256)
def lattice_probe_cost(h: int, w: int, sxy: float) -> float:
    """Mean linear-probing displacement per vertex of the smoothness kernel's lattice.

    Follows the permutohedral lattice of Adams et al. (2010) for the 2-D features
    ``(x / sxy, y / sxy)`` in float32 as pydensecrf's SSE build does: elevation, the nearest
    remainder-0 point, the simplex's rank and its three vertices; then hashes each distinct
    vertex into a table of ``2 h w`` slots (doubled while it would be half full) and measures,
    order-free, how far linear probing carries each one from its slot (a Lindley recursion
    over the slots, twice round for the wrap).

    Args:
        h, w: image size in pixels (> 0).
        sxy: the kernel's spatial standard deviation in pixels (> 0).

    Returns:
        The mean displacement in slots (0 = no collisions).
    """
    if h <= 0 or w <= 0 or not sxy > 0:
        raise InputError(f"lattice size {h}x{w} with sxy {sxy} is invalid", "use positive sizes and sxy")
    one3 = np.float32(1.0 / 3.0)
    inv_std = np.float32(math.sqrt(2.0 / 3.0) * 3)
    sf0, sf1 = np.float32(1.0 / math.sqrt(2.0) * inv_std), np.float32(1.0 / math.sqrt(6.0) * inv_std)
    ys, xs = np.divmod(np.arange(h * w, dtype=np.int64), w)
    cf0 = (xs.astype(np.float32) / np.float32(sxy)) * sf0
    cf1 = (ys.astype(np.float32) / np.float32(sxy)) * sf1
    elevated = np.stack([cf1 + cf0, cf1 - cf0, np.float32(-2.0) * cf1])
    v = np.rint(one3 * elevated)
    rem0 = v * np.float32(3.0)
    diff = elevated - rem0
    rank = np.zeros_like(elevated)
    for i in range(2):
        for j in range(i + 1, 3):
            c = (diff[i] < diff[j]).astype(np.float32)
            rank[i] += c
            rank[j] += 1 - c
    rank += v.sum(0)
    shift = np.where(rank < 0, 3.0, 0.0) - np.where(rank >= 3, 3.0, 0.0)
    rank += shift
    rem0 += shift
    k0s, k1s = [], []
    for r in range(3):  # canonical simplex: r for the first 3 - r ranks, r - 3 after
        k0s.append((rem0[0] + np.where(rank[0] <= 2 - r, r, r - 3)).astype(np.int64))
        k1s.append((rem0[1] + np.where(rank[1] <= 2 - r, r, r - 3)).astype(np.int64))
    k0, k1 = np.concatenate(k0s), np.concatenate(k1s)
    lo0, lo1 = int(k0.min()), int(k1.min())
    span = int(k1.max()) - lo1 + 1
    seen = np.zeros((int(k0.max()) - lo0 + 1) * span, dtype=bool)  # distinct vertices, as flags
    seen[(k0 - lo0) * span + (k1 - lo1)] = True
    flat = np.flatnonzero(seen)
    k0, k1 = flat // span + lo0, flat % span + lo1
    n_keys = len(flat)
    with np.errstate(over="ignore"):  # unsigned 64-bit arithmetic, as the C++ size_t
        key = (k0.astype(np.uint64) * _LATTICE_HASH + k1.astype(np.uint64)) * _LATTICE_HASH
    slots = 2 * h * w
    while 2 * n_keys >= slots:  # the table doubles whenever it is half full
        slots *= 2
    return probe_displacement((key % np.uint64(slots)).astype(np.int64), slots) / n_keys


def probe_displacement(homes: np.ndarray, slots: int) -> int:
    """Total slots linear probing carries keys past their home slots, in any insertion order.

    Args:
        homes: ``(M,)`` int home slot of each distinct key, ``0 <= homes < slots``, ``M < slots``.
        slots: table size.

    Returns:
        The sum over keys of (slot taken - home slot), counted round the wrap.
    """
    load = np.bincount(homes, minlength=slots) - 1
    excess = np.cumsum(np.concatenate([load, load]))  # twice round: the wrap's carry settles
    carried = excess - np.minimum(np.minimum.accumulate(excess), 0)
    return int(carried[slots:].sum())


def working_size(h: int, w: int, params: CRFParams) -> tuple[int, int]:
    """The size the CRF runs at for an ``h x w`` image: itself, unless its lattice is slow.

    A size whose smoothness-kernel lattice probes badly (:func:`lattice_probe_cost` above
    :data:`_PROBE_LIMIT`) becomes the nearest ``(h + dh, w + dw)``, ``0 <= dh, dw <= 4``, by
    added area, that does not.  Without the smoothness kernel, and above
    :data:`_PREDICT_MAX_PIXELS`, every size is kept.
    """
    if params.gaussian_compat <= 0 or h * w > _PREDICT_MAX_PIXELS:
        return h, w
    sxy = float(params.gaussian_sxy)
    steps = sorted(
        ((dh, dw) for dh in range(_PAD_STEPS + 1) for dw in range(_PAD_STEPS + 1)),
        key=lambda d: ((h + d[0]) * (w + d[1]), d),
    )
    for dh, dw in steps:
        if lattice_probe_cost(h + dh, w + dw, sxy) <= _PROBE_LIMIT:
            return h + dh, w + dw
    return h, w


#: bytes a CRF object with both kernels holds per pixel (measured: 18.3 MB for 300 x 390 px)
_CRF_BYTES_PER_PIXEL = 160
CRF_CACHE_ENV = "AFFCORRS_CRF_CACHE_MB"


class _KernelCache:
    """CRF objects with their pairwise kernels, per live image array (LRU, bounded in bytes).

    An entry is found by the image object's id, and used only when that object is still
    alive (a weak reference) and its pixels and the kernel parameters equal the ones the
    kernels were built from (a copy of the image is kept and compared, so an image
    changed in place is never refined with stale kernels).  Entries go when their image
    is garbage-collected or when the budget (``$AFFCORRS_CRF_CACHE_MB``) is exceeded.
    """

    def __init__(self) -> None:
        self._entries: OrderedDict[int, tuple[Any, np.ndarray, CRFParams, Any, int]] = OrderedDict()
        self._bytes = 0

    @staticmethod
    def budget() -> int:
        env = os.environ.get(CRF_CACHE_ENV, "").strip()
        if not env:
            return 768 << 20
        try:
            return int(float(env) * (1 << 20))
        except ValueError:
            raise InputError(
                f"${CRF_CACHE_ENV} = {env!r} is not a number of megabytes",
                f"set {CRF_CACHE_ENV} to e.g. 512, or 0 to turn the CRF kernel cache off",
            ) from None

    def get(self, key: Any, img: np.ndarray, params: CRFParams) -> Any:
        e = self._entries.get(id(key))
        if e is None:
            return None
        ref, pixels, p, crf, _ = e
        if ref() is not key or p != params or pixels.shape != img.shape or not np.array_equal(pixels, img):
            self._drop(id(key))
            return None
        self._entries.move_to_end(id(key))
        return crf

    def put(self, key: Any, img: np.ndarray, params: CRFParams, crf: Any) -> None:
        budget = self.budget()
        nbytes = img.shape[0] * img.shape[1] * _CRF_BYTES_PER_PIXEL
        if nbytes > budget:
            return
        k = id(key)  # the callback must not hold key itself
        try:
            ref = weakref.ref(key, lambda _r: self._drop(k, _r))
        except TypeError:  # not weak-referenceable: nothing to tie the entry's life to
            return
        self._drop(id(key))
        self._entries[id(key)] = (ref, img.copy(), params, crf, nbytes)
        self._bytes += nbytes
        while self._bytes > budget:
            self._drop(next(iter(self._entries)))

    def _drop(self, k: int, ref: Any = None) -> None:
        e = self._entries.get(k)
        if e is not None and (ref is None or e[0] is ref):
            del self._entries[k]
            self._bytes -= e[4]

    def clear(self) -> None:
        self._entries.clear()
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._entries)


_KERNELS = _KernelCache()


def _dense_crf_downscaled(img: np.ndarray, s: np.ndarray, b: float, params: CRFParams, key: Any = None) -> np.ndarray:
    """:func:`dense_crf` at a longer side of ``params.max_side`` pixels, marginals upsampled."""
    import cv2

    h, w = s.shape
    f = params.max_side / max(h, w)
    hs, ws = max(1, round(h * f)), max(1, round(w * f))
    img_s = np.ascontiguousarray(cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA))
    s_s = cv2.resize(s.astype(np.float32), (ws, hs), interpolation=cv2.INTER_LINEAR)
    if background_everywhere(s_s, b):  # the scores the CRF would see
        return np.zeros((h, w), dtype=bool)
    q = _marginals(img_s, s_s, b, params.scaled(f), key=key)
    diff = cv2.resize(q[1] - q[0], (w, h), interpolation=cv2.INTER_LINEAR)
    return diff > 0


def refine(image: np.ndarray | None, scores: np.ndarray, background_energy: float, crf: CRFParams | None) -> np.ndarray:
    """Score map -> ``H x W`` bool mask: the dense CRF, or the plain threshold when ``crf`` is None.

    This is the one score -> mask step of every caller (through
    :func:`affcorrs.scoring.mask_from_scores`).

    Args:
        image: ``H x W x 3`` uint8 target image (required with a CRF; may be None
            otherwise, but is shape-checked when given).
        scores: ``H x W`` float score map.
        background_energy: constant background energy ``b > 0``.
        crf: the CRF's parameters, or None for :func:`threshold_mask`.

    Returns:
        ``H x W`` bool mask.
    """
    if crf is not None:
        if image is None:
            raise InputError("the dense CRF needs the target image", "pass image=...")
        return dense_crf(image, scores, background_energy, crf)
    s = _check_scores(scores)
    if image is not None:
        _check_image(image, s.shape)
    return threshold_mask(s, background_energy)
