"""Several RGB-D views of one scene fused in 3D: part scores lifted to world points, voted on a
voxel grid, objects and skills on the fused cloud.

Each view brings its scene step as arrays (:class:`ViewLabels`): its depth (metres), its camera
with a camera-to-world pose, an instance map and, per part, the part's score per pixel (the
accepted part regions: 1 inside, 0 outside; any score in [0, 1] works).  :func:`fuse_views`

1. lifts every instance pixel with valid depth to a world point and puts the points of all views
   on one voxel grid (``voxel_m``); a voxel's position is the mean of its points;
2. decides which views *see* each voxel: a view that put a point in it, or one into whose image
   the voxel projects with a depth agreeing within ``depth_tol_m`` (a view whose depth there is
   nearer, e.g. an occluder, does not see it; one that sees the table beyond it does, and votes
   "not a part");
3. gives each voxel, per part, the visibility-weighted mean of the views' scores: the mean of a
   view's own points' scores in the voxel, else its score at the projected pixel;
4. splits each view's instances into their 26-connected parts on the grid (one view's instance
   may join an occluder and what it hides, far apart in depth), and links such parts of different
   views into one object when they share at least ``link_overlap`` of the smaller one's voxels
   (union-find, so an object seen by three views is one object); each voxel goes to the object whose
   parts put the most points in it;
5. accepts an object for a part when the views found the part on it by a visibility-weighted share
   of at least ``min_score``: each view votes yes when it has a point of the part on the object,
   weighted by the share of the object's candidate part voxels (any view's score above 0) that it
   sees (a view in which the region is hidden abstains), and takes as the part's cloud its voxels whose fused
   score is at least ``min_score``; the skill bound to the part acts on those voxels (a ``grasp``
   on those standing above the support plane, as in the one-view scene step), highest object first.

A view in which the part is hidden contributes nothing where it does not see, so the views that
see the part decide there; a distractor accepted by one view of three is outvoted.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..errors import ConfigError, InputError, SkillError
from .points import SkillConfig
from .registry import run_point_skill

log = logging.getLogger(__name__)

__all__ = ["FusedCloud", "FusedObject", "FusionConfig", "Plane", "ViewLabels", "fuse_views"]


@dataclass(frozen=True)
class FusionConfig:
    """Constants of the fusion (physical sizes and vote shares, none fitted).

    Attributes:
        voxel_m: side of the voxel grid's cells, metres (5 mm: a few pixels of a table-top camera
            at 0.6 m, well below a handle's width).
        depth_tol_m: a view sees a voxel when its depth at the voxel's pixel is within this of the
            voxel's depth in that camera (metres; a sensor's noise and a voxel's size).
        min_score: a voxel is a part voxel, and an object has a part, when at least this share of
            the views that see it say so (0.5: at least half).
        link_overlap: two views' instances are one object when they share at least this share of
            the smaller one's voxels.
        order_quantile: quantile of an object's voxel heights used as its top (robust maximum).
        split_m: cell of the grid on which one view's instance is split into 26-connected parts
            (metres; parts with no chain of points closer than about this are apart: 1 cm, below the
            3.5 cm between the simulator's objects, above a view's point spacing at a metre).
    """

    voxel_m: float = 0.005
    depth_tol_m: float = 0.01
    min_score: float = 0.5
    link_overlap: float = 0.2
    order_quantile: float = 0.95
    split_m: float = 0.01

    def __post_init__(self) -> None:
        for k in ("voxel_m", "depth_tol_m", "split_m"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{k} must be a positive number of metres, not {v!r}", "e.g. --voxel 0.005")
        for k in ("min_score", "link_overlap", "order_quantile"):
            v = getattr(self, k)
            if not (0.0 < v <= 1.0):
                raise ConfigError(f"{k} must be in (0, 1], not {v!r}", "use the defaults of FusionConfig")


@dataclass
class Plane:
    """The support plane in world coordinates: points ``x`` with ``x @ normal - offset = 0``;
    ``margin`` (metres) the height that makes a point stand above it."""

    normal: np.ndarray
    offset: float
    margin: float

    def height(self, points: np.ndarray) -> np.ndarray:
        """``(n,)`` heights of ``(n, 3)`` world points above the plane."""
        return np.asarray(points, np.float64) @ self.normal - self.offset


@dataclass
class ViewLabels:
    """One view's scene step as arrays.

    Attributes:
        depth_m: ``(H, W)`` float metres (0 / NaN invalid).
        camera: intrinsics and camera-to-world pose (world z up).
        instances: ``(H, W)`` int instance id per pixel (-1 none).
        scores: part -> ``(H, W)`` float in [0, 1] (or bool): the part's score per pixel.
        name: the view's name for messages.
    """

    depth_m: np.ndarray
    camera: Camera
    instances: np.ndarray
    scores: Mapping[str, np.ndarray]
    name: str = "view"

    def __post_init__(self) -> None:
        shape = np.shape(self.depth_m)
        bad = {k: np.shape(v) for k, v in {"instances": self.instances, **self.scores}.items() if np.shape(v) != shape}
        if len(shape) != 2 or bad:
            raise InputError(
                f"{self.name}: depth is {shape}, but {', '.join(f'{k} {s}' for k, s in bad.items()) or 'not 2-D'}",
                "give every map of a view at the view's image size",
            )


@dataclass
class FusedObject:
    """One object of the fused cloud.

    Attributes:
        id: index in :attr:`FusedCloud.objects`.
        members: ``(view, instance id)`` of every view's instance of the object.
        voxels: ``(m,)`` indices of its voxels in the cloud.
        votes: part -> the views' visibility-weighted share that found the part on it.
        parts: part -> ``(k,)`` indices of its part voxels (empty when not accepted).
        accepted: part -> the part's verdict; ``reason`` part -> why not.
        height: robust top above the plane (metres; world z without a plane; None: no voxel).
        order: execution order (1 = first) of an accepted object.
        skills: part -> the skill's ``to_dict()``; ``skill_errors`` part -> its SkillError message.
    """

    id: int
    members: list[tuple[int, int]]
    voxels: np.ndarray
    votes: dict[str, float] = field(default_factory=dict)
    parts: dict[str, np.ndarray] = field(default_factory=dict)
    accepted: dict[str, bool] = field(default_factory=dict)
    reason: dict[str, str] = field(default_factory=dict)
    height: float | None = None
    order: int | None = None
    skills: dict[str, dict] = field(default_factory=dict)
    skill_errors: dict[str, str] = field(default_factory=dict)
    skill_points: dict[str, int] = field(default_factory=dict)

    @property
    def any_accepted(self) -> bool:
        return any(self.accepted.values())

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "views": [{"view": v, "instance": i} for v, i in self.members],
            "voxels": int(len(self.voxels)),
            "height_m": self.height,
            "accepted": self.any_accepted,
            "order": self.order,
            "parts": {
                n: {
                    "accepted": self.accepted[n],
                    "reason": self.reason.get(n),
                    "view_vote": self.votes[n],
                    "voxels": int(len(self.parts[n])),
                    "skill_points": self.skill_points.get(n),
                    "skill_output": self.skills.get(n),
                    "skill_error": self.skill_errors.get(n),
                }
                for n in self.votes
            },
        }


@dataclass
class FusedCloud:
    """The fused cloud of :func:`fuse_views`.

    Attributes:
        points: ``(m, 3)`` world metres, each voxel's mean point.
        scores: part -> ``(m,)`` fused score (visibility-weighted mean over the views).
        seen: ``(m,)`` number of views that see each voxel.
        object: ``(m,)`` object index of each voxel (-1: only specks of foreground put points in it).
        objects: the objects.
        view_points: per view ``(pixels (n, 2) int row, col; voxel (n,) int)`` of its lifted points.
        config: the fusion's constants.
    """

    points: np.ndarray
    scores: dict[str, np.ndarray]
    seen: np.ndarray
    object: np.ndarray
    objects: list[FusedObject]
    view_points: list[tuple[np.ndarray, np.ndarray]]
    config: FusionConfig

    def object_pixels(self, view: int, obj: int) -> np.ndarray:
        """``(n, 2)`` int (row, col) of view ``view``'s points in object ``obj``'s voxels."""
        px, vox = self.view_points[view]
        return px[self.object[vox] == obj]

    @property
    def accepted(self) -> list[FusedObject]:
        """Accepted objects in execution order."""
        return sorted((o for o in self.objects if o.any_accepted), key=lambda o: o.order or 0)

    def part_voxels(self, part: str) -> np.ndarray:
        """``(m,)`` bool: the part voxels of the accepted objects."""
        out = np.zeros(len(self.points), bool)
        for o in self.objects:
            if o.accepted.get(part):
                out[o.parts[part]] = True
        return out

    def summary(self) -> dict:
        return {
            "voxels": int(len(self.points)),
            "voxel_m": self.config.voxel_m,
            "depth_tol_m": self.config.depth_tol_m,
            "min_score": self.config.min_score,
            "views_per_voxel": {str(k): int(c) for k, c in zip(*np.unique(self.seen, return_counts=True))},
        }


def _lift(v: ViewLabels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points ``(n, 3)``, pixels ``(n, 2)`` and instance ids ``(n,)`` of a view's instance pixels."""
    z = np.asarray(v.depth_m, np.float64)
    inst = np.asarray(v.instances)
    P, px = v.camera.world_points(z, inst >= 0)
    return P, px, inst[px[:, 0], px[:, 1]].astype(np.int64)


def _sees(v: ViewLabels, P: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which of ``(m, 3)`` world points view ``v`` sees, and their pixel rows and columns there."""
    H, W = np.shape(v.depth_m)
    c = v.camera.to_camera(P)
    uv = v.camera.project(P)
    ok = np.isfinite(uv).all(1)
    col = np.where(ok, np.rint(np.nan_to_num(uv[:, 0])), -1).astype(np.int64)
    row = np.where(ok, np.rint(np.nan_to_num(uv[:, 1])), -1).astype(np.int64)
    ok &= (col >= 0) & (col < W) & (row >= 0) & (row < H)
    d = np.zeros(len(P))
    d[ok] = np.asarray(v.depth_m, np.float64)[row[ok], col[ok]]
    ok &= np.isfinite(d) & (d > 0) & (np.abs(d - c[:, 2]) <= tol)
    return ok, row, col


def _find(parent: list[int], a: int) -> int:
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


def _components(points: np.ndarray, cell: float, view: np.ndarray, inst: np.ndarray) -> np.ndarray:
    """Per point of ``(n, 3)`` ``points``: its part of its view's instance, the 26-connected
    components of the instance's points on a grid of ``cell`` metres."""
    from scipy import ndimage

    out = np.zeros(len(points), np.int64)
    cells = np.floor(points / cell).astype(np.int64)
    for v, i in {(int(a), int(b)) for a, b in zip(view, inst)}:
        sel = np.nonzero((view == v) & (inst == i))[0]
        uk, back = np.unique(cells[sel], axis=0, return_inverse=True)
        k = uk - uk.min(0)
        grid = np.zeros(tuple(k.max(0) + 1), bool)
        grid[tuple(k.T)] = True
        lab, _ = ndimage.label(grid, np.ones((3, 3, 3), bool))
        out[sel] = lab[tuple(k.T)][back.reshape(-1)]
    return out


def fuse_views(
    views: Sequence[ViewLabels],
    skills: Mapping[str, str | None],
    plane: Plane | None = None,
    config: FusionConfig | None = None,
    skill_config: SkillConfig | None = None,
) -> FusedCloud:
    """Fuse the views' part scores on a voxel grid, find the objects, run the bound skills.

    Args:
        views: the views (every camera with its pose, one world frame).
        skills: part -> skill name (None: no skill); its keys are the parts fused.
        plane: the support plane (the grasp's standing points, the objects' heights and order);
            None: heights are world z and a grasp acts on all its part voxels.
        config: :class:`FusionConfig`.
        skill_config: the skills' constants.

    Returns:
        The fused cloud with its objects, skills run and ordered.

    Raises:
        InputError: no view, a view without a part's scores.
    """
    cfg = config or FusionConfig()
    scfg = skill_config or SkillConfig()
    parts = list(skills)
    if not views:
        raise InputError("no view to fuse", "give at least one RGB-D view")
    for v in views:
        missing = [n for n in parts if n not in v.scores]
        if missing:
            raise InputError(f"{v.name}: no scores for part(s) {missing}", "give every view every part's scores")
    lifted = [_lift(v) for v in views]
    allP = np.concatenate([p for p, _, _ in lifted]) if lifted else np.zeros((0, 3))
    keys = np.floor(allP / cfg.voxel_m).astype(np.int64)
    if len(keys):
        _, first, vox = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        vox = vox.reshape(-1)
        m = len(first)
    else:
        first, vox, m = np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    counts = np.bincount(vox, minlength=m).astype(np.float64)
    centre = np.stack([np.bincount(vox, allP[:, k], minlength=m) for k in range(3)], 1) / np.maximum(counts, 1)[:, None]
    bounds = np.cumsum([0] + [len(p) for p, _, _ in lifted])
    view_points = [(lifted[i][1], vox[bounds[i] : bounds[i + 1]]) for i in range(len(views))]
    # per view: does it see each voxel, and its score there
    num = {n: np.zeros(m) for n in parts}
    seen = np.zeros(m)
    sees_by: list[np.ndarray] = []
    for i, v in enumerate(views):
        px, vi = view_points[i]
        own = np.bincount(vi, minlength=m) > 0
        ok, row, col = _sees(v, centre, cfg.depth_tol_m)
        sees = own | ok
        seen += sees
        sees_by.append(sees)
        for n in parts:
            s = np.asarray(v.scores[n], np.float64)
            own_s = np.bincount(vi, s[px[:, 0], px[:, 1]], minlength=m) / np.maximum(np.bincount(vi, minlength=m), 1)
            proj = np.zeros(m)
            proj[ok] = s[row[ok], col[ok]]
            num[n] += np.where(own, own_s, np.where(ok, proj, 0.0))
    fused = {n: num[n] / np.maximum(seen, 1) for n in parts}
    # objects: instances of different views linked by shared voxels
    # nodes: each view's instances, split into their 3D connected parts (an instance of one view may
    # join things far apart in depth, e.g. an occluder and what it hides)
    point_score = {
        n: np.concatenate(
            [np.asarray(v.scores[n], np.float64)[px[:, 0], px[:, 1]] for v, (_, px, _) in zip(views, lifted)]
        )
        for n in parts
    }
    view_of_point = np.repeat(np.arange(len(views)), [len(p) for p, _, _ in lifted])
    inst_of_point = np.concatenate([ids for _, _, ids in lifted])
    comp = _components(allP, cfg.split_m, view_of_point, inst_of_point)
    code = np.stack([view_of_point, inst_of_point, comp], 1)
    ucode, node_of_point = np.unique(code, axis=0, return_inverse=True)
    node_of_point = node_of_point.reshape(-1)
    nodes = [(int(c[0]), int(c[1])) for c in ucode]
    sets = [np.unique(vox[node_of_point == j]) for j in range(len(nodes))]
    # a part with fewer points than a skill needs is noise (specks of foreground): in no object
    big = np.bincount(node_of_point, minlength=len(nodes)) >= scfg.min_points
    parent = list(range(len(nodes)))
    for a in range(len(nodes)):
        for b in range(a + 1, len(nodes)):
            if nodes[a][0] == nodes[b][0] or not (big[a] and big[b]):
                continue
            shared = np.intersect1d(sets[a], sets[b], assume_unique=True).size
            if shared >= cfg.link_overlap * min(len(sets[a]), len(sets[b])) and shared > 0:
                parent[_find(parent, a)] = _find(parent, b)
    roots = sorted({_find(parent, j) for j in range(len(nodes)) if big[j]})
    obj_of_node = np.array([roots.index(_find(parent, j)) if big[j] else -1 for j in range(len(nodes))], dtype=np.int64)
    # each voxel: the object that put the most points in it (-1: only noise did)
    obj_of_point = obj_of_node[node_of_point] if len(nodes) else np.zeros(0, np.int64)
    votes_vo = np.zeros((m, len(roots) + 1))
    np.add.at(votes_vo, (vox, obj_of_point + 1), 1.0)
    votes_vo[:, 0] = np.where(votes_vo[:, 1:].sum(1) > 0, -1.0, votes_vo[:, 0])
    obj_of_voxel = votes_vo.argmax(1) - 1
    heights = plane.height(centre) if plane is not None else centre[:, 2]
    objects: list[FusedObject] = []
    for k in range(len(roots)):
        mine = [j for j in range(len(nodes)) if obj_of_node[j] == k]
        members = sorted({nodes[j] for j in mine})
        idx = np.nonzero(obj_of_voxel == k)[0]
        o = FusedObject(k, members, idx)
        if idx.size:
            o.height = float(np.quantile(heights[idx], cfg.order_quantile))
        for n in parts:
            # a view says yes when one of its nodes of the object has a point of the part; it votes
            # with the share of the object's candidate part voxels (any view's score > 0) it sees
            yes = np.zeros(len(views), bool)
            for j in mine:
                yes[nodes[j][0]] |= bool((point_score[n][node_of_point == j] >= cfg.min_score).any())
            cand = idx[fused[n][idx] > 0]
            w = np.array([sb[cand].mean() if cand.size else 0.0 for sb in sees_by])
            o.votes[n] = float((w * yes).sum() / w.sum()) if w.sum() > 0 else 0.0
            pv = idx[fused[n][idx] >= cfg.min_score]
            keep = o.votes[n] >= cfg.min_score and pv.size > 0
            o.accepted[n] = keep
            o.parts[n] = pv if keep else np.zeros(0, np.int64)
            if not keep:
                o.reason[n] = (
                    f"{int(yes.sum())} of the {int((w > 0).sum())} views that see its {n!r} region found "
                    f"the part on it (visibility-weighted share {o.votes[n]:.2f} < {cfg.min_score:g})"
                    if o.votes[n] < cfg.min_score
                    else f"no voxel of it has a fused {n!r} score of at least {cfg.min_score:g}"
                )
        objects.append(o)
    for o in objects:
        for n in parts:
            skill = skills[n]
            if not (o.accepted[n] and skill):
                continue
            act = o.parts[n]
            if skill == "grasp" and plane is not None:  # a top grasp closes on what stands
                standing = act[heights[act] > plane.margin]
                act = standing if standing.size >= scfg.min_points else act
            o.skill_points[n] = int(act.size)
            try:
                o.skills[n] = run_point_skill(skill, centre[act], part=f"{n} of object {o.id}", config=scfg).to_dict()
            except SkillError as exc:
                o.skill_errors[n] = exc.message
                log.warning("fused object %d: %s", o.id, exc.message)
    acc = sorted((o for o in objects if o.any_accepted), key=lambda o: -(o.height if o.height is not None else 0.0))
    for r, o in enumerate(acc, start=1):
        o.order = r
    log.info("fused %d view(s): %d voxels, %d object(s), %d accepted", len(views), m, len(objects), len(acc))
    return FusedCloud(centre, fused, seen.astype(np.int64), obj_of_voxel, objects, view_points, cfg)
