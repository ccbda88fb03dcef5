"""The panel's HTTP surface: :func:`create_app` wires a store and an outbox to the routers.

The app owns no session, no thread and no clock of its own: it reads a
:class:`~handover.services.panel.store.PanelStore` and writes through an
:class:`~handover.services.panel.outbox.Outbox`, both handed in, so the API tests run it
in-process over a real loopback bus. The routes live in ``routers/`` (one per OpenAPI tag),
the documents in ``models.py``, the token in ``auth.py``, the Host allow-list and the security
headers in ``guard.py`` (outermost, so even a 401 carries the headers). Both read the panel's
settings from the store, so no caller can build an app without them.

Bad input never kills the panel: requests are validated by pydantic (422 with the field and the
reason), everything else is answered with a 4xx that says why, and an unexpected failure in a
handler is a 500 with the exception's name, logged, never a dead process.

One error shape. Every 4xx and 5xx body is a :class:`~handover.services.panel.models.Problem`,
``{"detail": "<why>"}``: FastAPI's own answers (404, 405, 400 for an unreadable body) already
are, the Host refusal and the 401s are built so, and :func:`invalid_request` turns a validation
failure (FastAPI's list of error objects) into the same one-string ``detail`` that names each
field and its reason; the OpenAPI document says Problem for every 422 accordingly. ``/readyz``'s
503 keeps its readiness fields beside ``detail``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.utils import is_body_allowed_for_status_code
from starlette.exceptions import HTTPException as StarletteHTTPException

from handover.services.panel import auth, deps
from handover.services.panel.guard import Guard, allowed_hosts, is_loopback
from handover.services.panel.models import Problem
from handover.services.panel.outbox import Outbox
from handover.services.panel.routers import control, health, page, state
from handover.services.panel.store import PanelStore

log = logging.getLogger("handover.panel")
DESCRIPTION = (
    "Operator panel of the reactive human-to-robot handover system: health, perception, the "
    "executive, the robot and the trials, live; and the controls. Mutating endpoints need "
    "`Authorization: Bearer <token>` (the panel prints where it stored a generated one); `POST /api/estop` needs none. "
    "When the panel listens beyond loopback, every GET under /api/ needs the token too (header, or the "
    "`handover_token` cookie for the event stream). A request whose Host header is not one of panel.allowed_hosts "
    "(or panel.host) is a 400."
)
HOST_REFUSAL = {400: {"model": Problem, "description": "the Host header is not one the panel answers to (DNS rebinding)"}}


SHOWN_ERRORS = 5
"""Validation errors spelled out in one 422 (the rest are counted): a mangled body can fail on
hundreds of fields, and the first few say what is wrong."""


def problem(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """An error answer in the panel's one shape."""
    return JSONResponse(Problem(detail=detail).model_dump(), status_code=status, headers=headers)


def validation_detail(errors: list[dict]) -> str:
    """FastAPI's validation errors as one sentence per field: ``body.method: Field required``."""
    parts = []
    for e in errors[:SHOWN_ERRORS]:
        where = ".".join(str(p) for p in e.get("loc", ())) or "request"
        why = str(e.get("msg", "invalid"))
        ctx = e.get("ctx") or {}
        if isinstance(ctx.get("error"), str) and ctx["error"] not in why:  # e.g. what the JSON decoder said
            why += f" ({ctx['error']})"
        parts.append(f"{where}: {why}")
    if not parts:
        return "invalid request"
    more = len(errors) - SHOWN_ERRORS
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
    return problem(422, validation_detail(list(exc.errors())))


async def http_error(_request: Request, exc: StarletteHTTPException) -> Response:
    """FastAPI's HTTPException answer, with ``detail`` always a string (and the headers kept:
    ``WWW-Authenticate`` on a 401, ``Allow`` on a 405)."""
    if not is_body_allowed_for_status_code(exc.status_code):  # 204, 304: no body at all
        return Response(status_code=exc.status_code, headers=exc.headers)
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return problem(exc.status_code, detail, exc.headers)


async def internal_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("%s %s failed", request.method, request.url.path)
    return problem(500, f"internal error: {type(exc).__name__}")


def create_app(store: PanelStore, outbox: Outbox, token: str, shutdown: threading.Event | None = None,
               clock: Callable[[], int] = time.time_ns) -> FastAPI:
    """The panel's HTTP surface over ``store`` (reads) and ``outbox`` (writes)."""
    # docs_url/redoc_url off: FastAPI's pages load Swagger UI/ReDoc from a CDN; routers/page.py serves our own
    app = FastAPI(title="handover panel", version="1.0", description=DESCRIPTION, responses=HOST_REFUSAL,
                  docs_url=None, redoc_url=None,
                  openapi_tags=[{"name": "health"}, {"name": "state"}, {"name": "control"}, {"name": "page"}])
    cfg = store.settings.panel
    auth.install(app, token, guard_reads=not is_loopback(cfg.host))
    deps.bind(app, store, outbox, shutdown or threading.Event(), clock)
    app.add_exception_handler(RequestValidationError, invalid_request)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Exception, internal_error)
    for module in (health, state, control, page):
        app.include_router(module.router)
    page.mount_static(app)
    app.add_middleware(Guard, hosts=allowed_hosts(cfg))  # added last: runs first
    return app

