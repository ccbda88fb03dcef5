"""What the page reads: the status document, the trials with Table I, and the live event stream.

The stream sends ``event: status`` whenever the store's version moved (polled every
``panel.events_period_s``), ``event: trials`` when a trial finished, and a keep-alive comment
after 15 s of quiet; it ends when the client goes away or the panel shuts down, so an open
stream never holds the process past its stop.

No host paths. The heartbeats the status document nests carry the services' own words: the
replay's ``file``, the classifier's ``model``, a refusal such as ``refused: /home/.../x.mcap: no
such file``. Those absolute paths tell whoever reads the panel how this machine is laid out
(user names, home and cache folders) and mean nothing on another one. :func:`public` rewrites
every absolute path in the document's strings before it leaves, both in ``/api/status`` and in
the stream: a path inside the project becomes relative to it (``data/hold-pinch-side.mcap``),
any other the file's name (``present-on-open-palm-0.mcap``). The services keep the full paths in
their own logs.
"""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path, PurePosixPath
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

import handover.shared
from handover.services.panel.deps import ShutdownDep, StoreDep
from handover.services.panel.models import OUTCOMES, Status, Trials
from handover.shared.taxonomy import GRASP_CLASSES
from handover.shared.telemetry import CLASS_COLORS

KEEP_ALIVE_S = 15.0

STATUS_EXAMPLE = {
    "cell": "cell0", "now_ns": 1765640000000000000, "version": 4211,
    "services": [{"service": "classifier", "alive": True, "heard_s_ago": 0.41, "status": {
        "stamp_ns": 1765640000000000000, "cell": "cell0", "service": "classifier", "pid": 4242, "uptime_s": 12.5,
        "state": "running", "msgs_in": 730, "msgs_out": 720, "decode_errors": {}, "last_error": None,
        "detail": {"latency_p50_ms": 6.1}}}],
    "feed": {"state": "playing", "detail": {"frame": 120, "frames": 300, "position_s": 4.0, "duration_s": 10.0}},
    "grasp": {"latest": None, "by_side": {}, "classes": list(GRASP_CLASSES)},
    "tasker": None, "timeline": [{"stamp_ns": 1765640000000000000, "tick": 31, "operator": "approach", "note": ""}],
    "robot": None, "trial": None, "trials_finished": 0,
    "telemetry": {"enabled": False, "sink": "off", "recording_id": None, "viewer_url": None},
    "class_colors": [{"name": n, "color": c} for n, c in CLASS_COLORS.items()],
}
TRIALS_EXAMPLE = {
    "trials": [{"stamp_ns": 1765640000000000000, "cell": "cell0", "trial_id": "t-0001", "method": "ours", "outcome": "success",
                "planning_success_rate": 1.0, "grasp_success_rate": 1.0, "action_execution_s": 9.8, "total_execution_s": 12.1,
                "trial_duration_s": 14.0, "plans_followed": 2, "plans_reached": 2, "grasp_attempts": 1, "grasp_successes": 1}],
    "table": [{"method": "ours", "trials": 1, "successes": 1, "planning_success_rate": 1.0, "grasp_success_rate": 1.0,
               "action_execution_s": 9.8, "total_execution_s": 12.1, "trial_duration_s": 14.0, "hand_contacts": 0,
               "replans": 0, "backoffs": 0, "outcomes": {o: int(o == "success") for o in OUTCOMES}}],
}
EVENTS_RESPONSE = {
    "description": "`event: status` with a Status document whenever something changed (at most every "
                   "panel.events_period_s), `event: trials` with a Trials document when a trial finished, and a "
                   "`: keep-alive` comment every 15 s",
    "content": {"text/event-stream": {"schema": {"type": "string"}, "example": "event: status\ndata: {\"cell\": \"cell0\", ...}\n\n"}},
}

PROJECT = Path(handover.shared.__file__).resolve().parents[1]
"""The folder that holds shared/, services/...: the repository in a checkout."""
ABSOLUTE_PATH = re.compile(r"(?<![\w.:/~-])/[^\s'\"`,;:()\[\]{}<>|]+")
"""An absolute POSIX path inside a string: a ``/`` that starts a word (not the ``/`` of a URL,
of ``tcp/127.0.0.1`` or of ``p50/p99``), up to a space, quote, bracket, comma or colon."""


def shown_path(path: str) -> str:
    """What the panel shows of an absolute path: relative to the project, else the file's name."""
    trail = len(path) - len(path.rstrip("."))  # the full stop of a sentence is not the path's
    p = PurePosixPath(path[:len(path) - trail] if trail else path)
    try:
        name = p.relative_to(PROJECT).as_posix()
    except ValueError:
        name = p.name
    return (name or ".") + path[len(path) - trail:]


def _scrub(value: Any) -> Any:
    if isinstance(value, str):
        return ABSOLUTE_PATH.sub(lambda m: shown_path(m.group(0)), value) if "/" in value else value
    if isinstance(value, dict):
        return {k: _scrub(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    return value


def public(status: Status) -> dict:
    """The status document as JSON, without a host path in it (see the module's docstring)."""
    return _scrub(status.model_dump(mode="json"))


router = APIRouter(tags=["state"])


@router.get("/api/status", response_model=Status, summary="Services, feed, grasp, operator, robot, trial",
            responses={200: {"content": {"application/json": {"example": STATUS_EXAMPLE}}}})
def status(store: StoreDep) -> dict:
    return public(store.status())


@router.get("/api/trials", response_model=Trials, summary="Finished trials and Table I per method",
            responses={200: {"content": {"application/json": {"example": TRIALS_EXAMPLE}}}})
def trials(store: StoreDep) -> Trials:
    return store.trials()


@router.get("/api/events", summary="Live updates (server-sent events)", response_class=StreamingResponse,
            responses={200: EVENTS_RESPONSE})
async def events(request: Request, store: StoreDep, shutdown: ShutdownDep):
    period = store.cfg.events_period_s

    async def stream():
        seen, trials_seen, quiet = -1, -1, 0.0
        while not shutdown.is_set():
            if await request.is_disconnected():
                return
            if store.version != seen:
                seen = store.version
                yield f"event: status\ndata: {json.dumps(public(store.status()), separators=(',', ':'))}\n\n"
                quiet = 0.0
            if store.trials_version != trials_seen:
                trials_seen = store.trials_version
                yield f"event: trials\ndata: {store.trials().model_dump_json()}\n\n"
            await asyncio.sleep(period)
            quiet += period
            if quiet >= KEEP_ALIVE_S:
                quiet = 0.0
                yield ": keep-alive\n\n"

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
