"""Configuration for every process: pydantic-settings with the prefix ``HANDOVER_``.

Nested fields use ``__``: ``HANDOVER_BUS__CONNECT='["tcp/zenohd:7447"]'`` sets
``settings.bus.connect``. The same fields come from the environment (compose), a ``.env`` file
in the working directory, or command-line flags (``--bus.connect``, see ``--help`` of any
service). Each service has its own section here, so one model lists every knob.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from handover.shared.messages import CELL_PATTERN, Method


class Section(BaseModel):
    """A section of the settings. No float may be inf or NaN: ``HANDOVER_HEARTBEAT_S=inf`` used
    to pass ``gt=0`` and silently stop the heartbeat; a nonsensical value is refused by name."""

    model_config = ConfigDict(allow_inf_nan=False)


class BusSettings(Section):
    """The Zenoh session. Peer mode with explicit endpoints; multicast scouting off by default
    (Docker networks carry no multicast and tests must not find each other)."""

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/127.0.0.1:7450")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/zenohd:7447")
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    connect_timeout_s: float = Field(default=1.0, gt=0)
    user: str | None = Field(
        default=None, pattern=r"^[A-Za-z0-9_.-]{1,64}$",
        description="the bus user this process authenticates as (Zenoh user/password auth, docs/architecture.md 'Who may say "
        "what'); unset: no credentials, which `handover up`'s and compose's routers refuse. The launcher and compose set it",
    )
    password: str | None = Field(default=None, repr=False, min_length=1, description="that user's bus password (or password_file)")
    password_file: Path | None = Field(default=None, description="a file holding that user's bus password (compose mounts one per service)")
    credentials_file: Path | None = Field(
        default=None,
        description="`handover up`'s user:password dictionary, one generated password per service and the CLI, written on first "
        "use (mode 600); default <cache_dir>/bus/credentials",
    )
    tls: bool = Field(
        default=True,
        description="`handover up`'s router listens on tls/ endpoints and the sessions joining it verify its certificate (a private "
        "CA and the router's certificate generated on first use beside credentials_file, mode 600); false: plain tcp/ endpoints",
    )
    root_ca_file: Path | None = Field(
        default=None,
        description="the CA certificate (PEM) this session verifies the router's certificate with on tls/ endpoints (compose mounts "
        "one per service; `handover up` hands its own to the services)",
    )

    @model_validator(mode="after")
    def _user_has_a_password(self) -> BusSettings:
        """A user without a password would start and then be refused by the router in silence: say so at start."""
        if self.user is not None and not self.password and self.password_file is None:
            raise ValueError(f"bus user {self.user!r} has no password: set HANDOVER_BUS__PASSWORD or HANDOVER_BUS__PASSWORD_FILE")
        if self.password_file is not None and not self.password_file.is_file():
            raise ValueError(f"bus.password_file {self.password_file} is not a file")
        if self.root_ca_file is not None and not self.root_ca_file.is_file():
            raise ValueError(f"bus.root_ca_file {self.root_ca_file} is not a file")
        return self


class PanelSettings(Section):
    """panel: where it listens, who may steer and read, which services it waits for, and where
    it keeps the finished trials (``services/panel/ledger.py`` and ``intake.py`` say why)."""

    host: str = Field(default="127.0.0.1", description="bind address; 0.0.0.0 only inside a container; beyond loopback, reads need the token too")
    port: int = Field(default=8080, ge=1, le=65535)
    token: str | None = Field(
        default=None,
        description="bearer token for mutating endpoints (and for reads when host is beyond loopback); generated when unset, "
        "written to token_file and shown only by its first characters",
    )
    token_file: Path | None = Field(default=None, description="where a generated token is written (mode 600); default <cache_dir>/runs/panel-<cell>.token")
    allowed_hosts: list[str] = Field(
        default_factory=lambda: ["localhost", "127.0.0.1", "::1"],
        description="Host header names the panel answers (panel.host is added unless it is 0.0.0.0 or ::); any other Host is a 400 "
        "(DNS rebinding)",
    )
    required: list[str] = Field(
        default_factory=lambda: ["camera_replay", "classifier", "planner", "tasker", "robot_sim"],
        description="services whose liveliness /readyz requires",
    )
    timeline_length: int = Field(default=200, ge=1, le=10000, description="operator changes kept for the timeline")
    trials_kept: int = Field(default=1000, ge=1, le=100000, description="finished trial records kept; once full, new ones are refused and counted, never evicted")
    trials_db: Path | None = Field(default=None, description="SQLite file of the finished trials; default <cache_dir>/runs/panel-<cell>.sqlite3; ':memory:' keeps them for this run only")
    trials_rate_hz: float = Field(default=1.0, gt=0, le=100, description="trial records accepted per second on average (a trial lasts seconds); more are refused and counted")
    trials_burst: int = Field(default=10, ge=1, le=1000, description="trial records accepted at once before trials_rate_hz applies")
    catch_up_s: float = Field(
        default=5.0, ge=0, le=3600,
        description="how often the panel asks the tasker for its latest trial records (tasker/trials), to take those it missed "
        "while it was down; also once at start; 0: never",
    )
    events_period_s: float = Field(default=0.2, gt=0, le=5, description="shortest interval between two live updates")


class TelemetrySettings(Section):
    """rerun telemetry (handover.shared.telemetry). Off by default: then no process imports rerun.

    Every process of a run logs into one recording: the same ``application_id`` and
    ``recording_id`` make the viewer merge their streams. ``grpc`` sends to a viewer or to a
    ``rerun --serve-grpc`` proxy at ``url`` (what ``handover demo`` starts, saving one .rrd);
    ``file`` writes ``path`` (a ``{service}`` in it is replaced, so several processes can each
    write their own file of the same recording); ``spawn`` starts a local viewer."""

    sink: Literal["off", "grpc", "file", "spawn"] = "off"
    url: str = Field(default="rerun+http://127.0.0.1:9876/proxy", description="grpc sink: the viewer's or proxy's address")
    path: Path | None = Field(default=None, description="file sink: the .rrd to write; '{service}' is replaced by the service name")
    application_id: str = Field(default="handover", min_length=1)
    recording_id: str | None = Field(default=None, description="shared by every process of one run; default handover-<cell>")
    viewer_url: str | None = Field(default=None, description="a web viewer for this recording, linked from the panel")
    crop_rate_hz: float = Field(default=10.0, gt=0, le=120, description="most hand crops logged per second and hand")
    depth_rate_hz: float = Field(default=2.0, gt=0, le=30,
                                 description="most depth images logged per second (camera_replay; 737 kB each at 640x576)")


class ReplaySettings(Section):
    """camera_replay: which recording, how fast. The service watches ``file`` and plays each
    new version of it (a refused or finished recording is retried when the file changes)."""

    file: Path | None = Field(default=None, description="MCAP recording to replay")
    speed: float = Field(default=1.0, gt=0, description="multiple of the recorded rate")
    loop: bool = False
    start_delay_s: float = Field(
        default=0.0, ge=0, le=60, description="wait before the first frame of a recording, so subscribers can join"
    )
    await_services: list[str] = Field(
        default_factory=list, max_length=16,
        description="services whose liveliness token must be on the bus before the first frame of a recording (at most "
        "await_timeout_s; then it plays anyway): a run that needs its first frames classified, such as the demo",
    )
    await_timeout_s: float = Field(default=30.0, gt=0, le=600)
    poll_s: float = Field(default=0.5, gt=0, le=10, description="how often to look for a new version of file")
    clock_wait_s: float = Field(
        default=0.0, ge=0, le=30,
        description="every other service waits this long at start for camera_replay's first heartbeat, so that its first "
        "stamps are in the recording's time (handover.shared.clock); for runs that start the replay with the others, "
        "as the demo does (0: do not wait)",
    )


class LauncherSettings(Section):
    """``handover up``: where the local processes listen and how crashed ones come back."""

    base_port: int = Field(default=7450, ge=1024, le=65000, description="service i listens on base_port + i")
    backoff_initial_s: float = Field(default=0.5, gt=0)
    backoff_max_s: float = Field(default=10.0, gt=0)
    healthy_after_s: float = Field(default=30.0, gt=0, description="uptime that resets the back-off")
    stop_timeout_s: float = Field(default=3.0, gt=0)


class ClassifierSettings(Section):
    """classifier: which model, which hands count, how the hand position is smoothed."""

    model: Path | None = Field(default=None, description="the .onnx (its card beside it); default: models/grasp_pointnet2.onnx")
    min_confidence: int = Field(default=1, ge=0, le=3, description="lowest body-tracker confidence of the HAND joint to classify")
    smoothing: float = Field(default=0.5, gt=0, le=1, description="weight of the newest hand position in the low-pass filter")
    reset_distance_m: float = Field(default=0.10, gt=0, description="a jump larger than this restarts the filter")
    max_body_skew_s: float = Field(default=0.05, gt=0, description="largest depth-to-body stamp difference that still pairs them")
    seed: int = Field(default=0, description="seed of the crop's point resampling; each frame draws from it and its own stamp")
    measure_block: bool = Field(
        default=True, description="fit the held block's box to the crop's points (services/classifier/block.py); off: no object_pose")


class PlannerSettings(Section):
    """planner: candidate geometry, collision margins, search and time budgets (see
    services/planner for why each default is what it is)."""

    robot_model: Literal["panda", "fr3"] = Field(
        default="panda",
        description="the arm the plans are for (handover.shared.panda.planning_limits): its joint range within the kinematic "
        "model's, and its velocity, acceleration and jerk at dynamics_factor; set it as franka.model is (compose: FRANKA_MODEL)",
    )
    dynamics_factor: float = Field(
        default=1.0, gt=0, le=1,
        description="plans move at this fraction of the model's velocity, acceleration and jerk: franka.dynamics_factor's value, "
        "or the driver refuses them as too fast (compose: FRANKA_DYNAMICS_FACTOR)",
    )
    standoff_m: float = Field(default=0.10, gt=0, le=0.4, description="standoff distance back along the approach axis")
    lead_in_m: float = Field(
        default=0.12, ge=0, le=0.3,
        description="the path to the standoff ends with this much straight line along the approach axis (0: none); see planner.core",
    )
    keep_out_tries: int = Field(
        default=1, ge=0, le=10,
        description="searches per grasp candidate for a path to the standoff that keeps the request's keep_out (the "
        "executive's back-off rule, handover.shared.approach_region) before the candidate is refused; 0: ignore keep_out",
    )
    padding_m: float = Field(default=0.005, ge=0, le=0.1, description="added to every obstacle but the block")
    leave_m: float = Field(
        default=0.15, ge=0, le=0.4,
        description="a joint plan (home, drop) that starts nearer the hand's obstacles than this begins with a straight "
        "line away from the hand to this distance; 0: never (see planner.leave)",
    )
    motion_resolution_m: float = Field(
        default=0.01, gt=0, le=0.05, description="most any robot point may move between two collision checks"
    )
    sight_margin_m: float = Field(
        default=0.10,
        ge=0,
        le=0.3,
        description="the camera-to-block sight line stops this short of the block centre: within ~10 cm the gripper's own "
        "fingers and hand surround the block at the grasp, and a camera above the table sees the block over them",
    )
    sight_radius_m: float = Field(default=0.01, gt=0, le=0.1, description="radius of the camera-to-block sight line")
    approach_step_m: float = Field(default=0.01, gt=0, le=0.05, description="Cartesian IK step of the approach")
    approach_cone_deg: float = Field(default=10.0, gt=0, le=45, description="half angle of the approach cone")
    widen: bool = Field(
        default=True,
        description="when none of the paper's ten candidates can be planned, try the widened set (steeper and sideways "
        "tilts, small turns, the short standoff), best first, until one plans; see planner.candidates",
    )
    short_standoff_m: float = Field(
        default=0.06, ge=0, le=0.4,
        description="the widened set's second standoff: the TCP goes 1.5 cm past the block's near face at the grasp "
        "and the fingertips about 1 cm past the TCP, so at 6 cm they stop 3.5 cm short of the block, more than the "
        "body tracker's centimetre-level hand error; less room is needed behind the block than at standoff_m. "
        "0 or >= standoff_m: none",
    )
    ik_seeds: int = Field(default=6, ge=1, le=64, description="IK seeds per pose, the current configuration first")
    max_budget_s: float = Field(default=2.0, gt=0, le=30, description="cap on a request's time_budget_s")
    simplify_s: float = Field(default=0.05, ge=0, le=1, description="path simplification time per plan")
    sample_dt_s: float = Field(default=0.01, gt=0, le=0.1, description="trajectory sample period")
    queue_depth: int = Field(default=4, ge=1, le=64, description="requests waiting for the planning thread")
    seed: int = Field(default=0, description="random seed of IK restarts (each request draws from it, its id and its stamp) and "
                      "of the sampling planner (OMPL's generator, seeded once per process)")


class TaskerSettings(Section):
    """tasker: the executive's rate and every threshold of its predicates (services/tasker
    says why each default is what it is)."""

    tick_hz: float = Field(default=10.0, gt=0, le=100, description="executive rate (the paper's 10 Hz)")
    method: Method = Field(default="ours", description="grasp method at start (a set_method control changes it)")
    scenario: str = Field(default="", description="label written into every TrialRecord (e.g. the feed's name)")
    journal_file: Path | None = Field(
        default=None,
        description="where the tasker journals the trial under way, so a tasker that dies mid-trial still gets its record (the "
        "next one publishes it as 'interrupted'); default <cache_dir>/runs/tasker-<cell>.trial.json; a file that cannot be "
        "written leaves the journal off, said in the heartbeat",
    )
    autostart: bool = Field(default=True, description="run from launch; false: wait for a start control")
    stable_ticks: int = Field(default=5, ge=1, le=100, description="ticks a hand must be observed to be stable")
    stable_motion_m: float = Field(default=0.02, gt=0, le=0.5, description="lambda: largest hand motion per tick that is still stable")
    perception_timeout_s: float = Field(default=0.3, gt=0, le=10, description="an estimate older than this counts as no hand")
    pose_window: int = Field(default=3, ge=1, le=100, description="the block pose is the medoid of this hand's last N estimates")
    occlusion_hold_s: float = Field(
        default=1.0, ge=0, le=10, description="a hand seen but not classifiable (occluded) keeps its last classification this long"
    )
    robot_timeout_s: float = Field(default=0.3, gt=0, le=10, description="a robot state older than this: the robot is not there")
    table_min: tuple[float, float, float] = Field(default=(0.25, -0.5, 0.10), description="hand_over_table volume, panda_link0 min corner")
    table_max: tuple[float, float, float] = Field(default=(0.80, 0.5, 0.70), description="hand_over_table volume, max corner")
    too_close_m: float = Field(default=0.20, gt=0, le=1, description="end effector to either hand below this: too close")
    speed_limit: bool = Field(
        default=True,
        description="slow the gripper near the person's hands (speed and separation monitoring in the spirit of ISO/TS 15066): "
        "every TaskerState carries the limit (TaskerState.speed_limit) and every robot backend honours it on the speed toward "
        "the nearest hand",
    )
    speed_near_m: float = Field(
        default=0.10, gt=0, le=2,
        description="TCP within this of a perceived hand: it closes on it at speed_near_m_s at most. The ramp's defaults keep "
        "v (T_r + T_s / 2) <= d - C: the gripper stops short of the hand by C = 3.75 cm after the executive's 0.1 s tick (T_r) "
        "and a 0.3 s stop (T_s; franky-sim's arm stood still 249-279 ms after an e-stop from 2.1 rad/s, `handover franka bench`), the person taken as still",
    )
    speed_far_m: float = Field(
        default=0.50, gt=0, le=3,
        description="beyond this from every perceived hand: no speed cap (not beyond speed_near_m: the cap ends 1 mm past it)",
    )
    speed_near_m_s: float = Field(
        default=0.25, gt=0, le=3,
        description="the speed toward a hand within speed_near_m: ISO 10218-1's reduced speed (250 mm/s), the customary "
        "speed of a robot beside a person",
    )
    speed_far_m_s: float = Field(
        default=1.85, gt=0, le=3,
        description="the cap at speed_far_m (it rises linearly from speed_near_m_s; a value under speed_near_m_s is taken as it); "
        "beyond, the Panda's own top speed (1.7 m/s) is the limit",
    )
    approach_cone_deg: float = Field(default=20.0, gt=0, le=60, description="half angle of the approach region, apex at the grasp")
    approach_reach_m: float = Field(default=0.30, gt=0, le=1, description="the region runs this far back from the grasp (past the standoff)")
    approach_slack_m: float = Field(default=0.02, ge=0, le=0.2, description="radial and axial slack of the approach region")
    approach_angle_deg: float = Field(default=45.0, gt=0, le=90, description="largest TCP axis deviation inside the approach region")
    goal_tolerance_m: float = Field(default=0.04, gt=0, le=0.5, description="the object may move this far from where it was planned for")
    block_size_m: float = Field(default=0.04, gt=0, le=0.2, description="the block the tasker assumes when the classifier did not measure it")
    block_sigma_max_m: float = Field(
        default=0.01, ge=0, le=0.1,
        description="use the classifier's measured block only when its uncertainty is below this: the gripper opens 1 cm per "
        "side beyond the block (taxonomy GRASP_CLEARANCE), a larger centre error uses that up; 0: never use it",
    )
    finger_radius_m: float = Field(
        default=0.008, ge=0, le=0.05,
        description="radius of each finger point the classifier saw around a measured block, as an obstacle of grasp plans (a "
        "finger is ~1.6 cm thick; the planner pads it by padding_m); 0: leave the fingers out",
    )
    gate_enabled: bool = Field(default=True, description="an uncertain classification is no hand to take from (entropy gate)")
    gate_entropy_max: float = Field(
        default=0.5, gt=0, le=1.95,
        description="nats; above this the classification is uncertain. 0.5 is a 80/20 split between two classes; with the shipped "
        "card's temperature, in-taxonomy crops of unseen subjects stay under 0.34-0.46 (p99; 0.85-0.90 uncalibrated), "
        "out-of-taxonomy ones reach 1.7 (max ln 7 = 1.95)",
    )
    gate_top_min: float = Field(
        default=0.8, gt=0, le=1,
        description="below this top class probability the classification is uncertain (calibrated, in-taxonomy crops of unseen "
        "subjects: p1 0.87-0.91)",
    )
    watch_tolerance_m: float = Field(
        default=0.02, gt=0, le=0.2,
        description="final approach: the holding palm may move this far from where the approach aims before it stops; within "
        "it the approach is re-aimed before it starts. Half of goal_tolerance_m: a person's sway and the tracker's jitter stay "
        "within 1-2 cm, a larger motion is the person moving, and a shifted straight approach no longer keeps its clearance",
    )
    watch_hold_s: float = Field(
        default=0.6, ge=0, le=5,
        description="final approach: a palm that moved beyond watch_tolerance_m first holds the arm still this long; back within "
        "it, the approach goes on from where the arm stopped, else it stops and the goal is given up. Why: the body tracker "
        "misplaces a hand by several cm for a few frames (the simulated one for 12 frames, 0.4 s, on average; world/tracker.py), "
        "and a stop costs the back-off and a new approach; 0.6 s sees most of those episodes end. 0: stop at once",
    )
    close_region_m: float = Field(
        default=0.015, gt=0, le=0.1,
        description="the fingers close only with the block centre this near where the planned grasp holds it, across the pads and "
        "along the approach (the pads are ~2 cm: 1.5 cm keeps the block under them)",
    )
    hand_radius_m: float = Field(default=0.018, gt=0, le=0.2, description="capsule radius of a hand, wrist to hand tip")
    thumb_radius_m: float = Field(default=0.012, gt=0, le=0.2)
    forearm_radius_m: float = Field(default=0.035, gt=0, le=0.3)
    forearm_short_m: float = Field(
        default=0.04, ge=0, le=0.2, description="the forearm capsule stops this short of the wrist (the hand capsule covers it)"
    )
    upper_arm_radius_m: float = Field(default=0.05, gt=0, le=0.3)
    torso_radius_m: float = Field(default=0.15, gt=0, le=0.5)
    head_radius_m: float = Field(default=0.12, gt=0, le=0.5)
    plan_budget_s: float = Field(default=1.0, gt=0, le=30, description="time budget of a grasp plan request")
    drop_budget_s: float = Field(default=1.0, gt=0, le=30, description="time budget of a drop or home plan request")
    plan_reply_slack_s: float = Field(default=4.0, gt=0, le=60, description="a request unanswered after budget + this is lost")
    plan_retry_s: float = Field(default=0.5, ge=0, le=30, description="wait after a failed plan before asking again")
    find_plan_tries: int = Field(default=2, ge=1, le=20, description="plan attempts for one set of feasible goals")
    joint_tolerance_rad: float = Field(default=0.02, gt=0, le=0.5, description="at a joint goal (drop, home) within this, per joint")
    start_tolerance_rad: float = Field(default=0.01, gt=0, le=0.5, description="a plan starts where the robot is, within this")
    still_rad_s: float = Field(default=0.02, gt=0, le=1, description="joint speeds below this: the robot is still")
    fully_closed_m: float = Field(default=0.004, ge=0, le=0.08, description="a gripper narrower than this closed on nothing")
    close_margin_m: float = Field(
        default=0.015, ge=0, le=0.08,
        description="the fingers close to the block's expected width less this, not to 0: a block that is not where perception "
        "put it is missed, and the fingers do not sweep on through the person's fingers (the block's measured width errs "
        "by 4 mm at the median, 16 mm at p90 on unseen subjects); 0.08: close fully",
    )
    reclose_m: float = Field(
        default=0.0, ge=0, le=0.08,
        description="a guarded close that stopped on nothing while perception still puts the block between the fingers "
        "closes on to this width: the block is narrower than measured (docs/bench.md: what session 26 changed); 0.08: never",
    )
    open_m: float = Field(default=0.075, gt=0, le=0.08, description="a gripper wider than this is open")
    gripper_speed_m_s: float = Field(default=0.1, gt=0, le=0.2)
    home_after_s: float = Field(default=3.0, gt=0, le=600, description="waiting this long away from home (perception fresh): go home")
    trial_timeout_s: float = Field(default=60.0, gt=0, le=3600, description="a trial not done after this ends as timeout")
    hand_gone_s: float = Field(default=4.0, gt=0, le=600, description="no holding hand for this long: the person left, the trial ends")
    contact_radius_m: float = Field(
        default=0.015, gt=0, le=0.2, description="contacts: a sphere inscribed in the palm (half its ~3 cm thickness) at the true palm centre"
    )
    trace_length: int = Field(default=20000, ge=10, le=1_000_000, description="ticks of operator trace kept in memory")


class RobotSimSettings(Section):
    """robot_sim: the stand-in for the Franka driver (see services/robot_sim)."""

    rate_hz: float = Field(default=100.0, ge=100, le=1000, description="control and RobotState rate")
    start_tolerance_rad: float = Field(default=0.01, gt=0, le=0.5, description="a trajectory must start this close to the robot")
    limit_slack: float = Field(default=0.02, ge=0, le=0.5, description="fraction over V_MAX / A_MAX still accepted (sampling)")
    stop_decel_fraction: float = Field(default=1.0, gt=0, le=1, description="stops decelerate at this fraction of A_MAX")
    block_size_m: float = Field(default=0.04, gt=0, le=0.2, description="the block's edge where the truth gives no size (recordings made before it did)")
    hold_margin_m: float = Field(default=0.01, ge=0, le=0.05, description="pad overlap slack of the holding decision")
    truth_timeout_s: float = Field(default=0.5, gt=0, le=10, description="older truth is not used to decide a grasp")
    gripper_width_m: float = Field(default=0.08, ge=0, le=0.08, description="opening at start")
    watchdog_s: float = Field(
        default=1.0, ge=0, le=10,
        description="a running trajectory is stopped (smoothly) when the executive has said nothing for this long, once it has "
        "spoken at all: the arm never moves on with no executive to watch the person (0: no watchdog). 0.5 s stopped healthy "
        "trials: the distributed bench trial on two cores timed out in 2 of 5 runs at 0.5 s, in 0 of 5 at 1.0 s. A dead "
        "executive is not waited for: its liveliness token's deletion stops the trajectory at the next step; this is the "
        "net for one that hangs with its session up",
    )


class FrankaSettings(Section):
    """franka: the driver of a real Franka arm (or franky-sim) behind robot_sim's messages (see
    services/franka and docs/franka.md)."""

    host: str = Field(
        default="127.0.0.1", min_length=1, max_length=253, pattern=r"^[A-Za-z0-9.:_-]+$",
        description="the robot's FCI address (the control box's IP; franky-sim prints the one it binds)",
    )
    model: Literal["panda", "fr3"] = Field(
        default="panda",
        description="whose limits trajectories are checked against (handover.shared.panda): the Panda, the paper's arm, or the "
        "FR3 (franky-sim simulates an FR3); franky's own caps apply on top",
    )
    dynamics_factor: float = Field(
        default=1.0, gt=0, le=1,
        description="franky's relative dynamics factor: its velocity, acceleration and jerk limits scale by it, and so do the "
        "limits a trajectory is checked against (a plan faster than the arm may go is refused, not run late)",
    )
    realtime: bool = Field(
        default=False,
        description="make libfranka enforce real-time scheduling (a PREEMPT_RT kernel and rtprio for the user; a real arm "
        "wants it, franky-sim and containers do without)",
    )
    rate_hz: float = Field(default=100.0, ge=100, le=1000, description="control and RobotState rate")
    start_tolerance_rad: float = Field(default=0.01, gt=0, le=0.5, description="a trajectory must start this close to the robot")
    limit_slack: float = Field(default=0.02, ge=0, le=0.5, description="fraction over V_MAX / A_MAX still accepted (sampling)")
    still_rad_s: float = Field(
        default=0.01, gt=0, le=0.5,
        description="measured joint speeds below this count as standing still: a trajectory starts only then, a stop ends then. "
        "franky-sim wants 0.15: its FR3's wrist hums at about 0.08-0.09 rad/s (1.5 mrad) while it holds a pose after a motion",
    )
    track_gain: float = Field(default=10.0, gt=0, le=100, description="1/s: velocity added per radian the arm lags the plan")
    track_lead_s: float = Field(
        default=0.02, ge=0, le=0.1,
        description="the plan's velocity is taken this far ahead: what franky's velocity interface and the arm take to follow a "
        "command (on franky-sim the tracking RMS fell from 0.012 to 0.009 rad going from 0.01 to 0.02 s; a gain of 20 doubled it)"
    )
    hold_s: float = Field(
        default=0.05, gt=0, le=1,
        description="each velocity command holds this long, then franky brings the arm to rest: a driver that stalls stops the arm",
    )
    settle_tolerance_rad: float = Field(
        default=0.005, gt=0, le=0.1,
        description="a trajectory is done when the arm stands within this of its last sample (the executive's joint_tolerance_rad "
        "is 0.02)",
    )
    settle_timeout_s: float = Field(default=2.0, gt=0, le=30, description="the arm not settled this long after the plan's end: an error")
    grasp_force_n: float = Field(default=20.0, gt=0, le=70, description="closing grasps with this force unless the command gives one")
    grasp_epsilon_m: float = Field(
        default=0.005, ge=0, le=0.08,
        description="a grasp holds when the fingers stopped no more than this inside the commanded width (or anywhere wider, up to "
        "where they started): libfranka's epsilon_inner",
    )
    gripper_timeout_s: float = Field(
        default=5.0, gt=0, le=60,
        description="a gripper command not answered this long past the time its motion takes (the width to cover over its speed), or "
        "past a stop sent beside it, on the robot's clock: its connection is cut and made anew",
    )
    stall_s: float = Field(default=0.5, gt=0, le=10, description="no new robot state for this long: the connection is lost")
    reconnect_s: float = Field(default=1.0, gt=0, le=60, description="between attempts to reach a robot that is not there")
    watchdog_s: float = Field(
        default=1.0, ge=0, le=10,
        description="a running trajectory is stopped when the executive has said nothing for this long (robot_sim.watchdog_s); 0: never",
    )


class RosBridgeSettings(Section):
    """ros_bridge: the cell as ROS 2 topics (rmw_zenoh) and on a Foxglove WebSocket (see
    services/ros_bridge and docs/ros2.md)."""

    domain_id: int = Field(default=0, ge=0, le=232, description="the ROS_DOMAIN_ID the topics appear in (one per cell)")
    robot_rate_hz: float = Field(default=30.0, gt=0, le=1000, description="most /joint_states and /tf per second (the arm reports at 100 Hz or more)")
    foxglove_port: int = Field(default=0, ge=0, le=65535, description="the Foxglove WebSocket server's port (0: no server; 8765 is Foxglove's usual)")
    foxglove_host: str = Field(default="127.0.0.1", description="the address the Foxglove server listens on (0.0.0.0 in a container)")


class Settings(BaseSettings):
    """Every setting of every handover process."""

    model_config = SettingsConfigDict(
        env_prefix="HANDOVER_", env_nested_delimiter="__", env_file=".env", extra="forbid", nested_model_default_partial_update=True,
        allow_inf_nan=False,
    )

    cell: str = Field(default="cell0", pattern=CELL_PATTERN, description="the workcell this process serves")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    heartbeat_s: float = Field(default=1.0, gt=0, description="ServiceStatus period")
    cache_dir: Path | None = Field(default=None, description="generated feeds; default $XDG_CACHE_HOME/handover")
    bus: BusSettings = Field(default_factory=BusSettings)
    panel: PanelSettings = Field(default_factory=PanelSettings)
    telemetry: TelemetrySettings = Field(default_factory=TelemetrySettings)
    replay: ReplaySettings = Field(default_factory=ReplaySettings)
    launcher: LauncherSettings = Field(default_factory=LauncherSettings)
    classifier: ClassifierSettings = Field(default_factory=ClassifierSettings)
    planner: PlannerSettings = Field(default_factory=PlannerSettings)
    tasker: TaskerSettings = Field(default_factory=TaskerSettings)
    robot_sim: RobotSimSettings = Field(default_factory=RobotSimSettings)
    franka: FrankaSettings = Field(default_factory=FrankaSettings)
    ros_bridge: RosBridgeSettings = Field(default_factory=RosBridgeSettings)

    def cache_root(self) -> Path:
        """Where generated and kept files go: ``cache_dir`` when set, else
        ``$XDG_CACHE_HOME/handover`` (``~/.cache/handover``). The one rule for the feeds
        (handover.world.episodes), the panel's trial ledger and its token file."""
        if self.cache_dir is not None:
            return Path(self.cache_dir)
        return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "handover"


def settings_errors(exc: Exception) -> list[str]:
    """One line per bad setting in a pydantic ``ValidationError`` (its dotted path, why, and the
    value given), or the one line of a ``SettingsError`` (a value that does not parse: JSON in
    ``HANDOVER_BUS__CONNECT``, say) with its cause, for a process to print instead of a
    traceback."""
    lines = []
    for err in getattr(exc, "errors", lambda: [])():
        where = ".".join(str(p) for p in err.get("loc", ())) or "settings"
        given = err.get("input")
        shown = f" (got {given!r})" if isinstance(given, (str, int, float, bool)) else ""
        lines.append(f"bad setting {where}: {err.get('msg', 'invalid')}{shown}")
    cause = f" ({type(exc.__cause__).__name__}: {exc.__cause__})" if exc.__cause__ is not None else ""
    return lines or [f"bad settings: {exc}{cause}"]


def load_settings(argv: list[str] | None = None, prog: str = "handover") -> Settings:
    """Settings from the environment and ``.env``; with ``argv``, command-line flags on top."""
    if argv is None:
        return Settings()
    return Settings(_cli_parse_args=argv, _cli_prog_name=prog, _cli_implicit_flags=True)


def setting_paths(model: type[BaseModel] = Settings, prefix: str = "") -> set[str]:
    """Every leaf setting as its environment variable name (``HANDOVER_BUS__CONNECT``...)."""
    names: set[str] = set()
    for name, field in model.model_fields.items():
        ann = field.annotation
        key = f"{prefix}{name.upper()}"
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            names |= setting_paths(ann, key + "__")
        names.add(key)
    return {f"HANDOVER_{n}" for n in names} if not prefix else names


NOT_SETTINGS = ("HANDOVER_PICTURES_DIR",)
"""``HANDOVER_*`` environment variables that are not settings: ``make pictures``' folder for the
browser test's screenshot."""


def unknown_settings(environ) -> list[str]:
    """A warning per ``HANDOVER_*`` variable in ``environ`` that names no setting (pydantic-settings
    ignores it silently, so a typo would leave the default in force), with the nearest real name."""
    import difflib

    known = setting_paths()
    out = []
    for key in sorted(k for k in environ if k.startswith("HANDOVER_") and k not in known and k not in NOT_SETTINGS):
        near = difflib.get_close_matches(key, known, n=1)
        out.append(f"{key} is no setting and is ignored" + (f" (did you mean {near[0]}?)" if near else ""))
    return out
