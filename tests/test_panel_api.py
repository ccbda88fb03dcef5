"""The panel's HTTP API in-process (httpx through Starlette's TestClient) over a real loopback
bus: auth refusals, bad bodies, every endpoint's response against the OpenAPI document, and
what reaches the bus."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import jsonschema
import pytest
from fastapi.testclient import TestClient

from handover.services.panel import merge_patch
from handover.services.panel.app import create_app
from handover.services.panel.models import Problem
from handover.services.panel.outbox import BusOutbox
from handover.services.panel.store import PanelStore, aggregate
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.health import HealthMonitor
from handover.shared.messages import GraspEstimate, Pose, RobotState, ServiceStatus, TaskerState, TrialRecord
from handover.shared.settings import PanelSettings
from handover.shared.taxonomy import GRASP_CLASSES
from tests.conftest import free_port, loopback_settings

TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1:8080"


@pytest.fixture
def panel(cell):
    """The app over a real bus session, plus a probe session that hears what it publishes."""
    port = free_port()
    settings = loopback_settings(listen=port, cell=cell, panel=PanelSettings(required=["robot_sim"]))
    bus = Bus(settings, "panel")
    probe = Bus(loopback_settings(connect=[port], cell=cell), "robot_sim")
    heard = {"control": [], "command": []}
    probe.subscribe(topics.CONTROL, heard["control"].append)
    probe.subscribe(topics.ROBOT_COMMAND, heard["command"].append)
    health = HealthMonitor(bus)
    store = PanelStore(settings, health)
    bus.declare_alive()
    app = create_app(store, BusOutbox(bus, health), TOKEN)
    # the Host must be one the panel answers to (TestClient's default "testserver" is a 400 now)
    with TestClient(app, base_url=BASE) as client:
        yield client, store, probe, heard, app
    probe.close()
    bus.close()


def check(app, path: str, method: str, response, status: int | None = None):
    """The response matches what the OpenAPI document says of this path, method and status."""
    doc = app.openapi()
    status = status or response.status_code
    spec = doc["paths"][path][method]["responses"][str(status)]
    schema = spec["content"]["application/json"]["schema"]
    jsonschema.validate(response.json(), {**schema, "components": doc["components"]},
                        cls=jsonschema.Draft202012Validator)


def test_healthz_and_readiness(panel):
    client, store, probe, _, app = panel
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"ok": True}
    check(app, "/healthz", "get", r)
    assert wait_for(lambda: client.get("/readyz").json()["bus"], 5), "the panel never saw its own token"
    r = client.get("/readyz")
    assert r.status_code == 503, r.json()
    assert r.json()["missing"] == ["robot_sim"]
    check(app, "/readyz", "get", r)
    probe.declare_alive()
    assert wait_for(lambda: client.get("/readyz").status_code == 200, 5)
    check(app, "/readyz", "get", client.get("/readyz"))


def test_mutating_endpoints_refuse_without_the_token(panel):
    client, _, _, heard, app = panel
    for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": f"Basic {TOKEN}"}, {"Authorization": "Bearer "}):
        r = client.post("/api/control", json={"action": "estop"}, headers=headers)
        assert r.status_code == 401, (headers, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.json()["detail"]
        check(app, "/api/control", "post", r)
        r = client.put("/api/config", json={}, headers=headers)
        assert r.status_code == 401
    # the token is checked before the body: garbage without a token is a 401 too
    assert client.post("/api/control", content=b"{not json", headers={"Content-Type": "application/json"}).status_code == 401
    time.sleep(0.3)
    assert heard["control"] == [] and heard["command"] == []


@pytest.mark.parametrize(
    "body, words",
    [
        ({"action": "fly"}, ["action", "start"]),
        ({"action": "set_method"}, ["method", "required"]),
        ({"action": "start", "method": "magic"}, ["method", "ours"]),
        ({"action": "pause", "extra": 1}, ["extra", "not permitted"]),
        ({}, ["action", "discriminator"]),
    ],
)
def test_bad_control_bodies_are_422_with_a_reason(panel, body, words):
    client, _, _, heard, app = panel
    r = client.post("/api/control", json=body, headers=AUTH)
    assert r.status_code == 422
    text = r.text
    assert all(w in text for w in words), text
    check(app, "/api/control", "post", r)
    assert heard["control"] == []


def test_malformed_json_is_422(panel):
    client, *_ = panel
    r = client.post("/api/control", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422 and "json" in r.text.lower()


def test_controls_reach_the_bus_and_estop_goes_straight_to_the_robot(panel):
    client, _, _, heard, app = panel
    for action in ("start", "pause", "resume", "stop"):
        r = client.post("/api/control", json={"action": action}, headers=AUTH)
        assert r.status_code == 200, r.text
        check(app, "/api/control", "post", r)
        assert r.json()["robot_command"] is None
    r = client.post("/api/control", json={"action": "set_method", "method": "handpose"}, headers=AUTH)
    assert r.status_code == 200
    assert wait_for(lambda: len(heard["control"]) == 5, 5)
    assert [c.action for c in heard["control"]] == ["start", "pause", "resume", "stop", "set_method"]
    assert heard["control"][-1].method == "handpose"
    assert heard["command"] == []

    r = client.post("/api/control", json={"action": "estop"}, headers=AUTH)
    assert r.status_code == 200
    check(app, "/api/control", "post", r)
    assert wait_for(lambda: len(heard["command"]) == 1 and len(heard["control"]) == 6, 5)
    cmd = heard["command"][0]
    assert cmd.kind == "stop" and cmd.estop and not cmd.reset
    assert cmd.command_id == r.json()["robot_command"]["command_id"]
    assert heard["control"][-1].action == "estop"

    r = client.post("/api/control", json={"action": "reset"}, headers=AUTH)
    assert r.status_code == 200
    assert wait_for(lambda: len(heard["command"]) == 2, 5)
    assert heard["command"][1].kind == "stop" and heard["command"][1].reset and not heard["command"][1].estop


def test_the_estop_needs_no_token_and_only_stops(panel):
    client, _, _, heard, app = panel
    r = client.post("/api/estop")  # no Authorization header at all
    assert r.status_code == 200, r.text
    check(app, "/api/estop", "post", r)
    assert wait_for(lambda: len(heard["command"]) == 1 and len(heard["control"]) == 1, 5)
    cmd = heard["command"][0]
    assert cmd.kind == "stop" and cmd.estop and not cmd.reset
    assert heard["control"][-1].action == "estop"
    # clearing the latch still needs the token, through /api/control only
    r = client.post("/api/control", json={"action": "reset"})
    assert r.status_code == 401
    assert client.post("/api/estop", json={"action": "reset"}).json()["control"]["action"] == "estop"  # a body changes nothing
    assert not any(c.reset for c in heard["command"])


def test_config_get_put(panel):
    client, store, _, _, app = panel
    r = client.get("/api/config")
    assert r.status_code == 200
    check(app, "/api/config", "get", r)
    doc = r.json()
    assert doc["applied"] is False and "does not reach the running services" in doc["note"]
    section = next(iter(doc["values"]))
    fields = doc["values"][section]
    name = next(k for k, v in fields.items() if isinstance(v, float))
    other = next(k for k in fields if k != name)

    r = client.put("/api/config", json={section: {name: fields[name] * 0.5}}, headers=AUTH)
    assert r.status_code == 200, r.text
    check(app, "/api/config", "put", r)
    assert r.json()["values"][section][name] == pytest.approx(fields[name] * 0.5)
    assert r.json()["values"][section][other] == fields[other], "a field left out changed"
    assert client.get("/api/config").json()["values"][section][name] == pytest.approx(fields[name] * 0.5)

    for bad, word in (({section: {name: -1e9}}, name), ({section: {"no_such_knob": 1}}, "no_such_knob"),
                      ({"no_such_section": {}}, "no_such_section"), ({section: {name: "fast"}}, name)):
        r = client.put("/api/config", json=bad, headers=AUTH)
        assert r.status_code == 422, (bad, r.text)
        assert word in r.text
    assert client.get("/api/config").json()["values"][section][name] == pytest.approx(fields[name] * 0.5)


def _estimate(stamp, label="pinch-side", side="right"):
    p = [0.01] * len(GRASP_CLASSES)
    p[GRASP_CLASSES.index(label)] = 1 - 0.01 * (len(p) - 1)
    return GraspEstimate(stamp_ns=stamp, source_stamp_ns=stamp, side=side, status="ok", label=label, probabilities=p,
                         entropy=0.2, hand_has_obj=True, hand_position=(0.5, 0.0, 0.3), hand_pose=Pose(), n_points=400, latency_ms=5.0)


def test_status_holds_what_the_bus_said(panel):
    client, store, probe, _, app = panel
    t0 = time.time_ns()
    store.on_grasp(_estimate(t0))
    store.on_grasp(GraspEstimate(stamp_ns=t0, source_stamp_ns=t0, side="left", status="no_hand", reason="no body"))
    for i, op in enumerate(["idle", "idle", "approach", "approach", "grasp", "idle"]):
        store.on_tasker(TaskerState(stamp_ns=t0 + i * 100_000_000, tick=i, operator=op, trial_id="trial-1",
                                    logical_state={"has_obj": False, "hand_visible": True}))
    store.on_robot(RobotState(stamp_ns=t0, q=(0, -0.78, 0, -2.35, 0, 1.57, 0.78), gripper_width=0.08, mode="executing"))
    probe.publish(topics.STATUS, ServiceStatus(stamp_ns=t0, cell=probe.cell, service="camera_replay", pid=1, uptime_s=1.0,
                                               state="playing", detail={"frame": 3, "frames": 30}), service="camera_replay")
    assert wait_for(lambda: client.get("/api/status").json()["feed"]["state"] == "playing", 5)
    r = client.get("/api/status")
    check(app, "/api/status", "get", r)
    s = r.json()
    assert s["grasp"]["by_side"]["right"]["label"] == "pinch-side"
    assert s["grasp"]["latest"]["side"] == "left" and s["grasp"]["latest"]["status"] == "no_hand"
    assert s["grasp"]["classes"] == list(GRASP_CLASSES)
    assert [c["operator"] for c in s["timeline"]] == ["idle", "approach", "grasp", "idle"]
    assert s["tasker"]["operator"] == "idle" and s["tasker"]["logical_state"]["hand_visible"] is True
    assert s["trial"]["trial_id"] == "trial-1" and s["trial"]["elapsed_s"] == pytest.approx(0.5)
    assert s["robot"]["mode"] == "executing"
    assert s["feed"]["detail"] == {"frame": 3, "frames": 30}
    assert {h["service"] for h in s["services"]} >= set(topics.SERVICES)
    assert [c["name"] for c in s["class_colors"]] == list(GRASP_CLASSES)


def _trial(i, method, outcome="success", cell="cell0", **kw):
    return TrialRecord(stamp_ns=i, cell=cell, trial_id=f"trial-run1-{i}", method=method, outcome=outcome, **kw)


def _announce(store, *ids):
    """What the tasker does while a trial runs: name it in its TaskerState."""
    for tid in ids:
        store.on_tasker(TaskerState(stamp_ns=1, cell=store.settings.cell, tick=1, operator="approach", trial_id=tid))


def test_trials_and_table(panel, cell):
    client, store, _, _, app = panel
    _announce(store, *(f"trial-run1-{i}" for i in (1, 2, 3)))
    assert store.on_trial(_trial(1, "ours", cell=cell, plans_followed=2, plans_reached=1, grasp_attempts=1, grasp_successes=1,
                                 action_execution_s=10.0, total_execution_s=14.0, trial_duration_s=15.0)) is None
    assert store.on_trial(_trial(2, "ours", "hand_contact", cell=cell, plans_followed=2, plans_reached=2, grasp_attempts=2,
                                 grasp_successes=1, action_execution_s=12.0, total_execution_s=18.0, trial_duration_s=19.0,
                                 hand_contacts=1, contacts_measured=True)) is None
    assert store.on_trial(_trial(3, "simple", "timeout", cell=cell, planning_success_rate=0.5)) is None
    # re-sent with other figures: the first record of an id wins (it used to replace), counted
    assert store.on_trial(_trial(3, "simple", "timeout", cell=cell, planning_success_rate=0.25)) == "conflict"
    r = client.get("/api/trials")
    assert r.status_code == 200
    check(app, "/api/trials", "get", r)
    t = r.json()
    assert [x["trial_id"] for x in t["trials"]] == ["trial-run1-1", "trial-run1-2", "trial-run1-3"]
    assert t["refused"] == {"conflict": 1} and t["persisted"] is False
    rows = {row["method"]: row for row in t["table"]}
    assert list(rows) == ["ours", "simple", "handpose"]
    ours = rows["ours"]
    assert ours["trials"] == 2 and ours["successes"] == 1 and ours["hand_contacts"] == 1
    assert ours["planning_success_rate"] == pytest.approx(3 / 4)
    assert ours["grasp_success_rate"] == pytest.approx(2 / 3)
    assert ours["action_execution_s"] == pytest.approx(11.0) and ours["total_execution_s"] == pytest.approx(16.0)
    assert ours["outcomes"]["hand_contact"] == 1
    assert rows["simple"]["planning_success_rate"] == pytest.approx(0.5) and rows["simple"]["grasp_success_rate"] is None
    assert rows["handpose"]["trials"] == 0 and rows["handpose"]["total_execution_s"] is None


def test_aggregate_is_pure():
    assert [r.trials for r in aggregate([])] == [0, 0, 0]


def test_openapi_document_is_complete(panel):
    _, _, _, _, app = panel
    doc = app.openapi()
    ops = {(p, m) for p, item in doc["paths"].items() for m in item}
    assert ops == {("/healthz", "get"), ("/readyz", "get"), ("/api/status", "get"), ("/api/trials", "get"),
                   ("/api/events", "get"), ("/api/control", "post"), ("/api/estop", "post"), ("/api/config", "get"),
                   ("/api/config", "put")}
    assert "security" not in doc["paths"]["/api/estop"]["post"]  # the E-STOP needs no token
    for path, item in doc["paths"].items():
        for method, op in item.items():
            assert op.get("summary"), (path, method)
            assert "200" in op["responses"]
    for path, method in (("/api/control", "post"), ("/api/config", "put")):
        op = doc["paths"][path][method]
        assert op["security"] == [{"HTTPBearer": []}]
        assert "401" in op["responses"] and "422" in op["responses"]
        assert op["requestBody"]["content"]["application/json"]["examples"]
    assert doc["paths"]["/api/status"]["get"]["responses"]["200"]["content"]["application/json"]["example"]
    assert doc["paths"]["/api/trials"]["get"]["responses"]["200"]["content"]["application/json"]["example"]
    assert "text/event-stream" in doc["paths"]["/api/events"]["get"]["responses"]["200"]["content"]
    names = set(doc["components"]["schemas"])
    assert {"GraspEstimate", "TaskerState", "RobotState", "ServiceStatus", "TrialRecord", "Control", "RobotCommand"} <= names
    # the examples validate against their own schemas
    for path in ("/api/status", "/api/trials"):
        spec = doc["paths"][path]["get"]["responses"]["200"]["content"]["application/json"]
        jsonschema.validate(spec["example"], {**spec["schema"], "components": doc["components"]}, cls=jsonschema.Draft202012Validator)


def test_page_is_served(panel):
    client, *_ = panel
    r = client.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    for asset in ("/static/app.js", "/static/style.css"):
        assert client.get(asset).status_code == 200
    assert "E-STOP" in r.text and 'id="probs"' in r.text and 'id="timeline"' in r.text


def test_status_shows_no_host_path(panel, tmp_path):
    """The services' heartbeats name files by their absolute paths (the replay's file, the
    classifier's model, a refusal); /api/status shows them relative to the project or by name."""
    client, _, probe, _, app = panel
    project = Path(__file__).resolve().parents[1]
    t0 = time.time_ns()
    home_file = f"{Path.home()}/.cache/handover/feeds/present-on-open-palm-0.mcap"
    probe.publish(topics.STATUS, ServiceStatus(
        stamp_ns=t0, cell=probe.cell, service="camera_replay", pid=1, uptime_s=1.0,
        state=f"refused: {tmp_path}/gone.mcap: no such file", last_error=f"feed: {home_file}.",
        detail={"file": str(project / "data" / "hold-pinch-side.mcap"), "frame": 3}), service="camera_replay")
    probe.publish(topics.STATUS, ServiceStatus(
        stamp_ns=t0, cell=probe.cell, service="classifier", pid=2, uptime_s=1.0, state="running",
        detail={"model": "/opt/elsewhere/models/grasp.onnx", "url": "http://127.0.0.1:8080/", "bus": "tcp/127.0.0.1:7451"}),
        service="classifier")

    def heard():
        s = client.get("/api/status").json()
        return s["feed"]["state"] is not None and any(h["status"] for h in s["services"] if h["service"] == "classifier")

    assert wait_for(heard, 5)
    r = client.get("/api/status")
    assert r.status_code == 200
    check(app, "/api/status", "get", r)
    text = r.text
    for host_path in (str(project), str(tmp_path), str(Path.home()), "/opt/elsewhere", "/.cache"):
        assert host_path not in text, (host_path, text)
    assert not re.search(r'"/|[ (]/[\w.]', text), text  # no string starts a path at the root
    s = r.json()
    assert s["feed"]["detail"]["file"] == "data/hold-pinch-side.mcap"  # inside the project: relative to it
    assert s["feed"]["state"] == "refused: gone.mcap: no such file"  # elsewhere: the file's name
    services = {h["service"]: h["status"] for h in s["services"] if h["status"]}
    assert services["camera_replay"]["last_error"] == "feed: present-on-open-palm-0.mcap."
    assert services["classifier"]["detail"] == {"model": "grasp.onnx", "url": "http://127.0.0.1:8080/", "bus": "tcp/127.0.0.1:7451"}


def _one_shape(r, status: int, *extra: str) -> dict:
    assert r.status_code == status, (status, r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/json"), r.headers
    body = r.json()
    assert isinstance(body, dict) and isinstance(body.get("detail"), str) and body["detail"].strip(), body
    assert set(body) - set(extra) == {"detail"}, body
    if not extra:
        Problem.model_validate(body)
    return body


def test_every_error_has_the_one_shape(panel):
    """Host refusal, 401, 404, 405, 422 (validation and unreadable JSON), 400, 503 and 500: each
    answers {"detail": "<why>"}, the status codes unchanged, and the document says so for 422."""
    client, store, _, _, app = panel
    assert "Host" in _one_shape(client.get("/api/status", headers={"Host": "evil.example"}), 400)["detail"]
    assert _one_shape(client.post("/api/control", json={"action": "pause"}), 401)["detail"] == "missing bearer token"
    _one_shape(client.get("/api/nothing"), 404)
    _one_shape(client.get("/static/nothing.js"), 404)
    r = client.delete("/api/status")
    _one_shape(r, 405)
    assert "GET" in r.headers["allow"]  # the handler keeps the exception's headers
    bad = {
        "unknown action": client.post("/api/control", json={"action": "fly"}, headers=AUTH),
        "missing field": client.post("/api/control", json={"action": "set_method"}, headers=AUTH),
        "not json": client.post("/api/control", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"}),
        "form": client.post("/api/control", data={"action": "pause"}, headers=AUTH),
        "list": client.post("/api/control", json=[1, 2, 3], headers=AUTH),
        "config": client.put("/api/config", json={"no_such_section": {}}, headers=AUTH),
    }
    for what, r in bad.items():
        body = _one_shape(r, 422)
        assert ":" in body["detail"], (what, body)  # where, then why
    assert "json" in bad["not json"].json()["detail"].lower()
    assert "body.set_method.method" in bad["missing field"].json()["detail"]
    for path, method in (("/api/control", "post"), ("/api/config", "put")):
        check(app, path, method, bad["unknown action" if method == "post" else "config"])
    assert "HTTPValidationError" not in json.dumps(app.openapi())
    r = client.post("/api/control", content=b"\xff\xfe\x00garbage", headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code in (400, 422)  # not UTF-8: FastAPI's 400, or the decoder's 422
    _one_shape(r, r.status_code)

    ready = _one_shape(client.get("/readyz"), 503, "ready", "bus", "required", "alive", "missing")
    assert "robot_sim" in ready["detail"] and ready["missing"] == ["robot_sim"]
    check(app, "/readyz", "get", client.get("/readyz"))

    def broken():
        raise RuntimeError("a bug")

    store.status = broken
    with TestClient(app, base_url=BASE, raise_server_exceptions=False) as quiet:
        assert _one_shape(quiet.get("/api/status"), 500)["detail"] == "internal error: RuntimeError"


def test_the_page_has_an_icon(panel):
    client, *_ = panel
    page = client.get("/")
    assert '<link rel="icon" href="/static/favicon.svg" type="image/svg+xml">' in page.text
    icon = client.get("/static/favicon.svg")
    assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg+xml")
    assert icon.text.lstrip().startswith("<svg") and "<script" not in icon.text and " on" not in icon.text  # no code
    legacy = client.get("/favicon.ico")
    assert legacy.status_code == 200 and legacy.headers["content-type"].startswith("image/svg+xml")
    assert legacy.content == icon.content
    assert "img-src 'self'" in page.headers["content-security-policy"]  # the policy lets the page show it


def test_the_event_stream_shows_no_host_path_either(panel):
    """/api/events sends the same public document as /api/status (read to its end: the panel's
    shutdown event closes the stream)."""
    import asyncio
    import threading

    import httpx

    client, store, probe, _, app = panel
    model = f"{Path.home()}/models/grasp.onnx"
    probe.publish(topics.STATUS, ServiceStatus(stamp_ns=time.time_ns(), cell=probe.cell, service="classifier", pid=2,
                                               uptime_s=1.0, state="running", detail={"model": model}), service="classifier")
    assert wait_for(lambda: model in store.status().model_dump_json(), 5)  # the store has it; the stream must not show it
    shutdown = threading.Event()
    streaming = create_app(store, app.state.outbox, TOKEN, shutdown=shutdown)
    threading.Timer(0.5, shutdown.set).start()

    async def read() -> str:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=streaming), base_url=BASE) as c:
            return (await c.get("/api/events", timeout=10)).text

    text = asyncio.run(read())
    assert re.match(r"retry: \d+\n\nid: [^\n]+\nevent: status\ndata: \{", text), text[:200]  # the full document first
    assert model not in text and str(Path.home()) not in text and '"model":"grasp.onnx"' in text


def _sse(text: str) -> list[dict[str, str]]:
    """A server-sent event stream as its events' fields (comments dropped), per the HTML spec."""
    events = []
    for block in text.split("\n\n"):
        fields = {}
        for line in block.split("\n"):
            if not line or line.startswith(":"):
                continue
            name, _, value = line.partition(":")
            fields[name] = value.removeprefix(" ")
        if fields:
            events.append(fields)
    return events


def _no_nulls(doc):
    """What a merge patch can carry of ``doc``: members that are null are absent (arrays are values
    in RFC 7386, sent whole, nulls inside them included)."""
    if isinstance(doc, dict):
        return {k: _no_nulls(v) for k, v in doc.items() if v is not None}
    return doc


def _stream(store, app, seconds: float, headers: dict | None = None) -> tuple[str, float]:
    """Read /api/events for ``seconds`` (the panel's shutdown event ends it), and how long it took."""
    import asyncio
    import threading

    import httpx

    shutdown = threading.Event()
    streaming = create_app(store, app.state.outbox, TOKEN, shutdown=shutdown)
    threading.Timer(seconds, shutdown.set).start()

    async def read() -> str:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=streaming), base_url=BASE) as c:
            return (await c.get("/api/events", headers=headers or {}, timeout=seconds + 10)).text

    t0 = time.monotonic()
    text = asyncio.run(read())
    return text, time.monotonic() - t0


def test_merge_patch_round_trips_real_status_documents(panel):
    from handover.services.panel.routers.state import public

    _, store, *_ = panel
    before = public(store.status())
    t0 = time.time_ns()
    store.on_grasp(_estimate(t0))
    store.on_tasker(TaskerState(stamp_ns=t0, tick=3, operator="approach", trial_id="trial-1", logical_state={"has_obj": False}))
    store.on_robot(RobotState(stamp_ns=t0, q=(0, -0.78, 0, -2.35, 0, 1.57, 0.78), gripper_width=0.08, mode="executing"))
    after = public(store.status())
    for a, b in ((before, after), (after, before), (after, after)):
        patch = merge_patch.diff(a, b)
        assert merge_patch.apply(_no_nulls(a), patch) == _no_nulls(b)  # RFC 7386 section 2's apply
    assert merge_patch.diff(after, after) == {}
    patch = merge_patch.diff(before, after)
    assert "class_colors" not in patch and "cell" not in patch  # what stood still is not sent
    assert merge_patch.diff({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}}) == {"a": {"c": 3}}  # members, not the whole part
    assert merge_patch.diff({"a": 1, "b": 2}, {"a": 1}) == {"b": None}  # a member gone: null removes it
    assert merge_patch.diff({"a": 1}, {"a": 1.0}) == {"a": 1.0}  # 1 and 1.0 are different JSON


def test_the_event_stream_sends_retry_ids_and_deltas_and_a_snapshot_on_reconnect(panel):
    """``retry:`` once, an ``id:`` on every event, the full status first, then merge patches that
    rebuild the store's document; a reconnect with ``Last-Event-ID`` gets a full snapshot again
    (but not the trials it already has). And the bytes: far fewer than a full document a time."""
    import threading

    client, store, probe, _, app = panel
    store.on_grasp(_estimate(time.time_ns()))
    store.on_tasker(TaskerState(stamp_ns=time.time_ns(), tick=1, operator="approach", trial_id="trial-1",
                                logical_state={"has_obj": False, "hand_visible": True}))
    probe.publish(topics.STATUS, ServiceStatus(stamp_ns=time.time_ns(), cell=probe.cell, service="camera_replay", pid=1,
                                               uptime_s=1.0, state="playing", detail={"frame": 3, "frames": 30}),
                  service="camera_replay")
    assert wait_for(lambda: store.status().feed.state == "playing", 5)
    moving = threading.Event()

    def robot_moves():  # what changes five times a second and more on a running cell: the arm
        i = 0
        while not moving.wait(0.02):
            i += 1
            store.on_robot(RobotState(stamp_ns=time.time_ns(), q=(0.001 * i, -0.78, 0, -2.35, 0, 1.57, 0.78),
                                      gripper_width=0.08, mode="executing", trajectory_id="t-1", trajectory_progress=i / 100))

    mover = threading.Thread(target=robot_moves, daemon=True)
    mover.start()
    threading.Timer(1.5, moving.set).start()  # then it stands still, and the stream's last state must be the store's
    text, took = _stream(store, app, 2.2)
    mover.join(2)
    events = _sse(text)
    assert text.startswith("retry: ") and events[0].keys() == {"retry"} and int(events[0]["retry"]) > 0, text[:200]
    assert sum("retry" in e for e in events) == 1  # once
    rest = events[1:]
    assert all(e.keys() == {"id", "event", "data"} for e in rest), rest[:3]
    assert len({e["id"] for e in rest}) == len(rest), "one id per event"
    kinds = [e["event"] for e in rest]
    assert kinds[:2] == ["status", "trials"] and set(kinds[2:]) == {"status-patch"} and len(kinds) >= 6, kinds

    full = json.loads(rest[0]["data"])
    schema = app.openapi()["paths"]["/api/status"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    jsonschema.validate(full, {**schema, "components": app.openapi()["components"]}, cls=jsonschema.Draft202012Validator)
    doc, sizes_full, versions = _no_nulls(full), [], [full["version"]]
    for e in rest[2:]:
        patch = json.loads(e["data"])
        assert patch and "class_colors" not in patch and "cell" not in patch, patch  # only what changed
        doc = merge_patch.apply(doc, patch)
        versions.append(doc["version"])
        sizes_full.append(len(json.dumps(_no_nulls(doc), separators=(",", ":"))))
        assert e["id"].split(".")[1] == str(doc["version"]), (e["id"], doc["version"])  # the id names the state it leaves
    assert versions == sorted(versions) and len(set(versions)) == len(versions)
    now = _no_nulls(json.loads(client.get("/api/status").text))
    assert doc["version"] == now["version"] == store.version  # the last patch left the page at the store's state
    for part in ("robot", "tasker", "grasp", "feed", "timeline", "trial", "telemetry", "class_colors"):
        assert doc.get(part) == now.get(part), part
    assert [{k: v for k, v in h.items() if k != "heard_s_ago"} for h in doc["services"]] == \
           [{k: v for k, v in h.items() if k != "heard_s_ago"} for h in now["services"]]

    # the bytes: what a full document per update would have cost against what went
    patches = sum(len(e["data"]) for e in rest[2:])
    snapshot_bytes = sum(sizes_full)
    print(f"\nSSE over {took:.1f} s: {len(rest) - 2} updates, {len(text) / took:.0f} B/s sent; "
          f"a full document each time: {(snapshot_bytes + len(rest[0]['data'])) / took:.0f} B/s")
    assert patches < 0.5 * snapshot_bytes, (patches, snapshot_bytes)  # here ~0.3: the services list comes whole (heard_s_ago)

    # a reconnect: EventSource sends the last id back; a full snapshot again, the trials it has are not resent
    again = _sse(_stream(store, app, 0.5, headers={"Last-Event-ID": rest[-1]["id"]})[0])
    assert again[0].keys() == {"retry"} and [e["event"] for e in again[1:]][:1] == ["status"], again[:3]
    assert "trials" not in [e["event"] for e in again[1:]]
    assert _no_nulls(json.loads(again[1]["data"]))["version"] == store.version
    # another process's id, or garbage: everything again
    for stale in ("00000000.5.0", "garbage", ""):
        kinds = [e.get("event") for e in _sse(_stream(store, app, 0.4, headers={"Last-Event-ID": stale})[0])[1:]]
        assert kinds[:2] == ["status", "trials"], (stale, kinds)
