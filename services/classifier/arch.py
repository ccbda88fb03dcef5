"""The classifier's architecture, in one place: the torch model, the ONNX export, the sampler
and the service all read these numbers.

PointNet++ as the paper has it: four set-abstraction (SA) levels, then a three-layer perceptron
with batch norm, ReLU and dropout. Three SA levels sample and group locally (farthest point
sampling, k nearest neighbours); the fourth groups everything into one global feature. Sizes
are chosen for a 2-core CPU: 512 input points, ~50 M multiply-adds per hand, so that crop +
inference fits in a few milliseconds on one thread.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Level:
    npoint: int
    """Centroids kept by farthest point sampling."""
    k: int
    """Neighbours grouped around each centroid."""
    mlp: tuple[int, ...]
    """Shared per-point MLP widths (the input width is 3 + the previous level's features)."""


N_POINTS = 512
"""Points per hand crop fed to the network."""
LEVELS: tuple[Level, ...] = (
    Level(128, 32, (32, 32, 64)),
    Level(64, 24, (64, 128)),
    Level(16, 16, (128, 256)),
)
GLOBAL_MLP: tuple[int, ...] = (256, 512)
"""The fourth SA level: every remaining point in one group."""
HEAD: tuple[int, ...] = (256, 128)
"""Hidden widths of the three-layer perceptron (the third layer outputs the classes)."""
DROPOUT = 0.4
CROP_RADIUS_M = 0.15
"""Points are divided by this so the network sees coordinates in about [-1, 1]."""
INPUT_NAMES: tuple[str, ...] = ("points",) + tuple(f"{kind}{i}" for i in range(1, len(LEVELS) + 1) for kind in ("centroids", "neighbours"))
