"""The panel's trial ledger and its guards, in-process (TestClient) over a real loopback bus where
the bus matters: trials survive a restart over the same SQLite file, the first record of an id
wins, forged floods are refused and counted, a foreign Host is a 400, every response carries the
security headers, reads need the token beyond loopback, and the start-up output never holds the
whole token."""

from __future__ import annotations

import logging
import sqlite3
import stat
import threading

import pytest
from fastapi.testclient import TestClient

from handover.services.panel import service as panel_service
from handover.services.panel.app import create_app
from handover.services.panel.intake import TrialIntake
from handover.services.panel.ledger import TrialLedger, open_ledger, trials_path
from handover.services.panel.outbox import BusOutbox
from handover.services.panel.store import PanelStore
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.health import HealthMonitor
from handover.shared.messages import TaskerState, TrialRecord
from handover.shared.runtime import ServiceContext
from handover.shared.settings import PanelSettings, Settings
from tests.conftest import free_port, loopback_settings

TOKEN = "ledger-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1:8080"
SECURITY = {"x-content-type-options": "nosniff", "x-frame-options": "DENY", "referrer-policy": "no-referrer"}


def record(cell: str, n: int, method: str = "ours", run: str = "m1abc", **kw) -> TrialRecord:
    """A record as the tasker builds it (services/tasker/trial.py)."""
    figures = dict(outcome="success", plans_followed=2, plans_reached=1, planning_success_rate=0.5, grasp_attempts=1,
                   grasp_successes=1, grasp_success_rate=1.0, action_execution_s=8.0, total_execution_s=11.0,
                   trial_duration_s=13.0 + n)
    figures.update(kw)
    return TrialRecord(stamp_ns=n, cell=cell, trial_id=f"trial-{run}-{n}", method=method, **figures)


def announce(cell: str, trial_id: str) -> TaskerState:
    return TaskerState(stamp_ns=1, cell=cell, tick=1, operator="approach", trial_id=trial_id)


class Panel:
    """A panel as the shell builds it (wired to the bus by ``service.wire``), and a tasker peer."""

    def __init__(self, settings: Settings, port: int, ledger: TrialLedger | None = None):
        self.bus = Bus(settings, "panel")
        self.health = HealthMonitor(self.bus)
        self.store = PanelStore(settings, self.health, ledger=ledger or open_ledger(settings))
        panel_service.wire(self.bus, self.store)
        self.tasker = Bus(loopback_settings(connect=[port], cell=settings.cell), "tasker")
        self.app = create_app(self.store, BusOutbox(self.bus, self.health), TOKEN)
        self.client = TestClient(self.app, base_url=BASE)

    def trials(self) -> dict:
        r = self.client.get("/api/trials")
        assert r.status_code == 200, r.text
        return r.json()

    def close(self) -> None:
        self.client.close()
        self.tasker.close()
        self.bus.close()
        self.store.ledger.close()


@pytest.fixture
def settings_for(tmp_path, cell):
    def make(**panel) -> tuple[Settings, int]:
        port = free_port()
        panel.setdefault("trials_db", tmp_path / "data" / "runs" / "panel.sqlite3")
        return loopback_settings(listen=port, cell=cell, cache_dir=tmp_path / "cache", panel=PanelSettings(**panel)), port
    return make


def send_trials(p: Panel, cell: str, ns) -> None:
    """As the tasker does: its states name each trial while it runs (ten times a second, for
    seconds), then the record goes out when it ends."""
    for n in ns:
        tid = f"trial-m1abc-{n}"
        assert wait_for(lambda: p.tasker.publish(topics.TASKER_STATE, announce(cell, tid)) or p.store.announced(tid), 10, 0.1)
        p.tasker.publish(topics.TRIAL, record(cell, n, method=("ours", "simple", "handpose")[n % 3]))


# -- persistence ------------------------------------------------------------------------------


def test_a_restarted_panel_shows_the_same_trials_and_table(settings_for, cell):
    settings, port = settings_for()
    db = settings.panel.trials_db
    assert not db.exists()
    p = Panel(settings, port)
    try:
        assert db.exists(), "the SQLite file (and its folder) is created on first use"
        send_trials(p, cell, range(1, 6))
        assert wait_for(lambda: len(p.trials()["trials"]) == 5, 10), p.trials()
        before = p.trials()
        assert before["persisted"] is True and before["refused"] == {}
    finally:
        p.close()

    settings, port = settings_for()  # a new process (new bus endpoint) over the same file
    assert settings.panel.trials_db == db
    q = Panel(settings, port)
    try:
        after = q.trials()
        assert after["trials"] == before["trials"]
        assert after["table"] == before["table"]
        assert [t["trial_id"] for t in after["trials"]] == [f"trial-m1abc-{n}" for n in range(1, 6)]
        # the first record of an id wins, across the restart too: a different one is refused and counted
        q.store.on_tasker(announce(cell, "trial-m1abc-2"))
        assert q.store.on_trial(record(cell, 2, outcome="timeout")) == "conflict"
        assert q.store.on_trial(record(cell, 2, method="handpose")) == "duplicate"  # what was sent before, again
        assert q.trials()["trials"] == before["trials"] and q.trials()["refused"] == {"conflict": 1, "duplicate": 1}
    finally:
        q.close()
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT COUNT(*) FROM trials").fetchone()[0] == 5


def test_the_default_file_is_under_the_runs_folder(tmp_path):
    s = Settings(cell="c7", cache_dir=tmp_path)
    assert trials_path(s) == tmp_path / "runs" / "panel-c7.sqlite3"
    ledger = open_ledger(s)
    try:
        assert ledger.persistent and ledger.problem is None and (tmp_path / "runs" / "panel-c7.sqlite3").exists()
    finally:
        ledger.close()


def test_an_unusable_file_leaves_the_panel_up_in_memory_and_says_why(tmp_path, caplog):
    bad = tmp_path / "not-a-db.sqlite3"
    bad.write_bytes(b"this is no SQLite file at all, just text" * 10)
    with caplog.at_level(logging.ERROR, logger="handover.panel"):
        ledger = open_ledger(Settings(panel=PanelSettings(trials_db=bad)))
    assert not ledger.persistent and str(bad) in ledger.problem
    assert "will not survive a restart" in caplog.text
    assert bad.read_bytes().startswith(b"this is no SQLite"), "the unusable file was changed"
    assert ledger.add(record("cell0", 1), 0) == "stored"


def test_a_row_that_no_longer_validates_is_reported_and_kept(tmp_path, caplog):
    path = tmp_path / "t.sqlite3"
    TrialLedger(path).add(record("cell0", 1), 0)
    with sqlite3.connect(path) as con:
        con.execute("INSERT INTO trials (trial_id, method, outcome, stamp_ns, received_ns, record) VALUES ('x', 'ours', 'success', 0, 0, '{\"bad\": 1}')")
    ledger = TrialLedger(path)
    records, problems = ledger.load()
    assert [t.trial_id for t in records] == ["trial-m1abc-1"]
    assert len(problems) == 1 and "'x'" in problems[0]
    with caplog.at_level(logging.WARNING, logger="handover.panel"):
        store = PanelStore(Settings(), HealthStub(), ledger=ledger)
    assert store.unreadable == 1 and "skipped" in caplog.text and ledger.count() == 2


class HealthStub:
    def snapshot(self, expected=()):
        return []

    def alive(self):
        return set()


# -- what is accepted -------------------------------------------------------------------------


def test_a_forged_flood_on_the_bus_is_refused_counted_and_displaces_nothing(settings_for, cell):
    settings, port = settings_for()
    p = Panel(settings, port)
    forger = Bus(loopback_settings(connect=[port], cell=cell), "intruder")
    try:
        send_trials(p, cell, range(1, 4))
        assert wait_for(lambda: len(p.trials()["trials"]) == 3, 10)
        real = p.trials()
        # 1,100 well-formed records that no TaskerState ever announced, and forged versions of the real ids
        for n in range(1000, 2100):
            forger.publish(topics.TRIAL, record(cell, n, run="zz9"))
        for n in range(1, 4):
            forger.publish(topics.TRIAL, record(cell, n, outcome="object_drop"))
        assert wait_for(lambda: sum(p.trials()["refused"].values()) == 1103, 20), p.trials()["refused"]
        after = p.trials()
        assert after["refused"] == {"unannounced": 1100, "conflict": 3}
        assert after["trials"] == real["trials"] and after["table"] == real["table"]
    finally:
        forger.close()
        p.close()


def test_an_imitated_tasker_is_capped_per_second_and_in_total(tmp_path, cell, caplog):
    now = [100.0]
    settings = Settings(cell=cell, panel=PanelSettings(trials_burst=10, trials_rate_hz=1.0, trials_kept=20))
    store = PanelStore(settings, HealthStub(), ledger=TrialLedger(tmp_path / "t.sqlite3"),
                       intake=TrialIntake(settings.panel, cell, clock=lambda: now[0]))
    for n in range(1, 4):  # three real trials first
        store.on_tasker(announce(cell, f"trial-m1abc-{n}"))
        assert store.on_trial(record(cell, n)) is None
    real = [t.trial_id for t in store.trials().trials]

    def flood(ns):
        out = []
        for n in ns:
            store.on_tasker(announce(cell, f"trial-zz9-{n}"))  # the forger announces too
            out.append(store.on_trial(record(cell, n, run="zz9")))
        return out

    with caplog.at_level(logging.WARNING, logger="handover.panel"):
        first = flood(range(1, 1101))
    assert first.count(None) == 7 and first.count("rate") == 1093  # the burst of 10 had 3 real ones in it
    assert caplog.text.count("refused (rate)") == 1, "each reason is logged once, then counted"
    now[0] += 5.0
    second = flood(range(2000, 2100))
    assert second.count(None) == 5 and second.count("rate") == 95
    now[0] += 100.0
    third = flood(range(3000, 3100))
    assert third.count(None) == 5 and third.count("full") == 95, "a full ledger refuses; it never evicts"
    t = store.trials()
    assert len(t.trials) == 20 and [x.trial_id for x in t.trials][:3] == real
    assert t.refused == {"rate": 1093 + 95, "full": 95}
    assert store.ledger.count() == 20


@pytest.mark.parametrize("change, reason, words", [
    (dict(cell="othercell"), "cell", "cell"),
    (dict(trial_id="t1"), "invalid", "trial_id"),
    (dict(trial_id="trial-run-1; DROP TABLE trials"), "invalid", "trial_id"),
    (dict(plans_reached=3), "invalid", "plans_reached"),
    (dict(grasp_successes=2), "invalid", "grasp_successes"),
    (dict(planning_success_rate=0.9), "invalid", "planning_success_rate"),
    (dict(action_execution_s=50.0), "invalid", "action_execution_s"),
    (dict(trial_duration_s=1e7, total_execution_s=1e7, action_execution_s=1.0), "invalid", "beyond a day"),
    (dict(hand_contacts=2), "invalid", "contacts_measured"),
    (dict(scenario="x" * 5000), "invalid", "scenario"),
])
def test_records_that_are_no_taskers_are_refused_with_a_reason(cell, change, reason, words, caplog):
    store = PanelStore(Settings(cell=cell), HealthStub())
    t = record(cell, 1).model_copy(update=change)
    store.on_tasker(announce(cell, t.trial_id))
    with caplog.at_level(logging.WARNING, logger="handover.panel"):
        assert store.on_trial(t) == reason
    assert words in caplog.text and store.trials().trials == [] and store.trials().refused == {reason: 1}
    store.on_tasker(announce(cell, "trial-m1abc-1"))
    assert store.on_trial(record(cell, 1)) is None, "a good record after a bad one is taken"


def test_a_failed_write_keeps_the_record_in_the_table_and_counts_it(tmp_path, cell):
    ledger = TrialLedger(tmp_path / "t.sqlite3")
    store = PanelStore(Settings(cell=cell), HealthStub(), ledger=ledger)
    ledger.close()  # the disk went away under the panel
    store.on_tasker(announce(cell, "trial-m1abc-1"))
    assert store.on_trial(record(cell, 1)) is None
    t = store.trials()
    assert [x.trial_id for x in t.trials] == ["trial-m1abc-1"] and t.refused == {"unsaved": 1}


# -- the HTTP guards --------------------------------------------------------------------------


class Sent:
    """An outbox that keeps what the routes would publish."""

    def __init__(self):
        self.sent = []

    def control(self, msg):
        self.sent.append(msg)

    def robot(self, msg):
        self.sent.append(msg)

    def up(self):
        return True


def client_for(base: str = BASE, **panel) -> tuple[TestClient, Sent]:
    out = Sent()
    panel.setdefault("required", [])  # /readyz is 200 with nothing required
    app = create_app(PanelStore(Settings(panel=PanelSettings(**panel)), HealthStub()), out, TOKEN)
    return TestClient(app, base_url=base), out


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8080", "127.0.0.1.evil.example", "0.0.0.0:8080", "testserver"])
def test_a_foreign_host_is_a_400_with_the_reason(host):
    client, out = client_for()
    for method, path in (("get", "/api/status"), ("get", "/"), ("post", "/api/estop"), ("get", "/healthz")):
        r = client.request(method, path, headers={"host": host})
        assert r.status_code == 400, (host, path, r.text)
        assert host in r.json()["detail"] and "panel.allowed_hosts" in r.json()["detail"]
        assert all(r.headers[k] == v for k, v in SECURITY.items())
    assert out.sent == []


@pytest.mark.parametrize("host, panel", [
    ("localhost:8080", {}), ("127.0.0.1", {}), ("[::1]:8080", {}), ("LOCALHOST.", {}),
    ("panel.lan:8080", {"host": "panel.lan"}), ("ops.example", {"allowed_hosts": ["ops.example"]}),
])
def test_allowed_hosts_are_answered(host, panel):
    client, _ = client_for(**panel)
    assert client.get("/healthz", headers={"host": host}).status_code == 200


def test_a_wildcard_bind_adds_no_host():
    client, _ = client_for(host="0.0.0.0")
    assert client.get("/healthz", headers={"host": "0.0.0.0:8080"}).status_code == 400
    assert client.get("/healthz", headers={"host": "localhost:8080"}).status_code == 200


def test_every_response_carries_the_security_headers():
    client, _ = client_for()
    responses = [client.get("/"), client.get("/static/app.js"), client.get("/api/status"), client.get("/api/trials"),
                 client.post("/api/control", json={"action": "pause"}), client.get("/api/nothing"), client.post("/api/estop"),
                 client.get("/openapi.json"), client.get("/docs")]
    assert [r.status_code for r in responses] == [200, 200, 200, 200, 401, 404, 200, 200, 200]
    for r in responses:
        assert all(r.headers.get(k) == v for k, v in SECURITY.items()), (r.request.url, r.headers)
        csp = r.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in csp and "default-src 'none'" in csp
    page = responses[0].headers["content-security-policy"]
    assert "script-src 'self';" in page and "unsafe-inline" not in page
    assert "cdn.jsdelivr.net" not in responses[-1].headers["content-security-policy"]  # /docs is served offline


def test_reads_need_the_token_beyond_loopback():
    client, out = client_for(host="0.0.0.0")
    for path in ("/api/status", "/api/trials", "/api/config", "/api/events"):
        r = client.get(path)
        assert r.status_code == 401, (path, r.text)
        assert "token" in r.json()["detail"]
        assert client.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.get("/api/status", headers=AUTH).status_code == 200
    client.cookies.set("handover_token", TOKEN)  # what the page sets for its event stream
    assert client.get("/api/trials").status_code == 200
    assert client.post("/api/control", json={"action": "pause"}).status_code == 401, "the cookie never steers"
    client.cookies.clear()
    client.cookies.set("handover_token", "wrong")
    assert client.get("/api/status").status_code == 401
    client.cookies.clear()
    # the probes, the page and the E-STOP stay open
    assert [client.get(p).status_code for p in ("/healthz", "/readyz", "/", "/static/app.js")] == [200, 200, 200, 200]
    assert client.post("/api/estop").status_code == 200 and out.sent[0].estop


def test_reads_stay_open_on_loopback():
    client, _ = client_for(host="127.0.0.1")
    assert client.get("/api/status").status_code == 200


# -- start-up output ----------------------------------------------------------------------------


@pytest.mark.parametrize("configured", [None, "configured-token-abcdefghijklmnop"])
def test_the_start_up_output_never_holds_the_whole_token(tmp_path, cell, capsys, caplog, monkeypatch, configured):
    apps = []
    real_create = panel_service.create_app
    monkeypatch.setattr(panel_service, "create_app", lambda *a, **kw: apps.append(real_create(*a, **kw)) or apps[-1])
    settings = loopback_settings(listen=free_port(), cell=cell, cache_dir=tmp_path,
                                 panel=PanelSettings(port=free_port(), token=configured))
    bus = Bus(settings, "panel")
    try:
        with caplog.at_level(logging.DEBUG):
            panel_service.setup(ServiceContext("panel", settings, bus, threading.Event()))
        captured = capsys.readouterr()
        output = captured.out + captured.err + caplog.text
        token_file = tmp_path / "runs" / f"panel-{cell}.token"
        if configured is None:
            token = token_file.read_text().strip()
            assert len(token) >= 24
            assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
            assert str(token_file) in output and token[:4] in output
        else:
            token = configured
            assert not token_file.exists()
        assert token not in output and token[:12] not in output, output
        client = TestClient(apps[0], base_url=BASE)
        assert client.post("/api/control", json={"action": "pause"}, headers={"Authorization": f"Bearer {token}"}).status_code == 200
    finally:
        bus.close()


def test_the_tasker_backlog_brings_the_records_a_panel_missed_and_only_those(tmp_path, cell):
    """A panel down when a trial ended never heard its record on ``trial`` (put once); the
    tasker's ``tasker/trials`` reply brings it: unannounced to this panel and past the rate, it
    is vouched for, and it still passes every other check. The ones already held are left alone
    (not counted as duplicates)."""
    now = [100.0]
    settings = Settings(cell=cell, panel=PanelSettings(trials_burst=2, trials_rate_hz=0.01))
    store = PanelStore(settings, HealthStub(), ledger=TrialLedger(tmp_path / "t.sqlite3"),
                       intake=TrialIntake(settings.panel, cell, clock=lambda: now[0]))
    store.on_tasker(announce(cell, "trial-m1abc-1"))
    assert store.on_trial(record(cell, 1)) is None
    assert store.on_trial(record(cell, 2)) == "unannounced"  # ended while this panel was away
    backlog = [record(cell, n) for n in range(1, 6)] + [record(cell, 6, plans_reached=3)]  # the last is no tasker's
    assert store.catch_up(backlog) == 4  # 2-5: past the announcement and a burst of 2
    t = store.trials()
    assert [x.trial_id for x in t.trials] == [f"trial-m1abc-{n}" for n in range(1, 6)]
    assert t.refused == {"unannounced": 1, "invalid": 1}
    assert store.catch_up(backlog) == 0 and store.trials().refused == {"unannounced": 1, "invalid": 2}
