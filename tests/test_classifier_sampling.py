"""Farthest point sampling and grouping: the indices the network gathers with."""

import numpy as np

from services.classifier.arch import LEVELS, N_POINTS
from services.classifier.sampling import farthest_points, hierarchy, knn, pairwise_sq_dist


def _cloud(n=N_POINTS, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def test_pairwise_matches_brute_force():
    x = _cloud(64)
    brute = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    np.testing.assert_allclose(pairwise_sq_dist(x), brute, atol=1e-4)


def test_farthest_points_is_farthest_first():
    x = _cloud(200)
    d = pairwise_sq_dist(x)
    idx = farthest_points(d, 20)
    assert idx[0] == 0 and len(set(idx.tolist())) == 20
    for i in range(1, 20):  # each pick maximises the distance to those picked before
        nearest = d[idx[:i]].min(axis=0)
        assert nearest[idx[i]] == nearest.max()


def test_knn_returns_the_k_nearest():
    x = _cloud(100)
    d = pairwise_sq_dist(x)
    got = knn(d[:10], 8)
    for row, nbrs in enumerate(got):
        assert set(nbrs.tolist()) == set(np.argsort(d[row])[:8].tolist())


def test_hierarchy_shapes_and_ranges():
    h = hierarchy(_cloud())
    prev = N_POINTS
    for level, (cent, nbr) in zip(LEVELS, zip(h[0::2], h[1::2])):
        assert cent.shape == (level.npoint,) and nbr.shape == (level.npoint, level.k)
        assert cent.dtype == np.int64 and nbr.dtype == np.int64
        assert 0 <= cent.min() and cent.max() < prev and 0 <= nbr.min() and nbr.max() < prev
        assert all(c in row for c, row in zip(cent, nbr))  # a centroid is its own neighbour
        prev = level.npoint


def test_hierarchy_is_invariant_to_rotation():
    x = _cloud()
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]], np.float32)
    a, b = hierarchy(x), hierarchy(x @ R.T)
    for u, v in zip(a, b):
        assert np.mean(np.sort(u, axis=-1) == np.sort(v, axis=-1)) > 0.98  # up to float ties
