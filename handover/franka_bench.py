"""``handover franka bench``: the Franka driver on franky-sim, measured from the bus.

Real processes, as deployed: franky-sim (a simulated FR3 over MuJoCo, headless, on a free
loopback address) and ``python -m handover.services.franka`` with its own Zenoh session; this
process is a bus peer that commands and watches, as the executive would. Every figure comes from
the RobotStates the driver publishes, on this process's clock:

- ``tracking``: trajectories timed as the planner times them (``planner.timing.parameterize``,
  within the FR3's limits as franky caps them), executed; each RobotState while the plan runs
  (``trajectory_progress`` still advancing) is compared with the plan at that progress:
  max and RMS over joints and states, rad. The driver's own figure (it compares every tick,
  in the robot's time) is reported beside it.
- ``estop``: a trajectory under way (at ``ESTOP_AT`` of its duration), an estop command goes
  out; figures from that publish to the first RobotState in mode ``estopped`` and to the first
  with every joint slower than ``still_rad_s`` (then it is checked to stay put for
  ``STAY_S``). The speed at the estop is reported: stopping is physics, not only latency.
- ``panel_estop``: the deployed path, end to end. A second composition on the same franky-sim,
  started as ``handover up --only franka,panel`` starts it (:class:`handover.launcher.Launcher`:
  the bus router in this process on TLS, each service its own process joining it as its own
  user with the generated credentials, verifying the router with the generated CA); this
  process joins as the ``cli`` user, sends the trajectories and watches. With the arm under
  way (at ``ESTOP_AT`` of a trajectory), an HTTP client POSTs ``/api/estop`` (no token: the
  panel's e-stop needs none); figures from the moment the POST goes out to (a) the first
  RobotState in mode ``stopping`` or ``estopped`` (the driver took the stop and began it) and
  (b) the first with every joint slower than ``still_rad_s`` (standing still), checked to
  stay put for ``STAY_S``. Beside (b), each stop's physical minimum: the fastest joint's speed
  at the POST over its acceleration limit (what no software can beat, jerk aside). The latch
  is cleared with the panel's authorised ``reset`` between trials. The issue's target, p99 <=
  ``TARGET_P99_MS``, is judged on (a); (b) is reported against the physics.
- ``rate``: RobotStates per second over the run, and the slowest one-second window.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid

import httpx
import numpy as np

from handover.frankysim import STILL_RAD_S, FrankySim, driver_env
from handover.services.planner.timing import parameterize
from handover.shared import topics
from handover.shared.bus import Bus, free_port, free_port_block, wait_for
from handover.shared.messages import RobotCommand, RobotState, Trajectory
from handover.shared.motion import sample
from handover.shared.panda import FR3_LIMITS, PANDA_LIMITS
from handover.shared.settings import BusSettings, Settings

ESTOP_AT = 0.4
"""An estop goes out this far into its trajectory (the arm near full speed)."""
STAY_S = 0.3
"""After standing still, the arm must stay within STAY_RAD of where it stopped for this long."""
STAY_RAD = 0.005
LIMITS = FR3_LIMITS.scaled(1.0, PANDA_LIMITS)
"""The FR3's limits within franky's caps (its defaults are the Panda's): what the driver checks."""
TRACK_OFFSETS = (
    (0.5, 0.3, -0.3, 0.4, 0.3, -0.3, 0.5),
    (-0.6, -0.2, 0.4, -0.3, -0.4, 0.4, -0.6),
    (0.3, 0.5, 0.2, 0.5, -0.3, 0.3, 0.9),
)
"""Goals of the tracking runs, relative to franky-sim's start pose (all within the FR3's range)."""
ESTOP_SWING = np.array([1.0, 0.3, 0.0, 0.3, 0.0, 0.0, 0.0])
"""The estop runs swing this far and back, alternately."""
TARGET_P99_MS = 50.0
"""The issue's e-stop target (p99), judged on the panel's POST to the stop begun."""
PANEL_SERVICES = ("franka", "panel")
PANEL_TRIALS = 20
"""E-stops through the panel by default (each about 3 s: out, stop, reset, back)."""


def _stats_ms(values_s: list[float]) -> dict | None:
    if not values_s:
        return None
    a = np.asarray(values_s) * 1e3
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2),
            "max_ms": round(float(a.max()), 2), "min_ms": round(float(a.min()), 2)}


class _Watch:
    """Every RobotState with its arrival time, and the driver's heartbeat."""

    def __init__(self):
        self.lock = threading.Lock()
        self.states: list[tuple[float, RobotState]] = []
        self.status = None

    def on_state(self, s: RobotState) -> None:
        with self.lock:
            self.states.append((time.perf_counter(), s))

    def last(self) -> RobotState | None:
        with self.lock:
            return self.states[-1][1] if self.states else None

    def since(self, k: int) -> list[tuple[float, RobotState]]:
        with self.lock:
            return self.states[k:]

    def count(self) -> int:
        with self.lock:
            return len(self.states)


def _start_driver(cell: str, port: int, host: str) -> subprocess.Popen:
    env = {**os.environ, "HANDOVER_CELL": cell, "HANDOVER_BUS__LISTEN": f'["tcp/127.0.0.1:{port}"]', "HANDOVER_BUS__CONNECT": "[]",
           "HANDOVER_BUS__MULTICAST_SCOUTING": "false", "HANDOVER_HEARTBEAT_S": "0.5", "HANDOVER_TELEMETRY__SINK": "off",
           **driver_env(host)}
    return subprocess.Popen([sys.executable, "-m", "handover.services.franka"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


class _Bench:
    def __init__(self, bus: Bus, watch: _Watch, cell: str, say):
        self.bus, self.watch, self.cell, self.say, self.n = bus, watch, cell, say, 0

    def send(self, kind: str, **kw) -> str:
        self.n += 1
        cid = f"bench-{kind}-{self.n}"
        self.bus.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=time.time_ns(), cell=self.cell, command_id=cid, kind=kind, **kw))
        return cid

    def plan(self, *goals) -> Trajectory:
        q = np.array(self.watch.last().q)
        self.n += 1
        return parameterize(np.array([q, *goals]), max_velocity=LIMITS.v_max, max_acceleration=LIMITS.a_max,
                            trajectory_id=f"bench-{self.n}")

    def run(self, traj: Trajectory) -> tuple[str, int]:
        k = self.watch.count()
        cid = self.send("trajectory", trajectory=traj)
        if not wait_for(lambda: self._seen(cid, k), 5, 0.002):
            raise RuntimeError(f"the driver did not take {traj.trajectory_id}: {self.watch.last().rejected_reason}")
        return cid, k

    def _seen(self, cid: str, k: int) -> bool:
        s = self.watch.last()
        if s.rejected_command_id == cid:
            raise RuntimeError(f"the driver refused {cid}: {s.rejected_reason}")
        return s.last_command_id == cid and any(st.mode == "executing" for _t, st in self.watch.since(k))

    def idle(self, timeout: float) -> bool:
        return wait_for(lambda: self.watch.last().mode == "idle", timeout, 0.005)


def tracking(b: _Bench, q0: np.ndarray) -> dict:
    errs, per = [], []
    paths = [[q0 + np.asarray(o)] for o in TRACK_OFFSETS] + [[q0 + 0.5 * np.asarray(TRACK_OFFSETS[0]), q0]]
    for path in paths:
        traj = b.plan(*path)
        cid, k = b.run(traj)
        if not b.idle(traj.duration + 10):
            raise RuntimeError(f"{traj.trajectory_id} did not finish: {b.watch.last()}")
        t, P, V = np.asarray(traj.times), np.asarray(traj.positions), np.asarray(traj.velocities)
        mine, last = [], -1.0
        for _t, s in b.watch.since(k):
            if s.trajectory_id != traj.trajectory_id or s.mode != "executing" or s.trajectory_progress <= last:
                continue
            last = s.trajectory_progress
            ref, _ = sample(t, P, V, t[0] + s.trajectory_progress * (t[-1] - t[0]))
            mine.append(np.abs(np.asarray(s.q) - ref))
        end = b.watch.last()
        m = np.array(mine)
        errs.append(m)
        completed = end.trajectory_progress == 1.0 and end.rejected_command_id != cid
        per.append({"trajectory": traj.trajectory_id, "duration_s": round(traj.duration, 3), "states": len(mine),
                    "peak_speed_rad_s": round(float(np.abs(V).max()), 3),
                    "max_rad": round(float(m.max()), 5), "rms_rad": round(float(np.sqrt(np.mean(m ** 2))), 5),
                    "end_error_rad": round(float(np.abs(np.asarray(end.q) - P[-1]).max()), 5),
                    "completed": completed,
                    "why_not": None if completed else (end.rejected_reason if end.rejected_command_id == cid else end.error) or None})
        b.say(f"tracked {traj.trajectory_id}: {per[-1]['duration_s']} s, max {per[-1]['max_rad']} rad, rms {per[-1]['rms_rad']} rad")
    a = np.concatenate(errs)
    return {"max_rad": round(float(a.max()), 5), "rms_rad": round(float(np.sqrt(np.mean(a ** 2))), 5), "states": int(len(a)),
            "trajectories": per}


def estops(b: _Bench, q0: np.ndarray, n: int) -> dict:
    to_mode, to_still, speeds, stayed, missed = [], [], [], 0, 0
    for i in range(n):
        goal = q0 + (ESTOP_SWING if i % 2 == 0 else -ESTOP_SWING)
        traj = b.plan(goal)
        _, k = b.run(traj)
        at = traj.duration * ESTOP_AT
        wait_for(lambda: b.watch.last().trajectory_id == traj.trajectory_id and b.watch.last().trajectory_progress >= ESTOP_AT,
                 at + 5, 0.001)
        speeds.append(float(np.abs(b.watch.last().dq).max()))
        k = b.watch.count()
        t0 = time.perf_counter()
        b.send("stop", estop=True)
        ok = wait_for(lambda: any(s.mode == "estopped" and max(abs(v) for v in s.dq) < STILL_RAD_S for _t, s in b.watch.since(k)), 5, 0.001)
        seen = b.watch.since(k)
        t_mode = next((t for t, s in seen if s.mode in ("stopping", "estopped")), None)
        t_still = next((t for t, s in seen if max(abs(v) for v in s.dq) < STILL_RAD_S), None)
        if not ok or t_mode is None or t_still is None:
            missed += 1
        else:
            to_mode.append(t_mode - t0)
            to_still.append(t_still - t0)
            q_stop = np.asarray(next(s for t, s in seen if t == t_still).q)
            time.sleep(STAY_S)
            drift = max(float(np.abs(np.asarray(s.q) - q_stop).max()) for _t, s in b.watch.since(k) if _t >= t_still)
            stayed += drift <= STAY_RAD
        b.send("stop", reset=True)
        if not wait_for(lambda: b.watch.last().mode == "idle", 5, 0.005):
            raise RuntimeError(f"the estop latch did not clear on reset: {b.watch.last()}")
        # back to the start pose for the next swing
        traj = b.plan(q0)
        b.run(traj)
        b.idle(traj.duration + 10)
    return {"n": n, "missed": missed, "speed_at_estop_rad_s": round(float(np.median(speeds)), 3) if speeds else None,
            "to_stop_begun": _stats_ms(to_mode), "to_standing_still": _stats_ms(to_still), "still_rad_s": STILL_RAD_S,
            "stayed_still": stayed}


def _physical_min_s(dq) -> float:
    """The shortest stop from joint speeds ``dq`` at the driver's acceleration limits (the FR3's,
    within franky's caps; an estop runs at franky's maximum dynamics): the slowest joint to stop."""
    return float(np.max(np.abs(np.asarray(dq)) / LIMITS.a_max))


def panel_estops(sim_host: str, n: int, say) -> dict:
    """``n`` e-stops from the panel's POST /api/estop through the deployed composition (see the
    module docstring, ``panel_estop``), on franky-sim at ``sim_host``."""
    from handover.launcher import Launcher, joining, supervise

    cell = "fpanel" + uuid.uuid4().hex[:6]
    settings = Settings(cell=cell, launcher={"base_port": free_port_block(6)})
    http_port, token = free_port(), uuid.uuid4().hex
    env = {**driver_env(sim_host), "HANDOVER_PANEL__PORT": str(http_port), "HANDOVER_PANEL__TOKEN": token,
           "HANDOVER_PANEL__REQUIRED": '["franka"]', "HANDOVER_PANEL__TRIALS_DB": ":memory:", "HANDOVER_PANEL__CATCH_UP_S": "0",
           "HANDOVER_HEARTBEAT_S": "0.5", "HANDOVER_TELEMETRY__SINK": "off"}
    out = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (the children's output, shown when they fail; closed once they stopped)
    launcher = Launcher(settings, PANEL_SERVICES, env=env, output=out)
    stop = threading.Event()
    runner = supervise(launcher, stop)
    watch = _Watch()
    to_mode, to_still, phys, speeds, http_ms, stayed, missed, pace = [], [], [], [], [], 0, 0, None

    def tail() -> str:
        out.seek(0)
        return out.read()[-1500:]

    try:
        with Bus(joining(settings, [launcher.endpoint("franka")]), "bench") as bus, \
                httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=5.0) as http:
            bus.subscribe(topics.ROBOT_STATE, watch.on_state)
            bus.subscribe(topics.STATUS, lambda st: setattr(watch, "status", st), service="franka")

            def ready() -> bool:
                try:
                    return http.get("/readyz").status_code == 200
                except httpx.HTTPError:
                    return False

            if not wait_for(lambda: ready() and watch.count() > 20, 90, 0.2):
                raise RuntimeError(f"the panel and the franka service did not come up: {tail()}")
            b = _Bench(bus, watch, cell, say)
            q0 = np.array(watch.last().q)
            auth = {"Authorization": f"Bearer {token}"}
            say(f"panel e-stops: {n}, POST /api/estop through the launcher's router (TLS) to the franka service")
            for i in range(n):
                traj = b.plan(q0 + (ESTOP_SWING if i % 2 == 0 else -ESTOP_SWING))
                b.run(traj)
                tid = traj.trajectory_id
                wait_for(lambda tid=tid: b.watch.last().trajectory_id == tid and b.watch.last().trajectory_progress >= ESTOP_AT,
                         traj.duration * ESTOP_AT + 5, 0.001)
                dq = b.watch.last().dq
                k = watch.count()
                t0 = time.perf_counter()
                r = http.post("/api/estop")
                http_ms.append((time.perf_counter() - t0) * 1e3)
                r.raise_for_status()
                ok = wait_for(lambda k=k: any(s.mode == "estopped" and max(abs(v) for v in s.dq) < STILL_RAD_S
                                              for _t, s in watch.since(k)), 5, 0.001)
                seen = [(t, s) for t, s in watch.since(k) if t >= t0]
                t_mode = next((t for t, s in seen if s.mode in ("stopping", "estopped")), None)
                still = None if t_mode is None else next(((t, s) for t, s in seen if t >= t_mode and max(abs(v) for v in s.dq) < STILL_RAD_S), None)
                if not ok or still is None:
                    missed += 1
                    say(f"panel e-stop {i + 1}/{n}: missed")
                else:
                    speeds.append(float(np.abs(dq).max()))
                    phys.append(_physical_min_s(dq))
                    to_mode.append(t_mode - t0)
                    to_still.append(still[0] - t0)
                    q_stop = np.asarray(still[1].q)
                    time.sleep(STAY_S)
                    drift = max(float(np.abs(np.asarray(s.q) - q_stop).max()) for t, s in watch.since(k) if t >= still[0])
                    stayed += drift <= STAY_RAD
                    say(f"panel e-stop {i + 1}/{n} at {speeds[-1]:.2f} rad/s: stop begun {to_mode[-1] * 1e3:.1f} ms, standing still "
                        f"{to_still[-1] * 1e3:.0f} ms (physics: at least {phys[-1] * 1e3:.0f} ms)")
                http.post("/api/control", json={"action": "reset"}, headers=auth).raise_for_status()
                if not wait_for(lambda: watch.last().mode == "idle", 5, 0.005):
                    raise RuntimeError(f"the e-stop latch did not clear on the panel's reset: {watch.last()}")
                back = b.plan(q0)
                b.run(back)
                b.idle(back.duration + 10)
            pace = watch.status.detail.get("robot_clock_rate") if watch.status is not None else None
    finally:
        stop.set()
        runner.join(timeout=20)
        out.close()
    begun = _stats_ms(to_mode)
    return {"n": n, "missed": missed, "path": "HTTP POST /api/estop -> panel -> router (TLS, ACL) -> franka service -> franky-sim; "
                                              "RobotState back through the router",
            "speed_at_estop_rad_s": round(float(np.median(speeds)), 3) if speeds else None,
            "speed_at_estop_max_rad_s": round(float(np.max(speeds)), 3) if speeds else None,
            "to_stop_begun": begun, "to_standing_still": _stats_ms(to_still), "physical_min": _stats_ms(phys),
            "http_round_trip": _stats_ms([v / 1e3 for v in http_ms]), "still_rad_s": STILL_RAD_S, "stayed_still": stayed,
            "robot_clock_rate": pace, "target_p99_ms": TARGET_P99_MS,
            "target_met_stop_begun": None if begun is None or missed else begun["p99_ms"] <= TARGET_P99_MS}


def run(n_estops: int = 10, log=None, n_panel: int = PANEL_TRIALS) -> dict:
    """The whole bench (about 70 s on two cores, 30 s without the panel); figures as documented in the
    module. ``n_panel``: e-stops through the panel (0: none)."""
    if n_estops < 1:
        raise ValueError("n_estops must be at least 1")
    if n_panel < 0:
        raise ValueError("n_panel must be 0 or more")
    say = log or (lambda _m: None)
    cell = "fbench" + uuid.uuid4().hex[:6]
    port, me = free_port(), free_port()
    watch = _Watch()
    with FrankySim() as sim:
        say(f"franky-sim on {sim.host}")
        driver = _start_driver(cell, port, sim.host)
        bus = Bus(Settings(cell=cell, bus=BusSettings(listen=[f"tcp/127.0.0.1:{me}"], connect=[f"tcp/127.0.0.1:{port}"])), "bench")
        try:
            bus.subscribe(topics.ROBOT_STATE, watch.on_state)
            bus.subscribe(topics.STATUS, lambda s: setattr(watch, "status", s), service="franka")
            if not wait_for(lambda: watch.count() > 20, 60):
                raise RuntimeError("the driver publishes no RobotState: " + (driver.stderr.read()[-800:] if driver.poll() is not None else "still running"))
            b = _Bench(bus, watch, cell, say)
            q0 = np.array(watch.last().q)
            t_start, n_start = time.perf_counter(), watch.count()
            track = tracking(b, q0)
            stops = estops(b, q0, n_estops)
            t_end = time.perf_counter()
            arrivals = np.array([t for t, _s in watch.since(n_start)])
            windows = [np.count_nonzero((arrivals >= a) & (arrivals < a + 1.0)) for a in np.arange(t_start, t_end - 1.0, 0.5)]
            rate = {"mean_hz": round(float((len(arrivals) - 1) / (arrivals[-1] - arrivals[0])), 1),
                    "slowest_1s_window": int(min(windows)) if windows else None, "states": int(len(arrivals))}
            done_ns = time.time_ns()  # a heartbeat from after the last trajectory ended
            wait_for(lambda: watch.status is not None and watch.status.stamp_ns > done_ns, 3)
            d = watch.status.detail if watch.status is not None else {}
            track["driver_last"] = {k: d.get(k) for k in ("tracking_trajectory", "tracking_max_rad", "tracking_rms_rad", "settle_s")}
            rate["robot_clock_rate"] = d.get("robot_clock_rate")  # franky-sim's seconds per wall second, lately
        finally:
            bus.close()
            driver.send_signal(signal.SIGTERM)
            try:
                driver.wait(timeout=5)
            except subprocess.TimeoutExpired:
                driver.kill()
        # the deployed path: a panel and a franka service of their own, through the launcher's router
        panel = panel_estops(sim.host, n_panel, say) if n_panel else None
    return {"robot": "franky-sim FR3 (MuJoCo), franka driver at its defaults, model fr3", "tracking": track, "estop": stops,
            "panel_estop": panel, "rate": rate}
