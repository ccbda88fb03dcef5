"""The fault test of issue 13: SIGKILL each service in turn mid-trial, on a recorded feed run
through every process (``run_feed``), and check what a robotics engineer needs of each death.

The feed is cached_feed("present-on-open-palm", 0) at 16 s: the person holds the block out for
the whole feed, so trials follow one another and there are trials after the restart. (At 12 s,
two or three fitted until the arm slowed near the hand and the restarted planner loaded its
compiled kernels: then the planner and panel cases saw one trial, and none after the restart,
in one run of three. On a machine five times slower than the README's, the planner's case ran
out of feed at 16 s too: it plays 48 s, see case_planner.)
Each case kills its service while the tasker follows a computed plan with most of the trajectory
still to go (the panel's cases: later, see below), and the launcher restarts it (0.5 s back-off).
For every case: the launcher restarts the service, a trial that ends after the restart succeeds,
every record the tasker published reached the run and the watcher, and no trial id repeats.

- classifier, camera_replay: the arm is left without fresh perception, so within 0.5 s of the
  kill the robot stops or the executive waits for the person / backs off (its perception timeout
  is 0.3 s). A restarted replay plays the feed again from its first frame (checked), to its end.
- tasker: no one supervises the arm. Its liveliness token goes with its session, and robot_sim
  stops a running trajectory at its next control step (``RobotSim.executive_gone``), so within
  0.5 s of the kill the arm stops or is at rest (its trajectory, 0.4-1.2 s on this feed, may have
  ended first), with that reason, and it moves again only on the restarted tasker's command.
  (robot_sim's watchdog, 1.0 s by design, commit 5b83ff5, stays the net for a hung tasker.) The
  restarted tasker's trial ids are new (its run id), and it publishes the killed one's trial from
  the journal that one kept (services/tasker/journal.py) as ``interrupted``: that record reaches
  the run, the watcher and a panel started beside the run (its SQLite ledger), and the journal is
  gone once the run has ended.
- planner: the plan being followed is already on the robot: the executive goes on supervising it
  (tasker/state never pauses, no wait, no back-off, the trajectory runs to its end), and a trial
  succeeds on a plan computed after the kill (only the restarted planner can have made it).
- robot_sim: the executive sees the robot gone ("no robot") within 0.5 s; the restarted robot
  accepts commands, says what it lost (robot_sim's START_NOTICE in RobotState.error until its
  first command), and a trial succeeds. Killed mid-approach (``robot_sim``) and while carrying
  the block to the drop (``robot_sim-carrying-the-block``: that trial ends as ``object_drop``,
  the block gone with the killed process, and the executive lets go of the grasp it was taken
  with, so the next block is planned for).
- panel: not part of a headless run, so one is started here beside it on the same router, its
  ledger in tmp_path. Killed mid-approach once a record is stored (``panel``): the arm is not
  disturbed, and the restarted panel serves the record from before the kill (out of its SQLite
  ledger) and every one published since it is back. Killed as a trial ends
  (``panel-as-a-trial-ends``): the record published while it is down still reaches it, from the
  tasker's ``tasker/trials`` backlog the restarted panel asks for.

KnownBug marks the assertions that once failed on a bug (each is named in its message); the
cases that showed them now pass, and would fail with that message again.

Each case prints its measured reaction and restart times. About 25-35 s a case here.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from handover.run import run_feed
from handover.shared.panda import Q_HOME
from handover.shared.settings import Settings
from tests.conftest import LONG_LOOP_FEED_S, LOOP_FEED_TIMEOUT, await_playing, free_port, loop_feed
from tests.test_run import _base_port, _join

PERCEPTION_S = 0.5
"""The reaction bound where the service's death leaves the arm without fresh perception or supervision."""
FEED_S = 16.0
WAITING = ("wait for human", "avoid human")


pytestmark = LOOP_FEED_TIMEOUT


@pytest.fixture(scope="module", autouse=True)
def _feeds():
    for duration in (FEED_S, LONG_LOOP_FEED_S):
        loop_feed(duration)


class KnownBug(AssertionError):
    """An assertion that guards against a bug once found here (its message names it)."""


def _known(ok: bool, message: str) -> None:
    if not ok:
        raise KnownBug(message)


class Watch:
    """What one watcher session hears, each sample stamped with its arrival (monotonic)."""

    def __init__(self, bus):
        from handover.shared import topics

        self.ops: list[tuple[float, str, str]] = []  # (t, operator, trial_id)
        self.robot: list[tuple[float, object]] = []  # (t, RobotState)
        self.status: dict[str, object] = {}
        self.heartbeats: list[tuple[float, object]] = []
        self.trials: list[tuple[float, dict]] = []
        self.states: list[tuple[float, object]] = []  # (t, TaskerState)
        bus.subscribe(topics.TASKER_STATE, self._tasker)
        bus.subscribe(topics.ROBOT_STATE, lambda s: self.robot.append((time.monotonic(), s)))
        bus.subscribe(topics.STATUS, self._status)
        self.commands: list[tuple[float, object]] = []  # (t, RobotCommand)
        bus.subscribe(topics.ROBOT_COMMAND, lambda c: self.commands.append((time.monotonic(), c)))
        bus.subscribe(topics.TRIAL, lambda r: self.trials.append((time.monotonic(), r.model_dump(mode="json"))))

    def _tasker(self, s) -> None:
        t = time.monotonic()
        self.ops.append((t, s.operator, s.trial_id))
        self.states.append((t, s))

    def _status(self, s) -> None:
        self.heartbeats.append((time.monotonic(), s))
        self.status[s.service] = s

    def mid_approach(self) -> bool:
        """Following the plan with most of the trajectory still to go (a kill in its last
        moments would race the trajectory's own end)."""
        return bool(self.ops and self.ops[-1][1] == "follow plan" and self.robot and self.robot[-1][1].mode == "executing"
                    and self.robot[-1][1].trajectory_progress < 0.5)

    def started(self, trial_id: str) -> float:
        return min(t for t, _, tr in self.ops if tr == trial_id)


def _story(w: "Watch") -> list[tuple[float, str, str, str]]:
    """The executive's story as the watcher heard it: each change of operator or note, with the
    logical state's true predicates (what a failed wait prints)."""
    out, last = [], None
    for t, s in w.states:
        key = (s.operator, s.note, tuple(sorted(k for k, v in s.logical_state.items() if v)))
        if key != last:
            out.append((round(t, 2), s.operator, s.note, ",".join(key[2])))
            last = key
    return out[-25:]


def _first(samples, after: float, pred) -> float | None:
    return next((t for t, *rest in samples if t > after and pred(*rest)), None)


def _changes(ops, after: float) -> list[str]:
    out: list[str] = []
    for t, o, _ in ops:
        if t > after and (not out or out[-1] != o):
            out.append(o)
    return out


WHEN = {
    # carrying the block to the drop, far from where the arm starts: what a restart can lose is most here
    "robot_sim-carrying-the-block": lambda w: bool(w.ops and w.ops[-1][1] == "go to drop" and w.robot and w.robot[-1][1].mode == "executing"
                                and w.robot[-1][1].gripper_holding and w.robot[-1][1].trajectory_progress < 0.5),
    "panel": lambda w: bool(w.trials) and w.mid_approach(),  # a record stored before the kill
    "panel-as-a-trial-ends": lambda w: bool(w.ops) and w.ops[-1][1] == "drop object" and bool(w.ops[-1][2]),
}


def _run(cell, tmp_path, case: str, check, duration: float = FEED_S):
    """Run the feed, kill the case's service when ``WHEN`` says (default: mid-approach), call
    ``check(watch, t_kill)`` while the run goes on, wait for the launcher's restart and the run's
    end; returns (records, watch, t_kill, t_restart, panel's /api/trials or None)."""
    from handover.launcher import Launcher, endpoints, joining, section_env, supervise
    from handover.shared.bus import wait_for
    service = case.split("-")[0]
    path = loop_feed(duration)
    base = _base_port()
    settings = Settings(cell=cell, launcher={"base_port": base}, planner={"sight_margin_m": 0.10},
                        tasker={"journal_file": tmp_path / "tasker.trial.json"},
                        panel={"port": free_port(), "token": "fault-test-token-0123456789abcdef",
                               "trials_db": tmp_path / "trials.sqlite3"})
    out: dict = {}
    stop_panel = threading.Event()
    panel_runner = None
    if service in ("panel", "tasker"):  # a headless run has no panel: one beside it, on the run's router
        panel = Launcher(settings, ("panel",), env=section_env({"panel": settings.panel}, settings.log_level))
        panel_runner = supervise(panel, stop_panel)
    stop_run = threading.Event()  # set on the way out: a failed case does not leave its run going
    runner = threading.Thread(target=lambda: out.setdefault("records", run_feed(path, "ours", settings, settle_s=15.0, stop=stop_run)))
    runner.start()
    panel_trials = None
    try:
        eps = endpoints(base)
        with _join(joining(settings, [eps[n] for n in ("tasker", "robot_sim", "classifier")]), "fault-test") as bus:
            w = Watch(bus)
            when = WHEN.get(case, Watch.mid_approach)
            await_playing(w.status)  # the 60 s count from the first frame
            assert wait_for(lambda: when(w), 60), _story(w)
            pid = w.status[service].pid
            t_kill = time.monotonic()
            os.kill(pid, signal.SIGKILL)
            check(w, t_kill)
            assert wait_for(lambda: w.status[service].pid != pid, 30), f"{service} was not restarted"
            t_restart = _first(w.heartbeats, t_kill, lambda s: s.service == service and s.pid != pid)
            runner.join(timeout=120)
            assert not runner.is_alive(), "the run did not end"
            if panel_runner is not None:
                panel_trials = httpx.get(f"http://127.0.0.1:{settings.panel.port}/api/trials", timeout=5).json()
    finally:
        stop_run.set()
        stop_panel.set()
        runner.join(timeout=30)
        if panel_runner is not None:
            panel_runner.join(timeout=15)
    records = out.get("records") or []
    print(f"\n{case}: killed pid {pid}, back (heartbeat of a new pid) {t_restart - t_kill:.2f} s after; operators "
          f"after the kill {_changes(w.ops, t_kill)[:8]}...; trials {[(r['trial_id'], r['outcome']) for r in records]}")
    return records, w, t_kill, t_restart, panel_trials


def _no_record_lost(records, w: Watch) -> None:
    """Every record the tasker published reached the run, once each, and the watcher heard the
    same; every trial announced on tasker/state has its record (the tasker's case: the killed
    tasker's too), except one still under way when the run ended."""
    ids = [r["trial_id"] for r in records]
    assert ids, "no trial record at all"
    assert len(set(ids)) == len(ids), f"a trial id repeats: {ids}"
    assert ids == [r["trial_id"] for _, r in w.trials], (ids, [r["trial_id"] for _, r in w.trials])
    announced = list(dict.fromkeys(tr for _, _, tr in w.ops if tr))
    missing = [tr for tr in announced if tr not in ids]
    still_on = announced[-1:] if w.ops[-1][2] == announced[-1] else []
    assert set(missing) <= set(still_on), f"announced trials without a record: {missing} (all: {announced})"


def _ran_to_end(w: Watch, t_kill: float, trajectory_id: str) -> bool:
    """The trajectory under way at the kill went on to its end: the first state after the kill
    that is not executing it says it finished (idle at progress 1), not stopping."""
    end = next((s for t, s in w.robot if t > t_kill and not (s.mode == "executing" and s.trajectory_id == trajectory_id)), None)
    return end is not None and end.trajectory_id == trajectory_id and end.mode == "idle" and end.trajectory_progress >= 1.0 - 1e-6


def _succeeds_after(records, w: Watch, t: float, started_after: bool = False) -> dict:
    """A trial that ended (``started_after``: started) after ``t`` succeeded."""
    ended = {r["trial_id"]: at for at, r in w.trials}
    ok = [r for r in records if r["outcome"] == "success" and ended[r["trial_id"]] > t
          and (not started_after or w.started(r["trial_id"]) > t)]
    assert ok, f"no successful trial {'started' if started_after else 'ended'} after the restart: " \
               f"{[(r['trial_id'], r['outcome']) for r in records]}"
    return ok[0]


# -- the cases ------------------------------------------------------------------------------


def _perception_lost(w: Watch, t_kill: float) -> None:
    """classifier, camera_replay: the robot stops or the executive waits / backs off within
    PERCEPTION_S, and the executive waits or backs off in any case (not only the robot's stop)."""
    stop = _first(w.robot, t_kill, lambda s: s.mode != "executing")
    wait = _first(w.ops, t_kill, lambda o, tr: o in WAITING)
    assert wait is not None, f"the executive never waited nor backed off: {_changes(w.ops, t_kill)}"
    reacted = min(t for t in (stop, wait) if t is not None)
    how = "-" if stop is None else f"{stop - t_kill:.3f} s {next(s.mode for t, s in w.robot if t == stop)}"
    print(f"reaction {reacted - t_kill:.3f} s (robot {how}, executive waits {wait - t_kill:.3f} s)")
    assert reacted - t_kill <= PERCEPTION_S, f"the robot reacted {reacted - t_kill:.2f} s after the kill"
    assert wait - t_kill <= PERCEPTION_S + 0.5, f"the executive began to wait {wait - t_kill:.2f} s after the kill"


def case_classifier(cell, tmp_path):
    records, w, t_kill, t_restart, _ = _run(cell, tmp_path, "classifier", lambda w, t: time.sleep(1.0))
    _perception_lost(w, t_kill)
    _succeeds_after(records, w, t_restart)
    _no_record_lost(records, w)


def case_camera_replay(cell, tmp_path):
    records, w, t_kill, t_restart, _ = _run(cell, tmp_path, "camera_replay", lambda w, t: time.sleep(1.0))
    _perception_lost(w, t_kill)
    rows = [(t, s) for t, s in w.heartbeats if s.service == "camera_replay"]
    before = [s.detail["frame"] for t, s in rows if t < t_kill]
    pid_after = w.status["camera_replay"].pid
    after = [s.detail["frame"] for t, s in rows if s.pid == pid_after and s.detail.get("frame", -1) >= 0]
    frames = w.status["camera_replay"].detail["frames"]
    print(f"replay: killed at frame ~{before[-1]} of {frames}; the restarted one played frames {after[0]}..{after[-1]}, "
          f"state {w.status['camera_replay'].state}")
    assert after and after[0] < 60, f"the restarted replay did not start from the feed's start: {after[:5]}"
    assert after[-1] == frames - 1 and w.status["camera_replay"].state == "finished", (after[-3:], w.status["camera_replay"].state)
    _succeeds_after(records, w, t_restart)
    _no_record_lost(records, w)


def case_tasker(cell, tmp_path):
    """The arm stops (or is at rest) within PERCEPTION_S of the kill, for the tasker's session is
    gone; the killed trial's record, ``interrupted``, reaches the run, the watcher and the panel."""
    records, w, t_kill, _, shown = _run(cell, tmp_path, "tasker", lambda w, t: time.sleep(2.0))
    killed_trial = next(tr for t, _, tr in reversed(w.ops) if t < t_kill and tr)
    rest = _first(w.robot, t_kill, lambda s: s.mode != "executing")
    assert rest is not None, "the arm never stopped after the tasker's death"
    at_rest = next(s for t, s in w.robot if t == rest)
    stopped = at_rest.mode == "stopping" or at_rest.trajectory_progress < 1.0
    print(f"arm {'stopping' if stopped else 'at rest'} {rest - t_kill:.3f} s after the kill ("
          f"{'stopped: ' + at_rest.rejected_reason if stopped else 'its trajectory ended before'}; "
          f"robot_sim's watchdog {Settings().robot_sim.watchdog_s} s)")
    assert rest - t_kill <= PERCEPTION_S, f"the arm still moved {rest - t_kill:.2f} s after the tasker's death"
    if stopped:
        assert at_rest.rejected_reason.startswith("executive gone"), at_rest.rejected_reason
    new_tasker = _first(w.ops, t_kill + 0.2, lambda o, tr: True)
    moved = _first(w.robot, rest, lambda s: s.mode == "executing")
    assert new_tasker is not None and moved is not None and moved > new_tasker, \
        "the arm moved again before the restarted tasker spoke"
    old_run = killed_trial.rsplit("-", 1)[0]
    new_ids = [tr for t, _, tr in w.ops if t > t_kill + 0.2 and tr]
    assert new_ids and not any(tr.startswith(old_run + "-") for tr in new_ids), (killed_trial, sorted(set(new_ids)))
    cut = {r["trial_id"]: (at, r) for at, r in w.trials}.get(killed_trial)
    shown_cut = {r["trial_id"]: r["outcome"] for r in shown["trials"]}.get(killed_trial)
    print(f"the killed trial {killed_trial}: " + (f"{cut[1]['outcome']}, published {cut[0] - t_kill:.2f} s after the "
          f"kill, {cut[1]['trial_duration_s']:.1f} s long; the panel shows it as {shown_cut}" if cut else "no record"))
    assert cut is not None and cut[1]["outcome"] == "interrupted", f"no record of the killed trial {killed_trial}"
    assert shown_cut == "interrupted" and shown["persisted"], f"the panel has {killed_trial} as {shown_cut}"
    assert not (tmp_path / "tasker.trial.json").exists(), "the tasker's journal outlived the run"
    _succeeds_after(records, w, t_kill + 0.2, started_after=True)  # a trial of the restarted tasker
    _no_record_lost(records, w)  # the killed trial's included


def case_planner(cell, tmp_path):
    seen = {}

    def check(w, t_kill):
        seen["trajectory"] = w.robot[-1][1].trajectory_id
        time.sleep(1.5)

    # A longer feed: the trial under way ends on its old plan, and a second handover needs the
    # restarted planner, which took 9.5 s to come back on a slow machine (its compiled kernels
    # load), with 16 s of feed the second trial ran out of it. 48 s is the franka handover test's
    # feed, the same scenario: one recording serves both.
    records, w, t_kill, t_restart, _ = _run(cell, tmp_path, "planner", check, duration=LONG_LOOP_FEED_S)
    ticks = [t for t, *_ in w.ops if t_kill <= t <= t_restart]
    gap = max(np.diff([t_kill, *ticks, t_restart]))
    ran = _ran_to_end(w, t_kill, seen["trajectory"])
    print(f"the executive's longest silence while the planner was down: {gap:.3f} s; the trajectory under way "
          f"{'ran to its end' if ran else 'did not finish'}; operators {_changes(w.ops, t_kill)[:4]}")
    assert gap < 0.5, f"tasker/state paused {gap:.2f} s while the planner was down"
    assert ran, "the trajectory under way was stopped"
    assert not any(o in WAITING or o == "no robot" for t, o, _ in w.ops if t_kill < t < t_kill + 1.0), _changes(w.ops, t_kill)
    # a plan followed since the kill can only be the restarted planner's (the tasker asks for each one)
    entered = [(t, tr) for (_, o0, _), (t, o, tr) in zip(w.ops, w.ops[1:]) if t > t_kill + 0.2 and o == "follow plan" != o0]
    ok = [r for r in records if r["outcome"] == "success" and r["trial_id"] in {tr for _, tr in entered}]
    served = w.status["planner"].detail
    print(f"a new plan followed {entered[0][0] - t_kill:.2f} s after the kill; the restarted planner answered {served['ok']} "
          f"of {served['requests']} requests; successful trials on new plans {[r['trial_id'] for r in ok]}" if entered else "")
    assert served["ok"] >= 1, f"the restarted planner answered no plan: {served}"
    assert ok and ok[0]["plans_reached"] >= 1, f"no successful trial on a plan of the restarted planner: {records}"
    _no_record_lost(records, w)


def case_robot_sim(case, cell, tmp_path):
    carrying = case != "robot_sim"
    records, w, t_kill, t_restart, _ = _run(cell, tmp_path, case, lambda w, t: time.sleep(1.0))
    gone = _first(w.ops, t_kill, lambda o, tr: o == "no robot")
    assert gone is not None, f"the executive never noticed the robot gone: {_changes(w.ops, t_kill)}"
    print(f"the executive says 'no robot' {gone - t_kill:.3f} s after the kill")
    assert gone - t_kill <= PERCEPTION_S, f"the executive noticed the robot gone {gone - t_kill:.2f} s after the kill"
    before = [s for t, s in w.robot if t <= t_kill][-1]
    fresh = [s for t, s in w.robot if t > t_kill + 0.2]
    first = fresh[0]
    jump = float(np.max(np.abs(np.subtract(first.q, before.q))))
    home = float(np.max(np.abs(np.subtract(first.q, Q_HOME))))
    print(f"the restarted robot: mode {first.mode}, holding {first.gripper_holding}, joints {jump:.2f} rad from where the "
          f"arm was, {home:.3f} rad from Q_HOME, error {first.error!r}, last refusal {first.rejected_reason!r}")
    if carrying:  # the block went with the killed robot: that trial ends as a drop, recorded
        carried = next(tr for t, _, tr in reversed(w.ops) if t < t_kill and tr)
        outcome = {r["trial_id"]: r["outcome"] for r in records}.get(carried)
        assert outcome == "object_drop", f"{carried}: {outcome}"
    _no_record_lost(records, w)
    sent = [(round(t - t_kill, 2), c.kind, c.command_id) for t, c in w.commands if t > t_restart]
    stuck = sorted({(st.operator, st.note) for t, st in w.states if t > t_restart})
    print(f"commands sent to the restarted robot {sent[:6]}{'...' if len(sent) > 6 else ''}; the executive since: {stuck[:6]}")
    accepted = [s for s in fresh if s.mode == "executing" and s.last_command_id]
    check = _known if carrying else (lambda ok, message: None if ok else pytest.fail(message))
    check(bool(accepted), "the restarted robot was given no trajectory: the executive keeps the goal it grasped before "
                          f"the robot was lost and follows it without moving ({stuck})")
    ok = [r for at, r in w.trials if at > t_restart and r["outcome"] == "success"]
    check(bool(ok), f"no trial succeeded after the restart: {[(r['trial_id'], r['outcome']) for r in records]}")
    _known(bool(first.error or first.rejected_reason),
           f"the restarted robot_sim says nothing of what it lost (trajectory {before.trajectory_id} at "
           f"{before.trajectory_progress:.2f}{', the block it held' if before.gripper_holding else ''}; "
           f"its joints jumped {jump:.2f} rad, to Q_HOME)")


def _panel(case, cell, tmp_path):
    seen = {}

    def check(w, t_kill):
        seen["trajectory"] = w.robot[-1][1].trajectory_id
        seen["stored"] = [r["trial_id"] for _, r in w.trials]
        time.sleep(1.0)

    records, w, t_kill, t_restart, shown = _run(cell, tmp_path, case, check)
    if case == "panel":  # killed mid-approach (the other case kills it with the arm at rest, dropping)
        assert _ran_to_end(w, t_kill, seen["trajectory"]), "the arm stopped for the panel"
    assert not any(o in WAITING or o == "no robot" for t, o, _ in w.ops if t_kill < t < t_kill + 1.0), _changes(w.ops, t_kill)
    _succeeds_after(records, w, t_restart)
    _no_record_lost(records, w)
    ids = [r["trial_id"] for r in records]
    panel_ids = [r["trial_id"] for r in shown["trials"]]
    ended = [(round(at - t_kill, 2), r["trial_id"]) for at, r in w.trials]
    print(f"stored before the kill {seen['stored']}; records (s after the kill) {ended}; the restarted panel "
          f"(back {t_restart - t_kill:.2f} s after) shows {panel_ids}, persisted {shown['persisted']}, refused {shown['refused']}")
    assert shown["persisted"] and set(seen["stored"]) <= set(panel_ids), "a record stored before the kill was lost"
    since = {r["trial_id"] for at, r in w.trials if at > t_restart}
    assert since <= set(panel_ids), f"records published after the restart are missing: {sorted(since - set(panel_ids))}"
    assert set(panel_ids) <= set(ids), f"the panel shows trials the run never had: {sorted(set(panel_ids) - set(ids))}"
    # what is left: records published while the panel was down; ``panel`` kills it so that none is
    # (a record 3-4 s after the kill), ``panel-as-a-trial-ends`` so that one is (the bug its mark names)
    lost = sorted(set(ids) - set(panel_ids))
    if case == "panel":
        if lost:
            print(f"the panel's restart was slow: it missed {lost}, published while it was down (the bug of panel-as-a-trial-ends)")
        return
    _known(not lost, f"the restarted panel lost {lost}: published while it was down ({ended}), never sent again")


CASES = {
    "classifier": case_classifier,
    "camera_replay": case_camera_replay,
    "tasker": case_tasker,
    "planner": case_planner,
    "robot_sim": lambda cell, tmp_path: case_robot_sim("robot_sim", cell, tmp_path),
    "robot_sim-carrying-the-block": lambda cell, tmp_path: case_robot_sim("robot_sim-carrying-the-block", cell, tmp_path),
    "panel": lambda cell, tmp_path: _panel("panel", cell, tmp_path),
    "panel-as-a-trial-ends": lambda cell, tmp_path: _panel("panel-as-a-trial-ends", cell, tmp_path),
}


@pytest.mark.parametrize("case", [
    "classifier", "camera_replay", "tasker", "planner",
    "robot_sim",
    "robot_sim-carrying-the-block",
    "panel",
    "panel-as-a-trial-ends",
])
def test_a_service_killed_mid_trial(case, cell, tmp_path):
    """SIGKILL the case's service mid-trial: the arm's reaction (0.5 s where it is left without
    fresh perception or supervision), the launcher's restart, a trial that succeeds after it, no
    record lost (the tasker's: its running trial's too, as ``interrupted``)."""
    CASES[case](cell, tmp_path)
