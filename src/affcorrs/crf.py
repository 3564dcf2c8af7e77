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
"""

from __future__ import annotations

import logging
import math
import os
import time
import weakref
from collections import OrderedDict
from dataclasses import asdict, dataclass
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
    cached while it lives (:class:`_KernelCache`); None = build a fresh one.
    """
    h, w = s.shape
    t0 = time.perf_counter()
    crf = _KERNELS.get(key, img, params) if key is not None else None
    if crf is None:
        crf = _new_crf(img, params)
        if key is not None:
            _KERNELS.put(key, img, params, crf)
    crf.setUnaryEnergy(unary_energies(s, b))
    q = np.asarray(crf.inference(int(params.iterations)), dtype=np.float32).reshape(2, h, w)
    logger.debug("dense CRF on %dx%d, %d iterations: %.3f s", w, h, params.iterations, time.perf_counter() - t0)
    return q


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
