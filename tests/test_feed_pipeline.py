"""The bundled recording through real processes: camera_replay -> classifier over loopback Zenoh."""

import signal
import time

import numpy as np

from handover.services.classifier.model import DEFAULT_MODEL
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.feed import open_feed
from handover.shared.messages import Truth
from tests.conftest import free_port, loopback_settings, start_service

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"


def test_replay_and_classifier_on_the_bundled_recording(cell):
    truth = {}
    with open_feed(FEED) as reader:
        for item in reader:
            if isinstance(item.message, Truth):
                truth[item.message.stamp_ns] = {h.side: h.label for h in item.message.hands}
    p_rep, p_cls, p_test = free_port(), free_port(), free_port()
    classifier = start_service("classifier", cell, p_cls, [p_rep])
    # the test listens too, so the replay links to it as it starts; the replay awaits the
    # classifier's and the test's liveliness (declared after the test's subscribers) before its first
    # frame, so a slow link on a loaded machine cannot cost the first frames
    bus = Bus(loopback_settings(listen=p_test, connect=[p_rep, p_cls], cell=cell), "test")
    depth_at, estimates, status = [], {}, {}
    bus.subscribe(topics.DEPTH, lambda m: depth_at.append((time.monotonic(), m.stamp_ns)))
    bus.subscribe(topics.GRASP, lambda e: estimates.setdefault(e.source_stamp_ns, {}).__setitem__(e.side, e))
    bus.subscribe(topics.STATUS, lambda s: status.__setitem__(s.service, s))
    bus.declare_alive()
    replay = None
    try:
        assert wait_for(lambda: "classifier" in bus.alive(timeout=0.3), 30)
        # quarter speed: the classifier keeps only the newest frame, and at 7.5 fps a loaded CI
        # machine leaves it time for nearly every one (the rate itself is checked against the
        # replay's own schedule)
        replay = start_service(
            "camera_replay", cell, p_rep, [p_cls, p_test], HANDOVER_REPLAY__FILE=str(FEED), HANDOVER_REPLAY__START_DELAY_S="0.5",
            HANDOVER_REPLAY__AWAIT_SERVICES='["classifier", "test"]', HANDOVER_REPLAY__SPEED="0.25",
        )
        assert wait_for(lambda: status.get("camera_replay") is not None and status["camera_replay"].state == "finished", 60)

        # the classifier accounts for every frame: classified, or dropped for a newer one (it keeps
        # only the newest: a loaded machine may make it skip one), never lost silently
        def accounted() -> int:
            d = status["classifier"].detail
            return d["frames"] + d["dropped_frames"] + d["no_camera_info"]

        assert wait_for(lambda: "classifier" in status and accounted() == len(truth) and len(estimates) == status["classifier"].detail["frames"], 10), (
            status["classifier"].detail if "classifier" in status else "no classifier status", len(estimates))
        detail = status["classifier"].detail
        assert detail["frames"] >= 0.9 * len(truth), detail

        # the replay: every frame, at a quarter of the recorded 30 fps (loosely: CI shares two cores)
        assert sorted(s for _, s in depth_at) == sorted(truth)
        t = np.array([a for a, _ in depth_at])
        assert abs((len(t) - 1) / (t[-1] - t[0]) - 7.5) < 1.25

        # the classifier: an estimate for every frame it classified; labels match the truth on >= 90 %
        assert set(estimates) <= set(truth)
        right = [estimates[s]["right"] for s in sorted(estimates)]
        agree = sum(e.status == "ok" and e.label == truth[e.source_stamp_ns]["right"] for e in right)
        assert agree >= 0.9 * len(right), (f"{agree}/{len(right)}", [(e.status, e.label, e.reason) for e in right])

        # malformed frames are counted and survived
        bus.put_raw(topics.DEPTH.key(cell), b"definitely not a depth frame, just garbage")
        assert wait_for(lambda: status["classifier"].decode_errors.get("DepthFrame", 0) >= 1, 10)
        assert classifier.poll() is None
        assert status["classifier"].detail["latency_p50_ms"] is not None
    finally:
        bus.close()
        for p in (replay, classifier):
            if p is not None:
                p.send_signal(signal.SIGTERM)
                assert p.wait(timeout=10) == 0
