"""Shared fixtures: free loopback ports and pairs of bus sessions joined on them."""

from __future__ import annotations

import socket
import uuid

import pytest

from shared.bus import Bus
from shared.settings import BusSettings, Settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
