"""`handover up` end to end: six processes behind the launcher's router, a crash restarted, an
intruder without credentials refused, a clean stop with no orphans."""

import os
import signal
import subprocess
import sys
import time

import psutil

from handover.launcher import endpoints, joining
from handover.shared import topics
from handover.shared.bus import Bus, BusError, wait_for
from handover.shared.messages import RobotCommand
from handover.shared.settings import BusSettings, Settings
from handover.shared.topics import SERVICES
from tests.conftest import free_port_block




def _join(settings: Settings, timeout_s: float) -> Bus:
    """A client Bus once the launcher's router answers (a client's session needs a router to open)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return Bus(settings, "test")
        except BusError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_up_restarts_a_killed_service_and_stops_everything(cell, tmp_path):
    base = free_port_block(len(SERVICES))
    env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_HEARTBEAT_S="0.3", HANDOVER_LAUNCHER__BACKOFF_INITIAL_S="0.2",
               HANDOVER_CACHE_DIR=str(tmp_path))
    log = open(tmp_path / "up.log", "w+")
    up = subprocess.Popen([sys.executable, "-m", "handover.cli", "up", "--base-port", str(base)], env=env, stdout=log, stderr=subprocess.STDOUT)
    assert wait_for(lambda: (tmp_path / "bus" / "credentials").exists(), 30), "no credentials were generated"
    assert (tmp_path / "bus" / "credentials").stat().st_mode & 0o077 == 0
    settings = joining(Settings(cell=cell, cache_dir=tmp_path), endpoints(base).values())  # as the CLI
    bus = _join(settings, 20)
    intruder = Bus(Settings(cell=cell, bus=BusSettings(connect=[endpoints(base)["robot_sim"]], multicast_scouting=False)), "intruder")
    commands = []
    bus.subscribe(topics.ROBOT_COMMAND, commands.append)
    pids: dict[str, int] = {}
    bus.subscribe(topics.STATUS, lambda s: pids.__setitem__(s.service, s.pid))
    try:
        assert wait_for(lambda: bus.alive(timeout=0.5) == set(SERVICES), 30), f"alive: {bus.alive()}"
        assert wait_for(lambda: set(pids) == set(SERVICES), 10)
        children = {p.pid for p in psutil.Process(up.pid).children(recursive=True)}
        assert set(pids.values()) <= children
        assert intruder.alive(timeout=0.5) == set()  # no credentials: the router refuses it, it hears nothing
        intruder.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=1, command_id="forged", kind="stop", estop=True))
        time.sleep(0.5)
        assert not [c for c in commands if c.command_id == "forged"]

        victim = pids["classifier"]
        os.kill(victim, signal.SIGKILL)
        assert wait_for(lambda: pids["classifier"] != victim, 20), "classifier was not restarted"
        assert wait_for(lambda: "classifier" in bus.alive(timeout=0.5), 10)
        log.flush()
        text = (tmp_path / "up.log").read_text()
        assert "classifier exited with code -9" in text and "restarting classifier (restart 1)" in text
        all_pids = children | set(pids.values())
    finally:
        intruder.close()
        bus.close()
        up.send_signal(signal.SIGTERM)
        code = up.wait(timeout=15)
    assert code == 0
    time.sleep(0.2)
    left = [p for p in all_pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    assert not left, f"processes left behind: {left}"


def test_up_refuses_an_unknown_service():
    out = subprocess.run([sys.executable, "-m", "handover.cli", "up", "--only", "classifier,coffee"], capture_output=True, text=True, timeout=30)
    assert out.returncode != 0
    assert "coffee" in out.stderr


def test_up_starts_the_ros_bridge_only_when_asked(cell, tmp_path):
    """``handover up --only camera_replay --with ros_bridge``: the bridge joins the launcher's router
    as its own user (through camera_replay's port: an extra adds no port), and its ROS 2 depth
    topic reaches a client logged in as ``cli`` while the camera replays the bundled feed."""
    from handover.shared import ros2
    from handover.shared.feed import BUNDLED_FEED

    base = free_port_block(len(SERVICES))
    env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_HEARTBEAT_S="0.3", HANDOVER_CACHE_DIR=str(tmp_path),
               HANDOVER_REPLAY__FILE=str(BUNDLED_FEED), HANDOVER_REPLAY__LOOP="true", HANDOVER_ROS_BRIDGE__DOMAIN_ID="5")
    out = subprocess.run([sys.executable, "-m", "handover.cli", "up", "--with", "coffee"], capture_output=True, text=True, timeout=30)
    assert out.returncode != 0 and "coffee" in out.stderr
    log = open(tmp_path / "up.log", "w+")
    up = subprocess.Popen([sys.executable, "-m", "handover.cli", "up", "--base-port", str(base), "--only", "camera_replay",
                           "--with", "ros_bridge"], env=env, stdout=log, stderr=subprocess.STDOUT)
    assert wait_for(lambda: (tmp_path / "bus" / "credentials").exists(), 30), "no credentials were generated"
    bus = _join(joining(Settings(cell=cell, cache_dir=tmp_path), endpoints(base).values()), 20)
    frames = []
    bus._session.declare_subscriber(ros2.DEPTH.key(5), lambda s: frames.append(s.payload.to_bytes()))
    try:
        assert wait_for(lambda: bus.alive(timeout=0.5) == {"camera_replay", "ros_bridge"}, 30), f"alive: {bus.alive()}"
        assert wait_for(lambda: frames, 20), "no ROS 2 depth image came through the router"
        assert frames[-1][:4] == b"\x00\x01\x00\x00"
        log.flush()
        assert "started ros_bridge" in (tmp_path / "up.log").read_text()
    finally:
        bus.close()
        up.send_signal(signal.SIGTERM)
        code = up.wait(timeout=15)
    assert code == 0
