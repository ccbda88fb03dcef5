"""``handover up``: every service as its own OS process on loopback, restarted when it crashes.

Which processes: ``SERVICES`` by default; ``franka`` in robot_sim's place, and the optional extras
(``ros_bridge``, docs/ros2.md) beside them, only when named (``handover up --with ros_bridge``).

Topology: a star. The launcher holds the bus router (:class:`handover.shared.access.Router`): it
listens on ``tls/127.0.0.1:<base_port + i>`` for each service *i* (``tcp/`` with
``bus.tls=false``), admits only the users of the credentials file (generated on first use under
the cache folder, mode 600) and enforces the ACL generated from the topic table. Over TLS it
presents a certificate signed by a private CA generated beside the credentials on first use
(:func:`handover.shared.access.ensure_tls`); every session that joins verifies it with that CA
(``HANDOVER_BUS__ROOT_CA_FILE``), so a process that took the port first cannot pose as the router.
Service *i* joins it as a Zenoh client on its own port, as its own user, and listens nowhere; a
CLI joins the same way as the ``cli`` user (:func:`joining`).
Why not the peer mesh of before: docs/architecture.md, "Who may say what". A restarted service
reconnects to the router, which lives as long as the launcher.

Supervision: a child that exits while the launcher is not stopping is restarted after a
back-off that doubles on each consecutive crash (``backoff_initial_s`` up to ``backoff_max_s``)
and resets once the child has stayed up ``healthy_after_s``. Every start, exit and restart is
logged. On stop, children get SIGTERM, then SIGKILL after ``stop_timeout_s``. Each child also
asks the kernel for SIGTERM when the launcher dies (``PR_SET_PDEATHSIG``), so even a killed
launcher leaves no orphans. Children run in their own session, so a terminal's Ctrl-C reaches
only the launcher, which then stops them in order (no child is mistaken for a crash).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO, TYPE_CHECKING

from handover.shared import access
from handover.shared.bus import wait_for
from handover.shared.settings import Settings
from handover.shared.topics import ALL_SERVICES, CLI, SERVICES, STANDS_IN_FOR

if TYPE_CHECKING:
    from handover.shared.health import HealthMonitor

log = logging.getLogger("handover.launcher")
_PR_SET_PDEATHSIG = 1


def endpoints(base_port: int, services: tuple[str, ...] = SERVICES, host: str = "127.0.0.1", scheme: str = "tcp") -> dict[str, str]:
    """Each service's router endpoint: ``<scheme>/<host>:<base_port + index>`` (the launcher's
    scheme is ``tls`` unless ``bus.tls`` is off)."""
    return {name: f"{scheme}/{host}:{base_port + i}" for i, name in enumerate(services)}


def joining(settings: Settings, peers, user: str = CLI) -> Settings:
    """Settings for one more session (a CLI, a watcher) that joins the launcher's router at
    ``peers`` as a client, listening nowhere, as ``user`` (its password from the credentials
    file, generated on first use) unless ``settings.bus`` already names a user. With ``bus.tls``
    (the default) a ``tcp/`` peer is taken as ``tls/`` and the router is verified with the CA
    beside the credentials (generated on first use) unless ``bus.root_ca_file`` names one."""
    peers = list(dict.fromkeys(peers))
    update: dict = {"listen": [], "mode": "client"}
    if settings.bus.tls:
        peers = list(dict.fromkeys(f"tls/{p.removeprefix('tcp/')}" if p.startswith("tcp/") else p for p in peers))
        if settings.bus.root_ca_file is None:
            update["root_ca_file"] = access.ensure_tls(access.tls_files(settings)).ca
    bus = settings.bus.model_copy(update={**update, "connect": peers})
    return access.as_user(settings.model_copy(update={"bus": bus}), user)


def section_env(sections: dict, log_level: str) -> dict[str, str]:
    """The environment that hands children a run's settings: each section as one JSON variable
    (``HANDOVER_PLANNER='{...}'``) and the log level; the launcher adds the bus and the cell."""
    env = {f"HANDOVER_{name.upper()}": model.model_dump_json() for name, model in sections.items()}
    env["HANDOVER_LOG_LEVEL"] = log_level
    return env


class StartupError(RuntimeError):
    """Services that did not come up in time; the message names them."""


def supervise(launcher: Launcher, stop: threading.Event) -> threading.Thread:
    """Run ``launcher`` on a daemon thread until ``stop`` is set (it then stops every child).
    The router opens here, before the thread: a caller that joins the bus right after (a
    client, which needs its router at once) finds it listening."""
    launcher.open_router()
    runner = threading.Thread(target=launcher.run, args=(stop,), daemon=True, name="launcher")
    runner.start()
    return runner


def await_alive(health: HealthMonitor, services, timeout_s: float, stop: threading.Event | None = None) -> None:
    """Block until every one of ``services`` holds its liveliness token (or ``stop`` is set).

    Raises StartupError naming the missing services when ``timeout_s`` passes first: the
    composition starts nothing more (no replay, no trial) on a half-started system."""
    wanted = set(services)
    stopped = stop.is_set if stop is not None else (lambda: False)
    if not wait_for(lambda: wanted <= health.alive() or stopped(), timeout_s):
        alive = health.alive()
        raise StartupError(f"services did not come up within {timeout_s:.0f} s: missing {sorted(wanted - alive)}, "
                           f"alive {sorted(alive)}")


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


@dataclass
class Child:
    """One supervised service process."""

    name: str
    argv: list[str]
    env: dict[str, str]
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff: float = 0.0
    restart_at: float | None = None
    history: list[int] = field(default_factory=list)
    """Exit codes of the crashes so far."""


class Launcher:
    """Starts, supervises and stops the service processes of one cell."""

    def __init__(
        self, settings: Settings, services: tuple[str, ...] = SERVICES, python: str = sys.executable, env: dict[str, str] | None = None,
        output: IO | None = None,
    ):
        """``env``: extra variables for every child, on top of this process's environment; a
        whole section (``HANDOVER_TASKER`` as JSON) replaces that section's piecewise variables
        (``HANDOVER_TASKER__*``), which would otherwise fight it. ``output``: a file for every
        child's stdout and stderr (default: this process's), for a caller whose own stdout is a
        result (``handover fuzz --json``: the panel prints a line at start)."""
        self.output = output
        unknown = set(services) - set(ALL_SERVICES)
        if unknown:
            raise ValueError(f"unknown services {sorted(unknown)}; expected some of {', '.join(ALL_SERVICES)}")
        for stand_in, original in STANDS_IN_FOR.items():
            if stand_in in services and original in services:
                raise ValueError(f"{stand_in} stands in for {original}: run one of them, not both")
        self.settings = settings
        self.cfg = settings.launcher
        self.tls = access.ensure_tls(access.tls_files(settings)) if settings.bus.tls else None
        self.endpoints = endpoints(self.cfg.base_port, SERVICES, scheme="tls" if self.tls else "tcp")
        self.children: dict[str, Child] = {}
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self.credentials = access.credentials_path(settings)
        passwords = access.ensure_credentials(self.credentials)
        self._router: access.Router | None = None
        extra = dict(env or {})
        for name in services:
            env = {k: v for k, v in os.environ.items() if not any(k.startswith(x + "__") for x in extra)}
            env.update(extra)
            env.update(
                HANDOVER_CELL=settings.cell,
                HANDOVER_BUS__MODE="client",
                HANDOVER_BUS__LISTEN="[]",
                HANDOVER_BUS__CONNECT=f'["{self.endpoint(name)}"]',
                HANDOVER_BUS__MULTICAST_SCOUTING="false",
                HANDOVER_BUS__USER=name,
                HANDOVER_BUS__PASSWORD=passwords[name],
                HANDOVER_BUS__TLS="true" if self.tls else "false",
                PYTHONUNBUFFERED="1",
            )
            if self.tls is not None:
                env["HANDOVER_BUS__ROOT_CA_FILE"] = str(self.tls.ca)
            self.children[name] = Child(name, [python, "-m", f"handover.services.{name}"], env, backoff=self.cfg.backoff_initial_s)

    def endpoint(self, name: str) -> str:
        """The router endpoint ``name`` joins: its own, or that of the service it stands in for
        (franka takes robot_sim's port, so the router listens on the same ports either way); an
        optional extra (ros_bridge) joins through the first service's port, which admits any number
        of clients, so an extra adds no port to the layout."""
        return self.endpoints.get(STANDS_IN_FOR.get(name, name)) or self.endpoints[SERVICES[0]]

    # -- lifecycle -----------------------------------------------------------------------------

    def open_router(self) -> None:
        """Open the router (or share the one another launcher of this process holds); once."""
        if self._router is None:
            self._router = access.Router.acquire(self.settings.cell, list(self.endpoints.values()), self.credentials, self.tls)

    def start(self) -> None:
        """Open the router (or share the one another launcher of this process holds), then start
        every child; AccessError when the router cannot listen (another ``handover up``?)."""
        self.open_router()
        for child in self.children.values():
            self._spawn(child)

    def _spawn(self, child: Child) -> None:
        child.proc = subprocess.Popen(child.argv, env=child.env, preexec_fn=_die_with_parent, start_new_session=True,
                                      stdout=self.output, stderr=self.output)
        child.started_at = time.monotonic()
        child.restart_at = None
        log.info("started %s (pid %d) on %s", child.name, child.proc.pid, self.endpoint(child.name))

    def poll(self) -> None:
        """Notice exits and restart children whose back-off has passed. Call it often."""
        now = time.monotonic()
        with self._lock:
            if self._stopping.is_set():
                return
            for child in self.children.values():
                if child.proc is not None and child.proc.poll() is not None:
                    code = child.proc.returncode
                    ran = now - child.started_at
                    if ran >= self.cfg.healthy_after_s:
                        child.backoff = self.cfg.backoff_initial_s
                    child.history.append(code)
                    child.restart_at = now + child.backoff
                    log.warning("%s exited with code %s after %.1f s; restarting in %.1f s", child.name, code, ran, child.backoff)
                    child.backoff = min(child.backoff * 2, self.cfg.backoff_max_s)
                    child.proc = None
                if child.proc is None and child.restart_at is not None and now >= child.restart_at:
                    child.restarts += 1
                    log.info("restarting %s (restart %d)", child.name, child.restarts)
                    self._spawn(child)

    def run(self, stop: threading.Event, period: float = 0.1) -> None:
        """Supervise until ``stop`` is set, then stop every child."""
        self.start()
        try:
            while not stop.wait(period):
                self.poll()
        finally:
            self.stop()

    def stop(self) -> None:
        """SIGTERM every child, SIGKILL the ones still up after ``stop_timeout_s``."""
        with self._lock:
            self._stopping.set()
            procs = [c.proc for c in self.children.values() if c.proc is not None and c.proc.poll() is None]
            for p in procs:
                p.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + self.cfg.stop_timeout_s
            for p in procs:
                try:
                    p.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("pid %d ignored SIGTERM; killing it", p.pid)
                    p.kill()
                    p.wait()
            if self._router is not None:
                self._router.release()
                self._router = None
            log.info("all services stopped")

    def pids(self) -> dict[str, int | None]:
        return {n: (c.proc.pid if c.proc is not None and c.proc.poll() is None else None) for n, c in self.children.items()}
