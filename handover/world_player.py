"""The simulated world played in real time on the bus: the camera and the person, for the
distributed bench and the closed-loop demo.

Why one module. ``handover bench --distributed`` and ``handover demo`` (closed loop) both run
the deployed services (planner, classifier, robot_sim, tasker: :data:`LOOP`) and play the
closed-loop person (:class:`handover.world.closed_loop.ClosedLoopWorld`) against them from this
process, as a camera and a person would: depth frames, camera info, body frames and the truth at
``camera_hz``, the person moved and contacts tested at :data:`WORLD_HZ` from the robot stand-in's
RobotState, the tasker's TrialRecords collected. Written once here, both measure the same thing.

Identities on the closed bus (shared/access.py): the operator (``cli``) sets the method; the
world joins as ``camera_replay``, the service it stands in for, so it may put the camera's keys
and its heartbeat (``status/camera_replay``): the panel's feed card then says which person is
on and what they do, and the services' clocks, which follow that heartbeat, stay on wall time
(the heartbeat says ``clock: wall``, rate 1), the base every stamp of a live run is in.

One trial (:meth:`WorldPlayer.trial`): switch the method (a ``set_method`` control), keep the
next person out of view (the camera sees an empty cell) until the robot is home and idle with no trial open (in view at rest,
the block at their side, they are a holding hand, and the executive would open a trial on it
that no one presents), then run the person on the monotonic clock until the tasker's TrialRecord comes (or the cap:
``max_trial_s`` plus :data:`handover.bench.EXTRA_S` after the person starts to offer). The row
is the lockstep bench's (``handover.bench.result_row``); TrialRecord times are on the tasker's
monotonic clock, which on one machine is this process's too.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import numpy as np

from handover.bench import EXTRA_S, BenchOptions, GoalWatch, Job, result_row
from handover.launcher import joining
from handover.shared import access, topics
from handover.shared.bus import Bus
from handover.shared.clock import RATE_KEY, SOURCE
from handover.shared.health import HealthMonitor
from handover.shared.messages import Control, RobotState, ServiceStatus, TaskerState, TrialRecord
from handover.shared.panda import Q_HOME
from handover.shared.settings import Settings
from handover.world.closed_loop import OPEN_S, RETRACT_AFTER_S, ClosedLoopWorld

LOOP = ("planner", "classifier", "robot_sim", "tasker")
"""The services a closed loop needs; the world stands in for camera_replay."""
HOME_TIMEOUT_S = 30.0
"""Longest wait between trials for the robot to be home and idle."""
WORLD_HZ = 50.0
"""How often the person moves and contacts are tested (the camera runs at ``camera_hz``)."""
CAMERA_HZ = 10.0
HEARTBEAT_S = 1.0
LEAVE_AFTER_S = RETRACT_AFTER_S + OPEN_S
"""A person who walks away after the handover leaves the view once the hand has drawn back from
the gripper and the fingers are open (``handover.world.closed_loop``'s retraction). Not later:
the robot can put the block down within a second more, and an empty hand still in view when the
trial closes, read as uncertain, opens a trial that aborts ``hand_gone_s`` later."""


class _Inputs:
    """What the world hears: the latest RobotState, the TrialRecords, the tasker's open trial."""

    def __init__(self, bus: Bus):
        self.lock = threading.Lock()
        self.robot: RobotState | None = None
        self.records: list[TrialRecord] = []
        self.trial_id = ""
        bus.subscribe(topics.ROBOT_STATE, self._robot)
        bus.subscribe(topics.TRIAL, self._record)
        bus.subscribe(topics.TASKER_STATE, self._tasker)

    def _robot(self, m: RobotState) -> None:
        with self.lock:
            self.robot = m

    def _record(self, m: TrialRecord) -> None:
        with self.lock:
            self.records.append(m)

    def _tasker(self, m: TaskerState) -> None:
        self.trial_id = m.trial_id


def at_home(robot: RobotState | None) -> bool:
    """The robot is idle at Q_HOME with nothing in the gripper: the next person may start."""
    return robot is not None and robot.mode == "idle" and float(np.abs(np.asarray(robot.q) - Q_HOME).max()) < 0.05 \
        and not robot.gripper_holding


class WorldPlayer:
    """The world's two sessions on the launcher's router and what they hear; use as a context
    manager. ``on_frame(msg)`` sees every camera message published (the demo's rerun feed)."""

    def __init__(self, settings: Settings, peers, camera_hz: float = CAMERA_HZ,
                 on_frame: Callable[[object], None] | None = None):
        self.settings, self.camera_hz, self.on_frame = settings, camera_hz, on_frame
        self.bus = Bus(joining(settings, peers), "world-operator")
        try:
            self.camera = Bus(joining(access.as_user(settings, SOURCE), peers), SOURCE)
        except BaseException:
            self.bus.close()
            raise
        self.camera.declare_alive()  # the panel lists the camera as up while the world plays it
        self.health = HealthMonitor(self.bus)
        self.inputs = _Inputs(self.bus)
        self.state = "starting"
        """What the heartbeat says (the panel's feed state)."""
        self.detail: dict = {}
        self._seq = 0
        self._started = time.monotonic()
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, name="world-heartbeat", daemon=True)
        self._beat.start()

    def __enter__(self) -> WorldPlayer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._beat.join(timeout=2 * HEARTBEAT_S)
        self.camera.close()
        self.bus.close()

    def _heartbeat(self) -> None:
        while not self._stop.is_set():
            c = self.camera.counters
            detail = {**self.detail, "published": self._seq, "clock": "wall", RATE_KEY: 1.0, "clock_steps": 0}
            try:
                self.camera.publish(topics.STATUS, ServiceStatus(
                    stamp_ns=time.time_ns(), cell=self.settings.cell, service=SOURCE, pid=os.getpid(),
                    uptime_s=time.monotonic() - self._started, state=self.state, msgs_in=c.msgs_in, msgs_out=c.msgs_out,
                    decode_errors=dict(c.decode_errors), last_error=c.last_error, detail=detail), service=SOURCE)
            except Exception as exc:  # the heartbeat must outlive a closing session
                c.error("ServiceStatus", f"{type(exc).__name__}: {exc}", decode_error=False)
            self._stop.wait(HEARTBEAT_S)

    def _publish(self, topic, msg) -> None:
        self.camera.publish(topic, msg)
        if self.on_frame is not None:
            self.on_frame(msg)

    def _frame(self, world: ClosedLoopWorld) -> None:
        stamp = time.time_ns()
        body = world.track(stamp)
        self._publish(topics.CAMERA_INFO, world.camera_info(stamp))
        self._publish(topics.BODY, body)
        self._publish(topics.DEPTH, world.depth(stamp, self._seq, body))
        self._seq += 1

    def _empty_frame(self, world: ClosedLoopWorld) -> None:
        """The camera on a cell with no one in view: its pose, no bodies, no depth reading."""
        stamp = time.time_ns()
        body = world.track(stamp).model_copy(update={"bodies": []})
        self._publish(topics.CAMERA_INFO, world.camera_info(stamp))
        self._publish(topics.BODY, body)
        self._publish(topics.DEPTH, world.depth(stamp, self._seq, body))
        self._seq += 1

    def trial(self, job: Job, options: BenchOptions, say: Callable[[str], None] = lambda _m: None,
              stop: threading.Event | None = None, leave: bool = False) -> dict:
        """One person against the deployed services; the bench's row (``frames``: this trial's).
        ``stop`` set: the trial ends at once, scored as far as it went. ``leave``: once the person
        has let go and drawn the hand back (:data:`LEAVE_AFTER_S`), they walk out of the camera's view
        (the demo: the next person steps up). The bench keeps them in view, as lockstep does;
        there an empty hand at the person's side, read as uncertain, can open a trial the moment
        the last one ends, which then aborts ``hand_gone_s`` later."""
        stopped = stop.is_set if stop is not None else (lambda: False)
        inputs, hz = self.inputs, self.camera_hz
        world = ClosedLoopWorld(job.condition, job.seed, job.index, frame_hz=hz, cell=self.settings.cell)
        self.bus.publish(topics.CONTROL, Control(stamp_ns=time.time_ns(), cell=self.settings.cell, action="set_method",
                                                 method=job.method))
        self.detail = {"person": job.index, "condition": job.condition, "seed": job.seed, "method": job.method}
        self.state = f"person {job.index} waits for the robot"
        seq0 = self._seq
        # the next person steps into view only once the robot is home and idle with no trial open:
        # a person in view at rest, the block at their side, is a holding hand to the executive,
        # which would open a trial on it that no one ever presents (it ran to its timeout, and the
        # next person's record was that one)
        deadline = time.monotonic() + HOME_TIMEOUT_S
        while time.monotonic() < deadline and not (at_home(inputs.robot) and not inputs.trial_id) and not stopped():
            self.camera.publish(topics.TRUTH, world.truth(time.time_ns()).model_copy(update={"hands": []}))
            self._empty_frame(world)  # the camera still sees the cell: the executive goes home on fresh perception only
            time.sleep(1.0 / hz)
        if not at_home(inputs.robot):
            say(f"{job.method} {job.condition} #{job.index}: the robot was not home after {HOME_TIMEOUT_S:.0f} s; starting anyway")
        with inputs.lock:
            seen = len(inputs.records)
        self.state = f"person {job.index} presents the block"
        t0 = time.monotonic()
        wall0 = time.perf_counter()
        cap = world.presenting_since() + options.max_trial_s + EXTRA_S
        next_frame = 0.0
        record = None
        goal = GoalWatch()
        t = 0.0
        let_go = False
        while t <= cap and not stopped():
            t = time.monotonic() - t0
            robot = inputs.robot
            world.update(t, robot)
            self.camera.publish(topics.TRUTH, world.truth(time.time_ns()))
            if robot is not None:
                world.check_contact(t, robot.q, robot.gripper_width)
                goal.observe(t, robot.object_attached and world.let_go(t), robot.object_position)
            if not let_go and world.let_go(t):
                let_go = True
                self.state = f"person {job.index} let go of the block"
            if t >= next_frame:
                if leave and world.released_at is not None and t >= world.released_at + LEAVE_AFTER_S:
                    self._empty_frame(world)
                else:
                    self._frame(world)
                next_frame += 1.0 / hz
            with inputs.lock:
                if len(inputs.records) > seen:
                    record = inputs.records[seen]
            if record is not None:
                break
            time.sleep(max(0.0, 1.0 / WORLD_HZ - (time.monotonic() - t0 - t)))
        time.sleep(0.2)
        t_end = time.monotonic() - t0
        world.update(t_end, inputs.robot)
        self.state = f"person {job.index}: {record.outcome if record is not None else 'no trial record'}"
        return result_row(job, record, world, t_end, time.perf_counter() - wall0, options, goal,
                          {"frames": self._seq - seq0, "ticks": 0}, clock_offset=t0)
