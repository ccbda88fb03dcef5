"""Schemathesis against the panel's own OpenAPI document: for every operation, generated valid
and invalid requests, with and without the token, never a 5xx and never a response that breaks
the document (status code, content type, headers, schema). Bounded: a fixed number of examples
per operation, no shrinking deadline surprises. The event stream never ends, so it is tested in
test_panel_process.py instead."""

from __future__ import annotations

import uuid

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode, checks

from handover.services.panel.app import create_app
from handover.services.panel.outbox import BusOutbox
from handover.services.panel.store import PanelStore
from handover.shared.bus import Bus, wait_for
from handover.shared.health import HealthMonitor
from handover.shared.settings import PanelSettings
from tests.conftest import free_port, loopback_settings

TOKEN = "schemathesis-token"


@pytest.fixture(scope="module")
def panel_app():
    cell = "s" + uuid.uuid4().hex[:8]
    port = free_port()
    settings = loopback_settings(listen=port, cell=cell, panel=PanelSettings(required=["classifier"], allowed_hosts=["testserver"]))
    bus = Bus(settings, "panel")
    health = HealthMonitor(bus)
    bus.declare_alive()
    # a required service is up, so /readyz is 200: its 503 (tested in test_panel_api) is by design
    other = Bus(loopback_settings(connect=[port], cell=cell), "classifier")
    other.declare_alive()
    assert wait_for(lambda: {"panel", "classifier"} <= health.alive(), 10)
    app = create_app(PanelStore(settings, health), BusOutbox(bus, health), TOKEN)
    yield app
    other.close()
    bus.close()


def _run(app, headers, max_examples, modes):
    """Every operation but the event stream, ``max_examples`` generated cases each."""
    api = schemathesis.openapi.from_asgi("/openapi.json", app)
    ran = []
    for result in api.get_all_operations():
        op = result.ok()
        if op.path == "/api/events":
            continue
        # nothing to break in a bare GET, or in a POST without a body (the E-STOP)
        for mode in modes if op.method.upper() in ("POST", "PUT") and op.get_request_payload_content_types() else modes[:1]:

            @given(case=op.as_strategy(generation_mode=mode))
            @settings(max_examples=max_examples, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                      database=None)
            def check(case):
                # Negative cases: schemathesis mutates one branch of the oneOf body into a value that
                # another branch accepts ("start" is no set_method, but a valid action), and our fixed
                # token header overrides its header mutations; so "invalid data accepted" is not
                # checked there. Every other check (no 5xx, status codes, content types, headers,
                # response schemas) runs on every case, and positive cases must be accepted.
                excluded = [checks.negative_data_rejection] if case.meta and case.meta.generation.mode == GenerationMode.NEGATIVE else []
                response = case.call_and_validate(headers=headers, excluded_checks=excluded)
                ran.append((case.method, case.path, response.status_code))
                if headers is None and (case.method, case.path) in (("POST", "/api/control"), ("PUT", "/api/config")):
                    assert response.status_code == 401

            check()
    return ran


def test_with_the_token(panel_app):
    ran = _run(panel_app, {"Authorization": f"Bearer {TOKEN}"}, 30, (GenerationMode.POSITIVE, GenerationMode.NEGATIVE))
    codes = {(m, p): set() for m, p, _ in ran}
    for m, p, c in ran:
        codes[(m, p)].add(c)
    assert len(codes) == 8, codes
    assert 200 in codes[("POST", "/api/control")] and 422 in codes[("POST", "/api/control")], codes
    assert 200 in codes[("PUT", "/api/config")] and 422 in codes[("PUT", "/api/config")], codes
    assert all(c < 500 for _, _, c in ran)


def test_without_the_token(panel_app):
    ran = _run(panel_app, None, 10, (GenerationMode.POSITIVE,))
    assert all(c < 500 for _, _, c in ran)
