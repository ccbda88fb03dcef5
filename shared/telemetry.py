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

- ``world/camera``: the depth camera's pose (``panda_link0`` -> ``depth_camera_link``, a named
  transform) and, under it, ``world/camera/depth``: the pinhole model (intrinsics, resolution,
  optical axes RDF) and the depth image in metres (``meter`` = 1000 mm), at most
  ``depth_rate_hz`` frames a second (a 640x576 frame is 737 kB uncompressed);
  ``world/body/<id>``: every tracked body of the feed, its joints as points and its bones (the
  Azure Kinect Body Tracking SDK's joint hierarchy, :data:`BONES`) as line strips, in the camera
  frame. camera_replay logs these, as it publishes them (:meth:`Telemetry.feed`).

Work happens on one telemetry thread per process (a FIFO of at most QUEUE_DEPTH jobs; when it
falls behind, new jobs are dropped and counted): a service's loop only enqueues.

Time: every entry is stamped on the ``stamp`` time line with the message's own ``stamp_ns``
(the time the data describes), next to rerun's own ``log_time``. Entries without a message (an
event) take the process's clock (:mod:`handover.shared.clock`). Every service stamps in that one
base, so the ``stamp`` timeline is one time line: the recording's time while a feed is replayed,
wall time live, and the panel shows the same instants (written in UTC with the zone named; rerun's
viewer writes the axis in the zone its settings choose).

Ending cleanly. :meth:`Telemetry.close` (the runner calls :func:`close_all` when a service stops)
logs what is queued within a deadline, drops the rest, flushes and disconnects: a live viewer
sees the stream end. A process that exits with a stream still open (killed after a slow stop,
say) leaves the proxy with ``h2 protocol error: error reading a body from connection``.

Bounded under ``--loop``. ``handover demo --loop`` runs forever, so its proxy keeps the newest
``handover.demo.LOOP_RRD_LIMIT`` (256 MiB) of data in memory instead of saving everything
(``rerun --serve-grpc --server-memory-limit``; the static data, such as the robot's URDF, stays),
and the run's .rrd is what the proxy still holds when the demo stops (see :mod:`handover.demo`).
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

from handover.shared.clock import Clock, process_clock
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
CAMERA_FRAME = "depth_camera_link"
IMAGE_FRAME = "depth_camera_link/image"
"""The depth image's 2-D frame: the pinhole model maps it from CAMERA_FRAME."""
CLOSE_S = 1.0
"""How long a closing Telemetry keeps logging what is queued before it drops the rest (the
runner promises a stop within 2 s)."""
FLUSH_S = 0.5
"""How long a closing Telemetry waits for its sink to take what was logged. Before, a close could
wait 5 s for the queue and forever for the flush, and the launcher kills a service still up 3 s
after SIGTERM: a killed process leaves a live stream cut mid-message."""
BODY_RATE_HZ = 30.0
"""Body frames drawn per second (the Kinect's rate)."""

BONES: tuple[tuple[str, str], ...] = (
    ("PELVIS", "SPINE_NAVEL"), ("SPINE_NAVEL", "SPINE_CHEST"), ("SPINE_CHEST", "NECK"), ("NECK", "HEAD"),
    ("HEAD", "NOSE"), ("HEAD", "EYE_LEFT"), ("HEAD", "EAR_LEFT"), ("HEAD", "EYE_RIGHT"), ("HEAD", "EAR_RIGHT"),
    ("SPINE_CHEST", "CLAVICLE_LEFT"), ("CLAVICLE_LEFT", "SHOULDER_LEFT"), ("SHOULDER_LEFT", "ELBOW_LEFT"),
    ("ELBOW_LEFT", "WRIST_LEFT"), ("WRIST_LEFT", "HAND_LEFT"), ("HAND_LEFT", "HANDTIP_LEFT"), ("WRIST_LEFT", "THUMB_LEFT"),
    ("SPINE_CHEST", "CLAVICLE_RIGHT"), ("CLAVICLE_RIGHT", "SHOULDER_RIGHT"), ("SHOULDER_RIGHT", "ELBOW_RIGHT"),
    ("ELBOW_RIGHT", "WRIST_RIGHT"), ("WRIST_RIGHT", "HAND_RIGHT"), ("HAND_RIGHT", "HANDTIP_RIGHT"), ("WRIST_RIGHT", "THUMB_RIGHT"),
    ("PELVIS", "HIP_LEFT"), ("HIP_LEFT", "KNEE_LEFT"), ("KNEE_LEFT", "ANKLE_LEFT"), ("ANKLE_LEFT", "FOOT_LEFT"),
    ("PELVIS", "HIP_RIGHT"), ("HIP_RIGHT", "KNEE_RIGHT"), ("KNEE_RIGHT", "ANKLE_RIGHT"), ("ANKLE_RIGHT", "FOOT_RIGHT"),
)  # fmt: skip
"""The skeleton as (parent, child) joints: the Azure Kinect Body Tracking SDK's joint hierarchy
(31 bones for 32 joints; every joint but the pelvis has one parent)."""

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
    """The layout: the 3-D scene left; the depth image, probabilities, latencies and the operator
    log right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="workcell", origin="/"),
            rrb.Vertical(
                rrb.Spatial2DView(name="depth", origin="/world/camera/depth"),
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

    def __init__(self, service: str, rec: Any = None, settings: TelemetrySettings | None = None, clock: Clock | None = None):
        self.service = service
        self.rec = rec
        """The recording stream while open (None: disabled or closed, every method returns at once)."""
        self._sink = rec
        """The stream the telemetry thread logs into (kept while a close drains the queue)."""
        self.settings = settings
        self.clock = clock or process_clock()
        """Stamps entries that carry no message of their own (events) in the run's one time base."""
        self._last_depth = -1e9
        self._last_body = -1e9
        self._camera: tuple | None = None
        self._bodies_shown: set[int] = set()
        self._closing_by: float | None = None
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
            with _open_lock:
                _open.append(self)

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    # -- plumbing -----------------------------------------------------------------------------

    def _at(self, stamp_ns: int | None) -> None:
        ns = self.clock.now_ns() if stamp_ns is None else stamp_ns
        self._sink.set_time(TIMELINE, timestamp=np.datetime64(int(ns), "ns"))  # exact: a float of seconds rounds to 240 ns

    def _in_base(self, path: str) -> None:
        """Place an entity in the robot base frame (once per entity), where the URDF's root is."""
        if path in self._frames_done:
            return
        import rerun as rr

        self._sink.log(path, rr.CoordinateFrame(BASE_FRAME), static=True)
        self._frames_done.add(path)

    def _log3d(self, path: str, archetype) -> None:
        self._in_base(path)
        self._sink.log(path, archetype)

    def _drain(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if self._closing_by is not None and time.monotonic() > self._closing_by:
                continue  # closing and out of time: drop what is left, up to the end marker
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
        self._sink.log(f"metrics/{name}", rr.Scalars([float(value)]))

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
        self._sink.log(path, rr.TextLog(text, level=level))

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
            self._sink.log("metrics/latency/classifier_ms", rr.Scalars([latency]))
        now = time.monotonic()
        for e in estimates:
            base = f"world/hand/{e.side}"
            if e.status == "ok" and e.probabilities is not None:
                path = f"metrics/probabilities/{e.side}"
                if path not in self._frames_done:  # name and colour the seven series once
                    self._sink.log(path, rr.SeriesLines(names=list(GRASP_CLASSES), colors=[rgb(CLASS_COLORS[c]) for c in GRASP_CLASSES]), static=True)
                    self._frames_done.add(path)
                self._sink.log(path, rr.Scalars(e.probabilities))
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

    # -- the feed -------------------------------------------------------------------------------

    def feed(self, msg) -> None:
        """One message of the camera feed, as camera_replay publishes it: a CameraInfo sets the
        camera's pose and pinhole model (logged when they change), a DepthFrame is drawn as a depth
        image at most ``depth_rate_hz`` times a second, a BodyFrame's bodies as joints and bones."""
        if self.rec is None:
            return
        kind = type(msg).__name__
        now = time.monotonic()
        if kind == "CameraInfo":
            key = (msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy, msg.base_from_camera.position,
                   msg.base_from_camera.orientation, msg.parent_frame)
            if key != self._camera:
                self._camera = key
                self._submit("camera", self._camera_model, msg)
        elif kind == "DepthFrame":
            if self._camera is not None and now - self._last_depth >= 1.0 / self.settings.depth_rate_hz:
                self._last_depth = now
                self._submit("depth", self._depth, msg)
        elif kind == "BodyFrame":
            if now - self._last_body >= 1.0 / BODY_RATE_HZ:
                self._last_body = now
                self._submit("body", self._body, msg)

    def _camera_model(self, info):
        import rerun as rr

        self._at(info.stamp_ns)
        p, q = info.base_from_camera.position, info.base_from_camera.orientation
        self._sink.log("world/camera", rr.Transform3D(translation=p, quaternion=q, parent_frame=info.parent_frame,
                                                    child_frame=CAMERA_FRAME))
        K = [[info.fx, 0.0, info.cx], [0.0, info.fy, info.cy], [0.0, 0.0, 1.0]]
        self._sink.log("world/camera/depth", rr.Pinhole(image_from_camera=K, resolution=[info.width, info.height],
                                                      camera_xyz=rr.ViewCoordinates.RDF, parent_frame=CAMERA_FRAME,
                                                      child_frame=IMAGE_FRAME, image_plane_distance=0.3))
        if "world/camera/depth" not in self._frames_done:
            self._sink.log("world/camera/depth", rr.CoordinateFrame(IMAGE_FRAME), static=True)
            self._frames_done.add("world/camera/depth")

    def _depth(self, frame):
        import rerun as rr

        self._at(frame.stamp_ns)
        self._sink.log("world/camera/depth", rr.DepthImage(frame.depth, meter=1000.0, colormap="turbo"))

    def _body(self, body):
        import rerun as rr

        from handover.shared.body import Joint

        self._at(body.stamp_ns)
        seen = set()
        pairs = [(int(Joint[a]), int(Joint[b])) for a, b in BONES]
        for b in body.bodies:
            path = f"world/body/{b.body_id}"
            if path not in self._frames_done:  # bodies are in the camera frame
                self._sink.log(path, rr.CoordinateFrame(CAMERA_FRAME), static=True)
                self._frames_done.add(path)
            pos = np.asarray(b.positions, dtype=np.float32)
            tracked = np.asarray(b.confidence) > 0  # 0: out of view, the SDK's position is a guess
            bones = [pos[[i, j]] for i, j in pairs if tracked[i] and tracked[j]]
            self._sink.log(path, rr.Points3D(pos[tracked], radii=0.012, colors=[(230, 230, 230)]),
                         rr.LineStrips3D(bones, radii=0.006, colors=[(120, 200, 255)]))
            seen.add(b.body_id)
        for gone in self._bodies_shown - seen:  # a body that left the view is cleared, not frozen
            self._sink.log(f"world/body/{gone}", rr.Clear(recursive=False))
        self._bodies_shown = seen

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
        self._sink.log("metrics/latency/planner_ms", rr.Scalars([result.planning_time_s * 1e3]))
        self._sink.log("events", rr.TextLog(
            f"[planner] {request.kind} {request.request_id}: " + ("ok" if result.ok else f"failed: {result.error}"),
            level="INFO" if result.ok else "WARN"))
        paths = []
        for traj, name in ((result.trajectory, "trajectory"), (result.approach, "approach")):
            if traj is None or len(traj.times) == 0:
                self._sink.log(f"world/plan/{name}", rr.Clear(recursive=False))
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
        self._urdf.log_urdf_to_recording(self._sink)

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
                self._sink.log("robot/joint_transforms", joint.compute_transform(values[joint.name], clamp=True))
        self._sink.log("metrics/robot/gripper_width_m", rr.Scalars([state.gripper_width]))
        self._sink.log("metrics/robot/speed_scale", rr.Scalars([state.speed_scale]))  # < 1: slowed near a hand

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

    def close(self, timeout: float = CLOSE_S) -> None:
        """Log what is queued for at most ``timeout`` s (then drop the rest), flush and end the
        stream: the file sink writes its footer, a gRPC sink closes its stream, so a live viewer
        sees the end of the stream rather than a broken connection. Safe to call twice."""
        with self._lock:
            if self.rec is None:
                return
            rec, self.rec = self.rec, None  # new log calls return at once from here on
        self._closing_by = time.monotonic() + timeout
        self._jobs.put(None)  # blocks only while the queue is full; the worker drains it
        self._worker.join(timeout)
        try:
            rec.flush(timeout_sec=FLUSH_S)
            rec.disconnect()
        except Exception as exc:
            log.warning("closing telemetry: %s: %s", type(exc).__name__, exc)
        with _open_lock:
            if self in _open:
                _open.remove(self)


_open: list[Telemetry] = []
_open_lock = threading.Lock()


def close_all(timeout: float = CLOSE_S) -> None:
    """End every open telemetry stream of this process (the runner calls it when a service
    stops), each within ``timeout``."""
    with _open_lock:
        tels = list(_open)
    for tel in tels:
        tel.close(timeout)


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


def open_telemetry(settings: Settings, service: str, clock: Clock | None = None) -> Telemetry:
    """This process's telemetry, per ``settings.telemetry``; off: a disabled one (no rerun).
    ``clock``: what stamps entries without a message (default: the process's clock)."""
    cfg = settings.telemetry
    if cfg.sink == "off":
        return Telemetry(service, clock=clock)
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
    tel = Telemetry(service, rec, cfg, clock)
    atexit.register(tel.close)  # the file sink's footer, the proxy's last batch
    tel.event(f"{service} joined the recording ({cfg.sink})")
    log.info("telemetry: %s sink, recording %s", cfg.sink, recording_id(settings))
    return tel
