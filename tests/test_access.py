"""Access control on the bus (issue 13), over real Zenoh sessions on loopback.

A router built by :mod:`handover.shared.access` (user/password dictionary + the ACL generated
from the topic table) listens on a free port; peers join it in peer mode with multicast off, as
a service, the CLI, or an intruder without (or with someone else's) credentials. Every test of
the router runs twice: over plain tcp, and over TLS (the router's certificate from the generated
CA, which every session, intruders too, verifies it with), where usrpwd and the ACL must hold
just the same. tests/test_bus_tls.py checks what TLS itself adds.
"""

import json
import os
import stat
import time

import pytest
import zenoh
from pydantic import ValidationError

from handover.shared import access, topics
from handover.shared.bus import Bus, BusError, free_port, wait_for
from handover.shared.messages import Control, PlanRequest, PlanResult, RobotCommand, RobotState, ServiceStatus, TaskerState, TrialRecord
from handover.shared.settings import BusSettings, Settings

SETTLE_S = 0.5  # for declarations to reach the router and back


@pytest.fixture(params=["tcp", "tls"])
def router(cell, tmp_path, request):
    """A router for ``cell`` on plain tcp or on TLS; yields (endpoint, credentials, CA or None)."""
    creds = access.ensure_credentials(tmp_path / "bus" / "credentials")
    tls = access.ensure_tls(access.TlsFiles.beside(tmp_path / "bus" / "credentials")) if request.param == "tls" else None
    endpoint = f"{request.param}/127.0.0.1:{free_port()}"
    r = access.Router(cell, [endpoint], tmp_path / "bus" / "credentials", tls)
    yield endpoint, creds, None if tls is None else tls.ca
    r.close()


@pytest.fixture
def join(cell, router):
    """``join(user, service=None, password=None)``: a Bus on the router, as ``user`` (None: no credentials)."""
    endpoint, creds, ca = router
    opened = []

    def _join(user, service=None, password=None, mode=None):
        """A user joins as a client, as the services do; an intruder (no or a wrong password) as a
        peer, as the tester did: a peer's session opens even when every connection is refused."""
        bus_settings = BusSettings(connect=[endpoint], multicast_scouting=False, user=user,
                                   mode=mode or ("client" if user and not password else "peer"),
                                   password=password or (creds[user] if user else None), root_ca_file=ca)
        bus = Bus(Settings(cell=cell, bus=bus_settings), service or user or "intruder")
        opened.append(bus)
        return bus

    yield _join
    for b in reversed(opened):
        b.close()


def _connected(bus: Bus) -> bool:
    return bool(list(bus._session.info.routers_zid()))


def _command(stamp: int, kind: str = "stop") -> RobotCommand:
    return RobotCommand(stamp_ns=stamp, command_id=f"c{stamp}", kind="stop", estop=kind == "estop")


# -- who may connect ------------------------------------------------------------------------


def test_a_peer_without_credentials_cannot_command_the_robot(join):
    robot = join("robot_sim")
    got = []
    robot.subscribe(topics.ROBOT_COMMAND, got.append)
    intruder, tasker = join(None), join("tasker")
    assert wait_for(lambda: _connected(tasker), 5)
    time.sleep(SETTLE_S)
    intruder.publish(topics.ROBOT_COMMAND, _command(1, "estop"))
    tasker.publish(topics.ROBOT_COMMAND, _command(2))
    assert wait_for(lambda: got, 5), "the tasker's command did not arrive: the router path is broken"
    time.sleep(SETTLE_S)
    assert [c.stamp_ns for c in got] == [2]
    assert not _connected(intruder)  # refused at the handshake


def test_a_peer_without_credentials_cannot_read(join):
    robot, panel, intruder = join("robot_sim"), join("panel"), join(None)
    seen, stolen = [], []
    panel.subscribe(topics.ROBOT_STATE, seen.append)
    intruder.subscribe(topics.ROBOT_STATE, stolen.append)
    time.sleep(SETTLE_S)
    for i in range(5):
        robot.publish(topics.ROBOT_STATE, RobotState(stamp_ns=i, q=(0.0,) * 7, gripper_width=0.08))
        time.sleep(0.05)
    assert wait_for(lambda: len(seen) == 5, 5)
    assert stolen == []
    assert intruder.alive(timeout=0.5) == set()


def test_a_wrong_password_is_refused(join):
    robot = join("robot_sim")
    got = []
    robot.subscribe(topics.ROBOT_COMMAND, got.append)
    forger = join("tasker", password="not-the-password")
    time.sleep(SETTLE_S)
    forger.publish(topics.ROBOT_COMMAND, _command(1, "estop"))
    time.sleep(SETTLE_S)
    assert got == [] and not _connected(forger)
    with pytest.raises(BusError, match="cannot join the bus at t[cl][ps]/127.0.0.1:.* as tasker"):
        join("tasker", password="not-the-password", mode="client")  # a client that is refused says so


# -- who may say what -----------------------------------------------------------------------


def _tasker_topics(stamp: int):
    return [
        (topics.ROBOT_COMMAND, _command(stamp)),
        (topics.TASKER_STATE, TaskerState(stamp_ns=stamp, tick=stamp, operator="idle")),
        (topics.TRIAL, TrialRecord(stamp_ns=stamp, trial_id=f"t{stamp}", method="ours", outcome="success")),
    ]


def test_the_planner_cannot_publish_the_taskers_topics_and_the_tasker_can(join):
    panel = join("panel")
    got: dict[str, list] = {t.name: [] for t, _ in _tasker_topics(0)}
    for t, _ in _tasker_topics(0):
        panel.subscribe(t, got[t.name].append)
    planner, tasker = join("planner"), join("tasker")
    assert wait_for(lambda: _connected(planner) and _connected(tasker), 5)  # authenticated: only the ACL stands in the way
    time.sleep(SETTLE_S)
    for t, msg in _tasker_topics(1):
        planner.publish(t, msg)
    for t, msg in _tasker_topics(2):
        tasker.publish(t, msg)
    assert wait_for(lambda: all(got.values()), 5), {k: len(v) for k, v in got.items()}
    time.sleep(SETTLE_S)
    assert {k: [m.stamp_ns for m in v] for k, v in got.items()} == dict.fromkeys(got, [2])


def test_a_forged_control_is_not_delivered(join):
    tasker = join("tasker")
    got = []
    tasker.subscribe(topics.CONTROL, got.append)
    planner, robot, panel, cli = join("planner"), join("robot_sim"), join("panel"), join(topics.CLI)
    time.sleep(SETTLE_S)
    planner.publish(topics.CONTROL, Control(stamp_ns=1, action="reset"))
    robot.publish(topics.CONTROL, Control(stamp_ns=2, action="reset"))
    tasker.publish(topics.CONTROL, Control(stamp_ns=3, action="reset"))  # local delivery: the tasker hears itself
    panel.publish(topics.CONTROL, Control(stamp_ns=4, action="pause"))
    cli.publish(topics.CONTROL, Control(stamp_ns=5, action="resume"))
    assert wait_for(lambda: {4, 5} <= {c.stamp_ns for c in got}, 5)
    time.sleep(SETTLE_S)
    assert sorted(c.stamp_ns for c in got) == [3, 4, 5]


def test_only_the_planner_answers_the_planners_queryable(join):
    def answer(mark):
        return lambda req: PlanResult(stamp_ns=mark, request_id=req.request_id, ok=True)

    fake = join("classifier")
    fake.queryable(topics.PLAN, answer(666))
    tasker = join("tasker")
    time.sleep(SETTLE_S)
    req = PlanRequest(stamp_ns=0, request_id="r1", kind="joint", q_start=(0.0,) * 7, q_goal=(0.1,) * 7)
    with pytest.raises(BusError, match="no reply within"):
        tasker.query(topics.PLAN, req, timeout=1.0)  # the classifier's queryable never reaches the asker
    join("planner").queryable(topics.PLAN, answer(7))
    time.sleep(SETTLE_S)
    assert tasker.query(topics.PLAN, req, timeout=3).stamp_ns == 7
    with pytest.raises(BusError, match="no reply within"):
        join("panel").query(topics.PLAN, req, timeout=1.0)  # the panel may not ask the planner


def test_heartbeats_and_liveliness_cannot_be_forged(join):
    panel = join("panel")
    beats = []
    panel.subscribe(topics.STATUS, lambda s: beats.append(s.service))
    forger = join("classifier", service="robot_sim")  # the classifier's credentials, the robot's name
    honest = join("classifier")
    time.sleep(SETTLE_S)
    forger.declare_alive()
    forger.publish(topics.STATUS, ServiceStatus(stamp_ns=1, service="robot_sim", pid=1, uptime_s=1.0), service="robot_sim")
    honest.declare_alive()
    honest.publish(topics.STATUS, ServiceStatus(stamp_ns=2, service="classifier", pid=2, uptime_s=1.0), service="classifier")
    assert wait_for(lambda: "classifier" in panel.alive(timeout=0.5) and beats, 5)
    time.sleep(SETTLE_S)
    assert panel.alive(timeout=0.5) == {"classifier"}
    assert beats == ["classifier"]


# -- the list itself, and the credentials -----------------------------------------------------


def test_the_acl_comes_from_the_topic_table():
    g = access.grants("c1")
    putters = {t.name: sorted(u for u in access.USERS if t.key("c1") in g[u].get("put", [])) for t in topics.TOPICS if not t.per_service}
    assert putters["robot/command"] == sorted(["tasker", "panel", topics.CLI])
    assert putters["control"] == sorted(["panel", topics.CLI])
    for t in topics.TOPICS:  # every topic is somebody's, and only theirs
        if not t.per_service and t.reply is None:
            assert putters[t.name] == sorted(t.publishers), t.name
    assert [u for u in access.USERS if "declare_queryable" in g[u]] == ["planner", "tasker"]  # plans; the trial backlog
    assert g["planner"]["declare_queryable"] == [topics.PLAN.key("c1")]
    assert g["tasker"]["declare_queryable"] == [topics.TRIALS.key("c1")]
    assert [u for u in access.USERS if topics.TRIALS.key("c1") in g[u].get("query", [])] == ["panel", topics.CLI]
    for s in topics.SERVICES:
        assert g[s]["liveliness_token"] == [topics.alive_key("c1", s)]
        assert topics.STATUS.key("c1", s) in g[s]["put"] and topics.STATUS.key("c1", "panel") not in g["tasker"]["put"]
    acl = access.acl("c1")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    zenoh.Config.from_json5(json.dumps(access.router_json("c1", ["tcp/127.0.0.1:1"], "/x")))  # Zenoh accepts it


def test_credentials_are_generated_once_and_private(tmp_path):
    path = tmp_path / "cache" / "bus" / "credentials"
    first = access.ensure_credentials(path)
    assert set(first) == set(access.USERS) and len(set(first.values())) == len(first)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert access.ensure_credentials(path) == first  # kept, not regenerated
    s = Settings(cache_dir=tmp_path / "cache")
    assert access.credentials_path(s) == path
    assert access.as_user(s, "cli").bus.password == first["cli"]


def test_bad_credentials_get_one_line_errors(tmp_path):
    path = tmp_path / "credentials"
    path.write_text("tasker:abc\n")
    os.chmod(path, 0o644)
    with pytest.raises(access.AccessError, match=r"readable by others \(mode 644\): chmod 600"):
        access.read_credentials(path)
    os.chmod(path, 0o600)
    path.write_text("tasker:abc\nno colon here\n")
    with pytest.raises(access.AccessError, match="line 2: expected user:password"):
        access.read_credentials(path)
    with pytest.raises(ValidationError, match="bus user 'tasker' has no password: set HANDOVER_BUS__PASSWORD"):
        BusSettings(user="tasker")
    with pytest.raises(ValidationError, match="is not a file"):
        BusSettings(user="tasker", password_file=tmp_path / "missing")
    (tmp_path / "pw").write_text("\n")
    with pytest.raises(access.AccessError, match="is empty"):
        access.password(BusSettings(user="tasker", password_file=tmp_path / "pw"))


# -- what peer mode cannot do -----------------------------------------------------------------


def test_peer_mode_acl_cannot_identify_the_side_that_accepted():
    """Why the ACL lives in a router: usrpwd authenticates the side that opens a connection only.
    Here the opener's ACL allows the acceptor's username, yet nothing from the acceptor arrives:
    the opener does not learn who accepted, so no subject matches and its default deny applies.
    If Zenoh ever authenticates both sides, this fails, and a peer mesh could carry the ACL."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        dictionary = os.path.join(d, "users")
        with open(dictionary, "w") as f:
            f.write("acceptor:pa\nopener:po\n")
        port = free_port()

        def conf(user, listen=(), connect=(), acl=None):
            c = {"mode": "peer", "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
                 "scouting": {"multicast": {"enabled": False}},
                 "transport": {"auth": {"usrpwd": {"user": user, "password": "p" + user[0], "dictionary_file": dictionary}}}}
            if acl:
                c["access_control"] = acl
            return zenoh.Config.from_json5(json.dumps(c))

        allow_acceptor = {"enabled": True, "default_permission": "deny",
                          "rules": [{"id": "all", "messages": list(access._ALL), "flows": ["ingress", "egress"], "permission": "allow",
                                     "key_exprs": ["k/**"]}],
                          "subjects": [{"id": "acceptor", "usernames": ["acceptor"]}],
                          "policies": [{"rules": ["all"], "subjects": ["acceptor"]}]}
        acceptor = zenoh.open(conf("acceptor", listen=[f"tcp/127.0.0.1:{port}"]))
        opener = zenoh.open(conf("opener", connect=[f"tcp/127.0.0.1:{port}"], acl=allow_acceptor))
        try:
            got = []
            opener.declare_subscriber("k/**", lambda s: got.append(s.payload.to_string()))
            assert wait_for(lambda: list(opener.info.peers_zid()), 5)  # authenticated and connected
            time.sleep(SETTLE_S)
            for _ in range(5):
                acceptor.put("k/x", "hello")
                time.sleep(0.05)
            time.sleep(SETTLE_S)
            assert got == []
        finally:
            opener.close()
            acceptor.close()
