"""The paper's grasp candidates: a base grasp frame rotated ten ways, each with a standoff.

Candidates (Yang et al. 2020, "Find feasible goals"): the base grasp frame ``T_c`` (TCP in
panda_link0: z approach, y closing axis) rotated about its own axes,
``T_c @ Ry(theta_y) @ Rz(theta_z)`` for theta_y in {-pi/4, -pi/8, 0, pi/8, pi/4} and theta_z
in {0, pi}: theta_y tilts the approach in the plane normal to the closing axis (the fingers
still close on the same two faces), theta_z turns the hand over (the Franka hand is symmetric
but the arm reaching it is not). The rotation is about the TCP, so every candidate still holds
the block between its pads. The standoff is ``standoff_m`` back along the approach axis.

The widened set (:func:`widened_poses`), tried only when none of the ten can be planned: the
paper's ten fail together when the whole family is blocked, most often a grasp from below a
block held low (the Panda's hand, 13 cm from the TCP to the flange, plus its wrist, end in the
table) or a block at the edge of the reach. So it adds, in this order of preference, ranked
by how far each departs from the canonical orientation (the rotation angle, the Franka hand's
half-turn symmetry taken into account) and at equal departure the full standoff first:
the ten at a short standoff (``short_standoff_m``: same directions, less room needed behind
the block); steeper tilts about the closing axis (theta_y = +-3 pi/8); tilts about the
approach's other axis (theta_x = +-pi/8, +-pi/4: the approach leans in the plane of the
fingers, which still close on the same two faces); and small turns about the approach
(theta_z = +-pi/8 from 0 and pi: a block not square to the canonical closing axis); and, for
a block of known size, the ten again with the grasp backed out to taxonomy.GRASP_DEPTH_MIN past
the face (the shallow grasps: the fingertips stop further from the palm or the fingers behind
the block; in the closed-loop bench the canonical on-open-palm grasp of a 3.8 cm block on the
palm failed the gripper-alone check against the measured fingers for seconds at a time). No
yaw of pi/2: it would close the fingers on the faces the person holds. The planner evaluates them
one by one in rank order and stops at the first it can plan.

Base grasp per method (the paper's three methods):

- ``ours``: the class's canonical grasp, :func:`handover.shared.taxonomy.canonical_grasp`: the
  class fixes the approach in a gravity-aligned frame anchored on the wrist's and the block's
  positions (the paper's frames fixed in the camera frame), the block pose and size
  (``object_size``, else the obstacle named block, else a 4 cm cube) fix the TCP's depth and
  the opening.
- ``simple``: one fixed orientation whatever the hand does: straight down onto the block
  (approach -z of panda_link0, closing along its y), TCP at the block centre. A top grasp is
  the usual fixed default of pick-and-place and what a robot does with no hand model.
- ``handpose``: the direction from the body tracker's hand orientation alone: approach into the palm
  (-z of the wrist frame, handover.shared.taxonomy's convention), closing across the hand (wrist y),
  TCP at the block centre. It ignores how the block is held, which is the point of the
  baseline.

Feasibility, in :func:`evaluate`: grasp and standoff both need an IK solution that is
collision-free (the grasp against the scene without the block, the gripper open; the standoff
against the full scene) and that does not block the camera's line of sight to the block; with
the block known, the fingers closing onto it from the opening must not touch the scene either. IK
keeps trying seeds while solutions are refused, so ``in_collision`` means every solution found
touched something, and ``no_ik`` that none was found.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from handover.services.planner.geometry import rot_x, rot_y, rot_z, translation
from handover.shared.geometry import matrix_pose
from handover.services.planner.ik import IKResult, IKSolver
from handover.services.planner.scene import PlanScene
from handover.shared import taxonomy
from handover.shared.panda import GRIPPER_WIDTH_MAX

THETA_Y: tuple[float, ...] = (-math.pi / 4, -math.pi / 8, 0.0, math.pi / 8, math.pi / 4)
"""Tilts of the approach about the grasp frame's closing axis (the paper's five)."""
THETA_Z: tuple[float, ...] = (0.0, math.pi)
"""Turns about the approach axis (the paper's two)."""
SIMPLE_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
"""The simple baseline's fixed TCP orientation: approach straight down, closing along base y,
the hand turned as in Q_HOME (the Rz(pi) candidates cover the other turn)."""
IN_COLLISION, OCCLUDES = "in_collision", "occludes_camera"


def simple_grasp(object_position) -> np.ndarray:
    """The simple baseline's grasp: fixed top-down orientation at the block centre."""
    T = np.eye(4)
    T[:3, :3] = SIMPLE_ROTATION
    T[:3, 3] = object_position
    return T


def handpose_grasp(T_base_wrist: np.ndarray, object_position) -> np.ndarray:
    """The hand-pose baseline's grasp: approach into the palm, close across the hand."""
    Rw = T_base_wrist[:3, :3]
    T = np.eye(4)
    T[:3, :3] = np.column_stack([-Rw[:, 0], Rw[:, 1], -Rw[:, 2]])  # x = y cross z keeps det +1
    T[:3, 3] = object_position
    return T


def ours_grasp(label: str, T_base_wrist: np.ndarray, T_object: np.ndarray, object_size=None,
               side: str = "right") -> np.ndarray:
    """Our method's grasp: the class's canonical grasp frame from handover.shared.taxonomy."""
    return taxonomy.canonical_grasp(label, T_base_wrist, side=side, object_pose=T_object, object_size=object_size).pose


def rotations() -> list[tuple[float, float]]:
    """The ten (theta_y, theta_z) pairs in candidate-index order."""
    return [(ty, tz) for tz in THETA_Z for ty in THETA_Y]


def _check(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"canonical grasp must be a finite 4x4 transform, got shape {T.shape}")
    return T


def candidate_poses(canonical_grasp: np.ndarray, standoff_m: float) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
    """(theta_y, theta_z, grasp 4x4, standoff 4x4) for the ten rotations of ``canonical_grasp``
    (4x4 TCP pose in panda_link0)."""
    Tc = _check(canonical_grasp)
    back = translation(0.0, 0.0, -standoff_m)
    out = []
    for ty, tz in rotations():
        Tg = Tc @ rot_y(ty) @ rot_z(tz)
        out.append((ty, tz, Tg, Tg @ back))
    return out


WIDE_THETA_Y: tuple[float, ...] = (-3 * math.pi / 8, 3 * math.pi / 8)
"""Steeper tilts about the closing axis than the paper's +-pi/4."""
WIDE_THETA_X: tuple[float, ...] = (-math.pi / 4, -math.pi / 8, math.pi / 8, math.pi / 4)
"""Tilts about the TCP's x axis: the approach leans in the fingers' plane."""
WIDE_YAW: tuple[float, ...] = (-math.pi / 8, math.pi / 8)
"""Small turns about the approach, added to the paper's 0 and pi."""


def departure(R: np.ndarray, R_canonical: np.ndarray) -> float:
    """Rotation angle (rad) from the canonical TCP orientation to ``R``, the smaller of the two
    the Franka hand's half-turn symmetry about its approach axis allows."""
    best = math.pi
    for flip in (np.eye(3), np.diag([-1.0, -1.0, 1.0])):
        M = R_canonical.T @ R @ flip
        best = min(best, math.acos(max(-1.0, min(1.0, (float(np.trace(M)) - 1.0) / 2.0))))
    return best


@dataclass(frozen=True)
class Widened:
    """One candidate of the widened set: its rotation about the TCP and its standoff."""

    theta_x: float
    theta_y: float
    theta_z: float
    standoff_m: float
    grasp: np.ndarray
    standoff: np.ndarray
    departure: float
    shallow_m: float = 0.0
    """How far (m) the grasp is backed out along its approach from the canonical depth."""


def widened_poses(canonical_grasp: np.ndarray, standoff_m: float, short_standoff_m: float,
                  shallow_m: float = 0.0) -> list[Widened]:
    """The widened set around ``canonical_grasp`` (see the module docstring), best first: by
    departure from the canonical orientation, then the full standoff before the short one,
    then the deep grasp before the shallow one. The paper's ten at the full standoff are not
    in it. ``shallow_m`` > 0 adds the ten once more, each backed out along its approach by that
    much (the shallow grasps)."""
    Tc = _check(canonical_grasp)
    rots = [(0.0, ty, tz) for tz in THETA_Z for ty in THETA_Y]
    rots += [(0.0, ty, tz) for tz in THETA_Z for ty in WIDE_THETA_Y]
    rots += [(tx, 0.0, tz) for tz in THETA_Z for tx in WIDE_THETA_X]
    rots += [(0.0, 0.0, tz + dz) for tz in THETA_Z for dz in WIDE_YAW]
    standoffs = [standoff_m] + ([short_standoff_m] if 0 < short_standoff_m < standoff_m else [])
    out = []
    for tx, ty, tz in rots:
        Tg = Tc @ rot_y(ty) @ rot_x(tx) @ rot_z(tz)
        dep = departure(Tg[:3, :3], Tc[:3, :3])
        for d in standoffs:
            if d == standoff_m and tx == 0.0 and (ty, tz) in set(rotations()):
                continue  # one of the paper's ten
            out.append(Widened(tx, ty, tz, d, Tg, Tg @ translation(0.0, 0.0, -d), dep))
    if shallow_m > 0:
        for ty, tz in rotations():
            Tg = Tc @ rot_y(ty) @ rot_z(tz) @ translation(0.0, 0.0, -shallow_m)
            dep = departure(Tg[:3, :3], Tc[:3, :3])
            out.append(Widened(0.0, ty, tz, standoff_m, Tg, Tg @ translation(0.0, 0.0, -standoff_m), dep, shallow_m))
    out.sort(key=lambda w: (round(w.departure, 9), -w.standoff_m, w.shallow_m))
    return out


@dataclass
class Candidate:
    """One grasp candidate and what the planner found about it."""

    index: int
    theta_y: float
    theta_z: float
    grasp: np.ndarray
    standoff: np.ndarray
    outcome: str = "not_tried"
    detail: str = ""
    q_grasp: np.ndarray | None = None
    q_standoff: np.ndarray | None = None
    distance: float = math.inf
    """Joint-space distance from the current configuration to the standoff solution."""
    theta_x: float = 0.0
    """Tilt about the TCP's x axis (widened candidates only)."""
    widened: bool = False
    """One of the widened set, not of the paper's ten."""
    shallow_m: float = 0.0
    """A shallow grasp of the widened set: backed out this far (m) along its approach."""
    opening: float = GRIPPER_WIDTH_MAX
    """The block's extent along this candidate's closing axis plus taxonomy.GRASP_CLEARANCE
    (may exceed the gripper's opening by up to GRASP_CLEARANCE - GRASP_MIN_CLEARANCE)."""
    blocked_by: str | None = None
    """What an in_collision candidate touched (see ``blame``): a group of OBSTACLE_GROUPS."""
    extra: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return self.q_grasp is not None and self.q_standoff is not None

    def message(self):
        from handover.shared.messages import CandidateOutcome

        detail = self.detail
        if self.widened:
            stand = float(np.linalg.norm(self.grasp[:3, 3] - self.standoff[:3, 3]))
            shallow = f", {self.shallow_m * 100:.1f} cm shallower" if self.shallow_m > 0 else ""
            detail = f"widened (theta_x {self.theta_x:+.3f}, standoff {stand:.3f} m{shallow}): {detail}"
        return CandidateOutcome(index=self.index, theta_y=self.theta_y, theta_z=self.theta_z, outcome=self.outcome,
                                detail=detail, grasp_pose=matrix_pose(self.grasp),
                                standoff_pose=matrix_pose(self.standoff))


def _acceptor(scene, sight, width: float, rejected: list | None = None):
    def accept(q: np.ndarray) -> str | None:
        if scene.collides(q, width):
            if rejected is not None and len(rejected) < 2:
                rejected.append(np.array(q, dtype=float))
            return IN_COLLISION
        if sight is not None and sight.collides(q, width):
            return OCCLUDES
        return None
    return accept


def _failure(result: IKResult, what: str) -> tuple[str, str]:
    if not result.rejected:
        return "no_ik", f"{what}: {result.reason}"
    counts = Counter(result.rejected)
    outcome = IN_COLLISION if counts[IN_COLLISION] >= counts[OCCLUDES] else OCCLUDES
    return outcome, f"{what}: {result.reason}"


def opening(grasp: np.ndarray, block: tuple[np.ndarray, np.ndarray] | None) -> float:
    """The opening (m) a grasp needs: the block's extent along its closing axis plus the
    taxonomy's clearance (``block`` = (block axes 3x3, full extents)); the full opening when
    the block is unknown."""
    if block is None:
        return GRIPPER_WIDTH_MAX
    R, size = block
    return taxonomy.extent_along(R, size, grasp[:3, 1]) + taxonomy.GRASP_CLEARANCE


SWEEP_STEP_M = 0.01
"""Widths between two tests of the closing sweep (m): the Franka's fingers are ~2 cm tall along
the approach and a finger point is a sphere of ~1.3 cm padded radius, so a 1 cm step misses none."""


def closing_touch(gripper, grasp: np.ndarray, across: float, width: float, step: float = SWEEP_STEP_M) -> float | None:
    """The widest opening at which the gripper at ``grasp``, closing from ``width`` onto a block
    ``across`` m wide along its closing axis, touches ``gripper``'s obstacles (the scene without
    the block), or None when the whole sweep is clear. The open gripper is tested by the caller;
    this tests the widths between, down to the pads on the block's faces, where the fingers of a
    person holding the block on those faces are."""
    lo = max(across, 0.0)
    if lo >= width:
        return None
    n = max(1, math.ceil((width - lo) / step))
    for k in range(1, n + 1):  # from just inside the opening down to the faces
        w = max(lo, width - k * (width - lo) / n)
        if gripper.touches(grasp, w):
            return w
    return None


def evaluate(cand: Candidate, q_start: np.ndarray, ik: IKSolver, scene: PlanScene,
             width: float = GRIPPER_WIDTH_MAX, block: tuple[np.ndarray, np.ndarray] | None = None) -> Candidate:
    """Decide a candidate's feasibility in place (IK, collision, occlusion); returns it.

    ``width`` is the opening the collision tests use: the executive opens the gripper fully
    before it moves in (services/tasker/operators.grasp_object), so the full opening by
    default. With ``block`` known, a candidate whose closing axis crosses more block than the
    fingers open around (with clearance) is refused first: the pads would land on the block.
    The gripper alone is tested next at both poses: if it touches the scene, no IK can help.
    With the block known, so are its fingers closing from the opening onto the block
    (:func:`closing_touch`): the open gripper may clear fingers that lie on the faces it closes
    on, and the closing pads would then sweep into them. On the closed-loop bench (seed 0, 100
    attentive trials) that was how the pinch-top contacts came: five of them touched the distal
    segments of the person's fingers 2.2-2.8 cm either side of the TCP as the fingers closed,
    and in four of those the hand as perceived was inside the closing gripper too (docs/bench.md,
    session 26)."""
    cand.opening = opening(cand.grasp, block)
    across = cand.opening - taxonomy.GRASP_CLEARANCE
    if block is not None and across + taxonomy.GRASP_MIN_CLEARANCE > GRIPPER_WIDTH_MAX + 1e-9:
        cand.outcome = IN_COLLISION
        cand.detail = (f"grasp: the block is {across:.3f} m across this closing axis, "
                       f"the fingers open {GRIPPER_WIDTH_MAX:.2f} m")
        cand.blocked_by = BLOCK_GROUP
        return cand
    if scene.gripper_grasp.touches(cand.grasp, width):
        cand.outcome, cand.detail = IN_COLLISION, "grasp: the gripper itself touches the scene at the grasp pose"
        cand.extra["pose"] = cand.grasp
        return cand
    if block is not None:
        w = closing_touch(scene.gripper_grasp, cand.grasp, across, width)
        if w is not None:
            cand.outcome = IN_COLLISION
            cand.detail = f"grasp: the closing fingers touch the scene at {w:.3f} m open"
            cand.extra["pose"], cand.extra["width"] = cand.grasp, w
            return cand
    if scene.gripper_full.touches(cand.standoff, width):
        cand.outcome, cand.detail = IN_COLLISION, "standoff: the gripper itself touches the scene at the standoff"
        cand.extra["pose"] = cand.standoff
        return cand
    rejected: list = []
    grasp = ik.solve(cand.grasp, [q_start], accept=_acceptor(scene.grasp, scene.sight, width, rejected))
    if not grasp.ok:
        cand.outcome, cand.detail = _failure(grasp, "grasp")
        cand.extra["q_rejected"], cand.extra["reach"] = rejected, "out of reach" in grasp.reason
        return cand
    standoff = ik.solve(cand.standoff, [grasp.q, q_start], accept=_acceptor(scene.full, scene.sight, width, rejected))
    if not standoff.ok:
        cand.outcome, cand.detail = _failure(standoff, "standoff")
        cand.extra["q_rejected"], cand.extra["reach"] = rejected, "out of reach" in standoff.reason
        return cand
    cand.q_grasp, cand.q_standoff = grasp.q, standoff.q
    cand.distance = float(np.linalg.norm(standoff.q - q_start))
    cand.outcome, cand.detail = "ok", "feasible"
    return cand


def feasible_goals(canonical_grasp: np.ndarray, q_start: np.ndarray, ik: IKSolver, scene: PlanScene,
                   standoff_m: float, deadline=None, width: float = GRIPPER_WIDTH_MAX,
                   block: tuple[np.ndarray, np.ndarray] | None = None) -> list[Candidate]:
    """All ten candidates, evaluated until ``deadline()`` says stop (the rest stay not_tried).
    Returned in index order; sort feasible ones by ``distance`` to plan."""
    cands = [Candidate(i, ty, tz, Tg, Ts) for i, (ty, tz, Tg, Ts) in enumerate(candidate_poses(canonical_grasp, standoff_m))]
    for cand in cands:
        if deadline is not None and deadline():
            cand.detail = "time budget spent before this candidate"
            continue
        evaluate(cand, q_start, ik, scene, width, block)
    return cands


def widened_candidates(canonical_grasp: np.ndarray, standoff_m: float, short_standoff_m: float,
                       first_index: int = 10, shallow_m: float = 0.0) -> list[Candidate]:
    """The widened set as candidates (not yet evaluated), in rank order, indexed from
    ``first_index`` on."""
    return [Candidate(first_index + k, w.theta_y, w.theta_z, w.grasp, w.standoff, theta_x=w.theta_x, widened=True,
                      shallow_m=w.shallow_m)
            for k, w in enumerate(widened_poses(canonical_grasp, standoff_m, short_standoff_m, shallow_m))]


# --------------------------------------------------------------------------------------------
# What blocked the candidates, and what the person could do about it

TABLE_GROUP, HAND_GROUP, BODY_GROUP, CAMERA_GROUP, BLOCK_GROUP, OTHER_GROUP = (
    "table", "hand", "body", "camera", "block", "other")
OBSTACLE_GROUPS: tuple[str, ...] = (TABLE_GROUP, HAND_GROUP, BODY_GROUP, CAMERA_GROUP, OTHER_GROUP)
"""What a candidate can be blocked by, in the order ``blame`` tests them (the block itself is
only ever "in the way" by being too wide for the fingers)."""


def obstacle_group(name: str) -> str:
    """The group of an obstacle name (handover_scenes' and the tasker's names)."""
    n = name.lower()
    if n == "table":
        return TABLE_GROUP
    if n.startswith(("hand", "thumb", "finger", "palm")):
        return HAND_GROUP
    if n.startswith(("forearm", "upper_arm", "arm", "body", "torso", "head", "person")):
        return BODY_GROUP
    if n == "camera":
        return CAMERA_GROUP
    return OTHER_GROUP


def blame(cands: list[Candidate], groups: dict) -> None:
    """Set ``blocked_by`` on each in_collision candidate: the first group (OBSTACLE_GROUPS
    order) the gripper at its failing pose, or the arm at a configuration IK found and the
    collision test refused, touches. ``groups`` maps a group to a PlanScene-like object with
    ``gripper`` (a GripperCheck) and ``arm`` (a CollisionScene without self pairs), built only
    for the groups present. Called only when nothing could be planned, so it costs nothing on
    the way to a plan."""
    for c in cands:
        if c.outcome != IN_COLLISION or c.blocked_by is not None:
            continue
        pose, qs = c.extra.get("pose"), c.extra.get("q_rejected") or []
        for name in OBSTACLE_GROUPS:
            g = groups.get(name)
            if g is None:
                continue
            if pose is not None and g.gripper.touches(pose, c.extra.get("width", GRIPPER_WIDTH_MAX)):
                c.blocked_by = name
                break
            if any(g.arm.collides(q, GRIPPER_WIDTH_MAX) for q in qs):
                c.blocked_by = name
                break
        if c.blocked_by is None and qs:
            c.blocked_by = "self"


ADVICE = {
    TABLE_GROUP: "raise the block higher over the table: the gripper cannot get {where} it without hitting the table",
    HAND_GROUP: "turn your hand so that the free side of the block faces the robot: your fingers are where the gripper "
                "would go",
    BODY_GROUP: "hold the block farther out from your body: the arm would touch your arm or body",
    CAMERA_GROUP: "hold the block where the robot can reach it without passing the camera",
    BLOCK_GROUP: "hold the block so that a narrower side faces the robot: it is wider than the gripper opens",
    "reach": "bring the block closer to the robot: it is out of the arm's reach",
    "occlusion": "hold the block higher or nearer to the camera: the arm would hide it from the camera",
    "no_path": "hold the block a little farther from your body and keep still: the robot found grasps but no way to "
               "reach them",
}
"""What the person could do, by what stopped the candidates."""


def advice(cands: list[Candidate], approach_z: float) -> str | None:
    """What the person could do when no candidate could be planned, or None when the outcomes
    say nothing a person could change (the time budget ran out, IK failed near the pose).

    The reasons are counted over the candidates that were decided (not_tried ones say
    nothing): each in_collision one by what it touched (``blame``), no_ik ones out of the
    arm's reach as "reach", occludes_camera as "occlusion", plan_failed as "no_path". The most
    frequent reason wins; at equal counts the order of ADVICE. ``approach_z``, the canonical
    approach's vertical component in panda_link0, words the table's advice (> 0: under the
    block)."""
    votes: Counter = Counter()
    for c in cands:
        if c.outcome == IN_COLLISION and c.blocked_by in ADVICE:
            votes[c.blocked_by] += 1
        elif c.outcome == "no_ik" and c.extra.get("reach"):
            votes["reach"] += 1
        elif c.outcome == OCCLUDES:
            votes["occlusion"] += 1
        elif c.outcome == "plan_failed":
            votes["no_path"] += 1
    if not votes:
        return None
    order = list(ADVICE)
    best = max(votes, key=lambda k: (votes[k], -order.index(k)))
    where = "under" if approach_z > 0.3 else ("over" if approach_z < -0.3 else "beside")
    return ADVICE[best].format(where=where)
