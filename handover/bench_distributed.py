"""``handover bench --distributed``: closed-loop trials through the deployed processes, over Zenoh.

The lockstep bench calls the cores directly on a simulated clock. This mode checks that its
figures hold in the system as deployed: the planner, classifier, robot stand-in and tasker run
as their own processes (``handover.launcher``, the same as ``handover up``), and this process
plays the world in real time on the monotonic clock, as a camera and a person would. It
publishes depth frames, camera info, body frames and the truth at ``camera_hz``, reads the
robot stand-in's RobotState to move the person (let go, flinch) and to test contacts, and
collects the tasker's TrialRecords. Between trials it waits for the robot to be back home (the
executive goes home by itself once no one presents a block) with the next person out of view,
switches the method with a ``set_method`` control, and starts the next person.

Every row has the lockstep bench's fields (``handover.bench.result_row``), so the two modes
print the same tables; times in the TrialRecord are on the tasker's monotonic clock, which on
one machine is this process's too. The world player itself (its sessions, one trial) lives in
:mod:`handover.world_player`, which the closed-loop demo shares.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from handover.bench import DEFAULT_OPTIONS, BenchOptions, jobs
from handover.launcher import Launcher, await_alive, section_env, supervise
from handover.shared.bus import wait_for
from handover.shared.settings import Settings
from handover.world_player import CAMERA_HZ, HOME_TIMEOUT_S, LOOP, WORLD_HZ, WorldPlayer

__all__ = ["CAMERA_HZ", "HOME_TIMEOUT_S", "LOOP", "STARTUP_TIMEOUT_S", "WORLD_HZ", "run_distributed"]
STARTUP_TIMEOUT_S = 90.0


def _env(settings: Settings, options: BenchOptions) -> dict[str, str]:
    tasker = settings.tasker.model_copy(update={"trial_timeout_s": options.max_trial_s, "scenario": "closed-loop"})
    sections = {"tasker": tasker, "planner": settings.planner, "classifier": settings.classifier,
                "robot_sim": settings.robot_sim}
    return section_env(sections, "WARNING")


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
        with WorldPlayer(settings, launcher.endpoints.values(), camera_hz) as world:
            say(f"starting {', '.join(LOOP)}")
            await_alive(world.health, LOOP, STARTUP_TIMEOUT_S)
            if not wait_for(lambda: world.inputs.robot is not None, 10.0):
                raise RuntimeError("robot_sim publishes no RobotState")
            for job in todo:
                row = world.trial(job, options, say)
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
