"""Scenes with several objects: instances, per-object transfer, distractor rejection, order.

The paper's multi-object robot setting (Section 4.2) holds several objects that truly
correspond to the query and distractors that do not; a run succeeds when every
corresponding object is used and no distractor is touched.  This module

1. splits the target foreground into object instances (:func:`find_instances`): with depth,
   the connected components of the points above the fitted support plane are the object
   cores, and the rest of the foreground (flat parts within sensor noise of the table,
   e.g. knife blades) joins the nearest core of its foreground component; without depth,
   the connected components of the foreground;
2. transfers the support's parts to each instance as its own target (its own crop, its own
   foreground = the instance mask, its own clustering), so that one object's clusters never
   absorb another's (:func:`transfer_scene`);
3. rejects distractors with the method's own decision rule (:func:`part_match`): the CRF
   (or the threshold without it) gives a pixel to a part when its cluster's score
   ``S = V_QT * P_TQ`` beats the background energy; an object is a *likely match* for a part
   when at least one of its clusters does (``max_k S_k > background_energy``) and the part's
   final mask on the object is non-empty.  An object matching no part is rejected, with the
   reason, and gets no part and no skill.

   The scores that decide are those of the *appearance* similarity (``decision="appearance"``,
   the default): the same model with the object-relative geometry term off
   (``geometry_weight = 0``, the paper's own ``sim``; colour and depth-relief cues kept).
   With the geometry term on (``vgg16_hed``'s calibration), each object is transferred in its
   own principal-axes frame and ``sim`` rewards the same place in the frame, so every
   object, a bowl included, has a cluster at the place of a knife's handle that maps back
   onto the handle (``P_TQ`` near 1): place says *where* the part is on an object that
   corresponds, never *whether* it corresponds.  The masks still come from the full model.
   For a model without the geometry term both are the same scores.  ``decision="scores"``
   uses the full model's scores (measured for comparison in ``bench/skills_composites.py``).
   On top of it, the object-level test of ``SceneConfig.object_rule`` (:func:`object_decision`):
   by default (``"shape"``) the part's transferred region must have the support part's shape
   (:func:`elongation` within a factor ``shape_tolerance``), since appearance alone scores a
   smooth ball like a handle; the joint best-buddy share of the scene (:func:`buddy_shares`,
   the support part's patches competing for every instance's patches) is recorded and can
   decide too (``"buddies"``, ``"shape+buddies"``); ``"likely-match"`` is the rule alone.
   A ``grasp`` acts on the region's pixels standing above the support plane
   (:func:`skill_region`);
4. orders the accepted objects for execution: highest first (the paper's "next grasp" is the
   object with the highest point), by the 95th percentile of height above the support plane;
   without depth, by the best part score.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import ndimage

from . import foreground as fgm
from .camera import Camera
from .errors import ConfigError, InputError, SkillError
from .features import ImageFeatures
from .foreground import fit_plane_inverse_depth
from .inputs import DepthSource, ImageSource
from .memory import FusedSupport, Memory, MemorySettings, MemoryTarget, target_descriptor
from .pipeline import AffCorrs
from .records import Support, Target, TransferResult
from .scoring import part_match
from .skillnames import bind
from .skills.cloud import POINT_DTYPE, CloudPart, PartCloud, labelled_points, part_cloud
from .skills.fusion import FusedCloud, FusionConfig, Plane, ViewLabels, fuse_views
from .skills.points import SkillConfig
from .skills.registry import run_skill

if TYPE_CHECKING:  # torch is imported where the descriptors are compared (buddy_shares)
    import torch

log = logging.getLogger(__name__)

__all__ = [
    "OBJECT_RULES",
    "SHAPE_REFERENCES",
    "Instance",
    "ObjectTransfer",
    "ObjectTransferred",
    "ObjectResult",
    "PartMatch",
    "SceneConfig",
    "SceneResult",
    "SceneSupport",
    "SceneView",
    "SupportPlane",
    "buddy_shares",
    "concavity",
    "decision_model",
    "elongation",
    "find_instances",
    "fit_support_plane",
    "fuse_scenes",
    "fused_elongation",
    "object_decision",
    "part_match",
    "skill_region",
    "prepare_scene_support",
    "object_rule_text",
    "scene_transfer",
    "shape_ratio",
    "transfer_scene",
]


@dataclass(frozen=True)
class SceneConfig:
    """Constants of the scene step (fixed by their physical meaning, not fitted).

    Attributes:
        min_instance_frac: instances smaller than this fraction of the image are noise.
        min_instance_px: ... and smaller than this many pixels.
        crop_margin: each instance's crop is its bounding box grown by this fraction of the
            box's longer side on every side (context for the CRF and the backbone).
        plane_tol_m: RANSAC inlier tolerance of the support plane (metres along the ray).
        height_margin_m: height above the plane that makes a point an object point; None =
            ``max(0.004, 3.5 robust sigmas of the plane residuals)``.
        max_height_m: points higher than this above the plane are not objects (hands, arms).
        order_quantile: quantile of an instance's heights used as its top (robust maximum).
        object_rule: the object-level decision on top of the likely-match rule (see
            :func:`object_decision`): ``"shape"`` (default: the part's transferred region must
            have the support part's shape, its elongation within a factor ``shape_tolerance``),
            ``"likely-match"`` (the likely-match rule alone, the rule before the shape test),
            ``"buddies"`` (the part's joint best-buddy share on the object at least
            ``min_buddy_share``) or ``"shape+buddies"`` (both).  Every rule's quantities are
            computed and recorded whichever decides.  It decides the parts whose skill has no
            entry in ``rule_by_skill``.
        rule_by_skill: ``(skill, rule)`` pairs: the object-level rule of the parts bound to
            that skill, e.g. ``(("contain", "shape+buddies"),)`` (a mug's inside and a ball or
            box top share their round shape, but not their best buddies: better on the
            development seeds of ``affcorrs sim``, but it rejects a UMD_i bowl beside a mug,
            docs/simulator.md); default ``()``: ``object_rule``
            for every part.
        shape_tolerance: largest factor between the elongation of the transferred region and
            the support part's (chosen on the development seeds of ``affcorrs sim``; README
            "The robot experiment in simulation").
        min_buddy_share: smallest joint best-buddy share of an object (``"buddies"`` rules;
            chosen on the same development seeds).
        min_memory_share: smallest share of the memory's nearest views that have the part
            (``"memory"`` rules: the k-NN vote of :meth:`affcorrs.memory.Memory.vote`; 0.5 = a
            majority, not fitted).
        min_concavity: smallest concavity of the part's region (``"concave"`` rules): how far the
            region's median height lies below the object's top, as a fraction of that top
            (:func:`concavity`: an inside lies below its rim, a ball's top is its highest point;
            0.2 fixed by that meaning, not fitted).
        grasp_standing: a ``grasp`` skill acts on the region's pixels that stand above the
            support plane (a top grasp cannot close on a blade lying flat on the table), when
            there are at least ``min_instance_px / 4`` of them; False = on the whole region.
        shape_reference: whose elongation the ``shape`` test compares the region with in memory
            mode, where an object's region is fused from several supports: ``"fused"`` (default:
            the fusion-weighted geometric mean of the fused supports' parts' elongations, the
            shape a fused region is expected to have; :func:`fused_elongation`) or ``"first"``
            (the first support's part, the rule before; chosen on the development seeds 1 and 2
            of ``affcorrs sim``, docs/simulator.md).  One support: the same either way.
    """

    min_instance_frac: float = 0.002
    min_instance_px: int = 150
    crop_margin: float = 0.25
    plane_tol_m: float = 0.005
    height_margin_m: float | None = None
    max_height_m: float = 0.5
    order_quantile: float = 0.95
    object_rule: str = "shape"
    rule_by_skill: tuple[tuple[str, str], ...] = ()
    shape_tolerance: float = 2.5
    min_buddy_share: float = 0.025
    grasp_standing: bool = True
    min_memory_share: float = 0.5
    min_concavity: float = 0.2
    shape_reference: str = "fused"

    def rule_for(self, skill: str | None) -> str:
        """The object-level rule of a part bound to ``skill`` (``rule_by_skill``, else ``object_rule``)."""
        return dict(self.rule_by_skill).get(skill, self.object_rule) if skill is not None else self.object_rule

    def __post_init__(self) -> None:
        if self.object_rule not in OBJECT_RULES:
            raise ConfigError(
                f"object_rule must be one of {list(OBJECT_RULES)}, not {self.object_rule!r}",
                "choose a rule of OBJECT_RULES (--object-rule)",
            )
        for pair in self.rule_by_skill:
            if not (isinstance(pair, tuple) and len(pair) == 2 and pair[1] in OBJECT_RULES):
                raise ConfigError(
                    f"rule_by_skill must hold (skill, rule) pairs with a rule of {list(OBJECT_RULES)}, not {pair!r}",
                    "e.g. rule_by_skill=(('contain', 'shape+buddies'),)",
                )
        if self.shape_reference not in SHAPE_REFERENCES:
            raise ConfigError(
                f"shape_reference must be one of {list(SHAPE_REFERENCES)}, not {self.shape_reference!r}",
                "use first or fused (--shape-reference)",
            )
        if not self.shape_tolerance >= 1.0:
            raise ConfigError(
                f"shape_tolerance is a factor >= 1, not {self.shape_tolerance}",
                "give a factor of at least 1 (the default is fitted: see docs/skills.md)",
            )


#: What the ``shape`` test compares a region with (:attr:`SceneConfig.shape_reference`).
SHAPE_REFERENCES = ("first", "fused")

#: The object-level rules of :class:`SceneConfig` (``object_rule``): ``likely-match`` alone, or
#: the likely-match rule and each named test (``shape``, ``buddies``, ``memory``, ``concave``).
OBJECT_RULES = (
    "shape",
    "likely-match",
    "buddies",
    "shape+buddies",
    "memory",
    "shape+memory",
    "concave",
    "shape+concave",
    "memory+concave",
    "shape+memory+concave",
)


@dataclass
class SupportPlane:
    """The fitted support surface.

    Attributes:
        height: ``(H, W)`` float metres above the plane (0 where depth is invalid).
        valid: ``(H, W)`` bool valid depth.
        margin: height threshold used for object points (metres).
        normal: ``(3,)`` world unit normal (towards the camera side) when a camera was given.
    """

    height: np.ndarray
    valid: np.ndarray
    margin: float
    normal: np.ndarray | None = None


@dataclass
class Instance:
    """One object of the scene: ``mask`` ``(H, W)`` bool, ``bbox`` (row0, col0, row1, col1)
    exclusive, ``height`` (robust top above the plane, metres; None without depth),
    ``source`` ``depth`` (has a core above the plane), ``flat`` (foreground only) or
    ``components`` (no depth)."""

    id: int
    mask: np.ndarray
    bbox: tuple[int, int, int, int]
    height: float | None
    source: str


@dataclass
class PartMatch:
    """One part on one object: the decision and its evidence.

    Attributes:
        mask: ``(H, W)`` bool part mask on the full image (inside the instance).
        score_map: ``(h, w)`` float32 score map S on the instance's crop.
        best_score: highest cluster score ``max_k S_k`` of the object's clusters, in the
            deciding model (see the module docstring).
        background_energy: the CRF background energy (the threshold).
        accepted: best_score > background_energy and the mask is non-empty.
        reason: why not, when not.
        skill: skill name bound to the part (None = no skill).
        skill_output: the skill's ``to_dict()``; None when not run.
        skill_error: the SkillError message when the skill could not act.
        full_best_score, full_pixels: the full model's best cluster score and mask pixels on
            the object (the evidence of ``decision="scores"``, kept for comparison).
        likely_match: the likely-match rule's verdict (:func:`part_match`) alone.
        elongation: :func:`elongation` of the full model's region on the object (None: empty).
        support_elongation: :func:`elongation` of the support part's patches.
        shape_ratio: the larger of the two elongations over the smaller (None: empty region).
        buddy_share: the joint best-buddy share of the object (:func:`buddy_shares`).
        buddies: the number of support-part patches behind that share.
        skill_pixels: pixels the skill acted on (``grasp_standing`` may keep fewer than ``pixels``).
        memory_share: the memory's k-NN vote for the part (memory mode; None otherwise).
        concavity: :func:`concavity` of the region (None without depth).
        supports: the memory's supports that took part (memory mode), with scores and weights.
        crop: ``(row0, col0, row1, col1)`` of the instance's crop ``score_map`` covers.
    """

    mask: np.ndarray
    score_map: np.ndarray
    best_score: float
    background_energy: float
    accepted: bool
    reason: str | None
    skill: str | None = None
    skill_output: dict | None = None
    skill_error: str | None = None
    full_best_score: float | None = None
    full_pixels: int = 0
    likely_match: bool | None = None
    elongation: float | None = None
    support_elongation: float | None = None
    shape_ratio: float | None = None
    buddy_share: float | None = None
    buddies: int | None = None
    skill_pixels: int | None = None
    memory_share: float | None = None
    concavity: float | None = None
    supports: tuple[FusedSupport, ...] | None = None
    crop: tuple[int, int, int, int] | None = None

    @property
    def pixels(self) -> int:
        return int(self.mask.sum())

    def full_scores(self) -> np.ndarray:
        """``(H, W)`` float32 ``score_map`` placed on the full image (0 off the crop; the score map
        itself when it has no crop)."""
        if self.crop is None:
            return self.score_map
        r0, c0, r1, c1 = self.crop
        out = np.zeros(self.mask.shape, np.float32)
        out[r0:r1, c0:c1] = self.score_map
        return out


@dataclass
class ObjectResult:
    """Per object: instance, per-part matches, the decision and the execution order (1 = first)."""

    instance: Instance
    parts: dict[str, PartMatch]
    accepted: bool
    reason: str | None
    order: int | None = None

    def to_dict(self) -> dict[str, Any]:
        inst = self.instance
        return {
            "id": inst.id,
            "bbox": {"row0": inst.bbox[0], "col0": inst.bbox[1], "row1": inst.bbox[2], "col1": inst.bbox[3]},
            "pixels": int(inst.mask.sum()),
            "height_m": inst.height,
            "instance_source": inst.source,
            "accepted": self.accepted,
            "reason": self.reason,
            "order": self.order,
            "parts": {
                n: {
                    "accepted": p.accepted,
                    "reason": p.reason,
                    "pixels": p.pixels,
                    "best_score": p.best_score,
                    "background_energy": p.background_energy,
                    "full_model_best_score": p.full_best_score,
                    "full_model_pixels": p.full_pixels,
                    "likely_match": p.likely_match,
                    "elongation": p.elongation,
                    "support_elongation": p.support_elongation,
                    "shape_ratio": p.shape_ratio,
                    "buddy_share": p.buddy_share,
                    "buddies": p.buddies,
                    "skill_pixels": p.skill_pixels,
                    "memory_share": p.memory_share,
                    "concavity": p.concavity,
                    "supports": None if p.supports is None else [s.to_dict() for s in p.supports],
                    "skill": p.skill,
                    "skill_output": p.skill_output,
                    "skill_error": p.skill_error,
                }
                for n, p in self.parts.items()
            },
        }


def _execution_order(o: ObjectResult) -> int:
    """The sort key of :attr:`SceneResult.accepted`: every accepted object has an ``order``."""
    if o.order is None:
        raise ValueError(f"accepted object {o.instance.id} has no execution order")
    return o.order


@dataclass
class SceneResult:
    """What :func:`transfer_scene` returns: ``objects`` in instance order, ``plane`` (or None);
    from :func:`fuse_scenes`, the fused objects drawn in the first view, and the cloud."""

    objects: list[ObjectResult]
    plane: SupportPlane | None
    foreground: np.ndarray
    seconds: dict[str, float] = field(default_factory=dict)
    #: several views (:func:`fuse_scenes`): the fused cloud the objects and skills come from
    fused: FusedCloud | None = None

    @property
    def accepted(self) -> list[ObjectResult]:
        """Accepted objects in execution order."""
        return sorted((o for o in self.objects if o.accepted), key=_execution_order)

    def part_cloud(
        self, image: np.ndarray, depth_m: np.ndarray, camera: Camera, part_names: Sequence[str]
    ) -> PartCloud:
        """Every valid depth point of every accepted object's accepted parts, labelled with the
        object's instance id, the part's index in ``part_names`` and its score
        (:func:`affcorrs.skills.cloud.part_cloud`), in the camera's output frame.  Fused from
        several views (:attr:`fused`): every accepted part voxel of every accepted fused object,
        at its mean point in world with its fused score, coloured from ``image`` (the first
        view) where it sees the voxel, grey elsewhere."""
        if self.fused is not None:
            return _fused_cloud(self.fused, image, part_names)
        parts = [
            CloudPart(o.instance.id, n, p.mask, p.full_scores())
            for o in self.objects
            if o.accepted
            for n, p in o.parts.items()
            if p.accepted
        ]
        return part_cloud(image, depth_m, camera, parts, part_names)

    def part_masks(self) -> dict[str, np.ndarray]:
        """Part name -> ``(H, W)`` bool union over the accepted objects."""
        out: dict[str, np.ndarray] = {}
        for o in self.objects:
            for n, p in o.parts.items():
                m = out.setdefault(n, np.zeros_like(self.foreground))
                if p.accepted:
                    m |= p.mask
        return out


def _fused_cloud(fused: FusedCloud, image: np.ndarray, part_names: Sequence[str]) -> PartCloud:
    """:meth:`SceneResult.part_cloud` of a fused scene: the accepted part voxels, in world."""
    names = tuple(part_names)
    colour = np.full((len(fused.points), 3), 128, np.uint8)
    px, vox = fused.view_points[0]
    colour[vox] = np.asarray(image)[px[:, 0], px[:, 1]]
    chunks = [
        labelled_points(fused.points[idx], colour[idx], o.id, names.index(n), fused.scores[n][idx])
        for o in fused.objects
        for n, idx in o.parts.items()
        if o.accepted.get(n) and len(idx) and n in names
    ]
    points = np.concatenate(chunks) if chunks else np.zeros(0, POINT_DTYPE)
    return PartCloud(points, names, "world")


# --------------------------------------------------------------------------- support plane and instances


def fit_support_plane(
    depth_m: np.ndarray, camera: Camera | None = None, config: SceneConfig | None = None
) -> SupportPlane:
    """The dominant plane of a depth map and every pixel's height above it.

    RANSAC in inverse depth over pixel coordinates
    (:func:`affcorrs.foreground.fit_plane_inverse_depth`, no intrinsics needed) finds the
    table's inliers; with a ``camera`` they are back-projected and a metric 3D plane is
    fitted to them by least squares, so heights are distances to the plane; without one,
    heights are measured along the ray.

    Args:
        depth_m: ``(H, W)`` float metres, 0 / NaN invalid.
        camera: :class:`affcorrs.camera.Camera` or None.
    """
    cfg = config or SceneConfig()
    z = np.asarray(depth_m, np.float64)
    valid = np.isfinite(z) & (z > 0)
    if valid.sum() < 50:
        raise InputError(
            f"the target depth has only {int(valid.sum())} valid pixels",
            "pass a denser depth map registered to the target image",
        )
    r, c = np.nonzero(valid)
    rng = np.random.default_rng(0)
    pick = rng.choice(r.size, size=min(r.size, 4000), replace=False)
    p, _ = fit_plane_inverse_depth(
        c[pick].astype(float), r[pick].astype(float), z[r[pick], c[pick]], tol=cfg.plane_tol_m, iters=256, rng=rng
    )
    rows, cols = np.mgrid[0 : z.shape[0], 0 : z.shape[1]].astype(np.float64)
    plane_z = 1.0 / np.maximum(p[0] * cols + p[1] * rows + p[2], 1e-12)
    height = np.where(valid, plane_z - z, 0.0)  # along the ray, > 0 = closer than the table
    normal = None
    inl = valid & (np.abs(height) < cfg.plane_tol_m)
    if camera is not None and inl.sum() >= 3:
        ir, ic = np.nonzero(inl)
        sub = rng.choice(ir.size, size=min(ir.size, 20000), replace=False)
        P = camera.to_world(camera.backproject(ic[sub], ir[sub], z[ir[sub], ic[sub]]))
        centre = P.mean(0)
        n = np.linalg.svd(P - centre, full_matrices=False)[2][2]
        cam_centre = camera.T[:3, 3]
        if n @ (cam_centre - centre) < 0:
            n = -n
        W, _ = camera.world_points(z)
        height = np.zeros_like(z)
        height[valid] = (W - centre) @ n
        normal = n
        inl = valid & (np.abs(height) < cfg.plane_tol_m)
    res = height[inl]
    sigma = 1.4826 * float(np.median(np.abs(res - np.median(res)))) if res.size else 0.0
    margin = cfg.height_margin_m if cfg.height_margin_m is not None else max(0.004, 3.5 * sigma)
    return SupportPlane(height, valid, float(margin), normal)


def find_instances(
    image: np.ndarray,
    depth_m: np.ndarray | None = None,
    camera: Camera | None = None,
    foreground: np.ndarray | None = None,
    config: SceneConfig | None = None,
) -> tuple[list[Instance], np.ndarray, SupportPlane | None]:
    """Split the scene's foreground into object instances.

    Args:
        image: ``(H, W, 3)`` uint8.
        depth_m: ``(H, W)`` metres (0 / NaN invalid) or None.
        camera: for metric heights (optional).
        foreground: ``(H, W)`` bool scene foreground; default
            :func:`affcorrs.foreground.rgbd_foreground` with depth, else
            :func:`affcorrs.foreground.image_foreground`.

    Returns:
        instances (left to right by their first column), the foreground used, the plane (None
        without depth).
    """
    cfg = config or SceneConfig()
    H, W = image.shape[:2]
    min_px = max(cfg.min_instance_px, int(round(cfg.min_instance_frac * H * W)))
    plane = None
    if foreground is None:
        fg = (
            fgm.rgbd_foreground(image, np.nan_to_num(depth_m).astype(np.float32))
            if depth_m is not None
            else fgm.image_foreground(image)
        )
    else:
        fg = np.asarray(foreground, bool)
        if fg.shape != (H, W):
            raise InputError(
                f"target mask is {fg.shape[1]}x{fg.shape[0]} px, the image {W}x{H}", "pass a mask of the target's size"
            )
    labels = np.zeros((H, W), np.int32)
    if depth_m is not None:
        plane = fit_support_plane(depth_m, camera, cfg)
        above = plane.valid & (plane.height > plane.margin) & (plane.height < cfg.max_height_m)
        above = ndimage.binary_opening(above, np.ones((3, 3), bool))  # flying specks and noise
        if foreground is not None:
            above &= fg
        cores, n_cores = ndimage.label(above, np.ones((3, 3), bool))
        if n_cores:
            sizes = ndimage.sum_labels(np.ones_like(cores), cores, np.arange(1, n_cores + 1))
            keep = np.zeros(n_cores + 1, bool)
            keep[1:] = sizes >= min_px / 4  # a core may be a small tall part of a mostly flat object
            cores = np.where(keep[cores], cores, 0)
        region = fg | (cores > 0)
        comps, n = ndimage.label(region, np.ones((3, 3), bool))
        next_id = 1
        for j, sl in enumerate(ndimage.find_objects(comps), start=1):
            comp = comps[sl] == j
            ids = np.unique(cores[sl][comp])
            ids = ids[ids > 0]
            if ids.size == 0:
                labels[sl][comp] = next_id
                next_id += 1
                continue
            cc = np.where(comp, cores[sl], 0)
            # every pixel of the component takes the label of its nearest core pixel
            _, (ir, ic) = ndimage.distance_transform_edt(cc == 0, return_indices=True)
            near = cc[ir, ic]
            for k in ids:
                labels[sl][comp & (near == k)] = next_id
                next_id += 1
    else:
        labels, _ = ndimage.label(fg, np.ones((3, 3), bool))
    out: list[Instance] = []
    objs = ndimage.find_objects(labels)
    order = sorted(range(len(objs)), key=lambda i: (objs[i][1].start, objs[i][0].start) if objs[i] else (1 << 30, 0))
    for i in order:
        sl = objs[i]
        if sl is None:
            continue
        m = labels == i + 1
        npx = int(m.sum())
        if npx < min_px:
            log.debug("instance of %d px dropped (< %d)", npx, min_px)
            continue
        h = None
        src = "components"
        if plane is not None:
            hv = plane.height[m & plane.valid]
            h = float(np.quantile(hv, cfg.order_quantile)) if hv.size else 0.0
            src = "depth" if (m & (plane.height > plane.margin)).sum() >= min_px / 4 else "flat"
        out.append(Instance(len(out), m, (sl[0].start, sl[1].start, sl[0].stop, sl[1].stop), h, src))
    log.info("%d instance(s) (%s)", len(out), ", ".join(f"{o.id}: {int(o.mask.sum())} px {o.source}" for o in out))
    return out, fg, plane


# --------------------------------------------------------------------------- transfer and decision


def elongation(rows: np.ndarray, cols: np.ndarray) -> float | None:
    """Shape of a region, invariant to scale, rotation and translation: ``sqrt(l1 / l2)`` of
    the covariance eigenvalues ``l1 >= l2`` of its point coordinates (1 = no preferred axis,
    a disc or a square; 4 = a 4:1 bar).  None for fewer than 3 points or a degenerate line."""
    r = np.asarray(rows, np.float64)
    c = np.asarray(cols, np.float64)
    if r.size < 3:
        return None
    X = np.stack([r - r.mean(), c - c.mean()], 1)
    lo, hi = np.linalg.eigvalsh(X.T @ X / len(X))
    if not lo > 1e-12:
        return None
    return float(np.sqrt(hi / lo))


def fused_elongation(refs: Sequence[tuple[float | None, float]]) -> float | None:
    """The elongation a region fused from several supports is expected to have: the weighted
    geometric mean of their parts' elongations (``(elongation, fusion weight)`` pairs; the shape
    test compares ratios, so the mean is taken of logarithms).  Supports without an elongation
    are left out; None when none has one or the weights are all 0.

    >>> round(fused_elongation([(2.0, 0.5), (8.0, 0.5)]), 6)
    4.0
    """
    got = [(float(e), float(w)) for e, w in refs if e is not None and e > 0 and w > 0]
    tot = sum(w for _, w in got)
    if not got or tot <= 0:
        return None
    return float(np.exp(sum(w * np.log(e) for e, w in got) / tot))


def shape_ratio(region: float | None, support: float | None) -> float | None:
    """The larger of two elongations over the smaller (1 = the same shape); None if either is None."""
    if region is None or support is None:
        return None
    return float(max(region, support) / min(region, support))


def buddy_shares(
    support_desc: torch.Tensor | np.ndarray,
    query: torch.Tensor | np.ndarray,
    instance_desc: list[Any],
    chunk: int = 4096,
) -> tuple[list[float], list[int]]:
    """The joint best-buddy share of every instance: the support part's patches compete for
    the scene's patches (the paper's cyclic consistency, Section 3.1, at patch level).

    A support-part patch ``q`` goes to its most similar patch ``t`` among the foreground
    patches of *all* instances together; it counts for the instance owning ``t`` when the
    cycle closes, i.e. ``t``'s most similar patch in the whole support image is a part patch.
    An instance's share is its count over the number of part patches, so the shares of a
    scene sum to at most 1 and a distractor that only looks like the part a little loses its
    patches to the objects that look like it more.

    Args:
        support_desc: ``(N_R, D)`` unit-norm descriptors of every support patch.
        query: ``(N_R,)`` bool the part's patches.
        instance_desc: per instance ``(N_i, D)`` unit-norm descriptors of its foreground patches.

    Returns:
        (shares, counts), one per instance.
    """
    import torch

    R = torch.as_tensor(support_desc, dtype=torch.float32)
    Q = torch.as_tensor(query, dtype=torch.bool)
    n_q = int(Q.sum())
    k = len(instance_desc)
    if n_q == 0 or k == 0:
        return [0.0] * k, [0] * k
    T = torch.cat([torch.as_tensor(d, dtype=torch.float32) for d in instance_desc])
    owner = torch.cat([torch.full((len(d),), i, dtype=torch.long) for i, d in enumerate(instance_desc)])
    if len(T) == 0:
        return [0.0] * k, [0] * k
    Rq = R[Q]
    best_t = torch.cat([(Rq[i : i + chunk] @ T.T).argmax(1) for i in range(0, len(Rq), chunk)])
    uniq, inv = torch.unique(best_t, return_inverse=True)
    back = (T[uniq] @ R.T).argmax(1)  # each reached scene patch -> its support patch
    closes = Q[back][inv]
    counts = torch.bincount(owner[best_t][closes], minlength=k)
    return [float(c) / n_q for c in counts.tolist()], [int(c) for c in counts.tolist()]


def object_decision(
    rule: str,
    likely: tuple[bool, str | None],
    ratio: float | None,
    share: float | None,
    tolerance: float,
    min_share: float,
    memory_share: float | None = None,
    min_memory_share: float = 0.5,
    concave: float | None = None,
    min_concavity: float = 0.2,
) -> tuple[bool, str | None]:
    """One part on one object: the likely-match verdict ``likely`` (:func:`part_match`), then
    the object-level tests of ``rule`` (:data:`OBJECT_RULES`).

    ``shape``: the region's elongation and the support part's agree within the factor
    ``tolerance`` (``ratio`` <= ``tolerance``; an empty region fails).  ``buddies``: the
    joint best-buddy ``share`` is at least ``min_share``.  ``memory``: the memory's k-NN vote
    ``memory_share`` is at least ``min_memory_share`` (None: no memory, fails).  ``concave``: the
    region's :func:`concavity` is at least ``min_concavity`` (None: no depth, fails).
    ``likely-match``: no further test.
    """
    if rule not in OBJECT_RULES:
        raise ConfigError(
            f"object_rule must be one of {list(OBJECT_RULES)}, not {rule!r}",
            "choose a rule of OBJECT_RULES (--object-rule)",
        )
    ok, why = likely
    if not ok:
        return ok, why
    if "shape" in rule and (ratio is None or ratio > tolerance):
        return False, (
            "the region has no shape to compare"
            if ratio is None
            else f"the region's shape differs from the support part's (elongation ratio {ratio:.2f} > {tolerance:g})"
        )
    if "buddies" in rule and not (share is not None and share >= min_share):
        return False, (
            f"too few of the support part's patches are best buddies on it (share {share or 0.0:.3f} < {min_share:g})"
        )
    if "memory" in rule and not (memory_share is not None and memory_share >= min_memory_share):
        return False, (
            "no memory to vote (the memory rules need --support auto)"
            if memory_share is None
            else f"its nearest views in the memory are mostly objects without the part "
            f"(share {memory_share:.2f} < {min_memory_share:g})"
        )
    if "concave" in rule and not (concave is not None and concave >= min_concavity):
        return False, (
            "no depth to tell a hollow from a dome"
            if concave is None
            else f"the region is not below the object's top (concavity {concave:.2f} < {min_concavity:g})"
        )
    return True, None


def concavity(region: np.ndarray, height: np.ndarray, valid: np.ndarray, top: float | None) -> float | None:
    """How far a region lies below its object's top: ``(top - median height of the region) / top``
    (0 = the region is the object's top, as on a ball; near 1 = at the table, as a bowl's inside).

    Args:
        region: ``(H, W)`` bool part region.
        height: ``(H, W)`` heights above the support plane (metres).
        valid: ``(H, W)`` bool pixels with a height.
        top: the object's robust top height (:attr:`Instance.height`).

    Returns:
        The concavity, or None without a top, or with fewer than 3 valid region pixels.
    """
    if top is None or not top > 0:
        return None
    h = height[region & valid]
    if h.size < 3:
        return None
    return float((top - np.median(h)) / top)


def skill_region(
    skill: str, mask: np.ndarray, plane: SupportPlane | None, config: SceneConfig | None = None
) -> np.ndarray:
    """The pixels of a part region a skill acts on.

    A ``grasp`` (a top grasp, closing the fingers across the region) acts on the region's
    pixels that stand above the support plane (``plane.height > plane.margin``): a blade or a
    scoop lying flat on the table gives the fingers nothing to close on, and a region spread
    from a handle onto a blade would otherwise put the grasp between the two.  When fewer than
    ``min_instance_px / 4`` pixels stand (a flat object), or without a plane, or with
    ``grasp_standing`` off, or for any other skill, the whole region.
    """
    cfg = config or SceneConfig()
    if skill != "grasp" or plane is None or not cfg.grasp_standing:
        return mask
    standing = mask & plane.valid & (plane.height > plane.margin)
    return standing if standing.sum() >= cfg.min_instance_px / 4 else mask


def _part_elongations(support: Support | Mapping[str, Support], names: Sequence[str]) -> dict[str, float | None]:
    """Part -> :func:`elongation` of the support part's patches (the shape test's reference), from
    one support or from each part's own (part -> Support)."""
    out: dict[str, float | None] = {}
    for n in names:
        sup = support if isinstance(support, Support) else support[n]
        grid_c = sup.features.grid.centers().numpy()
        qn = sup.parts[n].query.numpy()
        out[n] = elongation(grid_c[qn, 0], grid_c[qn, 1])
    return out


def crop_box(bbox: tuple[int, int, int, int], shape: tuple[int, int], margin: float) -> tuple[int, int, int, int]:
    """The crop an object is transferred on: its ``(r0, c0, r1, c1)`` box grown by ``margin``
    times its longer side plus 8 px, clipped to the image ``shape``."""
    r0, c0, r1, c1 = bbox
    g = int(np.ceil(margin * max(r1 - r0, c1 - c0))) + 8
    return max(0, r0 - g), max(0, c0 - g), min(shape[0], r1 + g), min(shape[1], c1 + g)


@dataclass
class SceneSupport:
    """A support prepared for scenes: ``support`` (full model) and, when the model has the
    geometry term, ``decision_model`` / ``decision_support`` (geometry off) for the decision."""

    support: Support
    decision_model: AffCorrs | None = None
    decision_support: Support | None = None

    def __post_init__(self) -> None:
        if (self.decision_model is None) != (self.decision_support is None):
            raise ValueError("a SceneSupport takes a decision model and its support together, or neither")


@dataclass
class ObjectTransferred:
    """What an :data:`ObjectTransfer` returns for one object: ``result`` (the masks),
    ``decision`` (the scores that decide, see the module docstring), ``support`` (whose part
    shapes the shape test compares with: one Support, or part -> Support), ``memory_share`` (part -> the memory's k-NN vote) and
    ``supports`` (part -> the memory's supports that took part)."""

    result: TransferResult
    decision: TransferResult
    support: Support | Mapping[str, Support]
    memory_share: dict[str, float] | None = None
    supports: dict[str, tuple[FusedSupport, ...]] | None = None
    #: part -> every fused support with its fusion weight (memory mode), for
    #: ``SceneConfig.shape_reference = "fused"``
    shape_refs: dict[str, list[tuple[Support, float]]] | None = None


#: Transfers the parts to one object, given its features and its prepared target (memory
#: mode, :func:`scene_transfer`); None = the one support of :func:`transfer_scene`.
ObjectTransfer = Callable[[ImageFeatures, Target, "np.ndarray | None"], ObjectTransferred]


def object_rule_text(object_rule: str, rule_by_skill: Sequence[Sequence[str]] = ()) -> str:
    """The object-level rules as ``--object-rule`` reads them (``shape,contain=shape+concave``):
    ``object_rule`` first, then each ``(skill, rule)`` of ``rule_by_skill`` as ``skill=rule``."""
    return ",".join([object_rule, *(f"{sk}={r}" for sk, r in rule_by_skill)])


def decision_model(model: AffCorrs) -> AffCorrs:
    """The model whose scores decide: ``model`` with ``geometry_weight = 0`` (same backbone
    object, no second load), or ``model`` itself when it has no geometry term.

    The decision reads only its cluster scores (never its masks), so the second model runs no
    CRF: ``crf = False`` changes its masks alone (the CRF refines masks after the scores)."""
    if float(getattr(model.config, "geometry_weight", 0.0)) == 0.0:
        return model
    return type(model)(model.backbone, model.config.replace(geometry_weight=0.0, crf=False), model.backbone_name)


def scene_transfer(
    memory: Memory,
    parts: Sequence[str],
    settings: MemorySettings | None = None,
    decision: Memory | None = None,
) -> ObjectTransfer:
    """The per-object transfer of :func:`transfer_scene` in memory mode: each object retrieves
    its own supports per part (on its own descriptor) and their scores are fused
    (:meth:`affcorrs.memory.Memory.transfer`), and the memory's k-NN vote
    (:meth:`~affcorrs.memory.Memory.vote`, ``settings.vote_k`` neighbours, negatives included) is
    recorded for the ``memory`` object rules.

    Args:
        memory: the memory of the full model (its masks).
        settings: the transfers' settings (default: the memory's; the scene step's defaults are
            :meth:`MemorySettings.scene`); re-ranking is made by the full model.
        decision: the memory of the deciding model (:func:`decision_model`, via
            :meth:`~affcorrs.memory.Memory.derived`), which transfers from the views the full
            model fused; None: the full model decides.

    Raises:
        InputError: a memory of the ``cls`` descriptor (one token for the whole scene image
        cannot tell its objects apart).
    """
    if memory.descriptor != "pooled":
        raise InputError(
            f"the scene step needs the pooled descriptor, not {memory.descriptor!r}: the objects of a "
            "scene share one image and so one class token",
            "build the Memory with MemorySettings(descriptor='pooled') (the default)",
        )
    s = memory.settings_for(settings)  # refused here, not per object
    plain = s.replace(rerank="sim")

    def run(feats: ImageFeatures, tgt: Target, depth: np.ndarray | None) -> ObjectTransferred:
        mt = MemoryTarget(tgt, target_descriptor(feats, tgt), feats)
        out = memory.transfer(mt, parts, s)
        fused = {p: out.supports(p) for p in parts}
        if decision is None:
            dec = out.result
        else:
            dtgt = decision.model.prepare_target(feats, tgt.foreground_pixels(), depth=depth)
            chosen = {p: out.parts[p].ranking() for p in parts}
            dec = decision.transfer(MemoryTarget(dtgt, mt.descriptor, feats), parts, plain, rankings=chosen).result
        ref = {p: memory.support(fused[p][0].entry, fused[p][0].view) for p in parts}
        votes = {p: float(memory.vote(mt, p, s.vote_k)["share"]) for p in parts}
        shape_refs = {p: [(memory.support(f.entry, f.view), f.weight) for f in fused[p]] for p in parts}
        return ObjectTransferred(out.result, dec, ref, votes, fused, shape_refs)

    return run


def prepare_scene_support(
    model: AffCorrs,
    image: ImageSource | ImageFeatures,
    parts: Mapping[str, Any],
    depth: DepthSource | None = None,
    decision: str = "appearance",
) -> SceneSupport:
    """``model.prepare_support`` for :func:`transfer_scene`, plus the decision model's support."""
    if decision not in ("appearance", "scores"):
        raise ConfigError(f"decision must be 'appearance' or 'scores', not {decision!r}", "use --decision appearance")
    sup = model.prepare_support(image, parts=dict(parts), depth=depth)
    dm = decision_model(model) if decision == "appearance" else model
    if dm is model:
        return SceneSupport(sup)
    return SceneSupport(sup, dm, dm.prepare_support(image, parts=dict(parts), depth=depth))


def transfer_scene(
    model: AffCorrs,
    support: SceneSupport | Support | None,
    image: np.ndarray,
    depth_m: np.ndarray | None = None,
    camera: Camera | None = None,
    foreground: np.ndarray | None = None,
    skills: Mapping[str, str] | None = None,
    config: SceneConfig | None = None,
    skill_config: SkillConfig | None = None,
    object_transfer: ObjectTransfer | None = None,
    parts: Sequence[str] | None = None,
) -> SceneResult:
    """Transfer every support part to every object of a scene and run the bound skills.

    Args:
        model: :class:`affcorrs.AffCorrs`.
        support: :func:`prepare_scene_support` (decides on appearance scores), or a plain
            ``model.prepare_support`` result (decides on the full model's scores).
        image: ``(H, W, 3)`` uint8 target scene.
        depth_m: ``(H, W)`` metres registered to ``image`` (instances by height above the
            support plane, the depth cue, the skills); None = connected components, no skills.
        camera: :class:`affcorrs.camera.Camera` (needed by the skills).
        foreground: optional ``(H, W)`` bool scene foreground.
        skills: part name -> skill name (:func:`affcorrs.skillnames.bind`); default the bindings.
        object_transfer: memory mode (:func:`scene_transfer`): each object's
            parts come from it (its own supports, fused) instead of ``support`` (then None);
            the joint best-buddy shares need one support and are not computed.
        parts: the part names in memory mode.

    Returns:
        SceneResult; accepted objects carry an ``order`` (1 = first to execute).
    """
    import time

    t0 = time.perf_counter()
    cfg = config or SceneConfig()
    img = np.asarray(image)
    H, W = img.shape[:2]
    if depth_m is not None and np.asarray(depth_m).shape != (H, W):
        raise InputError(
            f"target depth is {np.asarray(depth_m).shape[1]}x{np.asarray(depth_m).shape[0]} px, "
            f"the target image {W}x{H} px",
            "the depth map must be registered to the image",
        )
    instances, fg, plane = find_instances(img, depth_m, camera, foreground, cfg)
    t1 = time.perf_counter()
    sup: Support | None
    if object_transfer is not None:
        if support is not None or not parts:
            raise InputError(
                "memory mode takes parts and no support", "pass object_transfer=..., parts=[...] and support=None"
            )
        sup, dmodel, dsup = None, None, None
        names = list(parts)
    else:
        if support is None:
            raise InputError("no support given", "pass a prepared support, or object_transfer=... (memory mode)")
        if isinstance(support, SceneSupport):
            sup, dmodel, dsup = support.support, support.decision_model, support.decision_support
        else:
            sup, dmodel, dsup = support, None, None
        names = list(sup.parts)
    binding = dict(skills) if skills is not None else bind(names)
    dsup_or_sup = sup if dsup is None else dsup
    done: list[tuple[Instance, tuple[int, int, int, int], np.ndarray, ObjectTransferred, Any]] = []
    objects: list[ObjectResult] = []
    for inst in instances:
        r0, c0, r1, c1 = crop_box(inst.bbox, (H, W), cfg.crop_margin)
        crop = np.ascontiguousarray(img[r0:r1, c0:c1])
        cmask = inst.mask[r0:r1, c0:c1]
        cdepth = None if depth_m is None else np.nan_to_num(np.asarray(depth_m, np.float32)[r0:r1, c0:c1])
        if cdepth is not None and not (cdepth > 0).any():
            cdepth = None
        try:
            # one backbone pass per object; each model clusters it in its own similarity
            feats = model.describe(crop, name=f"object {inst.id}", depth=cdepth)
            tgt = model.prepare_target(feats, cmask, depth=cdepth)
            if object_transfer is not None:
                got = object_transfer(feats, tgt, cdepth)
                fg_desc = None
            else:
                assert sup is not None and dsup_or_sup is not None  # a support is given without object_transfer
                res = model.transfer(sup, tgt)
                dtgt = tgt if dmodel is None else dmodel.prepare_target(feats, cmask, depth=cdepth)
                dec = res if dmodel is None or dsup is None else dmodel.transfer(dsup, dtgt)
                got = ObjectTransferred(res, dec, dsup_or_sup)
                fg_desc = feats.desc[dtgt.foreground].clone()
        except InputError as exc:  # e.g. an instance smaller than one patch at the load size
            failure = f"cannot transfer to this object: {exc.message}"
            objects.append(ObjectResult(inst, {}, False, failure))
            continue
        done.append((inst, (r0, c0, r1, c1), cmask, got, fg_desc))
        objects.append(ObjectResult(inst, {}, False, None))
    # the object-level tests: the support part's shape, the joint best buddies of the scene
    shares: dict[str, tuple[list[float | None], list[int | None]]] = {}
    for n in names:
        if dsup_or_sup is not None:
            sh, cnt = buddy_shares(dsup_or_sup.desc.app, dsup_or_sup.parts[n].query, [d[4] for d in done])
            shares[n] = (list(sh), list(cnt))
        else:  # memory mode: each object has its own supports, so no joint competition
            shares[n] = ([None] * len(done), [None] * len(done))
    by_id = {o.instance.id: o for o in objects}
    for j, (inst, (r0, c0, r1, c1), cmask, got, _) in enumerate(done):
        res, dec = got.result, got.decision
        refs = got.shape_refs if cfg.shape_reference == "fused" else None
        if refs is None:  # one support, or the first support's part
            sup_elong = _part_elongations(got.support, names)
        else:
            sup_elong = {n: fused_elongation([(_part_elongations(s, [n])[n], w) for s, w in refs[n]]) for n in names}
        part_matches: dict[str, PartMatch] = {}
        for n in names:
            full = np.zeros((H, W), bool)
            full[r0:r1, c0:c1] = res.masks[n] & cmask
            cs = np.asarray(dec.cluster_scores[n])
            best = float(cs.max()) if cs.size else 0.0
            likely = part_match(best, float(dec.background_energy), int(full.sum()))
            rr, cc = np.nonzero(full)
            el = elongation(rr, cc)
            ratio = shape_ratio(el, sup_elong[n])
            share, count = shares[n][0][j], shares[n][1][j]
            mshare = None if got.memory_share is None else got.memory_share.get(n)
            conc = None if plane is None else concavity(full, plane.height, plane.valid, inst.height)
            ok, why = object_decision(
                cfg.rule_for(binding.get(n)),
                likely,
                ratio,
                share,
                cfg.shape_tolerance,
                cfg.min_buddy_share,
                mshare,
                cfg.min_memory_share,
                conc,
                cfg.min_concavity,
            )
            fcs = np.asarray(res.cluster_scores[n])
            pm = PartMatch(
                full if ok else np.zeros((H, W), bool),
                res.scores[n].astype(np.float32),
                best,
                float(dec.background_energy),
                ok,
                why,
                binding.get(n),
                full_best_score=float(fcs.max()) if fcs.size else 0.0,
                full_pixels=int(full.sum()),
                likely_match=likely[0],
                elongation=el,
                support_elongation=sup_elong[n],
                shape_ratio=ratio,
                buddy_share=share,
                buddies=count,
                memory_share=mshare,
                concavity=conc,
                supports=None if got.supports is None else got.supports.get(n),
                crop=(r0, c0, r1, c1),
            )
            part_matches[n] = pm
        accepted = any(p.accepted for p in part_matches.values())
        reason = (
            None
            if accepted
            else "no match for any part: " + "; ".join(f"{n}: {p.reason}" for n, p in part_matches.items())
        )
        o = by_id[inst.id]
        o.parts, o.accepted, o.reason = part_matches, accepted, reason
    t2 = time.perf_counter()
    # skills
    for o in objects:
        for n, p in o.parts.items():
            if not (o.accepted and p.accepted and p.skill):
                continue
            if depth_m is None or camera is None:
                p.skill_error = "no depth or camera: skills need both"
                continue
            act = skill_region(p.skill, p.mask, plane, cfg)
            p.skill_pixels = int(act.sum())
            try:
                out = run_skill(
                    p.skill,
                    act,
                    np.asarray(depth_m, np.float64),
                    camera,
                    part=f"{n} of object {o.instance.id}",
                    config=skill_config,
                )
                p.skill_output = out.to_dict()
            except SkillError as exc:
                p.skill_error = exc.message
                log.warning("object %d: %s", o.instance.id, exc.message)
    # order: highest first (paper: next grasp at the highest point); else the best score
    acc = [o for o in objects if o.accepted]
    if plane is not None:
        acc.sort(key=lambda o: -(o.instance.height or 0.0))
    else:
        acc.sort(key=lambda o: -max(p.best_score for p in o.parts.values()))
    for k, o in enumerate(acc, start=1):
        o.order = k
    return SceneResult(
        objects, plane, fg, {"instances": t1 - t0, "transfer": t2 - t1, "skills": time.perf_counter() - t2}
    )


# --------------------------------------------------------------------------- several views


@dataclass
class SceneView:
    """One RGB-D view of a scene and its scene step: ``result`` (:func:`transfer_scene` on it),
    ``depth_m`` ``(H, W)`` metres, ``camera`` (with its camera-to-world pose), ``name``."""

    result: SceneResult
    depth_m: np.ndarray
    camera: Camera
    name: str = "view"

    def labels(self, parts: Sequence[str]) -> ViewLabels:
        """The view as :class:`~affcorrs.skills.fusion.ViewLabels`: its instances, and per part
        score 1 on the part's region of every accepted object, 0 elsewhere."""
        shape = np.shape(self.depth_m)
        inst = np.full(shape, -1, np.int32)
        scores = {n: np.zeros(shape, np.float32) for n in parts}
        for o in self.result.objects:
            inst[o.instance.mask] = o.instance.id
            for n, p in o.parts.items():
                if o.accepted and p.accepted and n in scores:
                    scores[n][p.mask] = 1.0
        return ViewLabels(np.asarray(self.depth_m, np.float64), self.camera, inst, scores, self.name)

    def world_plane(self) -> Plane | None:
        """The view's support plane in world coordinates (None without a metric plane)."""
        sp = self.result.plane
        if sp is None or sp.normal is None or not sp.valid.any():
            return None
        P, px = self.camera.world_points(np.asarray(self.depth_m, np.float64), sp.valid)
        offset = float(np.median(P @ sp.normal - sp.height[px[:, 0], px[:, 1]]))
        return Plane(np.asarray(sp.normal, np.float64), offset, sp.margin)


def fuse_scenes(
    views: Sequence[SceneView],
    skills: Mapping[str, str | None],
    fusion: FusionConfig | None = None,
    skill_config: SkillConfig | None = None,
) -> SceneResult:
    """Several views' scene steps fused in 3D (:func:`affcorrs.skills.fusion.fuse_views`, the
    first view's support plane): the objects and skills of the fused cloud, drawn in the first view
    (an object's mask there: its instances in that view; a part's: the pixels of its part voxels).

    Args:
        views: the views, each with its :func:`transfer_scene` result; the first one draws.
        skills: part -> skill name (None: none).
    """
    import time

    t0 = time.perf_counter()
    parts = list(skills)
    cloud = fuse_views([v.labels(parts) for v in views], skills, views[0].world_plane(), fusion, skill_config)
    first = views[0].result
    shape = np.shape(views[0].depth_m)
    px, vox = cloud.view_points[0]
    objects = []
    for fo in cloud.objects:
        mask = np.zeros(shape, bool)
        on_first = cloud.object_pixels(0, fo.id)
        mask[on_first[:, 0], on_first[:, 1]] = True
        rows, cols = np.nonzero(mask)
        bbox = (
            (int(rows.min()), int(cols.min()), int(rows.max()) + 1, int(cols.max()) + 1) if rows.size else (0, 0, 0, 0)
        )
        pms = {}
        for n in parts:
            pm = np.zeros(shape, bool)
            on = np.isin(vox, fo.parts[n])
            pm[px[on, 0], px[on, 1]] = True
            pms[n] = PartMatch(
                pm,
                np.zeros((1, 1), np.float32),
                fo.votes[n],
                cloud.config.min_score,
                fo.accepted[n],
                fo.reason.get(n),
                skills[n],
                skill_output=fo.skills.get(n),
                skill_error=fo.skill_errors.get(n),
                skill_pixels=fo.skill_points.get(n),
            )
        why = (
            None
            if fo.any_accepted
            else "no match for any part: " + "; ".join(f"{n}: {r}" for n, r in fo.reason.items())
        )
        objects.append(
            ObjectResult(Instance(fo.id, mask, bbox, fo.height, "fused"), pms, fo.any_accepted, why, fo.order)
        )
    seconds = {k: sum(v.result.seconds.get(k, 0.0) for v in views) for k in ("instances", "transfer", "skills")}
    seconds["fusion"] = time.perf_counter() - t0
    return SceneResult(objects, first.plane, first.foreground, seconds, fused=cloud)
