"""Who may steer, and who may read: the bearer token.

``POST /api/control`` and ``PUT /api/config`` need ``Authorization: Bearer <token>``; ``POST
/api/estop`` deliberately does not (stopping must never wait for a token; it can only stop)
(``panel.token``; the shell generates one when unset). :func:`token_first` checks it
as middleware, before the body is read, so an unauthenticated caller gets a 401 and learns
nothing about the body's shape (never a 422 about it). :func:`require_token` checks it again as
a dependency; that is what declares the bearer scheme on those operations in the OpenAPI
document. Both read the token that :func:`install` puts in the app's state.

Reads. On loopback only this machine's users reach the panel, so the live state is open to
them (the Host allow-list of ``guard.py`` keeps rebinding pages out). When ``panel.host`` is
beyond loopback (``0.0.0.0`` in a container), every ``GET``/``HEAD`` under ``/api/`` needs the
token too, as the header or as the ``handover_token`` cookie: the page's ``EventSource`` cannot
send a header, so the page sets the cookie (``SameSite=Strict``, path ``/api``). The cookie is
accepted for reads only, never for a write, so a cross-site form can never steer with it.
``/healthz``, ``/readyz`` (the probes), the page and its assets stay open: they hold no state
beyond which services are up.

The token on screen. A generated token is written to ``panel.token_file`` (mode 600) and only
its first :data:`SHOWN` characters are printed or logged (:func:`announce`): start-up output
ends up in terminals, logs and CI artefacts, and half a token there is no token.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Annotated

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from handover.services.panel.models import Problem

PROTECTED = {("POST", "/api/control"), ("PUT", "/api/config")}
"""Mutating endpoints: the bearer token is checked before anything else."""
READS = "/api/"
"""Beyond loopback, GET and HEAD below this prefix need the token (header or :data:`COOKIE`)."""
COOKIE = "handover_token"
SHOWN = 4
"""Characters of a token that may appear in output."""

AUTH_RESPONSES = {
    400: {"model": Problem, "description": "the body cannot be read (not UTF-8 JSON), or the Host header is not allowed"},
    401: {"model": Problem, "description": "missing or wrong bearer token"},
}
"""The refusals every protected operation documents."""

bearer = HTTPBearer(auto_error=False, description="panel.token (HANDOVER_PANEL__TOKEN)")


def new_token() -> str:
    return secrets.token_urlsafe(24)


def refusal(header: str | None, token: str) -> str | None:
    """None when the Authorization header carries ``token``, else why not."""
    if not header:
        return "missing bearer token"
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return "the Authorization header must be 'Bearer <token>'"
    if not secrets.compare_digest(value.strip().encode(), token.encode()):
        return "wrong bearer token"
    return None


def read_refusal(request: Request, token: str) -> str | None:
    """None when a read carries ``token`` (header, or the cookie the page sets), else why not."""
    header = request.headers.get("authorization")
    if header:
        return refusal(header, token)
    cookie = request.cookies.get(COOKIE)
    if cookie and secrets.compare_digest(cookie.encode(), token.encode()):
        return None
    return "reading the panel's state needs the bearer token here (it listens beyond loopback)" if not cookie else "wrong token cookie"


async def token_first(request: Request, call_next):
    """HTTP middleware: a protected request without the token is answered 401 here."""
    why = None
    if (request.method, request.url.path) in PROTECTED:
        why = refusal(request.headers.get("authorization"), request.app.state.token)
    elif request.app.state.guard_reads and request.method in ("GET", "HEAD") and request.url.path.startswith(READS):
        why = read_refusal(request, request.app.state.token)
    if why is not None:
        return JSONResponse({"detail": why}, status_code=401, headers={"WWW-Authenticate": "Bearer"})
    return await call_next(request)


def require_token(request: Request, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
    """The dependency of every protected operation (the middleware has let only the token through)."""
    if cred is None or refusal(f"{cred.scheme} {cred.credentials}", request.app.state.token) is not None:
        raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})


def install(app: FastAPI, token: str, guard_reads: bool) -> None:
    """Guard ``app``'s protected endpoints (and with ``guard_reads`` its reads) with ``token``."""
    if not token:
        raise ValueError("the panel needs a non-empty bearer token")
    app.state.token = token
    app.state.guard_reads = guard_reads
    app.middleware("http")(token_first)


def shown(token: str) -> str:
    """What of a token may be printed: its first :data:`SHOWN` characters (fewer of a short one)."""
    return token[:min(SHOWN, len(token) // 4)] + "..."


def store_token(token: str, path: Path) -> None:
    """Write ``token`` to ``path``, readable by this user only (created so, never widened)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an older file may have had wider modes
        os.write(fd, (token + "\n").encode())
    finally:
        os.close(fd)


def announce(token: str, generated: bool, path: Path | None, problem: str | None = None) -> str:
    """The start-up line about the token: a prefix and where the whole of it is, never all of it."""
    if not generated:
        return f"panel token {shown(token)} (from HANDOVER_PANEL__TOKEN)"
    if problem is not None:
        return (f"panel token {shown(token)} generated for this run, but it could not be stored ({problem}): "
                "set HANDOVER_PANEL__TOKEN to steer; the E-STOP needs no token")
    return f"panel token {shown(token)} generated for this run; the whole token is in {path} (mode 600; or set HANDOVER_PANEL__TOKEN)"
