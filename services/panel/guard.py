"""Every request's first check and every response's headers: the Host allow-list, and the
browser security headers.

Why a Host allow-list. A DNS-rebinding page (``evil.example`` re-pointed at 127.0.0.1) runs in
the operator's browser with its own origin, so the same-origin policy lets it read whatever the
panel answers; what it cannot change is the ``Host`` header, which names its own domain. The
panel answers only Host names in ``panel.allowed_hosts`` (localhost, 127.0.0.1 and ::1 by
default) plus ``panel.host`` itself, any port; anything else, or no Host at all, is a 400 that
says why. ``0.0.0.0`` and ``::`` are never added: they are bind wildcards, not names a browser
should reach the panel by.

The headers. The page and the API reference at ``/docs`` are HTML files with their scripts and
style sheets under ``/static``, free of inline code and of anything from elsewhere (the docs
render ``/openapi.json`` themselves, see ``routers/page.py``), so one policy for every response
allows only the panel's own origin (:data:`PAGE_CSP`); no CDN is allowed anywhere. Every
response, refusals included, says ``nosniff``, may not be framed (``X-Frame-Options: DENY`` and ``frame-ancestors 'none'``: no clickjacking of the
buttons) and sends no referrer (a token in the page's ``#token=`` never leaves in one).

This is plain ASGI middleware (no per-request task, no buffering) so the event stream and the
E-STOP's latency are untouched.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable

from handover.services.panel.models import Problem
from handover.shared.settings import PanelSettings

PAGE_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
            "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
WILDCARDS = {"0.0.0.0", "::", ""}


HEADERS = [(b"content-security-policy", PAGE_CSP.encode()), (b"x-content-type-options", b"nosniff"),
           (b"x-frame-options", b"DENY"), (b"referrer-policy", b"no-referrer")]


def host_name(header: str) -> str:
    """The name in a Host header, without the port, brackets or a trailing dot, lower case."""
    h = header.strip().lower()
    if h.startswith("["):  # [v6]:port
        return h[1:h.find("]")] if "]" in h else h
    if h.count(":") == 1:
        h = h.split(":", 1)[0]
    return h.rstrip(".")


def allowed_hosts(cfg: PanelSettings) -> frozenset[str]:
    """``panel.allowed_hosts`` and ``panel.host`` (unless a wildcard), normalised."""
    names = {host_name(h) for h in cfg.allowed_hosts}
    if host_name(cfg.host) not in WILDCARDS:
        names.add(host_name(cfg.host))
    return frozenset(names - {""})


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the panel on this machine (127.0.0.0/8, ::1, localhost)."""
    name = host_name(host)
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


class Guard:
    """ASGI middleware: refuse a foreign Host (400 with the reason), add the security headers."""

    def __init__(self, app, hosts: Iterable[str]):
        self.app = app
        self.hosts = frozenset(hosts)

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        extra = HEADERS
        host = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"host"), None)
        why = None
        if host is None:
            why = "missing Host header"
        elif host_name(host) not in self.hosts:
            why = (f"Host {host[:100]!r} is not one this panel answers to ({', '.join(sorted(self.hosts))}; "
                   "panel.allowed_hosts)")
        if why is not None:
            if scope["type"] == "websocket":
                return await send({"type": "websocket.close", "code": 1008})
            body = Problem(detail=why).model_dump_json().encode()  # the panel's one error shape
            await send({"type": "http.response.start", "status": 400,
                        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *extra]})
            return await send({"type": "http.response.body", "body": body})

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", ()), *extra]}
            await send(message)

        return await self.app(scope, receive, send_with_headers)
