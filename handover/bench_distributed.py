"""``handover bench --distributed``: closed-loop trials through the deployed processes, over Zenoh.

The lockstep bench calls the cores directly on a simulated clock. This mode checks that its
figures hold in the system as deployed: the planner, classifier, robot stand-in and tasker run
as their own processes (``handover.launcher``, the same as ``handover up``), and this process
plays the world in real time on the monotonic clock, as a camera and a person would. It
publishes depth frames, camera info, body frames and the truth at ``camera_hz``, reads the
robot stand-in's RobotState to move the person (let go, flinch) and to test contacts, and
collects the tasker's TrialRecords. Between trials it waits for the robot to be back home (the
executive goes home by itself once no one presents a block) with the next person standing at
rest, switches the method with a ``set_method`` control, and starts the next person.

Every row has the lockstep bench's fields (``handover.bench.result_row``), so the two modes
print the same tables; times in the TrialRecord are on the tasker's monotonic clock, which on
one machine is this process's too.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from handover.bench import DEFAULT_OPTIONS, EXTRA_S, BenchOptions, GoalWatch, Job, jobs, result_row
from handover.launcher import Launcher, await_alive, joining, section_env, supervise
from handover.shared import access, topics
from handover.shared.bus import Bus, wait_for
from handover.shared.health import HealthMonitor
from handover.shared.messages import Control, RobotState, TrialRecord
from handover.shared.panda import Q_HOME
from handover.shared.settings import Settings
from handover.world.closed_loop import ClosedLoopWorld

LOOP = ("planner", "classifier", "robot_sim", "tasker")
STARTUP_TIMEOUT_S = 90.0
HOME_TIMEOUT_S = 30.0
"""Longest wait between trials for the robot to be home and idle."""
WORLD_HZ = 50.0
"""How often the person moves and contacts are tested (the camera runs at ``camera_hz``)."""
CAMERA_HZ = 10.0


def _env(settings: Settings, options: BenchOptions) -> dict[str, str]:
    tasker = settings.tasker.model_copy(update={"trial_timeout_s": options.max_trial_s, "scenario": "closed-loop"})
    sections = {"tasker": tasker, "planner": settings.planner, "classifier": settings.classifier,
                "robot_sim": settings.robot_sim}
    return section_env(sections, "WARNING")


class _Inputs:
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

    def _tasker(self, m) -> None:
        self.trial_id = m.trial_id


def run_distributed(methods, conditions, trials: int, seed: int, options: BenchOptions = DEFAULT_OPTIONS,
                    settings: Settings | None = None, progress: Callable[[dict], None] | None = None,
                    log: Callable[[str], None] | None = None, camera_hz: float = CAMERA_HZ, first: int = 0) -> dict:
    """Run the jobs one after another through the real processes; rows and meta as run_bench
    (trials ``first`` on, as ``bench.jobs``)."""
    settings = settings or Settings()
    say = log or (lambda _m: None)
    todo = jobs(methods, conditions, trials, seed, first)
    launcher = Launcher(settings, LOOP, env=_env(settings, options))
    stop = threading.Event()
    rows: list[dict] = []
    t_start = time.perf_counter()
    runner = supervise(launcher, stop)
    try:
        peers = list(launcher.endpoints.values())
        # two identities on the closed bus (shared/access.py): the operator (cli) sets the method,
        # the simulated world stands in for the camera (camera_replay) and publishes what it would
        with Bus(joining(settings, peers), "bench") as bus, \
                Bus(joining(access.as_user(settings, "camera_replay"), peers), "bench-camera") as camera:
            health = HealthMonitor(bus)
            inputs = _Inputs(bus)
            say(f"starting {', '.join(LOOP)}")
            await_alive(health, LOOP, STARTUP_TIMEOUT_S)
            if not wait_for(lambda: inputs.robot is not None, 10.0):
                raise RuntimeError("robot_sim publishes no RobotState")
            for job in todo:
                row = _trial(bus, camera, inputs, job, options, settings, camera_hz, say)
                rows.append(row)
                if progress is not None:
                    progress(row)
    finally:
        stop.set()
        runner.join(timeout=20)
    wall = time.perf_counter() - t_start
    sim = sum(r["sim_s"] for r in rows)
    return {"rows": rows, "meta": {
        "mode": "distributed", "methods": list(methods), "conditions": list(conditions), "trials": trials, "seed": seed,
        "camera_hz": camera_hz, "max_trial_s": options.max_trial_s, "handoversim_timeout_s": options.handoversim_timeout_s,
        "simulated_s": round(sim, 1), "wall_s": round(wall, 1), "realtime_factor": round(sim / wall, 2) if wall else None,
        "per_worker_realtime_factor": round(sim / max(sum(r["wall_s"] for r in rows), 1e-9), 2)}}


def _publish_frame(bus: Bus, world: ClosedLoopWorld, seq: int) -> None:
    stamp = time.time_ns()
    body = world.track(stamp)
    bus.publish(topics.CAMERA_INFO, world.camera_info(stamp))
    bus.publish(topics.BODY, body)
    bus.publish(topics.DEPTH, world.depth(stamp, seq, body))


def _at_home(robot: RobotState | None) -> bool:
    return robot is not None and robot.mode == "idle" and float(np.abs(np.asarray(robot.q) - Q_HOME).max()) < 0.05 \
        and not robot.gripper_holding


def _trial(bus: Bus, camera: Bus, inputs: _Inputs, job: Job, options: BenchOptions, settings: Settings, camera_hz: float,
           say: Callable[[str], None]) -> dict:
    world = ClosedLoopWorld(job.condition, job.seed, job.index, frame_hz=camera_hz, cell=settings.cell)
    bus.publish(topics.CONTROL, Control(stamp_ns=time.time_ns(), cell=settings.cell, action="set_method", method=job.method))
    # the next person waits at rest (their clock held at 0) until the robot is home and idle
    deadline = time.monotonic() + HOME_TIMEOUT_S
    seq = 0
    while time.monotonic() < deadline and not (_at_home(inputs.robot) and not inputs.trial_id):
        world.update(0.0, inputs.robot)
        camera.publish(topics.TRUTH, world.truth(time.time_ns()))
        _publish_frame(camera, world, seq)
        seq += 1
        time.sleep(1.0 / camera_hz)
    if not _at_home(inputs.robot):
        say(f"{job.method} {job.condition} #{job.index}: the robot was not home after {HOME_TIMEOUT_S:.0f} s; starting anyway")
    with inputs.lock:
        seen = len(inputs.records)
    t0 = time.monotonic()
    wall0 = time.perf_counter()
    cap = world.presenting_since() + options.max_trial_s + EXTRA_S
    next_frame = 0.0
    record = None
    goal = GoalWatch()
    t = 0.0
    while t <= cap:
        t = time.monotonic() - t0
        robot = inputs.robot
        world.update(t, robot)
        camera.publish(topics.TRUTH, world.truth(time.time_ns()))
        if robot is not None:
            world.check_contact(t, robot.q, robot.gripper_width)
            goal.observe(t, robot.object_attached and world.let_go(t), robot.object_position)
        if t >= next_frame:
            _publish_frame(camera, world, seq)
            seq += 1
            next_frame += 1.0 / camera_hz
        with inputs.lock:
            if len(inputs.records) > seen:
                record = inputs.records[seen]
        if record is not None:
            break
        time.sleep(max(0.0, 1.0 / WORLD_HZ - (time.monotonic() - t0 - t)))
    time.sleep(0.2)
    t_end = time.monotonic() - t0
    world.update(t_end, inputs.robot)
    return result_row(job, record, world, t_end, time.perf_counter() - wall0, options, goal,
                      {"frames": seq, "ticks": 0}, clock_offset=t0)
