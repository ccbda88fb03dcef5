"""The driver's gripper link (services/franka/link.py ``GripperLink``) on a gripper that never
answers: when a command's answer is due, on the robot's clock. franky-sim never answers a
command a stop interrupted, and runs slower than real time on a busy machine, so the link gives
a command the time its motion takes plus ``timeout_s``, or ``timeout_s`` after a stop, both in
robot seconds, and then cuts the connection and connects anew. Against franky-sim itself:
tests/test_franka.py."""

from __future__ import annotations

import threading
import time

import pytest

from handover.services.franka.core import GripperGrasp, GripperMove
from handover.services.franka.link import GripperLink
from handover.shared.bus import wait_for


class _State:
    def __init__(self, width: float):
        self.width, self.is_grasped = width, False


class _SilentGripper:
    """A gripper that reports its width and blocks every command until released (never, here)."""

    made: list[_SilentGripper] = []

    def __init__(self, host: str):
        type(self).made.append(self)
        self.release = threading.Event()
        self.started = threading.Event()
        self.stops = 0

    @property
    def state(self) -> _State:
        return _State(0.08)

    def _block(self, *_a) -> bool:
        self.started.set()
        self.release.wait(10)
        return False

    move = grasp = _block

    def stop(self) -> bool:
        self.stops += 1
        return True


class _Franky:
    Gripper = _SilentGripper


@pytest.fixture
def link():
    _SilentGripper.made = []
    g = GripperLink(_Franky, "127.0.0.1", timeout_s=2.0)
    g.watch(100.0)  # the robot's clock, as the driver's first read gives it
    yield g
    for made in _SilentGripper.made:  # the command a cut connection left blocked returns
        made.release.set()
    g.close()


def test_a_command_gets_the_time_its_motion_takes_plus_the_timeout_on_the_robots_clock(link):
    link.submit(GripperGrasp(width=0.0, speed=0.02, force=20.0, epsilon_inner=0.005, epsilon_outer=0.08))  # 8 cm at 2 cm/s: 4 s
    assert wait_for(lambda: link._gripper.started.is_set(), 2)
    time.sleep(0.05)
    first = link._gripper
    for t in (101.0, 104.0, 105.9):  # within 4 s of motion + 2 s
        link.watch(t)
        assert link.busy and not link.take_results() and link._gripper is first
    link.watch(106.1)
    (action, ok, reason), = link.take_results()
    assert isinstance(action, GripperGrasp) and not ok and "no answer within 2 s of its due time" in reason
    assert not link.busy and link._gripper is not first and len(_SilentGripper.made) == 2  # connected anew


def test_after_a_stop_the_answer_is_due_timeout_s_later_whatever_the_motion_had_left(link):
    link.submit(GripperMove(width=0.0, speed=0.01))  # 8 s of motion
    assert wait_for(lambda: link._gripper.started.is_set(), 2)
    time.sleep(0.05)
    link.watch(101.0)
    link.stop()  # at robot time 101: due at 103, not 110
    assert wait_for(lambda: link._gripper.stops == 1, 2)
    link.watch(102.9)
    assert link.busy and not link.take_results()
    link.watch(103.1)
    (action, ok, reason), = link.take_results()
    assert isinstance(action, GripperMove) and not ok and "due time" in reason


def test_wall_time_alone_cuts_nothing(link):
    """A simulator that stands still (its clock not advancing) does not get its gripper cut by
    the wall clock: that is the arm's stall detection's to call (``stall_s``)."""
    link.submit(GripperMove(width=0.04, speed=0.1))
    assert wait_for(lambda: link._gripper.started.is_set(), 2)
    first = link._gripper
    deadline = time.monotonic() + 2.5
    while time.monotonic() < deadline:  # more than timeout_s of wall time, the robot's clock still
        link.watch(100.0)
        time.sleep(0.05)
    assert link.busy and not link.take_results() and link._gripper is first
