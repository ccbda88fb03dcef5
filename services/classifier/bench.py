"""``handover classifier bench``: the classifier's speed on the real code path.

Three figures, each measured in a fresh worker process with its thread counts fixed before
numpy, onnxruntime or torch load (BLAS and the runtimes read them once):

- latency: crop + sampling + inference of whole frames of a recorded feed (both hands of the
  body), one thread, p50/p99 per frame (target p50 <= 10 ms);
- throughput: two such workers at once, one per core, frames per second in total (>= 90);
- network: onnxruntime against eager torch on the same normalised clouds, batch 1 and batch 8,
  one thread each (targets >= 1.5x and >= 2.5x). Needs torch (the ``train`` extra); without it
  the comparison is reported as unavailable, not guessed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_FEED = Path(__file__).resolve().parents[2] / "data" / "hold-pinch-side.mcap"
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _frames(feed: Path):
    from shared.feed import open_feed
    from shared.messages import BodyFrame, CameraInfo, DepthFrame

    info, depth, frames = None, {}, []
    with open_feed(feed) as reader:
        for item in reader:
            m = item.message
            if isinstance(m, CameraInfo):
                info = m
            elif isinstance(m, DepthFrame):
                depth[m.stamp_ns] = m
            elif isinstance(m, BodyFrame) and m.stamp_ns in depth:
                frames.append((depth.pop(m.stamp_ns), m))
    return info, frames


def worker_frames(model_path: str, feed: str, n: int) -> dict:
    """Classify ``n`` frames (cycling the feed) in this process; per-frame times."""
    from services.classifier.core import Classifier
    from services.classifier.model import GraspModel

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
    return {"times_ms": [t * 1e3 for t in times], "wall_s": time.perf_counter() - t_start, "hands_per_frame": 2}


def worker_network(model_path: str, n: int) -> dict:
    """onnxruntime vs eager torch, network only, batch 1 and 8, one thread."""
    from services.classifier.features import network_inputs
    from services.classifier.model import GraspModel

    out: dict = {}
    model = GraspModel.load(model_path, threads=1)
    rng = np.random.default_rng(0)
    try:
        import torch

        from services.classifier.training.export import load_checkpoint

        torch.set_num_threads(1)
        ckpt = Path(model_path).with_suffix(".pt")
        net = load_checkpoint(ckpt)[0] if ckpt.exists() else None
        if net is None:
            from services.classifier.training.model import PointNet2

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


def _spawn(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, **THREAD_ENV)
    return subprocess.Popen([sys.executable, "-m", "services.classifier.bench", *args], env=env, stdout=subprocess.PIPE, text=True)


def _collect(p: subprocess.Popen) -> dict:
    out, _ = p.communicate(timeout=900)
    if p.returncode != 0:
        raise RuntimeError(f"bench worker failed with code {p.returncode}")
    return json.loads(out.strip().splitlines()[-1])


def run(model: Path, feed: Path = DEFAULT_FEED, frames: int = 300, network_runs: int = 100) -> dict:
    single = _collect(_spawn(["frames", str(model), str(feed), str(frames)]))
    t = np.asarray(single["times_ms"])
    t0 = time.perf_counter()
    pair = [_spawn(["frames", str(model), str(feed), str(frames)]) for _ in range(2)]
    results = [_collect(p) for p in pair]
    wall = time.perf_counter() - t0
    # throughput from the workers' own loops (start-up and feed decoding excluded)
    thr = sum(frames / r["wall_s"] for r in results)
    net = _collect(_spawn(["network", str(model), str(network_runs)]))
    return {
        "model": str(model),
        "feed": str(feed),
        "one_thread": {"frames": frames, "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)), "hands_per_frame": 2},
        "two_cores": {"workers": 2, "frames_per_s": thr, "wall_s_with_startup": wall},
        "network": net,
        "targets": {
            "p50_ms<=10": float(np.percentile(t, 50)) <= 10.0,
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
