"""rerun telemetry: free when off, and what each instrumented piece puts in a recording."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from handover.services.classifier.core import Classifier
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
from handover.services.planner.handover_scenes import handover_request
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.feed import open_feed
from handover.shared.messages import RobotState, TaskerState
from handover.shared.settings import Settings, TelemetrySettings
from handover.shared.telemetry import approach_cone, open_telemetry
from tests.conftest import free_port, loopback_settings

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"


def entities(path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    return set(reader.store().schema().entity_paths())


def test_off_imports_nothing_and_costs_nothing():
    """In a fresh interpreter: the default settings give a disabled Telemetry, rerun is never
    imported, and a call is a few hundred nanoseconds (it returns on its first line)."""
    code = textwrap.dedent("""
        import sys, time
        from handover.shared.settings import Settings
        from handover.shared.telemetry import open_telemetry
        from handover.shared.messages import RobotState, TaskerState
        tel = open_telemetry(Settings(), "classifier")
        assert not tel.enabled
        state = RobotState(stamp_ns=1, q=(0,) * 7, gripper_width=0.08)
        op = TaskerState(stamp_ns=1, tick=0, operator="idle")
        n = 100_000
        t0 = time.perf_counter()
        for _ in range(n):
            tel.classified(None, None, None, [])
            tel.planned(None, None)
            tel.robot_state(state)
            tel.latency("x", 1.0)
        per_call = (time.perf_counter() - t0) / (4 * n)
        tel.operator(op); tel.robot_model(); tel.event("x"); tel.close()
        assert "rerun" not in sys.modules, "telemetry off imported rerun"
        print(per_call * 1e9)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, HANDOVER_TELEMETRY__SINK="off"))
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) < 2000, f"{out.stdout} ns per disabled call"


def test_classifier_robot_and_operator_into_a_file(tmp_path):
    settings = Settings(telemetry=TelemetrySettings(sink="file", path=tmp_path / "run-{service}.rrd", recording_id="t-1"))
    tel = open_telemetry(settings, "classifier")
    core = Classifier(GraspModel.load(DEFAULT_MODEL))
    n = 0
    with open_feed(FEED) as reader:
        for f in reader.frames():
            if f.info is not None and f.body is not None:
                tel.classified(f.depth, f.body, f.info, core.classify(f.depth, f.body, f.info), core.radius)
                n += 1
    assert n >= 20
    tel.robot_state(RobotState(stamp_ns=time.time_ns(), q=(0, -0.78, 0, -2.36, 0, 1.57, 0.78), gripper_width=0.08))
    tel.operator(TaskerState(stamp_ns=time.time_ns(), tick=1, operator="approach", logical_state={"hand_visible": True}))
    tel.operator(TaskerState(stamp_ns=time.time_ns(), tick=2, operator="find feasible goals",
                             advice="raise the block higher over the table"))
    tel.close()
    got = entities(tmp_path / "run-classifier.rrd")
    assert "/advice" in got
    for side in ("left", "right"):
        assert {f"/world/hand/{side}/crop", f"/world/hand/{side}/joints"} <= got
        assert f"/metrics/probabilities/{side}" in got
    assert {"/metrics/latency/classifier_ms", "/operator", "/robot/joint_transforms", "/tf_static"} <= got
    assert any(p.startswith("/robot/panda/visual_geometries/panda_link7") for p in got), "the URDF's meshes are missing"


def test_planner_service_logs_its_plans(tmp_path, cell):
    port = free_port()
    rrd = tmp_path / "planner.rrd"
    env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{port}"]',
               HANDOVER_TELEMETRY__SINK="file", HANDOVER_TELEMETRY__PATH=str(rrd))
    proc = subprocess.Popen([sys.executable, "-m", "handover.services.planner"], env=env, stderr=subprocess.PIPE, text=True)
    bus = Bus(loopback_settings(connect=[port], cell=cell), "test")
    try:
        assert wait_for(lambda: "planner" in bus.alive(timeout=0.3), 30)
        rng = np.random.default_rng(5)
        ok = 0
        for i in range(6):
            res = bus.query(topics.PLAN, handover_request(rng, "pinch-top", request_id=f"r{i}"), timeout=30)
            ok += res.ok
            if ok:
                break
        assert ok, "no plan succeeded on six handover scenes"
        time.sleep(0.5)  # logged after the reply
    finally:
        bus.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
    got = entities(rrd)
    assert {"/world/plan/trajectory", "/world/plan/approach", "/world/plan/candidates", "/world/plan/chosen",
            "/world/plan/cone", "/metrics/latency/planner_ms", "/events"} <= got


def test_approach_cone_geometry():
    tip, standoff = np.zeros(3), np.array([0.0, 0.0, 0.1])
    strips = approach_cone(standoff, tip, np.radians(10), n=16)
    ring = strips[0]
    r = np.linalg.norm(ring[:, :2], axis=1)
    assert np.allclose(r, 0.1 * np.tan(np.radians(10))) and np.allclose(ring[:, 2], 0.1)
    assert len(strips) == 1 + 8 and all(np.allclose(s[0], tip) for s in strips[1:])
    assert approach_cone(tip, tip, 0.1) == []


# -- issue 15: the camera in the recording, one time line, a clean end, a bounded loop ----------------

def rerun_binary() -> str:
    import rerun_cli

    return str(os.path.join(os.path.dirname(rerun_cli.__file__), "rerun"))


def rows(path) -> dict[str, dict]:
    """Per entity: its columns, its non-static rows and its ``stamp`` values (ns)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for chunk in RrdReader(path).store().stream():
        e = out.setdefault(chunk.entity_path, {"columns": set(), "rows": 0, "stamps": [], "batches": []})
        rb = chunk.to_record_batch()
        e["columns"] |= {f.name for f in rb.schema}
        e["batches"].append(rb)
        if not chunk.is_static:
            e["rows"] += chunk.num_rows
        if "stamp" in rb.schema.names:
            e["stamps"] += [int(v.value) for v in rb.column("stamp")]
    return out


def verify(path) -> None:
    out = subprocess.run([rerun_binary(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_feed_in_the_recording_depth_pinhole_bodies_on_the_feeds_time_line(tmp_path):
    from handover.shared.clock import Clock
    from handover.shared.telemetry import BONES

    settings = Settings(telemetry=TelemetrySettings(sink="file", path=tmp_path / "feed.rrd", recording_id="t-feed", depth_rate_hz=30))
    clock = Clock()
    with open_feed(FEED) as reader:
        clock.anchor(reader.summary.start_ns)  # as camera_replay's clock reads while it replays
    tel = open_telemetry(settings, "camera_replay", clock)
    first = None
    stamps = []
    with open_feed(FEED) as reader:
        for item in reader:
            m = item.message
            first = m.stamp_ns if first is None else first
            stamps.append(m.stamp_ns)
            tel.feed(m)
            time.sleep(0.035 if type(m).__name__ == "DepthFrame" else 0)  # about the camera's 30 fps
    clock.anchor(stamps[-1])  # an event has no stamp of its own: it takes the clock's
    tel.event("end of the feed")
    tel.close()
    assert tel.rec is None
    got = rows(tmp_path / "feed.rrd")
    cam, depth = got["/world/camera"], got["/world/camera/depth"]
    assert {"Transform3D:translation", "Transform3D:quaternion", "Transform3D:parent_frame", "Transform3D:child_frame"} <= cam["columns"]
    assert {"Pinhole:image_from_camera", "Pinhole:resolution", "DepthImage:buffer", "DepthImage:meter"} <= depth["columns"]
    assert depth["rows"] >= 10, "depth images missing"
    meter = next(rb.column("DepthImage:meter") for rb in depth["batches"] if "DepthImage:meter" in rb.schema.names)
    assert meter[0].values[0].as_py() == 1000.0
    K = next(rb.column("Pinhole:image_from_camera") for rb in depth["batches"] if "Pinhole:image_from_camera" in rb.schema.names)
    with open_feed(FEED) as reader:
        info = next(f.info for f in reader.frames() if f.info is not None)
    k = np.asarray(K[0].values[0].as_py(), dtype=float).reshape(3, 3).T  # rerun stores the matrix column-major
    assert np.allclose(k, [[info.fx, 0, info.cx], [0, info.fy, info.cy], [0, 0, 1]])
    bodies = [p for p in got if p.startswith("/world/body/")]
    assert bodies, "no body drawn"
    body = got[bodies[0]]
    assert {"Points3D:positions", "LineStrips3D:strips"} <= body["columns"] and body["rows"] >= 10
    strips = next(rb.column("LineStrips3D:strips") for rb in body["batches"] if "LineStrips3D:strips" in rb.schema.names)
    from handover.shared.body import Joint

    with open_feed(FEED) as reader:
        b0 = next(f.body for f in reader.frames() if f.body is not None and f.body.bodies).bodies[0]
    tracked = b0.confidence > 0  # a joint out of view (confidence 0) draws no bone
    want = sum(bool(tracked[Joint[a]] and tracked[Joint[b]]) for a, b in BONES)
    assert len(BONES) == 31 and 0 < want and len(strips[0].values) == want
    # one time line: everything at the feed's own stamps, the event at the clock's
    on_line = sorted(set(cam["stamps"] + depth["stamps"] + body["stamps"]))
    assert set(on_line) <= set(stamps) and on_line[0] == first
    assert got["/events"]["stamps"] and all(first <= s <= stamps[-1] + 1e9 for s in got["/events"]["stamps"])
    verify(tmp_path / "feed.rrd")


def test_a_service_that_stops_ends_its_live_stream_cleanly(tmp_path, cell):
    """camera_replay streams to a rerun proxy that a live viewer (a saving client) watches; on
    SIGTERM it flushes and disconnects before it exits, so the proxy sees the stream end (no
    ``h2 protocol error``) and the viewer got the camera."""
    port, viewer_port, bus_port = free_port(), free_port(), free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    proxy_log, viewer_log = tmp_path / "proxy.log", tmp_path / "viewer.log"
    proxy = subprocess.Popen([rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                             stdout=subprocess.DEVNULL, stderr=proxy_log.open("w"), start_new_session=True)
    viewer = service = None
    try:
        assert wait_for(lambda: subprocess.run(["bash", "-c", f"exec 3<>/dev/tcp/127.0.0.1/{port}"], check=False).returncode == 0, 15)
        viewer = subprocess.Popen([rerun_binary(), url, "--save", str(tmp_path / "viewer.rrd"), "--bind", "127.0.0.1",
                                   "--port", str(viewer_port)], stdout=subprocess.DEVNULL, stderr=viewer_log.open("w"),
                                  start_new_session=True)
        env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{bus_port}"]',
                   HANDOVER_HEARTBEAT_S="0.3", HANDOVER_REPLAY__FILE=str(FEED), HANDOVER_REPLAY__LOOP="true",
                   HANDOVER_TELEMETRY__SINK="grpc", HANDOVER_TELEMETRY__URL=url, HANDOVER_TELEMETRY__RECORDING_ID="t-live")
        service = subprocess.Popen([sys.executable, "-m", "handover.services.camera_replay"], env=env,
                                   stderr=subprocess.PIPE, text=True)
        bus = Bus(loopback_settings(connect=[bus_port], cell=cell), "test")
        frames = []
        bus.subscribe(topics.DEPTH, frames.append)
        try:
            assert wait_for(lambda: len(frames) >= 60, 30), "the replay does not play"  # two passes, streaming
        finally:
            bus.close()
        t0 = time.monotonic()
        service.send_signal(signal.SIGTERM)
        assert service.wait(timeout=5) == 0
        assert time.monotonic() - t0 < 2.5, "the stop took longer than the 2 s every service promises"
        time.sleep(0.5)
    finally:
        for p in (service, proxy):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT if p is proxy else signal.SIGTERM)
                p.wait(timeout=10)
        if viewer is not None:
            try:
                viewer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                viewer.kill()
    log_text = proxy_log.read_text() + viewer_log.read_text()
    assert "h2 protocol error" not in log_text, log_text[-2000:]
    assert "ERROR" not in log_text, log_text[-2000:]
    got = rows(tmp_path / "viewer.rrd")
    assert {"/world/camera", "/world/camera/depth"} <= set(got) and any(p.startswith("/world/body/") for p in got)


def test_closing_with_a_backlog_takes_a_bounded_time(tmp_path):
    """A service stopping with the telemetry queue full of slow work (64 jobs of 0.2 s) ends its
    stream within the close's budget, well inside the launcher's 3 s before SIGKILL."""
    from handover.shared.telemetry import CLOSE_S, FLUSH_S, QUEUE_DEPTH

    settings = Settings(telemetry=TelemetrySettings(sink="file", path=tmp_path / "slow.rrd", recording_id="t-slow"))
    tel = open_telemetry(settings, "classifier")
    done = []
    for i in range(QUEUE_DEPTH + 10):
        tel._submit("slow", lambda i=i: (time.sleep(0.2), done.append(i)))
    t0 = time.monotonic()
    tel.close()
    took = time.monotonic() - t0
    assert took < CLOSE_S + FLUSH_S + 0.5, f"close took {took:.2f} s"
    assert 0 < len(done) < QUEUE_DEPTH, "the backlog was neither started nor dropped"
    assert tel.dropped >= 10
    tel.close()  # twice: nothing
    assert entities(tmp_path / "slow.rrd") >= {"/events"}  # the file has its footer: RrdReader opens it


def test_the_looping_demos_recording_stays_bounded(tmp_path):
    """``handover demo --loop``: the proxy keeps the newest ``memory_limit`` of the stream and the
    .rrd is that window: ~90 MB logged, a file under twice the 16 MiB limit, the newest frames in
    it, the oldest gone, and it verifies."""
    import rerun as rr

    from handover.demo import RerunProxy, finalize_rrd

    limit = 16 * 2**20
    proxy = RerunProxy(tmp_path / "run.stream.rrd", free_port(), memory_limit="16MiB")
    try:
        assert proxy.ready()
        rec = rr.RecordingStream("handover", recording_id="t-loop")
        rec.connect_grpc(proxy.url)
        rng = np.random.default_rng(0)
        rec.log("note", rr.TextDocument("a static note"), static=True)
        n = 360
        for i in range(n):  # 256 kB of incompressible depth each: 94 MB in all
            rec.set_time("stamp", timestamp=1_700_000_000 + i / 30)
            rec.log("world/camera/depth", rr.DepthImage(rng.integers(1, 4000, (256, 512), dtype=np.uint16), meter=1000.0))
            rec.log("metrics/frame", rr.Scalars([float(i)]))
        rec.flush(timeout_sec=30)
        rec.disconnect()
        time.sleep(0.5)
        proxy.download(timeout=60)
    finally:
        proxy.stop()
    out = finalize_rrd(proxy.raw, tmp_path / "run.rrd", "handover", "t-loop")
    size = out.stat().st_size
    assert size < 2 * limit, f"{size / 2**20:.1f} MiB for a 16 MiB bound"
    got = rows(out)
    kept = sorted(got["/world/camera/depth"]["stamps"])
    last_ns = int((1_700_000_000 + (n - 1) / 30) * 1e9)
    assert abs(kept[-1] - last_ns) < 1e6, "the newest frame is missing"
    assert kept[0] > 1_700_000_000 * 10**9 + 1e9, "the oldest frames were kept: nothing bounded the stream"
    depth = got["/world/camera/depth"]["rows"]
    assert 20 <= depth < n // 2, f"{depth} of {n} frames kept"
    assert "/note" in got, "the static data logged first was dropped with the oldest frames"
    verify(out)
