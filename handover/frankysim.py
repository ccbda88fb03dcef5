"""franky-sim as a child process: a simulated FR3 that speaks libfranka's protocol, headless.

libfranka always talks to ports 1337 (robot) and 1338 (gripper) of the robot's address, so two
simulators cannot share one address; what a free port is to the bus, a free loopback address is
here. :func:`free_host` finds a 127.x.y.z (never 127.0.0.1, which a person's own ``franky-sim``
takes first) whose two ports nobody holds, and :class:`FrankySim` runs ``franky-sim --simulator
mujoco --hostname <it>`` (MuJoCo, no window: its default ``auto`` tries the Genesis backend
first and fails where Genesis is not installed). The tests and ``handover franka bench`` use it.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROBOT_PORT, GRIPPER_PORT = 1337, 1338
STILL_RAD_S = 0.15
"""Standing still on franky-sim: its FR3's wrist hums at about 0.08-0.09 rad/s while it holds a
pose after a motion (a real arm stands still at FrankaSettings.still_rad_s' 0.01)."""
READY_LINE = "Connect to the server using"
"""What franky-sim prints once it listens."""


def driver_env(host: str) -> dict[str, str]:
    """The Franka driver's settings for franky-sim at ``host``: a simulated FR3."""
    return {"HANDOVER_FRANKA__HOST": host, "HANDOVER_FRANKA__MODEL": "fr3", "HANDOVER_FRANKA__STILL_RAD_S": str(STILL_RAD_S)}


class FrankySimError(RuntimeError):
    """franky-sim is not installed, or did not come up; the message says which and why."""


def executable() -> str | None:
    """The ``franky-sim`` console script beside this interpreter (a venv), or on PATH."""
    here = Path(sys.executable).with_name("franky-sim")
    return str(here) if here.is_file() else shutil.which("franky-sim")


def available() -> str | None:
    """Why franky-sim cannot run here (None: it can): the reason a franky-sim test fails with."""
    if executable() is None:
        return "franky-sim is not installed (pip install 'handover[franka]')"
    try:
        import franky  # noqa: F401
    except ImportError as exc:
        return f"franky (franky-control) does not import: {exc}"
    return None


def _ports_free(host: str) -> bool:
    socks = []
    try:
        for port in (ROBOT_PORT, GRIPPER_PORT):
            s = socket.socket()
            s.bind((host, port))
            socks.append(s)
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def free_host() -> str:
    """A loopback address whose robot and gripper ports are free."""
    for _ in range(200):
        host = f"127.{random.randint(1, 254)}.{random.randint(0, 255)}.{random.randint(1, 254)}"
        if _ports_free(host):
            return host
    raise FrankySimError("no free loopback address for franky-sim")


class FrankySim:
    """One franky-sim process on ``host``: :meth:`start`, :meth:`stop`, :meth:`restart`."""

    def __init__(self, host: str | None = None, start_timeout_s: float = 60.0):
        self.host = host or free_host()
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self._out: list[str] = []

    def start(self) -> FrankySim:
        exe = executable()
        if exe is None:
            raise FrankySimError(available() or "franky-sim is not installed")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([exe, "--simulator", "mujoco", "--hostname", self.host], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        ready = threading.Event()
        self._out = []

        def pump(proc: subprocess.Popen, out: list[str]) -> None:
            for line in proc.stdout:
                out.append(line.rstrip())
                del out[:-50]
                if READY_LINE in line:
                    ready.set()

        threading.Thread(target=pump, args=(self.proc, self._out), daemon=True, name="franky-sim-out").start()
        deadline = time.monotonic() + self.start_timeout_s
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                tail = " | ".join(self._out[-5:]) or "no output"
                self.stop()
                raise FrankySimError(f"franky-sim did not come up on {self.host} within {self.start_timeout_s:.0f} s: {tail}")
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, kill: bool = False) -> None:
        """End it (SIGTERM, or SIGKILL with ``kill``: a robot that vanishes without goodbye)."""
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)

    def restart(self, kill: bool = True, down_s: float = 0.0) -> None:
        """Kill it, stay down ``down_s``, and start it again on the same address."""
        self.stop(kill=kill)
        deadline = time.monotonic() + 10
        while not _ports_free(self.host) and time.monotonic() < deadline:  # the old sockets close
            time.sleep(0.05)
        time.sleep(down_s)
        self.start()

    def __enter__(self) -> FrankySim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
