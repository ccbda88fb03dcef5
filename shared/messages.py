"""Every message that crosses the bus, as pydantic v2 models.

Each message carries ``stamp_ns`` (nanoseconds; the time the data it describes was taken, on
the sender's clock) and ``cell`` (one robot workcell; many cells can share a bus). Arrays are
ndarray fields (:func:`handover.shared.codec.ArrayOf`) that travel as raw buffers; everything else is
plain typed fields. Non-finite floats are refused everywhere: a NaN pose is a bad request, not
a pose. The same models drive the panel's OpenAPI document.

Frames: ``depth_camera_link`` is the depth camera's optical frame (x right, y down, z forward);
``panda_link0`` is the robot base (z up). Units are SI (metres, radians, seconds) except depth
images, which are uint16 millimetres as the Azure Kinect gives them (0 = invalid).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from handover.shared.codec import ArrayOf
from handover.shared.taxonomy import GraspClass

CELL_PATTERN = r"^[A-Za-z0-9_\-]+$"
TRIAL_ID_PATTERN = r"^trial-(?:[A-Za-z0-9]{1,32}-)?[0-9]{1,9}$"
"""The tasker's trial ids: ``trial-<run_id>-<n>`` (run_id: base36 of its start time, so ids stay
unique across restarts) or ``trial-<n>`` (the lockstep bench). The panel accepts no other."""
JOINT_COUNT = 32
"""Joints per body in the Azure Kinect Body Tracking SDK layout (see handover.shared.body)."""
ARM_DOF = 7
"""The Franka Panda's arm joints."""
MAX_BODIES = 10
"""Most bodies in one BodyFrame. The Azure Kinect tracker follows the handful of people in its
view (the Kinect v2 tracked six) and a handover cell sees one or two; ten leaves room, and keeps
the per-frame work of a consumer bounded (issue 13: 200 bodies cost the classifier 3.4 s)."""
DEPTH_MAX_SIDE = 1024
"""Largest side of a depth image: the Azure Kinect's largest depth mode is 1024x1024
(WFOV unbinned); a bigger image is no camera's and is refused at decode time."""
TRAJECTORY_MAX_SAMPLES = 60_000
"""Most samples in one trajectory: a minute at the Panda's 1 kHz control rate (the planner
samples at 100 Hz)."""

Vec3 = tuple[float, float, float]
Side = Literal["left", "right"]
Method = Literal["ours", "simple", "handpose"]
"""The paper's three methods: grasp classification, one fixed grasp, grasp from hand pose."""


class Model(BaseModel):
    """Base of every model here: strict about unknown fields and non-finite numbers."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True, frozen=False)


class Message(Model):
    """Base of every bus message."""

    stamp_ns: int = Field(ge=0, description="when the data was taken, ns on the sender's clock")
    cell: str = Field(default="cell0", pattern=CELL_PATTERN, description="the robot workcell")


class Pose(Model):
    """A rigid transform: position in metres, orientation as a unit quaternion (x, y, z, w)."""

    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @field_validator("orientation")
    @classmethod
    def _unit_quaternion(cls, q):
        n = math.sqrt(sum(c * c for c in q))
        if not 0.99 < n < 1.01:
            raise ValueError(f"quaternion norm {n:.4f} is not 1")
        return q if abs(n - 1.0) < 1e-9 else tuple(c / n for c in q)  # idempotent on unit input


# --------------------------------------------------------------------------------------------
# Camera and body tracker (the feed)


class DepthFrame(Message):
    """One depth image, uint16 millimetres, 0 = invalid (sensor_msgs/Image 16UC1)."""

    frame_id: str = "depth_camera_link"
    seq: int = Field(default=0, ge=0, description="frame counter from the camera")
    depth: ArrayOf("uint16", (None, None), max_len=DEPTH_MAX_SIDE) = Field(description="H x W depth in millimetres")

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])


class CameraInfo(Message):
    """Pinhole intrinsics of the depth camera and where the camera sits in the robot base."""

    frame_id: str = "depth_camera_link"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    distortion: list[float] = Field(default_factory=list)
    depth_mode: str = Field(default="", description="e.g. NFOV_UNBINNED, WFOV_2X2BINNED")
    parent_frame: str = "panda_link0"
    base_from_camera: Pose = Field(default_factory=Pose, description="camera pose in parent_frame (tf_static)")


class Body(Model):
    """One tracked body: 32 joints in the Azure Kinect order, in the depth camera frame."""

    body_id: int = Field(ge=0)
    positions: ArrayOf("float32", (JOINT_COUNT, 3)) = Field(description="metres, depth camera frame")
    orientations: ArrayOf("float32", (JOINT_COUNT, 4)) = Field(description="quaternions x, y, z, w")
    confidence: ArrayOf("uint8", (JOINT_COUNT,)) = Field(description="0 none, 1 low, 2 medium, 3 high")

    @field_validator("confidence")
    @classmethod
    def _levels(cls, c):
        if c.size and int(c.max()) > 3:
            raise ValueError(f"confidence level {int(c.max())} is not one of 0-3")
        return c


class BodyFrame(Message):
    """The body tracker's output for one depth frame: zero or more bodies."""

    frame_id: str = "depth_camera_link"
    bodies: list[Body] = Field(default_factory=list, max_length=MAX_BODIES)


class TruthHand(Model):
    side: Side
    label: GraspClass
    holding: bool
    hand_position: Vec3 = Field(description="panda_link0, metres")
    object_pose: tuple[float, float, float, float, float, float, float] | None = Field(
        default=None, description="x, y, z, qx, qy, qz, qw in panda_link0, or null"
    )
    object_size: Vec3 | None = Field(
        default=None, description="the held block's full extents (m) along its own axes (those of object_pose), or null"
    )

    @field_validator("object_size")
    @classmethod
    def _positive_extents(cls, size):
        if size is not None and min(size) <= 0:
            raise ValueError(f"block extents {size} must all be positive")
        return size

    @model_validator(mode="after")
    def _size_needs_a_pose(self):
        if self.object_size is not None and self.object_pose is None:
            raise ValueError("object_size without object_pose: a block's size belongs to a block that is there")
        return self


class Truth(Message):
    """Ground truth of a simulated or labelled recording (never from a live camera)."""

    subject: str = ""
    hands: list[TruthHand] = Field(default_factory=list)


# --------------------------------------------------------------------------------------------
# Perception -> tasker

EstimateStatus = Literal["ok", "no_hand", "too_few_points", "out_of_range", "low_confidence"]


class GraspEstimate(Message):
    """The classifier's verdict on one tracked hand. ``status`` other than ok says why there
    is no class: the estimate then carries no label or probabilities, never a guess."""

    source_stamp_ns: int = Field(ge=0, description="stamp of the depth frame it came from")
    body_id: int = Field(default=0, ge=0)
    side: Side
    status: EstimateStatus
    reason: str = ""
    label: GraspClass | None = None
    probabilities: list[float] | None = Field(default=None, description="one per class, taxonomy order")
    entropy: float | None = Field(default=None, ge=0)
    hand_has_obj: bool = False
    hand_position: Vec3 | None = Field(default=None, description="filtered, panda_link0")
    hand_pose: Pose | None = Field(default=None, description="tracked wrist frame (x to the fingers, z out of the palm), panda_link0")
    grasp_pose: Pose | None = Field(default=None, description="canonical grasp of the class, panda_link0")
    n_points: int = Field(default=0, ge=0)
    latency_ms: float | None = Field(default=None, ge=0)
    object_pose: Pose | None = Field(
        default=None, description="the block measured from the crop: centre and axes of its fitted box, panda_link0 (None: not measured)")
    object_size: Vec3 | None = Field(default=None, description="the fitted box's full extents (m) along object_pose's x, y, z")
    object_sigma_m: float | None = Field(
        default=None, ge=0, description="1-sigma uncertainty (m) of the measured block centre (see services/classifier/block.py)")
    object_points: int = Field(default=0, ge=0, description="crop points the block was measured from")
    hand_points: list[Vec3] | None = Field(
        default=None, max_length=64,
        description="the hand's visible surface near the measured block, panda_link0: finger centres behind the crop points the "
        "block does not explain, thinned to ~1 cm (services/classifier/block.py); null: no block measured")

    @model_validator(mode="after")
    def _consistent(self):
        if self.status == "ok" and (self.label is None or self.probabilities is None):
            raise ValueError("an ok estimate needs a label and probabilities")
        if self.status != "ok" and self.label is not None:
            raise ValueError(f"a {self.status} estimate carries no label")
        return self


# --------------------------------------------------------------------------------------------
# Planning


class Sphere(Model):
    kind: Literal["sphere"] = "sphere"
    name: str = ""
    center: Vec3
    radius: float = Field(gt=0)


class Capsule(Model):
    kind: Literal["capsule"] = "capsule"
    name: str = ""
    a: Vec3
    b: Vec3
    radius: float = Field(gt=0)


class Box(Model):
    kind: Literal["box"] = "box"
    name: str = ""
    pose: Pose
    size: Vec3 = Field(description="full extents along the box axes, metres")

    @field_validator("size")
    @classmethod
    def _positive(cls, s):
        if min(s) <= 0:
            raise ValueError(f"box size {s} must be positive")
        return s


class Cylinder(Model):
    """A solid cylinder: its axis is ``pose``'s z, ``length`` its full height along it (centred
    on ``pose``), as shape_msgs/SolidPrimitive and coal.Cylinder have it. A kind of its own
    because the capsule of the same axis and radius closes the space beside the flat ends
    (cans in MoveIt / MotionBenchMaker scenes)."""

    kind: Literal["cylinder"] = "cylinder"
    name: str = ""
    pose: Pose
    radius: float = Field(gt=0)
    length: float = Field(gt=0, description="full height along the pose's z axis, metres")


Obstacle = Sphere | Capsule | Box | Cylinder


def trajectory_problem(times, positions, velocities) -> str | None:
    """What makes these arrays no trajectory (None: nothing): lengths or shapes that differ,
    values that are not finite, times that do not increase strictly. The message checks it, and
    so does every robot backend before it moves (a trajectory built without validation must not
    reach the arm either)."""
    t, P, V = np.asarray(times, dtype=float), np.asarray(positions, dtype=float), np.asarray(velocities, dtype=float)
    n = len(t)
    if t.ndim != 1 or len(P) != n or len(V) != n or (n and (P.shape != (n, ARM_DOF) or V.shape != (n, ARM_DOF))):
        return f"times {t.shape}, positions {P.shape} and velocities {V.shape} differ in length or shape"
    if not (np.isfinite(t).all() and np.isfinite(P).all() and np.isfinite(V).all()):
        return "trajectory holds non-finite values (times, positions or velocities)"
    if n > 1 and not np.all(np.diff(t) > 0):
        k = int(np.argmin(np.diff(t) > 0))
        return f"times must increase strictly (sample {k + 1}: {t[k + 1]:.4f} s after {t[k]:.4f} s)"
    return None


class Trajectory(Model):
    """A time-parameterized joint trajectory of the arm (positions, velocities at times)."""

    trajectory_id: str = ""
    times: ArrayOf("float64", (None,), max_len=TRAJECTORY_MAX_SAMPLES) = Field(description="seconds from start, increasing")
    positions: ArrayOf("float64", (None, ARM_DOF), max_len=TRAJECTORY_MAX_SAMPLES)
    velocities: ArrayOf("float64", (None, ARM_DOF), max_len=TRAJECTORY_MAX_SAMPLES)

    @model_validator(mode="after")
    def _lengths(self):
        problem = trajectory_problem(self.times, self.positions, self.velocities)
        if problem is not None:
            raise ValueError(problem)
        return self

    @property
    def duration(self) -> float:
        return float(self.times[-1]) if len(self.times) else 0.0


PlanKind = Literal["grasp", "drop", "joint"]
CandidateOutcomeName = Literal["ok", "no_ik", "in_collision", "occludes_camera", "plan_failed", "not_tried"]


KEEP_OUT_HANDS = 8
"""The most hands a grasp request's keep-out names (its builder, shared.approach_region, keeps the first)."""


class KeepOut(Model):
    """The executive's rule for backing off (handover.shared.approach_region): a TCP within
    ``radius_m`` of any of ``hands`` outside the chosen candidate's approach region makes it back
    off home. The planner refuses paths to the standoff that break it."""

    hands: list[Vec3] = Field(max_length=KEEP_OUT_HANDS, description="the hands the executive sees, panda_link0")
    radius_m: float = Field(gt=0, le=1, description="the executive's too_close_m")
    cone_deg: float = Field(gt=0, le=60)
    reach_m: float = Field(gt=0, le=1)
    slack_m: float = Field(ge=0, le=0.2)
    angle_deg: float = Field(gt=0, le=90)


class PlanRequest(Message):
    """Ask the planner for a motion. ``grasp``: the ten candidates around the class's canonical
    grasp at ``object_pose``; ``drop``: to the drop configuration; ``joint``: to ``q_goal``."""

    request_id: str = Field(min_length=1)
    kind: PlanKind
    q_start: tuple[float, float, float, float, float, float, float]
    method: Method = "ours"
    label: GraspClass | None = None
    side: Side = Field(default="right", description="the hand that holds the block (the canonical frame is mirrored)")
    object_pose: Pose | None = None
    hand_pose: Pose | None = Field(default=None, description="the holding hand's wrist frame, panda_link0")
    object_size: Vec3 | None = Field(default=None, description="the block's full extents (m) along object_pose's axes; None: unknown")
    camera_position: Vec3 | None = Field(default=None, description="the camera's optical centre, panda_link0 (for line of sight)")
    q_goal: tuple[float, float, float, float, float, float, float] | None = None
    obstacles: list[Obstacle] = Field(default_factory=list)
    keep_out: KeepOut | None = Field(default=None, description="grasp requests: the executive's back-off rule, which "
                                     "the path to the standoff must keep (None: no such rule)")
    time_budget_s: float = Field(default=1.0, gt=0, le=30)

    @model_validator(mode="after")
    def _needs(self):
        if self.kind == "grasp" and self.object_pose is None:
            raise ValueError("a grasp request needs object_pose")
        if self.kind == "joint" and self.q_goal is None:
            raise ValueError("a joint request needs q_goal")
        return self


class CandidateOutcome(Model):
    index: int = Field(ge=0)
    theta_y: float
    theta_z: float
    outcome: CandidateOutcomeName
    detail: str = ""
    grasp_pose: Pose | None = None
    standoff_pose: Pose | None = None


PlanFailure = Literal["start_in_collision", "goal_in_collision", "no_feasible_goal", "no_path", "timeout", "busy"]
"""Why the planner answered without a plan, for callers to decide on (``error`` says it to people):

- ``start_in_collision``: ``q_start`` touches the scene or the arm itself (a hand the gripper
  already touches, most often);
- ``goal_in_collision``: the joint goal (``q_goal``, or the drop configuration) touches the scene;
- ``no_feasible_goal``: no grasp candidate has a collision-free IK solution at its grasp and its
  standoff that leaves the camera's view of the block;
- ``no_path``: there were goals, but no collision-free path to any within the time budget;
- ``timeout``: the time budget ran out before every grasp candidate was evaluated and tried;
- ``busy``: the planner's queue was full; the request was not looked at.

A request the planner refuses as malformed gets no PlanResult: the query ends with an error
that names the problem."""


class TimingLimits(Model):
    """The joint velocity and acceleration limits a plan was timed to (the planner's arm model at
    its dynamics factor): whoever corrects the plan afterwards (the executive re-aims the
    approach) keeps to them, so a driver that checks that arm still takes it."""

    v_max: tuple[float, float, float, float, float, float, float] = Field(description="rad/s per joint")
    a_max: tuple[float, float, float, float, float, float, float] = Field(description="rad/s^2 per joint")

    @field_validator("v_max", "a_max")
    @classmethod
    def _positive(cls, v):
        if min(v) <= 0:
            raise ValueError("every joint's limit must be positive")
        return v


class PlanResult(Message):
    request_id: str
    ok: bool
    failure: PlanFailure | None = Field(default=None, description="why there is no plan, as a code (null: a plan)")
    error: str | None = Field(default=None, description="why there is no plan, in words (bad request, no candidate...)")
    trajectory: Trajectory | None = None
    approach: Trajectory | None = Field(default=None, description="standoff -> grasp straight line")
    chosen: int | None = None
    candidates: list[CandidateOutcome] = Field(default_factory=list)
    planning_time_s: float = Field(default=0.0, ge=0)
    advice: str | None = Field(
        default=None, description="when no grasp could be planned: what the person could do (raise the block, bring it "
        "closer, turn the hand...), from what stopped the candidates; null: nothing to say")
    timing_limits: TimingLimits | None = Field(
        default=None, description="the limits the trajectories were timed to (null: the Panda's, as before the field)")


# --------------------------------------------------------------------------------------------
# Robot

RobotMode = Literal["idle", "executing", "stopping", "estopped"]


class RobotState(Message):
    q: tuple[float, float, float, float, float, float, float]
    dq: tuple[float, float, float, float, float, float, float] = (0.0,) * 7
    gripper_width: float = Field(ge=0, le=0.08, description="metres between the fingers")
    gripper_moving: bool = False
    gripper_holding: bool = Field(default=False, description="the fingers stopped on an object")
    mode: RobotMode = "idle"
    trajectory_id: str = ""
    trajectory_progress: float = Field(default=0.0, ge=0, le=1)
    last_command_id: str = ""
    rejected_command_id: str = Field(default="", description="the last command the robot refused (empty: none)")
    rejected_reason: str = Field(default="", description="why it was refused (limits, start mismatch, estop...)")
    object_position: Vec3 | None = Field(
        default=None, description="simulation only: the taken block's centre, panda_link0 (null: none taken or a real arm)"
    )
    object_attached: bool = Field(default=False, description="simulation only: the block moves with the gripper")
    error: str = Field(
        default="", description="the robot's own last error in its words (a Franka reflex, a lost connection; empty: none)"
    )
    speed_scale: float = Field(
        default=1.0, ge=0, le=1,
        description="how fast the running trajectory plays against its plan (1: as planned; less: the executive's speed limit "
        "near the person, TaskerState.speed_limit, slows it); 1 when idle",
    )


RobotCommandKind = Literal["trajectory", "gripper", "stop"]


class RobotCommand(Message):
    """Drive the arm: run a trajectory, move the gripper, or stop (smoothly; ``estop``: latch)."""

    command_id: str = Field(min_length=1)
    kind: RobotCommandKind
    trajectory: Trajectory | None = None
    gripper_width: float | None = Field(default=None, ge=0, le=0.08)
    gripper_speed: float = Field(default=0.1, gt=0, le=0.2, description="m/s")
    gripper_force: float | None = Field(
        default=None, gt=0, le=140,
        description="N: closing grasps with this force (a real gripper holds what it closed on; the Franka driver clips it to "
        "70 N, the hand's continuous force); null: the driver's default grasp force. robot_sim ignores it",
    )
    estop: bool = False
    reset: bool = Field(default=False, description="with kind stop: clear a latched estop")

    @model_validator(mode="after")
    def _payload(self):
        if self.kind == "trajectory" and self.trajectory is None:
            raise ValueError("a trajectory command needs a trajectory")
        if self.kind == "gripper" and self.gripper_width is None:
            raise ValueError("a gripper command needs gripper_width")
        return self


# --------------------------------------------------------------------------------------------
# Executive, operator, trials, health


class SpeedLimit(Model):
    """How fast the gripper may move near the person: speed and separation monitoring in the
    spirit of ISO/TS 15066 (the robot slows as the separation shrinks), drawn by the executive
    from what perception sees and carried out by every robot backend along the trajectory it
    runs (handover.shared.motion.SpeedWarp).

    The cap on the gripper's speed is ``near_speed_m_s`` where the TCP is within ``near_m`` of
    one of ``points`` (the perceived hands), rises linearly to ``far_speed_m_s`` at ``far_m``,
    and there is none beyond. The backend reads the cap at every sample of the plan ahead, so
    the arm slows before it comes near, not after."""

    points: list[Vec3] = Field(max_length=8, description="the person's hands, panda_link0 (m)")
    near_m: float = Field(gt=0, le=2.0)
    far_m: float = Field(gt=0, le=3.0)
    near_speed_m_s: float = Field(gt=0, le=3.0)
    far_speed_m_s: float = Field(gt=0, le=3.0)

    @model_validator(mode="after")
    def _ordered(self):
        if self.far_m <= self.near_m:
            raise ValueError(f"far_m ({self.far_m}) must exceed near_m ({self.near_m})")
        if self.far_speed_m_s < self.near_speed_m_s:
            raise ValueError(f"far_speed_m_s ({self.far_speed_m_s}) must be at least near_speed_m_s ({self.near_speed_m_s})")
        return self


class TaskerState(Message):
    tick: int = Field(ge=0)
    operator: str
    logical_state: dict[str, bool] = Field(default_factory=dict)
    method: Method = "ours"
    paused: bool = False
    trial_id: str = ""
    goal: CandidateOutcome | None = None
    estopped: bool = False
    running: bool = Field(default=True, description="false after stop, until start")
    note: str = Field(default="", description="what the operator is doing or waiting for")
    advice: str = Field(default="", description="what the person could do to make the handover possible (empty: nothing)")
    speed_limit: SpeedLimit | None = Field(
        default=None, description="how fast the gripper may move near the person's hands (null: no limit); robot backends honour it"
    )


ControlAction = Literal["start", "pause", "resume", "stop", "estop", "reset", "set_method"]


class Control(Message):
    """An operator's command to the system (from the panel or the CLI)."""

    action: ControlAction
    method: Method | None = None

    @model_validator(mode="after")
    def _method(self):
        if self.action == "set_method" and self.method is None:
            raise ValueError("set_method needs method")
        return self


TrialOutcome = Literal["success", "hand_contact", "object_drop", "timeout", "aborted", "interrupted"]
"""How a trial ended. ``aborted``: the person left, or a stop / estop control; ``interrupted``:
the tasker itself stopped mid-trial (killed, crashed), and its successor published the record
from the journal the dead one kept (services/tasker/journal.py): a fault of the system, not a
choice of the person or the operator, so it is counted apart from ``aborted``."""


class TrialRecord(Message):
    """One finished trial with the paper's metrics (Table I) and HandoverSim's outcome."""

    trial_id: str
    method: Method
    scenario: str = ""
    outcome: TrialOutcome
    planning_success_rate: float | None = Field(default=None, ge=0, le=1)
    grasp_success_rate: float | None = Field(default=None, ge=0, le=1)
    action_execution_s: float | None = Field(default=None, ge=0)
    total_execution_s: float | None = Field(default=None, ge=0)
    trial_duration_s: float | None = Field(default=None, ge=0)
    plans_followed: int = Field(default=0, ge=0)
    plans_reached: int = Field(default=0, ge=0)
    grasp_attempts: int = Field(default=0, ge=0)
    grasp_successes: int = Field(default=0, ge=0)
    hand_contacts: int = Field(default=0, ge=0)
    replans: int = Field(default=0, ge=0)
    backoffs: int = Field(default=0, ge=0)
    contacts_measured: bool = Field(default=False, description="hand_contacts came from truth (false: no truth, not counted)")
    object_position: Vec3 | None = Field(default=None, description="where the block ended, panda_link0 (simulation only)")
    ticks: int = Field(default=0, ge=0, description="executive ticks the trial lasted")


TRIAL_BACKLOG_MAX = 64
"""The tasker's most recent records it keeps for a panel that missed them (``tasker/trials``)."""


class TrialsQuery(Message):
    """A panel asks the tasker for the records it published lately (``tasker/trials``): one that
    was down while a trial ended never heard that record on ``trial``, which is put once."""


class TrialBacklog(Message):
    """The tasker's reply on ``tasker/trials``: its latest records, oldest first."""

    records: list[TrialRecord] = Field(default_factory=list, max_length=TRIAL_BACKLOG_MAX)


class ServiceStatus(Message):
    """A service's heartbeat, once a second."""

    service: str
    pid: int = Field(ge=0)
    uptime_s: float = Field(ge=0)
    state: str = "running"
    msgs_in: int = Field(default=0, ge=0)
    msgs_out: int = Field(default=0, ge=0)
    decode_errors: dict[str, int] = Field(default_factory=dict, description="per message kind")
    last_error: str | None = None
    detail: dict[str, float | int | str | None] = Field(default_factory=dict, description="service-specific figures")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        DepthFrame,
        CameraInfo,
        BodyFrame,
        Truth,
        GraspEstimate,
        PlanRequest,
        PlanResult,
        RobotState,
        RobotCommand,
        TaskerState,
        Control,
        TrialRecord,
        TrialsQuery,
        TrialBacklog,
        ServiceStatus,
    )
}
"""Every message type by name."""
