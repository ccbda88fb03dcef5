"""The closed-loop handover world: a simulated person who presents a block and reacts to the robot.

A recorded feed cannot answer the robot: its hand never lets go and never flinches. This world
can. Each trial is one person (a subject the classifier never saw: population index
``SUBJECT_BASE`` + trial) who walks up with the block at their side, raises it over the table
and holds it out, and then:

- **lets go** once the gripper holds the block (the robot stand-in reports ``object_attached``):
  ``RELEASE_DELAY_S`` later the fingers open (the truth's ``holding`` turns false), the hand
  draws back towards the body and the arm goes down to the person's side;
- **pulls back on contact**: when the Franka hand or fingers touch the hand's skin (exact
  capsule-against-mesh distance, ``handover.shared.panda.gripper_min_distance``), the hand jerks
  ``FLINCH_M`` back towards the body, waits, and offers the block again where it was once the
  gripper is ``CLEAR_M`` away from there (nobody pushes a hand back into a gripper).

Every touch of the robot on the person is recorded (:attr:`ClosedLoopWorld.touches`: when,
which link, which body part), not only the gripper on the offering hand: HandoverSim (Chao et
al., ICRA 2022) fails a handover on any contact between any robot link and the person, at a
force threshold of 0. The arm's links are the capsules the camera draws
(``handover.world.robot``), tested exactly against the person's capsules (hands, forearms, upper
arms, shoulders, neck, legs) and, through coal, against the torso, hip and head ellipsoids; the
Franka hand and fingers are tested with their exact meshes against every capsule but the
offering hand's skin (the flinch test has that one) and as boxes against the ellipsoids.
Bounding spheres keep the exact tests to the few pairs that can touch. These touches make
nobody flinch: they are counted (``arm_contacts``) and scored.

The block lives in one of three places: the hand (its pose comes from the hand pose), the
gripper (fixed in the TCP frame from the moment the robot attached it), or the table (where the
robot stand-in dropped it). The camera sees the person, the table, the block and the robot
(``handover.world.robot``), so the arm occludes the hand as it reaches in; the body tracker loses
a hand hidden behind the arm (confidence LOW, as the Azure Kinect SDK reports predicted joints).

The person models, after the paper's user study (Table II):

- ``attentive``: one of the five holding grasps (cycled over trials, so every grasp gets its
  share), the hand held still (a few millimetres of sway);
- ``freeform``: any grasp: 77 % of them in the taxonomy (the paper's share), the rest grasps
  outside it (``handover.world.poses.sample_untaxonomic_pose``); more sway, sometimes one
  reposition of the hand;
- ``distracted``: a taxonomy grasp, with unintended drift (a slow wander of several
  centimetres), repositions of the hand and, in half the trials, a change of grasp partway
  through the robot's approach.

Rendering is restricted to what the classifier reads: the crop box around each tracked hand
(the rest of the frame stays 0, "no reading"), so a frame costs a few milliseconds rather than
the ~70 ms of a full frame. Everything is deterministic from ``(seed, index)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cache

import coal
import numpy as np

from handover.shared.body import CONFIDENCE_LOW, HAND_JOINTS
from handover.shared.geometry import matrix_pose
from handover.shared.handcrop import CROP_RADIUS, crop_box
from handover.shared.messages import (
    BodyFrame,
    CameraInfo,
    DepthFrame,
    RobotState,
    Truth,
    TruthHand,
)
from handover.shared.panda import gripper_min_distance, load_panda, obstacle_shapes, tcp_pose
from handover.shared.taxonomy import HOLDING_CLASSES
from handover.world.camera import (
    WFOV_2X2BINNED,
    DepthMemo,
    Primitives,
    depth_mode,
    render_depths,
    sensor_noise_for_crop,
)
from handover.world.episodes import CAMERA_TARGET, _slerp, _smooth, handover_point
from handover.world.hand import BodyDims, HandModel, HandSkin, subject
from handover.world.poses import HandPose, sample_pose, sample_untaxonomic_pose
from handover.world.robot import (
    BOX_NAMES,
    LINK_NAMES,
    paired_segment_distances,
    point_segment_distances,
    robot_primitives,
    segment_blocked,
)
from handover.world.scene import (
    TABLE_HEIGHT,
    HandState,
    Person,
    Scene,
    compose,
    look_at,
    place_hand,
    rest_wrist,
)
from handover.world.tracker import DEFAULT_TRACKER, BodyTracker, body_frame

CONDITIONS = ("attentive", "freeform", "distracted")
"""The person models, after the paper's user-study conditions."""
CAMERA_POSITION = (0.1, -0.45, 0.40)
"""The Kinect of the closed-loop cell: on the robot's side, off to its right and below the arm's
home pose. The recorded episodes' camera (0.0, -0.45, 0.62) looks past the gripper at home, and
for tall subjects, who hold the block high, the gripper cut into the crop around the hand (the
sight line came within 0 cm of it); from here it keeps at least 6 cm clear over 20 subjects
(checked with ``robot.segment_blocked``), inside the dataset's camera range."""
DEPTH_MODE = WFOV_2X2BINNED.name
"""The closed-loop Kinect runs in its wide binned mode (512 x 512 over 120 degrees): it sees the
whole cell and has a quarter of NFOV unbinned's pixels per degree, so a crop costs about a
quarter to render and to cut, which is what lets the bench run many times faster than real
time. The classifier was trained on NFOV unbinned crops; on 75 closed-loop frames it read
97.3 % right in this mode against 98.7 % in NFOV (tests/test_closed_loop.py holds it to 80 %)."""
SUBJECT_BASE = 5000
"""Bench subjects are population indices 5000 + trial: the dataset's are 0..N, episodes' 100+."""
IN_TAXONOMY_SHARE = 0.77
"""Share of freeform grasps inside the taxonomy (the paper's user study)."""
OFFER_Z_RANGE = (0.28, 0.50)
DRIFT_M = (0.015, 0.035)
DRIFT_HZ = (0.05, 0.15)
"""A distracted person's hand wanders (amplitude, m; frequency, Hz): up to ~3 cm/s, slow
enough that they do not notice, fast enough to carry the block off a plan within a second."""
RAISE_S = 1.0
RELEASE_DELAY_S = 0.15
"""From the robot holding the block to the hand opening."""
OPEN_S = 0.25
WITHDRAW_M = 0.15
"""On letting go the hand first draws back this far towards the body (and a little up), away
from the gripper, which came from the robot's side; then the fingers open and the arm drops to
the side. (Only gripper-hand contact counts: the skin passing through the block does not.)"""
RETRACT_AFTER_S = 0.5
RETRACT_S = 1.2
REACH_LIMIT = 0.97
"""The wrist stays within this fraction of the arm's length from the shoulder."""
FOLD_LIMIT = 0.25
"""...and at least this fraction of it away (a folded elbow's flesh stops the wrist there): a
flinch back towards the body on top of a reposition brought one wrist 5.7 cm from the shoulder,
which no elbow reaches (the full run of session 29 scored that trial an error)."""
CLEAR_M = 0.25
"""After a flinch, the hand comes back only once the gripper is this far from where it will be."""
FLINCH_M = 0.12
FLINCH_S = 0.35
FLINCH_HOLD_S = 1.0
RETURN_S = 1.0
CONTACT_RANGE_M = 0.40
"""Gripper centre (``GRIPPER_CENTRE``) farther than this from the palm: no contact test at all."""
GRIPPER_CENTRE = np.array([0.0, 0.0, -0.045])
"""The middle of the Franka hand and fingers, TCP frame (all their shapes lie within 0.155 m)."""
GRIPPER_BOUND_M = 0.16
"""A sphere of this radius about ``GRIPPER_CENTRE`` holds the Franka hand and fingers at any
width (tests/test_closed_loop.py checks it against their bounding spheres)."""
CONTACT_MARGIN_M = 1e-6
"""A skin capsule goes to the exact test when a gripper shape's bounding sphere comes within
this of it: zero would do, the margin only absorbs rounding."""
GRAVITY = 9.81
"""m/s^2: how long a released block takes to reach the table."""
_BACK = np.array([1.0, 0.0, 0.25]) / np.linalg.norm([1.0, 0.0, 0.25])
"""Towards the person (who stands at +x) and a little up: the direction of a flinch."""


@dataclass(frozen=True)
class Move:
    """A palm displacement ramped in (smoothstep) over ``[t0, t0 + duration]`` and kept."""

    t0: float
    duration: float
    delta: np.ndarray

    def at(self, t: float) -> np.ndarray:
        return self.delta * _smooth((t - self.t0) / self.duration)


@dataclass
class Script:
    """What the person will do, drawn once per trial (see :func:`draw_script`)."""

    condition: str
    index: int
    pose: HandPose
    in_taxonomy: bool
    rest_s: float
    palm_offset: np.ndarray
    sway_m: float
    moves: list[Move] = field(default_factory=list)
    drift_m: float = 0.0
    drift_hz: float = 0.0
    change_at: float | None = None
    """When the grasp changes (s), or None."""
    change_to: HandPose | None = None
    phase: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def label(self) -> str:
        return self.pose.label


def draw_script(condition: str, seed: int, index: int, hand: HandModel, side: str) -> Script:
    """The trial's script for person model ``condition`` (see the module docstring)."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; expected one of {', '.join(CONDITIONS)}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC105ED, CONDITIONS.index(condition), index]))
    rest_s = float(rng.uniform(0.3, 0.8))
    present = rest_s + RAISE_S
    offset = rng.uniform([-0.04, -0.06, -0.03], [0.04, 0.06, 0.03])
    phase = rng.uniform(0, 2 * math.pi, 3)
    in_taxonomy = True
    if condition == "attentive":
        pose = sample_pose(HOLDING_CLASSES[index % len(HOLDING_CLASSES)], hand, side, rng)
        return Script(condition, index, pose, True, rest_s, offset, 0.003, phase=phase)
    if condition == "freeform":
        if rng.random() < IN_TAXONOMY_SHARE:
            pose = sample_pose(HOLDING_CLASSES[int(rng.integers(len(HOLDING_CLASSES)))], hand, side, rng)
        else:
            pose, in_taxonomy = sample_untaxonomic_pose(hand, side, rng), False
        moves = []
        if rng.random() < 0.3:
            moves.append(Move(present + float(rng.uniform(1.5, 5.0)), 0.8, _horizontal(rng, 0.05, 0.10)))
        return Script(condition, index, pose, in_taxonomy, rest_s, offset, 0.005, moves, phase=phase)
    pose = sample_pose(HOLDING_CLASSES[int(rng.integers(len(HOLDING_CLASSES)))], hand, side, rng)
    moves = []
    t = present
    for _ in range(3):
        t += float(rng.exponential(3.0)) + 0.8
        if rng.random() < 0.5:
            moves.append(Move(t, 0.7, _horizontal(rng, 0.06, 0.14)))
    change_at = change_to = None
    if rng.random() < 0.5:
        other = [c for c in HOLDING_CLASSES if c != pose.label]
        change_to = sample_pose(other[int(rng.integers(len(other)))], hand, side, rng)
        change_at = present + float(rng.uniform(1.5, 5.0))
    return Script(condition, index, pose, True, rest_s, offset, 0.004, moves, float(rng.uniform(*DRIFT_M)),
                  float(rng.uniform(*DRIFT_HZ)), change_at, change_to, phase)


def offer_height(subj) -> float:
    """Palm height over the table (m) of a person offering an object: elbow bent about a right
    angle, the forearm level, so the hand is at elbow height (shoulder height less the upper
    arm), within OFFER_Z_RANGE. (The recorded episodes' ``handover_point`` holds the hand lower,
    the arm almost straight, as someone waiting rather than offering.)"""
    d = BodyDims.of(subj)
    return float(np.clip(d.shoulder_height - d.upper_arm - TABLE_HEIGHT, *OFFER_Z_RANGE))


def _hang(pose: HandPose, hand: HandModel) -> np.ndarray:
    """How much higher the palm goes so that the block, not the palm, is at the offering height.

    A person offers the object: holding it from above (pinch-top, lifting) they raise the hand by
    as much as the block hangs below the palm, rather than holding the block that much lower
    (which would put it within a few centimetres of the table, where no gripper fits under it).
    """
    T = place_hand(pose, hand, Person(0.0, 0.0), np.zeros(3)).T_base_wrist
    if pose.block is None:
        return np.zeros(3)
    below = -float((T @ pose.block.pose())[2, 3])
    return np.array([0.0, 0.0, max(0.0, below)])


def _horizontal(rng, lo: float, hi: float) -> np.ndarray:
    a = rng.uniform(0, 2 * math.pi)
    d = rng.uniform(lo, hi)
    return np.array([0.5 * d * math.cos(a), d * math.sin(a), rng.uniform(-0.3, 0.3) * d])


@cache
def _gripper_spheres() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bounding spheres ``handover.shared.panda.gripper_min_distance`` bounds the Franka hand's and
    fingers' shapes with, in the TCP frame: centres at width 0 (n, 3), their shift per metre
    of width (n, 3), radii (n,)."""
    shapes = load_panda().gripper
    centres = np.array([s.closed[:3, :3] @ s.center + s.closed[:3, 3] for s in shapes])
    return centres, np.array([s.slide for s in shapes]), np.array([s.radius for s in shapes])


def skin_bound(skin: HandSkin) -> tuple[np.ndarray, float]:
    """A sphere (centre, radius) holding every capsule and sphere of ``skin``: a capsule lies
    within its radius of its segment, and a segment within the farther of its two ends."""
    ends = np.concatenate([skin.a, skin.b, skin.sphere_c])
    c = ends.mean(axis=0)
    caps = np.maximum(np.linalg.norm(skin.a - c, axis=1), np.linalg.norm(skin.b - c, axis=1)) + skin.r
    spheres = np.linalg.norm(skin.sphere_c - c, axis=1) + skin.sphere_r
    return c, float(np.concatenate([caps, spheres]).max())


def gripper_reach(T_tcp: np.ndarray, width: float, skin: HandSkin,
                  bound: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the skin's capsules and spheres that some gripper shape's bounding sphere
    reaches (within ``CONTACT_MARGIN_M``), the gripper at ``T_tcp`` with the fingers ``width``
    apart (base frame, as ``skin``).

    Why: only these can touch the gripper, so ``gripper_min_distance`` over them alone is <= 0
    exactly when it is over the whole skin, and building coal shapes for the rest (the exact
    test's main cost) is saved; most ticks none is reached and there is no exact test at all.

    ``bound``: :func:`skin_bound` of ``skin``. When every gripper sphere is farther than
    ``CONTACT_MARGIN_M`` (plus 1 um for rounding) from that one sphere, none can reach a
    capsule or a sphere inside it, so the answer (none) is given without the per-capsule
    distances: the same answer, for the gripper passing near the hand without touching it."""
    c0, slide, radii = _gripper_spheres()
    c = (c0 + width * slide) @ T_tcp[:3, :3].T + T_tcp[:3, 3]
    if bound is not None and (np.linalg.norm(c - bound[0], axis=1) - radii).min() > bound[1] + CONTACT_MARGIN_M + 1e-6:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    reach = radii[:, None] + CONTACT_MARGIN_M
    caps = (point_segment_distances(c, skin.a, skin.b) - skin.r <= reach).any(axis=0)
    spheres = (np.linalg.norm(c[:, None] - skin.sphere_c[None], axis=2) - skin.sphere_r <= reach).any(axis=0)
    return np.flatnonzero(caps), np.flatnonzero(spheres)


@dataclass
class Event:
    t: float
    what: str
    detail: str = ""


@dataclass(frozen=True)
class Touch:
    """The start of one contact of the robot with the person: when (s), which robot link
    (``handover.world.robot.LINK_NAMES``, ``BOX_NAMES``, or ``gripper`` for the Franka hand's
    meshes), which body part (``handover.world.scene.Scene.person_parts``)."""

    t: float
    link: str
    part: str


def _coal_transform(R: np.ndarray, p: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(R), np.ascontiguousarray(p))


def robot_spheres(robot: Primitives, T_tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The broad phase's spheres of the robot (centres, radii): each link capsule, the whole
    gripper (``GRIPPER_CENTRE``, ``GRIPPER_BOUND_M``), each box. A function of the arm's pose
    alone, so :class:`ClosedLoopWorld` keeps them with its memo of the arm's primitives."""
    centre = T_tcp[:3, :3] @ GRIPPER_CENTRE + T_tcp[:3, 3]
    r_c = np.concatenate([0.5 * (robot.cap_a + robot.cap_b), centre[None], robot.box_c])
    r_r = np.concatenate([0.5 * np.linalg.norm(robot.cap_b - robot.cap_a, axis=1) + robot.cap_r, [GRIPPER_BOUND_M],
                          np.linalg.norm(robot.box_h, axis=1)])
    return r_c, r_r


def person_spheres(person: Primitives) -> tuple[np.ndarray, np.ndarray]:
    """The broad phase's spheres of the person (centres, radii): each capsule, each
    ellipsoid. A function of the scene alone, so :class:`ClosedLoopWorld` makes them once per
    scene (the robot is tested against one scene twice a tick)."""
    p_c = np.concatenate([0.5 * (person.cap_a + person.cap_b), person.ell_c])
    p_r = np.concatenate([0.5 * np.linalg.norm(person.cap_b - person.cap_a, axis=1) + person.cap_r, person.ell_r.max(axis=1)])
    return p_c, p_r


def robot_person_touches(robot: Primitives, T_tcp: np.ndarray, width: float, person: Primitives,
                         cap_parts: tuple[str, ...], ell_parts: tuple[str, ...], skip: str,
                         spheres: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None) -> set[tuple[str, str]]:
    """The (robot link, body part) pairs in contact now (distance <= 0).

    ``robot``: the arm as :func:`handover.world.robot.robot_primitives` draws it (link
    capsules, then the hand and finger boxes); ``T_tcp``, ``width``: the gripper, whose exact
    meshes are tested against the person's capsules; ``person``: the person's capsules
    (``cap_parts`` names them) and ellipsoids (``ell_parts``); ``skip``: the part the gripper is
    not tested against here (the offering hand, which :meth:`ClosedLoopWorld.check_contact`
    tests with its flinch).

    One broad phase of bounding spheres (each link capsule, the whole gripper, each box; each
    person capsule and ellipsoid) picks the pairs that can touch; most calls it finds none and
    the call ends there. Then link-capsule pairs are exact in numpy, the gripper's meshes go to
    ``gripper_min_distance`` per body part, and pairs with an ellipsoid to coal.

    ``spheres``: :func:`robot_spheres` then :func:`person_spheres` of these very shapes, when
    the caller keeps them (the same arrays this computes without them)."""
    out: set[tuple[str, str]] = set()
    nl, nc = len(robot.cap_r), len(person.cap_r)
    if spheres is None:
        spheres = (*robot_spheres(robot, T_tcp), *person_spheres(person))
    r_c, r_r, p_c, p_r = spheres
    near = np.linalg.norm(r_c[:, None] - p_c[None], axis=2) <= r_r[:, None] + p_r[None] + CONTACT_MARGIN_M
    if not near.any():
        return out
    i, j = np.nonzero(near[:nl, :nc])
    if len(i):  # link capsules against person capsules: exact
        d = paired_segment_distances(robot.cap_a[i], robot.cap_b[i], person.cap_a[j], person.cap_b[j])
        for k in np.flatnonzero(d <= robot.cap_r[i] + person.cap_r[j]):
            out.add((LINK_NAMES[i[k]], cap_parts[j[k]]))
    caps = [j for j in np.flatnonzero(near[nl, :nc]) if cap_parts[j] != skip]
    if caps:  # the gripper's meshes against person capsules, by the spheres of its shapes first
        c0, slide, radii = _gripper_spheres()
        c = (c0 + width * slide) @ T_tcp[:3, :3].T + T_tcp[:3, 3]
        a, b, r = person.cap_a[caps], person.cap_b[caps], person.cap_r[caps]
        reached = (point_segment_distances(c, a, b) - r <= radii[:, None] + CONTACT_MARGIN_M).any(axis=0)
        by_part: dict[str, list] = {}
        for k in np.flatnonzero(reached):
            by_part.setdefault(cap_parts[caps[k]], []).append((a[k], b[k], float(r[k])))
        for part, capsules in by_part.items():
            if gripper_min_distance(T_tcp, width, capsules, []) <= 0.0:
                out.add(("gripper", part))
    names = LINK_NAMES + ("gripper",) + BOX_NAMES
    request = coal.DistanceRequest()
    for i, j in zip(*np.nonzero(near[:, nc:]), strict=True):  # anything against an ellipsoid: coal
        if i < nl:
            ((_, shape, T),) = obstacle_shapes(capsules=[(robot.cap_a[i], robot.cap_b[i], float(robot.cap_r[i]))])
            tf = _coal_transform(T[:3, :3], T[:3, 3])
        elif i == nl:
            continue  # the gripper meets the ellipsoids as its boxes
        else:
            k = i - nl - 1
            shape, tf = coal.Box(*(2.0 * robot.box_h[k])), _coal_transform(robot.box_R[k], robot.box_c[k])
        ell = coal.Ellipsoid(*person.ell_r[j])
        if coal.distance(shape, tf, ell, _coal_transform(person.ell_R[j], person.ell_c[j]), request, coal.DistanceResult()) <= 0.0:
            out.add((names[i], ell_parts[j]))
    return out


class ClosedLoopWorld:
    """One trial's world (see the module docstring). Drive it with :meth:`update` once per
    tick and :meth:`check_contact` as often as the robot moves; read it with :meth:`truth`,
    :meth:`camera_info`, :meth:`track` and :meth:`depth`."""

    def __init__(self, condition: str, seed: int, index: int, side: str = "right", frame_hz: float = 10.0,
                 cell: str = "cell0", crop_radius: float = CROP_RADIUS, mode: str = DEPTH_MODE):
        self.condition, self.seed, self.index, self.side, self.cell = condition, seed, index, side, cell
        self.subject = subject(seed, SUBJECT_BASE + index)
        self.hand = HandModel(self.subject)
        self.script = draw_script(condition, seed, index, self.hand, side)
        palm0, x0 = handover_point(self.subject, side)
        palm0[2] = offer_height(self.subject)
        self.palm0 = palm0 + self.script.palm_offset + _hang(self.script.pose, self.hand)
        self.person = Person(x0 + float(self.script.palm_offset[0]), float(self.script.palm_offset[1]) * 0.5)
        self.mode = depth_mode(mode)
        self.T_cam = look_at(CAMERA_POSITION, CAMERA_TARGET)
        self.crop_radius = crop_radius
        rate = 30.0 / frame_hz  # the tracker's error model is per 30 fps frame: same statistics per second
        model = dataclasses.replace(DEFAULT_TRACKER, error_start=min(1.0, DEFAULT_TRACKER.error_start * rate),
                                    error_mean_frames=max(1.0, DEFAULT_TRACKER.error_mean_frames / rate))
        self.tracker = BodyTracker(np.random.default_rng(np.random.SeedSequence([seed, 0x7EAC, index])), model)
        self.noise_rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF7A3E, index]))
        self.t = 0.0
        self.events: list[Event] = []
        self.moves: list[Move] = list(self.script.moves)
        self.released_at: float | None = None
        self.block_state = "hand"
        self._block_local: np.ndarray | None = None
        self._block_T: np.ndarray | None = None
        self.block_size: np.ndarray = self.script.pose.block.size.copy()
        self.landed: np.ndarray | None = None
        """Where the robot put the block down (base frame), once it has."""
        self.contacts = 0
        """Touches of the gripper on the offering hand (each makes the person flinch)."""
        self.arm_contacts = 0
        """Touches of any other robot link on any part of the person, and of the gripper on any
        part but the offering hand."""
        self.touches: list[Touch] = []
        """Every touch of the robot on the person as it began, both kinds, in time order."""
        self.dropped_at: float | None = None
        """When a block the robot let go of reached the table."""
        self._touching: set[tuple[str, str]] = set()
        self._arm_memo: tuple[np.ndarray, float, Primitives, tuple[np.ndarray, np.ndarray]] | None = None
        """(q, width, the arm's primitives, their broad-phase spheres) of the last contact test;
        :meth:`update` takes the primitives from here when the tick's arm is the same."""
        self._person_memo = None
        """(scene count, the person's shapes, their part names, their broad-phase spheres)."""
        self._in_contact = False
        self._contact_key = None
        self._scene_count = 0
        """Counts composed scenes: the key of the per-scene caches (an id() of a freed scene can
        come back for the next one)."""
        self._skin_cache = None
        self._flinch_until = -math.inf
        self._flinch_back: tuple[float, np.ndarray] | None = None
        """(earliest time, displacement) of a flinch not yet undone."""
        self._present_T: np.ndarray | None = None
        self.robot_q: np.ndarray | None = None
        self.robot_width = 0.08
        self._robot_prims: Primitives | None = None
        self._tcp_memo: tuple[np.ndarray, np.ndarray] | None = None
        self._depth_memo = DepthMemo()
        self._rest_T = rest_wrist(self.subject, self.person, side)
        self._rest_T.setflags(write=False)  # handed to every scene while the arm hangs: shared, so read-only
        d = BodyDims.of(self.subject)
        sign = 1.0 if side == "left" else -1.0
        self._shoulder = (self.person.T() @ np.array([0.0, sign * d.shoulder_half_width, d.shoulder_height, 1.0]))[:3]
        self._reach = REACH_LIMIT * (d.upper_arm + d.forearm)
        self._fold = max(FOLD_LIMIT * (d.upper_arm + d.forearm), abs(d.upper_arm - d.forearm) + 0.01)
        self.scene: Scene = self._compose(0.0)

    # -- the person -------------------------------------------------------------------------------

    def pose_at(self, t: float) -> HandPose:
        s = self.script
        pose = s.pose
        if s.change_at is not None and t >= s.change_at + 0.3:
            pose = s.change_to
        if self.released_at is not None and t >= self.released_at:
            # letting go: the hand draws back as it is, then the fingers open
            opened = 1.0 - _smooth((t - self.released_at - RETRACT_AFTER_S) / OPEN_S)
            pose = dataclasses.replace(pose, block=None, label="others", angles=pose.angles * opened)
        return pose

    def palm_at(self, t: float) -> np.ndarray:
        s = self.script
        p = self.palm0.copy()
        for m in self.moves:
            p += m.at(t)
        p += s.sway_m * np.sin(2 * math.pi * np.array([0.31, 0.23, 0.17]) * t + s.phase)
        if s.drift_m:
            p[:2] += s.drift_m * np.array([math.sin(2 * math.pi * s.drift_hz * t + s.phase[0]),
                                           math.sin(2 * math.pi * 0.7 * s.drift_hz * t + s.phase[1])])
        return p

    def _wrist(self, t: float, pose: HandPose) -> np.ndarray:
        s = self.script
        rest = self._rest_T
        if t < s.rest_s:
            return rest
        T = place_hand(pose, self.hand, self.person, self.palm_at(t)).T_base_wrist
        if s.change_at is not None and s.change_at <= t < s.change_at + 0.6:
            a = place_hand(s.pose, self.hand, self.person, self.palm_at(t)).T_base_wrist
            b = place_hand(s.change_to, self.hand, self.person, self.palm_at(t)).T_base_wrist
            T = _slerp(a, b, _smooth((t - s.change_at) / 0.6))
        if t < s.rest_s + RAISE_S:
            return _slerp(rest, T, _smooth((t - s.rest_s) / RAISE_S))
        if self.released_at is not None and t >= self.released_at + RETRACT_AFTER_S:
            if self._present_T is None:
                self._present_T = T
            return _slerp(self._present_T, rest, _smooth((t - self.released_at - RETRACT_AFTER_S) / RETRACT_S))
        return T

    def _reachable(self, T: np.ndarray) -> np.ndarray:
        """``T`` with its wrist pulled in along the line to the shoulder to within ``REACH_LIMIT``
        of the arm's length, or pushed out to ``FOLD_LIMIT`` of it: drift, repositions and
        flinches add up, and a person stretches only so far, and folds only so far."""
        v = T[:3, 3] - self._shoulder
        n = float(np.linalg.norm(v))
        if self._fold <= n <= self._reach:
            return T
        if n < 1e-9:  # at the shoulder itself: out the way the hanging arm points
            v, n = self._rest_T[:3, 3] - self._shoulder, float(np.linalg.norm(self._rest_T[:3, 3] - self._shoulder))
        T = T.copy()
        T[:3, 3] = self._shoulder + v * (min(max(n, self._fold), self._reach) / n)
        return T

    def _compose(self, t: float) -> Scene:
        pose = self.pose_at(t)
        if self.block_state != "hand" and pose.block is not None:
            pose = dataclasses.replace(pose, block=None)
        return compose(self.subject, self.hand, self.person,
                       {self.side: HandState(pose, self._reachable(self._wrist(t, pose)))}, self.T_cam, self.mode)

    @property
    def holding(self) -> bool:
        """The person still holds the block."""
        return self.block_state == "hand"

    def presenting_since(self) -> float:
        return self.script.rest_s + RAISE_S

    def let_go(self, t: float) -> bool:
        """The person has let go of the block by time ``t`` (the fingers began to open)."""
        return self.released_at is not None and t >= self.released_at

    def offering_since(self) -> float:
        """When the person starts to offer: the hand leaves the side to raise the block (the
        start of a HandoverSim episode, whose human motion begins at its first frame)."""
        return self.script.rest_s

    # -- the loop ---------------------------------------------------------------------------------

    def update(self, t: float, robot: RobotState | None) -> None:
        """Advance to time ``t`` (s since the trial began) and react to the robot's state."""
        self.t = t
        if robot is not None:
            q, width = np.asarray(robot.q, dtype=float), float(robot.gripper_width)
            if self._robot_prims is None or width != self.robot_width or not np.array_equal(q, self.robot_q):
                # most ticks the arm stands still; when it moved, the last contact test (the
                # tick's last robot step) has usually drawn it at this very pose already
                memo = self._arm_memo
                same = memo is not None and memo[1] == width and np.array_equal(memo[0], q)
                self._robot_prims = memo[2] if same else robot_primitives(q, width)
            self.robot_q, self.robot_width = q, width
            T_tcp = self._tcp(q)
            if self.block_state == "hand" and robot.object_attached:
                T_block = self.scene.object_pose(self.side)
                if T_block is not None:
                    self._block_local = np.linalg.inv(T_tcp) @ T_block
                self.block_state = "gripper"
                self.released_at = t + RELEASE_DELAY_S
                self.moves.append(Move(self.released_at, RETRACT_AFTER_S, WITHDRAW_M * _BACK))
                self._flinch_back = None
                self.events.append(Event(t, "robot holds the block"))
            elif self.block_state == "gripper" and not robot.object_attached:
                self.block_state = "table"
                self.landed = None if robot.object_position is None else np.asarray(robot.object_position, dtype=float)
                fall = 0.0
                if self.landed is not None and self._block_T is not None:
                    fall = math.sqrt(2.0 * max(0.0, float(self._block_T[2, 3] - self.landed[2])) / GRAVITY)
                self.dropped_at = t + fall
                self.events.append(Event(t, "robot released the block", f"at {np.round(self.landed, 3).tolist() if self.landed is not None else '?'}"))
            if self.block_state == "gripper" and self._block_local is not None:
                self._block_T = T_tcp @ self._block_local
            elif self.block_state == "table" and self.landed is not None and self._block_T is not None:
                self._block_T = self._block_T.copy()
                self._block_T[:3, 3] = self.landed
            if self._flinch_back is not None and t >= self._flinch_back[0]:
                home = self.palm_at(t) - self._flinch_back[1]  # where the hand will offer the block again
                if np.linalg.norm(T_tcp[:3, 3] - home) > CLEAR_M:
                    self.moves.append(Move(t, RETURN_S, -self._flinch_back[1]))
                    self._flinch_until = t + RETURN_S
                    self._flinch_back = None
                    self.events.append(Event(t, "person offered the block again"))
        self.scene = self._compose(t)
        self._scene_count += 1

    def check_contact(self, t: float, q, width: float) -> bool:
        """Test the gripper at ``q`` (fingers ``width`` apart) against the hand's skin now; a
        new contact is counted and makes the person flinch. True while touching."""
        q = np.asarray(q, dtype=float)
        key = (self._scene_count, float(width))
        if self._contact_key is not None and self._contact_key[0] == key and np.abs(self._contact_key[1] - q).max() < 1e-5:
            return self._in_contact  # neither the hand nor the arm moved since the last test
        self._contact_key = (key, q.copy())
        T_tcp = self._tcp(q)
        touching = False
        centre = T_tcp[:3, :3] @ GRIPPER_CENTRE + T_tcp[:3, 3]
        if np.linalg.norm(centre - self.scene.hand_position(self.side)) < CONTACT_RANGE_M:
            skin, bound = self._skin()
            near, near_s = gripper_reach(T_tcp, float(width), skin, bound)
            if len(near) or len(near_s):
                capsules = [(skin.a[i], skin.b[i], float(skin.r[i])) for i in near]
                spheres = [(skin.sphere_c[i], float(skin.sphere_r[i])) for i in near_s]
                touching = gripper_min_distance(T_tcp, float(width), capsules, spheres) <= 0.0
        if touching and not self._in_contact:
            self.contacts += 1
            self.touches.append(Touch(t, "gripper", f"{self.side} hand"))
            self.events.append(Event(t, "gripper touched the hand"))
            if t >= self._flinch_until and self._flinch_back is None and self.released_at is None:
                self.moves.append(Move(t, FLINCH_S, FLINCH_M * _BACK))
                self._flinch_back = (t + FLINCH_S + FLINCH_HOLD_S, FLINCH_M * _BACK)
                self.events.append(Event(t, "person pulled back"))
        self._in_contact = touching
        self._check_arm(t, q, float(width), T_tcp)
        return touching

    def _check_arm(self, t: float, q: np.ndarray, width: float, T_tcp: np.ndarray) -> None:
        """The other touches (see the module docstring): each (link, part) pair that begins to
        touch is counted once and recorded, until it lets go."""
        memo = self._arm_memo
        if memo is None or memo[1] != width or not np.array_equal(memo[0], q):
            prims = robot_primitives(q, width)
            memo = self._arm_memo = (q.copy(), width, prims, robot_spheres(prims, T_tcp))
        pm = self._person_memo
        if pm is None or pm[0] != self._scene_count:
            person, cap_parts, ell_parts = self.scene.person_parts()
            pm = self._person_memo = (self._scene_count, person, cap_parts, ell_parts, person_spheres(person))
        _, person, cap_parts, ell_parts, p_spheres = pm
        now = robot_person_touches(memo[2], T_tcp, width, person, cap_parts, ell_parts, f"{self.side} hand",
                                   (*memo[3], *p_spheres))
        for link, part in sorted(now - self._touching):
            self.arm_contacts += 1
            self.touches.append(Touch(t, link, part))
            self.events.append(Event(t, "robot touched the person", f"{link} on the {part}"))
        self._touching = now

    def _tcp(self, q: np.ndarray) -> np.ndarray:
        """``tcp_pose(q)``, remembered for the last ``q`` (the arm stands still most ticks, and
        every tick and contact test asks for it)."""
        if self._tcp_memo is None or not np.array_equal(q, self._tcp_memo[0]):
            T = tcp_pose(q)
            T.setflags(write=False)  # shared by every reader until the arm moves
            self._tcp_memo = (q.copy(), T)
        return self._tcp_memo[1]

    def _skin(self) -> tuple[HandSkin, tuple[np.ndarray, float]]:
        """The hand's skin in the current scene and its :func:`skin_bound`, made once per scene
        (contacts test it often)."""
        if self._skin_cache is None or self._skin_cache[0] != self._scene_count:
            skin = self.scene.hand_skin(self.side)
            self._skin_cache = (self._scene_count, skin, skin_bound(skin))
        return self._skin_cache[1], self._skin_cache[2]

    # -- what the sensors and the truth say -------------------------------------------------------

    def block_pose(self) -> np.ndarray | None:
        """The block's pose (4x4, base frame) wherever it is."""
        if self.block_state == "hand":
            return self.scene.object_pose(self.side)
        return self._block_T

    def _stamp(self, stamp_ns: int) -> dict:
        return {"stamp_ns": stamp_ns, "cell": self.cell}

    def truth(self, stamp_ns: int) -> Truth:
        hands = [TruthHand(**h) for h in self.scene.truth()]
        return Truth(**self._stamp(stamp_ns), subject=f"bench-{self.seed}-{SUBJECT_BASE + self.index}", hands=hands)

    def camera_info(self, stamp_ns: int) -> CameraInfo:
        i = self.scene.intrinsics
        return CameraInfo(**self._stamp(stamp_ns), width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.cx, cy=i.cy,
                          depth_mode=self.mode.name, base_from_camera=matrix_pose(self.T_cam))

    def _prims_base(self) -> Primitives:
        parts = [self.scene.prims]
        if self._robot_prims is not None:
            parts.append(self._robot_prims)
        T = self.block_pose()
        if self.block_state != "hand" and T is not None:
            parts.append(Primitives(box_c=T[:3, 3][None], box_R=T[:3, :3][None], box_h=0.5 * self.block_size[None]))
        return Primitives.concat(parts)

    def track(self, stamp_ns: int) -> BodyFrame:
        """The body tracker's frame now; a hand hidden behind the arm drops to confidence LOW."""
        sc = self.scene
        j, R = sc.joints_camera()
        tracked = self.tracker.track(j, R, sc.intrinsics, (self.mode.min_range, self.mode.max_range))
        if self._robot_prims is not None:
            cam = self.T_cam[:3, 3]
            for chain in HAND_JOINTS.values():
                if segment_blocked(cam, sc.joints[chain[1]], self._robot_prims):
                    for k in chain[1:]:
                        tracked.confidence[k] = min(int(tracked.confidence[k]), CONFIDENCE_LOW)
        return body_frame(tracked, stamp_ns, self.cell)

    def depth(self, stamp_ns: int, seq: int, body: BodyFrame) -> DepthFrame:
        """The depth frame the classifier reads: the crop box around each tracked hand rendered
        with the sensor's noise (robot and block included), zero ("no reading") elsewhere."""
        intr = self.scene.intrinsics
        frame = np.zeros((intr.height, intr.width), np.uint16)
        r = self.crop_radius
        crops = []
        for b in body.bodies:
            for chain in HAND_JOINTS.values():
                if int(b.confidence[chain[1]]) == 0:
                    continue
                hc = np.asarray(b.positions[chain[1]], dtype=float)
                box = crop_box(hc, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, r)
                if box is not None:
                    u0, v0, u1, v1 = box
                    crops.append(((max(0, u0 - 2), max(0, v0 - 2), min(intr.width, u1 + 2), min(intr.height, v1 + 2)), float(hc[2])))
        if crops:  # all crops of the frame in one render (see render_depths), then the noise crop by crop
            prims = self._prims_base().transformed(self.scene.T_camera_base)
            ideals = render_depths(prims, intr, [(roi, z + r + 0.05) for roi, z in crops], self._depth_memo)
            for (roi, z), ideal in zip(crops, ideals):
                sub = sensor_noise_for_crop(ideal, intr, self.mode, self.noise_rng, roi, (z - r, z + r))
                view = frame[roi[1]:roi[3], roi[0]:roi[2]]
                np.copyto(view, sub, where=view == 0)
        return DepthFrame(**self._stamp(stamp_ns), seq=seq, depth=frame)

    def summary(self) -> dict:
        """The person's side of the trial, JSON-ready."""
        s = self.script
        return {"condition": self.condition, "index": self.index, "subject": SUBJECT_BASE + self.index,
                "grasp": s.pose.label, "variant": s.pose.variant, "in_taxonomy": s.in_taxonomy,
                "grasp_change": None if s.change_to is None else s.change_to.label,
                "repositions": len(s.moves), "contacts": self.contacts, "arm_contacts": self.arm_contacts,
                "block": self.block_state,
                "landed": None if self.landed is None else [round(float(v), 4) for v in self.landed]}
