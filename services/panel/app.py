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
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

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


async def internal_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("%s %s failed", request.method, request.url.path)
    return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)


def create_app(store: PanelStore, outbox: Outbox, token: str, shutdown: threading.Event | None = None,
               clock: Callable[[], int] = time.time_ns) -> FastAPI:
    """The panel's HTTP surface over ``store`` (reads) and ``outbox`` (writes)."""
    app = FastAPI(title="handover panel", version="1.0", description=DESCRIPTION, responses=HOST_REFUSAL,
                  openapi_tags=[{"name": "health"}, {"name": "state"}, {"name": "control"}, {"name": "page"}])
    cfg = store.settings.panel
    auth.install(app, token, guard_reads=not is_loopback(cfg.host))
    deps.bind(app, store, outbox, shutdown or threading.Event(), clock)
    app.add_exception_handler(Exception, internal_error)
    for module in (health, state, control, page):
        app.include_router(module.router)
    page.mount_static(app)
    app.add_middleware(Guard, hosts=allowed_hosts(cfg))  # added last: runs first
    return app

