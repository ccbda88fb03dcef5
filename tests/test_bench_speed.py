"""The lockstep bench's shortcuts give the very answers of the code they stand in for.

Each shortcut here was made for the bench's speed (handover/bench.py) under one rule: a trial's
row must stay bit for bit what it was. So every test compares a shortcut with the long way,
by ``==``, not to a tolerance.
"""

from __future__ import annotations

import numpy as np

from handover.services.classifier import block
from handover.shared.messages import RobotState
from handover.shared.panda import GRIPPER_WIDTH_MAX, Q_HOME
from handover.world import closed_loop as cl
from handover.world.closed_loop import ClosedLoopWorld
from handover.world.robot import robot_primitives


ARM_ON_FOREARM = np.array([0.25, 0.71, -0.077, -1.28, 1.695, 1.726, 0.362])
"""tests/test_closed_loop.py's arm pose whose wrist links cut into the right forearm of attentive
person 0 of seed 0 as they hold the block out."""


def _state(q, width=GRIPPER_WIDTH_MAX) -> RobotState:
    return RobotState(stamp_ns=0, cell="cell0", q=tuple(float(v) for v in q), dq=(0.0,) * 7, gripper_width=width,
                      gripper_moving=False, gripper_holding=False, mode="idle", object_attached=False)


def _range_with_numpy(x, longest=block.BLOCK_RANGE[1], gap=block.GAP, cut=None):
    """block._range as it was, with np.percentile and np.median."""
    x = np.sort(x)
    m = len(x) // 2
    steps = np.diff(x) > gap
    lo_i = int(np.flatnonzero(steps[:m])[-1] + 1) if steps[:m].any() else 0
    hi_i = int(m + np.flatnonzero(steps[m:])[0]) if steps[m:].any() else len(x) - 1
    run = x[lo_i:hi_i + 1]
    lo, hi = np.percentile(run, block.PCT)
    pad = (hi - lo) * ((100.0 / (block.PCT[1] - block.PCT[0])) - 1.0) / 2.0
    lo, hi = float(lo - pad), float(hi + pad)
    if hi - lo > longest:
        if cut is not None:
            cut.append(True)
        med = float(np.median(run))
        lo, hi = max(lo, med - longest / 2.0), min(hi, med + longest / 2.0)
        if hi - lo > longest:
            lo, hi = med - longest / 2.0, med + longest / 2.0
    return lo, hi


def test_sorted_percentile_is_numpys_bit_for_bit():
    rng = np.random.default_rng(0)
    for n in [1, 2, 3, 4, 5, 50, 51, 52, 53, 99, 100, 101, 400]:
        for _ in range(40):
            x = np.sort(rng.normal(size=n) * 10.0 ** rng.uniform(-3, 0))
            for q in (*block.PCT, 0.0, 25.0, 50.0, 75.0, 100.0):
                assert block._sorted_percentile(x, q) == np.percentile(x, q)
    ties = np.sort(np.round(rng.normal(size=300), 1))  # many equal values
    assert block._sorted_percentile(ties, 2.0) == np.percentile(ties, 2.0)


def test_range_is_what_it_was_with_numpy():
    """Faces as block._range meets them: millimetre-spaced points, gaps, fingers beyond, faces
    longer than the longest block (the median branch), odd and even counts."""
    rng = np.random.default_rng(1)
    cuts = 0
    for trial in range(3000):
        n = int(rng.integers(15, 400))
        length = rng.uniform(0.02, 0.09)
        x = rng.uniform(0.0, length, n) + rng.normal(0.0, 0.001, n)
        if trial % 3 == 0:  # a finger past a gap
            x = np.concatenate([x, length + rng.uniform(0.006, 0.03) + rng.uniform(0.0, 0.02, int(rng.integers(1, 30)))])
        got_cut, want_cut = [], []
        assert block._range(x, cut=got_cut) == _range_with_numpy(x, cut=want_cut)
        assert got_cut == want_cut
        cuts += bool(want_cut)
    assert 100 < cuts < 2900  # the median branch is taken, and not always


def test_the_skin_bound_holds_the_skin_and_skips_only_what_reaches_nothing():
    """gripper_reach with the skin's bounding sphere gives the answer it gives without it,
    over gripper poses all around a presented hand; the shortcut is taken for some of them."""
    w = ClosedLoopWorld("attentive", 0, 0)
    w.update(w.presenting_since() + 1.0, _state(Q_HOME))
    skin, palm = w.scene.hand_skin("right"), w.scene.hand_position("right")
    centre, radius = cl.skin_bound(skin)
    for a, b, r in zip(skin.a, skin.b, skin.r, strict=True):
        assert np.linalg.norm(a - centre) + r <= radius and np.linalg.norm(b - centre) + r <= radius
    for c, r in zip(skin.sphere_c, skin.sphere_r, strict=True):
        assert np.linalg.norm(c - centre) + r <= radius
    rng = np.random.default_rng(2)
    skipped = reached = 0
    for _ in range(600):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.linalg.qr(rng.normal(size=(3, 3)))[0], palm + rng.normal(0.0, 0.12, 3)
        T[:3, 0] *= np.linalg.det(T[:3, :3])
        width = float(rng.uniform(0.0, GRIPPER_WIDTH_MAX))
        slow = cl.gripper_reach(T, width, skin)
        fast = cl.gripper_reach(T, width, skin, (centre, radius))
        assert np.array_equal(slow[0], fast[0]) and np.array_equal(slow[1], fast[1])
        c0, slide, radii = cl._gripper_spheres()
        c = (c0 + width * slide) @ T[:3, :3].T + T[:3, 3]
        skipped += (np.linalg.norm(c - centre, axis=1) - radii).min() > radius + cl.CONTACT_MARGIN_M + 1e-6
        reached += bool(len(slow[0]) or len(slow[1]))
    assert skipped > 100 and reached > 100


def test_the_worlds_contact_memos_give_the_touches_of_a_fresh_test():
    """The arm swept through the person (every link, the gripper, the boxes): at every step the
    world's memoized broad phase (its arm's primitives and spheres, the scene's person spheres)
    finds the pairs robot_person_touches finds from scratch, and the primitives the world draws
    at a tick are those of robot_primitives at that tick's arm."""
    w = ClosedLoopWorld("attentive", 0, 0)
    t = w.presenting_since() + 0.6
    w.update(t, _state(Q_HOME))
    seen: set = set()
    home = np.array(Q_HOME, dtype=float)
    for k, s in enumerate(np.linspace(0.0, 1.3, 60)):
        q = home + s * (ARM_ON_FOREARM - home)
        width = GRIPPER_WIDTH_MAX - 0.04 * s
        if k % 2 == 0:  # a new tick: a new scene, the arm drawn at this pose
            t += 0.1
            w.update(t, _state(q, width))
            want = robot_primitives(q, width)
            assert all(np.array_equal(getattr(w._robot_prims, f), getattr(want, f)) for f in ("cap_a", "cap_b", "cap_r", "box_c", "box_R", "box_h"))
        w.check_contact(t + 0.05 * (k % 2), q, width)
        person, cap_parts, ell_parts = w.scene.person_parts()
        fresh = cl.robot_person_touches(robot_primitives(q, width), w._tcp(q), width, person, cap_parts, ell_parts, "right hand")
        assert w._touching == fresh
        seen |= fresh
    assert seen  # the sweep does touch the person
