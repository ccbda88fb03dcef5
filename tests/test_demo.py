"""`handover demo` end to end on the bundled recording: every service as a process, the panel
answering, a trial table at the end, and one .rrd whose entities come from every instrumented
service."""

from __future__ import annotations

import io
import json
import threading

from rich.console import Console

from handover.bench import MAX_TRIAL_S
from handover.demo import BUNDLED, run_demo
from handover.shared.settings import LauncherSettings, PanelSettings, Settings
from handover.shared.topics import SERVICES
from tests.conftest import free_port_block

PERSONS = 2
"""The closed-loop demo's persons (its default): the test asks for one handover among them."""




def test_demo_on_the_bundled_recording(tmp_path, cell, monkeypatch):
    monkeypatch.setenv("HANDOVER_REPLAY__START_DELAY_S", "1.0")
    settings = Settings(cell=cell, launcher=LauncherSettings(base_port=free_port_block(len(SERVICES))),
                        panel=PanelSettings(port=free_port_block(1)))
    out = io.StringIO()
    console = Console(file=out, width=200, force_terminal=False)
    rrd = tmp_path / "demo.rrd"
    stop = threading.Event()
    summary = run_demo(settings, None, None, 0, False, console, stop, rrd=rrd, settle_s=8.0)
    text = out.getvalue()

    assert summary["feed"] == str(BUNDLED.resolve())
    assert f"http://127.0.0.1:{settings.panel.port}/#token=" in text
    assert str(rrd) in text
    assert "alive: " + ", ".join(sorted(SERVICES)) in text, text[:2000]
    assert "feed finished" in text  # (a 1 s recording may start and end between two status lines)
    assert [r["method"] for r in summary["trials"]["table"]] == ["ours", "simple", "handpose"]
    assert "trials (Table I columns, this run)" in text
    agree = summary["agreement"]
    # most frames' truth was heard (truth is a latest-value stream, topics.TRUTH: under congestion
    # a sample is dropped, never queued; on a machine five times slower than the README's one of
    # the 30 was); the classifier works on the newest frame only, so how many of them it gets to
    # is the machine's load (3-4 of 30 seen in CI on two busy cores, most of them on a quiet one):
    # a speed, which `handover classifier bench` measures. What it classified mostly agrees with
    # the truth
    assert 15 <= agree["frames"]["pinch-side"] <= 30 and agree["classified"]["pinch-side"] >= 1, agree
    assert agree["agree"]["pinch-side"] >= 0.8 * agree["classified"]["pinch-side"], agree

    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert [r.recording_id for r in reader.recordings()] == [summary["recording_id"]]
    got = set(reader.store().schema().entity_paths())
    expected = {
        "/world/hand/right/crop", "/world/hand/right/joints",                      # classifier
        "/metrics/latency/classifier_ms", "/metrics/latency/replay_lag_ms",        # classifier, camera_replay
        "/robot/joint_transforms", "/tf_static", "/events",                        # panel: the robot at its state
        "/metrics/probabilities/right",
        "/world/camera", "/world/camera/depth",                                    # camera_replay: pose, pinhole, depth
    }
    assert expected <= got, sorted(expected - got)
    assert any(p.startswith("/world/body/") for p in got), "the feed's bodies are not drawn"
    # one time line: every entry's stamp is in the recording's time (2023), none in 1970 or today
    from tests.test_telemetry import rows, verify

    stamps = [s for e in rows(rrd).values() for s in e["stamps"]]
    day = 86400 * 10**9
    assert stamps and all(abs(s - 1_700_000_000 * 10**9) < day for s in stamps), (min(stamps), max(stamps))
    verify(rrd)
    assert any(p.startswith("/robot/panda/visual_geometries/") for p in got)
    assert rrd.with_suffix(".rbl").is_file()
    assert "/operator" in got  # the panel logs each of the executive's operator changes
    if "/metrics/latency/planner_ms" in got:  # the executive asked for a plan within the recording
        assert {"/world/plan/trajectory", "/world/plan/candidates"} <= got


def test_the_looping_demo_keeps_a_bounded_recording_and_saves_it_at_the_end(tmp_path, cell, monkeypatch):
    """``--loop``: the proxy keeps the newest LOOP_RRD_LIMIT in memory instead of saving the
    stream, and when the demo is stopped the .rrd is what it held: the camera, the robot, several
    passes of the recording, on the recording's time line, and it verifies."""
    from handover import demo

    monkeypatch.setenv("HANDOVER_REPLAY__START_DELAY_S", "1.0")
    started = []
    real = demo.RerunProxy

    class Spy(real):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            started.append(self)

    monkeypatch.setattr(demo, "RerunProxy", Spy)
    settings = Settings(cell=cell, launcher=LauncherSettings(base_port=free_port_block(len(SERVICES))),
                        panel=PanelSettings(port=free_port_block(1)))
    console = Console(file=io.StringIO(), width=200, force_terminal=False)
    rrd = tmp_path / "loop.rrd"
    stop = threading.Event()
    threading.Timer(25.0, stop.set).start()  # Ctrl-C after a few passes
    run_demo(settings, None, None, 0, True, console, stop, rrd=rrd)

    assert started and started[0].memory_limit == demo.LOOP_RRD_LIMIT
    assert not rrd.with_suffix(".stream.rrd").exists()
    from tests.test_telemetry import rows, verify

    got = rows(rrd)
    assert {"/world/camera/depth", "/robot/joint_transforms", "/metrics/latency/replay_lag_ms"} <= set(got)
    lag = sorted(got["/metrics/latency/replay_lag_ms"]["stamps"])
    assert lag[-1] - lag[0] > 2e9, "not several passes of the 1 s recording"
    day = 86400 * 10**9
    assert all(abs(s - 1_700_000_000 * 10**9) < day for e in got.values() for s in e["stamps"])
    verify(rrd)


def test_the_closed_loop_demo_hands_a_block_over_through_the_processes(tmp_path, cell, monkeypatch):
    """``handover demo --closed-loop``, two persons (the demo's default): the world in this
    process presents a block to the planner, classifier, robot_sim and tasker over Zenoh, the
    robot takes it and the person lets go; the panel's /api/trials has the success, the .rrd
    holds the world's camera, the classifier's crops and the robot, and every process of the
    run is gone at the end.

    Why one handover of two persons, not of one, and not within HandoverSim's 13 s: on two slow
    cores the six processes and the world's rendering share the CPU. A real-time handover then
    takes longer than in lockstep (the planner's budgets are wall-clock, and it waits for
    fresh perception), and fails now and then for reasons the bench counts (perception stale
    mid-approach, the fingers closing on nothing). Ours succeeds in about two attentive trials
    of three (``handover bench``, docs/bench.md). On 2026-12-18 the first person was handed
    over within 13 s in 9 of 16 runs here, and not at all in 4 (a timeout three times, one of
    them at the demo's own 20 s, and a contact once). How often and how fast it succeeds, and
    how often it touches the person, are the bench's figures; this test asks that the deployed
    processes hand a block over."""
    import psutil

    from handover import demo
    from handover.world_player import LOOP

    assert demo.CLOSED_LOOP_SERVICES == (*LOOP, "panel")
    launchers, proxies = [], []

    class SpyLauncher(demo.Launcher):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            launchers.append(self)

    class SpyProxy(demo.RerunProxy):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            proxies.append(self)

    monkeypatch.setattr(demo, "Launcher", SpyLauncher)
    monkeypatch.setattr(demo, "RerunProxy", SpyProxy)
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    settings = Settings(cell=cell, launcher=LauncherSettings(base_port=free_port_block(len(SERVICES))),
                        panel=PanelSettings(port=free_port_block(1)))
    out = io.StringIO()
    rrd = tmp_path / "closed.rrd"
    # the bench's trial timeout, not the demo's 20 s: on a slow machine the handover takes longer
    # (CI's took just over 20 s), and how long it takes is the bench's figure, not this test's
    summary = demo.run_closed_loop(settings, PERSONS, Console(file=out, width=200, force_terminal=False), threading.Event(), rrd=rrd,
                                   max_trial_s=MAX_TRIAL_S)
    text = out.getvalue()

    assert summary["alive"] == sorted((*demo.CLOSED_LOOP_SERVICES, "camera_replay")), text[:2000]  # the world stands in for the camera
    rows = summary["rows"]
    assert [(r["index"], r["seed"], r["condition"]) for r in rows] == \
        [(demo.CLOSED_LOOP_FIRST + i, demo.CLOSED_LOOP_SEED, "attentive") for i in range(PERSONS)]
    won = [r for r in rows if r["tasker_outcome"] == "success" and r["handoversim"] in ("success", "timeout") and r["block_at_drop"]]
    assert won, "\n".join(json.dumps(r) for r in rows)
    row = won[0]
    assert row["person"]["block"] == "table" and row["world_contacts"] == 0
    # HandoverSim's success needs the person to have let go of the block the robot holds
    assert [w for _t, w in row["events"]][:2] == ["robot holds the block", "robot released the block"], row["events"]
    trials = summary["trials"]["trials"]  # what the panel's /api/trials said
    assert any(t["outcome"] == "success" and t["scenario"] == "closed-loop" for t in trials), trials
    assert next(r for r in summary["trials"]["table"] if r["method"] == "ours")["successes"] >= 1
    assert f"person {row['index']} (" in text and f"success (HandoverSim: {row['handoversim']})" in text
    assert "world: person" in text  # the panel's feed card: the world's heartbeat
    assert f"closed loop: {sum(r['tasker_outcome'] == 'success' for r in rows)} of {PERSONS} handovers succeeded" in text

    from rerun.chunk import RrdReader

    got = set(RrdReader(rrd).store().schema().entity_paths())
    assert {"/world/camera/depth", "/robot/joint_transforms", "/world/hand/right/crop"} <= got, sorted(got)
    assert any(p.startswith("/world/body/") for p in got)
    assert rrd.with_suffix(".rbl").is_file() and not rrd.with_suffix(".stream.rrd").exists()

    (launcher,) = launchers
    assert all(c.proc is not None and c.proc.poll() is not None and c.restarts == 0 for c in launcher.children.values())
    assert proxies and all(p.proc.poll() is not None for p in proxies)
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before and p.status() != psutil.STATUS_ZOMBIE]
    assert not left, left
