import pytest
import torch

from affcorrs.clustering import cluster_target, kmeans


def blobs(seed=0, n=30):
    g = torch.Generator().manual_seed(seed)
    centres = torch.eye(4)[:3] * 5
    x = torch.cat([c + 0.1 * torch.randn(n, 4, generator=g) for c in centres])
    return x, torch.arange(3).repeat_interleave(n)


def test_kmeans_recovers_blobs():
    x, truth = blobs()
    c, lab = kmeans(x, 3, seed=0)
    assert c.shape == (3, 4)
    assert torch.allclose(c.norm(dim=1), torch.ones(3))
    # each true blob maps to exactly one cluster
    for k in range(3):
        assert lab[truth == k].unique().numel() == 1
    assert lab.unique().numel() == 3


def test_kmeans_seeded_deterministic():
    x = torch.randn(200, 8, generator=torch.Generator().manual_seed(1))
    a = kmeans(x, 10, seed=3)
    b = kmeans(x, 10, seed=3)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_kmeans_fewer_points_than_clusters():
    c, lab = kmeans(torch.eye(3), 10)
    assert c.shape[0] == 3 and sorted(lab.tolist()) == [0, 1, 2]


def test_kmeans_rejects_empty():
    with pytest.raises(ValueError):
        kmeans(torch.zeros(0, 3), 2)


def test_cluster_target_modes():
    x, truth = blobs(n=10)
    x = x / x.norm(dim=1, keepdim=True)  # cluster_target takes unit-norm descriptors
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
