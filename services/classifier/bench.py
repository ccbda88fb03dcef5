"""``handover classifier bench``: the classifier's speed on the real code path.

Three figures, each measured in a fresh worker process with its thread counts fixed before
numpy, onnxruntime or torch load (BLAS and the runtimes read them once):

- latency: crop + sampling + inference of whole frames of a recorded feed (both hands of the
  body), one thread, p50/p99 per frame (target p50 <= 10 ms);
- crop: the same frames cut alone (``core.cut_hands``, the classifier's own call), per hand
  cut, p50/p99 (target p50 <= 1 ms);
- throughput: two such workers at once, one per core, frames per second in total (>= 90);
- network: onnxruntime against eager torch on the same normalised clouds, batch 1 and batch 8,
  one thread each (targets >= 1.5x and >= 2.5x). Needs torch (the ``train`` extra); without it
  the comparison is reported as unavailable, not guessed;
- bus: a depth frame published -> its GraspEstimates received, through a real classifier
  service process over loopback Zenoh at 30 fps (target p99 <= 30 ms).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from handover.shared.feed.contract import BUNDLED_FEED
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _frames(feed: Path):
    """The feed's camera info and its (depth, body) frames."""
    from handover.shared.feed import open_feed

    with open_feed(feed) as reader:
        frames = [f for f in reader.frames() if f.body is not None and f.info is not None]
    return frames[-1].info, [(f.depth, f.body) for f in frames]


def worker_frames(model_path: str, feed: str, n: int) -> dict:
    """Classify ``n`` frames (cycling the feed) in this process; per-frame times."""
    from handover.services.classifier.core import Classifier, cut_hands
    from handover.services.classifier.model import GraspModel

    info, frames = _frames(Path(feed))
    core = Classifier(GraspModel.load(model_path, threads=1))
    for d, b in frames[:5]:
        core.classify(d, b, info)  # warm-up
    times = []
    t_start = time.perf_counter()
    for i in range(n):
        d, b = frames[i % len(frames)]
        t0 = time.perf_counter()
        core.classify(d, b, info)
        times.append(time.perf_counter() - t0)
    wall = time.perf_counter() - t_start
    # the crop alone, hand by hand, as the classifier cuts it (its own seed, threshold, radius, size)
    crop_ms = []
    for i in range(n):
        d, b = frames[i % len(frames)]
        t0 = time.perf_counter()
        cuts = cut_hands(d, b, info, core.settings.seed, core.settings.min_confidence, core.radius, core.n_points)
        dt = time.perf_counter() - t0
        made = sum(c.crop is not None for c in cuts)
        if made:
            crop_ms.append(dt * 1e3 / made)
    return {"times_ms": [t * 1e3 for t in times], "wall_s": wall, "hands_per_frame": 2, "crop_ms_per_hand": crop_ms}


def worker_network(model_path: str, n: int) -> dict:
    """onnxruntime vs eager torch, network only, batch 1 and 8, one thread."""
    from handover.services.classifier.features import network_inputs
    from handover.services.classifier.model import GraspModel

    out: dict = {}
    model = GraspModel.load(model_path, threads=1)
    rng = np.random.default_rng(0)
    try:
        import torch

        from handover.services.classifier.training.export import load_checkpoint

        torch.set_num_threads(1)
        ckpt = Path(model_path).with_suffix(".pt")
        net = load_checkpoint(ckpt)[0] if ckpt.exists() else None
        if net is None:
            from handover.services.classifier.training.model import PointNet2

            net = PointNet2().eval()  # speed does not depend on the weights
    except ImportError:
        torch, net = None, None
    for batch in (1, 8):
        xyz = rng.normal(0, 0.4, (batch, model.card["n_points"], 3)).astype(np.float32)
        inputs = network_inputs(xyz)

        def timed(fn) -> float:
            for _ in range(5):
                fn()
            ts = []
            for _ in range(n):
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
            return float(np.median(ts) * 1e3)

        entry = {"onnxruntime_ms": timed(lambda: model.logits(inputs))}
        if torch is not None:
            tin = [torch.from_numpy(a) for a in inputs]
            with torch.inference_mode():
                entry["torch_ms"] = timed(lambda: net(*tin))
            entry["speedup"] = entry["torch_ms"] / entry["onnxruntime_ms"]
        else:
            entry["torch_ms"] = None
            entry["speedup"] = None
        out[f"batch{batch}"] = entry
    return out


def bus_latency(model: Path, feed: Path, n: int = 300, rate_hz: float = 30.0) -> dict:
    """Depth frame published -> GraspEstimate received, across processes over loopback Zenoh.

    This process plays the feed's frames at ``rate_hz`` with fresh CLOCK_MONOTONIC stamps
    (system-wide on Linux); a real classifier service answers; the latency of a frame is the
    time from its publication to the arrival of its last hand's estimate.
    """
    from handover.shared import topics
    from handover.shared.bus import Bus, free_port, wait_for
    from handover.shared.settings import BusSettings, ClassifierSettings, Settings

    info, frames = _frames(feed)
    port = free_port()
    cell = f"clsbench{port}"
    env = dict(os.environ, **THREAD_ENV, HANDOVER_CELL=cell, HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{port}"]', HANDOVER_CLASSIFIER__MODEL=str(model))
    proc = subprocess.Popen([sys.executable, "-m", "handover.services.classifier"], env=env, stderr=subprocess.DEVNULL)
    bus = Bus(Settings(cell=cell, bus=BusSettings(connect=[f"tcp/127.0.0.1:{port}"]), classifier=ClassifierSettings(model=model)), "classifier_bench")
    got: dict[int, list[int]] = {}
    bus.subscribe(topics.GRASP, lambda e: got.setdefault(e.source_stamp_ns, []).append(time.monotonic_ns()))
    try:
        if not wait_for(lambda: "classifier" in bus.alive(timeout=0.5), 30):
            raise RuntimeError("the classifier service did not come up")
        sent = []
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        for i in range(n + 10):
            depth, body = frames[i % len(frames)]
            stamp = time.monotonic_ns()
            bus.publish(topics.CAMERA_INFO, info.model_copy(update={"stamp_ns": stamp, "cell": cell}))
            bus.publish(topics.BODY, body.model_copy(update={"stamp_ns": stamp, "cell": cell}))
            bus.publish(topics.DEPTH, depth.model_copy(update={"stamp_ns": stamp, "cell": cell}))
            if i >= 10:  # the first frames warm the service up
                sent.append(stamp)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        wait_for(lambda: all(s in got for s in sent[-5:]), 3)
    finally:
        bus.close()
        proc.terminate()
        proc.wait(timeout=10)
    lat = [(max(got[s]) - s) / 1e6 for s in sent if s in got]
    return {
        "frames": len(sent),
        "answered": len(lat),
        "rate_hz": rate_hz,
        "p50_ms": float(np.percentile(lat, 50)) if lat else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat else None,
    }


def _spawn(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, **THREAD_ENV)
    return subprocess.Popen([sys.executable, "-m", "handover.services.classifier.bench", *args], env=env, stdout=subprocess.PIPE, text=True)


def _collect(p: subprocess.Popen) -> dict:
    out, _ = p.communicate(timeout=900)
    if p.returncode != 0:
        raise RuntimeError(f"bench worker failed with code {p.returncode}")
    return json.loads(out.strip().splitlines()[-1])


def run(model: Path, feed: Path = BUNDLED_FEED, frames: int = 300, network_runs: int = 100) -> dict:
    single = _collect(_spawn(["frames", str(model), str(feed), str(frames)]))
    t = np.asarray(single["times_ms"])
    crop = np.asarray(single["crop_ms_per_hand"])
    crop_p50 = float(np.percentile(crop, 50)) if len(crop) else None
    t0 = time.perf_counter()
    pair = [_spawn(["frames", str(model), str(feed), str(frames)]) for _ in range(2)]
    results = [_collect(p) for p in pair]
    wall = time.perf_counter() - t0
    # throughput from the workers' own loops (start-up and feed decoding excluded)
    thr = sum(frames / r["wall_s"] for r in results)
    net = _collect(_spawn(["network", str(model), str(network_runs)]))
    over_bus = bus_latency(model, feed, frames)
    return {
        "model": str(model),
        "feed": str(feed),
        "one_thread": {"frames": frames, "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)), "hands_per_frame": 2},
        "crop": {"hands": len(crop), "p50_ms_per_hand": crop_p50,
                 "p99_ms_per_hand": float(np.percentile(crop, 99)) if len(crop) else None},
        "two_cores": {"workers": 2, "frames_per_s": thr, "wall_s_with_startup": wall},
        "network": net,
        "bus": over_bus,
        "targets": {
            "bus_p99_ms<=30": over_bus["p99_ms"] is not None and over_bus["p99_ms"] <= 30.0,
            "p50_ms<=10": float(np.percentile(t, 50)) <= 10.0,
            "crop_p50_ms<=1": crop_p50 is not None and crop_p50 <= 1.0,
            "fps>=90": thr >= 90.0,
            "ort_vs_torch_batch1>=1.5": None if net["batch1"]["speedup"] is None else net["batch1"]["speedup"] >= 1.5,
            "ort_vs_torch_batch8>=2.5": None if net["batch8"]["speedup"] is None else net["batch8"]["speedup"] >= 2.5,
        },
    }


if __name__ == "__main__":
    kind = sys.argv[1]
    if kind == "frames":
        print(json.dumps(worker_frames(sys.argv[2], sys.argv[3], int(sys.argv[4]))))
    elif kind == "network":
        print(json.dumps(worker_network(sys.argv[2], int(sys.argv[3]))))
    else:
        raise SystemExit(f"unknown bench worker {kind!r}")
