"""What the model says about a support or a transfer: global descriptors, a transfer's own
evidence, the support's part share and the cycle check (torch, the pipeline's matching).

- global descriptors: :func:`pooled_descriptor` (the mean of the patch descriptors over the
  object, unit length; :func:`support_descriptor`, :func:`target_descriptor`) and
  :func:`class_token_descriptor` (a ViT's class token);
- a transfer's evidence without ground truth (:func:`transfer_evidence`), the support part's
  share of its own object (:func:`support_share`), where the part lies on its object in the
  support and where it lands in the target (:func:`placement_evidence`) and the part brought
  back (:func:`cycle_consistency`): what the re-ranking rules (:func:`affcorrs.memory.rules.rerank_score`)
  read.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from ..descriptors import object_coordinates, pixel_to_patch_mask
from ..errors import InputError
from ..features import ImageFeatures
from ..pipeline import AffCorrs
from ..records import Support, Target
from ..scoring import Matched, part_similarities, score_part

__all__ = [
    "class_token_descriptor",
    "cycle_consistency",
    "part_place",
    "placement_evidence",
    "pooled_descriptor",
    "support_descriptor",
    "support_share",
    "target_descriptor",
    "transfer_evidence",
    "transferred_patches",
]


def pooled_descriptor(desc: torch.Tensor, patches: torch.Tensor) -> np.ndarray:
    """The global descriptor of an object: the mean of its patches' descriptors, unit length.

    Args:
        desc: ``(N, D)`` float patch descriptors.
        patches: ``(N,)`` bool, the object's patches (at least one).

    Returns:
        ``(D,)`` float32 with L2 norm 1.
    """
    if desc.ndim != 2 or patches.shape != (desc.shape[0],):
        raise ValueError(f"desc must be (N, D) and patches (N,), got {tuple(desc.shape)} and {tuple(patches.shape)}")
    if not bool(patches.any()):
        raise InputError("the object covers no patch, so it has no global descriptor", "give a larger object mask")
    g = desc[patches].double().mean(0)
    n = float(g.norm())
    if not np.isfinite(n) or n == 0.0:
        raise InputError("the object's descriptors pool to zero", "check the image: it may be blank")
    return (g / n).float().numpy()


def class_token_descriptor(feats: ImageFeatures) -> np.ndarray:
    """The ``cls`` global descriptor: the image's class token (``ImageFeatures.cls``), unit length.

    Returns:
        ``(D_c,)`` float32 with L2 norm 1.

    Raises:
        InputError: the features have no class token (not described with ``cls=True``, or a
        backbone without one).
    """
    if feats.cls is None:
        raise InputError(
            f"the features of backbone {feats.backbone or '(unknown)'} have no class token",
            "describe the image with cls=True (a ViT backbone), or use the pooled descriptor",
        )
    g = feats.cls.double().reshape(-1)
    n = float(g.norm())
    if not np.isfinite(n) or n == 0.0:
        raise InputError("the class token is zero or not finite", "check the image: it may be blank")
    return (g / n).float().numpy()


def support_descriptor(
    model: AffCorrs, feats: ImageFeatures, masks: Mapping[str, np.ndarray], depth: np.ndarray | None = None
) -> np.ndarray:
    """A support's global descriptor: :func:`pooled_descriptor` over its object, i.e. the
    foreground a target of this image would get (:meth:`AffCorrs.foreground`) joined with the
    part masks.

    Args:
        feats: the support's ImageFeatures.
        masks: part -> ``(H, W)`` bool.
        depth: ``(H, W)`` float32 metres, or None.
    """
    obj, _ = model.foreground(feats, None, depth)
    for m in masks.values():
        obj = obj | pixel_to_patch_mask(torch.from_numpy(np.asarray(m, bool)), feats.grid)
    return pooled_descriptor(feats.desc, obj)


def target_descriptor(feats: ImageFeatures, target: Target) -> np.ndarray:
    """A target's global descriptor: :func:`pooled_descriptor` over its foreground patches."""
    return pooled_descriptor(feats.desc, target.foreground)


def transfer_evidence(
    support: Support, part: str, target: Target, matched: Matched, clusters: np.ndarray, background_energy: float
) -> dict[str, float]:
    """What one support's transfer of ``part`` says about itself, without ground truth.

    - ``qt``: the mean over the part's query centroids of their best similarity to the target's
      centroids (does the part find itself in the target?);
    - ``tr``: the mean over the target's centroids of their best similarity to the support's
      descriptors (does the support explain the target?);
    - ``best``: the best cluster score S (the likely-match rule's number);
    - ``cover``: the fraction of the target's foreground patches whose cluster scores above the
      background energy (the part's share of the object, as transferred).

    Args:
        matched: :func:`affcorrs.scoring.match_target` of the pair.
        clusters: ``(K_T,)`` per-cluster scores S of the part.
    """
    sim_qt, _ = part_similarities(support, part, matched)
    cs = torch.as_tensor(np.asarray(clusters, np.float32).reshape(-1))
    if cs.shape[0] != sim_qt.shape[1]:
        raise ValueError(f"clusters must be (K_T,) = ({sim_qt.shape[1]},), got {tuple(cs.shape)}")
    fg = target.labels >= 0
    on = transferred_patches(target, cs, background_energy)
    n_fg = int(fg.sum())
    return {
        "qt": float(sim_qt.max(1).values.mean()),
        "tr": float(matched.sim_tr.max(1).values.mean()),
        "best": float(cs.max()) if cs.numel() else 0.0,
        "cover": float(on.sum()) / n_fg if n_fg else 0.0,
    }


def transferred_patches(target: Target, clusters: torch.Tensor | np.ndarray, background_energy: float) -> torch.Tensor:
    """``(N,)`` bool: the target's foreground patches whose cluster scores above the background
    energy (the part as the method's pixel rule paints it, on patches).

    Args:
        clusters: ``(K_T,)`` per-cluster scores S of the part.
    """
    cs = torch.as_tensor(np.asarray(clusters, np.float32).reshape(-1))
    lab = target.labels
    fg = lab >= 0
    on = torch.zeros_like(fg)
    on[fg] = cs[lab[fg]] > background_energy
    return on


def part_place(target: Target, part: torch.Tensor) -> tuple[float, float] | None:
    """Where a part lies on its object: the mean position of its patches in the object's
    principal-axes frame (:func:`affcorrs.descriptors.object_coordinates`, unit standard
    deviation along each axis), as distances from the object's centre: ``(|u|, |v|)``, along
    the main axis and across it.  The distances, not the signed positions: a frame's sign is
    read from the object's shape, which two objects of different classes need not share.

    Args:
        target: an image prepared as a target (its foreground is the object).
        part: ``(N,)`` bool patches of the part on ``target``'s grid.

    Returns:
        ``(|u|, |v|)``, or None when the part covers no patch.
    """
    if part.shape != target.labels.shape:
        raise ValueError(f"part must be on the target's grid ({tuple(target.labels.shape)}), got {tuple(part.shape)}")
    part = part.bool()
    if not bool(part.any()):
        return None
    coords = object_coordinates(target.grid, (target.labels >= 0) | part)
    u, v = coords[part].double().mean(0).tolist()
    return abs(u), abs(v)


#: ``place`` of a transfer that paints nothing: below any place two parts can have (their
#: distances from the centre are a few standard deviations at most).
EMPTY_PLACE = -10.0


def placement_evidence(
    back_target: Target, support_query: torch.Tensor, target: Target, region: torch.Tensor
) -> dict[str, float]:
    """Where the part lies on the support's object against where it lands on the target's.

    Args:
        back_target: the support image prepared as a target (its foreground is the support's object).
        support_query: ``(N_R,)`` bool, the support part's patches on ``back_target``'s grid.
        target: the target.
        region: ``(N,)`` bool, the part as transferred (:func:`transferred_patches`).

    Returns:
        ``{"place": -(| |u_s| - |u_t| | + | |v_s| - |v_t| |)`` (0 where the part lands at the
        support's place; :data:`EMPTY_PLACE` for an empty transfer or support part), and each
        side's :func:`part_place` as ``place_us, place_vs, place_ut, place_vt`` (-1 where
        there is none)``}``.
    """
    ps, pt = part_place(back_target, support_query), part_place(target, region)
    out = {"place_us": -1.0, "place_vs": -1.0, "place_ut": -1.0, "place_vt": -1.0}
    if ps is not None:
        out["place_us"], out["place_vs"] = ps
    if pt is not None:
        out["place_ut"], out["place_vt"] = pt
    if ps is None or pt is None:
        return {"place": EMPTY_PLACE, **out}
    return {"place": -(abs(ps[0] - pt[0]) + abs(ps[1] - pt[1])), **out}


def support_share(back_target: Target, support_query: torch.Tensor) -> float:
    """The support part's share of the support image's foreground patches (``support_cover`` of
    :func:`affcorrs.memory.rules.rerank_score`'s ``shape`` rule).

    Args:
        back_target: the support image prepared as a target.
        support_query: ``(N_R,)`` bool, the part's patches on ``back_target``'s grid.
    """
    if support_query.shape != back_target.labels.shape:
        raise ValueError(
            f"support_query must be on the back target's grid ({tuple(back_target.labels.shape)}), "
            f"got {tuple(support_query.shape)}"
        )
    fg = back_target.labels >= 0
    n_fg = int(fg.sum())
    return float((support_query & fg).sum()) / n_fg if n_fg else 0.0


def cycle_consistency(
    model: AffCorrs,
    target_features: ImageFeatures,
    part: str,
    part_pixels: np.ndarray,
    back_target: Target,
    support_query: torch.Tensor,
    depth: np.ndarray | None = None,
    memo: dict[tuple[str, bytes], Support | None] | None = None,
) -> dict[str, float]:
    """Transfer ``part`` back: the target, with its transferred region as the part, is the
    support, and the support image (prepared as a target, ``back_target``) the target.  A
    teacher whose correspondence holds brings the part back onto itself.

    Args:
        target_features: the target's ImageFeatures.
        part_pixels: ``(H_T, W_T)`` bool, the part as transferred (the scores above the
            background energy).
        back_target: the support image prepared as a target by ``model``.
        support_query: ``(N_R,)`` bool, the support's own part patches (``Support.part(p).query``,
            on ``back_target``'s grid).
        depth: the target's depth (its foreground, as :meth:`AffCorrs.prepare_support` reads it).
        memo: the target prepared as a support, by part and query patches, for the calls of one
            target (its features and depth): a support depends on its part's pixels only
            through their patches (:func:`affcorrs.descriptors.pixel_to_patch_mask`), so the
            transfers that bring the same patches back share one preparation (its k-means).

    Returns:
        ``{"cycle": IoU of the patches brought back with the support's part patches (0 when the
        transferred region is smaller than one patch), "support_cover": the support part's share
        of the support image's foreground patches}``.
    """
    share = support_share(back_target, support_query)
    key = None
    if memo is not None:
        q = pixel_to_patch_mask(torch.from_numpy(np.asarray(part_pixels, bool)), target_features.grid)
        key = (part, q.numpy().tobytes())
    back: Support | None
    if memo is not None and key in memo:
        back = memo[key]
    else:
        try:
            back = model.prepare_support(target_features, {part: part_pixels}, depth=depth)
        except InputError:  # the transferred region covers no patch: nothing comes back
            back = None
        if memo is not None and key is not None:
            memo[key] = back
    if back is None:
        return {"cycle": 0.0, "support_cover": share}
    ps = score_part(back, part, back_target)
    on = transferred_patches(back_target, ps.clusters, model.config.resolved_background_energy)
    union = int((on | support_query).sum())
    return {"cycle": float((on & support_query).sum()) / union if union else 0.0, "support_cover": share}
