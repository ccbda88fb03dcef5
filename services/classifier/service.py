"""The classifier shell: the latest depth frame in, one GraspEstimate per tracked hand out.

It always works on the newest depth frame (a ring of depth 1; frames it could not get to are
counted as dropped, never queued), pairs it with the body frame of the nearest stamp (within
``classifier.max_body_skew_s``; the tracker's frame may arrive a moment after the image), and
publishes the core's estimates. A frame that comes a moment before the camera's first info
waits for it as briefly; one that finds none is counted (``no_camera_info``), never lost
silently. Status detail: processed frames, dropped frames, latency percentiles of crop +
inference, and the model's file and hash. Without a usable model the
service says why in its state and publishes nothing: no model, no estimates, no guesses.
"""

from __future__ import annotations

import logging
import time
from collections import deque


from handover.services.classifier.core import Classifier
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel, ModelError
from handover.shared import topics
from handover.shared.messages import BodyFrame
from handover.shared.runtime import ServiceContext, percentiles_ms, service_main
from handover.shared.telemetry import open_telemetry

NAME = "classifier"
BODY_WAIT_S = 0.02
"""How long a frame waits for its body frame, or for the camera's first info (each its own topic)."""
log = logging.getLogger("handover.classifier")


def _nearest(bodies: deque, stamp_ns: int, skew_s: float) -> BodyFrame | None:
    best = min(list(bodies), key=lambda b: abs(b.stamp_ns - stamp_ns), default=None)
    if best is None or abs(best.stamp_ns - stamp_ns) > skew_s * 1e9:
        return None
    return best


def setup(ctx: ServiceContext):
    cfg = ctx.settings.classifier
    path = cfg.model or DEFAULT_MODEL
    try:
        model = GraspModel.load(path)
    except ModelError as exc:
        ctx.state = f"no model: {exc}"
        log.error("%s", exc)
        return None
    core = Classifier(model, cfg)
    telemetry = open_telemetry(ctx.settings, NAME)
    depth = ctx.bus.latest(topics.DEPTH)
    info = ctx.bus.latest(topics.CAMERA_INFO)
    bodies: deque[BodyFrame] = deque(maxlen=32)
    ctx.bus.subscribe(topics.BODY, bodies.append)
    latencies: deque[float] = deque(maxlen=600)
    counts = {"frames": 0, "estimates": 0, "no_camera_info": 0}

    def detail() -> dict:
        return {
            "model": str(path),
            "model_sha256": model.card["sha256"][:16],
            "frames": counts["frames"],
            "estimates": counts["estimates"],
            "dropped_frames": depth.dropped,
            "no_camera_info": counts["no_camera_info"],
            **percentiles_ms("latency", latencies, digits=3),
        }

    ctx.detail_fn = detail
    ctx.state = "waiting for frames"

    def loop() -> None:
        while not ctx.stop.is_set():
            frame = depth.take(timeout=0.1)
            if frame is None:
                continue
            cam = info.get() or info.take(timeout=BODY_WAIT_S)
            if cam is None:
                counts["no_camera_info"] += 1
                ctx.state = "waiting for camera info"
                continue
            body = _nearest(bodies, frame.stamp_ns, cfg.max_body_skew_s)
            deadline = time.monotonic() + BODY_WAIT_S
            while body is None and time.monotonic() < deadline and not ctx.stop.is_set():
                time.sleep(0.002)
                body = _nearest(bodies, frame.stamp_ns, cfg.max_body_skew_s)
            t0 = time.perf_counter()
            try:
                estimates = core.classify(frame, body, cam)
            except ValueError as exc:  # a frame that contradicts its camera info: count, drop
                ctx.bus.counters.error("DepthFrame", str(exc), decode_error=False)
                continue
            latencies.append((time.perf_counter() - t0) * 1e3)
            for e in estimates:
                ctx.bus.publish(topics.GRASP, e)
            telemetry.classified(frame, body, cam, estimates, core.radius)  # off: returns at once
            counts["frames"] += 1
            counts["estimates"] += len(estimates)
            ctx.state = "running"

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
