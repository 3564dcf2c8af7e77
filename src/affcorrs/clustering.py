"""Seeded k-means and the target's foreground / background grouping.

Section 3.1, "Pre-processing": the support query descriptors are grouped into K_Q
clusters and the salient target descriptors into K_T clusters; their centroids
F_Q and F_{T,fg} are the less noisy descriptors the matching works on.  With
``n_background_clusters > 0`` (the authors' released code), the non-salient target
descriptors are clustered too and every target descriptor is re-assigned to its
most similar centroid among both sets: those that land on a background centroid
get score 0, which cleans up an imperfect saliency mask.

All functions are deterministic for a given ``seed`` (a private ``torch.Generator``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .descriptors import Descriptors, l2_normalize
from .matching import similarity


def kmeans(
    x: Descriptors | torch.Tensor, k: int, iters: int = 30, seed: int = 0, geometry_weight: float = 0.0
) -> tuple[Descriptors, torch.Tensor]:
    """Lloyd's k-means with k-means++ seeding on unit-norm descriptors.

    Args:
        x: N descriptors with unit-norm appearance rows, or an ``(N, D)`` tensor of
            raw rows (normalised here).
        k: number of clusters; clipped to ``N`` (fewer points than clusters).
        iters: maximum Lloyd iterations (stops early when assignments settle).
        seed: seed of the k-means++ draws (a private generator).
        geometry_weight: weight of the object-frame coordinates, when ``x`` has them
            (see :func:`affcorrs.matching.similarity`); centroid coordinates are the
            members' mean, centroid appearance their re-normalised mean.

    Returns:
        ``centroids`` (k' = min(k, N) descriptors) and ``labels`` ``(N,)`` int64.
    """
    if isinstance(x, torch.Tensor):
        if x.ndim != 2:
            raise ValueError(f"kmeans needs an (N, D) tensor, got {tuple(x.shape)}")
        x = Descriptors(l2_normalize(x.float()))
    n = len(x)
    if n == 0:
        raise ValueError(f"kmeans needs at least one descriptor, got shape {tuple(x.app.shape)}")

    def dist2(rows: Descriptors) -> torch.Tensor:  # (N,) squared distance to one centre
        return (2 - 2 * similarity(x, rows, geometry_weight)[:, 0]).clamp_min(0)

    k = max(1, min(k, n))
    g = torch.Generator().manual_seed(seed)
    # k-means++: first centre uniformly, then proportional to squared distance
    idx = [int(torch.randint(n, (1,), generator=g))]
    d2 = dist2(x[idx[:1]])
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / n)
        nxt = int(torch.multinomial(p, 1, generator=g))
        idx.append(nxt)
        d2 = torch.minimum(d2, dist2(x[nxt : nxt + 1]))
    c = Descriptors(x.app[idx].clone(), None if x.geo is None else x.geo[idx].clone())
    labels = torch.full((n,), -1, dtype=torch.long)
    for _ in range(iters):
        new = similarity(x, c, geometry_weight).argmax(1)
        if torch.equal(new, labels):
            break
        labels = new
        counts = torch.bincount(labels, minlength=k).unsqueeze(1)
        keep = (counts[:, 0] == 0).unsqueeze(1)

        def update(old: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:  # called at once, in this iteration
            sums = torch.zeros_like(old).index_add_(0, labels, rows)  # noqa: B023
            return torch.where(keep, old, sums / counts.clamp_min(1))  # noqa: B023

        geo = None
        if x.geo is not None:
            assert c.geo is not None  # the centroids were picked from x: they have coordinates when x has
            geo = update(c.geo, x.geo)
        c = Descriptors(l2_normalize(update(c.app, x.app)), geo)
    return c, labels


@dataclass
class TargetClusters:
    """Clusters of one target image.

    Attributes:
        fg_centroids: K_T foreground centroids F_{T,fg}.
        labels: ``(N,)`` int64 per patch: index into ``fg_centroids``, or -1 for background.
    """

    fg_centroids: Descriptors
    labels: torch.Tensor


def cluster_target(
    desc: Descriptors | None,
    fg: torch.Tensor,
    n_fg: int,
    n_bg: int,
    iters: int = 30,
    seed: int = 0,
    geometry_weight: float = 0.0,
    fg_desc: Descriptors | None = None,
) -> TargetClusters:
    """Foreground (and optional background) clusters of the target descriptors.

    Args:
        desc: N target descriptors (all patches); may be None with ``fg_desc`` and ``n_bg = 0``.
        fg: ``(N,)`` bool foreground (saliency or user mask) on the same patches.
        n_fg: K_T.
        n_bg: background clusters; 0 keeps ``fg`` as the foreground exactly.
        seed: k-means seed (the background clustering uses ``seed + 1``).
        fg_desc: ``desc[fg]`` when the caller has it (then ``desc[fg]`` is not copied).

    Returns:
        TargetClusters with every foreground patch labelled by its nearest foreground
        centroid, or (n_bg > 0) every patch by its nearest centroid among both sets,
        background winners labelled -1.
    """
    if not bool(fg.any()):
        raise ValueError("the target foreground is empty")
    if desc is None and (fg_desc is None or n_bg > 0):
        raise ValueError("cluster_target needs all descriptors (desc) unless fg_desc is given and n_bg is 0")
    if fg_desc is None:
        assert desc is not None  # checked above: desc may be None only when fg_desc is given
        fg_desc = desc[fg]
    fg_c, fg_lab = kmeans(fg_desc, n_fg, iters, seed, geometry_weight)
    labels = torch.full((len(fg),), -1, dtype=torch.long)
    if n_bg > 0 and bool((~fg).any()):
        assert desc is not None  # checked above: n_bg > 0 needs desc
        bg_c, _ = kmeans(desc[~fg], n_bg, iters, seed + 1, geometry_weight)
        best_fg, arg_fg = similarity(desc, fg_c, geometry_weight).max(1)
        is_fg = best_fg >= similarity(desc, bg_c, geometry_weight).max(1).values
        labels[is_fg] = arg_fg[is_fg]
    else:
        labels[fg] = fg_lab
    return TargetClusters(fg_centroids=fg_c, labels=labels)
