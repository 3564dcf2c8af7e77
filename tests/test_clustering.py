import pytest
import torch

from affcorrs.clustering import cluster_target, kmeans
from affcorrs.descriptors import Descriptors


def blobs(seed=0, n=30):
    g = torch.Generator().manual_seed(seed)
    centres = torch.eye(4)[:3] * 5
    x = torch.cat([c + 0.1 * torch.randn(n, 4, generator=g) for c in centres])
    return x, torch.arange(3).repeat_interleave(n)


def test_kmeans_recovers_blobs():
    x, truth = blobs()
    c, lab = kmeans(x, 3, seed=0)
    assert c.app.shape == (3, 4) and c.geo is None
    assert torch.allclose(c.app.norm(dim=1), torch.ones(3))
    # each true blob maps to exactly one cluster
    for k in range(3):
        assert lab[truth == k].unique().numel() == 1
    assert lab.unique().numel() == 3


def test_kmeans_seeded_deterministic():
    x = torch.randn(200, 8, generator=torch.Generator().manual_seed(1))
    a = kmeans(x, 10, seed=3)
    b = kmeans(x, 10, seed=3)
    assert torch.equal(a[0].app, b[0].app) and torch.equal(a[1], b[1])


def test_kmeans_fewer_points_than_clusters():
    c, lab = kmeans(torch.eye(3), 10)
    assert len(c) == 3 and sorted(lab.tolist()) == [0, 1, 2]


def test_kmeans_rejects_empty():
    with pytest.raises(ValueError):
        kmeans(torch.zeros(0, 3), 2)


def test_cluster_target_modes():
    x, truth = blobs(n=10)
    x = Descriptors(x / x.norm(dim=1, keepdim=True))  # cluster_target takes unit-norm descriptors
    fg = truth < 2  # blobs 0, 1 are foreground, blob 2 background
    tc = cluster_target(x, fg, n_fg=2, n_bg=0)
    assert (tc.labels[~fg] == -1).all() and (tc.labels[fg] >= 0).all()
    # with background clusters, a 'salient' point that looks like the background is relabelled
    fg2 = fg.clone()
    fg2[25] = True  # a blob-2 point wrongly marked salient
    tc2 = cluster_target(x, fg2, n_fg=2, n_bg=2)
    assert tc2.labels[25] == -1
    assert (tc2.labels[truth == 2] == -1).all() and (tc2.labels[truth < 2] >= 0).all()
    with pytest.raises(ValueError):
        cluster_target(x, torch.zeros_like(fg), 2, 0)


def test_kmeans_geometry_centroids_are_member_means():
    # two appearance-identical groups told apart only by their coordinates
    app = torch.tensor([[1.0, 0.0]]).repeat(6, 1)
    geo = torch.tensor([[0.0, 0.0], [0.2, 0.0], [0.0, 0.2], [5.0, 5.0], [5.2, 5.0], [5.0, 5.2]])
    c, lab = kmeans(Descriptors(app, geo), 2, seed=0, geometry_weight=1.0)
    assert lab[:3].unique().numel() == 1 and lab[3:].unique().numel() == 1 and lab[0] != lab[3]
    means = {tuple(round(v, 4) for v in row) for row in c.geo.tolist()}
    assert means == {(0.0667, 0.0667), (5.0667, 5.0667)}
    assert torch.allclose(c.app, torch.tensor([[1.0, 0.0], [1.0, 0.0]]))
    # without the geometry weight, appearance alone cannot split them: one cluster takes all
    _, lab0 = kmeans(Descriptors(app, geo), 2, seed=0, geometry_weight=0.0)
    assert lab0.unique().numel() == 1
