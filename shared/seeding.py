"""Seeds drawn from what a computation is about, not from how many came before it.

Why: the planner and the classifier draw random numbers (IK restarts, the crop's point
resampling). With one generator per process, an answer depended on every request or frame the
process had served before, and a closed-loop bench trial on how many trials its worker had run
first. A seed derived from the configured seed and the request's own identity (its id and
stamp, or the frame's stamp) makes these draws a function of the input alone. Live, stamps
differ on every frame, so nothing repeats there.

What this does not reach: OMPL's generator takes one seed per process before its first draw
and hands each sampler and path simplifier it creates the next seed of its own sequence
(services/planner/rrt.py ``_seed_once``); its Python binding exposes neither those generators
nor a way to plug in a sampler. So RRT-Connect's samples still follow the process's history,
and a bench trial whose plans need RRT-Connect can still come out differently after other
trials (seen: 85 against 88 ticks for the same trial, run twice in a row on one planner).
"""

from __future__ import annotations

import hashlib

import numpy as np


def derive_seed(base: int, *parts: object) -> int:
    """A 63-bit seed from ``base`` and ``parts`` (their ``repr``), the same on every platform and
    Python run (``hash()`` of a string is salted per process, so it is not used)."""
    h = hashlib.blake2b(repr((int(base), *parts)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


def derived_rng(base: int, *parts: object) -> np.random.Generator:
    """A generator seeded by :func:`derive_seed`."""
    return np.random.default_rng(derive_seed(base, *parts))
