"""The tasker's perception: what the executive believes about the person's hands, tick by tick.

The classifier sends a GraspEstimate per hand as often as it can, the body tracker a BodyFrame;
the executive reads only the latest of each. :class:`Perception` turns that stream into one
:class:`HandTrack` per hand and picks the hand the predicates are about:

- **fresh**: an estimate received within ``perception_timeout_s`` that places the hand (status
  ``ok``, a palm position). Stale perception is no hand at all: the robot never moves on old
  data.
- **streak and motion**: how many ticks in a row the hand has been observed and how far it
  moved since the last tick; ``stable`` needs ``stable_ticks`` of them and a motion under
  ``stable_motion_m``.
- **the fused class** (:func:`fused`): the class of a hand is the posterior of its last
  ``pose_window`` estimates taken together (their probabilities multiplied), so one odd frame
  neither stops the arm nor changes the grasp; the vote (:func:`voted`) stands in for estimates
  without probabilities.
- **the block pose** (:func:`medoid_pose`): the medoid of the recent block poses (measured by
  the classifier when it is sure enough, else the class's nominal place), so a few frames of a
  misplaced wrist do not move the plan.
- **the entropy gate** (:func:`uncertain`, on the fused class): a classification too unsure to
  act on is no hand holding a block to take.
- **the hidden-hand hold**: a hand the body tracker still places but the camera cannot see
  well (reported as predicted, or an estimate too poor to classify: the arm reaching in hides
  it) keeps its last class for ``occlusion_hold_s`` while its place follows the tracker;
  otherwise the robot stops in the camera's way and waits for a hand it is itself hiding.

No clock and no bus: each update gets the latest messages with their arrival times and the
time now, so the same observations always give the same tracks.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from handover.services.tasker import scene
from handover.shared.body import CONFIDENCE_LOW, HAND_JOINTS
from handover.shared.geometry import pose_matrix
from handover.shared.messages import BodyFrame, CameraInfo, GraspEstimate
from handover.shared.settings import TaskerSettings
from handover.shared.taxonomy import GRASP_CLASSES, HOLDING_CLASSES

SIDES = ("right", "left")
"""Order of preference when both hands hold something (the paper's subjects use the right)."""
OCCLUDED = ("too_few_points", "low_confidence")
"""Estimate statuses of a hand the body tracker still places but the camera does not see well:
held at its last classification for ``occlusion_hold_s``."""
MEDOID_MIN = 3
"""Fewer block poses than this have no meaningful medoid: the latest one is used."""


@dataclass
class Seen:
    """A message and when the shell received it (the executive's clock, seconds)."""

    msg: Any
    at: float


@dataclass
class HandTrack:
    """What perception knows of one hand, carried from tick to tick."""

    recent: deque[GraspEstimate]
    """The hand's last ``pose_window`` estimates, oldest first (those read while it was hidden
    carry its held class); the fused class and the block pose are taken over them. Emptied when the
    hand is lost."""
    streak: int = 0
    """Ticks in a row the hand has been observed (seen, or held while hidden); 0: lost."""
    position: np.ndarray | None = None
    """The palm centre (panda_link0) the last observing estimate gave; None before the first."""
    motion: float = math.inf
    """How far the palm moved since the previous tick (m); inf when there is no previous tick
    to compare with, 0 while the hand is held hidden."""
    seen: GraspEstimate | None = None
    """The last estimate read for this hand as it arrived (to tell a new estimate from the same
    one read again); None while the hand is lost."""
    ok_at: float = -math.inf
    """When an estimate last placed the hand in plain view (not hidden): the hold runs from here."""
    hidden: bool = False
    """The body tracker reports the palm as predicted, not seen, in this tick's estimate."""
    observed: bool = False
    """Perception vouches for the hand this tick (fresh, or held while hidden)."""
    holding: bool = False
    """Observed this tick and the fused class holds a block."""
    fused: GraspEstimate | None = None
    """:func:`fused` of ``recent``, taken once per update (the predicates read it several times a
    tick); None while the hand is lost."""

    def stable(self, ticks: int, motion_m: float) -> bool:
        """Observed for at least ``ticks`` ticks and moved less than ``motion_m`` since the last."""
        return self.observed and self.streak >= ticks and self.motion < motion_m

    def lose(self) -> None:
        """No estimate vouches for the hand: it is gone, and its history with it."""
        self.streak, self.motion, self.seen, self.fused = 0, math.inf, None, None
        self.observed = self.holding = False
        self.recent.clear()


def voted(recent: Sequence[GraspEstimate]) -> GraspEstimate:
    """The estimate that speaks for a hand: with a strict majority of ``recent`` holding a block,
    the latest of those that hold one, else the latest.

    Why a vote: as the arm reaches in, its fingers enter the crop around the hand, and now and
    then one frame reads as an empty hand. Taken at face value, that one frame makes Wait for
    human stop the arm mid-path and find new goals (seen in the closed-loop bench: pinch-side
    approaches stopped and restarted six times). With three estimates, one odd frame is
    outvoted, and a real change (the block taken, a new grasp) counts after two. A tie is no
    majority: the latest estimate speaks."""
    holds = [e for e in recent if e.hand_has_obj and e.hand_pose is not None]
    if 2 * len(holds) > len(recent):
        return holds[-1]
    return recent[-1]


PROBABILITY_FLOOR = 1e-6
"""Probabilities are floored here before they are multiplied: one frame's near-zero for the right
class (a crop the arm half fills) must not veto it for the whole window."""


def fused(recent: Sequence[GraspEstimate]) -> GraspEstimate:
    """The estimate that speaks for a hand: the class posterior of its ``recent`` estimates taken
    as independent evidence of one unchanging grasp (their probabilities multiplied, floored at
    PROBABILITY_FLOOR, normalised), carried by the latest estimate that agrees with it (the
    latest of the fused class, else the latest that holds, or does not hold, as the fused
    class does), with the fused ``label``, ``probabilities``, ``entropy`` and ``hand_has_obj``.
    Without probabilities on at least two estimates, :func:`voted`.

    Why: in closed loop the classifier reads single frames of a hand that moves, turns and
    has the robot's arm nearby: measured on the bench (seed 0, 30 trials each of attentive
    and freeform), one frame in three of an in-taxonomy grasp fell to the entropy gate, and
    each such frame stopped the arm and threw its goal away. Fused over three frames, one in
    ten does, while 44 % of out-of-taxonomy frames still do (93 % one frame at a time: the
    gate is weaker on them, and docs/bench.md says what that costs). A majority vote over
    labels keeps an odd frame from changing the label but not from unsettling the entropy."""
    with_p = [e for e in recent if e.probabilities is not None and len(e.probabilities) == len(GRASP_CLASSES)]
    if len(with_p) < 2:
        return voted(recent)
    logp = np.log(np.clip(np.array([e.probabilities for e in with_p], dtype=float), PROBABILITY_FLOOR, 1.0)).sum(axis=0)
    q = np.exp(logp - logp.max())
    q /= q.sum()
    label = GRASP_CLASSES[int(np.argmax(q))]
    holds = label in HOLDING_CLASSES
    placed = [e for e in recent if e.hand_pose is not None] or list(recent)
    carrier = next((e for e in reversed(placed) if e.label == label), None) or \
        next((e for e in reversed(placed) if e.hand_has_obj == holds), placed[-1])
    entropy = float(-(q * np.log(np.clip(q, 1e-12, 1.0))).sum())
    return carrier.model_copy(update={"label": label, "probabilities": [float(v) for v in q], "entropy": entropy,
                                      "hand_has_obj": holds})


def medoid_estimate(recent: Sequence[GraspEstimate], method: str, max_sigma_m: float | None = None,
                    label: str | None = None) -> tuple[np.ndarray, GraspEstimate] | None:
    """The block pose (4x4, panda_link0) the plans use and the estimate it came from: of
    ``recent`` estimates that hold the fused class (:func:`fused`), the one whose block position lies nearest
    all the others (the medoid); the latest with fewer than MEDOID_MIN; None when none places a
    block. ``max_sigma_m``: use the classifier's measured block up to this uncertainty
    (handover.services.tasker.scene.object_pose); ``label``: the fused class when the caller has
    it already.

    Why not the latest: the block pose comes from the tracked wrist (or the crop around it),
    and the body tracker now and then misplaces a hand by several centimetres for a few
    frames. A plan made for such a frame puts the fingers where the person's fingers are
    (seen in the closed-loop bench as gripper-hand contacts). The medoid of a short window
    ignores a misplacement shorter than half the window (one frame in three), follows a real
    move within two frames, and, unlike a mean, stays a pose the classifier reported. Measured
    blocks, where the window has any, are taken before nominal places: the box fit fails on
    about one frame in four of a power grasp (bench, seed 0), and a nominal place among
    measured ones would make the plan forget the block's size and the fingers around it."""
    label = fused(recent).label if label is None else label
    pairs = [(T, e) for T, e in ((scene.object_pose(e, method, max_sigma_m), e) for e in recent
                                 if e.label == label and e.hand_has_obj) if T is not None]
    if not pairs and label in HOLDING_CLASSES:  # no single frame read the fused class: place it as that class
        pairs = [(T, e) for T, e in ((scene.object_pose(e, method, max_sigma_m), e)
                                     for e in (e.model_copy(update={"label": label}) for e in recent if e.hand_has_obj))
                 if T is not None]
    if not pairs:
        return None
    measured = [(T, e) for T, e in pairs if scene.measured(e, method, max_sigma_m)]
    if measured:  # a block the crop showed before one placed by the class: the fit fails on some frames, not all
        pairs = measured
    if len(pairs) < MEDOID_MIN:
        return pairs[-1]
    P = np.array([T[:3, 3] for T, _ in pairs])
    cost = np.linalg.norm(P[:, None] - P[None], axis=2).sum(axis=1)
    return pairs[int(np.argmin(cost))]


def medoid_pose(recent: Sequence[GraspEstimate], method: str, max_sigma_m: float | None = None) -> np.ndarray | None:
    """The pose of :func:`medoid_estimate`, or None."""
    m = medoid_estimate(recent, method, max_sigma_m)
    return None if m is None else m[0]


def uncertain(est: GraspEstimate | None, s: TaskerSettings) -> bool:
    """The entropy gate: a classification too unsure to take a block from (entropy above
    ``gate_entropy_max`` or top probability below ``gate_top_min``).

    Why: the classifier always names a class, even for a grasp outside the taxonomy. Acting on
    the likeliest class of an unsure reading sends the gripper into fingers that are not where
    that class puts them, and again each time it replans. The thresholds come from the shipped
    model, calibrated (its card's temperature), on crops of unseen subjects (the settings'
    descriptions): in-taxonomy readings stay under 0.34-0.46 nats at the 99th percentile,
    out-of-taxonomy ones spread up to 1.7 of the 1.95 possible. Only a hand that holds a block
    is gated: an empty hand is never approached, whatever its reading."""
    if est is None or not s.gate_enabled or est.probabilities is None:
        return False
    h = est.entropy if est.entropy is not None else 0.0
    return h > s.gate_entropy_max or max(est.probabilities) < s.gate_top_min


def hidden_by_tracker(body: BodyFrame | None, side: str, est: GraspEstimate) -> bool:
    """The body tracker reports this hand's palm as predicted, not seen (confidence LOW):
    something, most often our own arm, stands between the camera and the hand.

    Why it matters: the crop around a hidden hand holds a fraction of its points, and the
    classifier reads such a crop as an empty hand or another grasp (seen in the closed-loop
    bench: a lifting grasp read as "others" and "pinch-side" for 25 s while the arm, halted
    by Wait for human on those very readings, stood in the camera's way). So a hidden hand
    keeps its last class for ``occlusion_hold_s`` while its place follows the tracker (a
    drifting hand must move its block), and after that Wait for human takes the arm home
    out of the view."""
    if body is None:
        return False
    j = HAND_JOINTS[side][1]
    return any(b.body_id == est.body_id and int(b.confidence[j]) == CONFIDENCE_LOW for b in body.bodies)


def class_held(est: GraspEstimate, held: GraspEstimate) -> GraspEstimate:
    """``est`` (of a hidden hand: its place is the tracker's, its class is not to be trusted)
    with the class of ``held``, the hand's fused estimate from before it was hidden. A block
    measured from the crop of a hidden hand is dropped: the crop holds what hides the hand
    (most often the gripper, whose flat fingers fit a box as well as a block does)."""
    return est.model_copy(update={"status": "ok", "label": held.label, "probabilities": held.probabilities,
                                  "entropy": held.entropy, "hand_has_obj": held.hand_has_obj, "grasp_pose": None,
                                  "object_pose": None, "object_size": None, "object_sigma_m": None,
                                  "hand_points": None})


class HeldBlock(NamedTuple):
    """The last block measured for a hand, with what it was measured with."""

    pose: np.ndarray
    size: tuple
    points: tuple | None
    label: str
    palm: np.ndarray
    """The palm position then: the block moves with it."""


class Perception:
    """Both hands' tracks and the target hand, updated once per executive tick."""

    def __init__(self, settings: TaskerSettings):
        self.s = settings
        self.tracks: dict[str, HandTrack] = {side: HandTrack(deque(maxlen=settings.pose_window)) for side in SIDES}
        self.target: str | None = None
        """The hand the predicates are about (kept while no hand is observed)."""
        self.body: BodyFrame | None = None
        """The body tracker's frame of this tick, when fresh."""
        self.held_block: dict[str, HeldBlock] = {}
        """Per hand, the last measured block: what :meth:`object_block` gives while the gripper is
        at the hand."""

    def update(self, estimates: Mapping[str, Seen], body: Seen | None, now: float) -> None:
        """Follow each hand with its latest estimate (and the body frame), then pick the target."""
        s = self.s
        self.body = body.msg if body is not None and now - body.at <= s.perception_timeout_s else None
        for side in SIDES:
            self._follow(side, self.tracks[side], estimates.get(side), now)
        self._choose_target()

    def _follow(self, side: str, tr: HandTrack, seen: Seen | None, now: float) -> None:
        s = self.s
        est = seen.msg if seen is not None else None
        live = est is not None and now - seen.at <= s.perception_timeout_s
        fresh = live and est.status == "ok" and est.hand_position is not None
        hidden = live and hidden_by_tracker(self.body, side, est)
        tr.hidden = hidden
        if fresh and not hidden:
            tr.ok_at = now
        hold = (live and (hidden or est.status in OCCLUDED) and tr.seen is not None
                and now - tr.ok_at <= s.occlusion_hold_s)
        arrived = est
        if hidden:
            fresh = hold and est.hand_position is not None and est.hand_pose is not None
            if fresh:  # the tracker still places the hand: follow its place, keep its class
                est = class_held(est, tr.fused)
        if not fresh and hold:
            # the tracker still places the hand but the camera cannot see it (the arm is in the
            # way): it is where it was a moment ago, not gone
            tr.streak += 1
            tr.motion = 0.0
        elif fresh:
            pos = np.asarray(est.hand_position, dtype=float)
            tr.motion = float(np.linalg.norm(pos - tr.position)) if tr.position is not None and tr.streak else math.inf
            if tr.seen is not arrived:  # a new estimate, not the last one read again
                tr.recent.append(est)
            tr.position, tr.streak, tr.seen = pos, tr.streak + 1, arrived
        else:
            tr.lose()
            return
        tr.observed = True
        tr.fused = fused(tr.recent)
        tr.holding = tr.fused.hand_has_obj

    def _choose_target(self) -> None:
        """A holding hand over the table before one that is not (a hand resting at the side may
        be misread as holding), then any holding hand, then any hand observed; among equals the
        one already chosen, then the right."""
        holding = [side for side in SIDES if self.tracks[side].holding]
        observed = [side for side in SIDES if self.tracks[side].observed]
        over = [side for side in holding if self.over_table(self.tracks[side].position)]
        pool = over or holding or observed
        if self.target not in pool and pool:
            self.target = pool[0]

    def over_table(self, position: np.ndarray | None) -> bool:
        """``position`` lies inside the hand_over_table volume."""
        return position is not None and bool(np.all(position >= np.asarray(self.s.table_min))
                                             and np.all(position <= np.asarray(self.s.table_max)))

    # -- the target hand --------------------------------------------------------------------------

    def _target_track(self) -> HandTrack | None:
        return self.tracks.get(self.target) if self.target is not None else None

    def estimate(self) -> GraspEstimate | None:
        """The target hand's fused estimate (:func:`fused`), while it is observed."""
        tr = self._target_track()
        return tr.fused if tr is not None and tr.observed else None

    def holding(self) -> bool:
        """The target hand is observed and holds a block."""
        tr = self._target_track()
        return tr is not None and tr.holding

    def object_pose(self, method: str) -> np.ndarray | None:
        """The target hand's block pose for ``method`` (see :func:`medoid_pose`), while it holds one."""
        m = self.object_block(method)
        return None if m is None else m[0]

    def object_block(self, method: str, measured: bool = True) -> tuple[np.ndarray, tuple | None, tuple | None] | None:
        """The target hand's block pose, its measured size and the hand's points around it
        (both None: not measured), while it holds one.

        ``measured`` False (the gripper is at the hand, and a box fitted to the crop may be
        fitted to the gripper's own fingers): the last block measured before, moved with the
        palm since, when the hand still holds the class it was measured with; else the nominal
        place. Why not the nominal place at once: it lies 1-3 cm from the measured block, so the
        goal planned for the measured one would count as "the block moved" the moment the
        gripper came close, and a plan made there would forget the block's size and the
        fingers around it (bench: most plans that put the gripper on a finger were such)."""
        tr = self._target_track()
        if tr is None or not tr.holding:
            self.held_block.pop(self.target, None)
            return None
        label = tr.fused.label
        sigma = self.s.block_sigma_max_m if measured else None
        m = medoid_estimate(tr.recent, method, sigma, label)
        if m is None:
            return None
        T, est = m
        if measured:
            size = scene.object_size(est, method, sigma)
            if size is None:  # no frame of the window measured it: the medoid is a nominal place
                return T, None, None
            points = scene.hand_points(est, method, sigma)
            self.held_block[self.target] = HeldBlock(T, size, points, label, tr.position.copy())
            return T, size, points
        held = self.held_block.get(self.target)
        if held is None or held.label != label:
            return T, None, None
        d = tr.position - held.palm
        T = held.pose.copy()
        T[:3, 3] += d
        points = None if held.points is None else tuple(tuple(float(v) for v in np.add(q, d)) for q in held.points)
        return T, held.size, points

    def uncertain(self) -> bool:
        """The target hand's fused estimate fails the entropy gate (see :func:`uncertain`)."""
        return uncertain(self.estimate(), self.s)

    def position(self) -> np.ndarray | None:
        """Where the target hand's palm is, while it is observed."""
        tr = self._target_track()
        return tr.position if tr is not None and tr.observed else None

    def stable(self) -> bool:
        """The target hand is stable (see :meth:`HandTrack.stable`)."""
        tr = self._target_track()
        return tr is not None and tr.stable(self.s.stable_ticks, self.s.stable_motion_m)

    def hidden(self) -> bool:
        """The target hand is hidden from the camera (see :func:`hidden_by_tracker`)."""
        tr = self._target_track()
        return tr is not None and tr.hidden

    # -- every hand ---------------------------------------------------------------------------------

    def hands(self, camera: CameraInfo | None) -> list[np.ndarray]:
        """Every hand position perception vouches for now (panda_link0): the tracks of fresh
        estimates and the body frame's palm joints the tracker reports at all."""
        out = [tr.position for tr in self.tracks.values() if tr.seen is not None]
        if self.body is not None and camera is not None:
            T = pose_matrix(camera.base_from_camera)
            for b in self.body.bodies:
                for side in SIDES:
                    j = HAND_JOINTS[side][1]
                    if int(b.confidence[j]) > 0:
                        out.append(T[:3, :3] @ np.asarray(b.positions[j], dtype=float) + T[:3, 3])
        return out
