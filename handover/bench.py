"""``handover bench``: closed-loop trials in lockstep on a simulated clock (the paper's Table I / II).

Composition only, like the demo: the real cores, called in the order their shells would call
them, with the simulated clock standing in for the bus and the wall clock. One trial:

    every tick (the executive's 10 Hz, 0.1 s of simulated time):
      world.update(t, robot state)       the person moves and reacts (handover.world.closed_loop)
      robot_sim.observe_truth(truth)     the stand-in decides grasps from the truth
      camera tick (``camera_hz``):       world.track -> BodyFrame, world.depth -> DepthFrame,
                                         Classifier.classify (onnxruntime) -> GraspEstimates
      Executive.tick(observation, t)     -> RobotCommands to robot_sim, PlanRequests to
                                         Planner.plan (the reply arrives at the next tick,
                                         as it would over the bus: a plan takes ~30 ms, a
                                         tick 100 ms), TrialRecords
      robot_sim.step(0.01) x 10          the arm at 100 Hz; after each step the GoalWatch
                                         looks at the held block, and every fifth the world
                                         tests the robot against the person (contacts)

Why the camera runs slower than the Kinect's 30 fps here: the executive reads only the latest
estimate each tick, so classifying every 30 fps frame would triple the cost for nothing it
uses, and rendering plus classifying a frame (~15 ms on this machine) is what bounds the bench's
speed. ``camera_hz`` (default 5 Hz) is the classifier's cadence on the simulated clock; the
estimates it makes stay fresh for the executive's ``perception_timeout_s`` (0.3 s), exactly as
a slower camera's would. The body tracker's error model is rescaled to the same rate.

Outcomes. The tasker's TrialRecord gives the paper's metrics. Beside it every trial gets
HandoverSim's outcome (Chao et al., ICRA 2022, as its ``HandoverStatusEnv.check_status`` in
NVlabs/handover-sim decides it), judged from the world's side, the first of:

- ``contact``: any robot link touches any part of the person, at a force threshold of 0 (the
  world records every touch, arm links included: ``ClosedLoopWorld.touches``);
- ``drop``: the block, let go of, reaches the table before the handover succeeded;
- ``success``: the robot alone holds the block (the person has let go of it) inside the goal
  region, a sphere of 15 cm radius about the block's place at the drop pose, for 0.1 s
  (:class:`GoalWatch`, checked every robot step);
- ``timeout``: none of those within 13 s of the start of the episode, when the person starts to
  offer the block (HandoverSim's clock starts with the human motion, not with a detection).

At a tie a failure comes first, as in ``check_status``, which returns a failure before it looks
at the goal.

Reproducibility: a trial's person, subject, camera noise and tracker are fixed by
``(seed, index)``; the planner's sampler is seeded once per worker process and its budgets are
wall-clock, so two runs agree in distribution, not to the bit.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from handover.services.classifier.core import Classifier
from handover.services.classifier.model import GraspModel
from handover.services.planner.core import Q_DROP, Planner
from handover.services.robot_sim.core import RobotSim
from handover.services.tasker.core import Executive, Observation, PlanReply, Seen
from handover.shared.cpu import one_blas_thread
from handover.shared.messages import PlanRequest, RobotCommand, TaskerState, TrialRecord
from handover.shared.panda import tcp_pose
from handover.shared.settings import Settings
from handover.world.closed_loop import ClosedLoopWorld

METHODS = ("ours", "simple", "handpose")
TICK_S = 0.1
ROBOT_STEPS = 10
CONTACT_EVERY = 5
"""Contacts are tested every fifth robot step (20 Hz): on the approach and while the fingers
close (about 0.1 m/s) the gripper moves 5 mm between tests, and a touch lasts longer."""
HANDOVERSIM_TIMEOUT_S = 13.0
"""HandoverSim's time limit for a handover, from the start of the episode (``_max_episode_time``)."""
GOAL_RADIUS_M = 0.15
"""HandoverSim's goal region: a sphere of this radius (``_goal_radius``)..."""
GOAL_HOLD_S = 0.1
"""...in which the robot must hold the object this long (``_success_time_threshold``)."""
GOAL_CENTRE = tcp_pose(Q_DROP)[:3, 3]
"""The goal's centre: where the held block is (between the pads, at the TCP) at the drop pose.
HandoverSim puts its goal at a fixed point beside the robot; ours is the one place the
executive carries a block to, so that reaching it with the block is what success means."""
DROP_TOLERANCE_M = 0.05
"""A block counts as put down at the drop pose within this (m, horizontal) of the TCP there."""
MAX_TRIAL_S = 40.0
"""The executive's trial timeout in the bench (the paper's slowest method averaged 36 s)."""
EXTRA_S = 8.0
"""Simulated time allowed before the first detection and after the trial's end."""
DROP_XY = tcp_pose(Q_DROP)[:2, 3]


class GoalWatch:
    """HandoverSim's success test, run beside a trial: the block held by the robot inside the
    goal sphere for ``hold_s`` without a break. ``success_at`` is when that first came true."""

    def __init__(self, centre: np.ndarray = GOAL_CENTRE, radius: float = GOAL_RADIUS_M, hold_s: float = GOAL_HOLD_S):
        self.centre, self.radius, self.hold_s = np.asarray(centre, dtype=float), radius, hold_s
        self.inside_since: float | None = None
        self.success_at: float | None = None

    def observe(self, t: float, attached: bool, position) -> None:
        """The robot at time ``t`` (s, world clock): holding the block on its own (the gripper
        has it and the person let go: HandoverSim looks at the goal only once the human has
        released the object) or not, and where the block is."""
        if self.success_at is not None:
            return
        if attached and position is not None and float(np.linalg.norm(np.asarray(position) - self.centre)) < self.radius:
            if self.inside_since is None:
                self.inside_since = t
            if t - self.inside_since >= self.hold_s - 1e-9:
                self.success_at = t
        else:
            self.inside_since = None


@dataclass(frozen=True)
class BenchOptions:
    camera_hz: float = 5.0
    max_trial_s: float = MAX_TRIAL_S
    handoversim_timeout_s: float = HANDOVERSIM_TIMEOUT_S


DEFAULT_OPTIONS = BenchOptions()


@dataclass
class Job:
    method: str
    condition: str
    index: int
    seed: int


class Engines:
    """What a worker loads once and keeps: the ONNX model and the planner."""

    def __init__(self, settings: Settings):
        self.settings = settings
        one_blas_thread()  # two workers share two cores: see handover.shared.cpu
        self.model = GraspModel.load(settings.classifier.model) if settings.classifier.model else GraspModel.load()
        self.planner = Planner(settings.planner)


def run_trial(job: Job, engines: Engines, options: BenchOptions = DEFAULT_OPTIONS,
              plant: Callable[[float, RobotSim], None] | None = None) -> dict:
    """One closed-loop trial; its result as a JSON-ready dict (see :func:`handoversim_outcome`).

    ``plant`` (tests) is called after every tick with the time and the robot stand-in, so a test
    can force the arm somewhere (a planted contact)."""
    wall0 = time.perf_counter()
    s = engines.settings
    tasker = s.tasker.model_copy(update={"trial_timeout_s": options.max_trial_s, "method": job.method,
                                         "scenario": job.condition})
    world = ClosedLoopWorld(job.condition, job.seed, job.index, frame_hz=options.camera_hz, cell=s.cell)
    robot = RobotSim(s.robot_sim)
    execu = Executive(tasker, cell=s.cell, method=job.method, scenario=job.condition)
    clf = Classifier(engines.model, s.classifier)
    every = max(1, round(1.0 / (options.camera_hz * TICK_S)))
    obs = Observation()
    replies: list[PlanReply] = []
    record: TrialRecord | None = None
    goal = GoalWatch()
    plan_s: list[float] = []
    contact_ops: list[str] = []
    classify_s = 0.0
    frames = 0
    t_cap = world.presenting_since() + options.max_trial_s + EXTRA_S
    k = 0
    t = 0.0
    while t <= t_cap:
        t = k * TICK_S
        stamp = round(t * 1e9)
        state = robot.state(stamp, s.cell)
        world.update(t, state)
        truth = world.truth(stamp)
        robot.observe_truth(truth)
        if k % every == 0:
            c0 = time.perf_counter()
            body = world.track(stamp)
            info = world.camera_info(stamp)
            depth = world.depth(stamp, frames, body)
            for est in clf.classify(depth, body, info):
                obs.estimates[est.side] = Seen(est, t)
            obs.body, obs.camera = Seen(body, t), info
            classify_s += time.perf_counter() - c0
            frames += 1
        obs.robot, obs.truth = Seen(state, t), Seen(truth, t)
        obs.plan_replies, replies = replies, []
        for msg in execu.tick(obs, t):
            if isinstance(msg, TaskerState):  # reaches the robot's watchdog, with the speed limit near the person
                robot.executive_alive(msg.speed_limit)
            elif isinstance(msg, RobotCommand):
                robot.command(msg)
            elif isinstance(msg, PlanRequest):
                p0 = time.perf_counter()
                try:
                    replies.append(PlanReply(msg.request_id, engines.planner.plan(msg)))
                except ValueError as exc:  # the planner's service answers these as errors too
                    replies.append(PlanReply(msg.request_id, None, str(exc)))
                plan_s.append(time.perf_counter() - p0)
            elif isinstance(msg, TrialRecord):
                record = msg
        obs.controls = []
        for i in range(ROBOT_STEPS):
            robot.step(TICK_S / ROBOT_STEPS)
            t_step = t + (i + 1) * TICK_S / ROBOT_STEPS
            goal.observe(t_step, robot.attached and world.let_go(t_step), robot.object_position)
            if i % CONTACT_EVERY == CONTACT_EVERY - 1:
                before = len(world.touches)
                world.check_contact(t_step, robot.q, robot.width)
                if len(world.touches) > before:
                    contact_ops.append(execu.trace[-1].operator if execu.trace else "")
        if plant is not None:
            plant(t, robot)
        k += 1
        if record is not None:
            break
    t_end = k * TICK_S
    world.update(t_end, robot.state(round(t_end * 1e9), s.cell))  # see where the block went
    wall = time.perf_counter() - wall0
    return result_row(job, record, world, t_end, wall, options, goal, {
        "frames": frames, "classify_wall_s": round(classify_s, 3), "plans": len(plan_s),
        "plan_wall_s": round(sum(plan_s), 3), "ticks": k, "contact_operators": contact_ops,
        "slowed_s": round(robot.slowed_s, 2)})


def result_row(job: Job, record: TrialRecord | None, world: ClosedLoopWorld, sim_s: float, wall_s: float,
               options: BenchOptions, goal: GoalWatch, cost: dict, clock_offset: float = 0.0) -> dict:
    """The trial's row: the TrialRecord's metrics, the world's account, HandoverSim's outcome
    (``handoversim``, ``handoversim_time_s`` from the episode's start, and for a contact
    ``handoversim_touch``: when, which robot link, which body part). ``clock_offset``: the
    executive's clock at the world's time 0 (distributed runs)."""
    rec = record.model_dump(mode="json", exclude={"stamp_ns", "cell"}) if record is not None else {"outcome": "not_started"}
    detected = None
    if record is not None and record.trial_duration_s is not None:
        detected = (record.stamp_ns / 1e9) - clock_offset - record.trial_duration_s
    start = world.offering_since()
    hs, hs_t = handoversim_outcome(world, goal, start, options.handoversim_timeout_s)
    touch = world.touches[0] if hs == "contact" else None
    return {
        "method": job.method, "condition": job.condition, "index": job.index, "seed": job.seed,
        **{("tasker_outcome" if k == "outcome" else k): v for k, v in rec.items()},
        "handoversim": hs, "handoversim_time_s": hs_t,
        "handoversim_touch": None if touch is None else {"t": round(touch.t - start, 2), "link": touch.link, "part": touch.part},
        "world_contacts": world.contacts, "arm_contacts": world.arm_contacts,
        "touches": [(round(x.t - start, 2), x.link, x.part) for x in world.touches][:40],
        "block_at_drop": block_at_drop(world), "episode_start_s": round(start, 3), "detected_at_s": detected,
        "sim_s": round(sim_s, 2), "wall_s": round(wall_s, 3),
        "person": world.summary(), "events": [(round(e.t, 2), e.what) for e in world.events][:40], **cost,
    }


def block_at_drop(world: ClosedLoopWorld) -> bool:
    """The robot put the block down within DROP_TOLERANCE_M of the drop pose (horizontally)."""
    landed = world.landed
    return landed is not None and float(np.linalg.norm(landed[:2] - DROP_XY)) <= DROP_TOLERANCE_M


_PRECEDENCE = {"contact": 0, "drop": 1, "success": 2}
"""At the same instant a failure decides before success (``check_status`` returns a failure
before it looks at the goal)."""


def handoversim_outcome(world: ClosedLoopWorld, goal: GoalWatch, start: float, timeout_s: float) -> tuple[str, float]:
    """(outcome, seconds from the episode's ``start``, world time): the first of contact (the
    first touch of the robot on the person), drop (the let-go block reaching the table) and
    success (``goal.success_at``) within ``timeout_s`` of ``start``; else timeout, at
    ``timeout_s``. See the module docstring."""
    candidates = []
    if world.touches:
        candidates.append((world.touches[0].t, _PRECEDENCE["contact"], "contact"))
    if world.dropped_at is not None:
        candidates.append((world.dropped_at, _PRECEDENCE["drop"], "drop"))
    if goal.success_at is not None:
        candidates.append((goal.success_at, _PRECEDENCE["success"], "success"))
    candidates.sort()
    if candidates and candidates[0][0] - start <= timeout_s:
        return candidates[0][2], round(candidates[0][0] - start, 2)
    return "timeout", round(timeout_s, 2)


def jobs(methods, conditions, trials: int, seed: int, first: int = 0) -> list[Job]:
    """Every (method, condition, trial) with the same persons for every method: trial i of a
    condition is the same subject, grasp and behaviour whichever method meets it. Trials
    ``first`` to ``first + trials - 1``."""
    return [Job(m, c, i, seed) for c in conditions for i in range(first, first + trials) for m in methods]


_ENGINES: Engines | None = None


def _init(settings_json: str) -> None:
    global _ENGINES
    _ENGINES = Engines(Settings.model_validate_json(settings_json))


def _work(args) -> dict:
    job, options = args
    return _guarded(job, _ENGINES, options)


def _guarded(job: Job, engines: Engines, options: BenchOptions) -> dict:
    """run_trial, with a trial that raises kept as an ``error`` row (with the reason) rather
    than ending a run of hundreds: the tables count it, and the reason says what to fix."""
    try:
        return run_trial(job, engines, options)
    except Exception as exc:  # noqa: BLE001 - any bug in one trial must not lose the others
        return {"method": job.method, "condition": job.condition, "index": job.index, "seed": job.seed,
                "tasker_outcome": "error", "handoversim": "error", "error": f"{type(exc).__name__}: {exc}",
                "handoversim_time_s": None, "handoversim_touch": None, "world_contacts": 0, "arm_contacts": 0,
                "touches": [], "block_at_drop": False, "sim_s": 0.0, "wall_s": 0.0,
                "person": {}, "events": [], "contact_operators": []}


def run(jobs_: list[Job], settings: Settings | None = None, workers: int = 2,
        options: BenchOptions = DEFAULT_OPTIONS) -> Iterator[dict]:
    """Run ``jobs_`` over ``workers`` processes (1: in this process); rows as trials finish."""
    settings = settings or Settings()
    if workers <= 1:
        engines = Engines(settings)
        for j in jobs_:
            yield _guarded(j, engines, options)
        return
    ctx = mp.get_context("fork")
    with ctx.Pool(workers, initializer=_init, initargs=(settings.model_dump_json(),)) as pool:
        yield from pool.imap_unordered(_work, [(j, options) for j in jobs_])


def run_bench(methods, conditions, trials: int, seed: int, workers: int = 2, options: BenchOptions = DEFAULT_OPTIONS,
              settings: Settings | None = None, progress: Callable[[dict], None] | None = None) -> dict:
    """Every job, the rows in job order, and the run's speed: simulated seconds over wall
    seconds for the whole run (``realtime_factor``) and per worker (sum of each trial's own)."""
    todo = jobs(methods, conditions, trials, seed)
    t0 = time.perf_counter()
    rows = []
    for row in run(todo, settings, workers, options):
        rows.append(row)
        if progress is not None:
            progress(row)
    wall = time.perf_counter() - t0
    order = {(j.method, j.condition, j.index): k for k, j in enumerate(todo)}
    rows.sort(key=lambda r: order[(r["method"], r["condition"], r["index"])])
    sim = sum(r["sim_s"] for r in rows)
    return {
        "rows": rows,
        "meta": {"methods": list(methods), "conditions": list(conditions), "trials": trials, "seed": seed,
                 "workers": workers, "camera_hz": options.camera_hz, "max_trial_s": options.max_trial_s,
                 "handoversim_timeout_s": options.handoversim_timeout_s, "simulated_s": round(sim, 1),
                 "wall_s": round(wall, 1), "realtime_factor": round(sim / wall, 1) if wall > 0 else None,
                 "per_worker_realtime_factor": round(sim / max(sum(r["wall_s"] for r in rows), 1e-9), 1)},
    }
