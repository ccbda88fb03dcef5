"""Each service as a real process: liveliness token, heartbeat, flags, clean stop in < 2 s."""

import signal
import subprocess
import sys
import time

import pytest

from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.settings import setting_paths
from handover.frankysim import free_host
from tests.conftest import free_port, loopback_settings, start_service




@pytest.mark.parametrize("name", topics.ALL_SERVICES)
def test_service_is_alive_beats_and_stops_on_sigterm(name, cell):
    port = free_port()
    # franka with no robot where it looks (a loopback address nobody serves): it still runs, and says so
    robot = {"HANDOVER_FRANKA__HOST": free_host()} if name == "franka" else {}
    proc = start_service(name, cell, port, capture=True, HANDOVER_HEARTBEAT_S="0.2", **robot)
    bus = Bus(loopback_settings(connect=[port], cell=cell), "test")
    try:
        beats = []
        bus.subscribe(topics.STATUS, beats.append, service=name)
        assert wait_for(lambda: name in bus.alive(timeout=0.3), 15), f"{name} never declared its token"
        assert wait_for(lambda: len(beats) >= 2, 5)
        first = beats[-1]
        assert first.service == name and first.pid == proc.pid and first.uptime_s > 0
        assert beats[-1].uptime_s > beats[0].uptime_s and beats[-1].decode_errors == {}
        if name == "franka":
            assert beats[-1].state == "disconnected" and beats[-1].detail["connected"] == 0
            assert beats[-1].detail["connection"].startswith("unreachable: ")  # no robot there (or no franky installed)
        assert proc.poll() is None
    finally:
        bus.close()
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=5)
    assert code == 0
    assert time.monotonic() - t0 < 2.0, "service took more than 2 s to stop"
    assert "stopped" in proc.stderr.read()


def test_sigint_stops_a_service_too(cell):
    port = free_port()
    proc = start_service("planner", cell, port, capture=True)
    bus = Bus(loopback_settings(connect=[port], cell=cell), "test")
    try:
        assert wait_for(lambda: "planner" in bus.alive(timeout=0.3), 15)
    finally:
        bus.close()
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGTERM)  # both at once: the case that deadlocks a naive handler
    assert proc.wait(timeout=2) == 0


def test_service_help_lists_settings():
    out = subprocess.run([sys.executable, "-m", "handover.services.tasker", "--help"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0
    assert "--bus.connect" in out.stdout and "--cell" in out.stdout


def test_bad_flag_is_refused_with_its_name():
    out = subprocess.run([sys.executable, "-m", "handover.services.tasker", "--bus.mode", "router"], capture_output=True, text=True, timeout=30)
    assert out.returncode != 0
    assert "bus.mode" in out.stderr


@pytest.mark.parametrize("value", ["inf", "nan", "-inf"])
def test_an_infinite_or_nan_setting_is_refused_with_its_name(value):
    """``HANDOVER_HEARTBEAT_S=inf`` used to pass ``gt=0`` and silently stop the heartbeat."""
    import os

    env = {**os.environ, "HANDOVER_HEARTBEAT_S": value}
    out = subprocess.run([sys.executable, "-m", "handover.services.tasker"], capture_output=True, text=True, timeout=30, env=env)
    assert out.returncode == 2
    assert out.stderr.strip() == f"python -m handover.services.tasker: bad setting heartbeat_s: Input should be a finite number (got {value!r})"
    from pydantic import ValidationError

    from handover.shared.settings import PlannerSettings, TaskerSettings

    for section, field in ((TaskerSettings, "gate_entropy_max"), (PlannerSettings, "padding_m")):
        with pytest.raises(ValidationError, match=field):
            section(**{field: float(value)})


def test_a_setting_that_does_not_parse_is_one_line_not_a_traceback():
    import os

    env = {**os.environ, "HANDOVER_BUS__CONNECT": "not json"}
    out = subprocess.run([sys.executable, "-m", "handover.services.planner"], capture_output=True, text=True, timeout=30, env=env)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("python -m handover.services.planner: bad settings:") and "bus" in out.stderr
    assert "JSONDecodeError" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_a_mistyped_setting_is_warned_about_with_the_nearest_name():
    from handover.shared.settings import unknown_settings

    assert unknown_settings({"HANDOVER_HEARTBEAT": "2", "HANDOVER_CELL": "c", "PATH": "/bin"}) == [
        "HANDOVER_HEARTBEAT is no setting and is ignored (did you mean HANDOVER_HEARTBEAT_S?)"]
    assert unknown_settings({"HANDOVER_TASKER__GATE_ENTROPY_MAX": "0.4", "HANDOVER_PICTURES_DIR": "docs"}) == []


def test_setting_paths_cover_nested_fields():
    paths = setting_paths()
    assert {"HANDOVER_CELL", "HANDOVER_BUS__CONNECT", "HANDOVER_PANEL__PORT", "HANDOVER_LAUNCHER__BASE_PORT"} <= paths
