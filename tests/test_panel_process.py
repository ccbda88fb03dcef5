"""The panel as a real process: live updates over SSE from a real feed, survival of bad input on
HTTP and on the bus, a clean stop with a stream open, and the estop latency benchmark."""

from __future__ import annotations

import json
import signal
import threading
import time

import httpx
import pytest

from handover.services.classifier.model import DEFAULT_MODEL
from handover.services.panel import merge_patch
from handover.services.panel.bench import estop_latency
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from tests.conftest import free_port, loopback_settings, start_service

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"
TOKEN = "process-token"


def read_events(url: str, n: int, timeout: float) -> list[tuple[str, dict]]:
    """The first ``n`` events of the stream at ``url``; a ``status-patch`` (RFC 7386 merge patch)
    is applied to the last status and returned as the ``status`` document it makes."""
    out: list[tuple[str, dict]] = []
    with httpx.Client(timeout=timeout) as client, client.stream("GET", url) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        event, shown = None, None
        deadline = time.monotonic() + timeout
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                data = json.loads(line[6:])
                if event == "status-patch":
                    assert shown is not None, "a patch before the full status"
                    event, data = "status", merge_patch.apply(shown, data)
                if event == "status":
                    shown = data
                out.append((event, data))
                if len(out) >= n:
                    break
            if time.monotonic() > deadline:
                break
    return out


@pytest.fixture
def system(cell):
    p_panel, p_rep, http_port = free_port(), free_port(), free_port()
    panel = start_service("panel", cell, p_panel, [p_rep], HANDOVER_PANEL__PORT=str(http_port), HANDOVER_PANEL__TOKEN=TOKEN,
                  HANDOVER_PANEL__REQUIRED='["camera_replay"]', HANDOVER_PANEL__EVENTS_PERIOD_S="0.1")
    replay = start_service("camera_replay", cell, p_rep, [p_panel], HANDOVER_REPLAY__FILE=str(FEED), HANDOVER_REPLAY__LOOP="true",
                   HANDOVER_REPLAY__START_DELAY_S="0.5")
    base = f"http://127.0.0.1:{http_port}"

    def ready():
        try:
            return httpx.get(base + "/readyz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        assert wait_for(ready, 45, 0.2), "panel never ready"
        yield base, panel, replay, p_panel, p_rep
    finally:
        for p in (replay, panel):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=10)


def test_live_status_over_sse(system):
    base, *_ = system
    events = read_events(base + "/api/events", 8, 20)
    status = [d for e, d in events if e == "status"]
    assert [e for e, _ in events].count("trials") == 1  # once at connect, then only when a trial ends
    assert len(status) >= 5
    versions = [s["version"] for s in status]
    assert versions == sorted(versions) and len(set(versions)) == len(versions), versions
    assert wait_for(lambda: httpx.get(base + "/api/status").json()["feed"]["state"] == "playing", 10)
    frames = set()
    for _, s in read_events(base + "/api/events", 10, 20):
        if s.get("feed", {}).get("detail"):
            frames.add(s["feed"]["detail"].get("frame"))
    assert len(frames) >= 2, f"the feed's position did not move in the stream: {frames}"


def test_bad_input_does_not_kill_the_panel(system, cell):
    base, panel, _, p_panel, _ = system
    with httpx.Client(base_url=base, timeout=5) as c:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert c.post("/api/control", content=b"\xff\xfe\x00garbage", headers={**auth, "Content-Type": "application/json"}).status_code in (400, 422)
        assert c.post("/api/control", json=[1, 2, 3], headers=auth).status_code == 422
        assert c.post("/api/control", json={"action": "estop" * 1000}, headers=auth).status_code == 422
        assert c.put("/api/config", content=b"{" * 100_000, headers={**auth, "Content-Type": "application/json"}).status_code == 422
        assert c.post("/api/control", data={"action": "pause"}, headers=auth).status_code == 422  # form, not JSON
        assert c.get("/api/nothing").status_code == 404
        assert c.delete("/api/status").status_code == 405
    bus = Bus(loopback_settings(connect=[p_panel], cell=cell), "test")
    try:
        for topic in (topics.GRASP, topics.TASKER_STATE, topics.ROBOT_STATE, topics.TRIAL, topics.CONTROL):
            bus.put_raw(topic.key(cell), b"\x00not a message")
        beats = []
        bus.subscribe(topics.STATUS, beats.append, service="panel")
        assert wait_for(lambda: beats and sum(beats[-1].decode_errors.values()) >= 5, 10), beats[-1:] or "no heartbeat"
    finally:
        bus.close()
    assert panel.poll() is None
    assert httpx.get(base + "/healthz").json() == {"ok": True}


def test_stops_within_2_s_with_a_stream_open(system):
    base, panel, *_ = system
    stop = threading.Event()

    def hold():
        try:
            with httpx.Client(timeout=10) as c, c.stream("GET", base + "/api/events") as r:
                for _ in r.iter_lines():
                    if stop.is_set():
                        return
        except httpx.HTTPError:
            pass

    t = threading.Thread(target=hold, daemon=True)
    t.start()
    time.sleep(1.0)
    t0 = time.monotonic()
    panel.send_signal(signal.SIGTERM)
    assert panel.wait(timeout=5) == 0
    assert time.monotonic() - t0 < 2.0
    stop.set()


def test_generated_token_is_stored_not_printed(cell, tmp_path):
    port, http_port = free_port(), free_port()
    p = start_service("panel", cell, port, [], capture=True, HANDOVER_PANEL__PORT=str(http_port),
                      HANDOVER_CACHE_DIR=str(tmp_path))
    try:
        line = p.stdout.readline()
        assert line.startswith("panel token "), line
        token_file = tmp_path / "runs" / f"panel-{cell}.token"
        token = token_file.read_text().strip()
        assert len(token) >= 24
        assert token not in line and str(token_file) in line
        assert wait_for(lambda: _get(f"http://127.0.0.1:{http_port}/healthz") == 200, 30, 0.2)
        url = f"http://127.0.0.1:{http_port}/api/control"
        assert httpx.post(url, json={"action": "pause"}).status_code == 401
        assert httpx.post(url, json={"action": "pause"}, headers={"Authorization": f"Bearer {token}"}).status_code == 200
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=5) == 0


def _get(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=1).status_code
    except httpx.HTTPError:
        return None


def test_every_estop_reaches_the_robot_stand_in_and_is_timed():
    """Every estop POSTed reaches the bus as a RobotCommand and latches the stand-in, and the
    bench's figures are consistent. Whether p99 <= 50 ms is `handover panel bench --json`'s to
    say (README), on a quiet machine: a timed assertion here fails on a loaded one."""
    out = estop_latency(40)
    assert out["missed"] == 0, out
    assert out["command"]["n"] == 40 and out["robot"]["n"] == 40, out
    for key in ("command", "robot"):
        s = out[key]
        assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"], out
    assert out["command"]["p50_ms"] <= out["robot"]["p50_ms"], out  # the command goes out before the robot stops
    assert out["ok"] == (out["robot"]["p99_ms"] <= out["target_p99_ms"] == 50.0), out
