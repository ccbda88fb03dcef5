"""A whole handover through the deployed processes on a generated feed, with the franka service
in robot_sim's place, driving franky-sim (a simulated FR3 over MuJoCo, headless).

The composition is ``handover run``'s own (:func:`handover.run.run_feed`: the launcher's router
on TLS with per-service credentials, every service its own process, the replay started once
the loop is alive) with ``franka`` in robot_sim's place in the loop, as ``handover up --only
...,franka`` runs it. franky-sim has no block in its scene: its hand is a position servo, so a
grasp "holds" where the fingers stop (docs/franka.md), and ``gripper_holding`` is that grasp
result, not a block between the fingers. What this test shows is the closed loop on a real
driver: the executive's plans accepted and followed by the arm, the fingers closed by a grasp
the gripper reports as held, the closed hand carried to the drop and opened there, and a
TrialRecord with outcome success -- not that a block was held (there is none to hold; the record
has no ``object_position``, which only robot_sim's world gives).

Settings beside the robot_sim test's (tests/test_run.py): the arm is an FR3 for the driver and
for the planner alike (``franka.model`` and ``planner.robot_model``: the planner keeps to the
FR3's joint range and times its plans to the FR3's limits, so the driver, which checks them
against those, takes every one; the test checks the arm stayed within the FR3's range); franky-sim's wrist hums at about 0.09
rad/s while it holds a pose, so the driver and the executive count 0.15 rad/s as standing
still; and the feed holds the block out for longer (48 s in all, against 7.5 s), as franky-sim on two busy
cores runs slower than real time and the arm's motions stretch with it, and as the simulated body
tracker misplaces the hand by a few centimetres now and then (world/tracker.py; in this feed first
at 7.9 s), which stops a final approach under way (the executive's watch rule) and
costs a retreat home and another approach. On a slow machine franky-sim ran at 0.3-0.6x real
time, an approach from home took 6-8 s, and the first handover took 13-36 s of feed (at 16 s,
and now and then at 28 s, the feed ran out during a later approach, and the executive, rightly,
would not move on a person it no longer saw).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from handover import run as run_mod
from handover.frankysim import STILL_RAD_S, FrankySim, available
from handover.launcher import endpoints, joining
from handover.services.planner.core import Q_DROP
from handover.shared import topics
from handover.shared.panda import FR3_Q_MAX, FR3_Q_MIN
from handover.shared.settings import Settings
from tests.conftest import LONG_LOOP_FEED_S, LOOP_FEED_TIMEOUT, free_port_block, loop_feed
from tests.test_run import _join  # a session on the run's router, once the launcher has opened it

LOOP = ("planner", "classifier", "franka", "tasker")
FEED_S = LONG_LOOP_FEED_S


@pytest.fixture(autouse=True, scope="module")
def _franky_sim_runs():
    why = available()
    assert why is None, f"franky-sim cannot run here: {why}"


@pytest.fixture(scope="module")
def feed():
    return loop_feed(FEED_S)


@LOOP_FEED_TIMEOUT
def test_a_whole_handover_with_the_franka_service_in_robot_sims_place(cell, monkeypatch, feed):
    base = free_port_block(6)
    settings = Settings(cell=cell, launcher={"base_port": base}, planner={"sight_margin_m": 0.10, "robot_model": "fr3"},
                        tasker={"still_rad_s": STILL_RAD_S})
    monkeypatch.setattr(run_mod, "LOOP_SERVICES", LOOP)  # run_feed's loop, franka in robot_sim's place
    with FrankySim() as sim:
        for k, v in {"HANDOVER_FRANKA__HOST": sim.host, "HANDOVER_FRANKA__MODEL": "fr3",
                     "HANDOVER_FRANKA__STILL_RAD_S": str(STILL_RAD_S)}.items():
            monkeypatch.setenv(k, v)  # the launcher hands its environment to every child
        out: dict = {}
        lines: list[str] = []
        t0 = time.monotonic()
        runner = threading.Thread(target=lambda: out.setdefault("records", run_mod.run_feed(
            feed, "ours", settings, progress=lines.append, settle_s=20.0)), daemon=True)
        runner.start()
        eps = endpoints(base)
        states: list[tuple[float, object]] = []
        commands: list = []
        status: dict = {}
        notes: list[tuple[float, str]] = []  # the executive's story, a line per change (what a failure shows)

        def note(s) -> None:
            said = f"{s.operator}: {s.note}"
            if not notes or notes[-1][1] != said:
                notes.append((time.monotonic() - t0, said))

        with _join(joining(settings, [eps[n] for n in ("tasker", "robot_sim", "planner")]), "franka-handover-test") as bus:
            bus.subscribe(topics.ROBOT_STATE, lambda s: states.append((time.monotonic(), s)))
            bus.subscribe(topics.ROBOT_COMMAND, lambda c: commands.append((time.monotonic(), c)))
            bus.subscribe(topics.STATUS, lambda s: status.__setitem__(s.service, s))
            bus.subscribe(topics.TASKER_STATE, note)
            runner.join(timeout=154 + FEED_S)  # start-up, the feed, the settling: the slack it had at 16 s
            franka = status.get("franka")
        wall = time.monotonic() - t0
    assert not runner.is_alive(), "the run did not end:\n" + "\n".join(lines[-15:])
    records = out.get("records")
    tail = "\n".join(lines[-5:] + ["the executive, change by change:"] + [f"{t:6.1f} s  {n}" for t, n in notes[-40:]])
    assert records, "no TrialRecord arrived:\n" + tail
    first = records[0]
    assert first["outcome"] == "success", f"{first}\n{tail}"
    assert first["grasp_successes"] == 1 and first["grasp_success_rate"] == 1.0
    assert first["plans_reached"] >= 1 and first["planning_success_rate"] > 0
    assert 0 < first["action_execution_s"] <= first["total_execution_s"] <= first["trial_duration_s"] < FEED_S
    assert first["contacts_measured"] and first["hand_contacts"] == 0  # the feed's truth of the hand against the measured arm
    assert first["object_position"] is None  # no world behind franky-sim: where a block ended is robot_sim's alone

    # the franka service did it: its RobotStates, at its rate, carried the trial
    assert franka is not None and franka.detail["connected"] == 1 and franka.detail["host"] == sim.host, franka
    d = franka.detail
    assert d["trajectories"] >= 2 and d["completed"] >= 2, d  # to the standoff, in, back out, to the drop...
    assert d["grasps"] >= 1 and d["grasps_held"] >= 1 and d["robot_errors"] == 0, d
    arrivals = np.array([t for t, _s in states])
    assert len(arrivals) > 100 and (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) >= 90, "RobotState below 90 Hz"
    q = np.array([s.q for _t, s in states])
    assert (q >= FR3_Q_MIN).all() and (q <= FR3_Q_MAX).all(), "the arm left the FR3's joint range"
    held = [i for i, (_t, s) in enumerate(states) if s.gripper_holding]
    assert held, "the gripper never reported holding"
    at_grasp = states[held[0]][1]
    assert at_grasp.gripper_width < 0.075 and max(abs(v) for v in at_grasp.dq) < 0.5  # closed, at the block, the arm at rest
    # released at the drop: open and holding nothing after the first hold (the replayed hand still holds the block
    # out afterwards, so the executive may start on a second trial before the feed ends)
    released = next((i for i in range(held[0], len(states)) if not states[i][1].gripper_holding
                     and states[i][1].gripper_width > 0.075), None)
    assert released is not None, "the gripper did not open at the drop: " + \
        str([(s.gripper_holding, round(s.gripper_width, 4), s.gripper_moving, s.mode) for _t, s in states[-5:]])
    t_release, q_release = states[released][0], np.array(states[released][1].q)
    assert np.abs(q_release - Q_DROP).max() < 0.05, f"released at {q_release.round(3)}, not at the drop {Q_DROP.round(3)}"
    assert np.abs(np.array(at_grasp.q) - Q_DROP).max() > 0.3  # ... which is elsewhere than the grasp: the block was carried
    # up to the drop, every plan the executive sent was taken and executed (afterwards a second trial may be cut short)
    trajs = [c for t, c in commands if c.kind == "trajectory" and t <= t_release]
    before = [s for t, s in states if t <= t_release]
    refused = {s.rejected_command_id: s.rejected_reason for s in before if s.rejected_command_id}
    assert len(trajs) >= 3 and not any(c.command_id in refused for c in trajs), refused
    executed = {s.trajectory_id for s in before if s.mode == "executing"}
    assert {c.trajectory.trajectory_id for c in trajs} <= executed
    assert wall < 164 + FEED_S, f"the handover took {wall:.0f} s"
    print(f"trial {first['trial_duration_s']:.2f} s, action {first['action_execution_s']:.2f} s; franka: "
          f"{d['trajectories']} trajectories, {d['completed']} completed, {d['grasps_held']} grasp(s) held, "
          f"tracking max {d['tracking_max_rad']} rad, robot clock {d['robot_clock_rate']}x; {wall:.0f} s wall")
