"""What the page reads: the status document, the trials with Table I, and the live event stream.

The stream. It opens with ``retry:`` (once), then the full status document as ``event: status``;
after that, whenever the store's version moved (polled every ``panel.events_period_s``), only
what changed, as ``event: status-patch`` carrying a JSON merge patch (RFC 7386,
:mod:`~handover.services.panel.merge_patch`) against the document the client last had: the full
document is ~15 KB five times a second and most of it (the services' statuses, the colours,
the timeline) stands still between two updates. ``event: trials`` carries the Trials document
when a trial finished, and a keep-alive comment follows 15 s of quiet. Every event has an
``id:``, ``<epoch>.<status version>.<trials version>``: the state a client holds once it applied
that event. A reconnecting EventSource sends it back as ``Last-Event-ID``; the panel keeps no
history of what it sent, so a reconnect gets a full snapshot again (a patch against a state the
panel cannot see would be wrong), but not the trials again when the client already has the
current ones. The epoch is drawn when the process starts, so the ids of an earlier panel
process never match. The stream ends when the client goes away or the panel shuts down, so an
open stream never holds the process past its stop.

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
import secrets
from pathlib import Path, PurePosixPath
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

import handover.shared
from handover.services.panel import merge_patch
from handover.services.panel.deps import ShutdownDep, StoreDep
from handover.services.panel.models import OUTCOMES, Status, Trials
from handover.shared.taxonomy import GRASP_CLASSES
from handover.shared.telemetry import CLASS_COLORS

KEEP_ALIVE_S = 15.0
RETRY_MS = 2000
"""Sent once as ``retry:``: a dropped page is back within two seconds, without hammering a
panel that is restarting."""
EPOCH = secrets.token_hex(4)
"""This process's part of every event id: the store's versions start again at 0 in a new one."""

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
    "description": "`retry:` once, then `event: status` with the full Status document, then `event: status-patch` "
                   "with a JSON merge patch (RFC 7386) of what changed since the last event (at most every "
                   "panel.events_period_s); `event: trials` with a Trials document when a trial finished, and a "
                   "`: keep-alive` comment every 15 s. Each event's `id:` names the state it leaves the client in; "
                   "a reconnect with `Last-Event-ID` starts again from a full Status document.",
    "content": {"text/event-stream": {"schema": {"type": "string"}, "example": (
        "retry: 2000\n\nid: 1a2b3c4d.4211.0\nevent: status\ndata: {\"cell\": \"cell0\", ...}\n\n"
        "id: 1a2b3c4d.4212.0\nevent: status-patch\ndata: {\"version\": 4212, \"robot\": {\"mode\": \"executing\"}}\n\n")}},
}

LAST_EVENT_ID = {"name": "Last-Event-ID", "in": "header", "required": False, "schema": {"type": "string"},
                 "description": "the `id:` of the last event a reconnecting client applied (EventSource sends it itself)"}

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


def event_id(status_version: int, trials_version: int) -> str:
    """The ``id:`` of an event: the state the client holds once it applied it (-1: none yet, which
    :func:`parse_event_id` reads as nothing held)."""
    return f"{EPOCH}.{status_version}.{trials_version}"


def parse_event_id(value: str | None) -> tuple[int, int]:
    """The versions a ``Last-Event-ID`` names, or ``(-1, -1)`` (nothing held) for none, another
    process's or garbage: the worst a bad header can do is a full resend."""
    parts = (value or "").strip().split(".")
    if len(parts) != 3 or parts[0] != EPOCH or not all(p.isdigit() for p in parts[1:]):
        return -1, -1
    return int(parts[1]), int(parts[2])


def sse(event: str, id_: str, data: Any) -> str:
    """One server-sent event; compact JSON (never a newline inside ``data:``)."""
    return f"id: {id_}\nevent: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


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
            responses={200: EVENTS_RESPONSE}, openapi_extra={"parameters": [LAST_EVENT_ID]})
async def events(request: Request, store: StoreDep, shutdown: ShutdownDep):
    period = store.cfg.events_period_s
    # read by hand, not as a validated Header(): any value is acceptable (a bad one costs a full
    # resend), so there is no 422 to document
    _, trials_held = parse_event_id(request.headers.get("last-event-id"))

    async def stream():
        yield f"retry: {RETRY_MS}\n\n"  # once: how long a dropped client waits before it reconnects
        shown: dict | None = None  # what this client holds: None until its full snapshot went out
        seen, trials_seen, quiet = -1, trials_held, 0.0
        while not shutdown.is_set():
            if await request.is_disconnected():
                return
            if store.version != seen:
                seen = store.version
                doc = public(store.status())
                if shown is None:  # first on every connection, reconnects included: the base the patches apply to
                    yield sse("status", event_id(seen, trials_seen), doc)
                else:
                    patch = merge_patch.diff(shown, doc)
                    if patch != merge_patch.UNCHANGED:
                        yield sse("status-patch", event_id(seen, trials_seen), patch)
                shown = doc
                quiet = 0.0
            if store.trials_version != trials_seen:
                trials_seen = store.trials_version
                yield sse("trials", event_id(seen, trials_seen), store.trials().model_dump(mode="json"))
            await asyncio.sleep(period)
            quiet += period
            if quiet >= KEEP_ALIVE_S:
                quiet = 0.0
                yield ": keep-alive\n\n"

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
