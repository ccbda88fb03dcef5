"""The seven grasp classes as pose families: finger angles, wrist orientation, and a block
placed by solving for contact.

Why solve for contact. A block drawn "about where the fingers are" either floats a few
millimetres off the skin or sinks into it; both are visible to a depth camera at 1 m and would
teach the classifier an artefact. So each holding pose is built the way a hand actually takes
an object: a pre-shape, the block set against the part of the hand that carries it (slid along
a direction until first contact: onto the palm, up into the palm, or off the palm), then the
digits closed along their flexion paths until each one meets the block (or reaches its target
curl). Signed distances between the block (a box) and the skin capsules are exact up to the
sampling of each segment; contact means a gap of at most ``CONTACT_TOL``. A pose that fails
(a required digit never reaches the block, anything penetrates, or the side the gripper would
use is not free: see ``handover.shared.taxonomy``) is drawn again.

Geometry is built in the right hand's wrist frame and mirrored for the left (see ``hand``).
Orientations are given in the **person frame** P: x forward (from the person towards the
robot), y to the person's left, z up; ``scene`` turns P into the robot base frame.

The families, after the taxonomy table in docs/architecture.md:

- ``on-open-palm``: palm up, fingers extended, block dropped onto the palm.
- ``pinch-bottom``: thumb + index (and sometimes middle) pinch the lower half of the block,
  which stands up from the fingertips; palm up or sideways.
- ``pinch-top``: palm down, thumb + index + middle pinch the upper half; the block hangs below.
- ``pinch-side``: palm sideways, fingers up; thumb and fingertips on two vertical faces, the
  block beside the hand.
- ``lifting``: back of the hand up; the block pushed up against the palm, all digits wrapped.
- ``waiting``: an empty open hand offered to receive, palm up or palm forward.
- ``others``: relaxed, fist, pointing, thumbs-up, hand on hip.

Out-of-taxonomy holding grasps (``sample_untaxonomic_pose``, ``FREEFORM_VARIANTS``) stand in
for a "freeform" person, who holds the block any way they like (in the paper 23% of freeform
grasps fell outside the taxonomy): a pinch pointing the block at the robot, a palm rolled
half-way to sideways, a block cupped in a palm that faces the robot. They reuse a family's
hand shape and contact solving, so the block still touches and never sinks into the skin, and
change only the wrist orientation to one outside that family's range; their label is the
family they borrow from and their variant is ``untaxonomic:<name>``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handover.shared.taxonomy import GRASP_CLASSES, HOLDING_CLASSES, canonical_grasp, extent_along
from handover.world.hand import JOINT_LIMITS, HandModel, check_side, mirror, rot_x, rot_z

CONTACT_TOL = 0.0008
"""A digit touches the block when the gap is at most this (m)."""
PENETRATION_TOL = 0.0008
"""Nothing may sink into the block deeper than this (m)."""
BLOCK_MIN, BLOCK_MAX = 0.025, 0.06
"""Block edge lengths (m): 2.5-6 cm cubes and cuboids."""
GRIPPER_CLEARANCE = 0.003
"""The free side must leave this much room (m) around a coarse gripper envelope."""
FREE_SIDE_DEPTH = 0.015
"""How deep the coarse gripper of the free-side check sits in the block: this far (m) past the
block's extent along the approach, at most 40 % of it. The world's own rule, not the robot's
grasp (handover.shared.taxonomy.GRASP_DEPTH_MAX, the same today): the people the bench draws
must not change when the robot's policy does."""
_SEG_SAMPLES = 24
_DEG = np.pi / 180.0
PINCH_AXIS = np.array([0.8, -0.35, -0.45]) / np.linalg.norm([0.8, -0.35, -0.45])
"""Thumb-to-fingertips direction of a pad pinch in the right wrist frame (measured on this
model's pinch pre-shapes: thumb tip to the mean of the index and middle tips)."""
OTHERS_VARIANTS = ("relaxed", "fist", "pointing", "thumbs-up", "hip")
WAITING_VARIANTS = ("palm-up", "palm-forward")


# --------------------------------------------------------------------------------------------
# Signed distances


def box_sdf(points: np.ndarray, center: np.ndarray, R: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance (m) from points (..., 3) to a box (centre, axes as columns of R, half
    extents); negative inside."""
    q = (points - center) @ R
    # per axis rather than reductions over a length-3 axis (numpy's slow case); the same sums
    d0 = np.abs(q[..., 0]) - half[0]
    d1 = np.abs(q[..., 1]) - half[1]
    d2 = np.abs(q[..., 2]) - half[2]
    e0, e1, e2 = np.maximum(d0, 0.0), np.maximum(d1, 0.0), np.maximum(d2, 0.0)
    outside = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return outside + np.minimum(np.maximum(np.maximum(d0, d1), d2), 0.0)


def capsule_box_distance(a, b, r, center, R, half, samples: int = _SEG_SAMPLES) -> np.ndarray:
    """Signed distance (m) between capsules (a, b: (..., n, 3), r: (n,)) and a box, by
    sampling each segment (the box's distance field is convex, so a fine sampling brackets
    the minimum to within half a step times the field's slope)."""
    t = np.linspace(0.0, 1.0, samples)
    pts = a[..., None, :] + (b - a)[..., None, :] * t[:, None]
    return box_sdf(pts, center, R, half).min(axis=-1) - r


@dataclass(frozen=True)
class Block:
    """A box in the hand's wrist frame (of its side)."""

    size: np.ndarray
    """(3,) full extents (m) along the block's axes."""
    center: np.ndarray
    """(3,) centre, wrist frame."""
    rotation: np.ndarray
    """(3, 3) block axes as columns, wrist frame."""

    @property
    def half(self) -> np.ndarray:
        return 0.5 * self.size

    def pose(self) -> np.ndarray:
        """4x4 pose of the block in the wrist frame."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation, self.center
        return T

    def mirrored(self) -> Block:
        M = np.diag([1.0, -1.0, 1.0])
        return Block(self.size, mirror(self.center), M @ self.rotation @ M)


@dataclass(frozen=True)
class HandPose:
    """One hand posture of a class: angles, the block (if any) and the wrist orientation."""

    label: str
    variant: str
    side: str
    angles: np.ndarray
    """(5, 4) joint angles, within JOINT_LIMITS."""
    block: Block | None
    """The held block in the wrist frame of ``side``, or None."""
    orientation: np.ndarray
    """(3, 3) wrist frame in the person frame P (x forward, y left, z up)."""

    @property
    def holding(self) -> bool:
        return self.block is not None


class PoseError(RuntimeError):
    """A pose family could not produce a valid pose within its attempts."""


# --------------------------------------------------------------------------------------------
# Digit pre-shapes (right hand)

_CLOSE_FINGER = np.array([0.0, 1.0, 1.1, 0.75])  # rad of each joint per unit of closing
_CLOSE_THUMB = np.array([0.0, 1.0, 0.35, 0.35])


def _finger(curl: float, rng, spread: float = 0.0) -> np.ndarray:
    """A finger's angles for a curl in [-0.3, 1] (0 straight, 1 fist), with natural scatter."""
    mcp = curl * 85.0 + rng.normal(0, 4)
    pip = max(curl, 0.0) * 100.0 + rng.normal(0, 5)
    dip = 0.68 * pip + rng.normal(0, 4)
    return np.array([spread + rng.normal(0, 2), mcp, pip, dip]) * _DEG


def _thumb(abd: float, flex: float, mcp: float, ip: float, rng) -> np.ndarray:
    return (np.array([abd, flex, mcp, ip]) + rng.normal(0, 3, 4)) * _DEG


def _clip(angles: np.ndarray) -> np.ndarray:
    return np.clip(angles, JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1])


# --------------------------------------------------------------------------------------------
# Contact solving


class _Solver:
    """Block-vs-skin distances for one hand model (right-hand coordinates)."""

    def __init__(self, hand: HandModel):
        self.hand = hand
        sa, sb, sr, self.static_names = hand.static_capsules()
        self.sa, self.sb, self.sr = sa, sb, sr
        self.dr = hand.radii.ravel()

    def digit_dist(self, angles: np.ndarray, blk: Block) -> np.ndarray:
        """(..., 5, 3) distance of each digit segment to the block."""
        a, b = self.hand.digit_capsules(angles)
        d = capsule_box_distance(a, b, self.dr, blk.center, blk.rotation, blk.half)
        return d.reshape(d.shape[:-1] + (5, 3))

    def static_dist(self, blk: Block) -> np.ndarray:
        """(6,) distance of the four palm capsules, the wrist and the thenar to the block."""
        d = capsule_box_distance(self.sa, self.sb, self.sr, blk.center, blk.rotation, blk.half)
        th = box_sdf(self.hand.thenar_c, blk.center, blk.rotation, blk.half) - self.hand.thenar_r
        return np.concatenate([d, [th]])

    def all_dist(self, angles: np.ndarray, blk: Block, center: np.ndarray | None = None) -> float:
        b = blk if center is None else Block(blk.size, center, blk.rotation)
        return float(min(self.digit_dist(angles, b).min(), self.static_dist(b).min()))

    def _skin_points(self, angles: np.ndarray):
        """The sample points of every skin capsule for ``angles`` (digits then palm and wrist,
        (20, _SEG_SAMPLES, 3)), their radii, and the thenar sphere: what :meth:`all_dist`
        measures, built once when only the block moves."""
        a, b = self.hand.digit_capsules(angles)
        t = np.linspace(0.0, 1.0, _SEG_SAMPLES)
        pd = a[..., None, :] + (b - a)[..., None, :] * t[:, None]
        ps = self.sa[..., None, :] + (self.sb - self.sa)[..., None, :] * t[:, None]
        return pd, ps

    def _gaps(self, pts, centers: np.ndarray, blk: Block) -> np.ndarray:
        """:meth:`all_dist` minus CONTACT_TOL/2 for the block at each of ``centers`` (k, 3),
        in one batch: the same arithmetic as ``all_dist``, point for point."""
        pd, ps = pts
        c = centers[:, None, None, :]
        dd = box_sdf(pd[None], c, blk.rotation, blk.half).min(axis=-1) - self.dr  # (k, 15)
        ds = box_sdf(ps[None], c, blk.rotation, blk.half).min(axis=-1) - self.sr  # (k, 5)
        th = box_sdf(self.hand.thenar_c[None], centers, blk.rotation, blk.half) - self.hand.thenar_r  # (k,)
        return np.minimum(np.minimum(dd.min(axis=1), ds.min(axis=1)), th) - 0.5 * CONTACT_TOL

    def slide(self, angles, blk: Block, start: np.ndarray, direction: np.ndarray, length: float, steps: int = 16, iters: int = 12):
        """Move the block from ``start`` along ``direction`` for up to ``length``; return the
        centre at first contact (gap CONTACT_TOL/2) or the end point when it stays clear, and
        whether it touched. Returns None when it already collides at ``start``.

        The hand does not move here, so its skin is sampled once, and the coarse steps are
        measured in one batch (the first step that touches is the same as stepping one by
        one); the bisection that follows is sequential."""
        pts = self._skin_points(angles)
        us = np.linspace(0.0, length, steps)
        g = self._gaps(pts, start + direction * us[:, None], blk)
        if g[0] <= 0:
            return None
        touch = np.flatnonzero(g[1:] <= 0)
        if len(touch) == 0:
            return start + direction * length, False
        i = int(touch[0]) + 1
        lo, hi = us[i - 1], us[i]
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            if self._gaps(pts, (start + direction * mid)[None], blk)[0] > 0:
                lo = mid
            else:
                hi = mid
        return start + direction * lo, True

    def close(self, angles: np.ndarray, blk: Block, digits, s_open, s_target, steps: int = 10, iters: int = 8):
        """Close ``digits`` along their flexion paths from ``s_open`` to ``s_target`` (units of
        _CLOSE_*), each stopping at first contact with the block. Returns new angles and a
        (5,) bool 'touches'. A digit that collides already when open is reported as None."""
        digits = np.asarray(digits, dtype=int)
        delta = np.zeros((5, 4))
        delta[digits] = _CLOSE_FINGER
        if 0 in digits:
            delta[0] = _CLOSE_THUMB
        lo_s = np.zeros(5)
        hi_s = np.zeros(5)
        lo_s[digits] = s_open
        hi_s[digits] = s_target
        grid = np.linspace(0.0, 1.0, steps)[:, None] * (hi_s - lo_s) + lo_s  # (steps, 5)

        def gaps(s):  # s (..., 5) -> (..., 5)
            ang = _clip(angles + s[..., :, None] * delta)
            return self.digit_dist(ang, blk).min(axis=-1) - 0.5 * CONTACT_TOL

        g = gaps(grid)
        if np.any(g[0, digits] <= 0):
            return None
        hit = g <= 0
        first = np.where(hit.any(axis=0), hit.argmax(axis=0), -1)
        s = hi_s.copy()
        touches = np.zeros(5, bool)
        lo, hi = lo_s.copy(), hi_s.copy()
        active = np.zeros(5, bool)
        for d in digits:
            if first[d] > 0:
                lo[d], hi[d] = grid[first[d] - 1, d], grid[first[d], d]
                active[d] = True
        if active.any():
            for _ in range(iters):
                mid = np.where(active, 0.5 * (lo + hi), s)
                gm = gaps(mid)
                ok = gm > 0
                lo = np.where(active & ok, mid, lo)
                hi = np.where(active & ~ok, mid, hi)
            s = np.where(active, lo, s)
            touches = active
        return _clip(angles + s[:, None] * delta), touches


# --------------------------------------------------------------------------------------------
# Orientation helpers (person frame P)


def _frame(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Rotation with columns (x, y, z) from a desired x and an approximate z."""
    x = x / np.linalg.norm(x)
    z = z - (z @ x) * x
    z = z / np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _tilt(R: np.ndarray, rng, max_deg: float) -> np.ndarray:
    """R tilted by a random rotation of up to ``max_deg`` about a random axis."""
    axis = rng.normal(size=3)
    return _axis_angle(axis, rng.uniform(0, max_deg) * _DEG) @ R


def _heading(deg: float) -> np.ndarray:
    return np.array([np.cos(deg * _DEG), np.sin(deg * _DEG), 0.0])


def _align(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector u to unit vector v."""
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    c = float(u @ v)
    axis = np.cross(u, v)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
        return _axis_angle(perp, np.pi)
    return _axis_angle(axis / s, np.arctan2(s, c))


def _medial(side: str) -> float:
    """+1 when the person's midline is at +y_P from this hand (the right hand), else -1."""
    return 1.0 if side == "right" else -1.0


def _world_from_local(R_local_right: np.ndarray, side: str) -> np.ndarray:
    """Orientation of a left hand built from a right-hand recipe mirrored across the person's
    sagittal plane: mirror both the world (y_P) and the hand (y_W)."""
    if side == "right":
        return R_local_right
    M = np.diag([1.0, -1.0, 1.0])
    return M @ R_local_right @ M


# --------------------------------------------------------------------------------------------
# The families


def _block_size(rng, lo=BLOCK_MIN, hi=BLOCK_MAX) -> np.ndarray:
    if rng.random() < 0.5:
        return np.full(3, rng.uniform(lo, hi))
    return rng.uniform(lo, hi, 3)


def _free_side_ok(label: str, angles: np.ndarray, blk: Block, solver: _Solver, up: np.ndarray) -> bool:
    """The side the canonical grasp uses must be clear of the hand: a coarse envelope of the
    Franka hand (its body, 3.7-13 cm behind the TCP, 21 x 6.4 cm, and two fingers) at the
    class's canonical grasp keeps ``GRIPPER_CLEARANCE`` from every skin capsule."""
    g = canonical_grasp(label, np.eye(4), "right", blk.pose(), blk.size, up)  # up: in the wrist frame
    T, w = g.pose.copy(), g.width
    # the coarse gripper sits at the world's own depth (FREE_SIDE_DEPTH), not at the robot's
    z, deep = T[:3, 2], extent_along(blk.rotation, blk.size, T[:3, 2])
    T[:3, 3] = blk.pose()[:3, 3] - z * (0.5 * deep - min(FREE_SIDE_DEPTH, 0.4 * deep))
    boxes = [
        (np.array([0.0, 0.0, -0.083]), np.array([0.034, 0.106, 0.047])),
        (np.array([0.0, 0.5 * w + 0.009, -0.018]), np.array([0.011, 0.009, 0.028])),
        (np.array([0.0, -0.5 * w - 0.009, -0.018]), np.array([0.011, 0.009, 0.028])),
    ]
    a, b = solver.hand.digit_capsules(angles)
    a = np.vstack([a, solver.sa])
    b = np.vstack([b, solver.sb])
    r = np.concatenate([solver.dr, solver.sr])
    for c, half in boxes:
        cw = T[:3, :3] @ c + T[:3, 3]
        if capsule_box_distance(a, b, r, cw, T[:3, :3], half, 12).min() < GRIPPER_CLEARANCE:
            return False
        if box_sdf(solver.hand.thenar_c, cw, T[:3, :3], half) - solver.hand.thenar_r < GRIPPER_CLEARANCE:
            return False
    return True


def _valid(angles, blk, solver: _Solver, must_touch, palm: bool) -> bool:
    dd = solver.digit_dist(angles, blk).min(axis=-1)
    st = solver.static_dist(blk)
    if dd.min() < -PENETRATION_TOL or st.min() < -PENETRATION_TOL:
        return False
    if palm and st[[0, 1, 2, 3, 5]].min() > CONTACT_TOL:
        return False
    return all(dd[d] <= CONTACT_TOL for d in must_touch)


def _on_open_palm(hand: HandModel, solver: _Solver, rng):
    HL, HB = hand.hand_length, hand.hand_breadth
    ang = np.zeros((5, 4))
    for d in range(1, 5):
        ang[d] = _finger(rng.uniform(-0.15, 0.08), rng, spread=(d - 2.2) * rng.uniform(0, 5))
    ang[0] = _thumb(rng.uniform(5, 35), rng.uniform(-15, 5), rng.uniform(0, 15), rng.uniform(-10, 15), rng)
    ang = _clip(ang)
    size = _block_size(rng)
    R = rot_z(rng.uniform(-np.pi, np.pi)) @ rot_x(rng.normal(0, 4 * _DEG))
    start = np.array([rng.uniform(0.28, 0.40) * HL, rng.uniform(-0.1, 0.1) * HB, 0.25])
    blk = Block(size, start, R)
    res = solver.slide(ang, blk, start, np.array([0.0, 0.0, -1.0]), 0.25)
    if res is None or not res[1]:
        return None
    blk = Block(size, res[0], R)
    if not _valid(ang, blk, solver, (), palm=True):
        return None
    yaw = _medial("right") * rng.uniform(-15, 40)
    Rw = _tilt(_frame(_heading(yaw), np.array([0, 0, 1.0])), rng, 20)
    return ang, blk, Rw, "palm-up"


def _pinch(label: str, hand: HandModel, solver: _Solver, rng):
    """Thumb against one or two fingertips, the block standing out from the pinch."""
    ang = np.zeros((5, 4))
    n_fingers = {"pinch-bottom": rng.choice([1, 2], p=[0.6, 0.4]), "pinch-top": 2, "pinch-side": rng.choice([1, 2], p=[0.3, 0.7])}[label]
    pinchers = [0, 1] + ([2] if n_fingers == 2 else [])
    rest_curl = {"pinch-bottom": (0.55, 1.0), "pinch-top": (0.25, 0.75), "pinch-side": (0.45, 0.95)}[label]
    for d in range(1, 5):
        if d in pinchers:
            ang[d] = _finger(rng.uniform(0.38, 0.55), rng, spread=(d - 1.5) * 3)
        else:
            ang[d] = _finger(rng.uniform(*rest_curl), rng)
    ang[0] = _thumb(rng.uniform(0, 20), rng.uniform(25, 45), rng.uniform(0, 15), rng.uniform(0, 15), rng)
    ang = _clip(ang)
    joints = hand.fk(ang)
    t_tip, f_tip = joints[0, 3], joints[pinchers[1:], 3].mean(axis=0)
    P = 0.5 * (t_tip + f_tip)
    # The block's bulk leaves the pinch on the palmar-distal side (e); its pinched faces are
    # normal to the thumb-fingers opposition (a), which for thumb against index and middle
    # runs distal-ulnar-dorsal in the wrist frame (see PINCH_AXIS).
    beta = rng.uniform(45, 80) * _DEG
    e = np.array([np.cos(beta), 0.0, np.sin(beta)])
    a = PINCH_AXIS - (PINCH_AXIS @ e) * e
    a = _axis_angle(e, rng.normal(0, 10 * _DEG)) @ (a / np.linalg.norm(a))
    R = np.stack([a, e, np.cross(a, e)], axis=1)
    size = _block_size(rng)
    inset = rng.uniform(0.22, 0.40) * size[1]
    center = P + e * (0.5 * size[1] - inset)
    blk = Block(size, center, R)
    # Open the pinching digits, push the block off the palm if it sinks in, then close.
    s_open = -0.9
    opened = _clip(ang + s_open * np.where(np.arange(5)[:, None] == 0, _CLOSE_THUMB, _CLOSE_FINGER) * np.isin(np.arange(5), pinchers)[:, None])
    if solver.all_dist(opened, blk) <= 0.5 * CONTACT_TOL:
        res = solver.slide(opened, blk, center + e * 0.08, -e, 0.08)
        if res is None:
            return None
        blk = Block(size, res[0], R)
    out = solver.close(opened, blk, pinchers, s_open, 1.2)
    if out is None:
        return None
    ang2, touch = out
    if not touch[0] or not touch[pinchers[1:]].any():
        return None
    others = [d for d in range(1, 5) if d not in pinchers]
    # The other fingers keep their curl unless the block is in the way.
    if solver.digit_dist(ang2, blk)[others].min() < 0.5 * CONTACT_TOL:
        out = solver.close(_clip(ang2 - 0.8 * np.isin(np.arange(5), others)[:, None] * _CLOSE_FINGER), blk, others, 0.0, 0.8)
        if out is None:
            return None
        ang2 = out[0]
    if not _valid(ang2, blk, solver, (0,), palm=False):
        return None
    # World orientation: e (block bulk) up, down or sideways; the pinch axis horizontal.
    e_h, a_h = blk.rotation[:, 1], blk.rotation[:, 0]
    x_h = np.array([1.0, 0, 0])
    if label == "pinch-side":
        az = _medial("right") * rng.uniform(20, 90)
        target = _heading(az)
        R0 = _align(e_h, target)
        # roll about the target so the pinch axis is horizontal and the fingers point up
        best = None
        for phi in np.linspace(-np.pi, np.pi, 73):
            Rc = _axis_angle(target, phi) @ R0
            score = -abs((Rc @ a_h)[2]) * 4 + (Rc @ x_h)[2]
            if best is None or score > best[0]:
                best = (score, Rc)
        Rw = _tilt(best[1], rng, 10)
    else:
        target = np.array([0, 0, 1.0]) if label == "pinch-bottom" else np.array([0, 0, -1.0])
        R0 = _align(e_h, target)
        xh = R0 @ x_h
        heading = np.degrees(np.arctan2(xh[1], xh[0]))
        want = _medial("right") * rng.uniform(-20, 45)
        Rw = _tilt(rot_z((want - heading) * _DEG) @ R0, rng, 15)
    return ang2, blk, Rw, f"{len(pinchers)}-digit"


def _lifting(hand: HandModel, solver: _Solver, rng):
    HL, HB = hand.hand_length, hand.hand_breadth
    ang = np.zeros((5, 4))
    for d in range(1, 5):
        ang[d] = _finger(rng.uniform(-0.25, -0.1), rng, spread=(d - 2.2) * 3)
    ang[0] = _thumb(rng.uniform(20, 45), rng.uniform(-20, -5), 0, 0, rng)
    ang = _clip(ang)
    size = _block_size(rng, 0.035, BLOCK_MAX)
    size[2] = max(size[2], 0.04)  # tall enough that the bottom sticks out below the fingers
    R = rot_z(rng.uniform(-25, 25) * _DEG)
    start = np.array([rng.uniform(0.36, 0.48) * HL, rng.uniform(-0.08, 0.08) * HB, 0.25])
    blk = Block(size, start, R)
    res = solver.slide(ang, blk, start, np.array([0.0, 0.0, -1.0]), 0.25)
    if res is None or not res[1]:
        return None
    blk = Block(size, res[0], R)
    out = solver.close(ang, blk, [0, 1, 2, 3, 4], 0.0, rng.uniform(0.7, 1.1))
    if out is None:
        return None
    ang2, touch = out
    if touch[1:].sum() < 2:
        return None
    if not _valid(ang2, blk, solver, (), palm=True):
        return None
    yaw = _medial("right") * rng.uniform(-20, 40)
    Rw = _tilt(_frame(_heading(yaw), np.array([0, 0, -1.0])), rng, 20)
    return ang2, blk, Rw, "power"


def _waiting(hand: HandModel, rng):
    ang = np.zeros((5, 4))
    for d in range(1, 5):
        ang[d] = _finger(rng.uniform(-0.15, 0.15), rng, spread=(d - 2.2) * rng.uniform(0, 6))
    ang[0] = _thumb(rng.uniform(10, 45), rng.uniform(-15, 5), rng.uniform(0, 15), rng.uniform(-10, 15), rng)
    variant = WAITING_VARIANTS[int(rng.random() < 0.35)]
    if variant == "palm-up":
        yaw = _medial("right") * rng.uniform(-15, 40)
        Rw = _tilt(_frame(_heading(yaw), np.array([0, 0, 1.0])), rng, 25)
    else:  # palm towards the robot, fingers up
        Rw = _tilt(_frame(np.array([0.3, 0, 1.0]), np.array([1.0, 0, 0])), rng, 25)
    return _clip(ang), Rw, variant


def _others(hand: HandModel, rng):
    variant = OTHERS_VARIANTS[rng.choice(len(OTHERS_VARIANTS), p=[0.3, 0.2, 0.2, 0.1, 0.2])]
    ang = np.zeros((5, 4))
    if variant in ("relaxed", "hip"):
        for d in range(1, 5):
            ang[d] = _finger(rng.uniform(0.15, 0.5) + 0.05 * d, rng)
        ang[0] = _thumb(rng.uniform(10, 30), rng.uniform(0, 20), rng.uniform(5, 25), rng.uniform(5, 25), rng)
    elif variant == "fist":
        for d in range(1, 5):
            ang[d] = _finger(rng.uniform(0.9, 1.05), rng)
        ang[0] = _thumb(rng.uniform(0, 20), rng.uniform(30, 50), rng.uniform(35, 55), rng.uniform(30, 60), rng)
    elif variant == "pointing":
        ang[1] = _finger(rng.uniform(-0.1, 0.1), rng)
        for d in range(2, 5):
            ang[d] = _finger(rng.uniform(0.85, 1.05), rng)
        ang[0] = _thumb(rng.uniform(0, 20), rng.uniform(25, 45), rng.uniform(30, 50), rng.uniform(20, 50), rng)
    else:  # thumbs-up
        for d in range(1, 5):
            ang[d] = _finger(rng.uniform(0.9, 1.05), rng)
        ang[0] = _thumb(rng.uniform(-10, 10), rng.uniform(-20, -5), rng.uniform(-10, 5), rng.uniform(-15, 5), rng)
    if variant == "hip":  # fingers down-forward, palm on the side of the hip
        Rw = _tilt(_frame(np.array([0.5, 0, -1.0]), np.array([0, _medial("right"), 0.0])), rng, 15)
    elif variant == "thumbs-up":  # knuckles forward, thumb up
        Rw = _tilt(_frame(np.array([1.0, 0, 0]), np.array([0, _medial("right"), 0.0])), rng, 20)
    else:  # palm down or sideways over the table
        roll = rng.uniform(0, 100) * _DEG
        Rw = _tilt(_frame(_heading(_medial("right") * rng.uniform(-20, 40)), np.array([0, _medial("right") * np.sin(roll), -np.cos(roll)])), rng, 20)
    return _clip(ang), Rw, variant


def sample_pose(label: str, hand: HandModel, side: str, rng: np.random.Generator, attempts: int = 60) -> HandPose:
    """Draw one pose of class ``label`` for ``hand``'s ``side``. Deterministic given ``rng``."""
    if label not in GRASP_CLASSES:
        raise ValueError(f"unknown grasp class {label!r}; expected one of {', '.join(GRASP_CLASSES)}")
    check_side(side)
    solver = _Solver(hand)
    for _ in range(attempts):
        if label in HOLDING_CLASSES:
            if label == "on-open-palm":
                out = _on_open_palm(hand, solver, rng)
            elif label == "lifting":
                out = _lifting(hand, solver, rng)
            else:
                out = _pinch(label, hand, solver, rng)
            if out is None:
                continue
            ang, blk, Rw, variant = out
            if not _free_side_ok(label, ang, blk, solver, Rw.T @ np.array([0.0, 0.0, 1.0])):
                continue
        elif label == "waiting":
            ang, Rw, variant = _waiting(hand, rng)
            blk = None
        else:
            ang, Rw, variant = _others(hand, rng)
            blk = None
        if side == "left" and blk is not None:
            blk = blk.mirrored()
        return HandPose(label, variant, side, ang, blk, _world_from_local(Rw, side))
    raise PoseError(f"no valid {label} pose in {attempts} attempts for subject {hand.subject.index}")


# --------------------------------------------------------------------------------------------
# Out-of-taxonomy holding grasps (the freeform person)


def _pinch_front(hand: HandModel, solver: _Solver, rng):
    """The pinch-bottom hand shape turned so the block sticks out of the fingertips towards
    the robot: its bulk direction e forward (+x_P, within about 18 deg), the pinch axis
    (thumb to fingertips) vertical, so the block is pinched top and bottom."""
    out = _pinch("pinch-bottom", hand, solver, rng)
    if out is None:
        return None
    ang, blk, _, _ = out
    e_h, a_h = blk.rotation[:, 1], blk.rotation[:, 0]  # a is normal to e by construction
    target = _heading(_medial("right") * rng.uniform(-10, 10))
    R0 = _align(e_h, target)
    a0 = R0 @ a_h
    # Fingers above the thumb (a up: fingers point up-forward) or below it (a down).
    up = np.array([0.0, 0.0, 1.0 if rng.random() < 0.6 else -1.0])
    phi = np.arctan2(target @ np.cross(a0, up), a0 @ up)  # roll about e taking a to +-z
    Rw = _tilt(_axis_angle(target, phi) @ R0, rng, 8)
    return ang, blk, Rw


def _palm_tilted(hand: HandModel, solver: _Solver, rng):
    """The on-open-palm hand shape with the palm rolled 45-70 deg about the forearm (towards
    the thumb or the little finger): neither palm up (on-open-palm, within 20 deg) nor palm
    sideways. A forearm pitch of up to 15 deg keeps the palm normal 45-71 deg off vertical."""
    out = _on_open_palm(hand, solver, rng)
    if out is None:
        return None
    ang, blk, _, _ = out
    roll = rng.choice([-1.0, 1.0]) * rng.uniform(45, 70) * _DEG  # + tips the palm thumbwards
    pitch = rng.uniform(-15, 15) * _DEG
    yaw = _medial("right") * rng.uniform(-15, 40) * _DEG
    # rot_z(yaw) is _frame(_heading(yaw), z up): palm up, fingers at heading yaw; then the
    # forearm pitches about the world's lateral axis and the hand rolls about its own x.
    Rw = rot_z(yaw) @ _axis_angle([0.0, 1.0, 0.0], pitch) @ rot_x(roll)
    return ang, blk, Rw


def _cupped_front(hand: HandModel, solver: _Solver, rng):
    """The lifting hand shape (block against the palm, digits wrapped) with the palm facing
    the robot (palm normal +x_P within about 25 deg) and the fingers up: the block is held in
    front of the palm, not under it."""
    out = _lifting(hand, solver, rng)
    if out is None:
        return None
    ang, blk, _, _ = out
    az = _medial("right") * rng.uniform(-12, 12)
    Rw = _tilt(_frame(np.array([0.0, 0.0, 1.0]), _heading(az)), rng, 12)
    return ang, blk, Rw


FREEFORM_VARIANTS = ("pinch-front", "palm-tilted", "cupped-front")
"""Out-of-taxonomy holding grasps of :func:`sample_untaxonomic_pose`."""
_FREEFORM = {
    "pinch-front": ("pinch-bottom", _pinch_front),
    "palm-tilted": ("on-open-palm", _palm_tilted),
    "cupped-front": ("lifting", _cupped_front),
}


def sample_untaxonomic_pose(hand: HandModel, side: str, rng: np.random.Generator, variant: str | None = None, attempts: int = 60) -> HandPose:
    """Draw a hand holding a block in a way outside the five holding families: one of
    ``FREEFORM_VARIANTS`` (``variant``, or drawn from ``rng`` when None). The hand shape and
    block contact come from the family named in the pose's ``label`` (the same solver and
    checks), the wrist orientation is outside that family's range; ``variant`` of the result
    is ``"untaxonomic:<name>"``. No canonical grasp is promised to be free. Deterministic
    given ``rng``."""
    if variant is None:
        variant = FREEFORM_VARIANTS[int(rng.integers(len(FREEFORM_VARIANTS)))]
    if variant not in _FREEFORM:
        raise ValueError(f"unknown freeform variant {variant!r}; expected one of {', '.join(FREEFORM_VARIANTS)}")
    check_side(side)
    label, build = _FREEFORM[variant]
    solver = _Solver(hand)
    for _ in range(attempts):
        out = build(hand, solver, rng)
        if out is None:
            continue
        ang, blk, Rw = out
        if side == "left":
            blk = blk.mirrored()
        return HandPose(label, f"untaxonomic:{variant}", side, ang, blk, _world_from_local(Rw, side))
    raise PoseError(f"no valid untaxonomic {variant} pose in {attempts} attempts for subject {hand.subject.index}")
