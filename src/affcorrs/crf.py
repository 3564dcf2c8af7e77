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
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from affcorrs.errors import AffCorrsError, InputError

logger = logging.getLogger(__name__)

__all__ = [
    "CRFUnavailableError",
    "crf_available",
    "threshold_mask",
    "unary_energies",
    "dense_crf",
    "refine",
]

#: Probability floor, so that ``-log(p)`` stays finite where ``S == 0``.
_EPS = 1e-8

_CRF_OPTIONS = frozenset({"iterations", "gaussian_sxy", "gaussian_compat", "bilateral_sxy",
                          "bilateral_srgb", "bilateral_compat", "max_side"})

_CRF_HINT = "pip install pydensecrf2, or pass --no-crf / crf: false"


class CRFUnavailableError(AffCorrsError):
    """The dense CRF was requested but ``pydensecrf`` cannot be imported."""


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
            f"dense CRF post-processing needs the 'pydensecrf' package, which cannot be "
            f"imported ({exc})",
            _CRF_HINT,
        ) from None
    return dcrf


def _check_scores(scores: np.ndarray) -> np.ndarray:
    s = np.asarray(scores)
    if s.ndim != 2 or 0 in s.shape:
        raise InputError(f"score map has shape {s.shape}; expected H x W",
                         "pass the per-pixel score map of the target image")
    if not (np.issubdtype(s.dtype, np.floating) or np.issubdtype(s.dtype, np.integer)):
        raise InputError(f"score map has dtype {s.dtype}; expected float",
                         "pass a float32 score map")
    if not np.all(np.isfinite(s)):
        raise InputError("score map contains NaN or inf", "check the scoring step")
    return s


def _check_background(background_energy: float) -> float:
    b = float(background_energy)
    if not math.isfinite(b) or b <= 0.0:
        raise InputError(f"background energy must be a finite positive number, got {b}",
                         "use the paper's K_Q / (2 K_T), e.g. 0.05 for K_Q = K_T = 10")
    return b


def _check_image(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"CRF image has shape {img.shape} and dtype {img.dtype}; "
                         "expected H x W x 3 uint8",
                         "pass the RGB target image as loaded by affcorrs.io.load_image")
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


def dense_crf(
    image: np.ndarray,
    scores: np.ndarray,
    background_energy: float,
    *,
    iterations: int = 10,
    gaussian_sxy: float = 3,
    gaussian_compat: float = 3,
    bilateral_sxy: float = 80,
    bilateral_srgb: float = 13,
    bilateral_compat: float = 10,
    max_side: int = 0,
) -> np.ndarray:
    """Refine a score map into a binary mask with a 2-label fully connected CRF.

    Uses :class:`pydensecrf.densecrf.DenseCRF2D` with Potts compatibilities.  A kernel whose
    ``compat`` is 0 is not added (it would contribute nothing), so with both compats 0 the
    result equals :func:`threshold_mask` exactly.

    Args:
        image: ``H x W x 3`` uint8 RGB target image (drives the bilateral kernel).
        scores: ``H x W`` float score map ``S`` (foreground energy).
        background_energy: constant background energy ``b > 0``.
        iterations: mean-field iterations (>= 0).
        gaussian_sxy: spatial std (px) of the smoothness kernel.
        gaussian_compat: weight of the smoothness kernel.
        bilateral_sxy: spatial std (px) of the appearance kernel.
        bilateral_srgb: colour std (0..255 units) of the appearance kernel.
        bilateral_compat: weight of the appearance kernel.
        max_side: when > 0 and the image's longer side exceeds it, the CRF runs on the
            image and scores resized to that longer side (spatial stds scaled alike) and
            its foreground-minus-background marginal is upsampled bilinearly; 0 = always
            at full resolution.

    Returns:
        ``H x W`` bool foreground mask.

    Raises:
        InputError: bad shapes / values.
        CRFUnavailableError: ``pydensecrf`` is not installed.
    """
    s = _check_scores(scores)
    h, w = s.shape
    img = np.ascontiguousarray(_check_image(image, (h, w)))
    if int(iterations) != iterations or iterations < 0:
        raise InputError(f"CRF iterations must be a non-negative integer, got {iterations}",
                         "use e.g. 10")
    for label, v in (("gaussian_sxy", gaussian_sxy), ("gaussian_compat", gaussian_compat),
                     ("bilateral_sxy", bilateral_sxy), ("bilateral_srgb", bilateral_srgb),
                     ("bilateral_compat", bilateral_compat)):
        if not math.isfinite(float(v)) or float(v) < 0 or (label.endswith(("sxy", "srgb"))
                                                           and float(v) == 0):
            raise InputError(f"CRF parameter {label} = {v} is invalid",
                             "standard deviations must be > 0 and weights >= 0")
    if max_side and max(h, w) > max_side:
        return _dense_crf_downscaled(img, s, background_energy, int(iterations), gaussian_sxy, gaussian_compat,
                                     bilateral_sxy, bilateral_srgb, bilateral_compat, int(max_side))
    q = _marginals(img, s, background_energy, int(iterations), gaussian_sxy, gaussian_compat,
                   bilateral_sxy, bilateral_srgb, bilateral_compat)
    mask = q[1] > q[0]
    ties = q[1] == q[0]
    if ties.any():  # float ties: decide as the threshold rule does (strict S > b)
        mask[ties] = (s > float(background_energy))[ties]
    return mask


def _marginals(img: np.ndarray, s: np.ndarray, b: float, iterations: int, gsxy: float, gcompat: float,
               bsxy: float, bsrgb: float, bcompat: float) -> np.ndarray:
    """``(2, h, w)`` float32 mean-field marginals ``[background, foreground]`` (arguments checked)."""
    dcrf = _import_densecrf()
    h, w = s.shape
    t0 = time.perf_counter()
    crf = dcrf.DenseCRF2D(w, h, 2)
    crf.setUnaryEnergy(unary_energies(s, b))
    if gcompat > 0:
        crf.addPairwiseGaussian(sxy=float(gsxy), compat=float(gcompat))
    if bcompat > 0:
        crf.addPairwiseBilateral(sxy=float(bsxy), srgb=float(bsrgb), rgbim=img, compat=float(bcompat))
    q = np.asarray(crf.inference(iterations), dtype=np.float32).reshape(2, h, w)
    logger.debug("dense CRF on %dx%d, %d iterations: %.3f s", w, h, iterations, time.perf_counter() - t0)
    return q


def _dense_crf_downscaled(img: np.ndarray, s: np.ndarray, b: float, iterations: int, gsxy: float, gcompat: float,
                          bsxy: float, bsrgb: float, bcompat: float, max_side: int) -> np.ndarray:
    """:func:`dense_crf` at a longer side of ``max_side`` pixels, marginals upsampled."""
    import cv2

    h, w = s.shape
    f = max_side / max(h, w)
    hs, ws = max(1, round(h * f)), max(1, round(w * f))
    img_s = np.ascontiguousarray(cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA))
    s_s = cv2.resize(s.astype(np.float32), (ws, hs), interpolation=cv2.INTER_LINEAR)
    q = _marginals(img_s, s_s, b, iterations, max(float(gsxy) * f, 0.5), gcompat,
                   max(float(bsxy) * f, 0.5), bsrgb, bcompat)
    diff = cv2.resize(q[1] - q[0], (w, h), interpolation=cv2.INTER_LINEAR)
    return diff > 0


def refine(
    image: np.ndarray | None,
    scores: np.ndarray,
    background_energy: float,
    use_crf: bool,
    **crf_kwargs: Any,
) -> np.ndarray:
    """Score map -> ``H x W`` bool mask, with the dense CRF or the plain threshold.

    Args:
        image: ``H x W x 3`` uint8 target image (required when ``use_crf``; may be None
            otherwise, but is shape-checked when given).
        scores: ``H x W`` float score map.
        background_energy: constant background energy ``b > 0``.
        use_crf: run :func:`dense_crf` if True, else :func:`threshold_mask`.
        **crf_kwargs: keyword arguments for :func:`dense_crf` (checked, then ignored in
            threshold mode); unknown names raise TypeError.

    Returns:
        ``H x W`` bool mask.
    """
    unknown = set(crf_kwargs) - _CRF_OPTIONS
    if unknown:
        raise TypeError(f"unknown CRF option(s) {sorted(unknown)}; "
                        f"expected some of {sorted(_CRF_OPTIONS)}")
    if use_crf:
        if image is None:
            raise InputError("the dense CRF needs the target image", "pass image=...")
        return dense_crf(image, scores, background_energy, **crf_kwargs)
    s = _check_scores(scores)
    if image is not None:
        _check_image(image, s.shape)
    if crf_kwargs:
        logger.debug("threshold mode: ignoring CRF options %s", sorted(crf_kwargs))
    return threshold_mask(s, background_energy)
