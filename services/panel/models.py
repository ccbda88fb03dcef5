"""The panel's documents: what every endpoint answers and accepts, as pydantic models.

Why the bus messages appear here unchanged. ``/api/status`` nests the very GraspEstimate,
TaskerState, RobotState and ServiceStatus models of ``handover.shared.messages``, and
``/api/control`` answers with the Control and RobotCommand it published, so the OpenAPI document
is the bus contract and cannot drift from it.

Every model refuses unknown fields (:class:`Out`): a typo in a request is a 422 that names the
field, and a response can carry nothing its schema does not describe.

Configuration. No bus message carries configuration, so ``/api/config`` is the panel's own copy
of the tunable thresholds. :data:`CONFIG_SECTIONS` takes them from the settings models of
``handover.shared.settings`` (the tasker's section, or the classifier's and the planner's
knobs where the settings have no tasker section), so a PUT is validated against the same
types, defaults and constraints the services start with.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, create_model

import handover.shared.settings as settings_module
from handover.shared.messages import (
    Control,
    ControlAction,
    GraspEstimate,
    Method,
    RobotCommand,
    RobotState,
    ServiceStatus,
    TaskerState,
    TrialOutcome,
    TrialRecord,
)

METHODS: tuple[str, ...] = ("ours", "simple", "handpose")
OUTCOMES: tuple[str, ...] = get_args(TrialOutcome)
"""Every outcome the messages allow, in their order (one list: a new outcome cannot miss the table)."""


class Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Problem(Out):
    """Every refusal and failure of the panel's HTTP surface: why the request was not done.

    One shape for all of them (the Host refusal, 401, 404, 405, 422, 503, 500), so a client reads
    ``detail`` and shows it, whatever went wrong; a 422 names the field and the reason in it."""

    detail: str = Field(examples=["missing bearer token"])


# -- health -----------------------------------------------------------------------------------


class Health(Out):
    ok: bool = True


class Readiness(Out):
    ready: bool
    bus: bool = Field(description="the panel's bus session is up and sees its own liveliness token")
    required: list[str] = Field(description="services /readyz waits for (panel.required)")
    alive: list[str] = Field(description="services whose liveliness tokens are visible now")
    missing: list[str] = Field(description="required services not alive")
    detail: str | None = Field(default=None, description="why the panel is not ready (the 503's reason, as in every "
                                                         "error answer); null when ready")


# -- state ------------------------------------------------------------------------------------


class ServiceHealthOut(Out):
    service: str
    alive: bool = Field(description="its liveliness token is visible now")
    heard_s_ago: float | None = Field(default=None, description="seconds since its last heartbeat; null: never heard")
    status: ServiceStatus | None = Field(default=None, description="its latest heartbeat")


class Feed(Out):
    """What the camera plays: camera_replay's state and status detail."""

    state: str | None = Field(default=None, description="playing, finished, refused: ..., no feed; null: never heard")
    detail: dict[str, float | int | str | None] = Field(default_factory=dict, description="file, frame, frames, position_s, duration_s, rate_hz...")


class Grasp(Out):
    latest: GraspEstimate | None = Field(default=None, description="the newest estimate of any hand")
    by_side: dict[Literal["left", "right"], GraspEstimate] = Field(default_factory=dict, description="the newest estimate per hand")
    classes: list[str] = Field(description="the probabilities' order (the taxonomy)")


class OperatorChange(Out):
    stamp_ns: int
    tick: int
    operator: str
    note: str = ""


class CurrentTrial(Out):
    trial_id: str
    method: Method
    first_seen_ns: int = Field(description="stamp of the first TaskerState that named this trial")
    elapsed_s: float = Field(description="since first seen, on the tasker's clock")
    running: bool
    paused: bool
    estopped: bool


class TelemetryInfo(Out):
    enabled: bool
    sink: str
    recording_id: str | None = None
    viewer_url: str | None = Field(default=None, description="a rerun web viewer of this recording, when one was configured")


class ClassColor(Out):
    name: str
    color: str = Field(pattern=r"^#[0-9a-f]{6}$")


class Status(Out):
    """Everything the page shows, in one document (also what /api/events streams)."""

    cell: str
    now_ns: int
    version: int = Field(description="moves on every change the panel hears")
    services: list[ServiceHealthOut]
    feed: Feed
    grasp: Grasp
    tasker: TaskerState | None = Field(default=None, description="the executive's latest state: operator, logical state, method")
    timeline: list[OperatorChange] = Field(description="the operator's changes, oldest first (panel.timeline_length kept)")
    robot: RobotState | None = Field(default=None, description="the robot's latest state")
    trial: CurrentTrial | None = Field(default=None, description="the trial the executive runs now")
    trials_finished: int
    telemetry: TelemetryInfo
    class_colors: list[ClassColor]


class MethodRow(Out):
    """One row of the paper's Table I, over this run's finished trials of one method."""

    method: Method
    trials: int
    successes: int
    planning_success_rate: float | None = Field(default=None, description="plans followed that reached the standoff (sum over trials)")
    grasp_success_rate: float | None = Field(default=None, description="successful takes per grasp attempt (sum over trials)")
    action_execution_s: float | None = Field(default=None, description="mean: one planned trajectory + grasp + place")
    total_execution_s: float | None = Field(default=None, description="mean: all planned motion, replanning included")
    trial_duration_s: float | None = Field(default=None, description="mean: first hand detection to done")
    hand_contacts: int
    replans: int
    backoffs: int
    outcomes: dict[TrialOutcome, int]


class Trials(Out):
    trials: list[TrialRecord] = Field(description="finished trials, oldest first")
    table: list[MethodRow] = Field(description="Table I per method (ours, simple, handpose)")
    refused: dict[str, int] = Field(
        default_factory=dict,
        description="trial records not (newly) stored since the panel started, per reason: cell, invalid, unannounced, "
        "duplicate, conflict (the first record of an id wins), full, rate; unsaved: shown but not written to disk",
    )
    persisted: bool = Field(default=False, description="the trials are kept in the panel's SQLite file (panel.trials_db)")


# -- control ----------------------------------------------------------------------------------


class ActionRequest(Out):
    """An operator's command; ``method`` with ``start`` or ``reset`` picks the next trial's method."""

    action: Literal["start", "pause", "resume", "stop", "estop", "reset"]
    method: Method | None = None


class SetMethodRequest(Out):
    """Switch the method (the paper's three: ours, simple, handpose)."""

    action: Literal["set_method"]
    method: Method


ControlRequest = Annotated[ActionRequest | SetMethodRequest, Field(discriminator="action")]
"""The body of POST /api/control: the schema itself says that set_method needs a method."""
assert set(ControlAction.__args__) == {*ActionRequest.model_fields["action"].annotation.__args__, "set_method"}


class ControlReply(Out):
    control: Control = Field(description="what went out on the control topic")
    robot_command: RobotCommand | None = Field(default=None, description="what went straight to the robot (estop and reset)")


# -- configuration ----------------------------------------------------------------------------


def _strict(model: type[BaseModel]) -> type[BaseModel]:
    """The settings model with unknown fields refused (a typo in a PUT is a 422, not a no-op)."""
    return type(model.__name__, (model,), {"model_config": ConfigDict(extra="forbid")})


def _subset(model: type[BaseModel], names: Iterable[str], title: str) -> type[BaseModel]:
    """Some fields of a settings model, with their types, defaults and constraints."""
    fields = {n: (model.model_fields[n].annotation, model.model_fields[n]) for n in names}
    return create_model(title, __config__=ConfigDict(extra="forbid"), **fields)


CLASSIFIER_TUNABLES = ("min_confidence", "smoothing", "reset_distance_m", "max_body_skew_s")
PLANNER_TUNABLES = ("standoff_m", "padding_m", "sight_margin_m", "approach_cone_deg", "ik_seeds", "max_budget_s")
_TASKER_SETTINGS = getattr(settings_module, "TaskerSettings", None)

if _TASKER_SETTINGS is not None:
    CONFIG_SECTIONS: dict[str, type[BaseModel]] = {"tasker": _strict(_TASKER_SETTINGS)}
else:  # settings without a tasker section: the perception and planning knobs
    CONFIG_SECTIONS = {
        "classifier": _subset(settings_module.ClassifierSettings, CLASSIFIER_TUNABLES, "ClassifierTunables"),
        "planner": _subset(settings_module.PlannerSettings, PLANNER_TUNABLES, "PlannerTunables"),
    }
ConfigValues = create_model(
    "ConfigValues",
    __config__=ConfigDict(extra="forbid"),
    __doc__="The tunable thresholds, per service section. In a PUT, fields left out keep their value.",
    **{name: (model, Field(default_factory=model)) for name, model in CONFIG_SECTIONS.items()},
)


class ConfigState(Out):
    values: ConfigValues  # type: ignore[valid-type]
    applied: bool = Field(description="whether the running services use these values")
    note: str


CONFIG_NOTE = (
    "No bus message carries configuration, so these are the panel's own copy of the thresholds, "
    "initialised from the settings the system started with; a change here is validated and kept by "
    "the panel but does not reach the running services (set HANDOVER_<SECTION>__<FIELD> and restart them)."
)
