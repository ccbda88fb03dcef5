"""rerun telemetry: what every service shows of itself, in one recording per run.

Why one module. Every process logs through :class:`Telemetry`, so entity paths, colours, the
time line and the blueprint are named once, and a run's processes land in one recording: they
share ``telemetry.application_id`` and ``telemetry.recording_id`` (default ``handover-<cell>``;
``handover demo`` makes one per run), and the viewer merges streams with the same ids.

Why it costs nothing when off. The sink is ``off`` by default (tests, compose). Then
:func:`open_telemetry` returns a :class:`Telemetry` without a recording stream: rerun is never
imported, and each logging method returns on its first line, before any work (the hand crop is
recomputed *inside* :meth:`Telemetry.classified`, so a caller never prepares data for a
switched-off sink). ``tests/test_telemetry.py`` checks both.

Sinks (``handover.shared.settings.TelemetrySettings``): ``grpc`` to a viewer or a ``rerun --serve-grpc``
proxy (the demo's, which saves one .rrd for the whole run); ``file`` to an .rrd of this process
(``{service}`` in the path is replaced, so each process of a run can write its own file of the
same recording); ``spawn`` a local viewer.

Entities (all 3-D ones in the robot base frame ``panda_link0``, z up):

- ``robot``: the Panda from its URDF (static), its joints as named-frame transforms on
  ``robot/joint_transforms``, and ``robot/tcp``;
- ``world/hand/<side>/crop``: the classifier's hand crop, coloured by the class it got;
  ``world/hand/<side>/joints``: the tracked wrist, palm, hand tip and thumb;
  ``world/hand/<side>/grasp``: the class's canonical grasp frame;
- ``world/plan/trajectory`` (the TCP path), ``world/plan/approach`` (standoff to grasp),
  ``world/plan/cone`` (the approach cone), ``world/plan/candidates`` (coloured by outcome),
  ``world/plan/chosen`` (the chosen candidate's gripper frame);
- ``operator``: the executive's operator as a text log; ``advice``: what the robot asks of the
  person when it cannot take the block (``TaskerState.advice``), one line per change;
  ``events``: control and trial events;
- ``metrics/latency/<name>``: latencies (ms); ``metrics/probabilities/<side>``: the seven
  class probabilities as named series; ``metrics/<name>``: other figures.

Work happens on one telemetry thread per process (a FIFO of at most QUEUE_DEPTH jobs; when it
falls behind, new jobs are dropped and counted): a service's loop only enqueues.

Time: every entry is stamped on the ``stamp`` time line with the message's own ``stamp_ns``
(the time the data describes), next to rerun's own ``log_time``.
"""

from __future__ import annotations

import atexit
import logging
import math
import os
import queue
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from handover.shared.taxonomy import GRASP_CLASSES

if TYPE_CHECKING:  # rerun is imported only by an enabled Telemetry
    from handover.shared.messages import (
        BodyFrame,
        CameraInfo,
        Control,
        DepthFrame,
        GraspEstimate,
        PlanRequest,
        PlanResult,
        RobotState,
        TaskerState,
        TrialRecord,
    )
    from handover.shared.settings import Settings, TelemetrySettings

log = logging.getLogger("handover.telemetry")

BASE_FRAME = "panda_link0"
QUEUE_DEPTH = 64
"""Log jobs waiting for the telemetry thread before new ones are dropped."""
ROBOT_RATE_HZ = 30.0
"""Robot states drawn per second (the display's rate, not the driver's)."""
TIMELINE = "stamp"

CLASS_COLORS: dict[str, str] = {
    "on-open-palm": "#4e79a7",
    "pinch-bottom": "#f28e2b",
    "pinch-top": "#e15759",
    "pinch-side": "#76b7b2",
    "lifting": "#59a14f",
    "waiting": "#edc948",
    "others": "#b07aa1",
}
"""One colour per grasp class (taxonomy order); the panel's page uses the same ones."""
assert tuple(CLASS_COLORS) == tuple(GRASP_CLASSES), "a class without a colour"
NO_CLASS_COLOR = "#9d9d9d"
OUTCOME_COLORS: dict[str, str] = {
    "ok": "#2ca02c",
    "no_ik": "#ff7f0e",
    "in_collision": "#d62728",
    "occludes_camera": "#9467bd",
    "plan_failed": "#8c564b",
    "not_tried": "#7f7f7f",
}
"""Planner candidate outcomes (handover.shared.messages.CandidateOutcomeName)."""


def rgb(hex_color: str) -> tuple[int, int, int]:
    h = hex_color.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def recording_id(settings: Settings) -> str:
    """The recording every process of this cell's run logs into."""
    return settings.telemetry.recording_id or f"handover-{settings.cell}"


def blueprint():
    """The layout: the 3-D scene left; probabilities, latencies and the operator log right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="workcell", origin="/"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="class probabilities", origin="/metrics/probabilities"),
                rrb.TimeSeriesView(name="latency (ms)", origin="/metrics/latency"),
                rrb.TextLogView(name="operator", origin="/operator"),
                rrb.TextLogView(name="to the person", origin="/advice"),
                rrb.TextLogView(name="events", origin="/events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class Telemetry:
    """One process's telemetry. Disabled (``rec is None``): every method returns at once."""

    def __init__(self, service: str, rec: Any = None, settings: TelemetrySettings | None = None):
        self.service = service
        self.rec = rec
        self.settings = settings
        self._lock = threading.Lock()
        self._last_crop: dict[str, float] = {}
        self._last_operator: str | None = None
        self._last_advice = ""
        self._urdf = None
        self._logged_robot = False
        self._last_robot = -1e9
        self._frames_done: set[str] = set()
        self.dropped = 0
        """Log jobs dropped because the telemetry thread was behind (never the service's work)."""
        self._jobs: queue.Queue | None = None
        if rec is not None:
            self._jobs = queue.Queue(maxsize=QUEUE_DEPTH)
            self._worker = threading.Thread(target=self._drain, name=f"{service}-telemetry", daemon=True)
            self._worker.start()

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    # -- plumbing -----------------------------------------------------------------------------

    def _at(self, stamp_ns: int | None) -> None:
        self.rec.set_time(TIMELINE, timestamp=(time.time_ns() if stamp_ns is None else stamp_ns) * 1e-9)

    def _in_base(self, path: str) -> None:
        """Place an entity in the robot base frame (once per entity), where the URDF's root is."""
        if path in self._frames_done:
            return
        import rerun as rr

        self.rec.log(path, rr.CoordinateFrame(BASE_FRAME), static=True)
        self._frames_done.add(path)

    def _log3d(self, path: str, archetype) -> None:
        self._in_base(path)
        self.rec.log(path, archetype)

    def _drain(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._guard(*job)

    def _submit(self, what: str, fn, *args) -> None:
        """Hand the work to the telemetry thread: a service's loop never waits on rerun (a
        frame's crop and log calls cost milliseconds). Behind by QUEUE_DEPTH jobs: drop, count."""
        try:
            self._jobs.put_nowait((what, fn, *args))
        except queue.Full:
            self.dropped += 1

    def _guard(self, what: str, fn, *args) -> None:
        """Telemetry must never take a service down: a failure is logged once per kind."""
        try:
            fn(*args)
        except Exception as exc:
            key = f"_failed_{what}"
            if not getattr(self, key, False):
                setattr(self, key, True)
                log.warning("telemetry %s failed (further failures are not logged): %s: %s", what, type(exc).__name__, exc)

    # -- figures --------------------------------------------------------------------------------

    def scalar(self, name: str, value: float | None, stamp_ns: int | None = None) -> None:
        """``metrics/<name>`` at ``stamp_ns`` (e.g. ``latency/classifier_ms``)."""
        if self.rec is None or value is None:
            return
        self._submit("scalar", self._scalar, name, value, stamp_ns)

    def _scalar(self, name, value, stamp_ns):
        import rerun as rr

        self._at(stamp_ns)
        self.rec.log(f"metrics/{name}", rr.Scalars([float(value)]))

    def latency(self, name: str, ms: float | None, stamp_ns: int | None = None) -> None:
        self.scalar(f"latency/{name}", ms, stamp_ns)

    def event(self, text: str, level: str = "INFO", stamp_ns: int | None = None) -> None:
        """A line on the ``events`` log (controls, trials, refusals)."""
        if self.rec is None:
            return
        self._submit("event", self._text, "events", f"[{self.service}] {text}", level, stamp_ns)

    def _text(self, path, text, level, stamp_ns):
        import rerun as rr

        self._at(stamp_ns)
        self.rec.log(path, rr.TextLog(text, level=level))

    # -- perception -----------------------------------------------------------------------------

    def classified(self, frame: DepthFrame, body: BodyFrame | None, info: CameraInfo, estimates: list[GraspEstimate],
                   crop_radius: float | None = None) -> None:
        """The classifier's output for one frame: per hand its probabilities (scalars), latency,
        tracked joints, grasp frame and, at most ``crop_rate_hz`` times a second, the crop it
        classified, coloured by the class it got."""
        if self.rec is None:
            return
        self._submit("classified", self._classified, frame, body, info, estimates, crop_radius)

    def _classified(self, frame, body, info, estimates, crop_radius):
        import rerun as rr

        from handover.shared.body import HAND_JOINTS
        from handover.shared.geometry import pose_matrix
        from handover.shared.handcrop import CROP_RADIUS, crop_hand

        self._at(frame.stamp_ns)
        T = pose_matrix(info.base_from_camera)
        bodies = {b.body_id: b for b in (body.bodies if body is not None else [])}
        latency = next((e.latency_ms for e in estimates if e.latency_ms is not None), None)
        if latency is not None:
            self.rec.log("metrics/latency/classifier_ms", rr.Scalars([latency]))
        now = time.monotonic()
        for e in estimates:
            base = f"world/hand/{e.side}"
            if e.status == "ok" and e.probabilities is not None:
                path = f"metrics/probabilities/{e.side}"
                if path not in self._frames_done:  # name and colour the seven series once
                    self.rec.log(path, rr.SeriesLines(names=list(GRASP_CLASSES), colors=[rgb(CLASS_COLORS[c]) for c in GRASP_CLASSES]), static=True)
                    self._frames_done.add(path)
                self.rec.log(path, rr.Scalars(e.probabilities))
            b = bodies.get(e.body_id)
            if b is None:
                continue
            joints = np.asarray(b.positions, dtype=np.float64)[list(HAND_JOINTS[e.side])]
            joints_base = joints @ T[:3, :3].T + T[:3, 3]
            color = rgb(CLASS_COLORS.get(e.label, NO_CLASS_COLOR)) if e.label else rgb(NO_CLASS_COLOR)
            self._log3d(f"{base}/joints", rr.LineStrips3D([joints_base[[0, 1, 2]], joints_base[[0, 3]]], colors=[color], radii=0.004))
            if e.grasp_pose is not None:
                G = pose_matrix(e.grasp_pose)
                self._log3d(f"{base}/grasp", rr.Arrows3D(origins=[G[:3, 3]] * 3, vectors=(G[:3, :3] * 0.05).T,
                                                         colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]))
            if e.status != "ok" or now - self._last_crop.get(e.side, -1e9) < 1.0 / self.settings.crop_rate_hz:
                continue
            self._last_crop[e.side] = now
            crop = crop_hand(frame.depth, info.fx, info.fy, info.cx, info.cy, joints[1], crop_radius or CROP_RADIUS)
            if not crop.ok:
                continue
            pts = (crop.points.astype(np.float64) + crop.center) @ T[:3, :3].T + T[:3, 3]
            self._log3d(f"{base}/crop", rr.Points3D(pts, radii=0.002, colors=[color]))
            self._log3d(f"{base}/label", rr.Points3D([joints_base[1] + (0.0, 0.0, 0.18)], radii=0.001, colors=[color],
                                                     labels=[f"{e.label} {max(e.probabilities):.2f}"], show_labels=True))

    # -- planning -------------------------------------------------------------------------------

    def planned(self, request: PlanRequest, result: PlanResult, cone_deg: float | None = None) -> None:
        """One plan: its latency, the TCP path of the trajectory and of the approach, the
        approach cone around the straight line, every candidate coloured by outcome and the
        chosen one's gripper frame."""
        if self.rec is None:
            return
        self._submit("planned", self._planned, request, result, cone_deg)

    def _planned(self, request, result, cone_deg):
        import rerun as rr

        from handover.shared import panda
        from handover.shared.geometry import pose_matrix

        self._at(result.stamp_ns)
        self.rec.log("metrics/latency/planner_ms", rr.Scalars([result.planning_time_s * 1e3]))
        self.rec.log("events", rr.TextLog(
            f"[planner] {request.kind} {request.request_id}: " + ("ok" if result.ok else f"failed: {result.error}"),
            level="INFO" if result.ok else "WARN"))
        paths = []
        for traj, name in ((result.trajectory, "trajectory"), (result.approach, "approach")):
            if traj is None or len(traj.times) == 0:
                self.rec.log(f"world/plan/{name}", rr.Clear(recursive=False))
                continue
            step = max(1, len(traj.positions) // 200)
            tcp = np.array([panda.tcp_pose(q)[:3, 3] for q in traj.positions[::step]] + [panda.tcp_pose(traj.positions[-1])[:3, 3]])
            paths.append(tcp)
            self._log3d(f"world/plan/{name}", rr.LineStrips3D([tcp], radii=0.004 if name == "trajectory" else 0.006,
                                                               colors=[(80, 160, 255) if name == "trajectory" else (255, 200, 0)]))
        cands = [c for c in result.candidates if c.grasp_pose is not None]
        if cands:
            pos = [c.grasp_pose.position for c in cands]
            self._log3d("world/plan/candidates", rr.Points3D(
                pos, radii=0.008, colors=[rgb(OUTCOME_COLORS[c.outcome]) for c in cands],
                labels=[f"{c.index}: {c.outcome}" for c in cands]))
        chosen = next((c for c in result.candidates if c.index == result.chosen), None) if result.chosen is not None else None
        if chosen is not None and chosen.grasp_pose is not None:
            G = pose_matrix(chosen.grasp_pose)
            self._log3d("world/plan/chosen", rr.Arrows3D(origins=[G[:3, 3]] * 3, vectors=(G[:3, :3] * 0.08).T,
                                                         colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)], radii=0.004))
            if chosen.standoff_pose is not None and cone_deg:
                S = pose_matrix(chosen.standoff_pose)
                self._log3d("world/plan/cone", rr.LineStrips3D(approach_cone(S[:3, 3], G[:3, 3], math.radians(cone_deg)),
                                                               colors=[(255, 200, 0)], radii=0.001))

    # -- robot and executive ----------------------------------------------------------------------

    def robot_model(self) -> None:
        """The Panda from its URDF, once (static): meshes, link frames, fixed joints."""
        if self.rec is None or self._logged_robot:
            return
        self._logged_robot = True
        self._submit("robot_model", self._robot_model)

    def _robot_model(self):
        from rerun.urdf import UrdfTree

        from handover.shared.panda import description_dir

        root = description_dir()
        # the URDF names its meshes package://example-robot-data/...; rerun resolves them here
        share = str(root.parents[2])
        current = os.environ.get("ROS_PACKAGE_PATH", "")
        if share not in current.split(os.pathsep):
            os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(p for p in (share, current) if p)
        self._urdf = UrdfTree.from_file_path(root / "urdf" / "panda.urdf", entity_path_prefix="robot")
        self._urdf.log_urdf_to_recording(self.rec)

    def robot_state(self, state: RobotState) -> None:
        """The arm at ``state.q`` and the fingers at half the gripper width each."""
        if self.rec is None:
            return
        now = time.monotonic()
        if now - self._last_robot < 1.0 / ROBOT_RATE_HZ:  # robot_sim publishes at 100+ Hz
            return
        self._last_robot = now
        self._submit("robot_state", self._robot_state, state)

    def _robot_state(self, state):
        import rerun as rr

        if self._urdf is None:
            self._robot_model()
        self._at(state.stamp_ns)
        values = {f"panda_joint{i + 1}": q for i, q in enumerate(state.q)}
        values["panda_finger_joint1"] = values["panda_finger_joint2"] = state.gripper_width / 2
        for joint in self._urdf.joints():
            if joint.name in values:
                self.rec.log("robot/joint_transforms", joint.compute_transform(values[joint.name], clamp=True))
        self.rec.log("metrics/robot/gripper_width_m", rr.Scalars([state.gripper_width]))

    def operator(self, state: TaskerState) -> None:
        """The executive's operator, one log line per change (with the predicates that hold), and
        its advice to the person, one line per change (an empty advice is logged as withdrawn)."""
        if self.rec is None:
            return
        if state.advice != self._last_advice:
            self._last_advice = state.advice
            self._submit("advice", self._text, "advice", state.advice or "(no advice: the robot can take the block)",
                         "WARN" if state.advice else "INFO", state.stamp_ns)
        if state.operator == self._last_operator:
            return
        self._last_operator = state.operator
        true = ", ".join(k for k, v in sorted(state.logical_state.items()) if v)
        self._submit("operator", self._text, "operator", f"{state.operator}  [{true}]" + (f"  {state.note}" if state.note else ""),
                    "WARN" if state.estopped else "INFO", state.stamp_ns)

    def control(self, msg: Control) -> None:
        if self.rec is None:
            return
        self.event(f"control {msg.action}" + (f" {msg.method}" if msg.method else ""), "WARN" if msg.action == "estop" else "INFO", msg.stamp_ns)

    def trial(self, rec: TrialRecord) -> None:
        if self.rec is None:
            return
        self.event(f"trial {rec.trial_id} ({rec.method}): {rec.outcome}, total {rec.total_execution_s} s", "INFO", rec.stamp_ns)

    # -- lifecycle ------------------------------------------------------------------------------

    def close(self, timeout: float = 5.0) -> None:
        """Log what is queued, flush and end the stream (the file sink writes its footer here)."""
        if self.rec is None:
            return
        self._jobs.put(None)
        self._worker.join(timeout)
        rec, self.rec = self.rec, None
        try:
            rec.flush()
            rec.disconnect()
        except Exception as exc:
            log.warning("closing telemetry: %s: %s", type(exc).__name__, exc)


def approach_cone(apex_far: np.ndarray, tip: np.ndarray, half_angle: float, n: int = 16) -> list[np.ndarray]:
    """Line strips outlining a cone with its tip at ``tip`` opening towards ``apex_far`` (the
    standoff): a circle at the standoff and ``n // 2`` generators, for a wireframe view."""
    axis = np.asarray(apex_far, float) - np.asarray(tip, float)
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return []
    a = axis / length
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    r = length * math.tan(half_angle)
    ring = [tip + axis + r * (math.cos(t) * u + math.sin(t) * v) for t in np.linspace(0, 2 * math.pi, n + 1)]
    strips = [np.array(ring)]
    strips += [np.array([tip, ring[i]]) for i in range(0, n, 2)]
    return strips


class TelemetryError(ValueError):
    """Telemetry is asked for but cannot run as configured; the message says why and what to do."""


def open_telemetry(settings: Settings, service: str) -> Telemetry:
    """This process's telemetry, per ``settings.telemetry``; off: a disabled one (no rerun)."""
    cfg = settings.telemetry
    if cfg.sink == "off":
        return Telemetry(service)
    try:
        import rerun as rr
    except ImportError:  # the `telemetry` extra: a service image leaves it out unless built with it
        raise TelemetryError(f"telemetry.sink is {cfg.sink} but rerun-sdk is not installed: "
                         "pip install 'handover[telemetry]', or set HANDOVER_TELEMETRY__SINK=off") from None

    rec = rr.RecordingStream(cfg.application_id, recording_id=recording_id(settings))
    if cfg.sink == "grpc":
        rec.connect_grpc(cfg.url, default_blueprint=blueprint())
    elif cfg.sink == "file":
        if cfg.path is None:
            raise ValueError("telemetry.sink is file but telemetry.path is not set")
        path = str(cfg.path).replace("{service}", service)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        rec.save(path, default_blueprint=blueprint())
    elif cfg.sink == "spawn":
        rec.spawn(default_blueprint=blueprint())
    tel = Telemetry(service, rec, cfg)
    atexit.register(tel.close)  # the file sink's footer, the proxy's last batch
    tel.event(f"{service} joined the recording ({cfg.sink})")
    log.info("telemetry: %s sink, recording %s", cfg.sink, recording_id(settings))
    return tel
