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

from .descriptors import l2_normalize
from .matching import similarity


def kmeans(x: torch.Tensor, k: int, iters: int = 30, seed: int = 0, normalized: bool = False,
           geometry_weight: float = 0.0, n_geo: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Lloyd's k-means with k-means++ seeding on unit-normalised rows.

    Args:
        x: ``(N, D)`` float descriptors; normalised internally unless ``normalized``
            says they already have unit rows (saves a copy of a large matrix).
        k: number of clusters; clipped to ``N`` (fewer points than clusters).
        iters: maximum Lloyd iterations (stops early when assignments settle).
        seed: seed of the k-means++ draws.
        geometry_weight, n_geo: the last ``n_geo`` columns are coordinates compared by
            squared distance (see :func:`affcorrs.matching.similarity`); only the other
            columns are normalised.

    Returns:
        ``centroids`` ``(k', D)`` (unit-norm appearance, k' = min(k, N)) and ``labels`` ``(N,)`` int64.
    """
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"kmeans needs a non-empty (N, D) tensor, got {tuple(x.shape)}")
    if not normalized:
        x = _normalize_appearance(x.float(), n_geo)
    n = x.shape[0]

    def sim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return similarity(a, b, geometry_weight, n_geo)

    k = max(1, min(k, n))
    g = torch.Generator().manual_seed(seed)
    # k-means++: first centre uniformly, then proportional to squared distance
    idx = [int(torch.randint(n, (1,), generator=g))]
    d2 = (2 - 2 * sim(x, x[idx[:1]])[:, 0]).clamp_min(0)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / n)
        nxt = int(torch.multinomial(p, 1, generator=g))
        idx.append(nxt)
        d2 = torch.minimum(d2, (2 - 2 * sim(x, x[nxt:nxt + 1])[:, 0]).clamp_min(0))
    c = x[idx].clone()
    labels = torch.full((n,), -1, dtype=torch.long)
    for _ in range(iters):
        new = sim(x, c).argmax(1)
        if torch.equal(new, labels):
            break
        labels = new
        sums = torch.zeros_like(c).index_add_(0, labels, x)
        counts = torch.bincount(labels, minlength=k).unsqueeze(1)
        empty = counts[:, 0] == 0
        c = torch.where(empty.unsqueeze(1), c, sums / counts.clamp_min(1))
        c = _normalize_appearance(c, n_geo)
    return c, labels


def _normalize_appearance(x: torch.Tensor, n_geo: int) -> torch.Tensor:
    """Unit-normalise the appearance columns, leave the ``n_geo`` coordinate columns."""
    if n_geo == 0:
        return l2_normalize(x)
    return torch.cat([l2_normalize(x[:, :-n_geo]), x[:, -n_geo:]], dim=1)


@dataclass
class TargetClusters:
    """Clusters of one target image.

    Attributes:
        fg_centroids: ``(K_T, D)`` unit-norm foreground centroids F_{T,fg}.
        labels: ``(N,)`` int64 per patch: index into ``fg_centroids``, or -1 for background.
    """

    fg_centroids: torch.Tensor
    labels: torch.Tensor


def cluster_target(desc: torch.Tensor, fg: torch.Tensor, n_fg: int, n_bg: int,
                   iters: int = 30, seed: int = 0, geometry_weight: float = 0.0,
                   n_geo: int = 0) -> TargetClusters:
    """Foreground (and optional background) clusters of the target descriptors.

    Args:
        desc: ``(N, D)`` unit-norm target descriptors (all patches).
        fg: ``(N,)`` bool foreground (saliency or user mask) on the same patches.
        n_fg: K_T.
        n_bg: background clusters; 0 keeps ``fg`` as the foreground exactly.

    Returns:
        TargetClusters with every foreground patch labelled by its nearest foreground
        centroid, or (n_bg > 0) every patch by its nearest centroid among both sets,
        background winners labelled -1.
    """
    if not bool(fg.any()):
        raise ValueError("the target foreground is empty")
    x = desc
    g = dict(geometry_weight=geometry_weight, n_geo=n_geo)
    fg_c, fg_lab = kmeans(x[fg], n_fg, iters, seed, normalized=True, **g)
    labels = torch.full((x.shape[0],), -1, dtype=torch.long)
    if n_bg > 0 and bool((~fg).any()):
        bg_c, _ = kmeans(x[~fg], n_bg, iters, seed + 1, normalized=True, **g)
        sim_fg = similarity(x, fg_c, **g)
        sim_bg = similarity(x, bg_c, **g)
        best_fg, arg_fg = sim_fg.max(1)
        is_fg = best_fg >= sim_bg.max(1).values
        labels[is_fg] = arg_fg[is_fg]
    else:
        labels[fg] = fg_lab
    return TargetClusters(fg_centroids=fg_c, labels=labels)
