"""Farthest point sampling and k-nearest-neighbour grouping, outside the network graph.

Sampling and grouping are more than half the cost of a CPU PointNet++, and inside an ONNX
graph they become hundreds of tiny unrolled ops. Here they run once per crop in numpy on one
pairwise distance matrix: every level's centroids are a subset of the input points, so the
matrix of the first level serves all levels (a 512-point crop: one 512x512 matrix, then each FPS
step is one ``minimum`` and one ``argmax``). The network gets the indices as inputs and only
gathers. Distances do not change under rotation, so training computes the indices once per
sample and reuses them under rotation augmentation.
"""

from __future__ import annotations

import numpy as np

from services.classifier.arch import LEVELS, Level


def pairwise_sq_dist(xyz: np.ndarray) -> np.ndarray:
    """(N, N) squared distances, float32."""
    xyz = np.asarray(xyz, dtype=np.float32)
    sq = np.einsum("ij,ij->i", xyz, xyz)
    d = xyz @ xyz.T  # in place from here: this is the hot spot of the whole sampler
    d *= -2.0
    d += sq[:, None]
    d += sq[None, :]
    np.maximum(d, 0.0, out=d)
    return d


def farthest_points(dist: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` points by farthest point sampling on a squared-distance matrix."""
    n = dist.shape[0]
    if count > n:
        raise ValueError(f"cannot sample {count} points from {n}")
    out = np.empty(count, dtype=np.int64)
    nearest = np.full(n, np.inf, dtype=np.float32)
    cur = start
    for i in range(count):
        out[i] = cur
        np.minimum(nearest, dist[cur], out=nearest)
        cur = int(nearest.argmax())
    return out


def knn(dist_rows: np.ndarray, k: int) -> np.ndarray:
    """For each row, the indices of the ``k`` smallest entries (the row's own point included)."""
    if k >= dist_rows.shape[1]:
        return np.broadcast_to(np.arange(dist_rows.shape[1]), (dist_rows.shape[0], dist_rows.shape[1])).copy()
    return np.argpartition(dist_rows, k - 1, axis=1)[:, :k].astype(np.int64)


def hierarchy(xyz: np.ndarray, levels: tuple[Level, ...] = LEVELS) -> list[np.ndarray]:
    """Index inputs of the network for one crop: per level, centroids then neighbours.

    Level l's indices point into level l-1's points (level 0 = the input points).
    """
    dist = pairwise_sq_dist(xyz)
    current = np.arange(len(xyz))  # level points as indices into the input
    sub = dist
    out: list[np.ndarray] = []
    for level in levels:
        cent = farthest_points(sub, level.npoint)
        nbr = knn(sub[cent], level.k)
        out += [cent, nbr]
        current = current[cent]
        sub = dist[np.ix_(current, current)]
    return out
