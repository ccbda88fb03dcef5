"""The operator's controls and the tunable thresholds; every write but the E-STOP needs the
bearer token.

``POST /api/estop`` needs none: stopping the arm must never wait for someone to find a token
(an operator who opened the page without one got "estop refused (401)"). It only ever stops;
clearing the latch (``reset``) and every other action keep the token.

An estop goes straight to the robot as ``RobotCommand(kind="stop", estop=True)`` before the
Control reaches the tasker: stopping must not depend on the executive being alive. ``reset``
likewise clears the robot's latch (``RobotCommand(kind="stop", reset=True)``) besides telling
the tasker. A message that cannot be built is a 422 and one the bus refuses is a 503, each
saying why; the panel stays up.

``PUT /api/config`` is validated against the settings' own constraints and kept in the store;
the answer says it was not applied to the running services (``applied: false`` and a note).
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, HTTPException
from pydantic import ValidationError

from handover.services.panel.auth import AUTH_RESPONSES
from handover.services.panel.deps import ClockDep, Operator, OutboxDep, StoreDep
from handover.services.panel.models import (
    CONFIG_NOTE,
    CONFIG_SECTIONS,
    ConfigState,
    ConfigValues,
    ControlReply,
    ControlRequest,
    Problem,
)
from handover.shared.messages import Control, RobotCommand

log = logging.getLogger("handover.panel")

CONTROL_EXAMPLES = {
    "pause": {"value": {"action": "pause"}},
    "estop": {"summary": "stop the robot now (straight to the robot, then the tasker)", "value": {"action": "estop"}},
    "method": {"value": {"action": "set_method", "method": "simple"}},
}
CONFIG_EXAMPLES = {
    "one": {"summary": "one threshold", "value": {name: {next(iter(model.model_fields)): model.model_fields[next(iter(model.model_fields))].default}
                                                  for name, model in list(CONFIG_SECTIONS.items())[:1]}},
}

INVALID = {422: {"model": Problem, "description": "the body is not valid: each field and why, in detail"}}
"""Documents the 422 as the panel's one error shape (FastAPI would name its own list of errors)."""

router = APIRouter(tags=["control"])


@router.post(
    "/api/control", response_model=ControlReply, summary="start, pause, resume, stop, estop, reset, set_method",
    responses={**AUTH_RESPONSES, **INVALID, 503: {"model": Problem, "description": "the bus refused the message"}},
    openapi_extra={"requestBody": {"content": {"application/json": {"examples": CONTROL_EXAMPLES}}}},
)
def control(body: ControlRequest, _: Operator, store: StoreDep, outbox: OutboxDep, clock: ClockDep) -> ControlReply:
    return _publish(body.action, store, outbox, clock, body.method)


def _publish(action: str, store, outbox, clock, method: str | None = None) -> ControlReply:
    """Build and send ``action`` (estop and reset to the robot first), record it, reply."""
    now = clock()
    cell = store.settings.cell
    command = None
    try:
        if action in ("estop", "reset"):
            command = RobotCommand(stamp_ns=now, cell=cell, command_id=f"panel-{action}-{now}", kind="stop",
                                   estop=action == "estop", reset=action == "reset")
            outbox.robot(command)  # first: the robot must not wait for the executive
        msg = Control(stamp_ns=now, cell=cell, action=action, method=method)
        outbox.control(msg)
    except ValidationError as exc:  # our own message did not validate: say so, do not die
        raise HTTPException(422, f"cannot build the message: {exc.errors()[0]['msg']}") from None
    except Exception as exc:
        log.exception("publishing %s failed", action)
        raise HTTPException(503, f"the bus refused the message: {type(exc).__name__}: {exc}") from None
    store.on_control(msg)
    return ControlReply(control=msg, robot_command=command)


@router.post(
    "/api/estop", response_model=ControlReply, summary="E-STOP: stop the robot now (no token needed)",
    responses={503: {"model": Problem, "description": "the bus refused the message"}},
)
def estop(store: StoreDep, outbox: OutboxDep, clock: ClockDep) -> ControlReply:
    return _publish("estop", store, outbox, clock)


@router.get("/api/config", response_model=ConfigState, summary="The tunable thresholds")
def get_config(store: StoreDep) -> ConfigState:
    return ConfigState(values=store.config, applied=False, note=CONFIG_NOTE)


@router.put(
    "/api/config", response_model=ConfigState, summary="Change thresholds (fields left out keep their value)",
    responses={**AUTH_RESPONSES, **INVALID},
    openapi_extra={"requestBody": {"content": {"application/json": {"examples": CONFIG_EXAMPLES}}}},
)
def put_config(body: ConfigValues, _: Operator, store: StoreDep) -> ConfigState:  # type: ignore[valid-type]
    given = body.model_dump(exclude_unset=True)
    merged = store.config.model_dump()
    for section, values in given.items():
        merged[section].update(values)
    try:
        store.config = ConfigValues.model_validate(merged)
    except ValidationError as exc:
        raise HTTPException(422, f"invalid configuration: {exc.errors()[0]['loc']}: {exc.errors()[0]['msg']}") from None
    return ConfigState(values=store.config, applied=False, note=CONFIG_NOTE)
