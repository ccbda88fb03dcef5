"""Key expressions: the one place that names where each message travels.

Everything lives under ``handover/<cell>/``. Each topic is bound to the one message type that
travels on it, so a publisher cannot put the wrong type on a key and a subscriber knows what
to decode. Per-service keys (liveliness tokens, heartbeats) end in the service's name.

Each topic also names who may publish on it (for a queryable: who may serve it, and who may ask
it). :mod:`handover.shared.access` turns exactly these annotations into the bus's access-control
list, so the table below is the one place that says who may say what.
"""

from __future__ import annotations

from dataclasses import dataclass

from handover.shared import messages as m

ROOT = "handover"

SERVICES: tuple[str, ...] = ("camera_replay", "classifier", "planner", "tasker", "robot_sim", "panel")
"""The six processes of the system, in start order (``python -m handover.services.<name>``)."""
STANDS_IN_FOR: dict[str, str] = {"franka": "robot_sim"}
"""Processes that take one of SERVICES' place in some deployments, never beside it: franka drives
a real Franka arm (or franky-sim) on robot_sim's messages. Nothing starts them unless asked."""
EXTRAS: tuple[str, ...] = ("ros_bridge",)
"""Optional processes beside SERVICES that the system does not need: ros_bridge republishes the cell
to ROS 2 tools and Foxglove (docs/ros2.md). Nothing starts them unless asked."""
ALL_SERVICES: tuple[str, ...] = (*SERVICES, *STANDS_IN_FOR, *EXTRAS)
"""Every process that may join a cell: each has a bus user, a heartbeat and a liveliness token."""

CLI = "cli"
"""The bus user of the command line (``handover status``, ``demo``, ``run``, its control): not a service,
but one of the few that may steer the robot."""
EXECUTIVE = "tasker"
"""The service that supervises the arm: robot backends stop a running trajectory when its
liveliness token ``alive/<EXECUTIVE>`` goes (shared.runtime.PeerGone)."""


@dataclass(frozen=True)
class Topic:
    """A key expression below ``handover/<cell>/`` and the message type it carries."""

    name: str
    type: type[m.Message]
    per_service: bool = False
    """True when the key ends in ``/<service>`` (heartbeats)."""
    reply: type[m.Message] | None = None
    """For a queryable: the type of its replies (the asker decodes them as this)."""
    publishers: tuple[str, ...] = ()
    """Who may put on the key (for a queryable: who may serve it and reply); a per-service
    topic needs none: each service publishes only its own key."""
    askers: tuple[str, ...] = ()
    """For a queryable: who may send it requests."""
    latest: bool = False
    """A stream whose newest sample supersedes the older ones (camera frames, states,
    estimates, heartbeats): under congestion its samples are dropped, never queued. A reader
    that falls behind then misses frames instead of stalling everyone else: with blocking
    puts, one slow subscriber on ``camera/depth`` filled the router's queue to it, which then
    stopped reading from the camera's link, and the body frames on that link stood still for
    seconds (issue 13; ``tests/test_bus.py`` plants such a reader). Topics that are not
    ``latest`` (commands, control, trial records) block instead: each of them counts, and they
    travel at a higher priority than the streams, in a queue of their own."""

    def key(self, cell: str, service: str | None = None) -> str:
        """The full key; for a per-service topic, ``service=None`` gives the ``*`` wildcard."""
        if self.per_service:
            return f"{ROOT}/{cell}/{self.name}/{service or '*'}"
        if service is not None:
            raise ValueError(f"topic {self.name} is not per-service")
        return f"{ROOT}/{cell}/{self.name}"


DEPTH = Topic("camera/depth", m.DepthFrame, publishers=("camera_replay",), latest=True)
CAMERA_INFO = Topic("camera/info", m.CameraInfo, publishers=("camera_replay",), latest=True)
BODY = Topic("body", m.BodyFrame, publishers=("camera_replay",), latest=True)
TRUTH = Topic("truth", m.Truth, publishers=("camera_replay",), latest=True)
GRASP = Topic("grasp", m.GraspEstimate, publishers=("classifier",), latest=True)
PLAN = Topic("planner/plan", m.PlanRequest, reply=m.PlanResult, publishers=("planner",), askers=("tasker", CLI))
"""A queryable: PlanRequest in, PlanResult back."""
ROBOT_STATE = Topic("robot/state", m.RobotState, publishers=("robot_sim", "franka"), latest=True)
"""The arm's state: from robot_sim, or from franka in its place."""
ROBOT_COMMAND = Topic("robot/command", m.RobotCommand, publishers=("tasker", "panel", CLI))
"""Moves the arm: only the executive, the operator's panel and the CLI's control."""
TASKER_STATE = Topic("tasker/state", m.TaskerState, publishers=("tasker",), latest=True)
CONTROL = Topic("control", m.Control, publishers=("panel", CLI))
"""Steers the executive (start, estop, reset...): only the panel and the CLI's control."""
TRIAL = Topic("trial", m.TrialRecord, publishers=("tasker",))
TRIALS = Topic("tasker/trials", m.TrialsQuery, reply=m.TrialBacklog, publishers=("tasker",), askers=("panel", CLI))
"""A queryable: the tasker's latest records, for a panel that was down when they were put on ``trial``."""
STATUS = Topic("status", m.ServiceStatus, per_service=True, latest=True)

TOPICS: tuple[Topic, ...] = (DEPTH, CAMERA_INFO, BODY, TRUTH, GRASP, PLAN, ROBOT_STATE, ROBOT_COMMAND, TASKER_STATE, CONTROL, TRIAL,
                             TRIALS, STATUS)
"""Every topic of the system (the access-control list is generated from this)."""


def alive_key(cell: str, service: str | None = None) -> str:
    """The liveliness token of a service (``None``: all services of the cell)."""
    return f"{ROOT}/{cell}/alive/{service or '*'}"


def service_of(key: str) -> str:
    """The service name at the end of a per-service key."""
    return key.rsplit("/", 1)[-1]
