"""Shared fixtures: free loopback ports and pairs of bus sessions joined on them."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import pytest

from handover.shared.bus import Bus, free_port, free_port_block  # noqa: F401  (tests import them from here)
from handover.shared.settings import BusSettings, Settings

_SERVICE_CACHE = Path(tempfile.mkdtemp(prefix="handover-test-cache-"))
"""The cache folder of the services the tests start (their panels' trial ledgers and tokens)."""


LOOP_FEED = "present-on-open-palm"
LONG_LOOP_FEED_S = 48.0
"""The long loop feed: the franka handover test's, and the planner fault case's (one recording)."""
LOOP_FEED_TIMEOUT = pytest.mark.timeout(300, func_only=True)
"""The loop tests' time limit, on the test alone: their module fixtures record the feeds they
play (:func:`loop_feed`) outside it. A first recording of the 48 s feed took 5 min on a slow
machine, more than the 300 s a test has; every later run finds it in the cache."""


def loop_feed(duration: float | None = None) -> Path:
    """The loop tests' feed, seed 0: a person presents a block on an open palm and holds it
    (``duration`` s of it, default the whole script), recorded into the cache on first use."""
    from handover.world.episodes import cached_feed

    return cached_feed(LOOP_FEED, 0, duration=duration)


def await_playing(status: dict, timeout_s: float = 180.0) -> None:
    """Wait until camera_replay's heartbeat (in ``status``, service -> ServiceStatus) says it
    plays: a loop test's own waits count from the first frame, not from the camera's start-up
    (it starts after the run's settle_s and verifies the whole feed before it plays; 29 s for
    the 48 s feed on a slow machine)."""
    from handover.shared.bus import wait_for

    playing = lambda: getattr(status.get("camera_replay"), "state", "") in ("playing", "finished")
    assert wait_for(playing, timeout_s), f"the camera did not play: {status.get('camera_replay')}"


def start_service(name: str, cell: str, listen: int, connect: list[int] = (), capture: bool = False, **env) -> subprocess.Popen:
    """``python -m services.<name>`` on explicit loopback endpoints, with extra HANDOVER_ env."""
    e = dict(
        os.environ,
        HANDOVER_CACHE_DIR=str(_SERVICE_CACHE),  # a panel's ledger and token file stay out of ~/.cache
        HANDOVER_CELL=cell,
        HANDOVER_HEARTBEAT_S="0.3",
        HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{listen}"]',
        HANDOVER_BUS__CONNECT="[" + ",".join(f'"tcp/127.0.0.1:{p}"' for p in connect) + "]",
    )
    e.update(env)
    pipes = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) if capture else {}
    return subprocess.Popen([sys.executable, "-m", f"handover.services.{name}"], env=e, **pipes)


def loopback_settings(listen: int | None = None, connect: list[int] = (), cell: str = "cell0", **kw) -> Settings:
    return Settings(
        cell=cell,
        bus=BusSettings(
            listen=[f"tcp/127.0.0.1:{listen}"] if listen else [],
            connect=[f"tcp/127.0.0.1:{p}" for p in connect],
            multicast_scouting=False,
        ),
        **kw,
    )


@pytest.fixture
def cell() -> str:
    """A cell name of its own per test, so tests never hear each other."""
    return "t" + uuid.uuid4().hex[:8]


@pytest.fixture
def bus_pair(cell):
    """Two sessions on loopback: ``a`` listens, ``b`` connects."""
    port = free_port()
    a = Bus(loopback_settings(listen=port, cell=cell), "camera_replay")
    b = Bus(loopback_settings(connect=[port], cell=cell), "classifier")
    yield a, b
    b.close()
    a.close()


@pytest.fixture
def empty_router(tmp_path):
    """A bus router with access control and no service on it, as ``handover up`` holds one (on
    TLS): a CLI joins it (cell ``nobody``, credentials and CA under ``tmp_path``) and finds no one
    alive. Yields (endpoint, the HANDOVER_CACHE_DIR to give the CLI)."""
    from handover.shared import access

    endpoint = f"tls/127.0.0.1:{free_port()}"
    path = access.credentials_path(Settings(cache_dir=tmp_path))
    access.ensure_credentials(path)
    tls = access.ensure_tls(access.tls_files(Settings(cache_dir=tmp_path)))
    router = access.Router.acquire("nobody", [endpoint], path, tls)
    try:
        yield endpoint, str(tmp_path)
    finally:
        router.release()
