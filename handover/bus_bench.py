"""``handover bus bench``: publish-to-receive latency and throughput across two processes.

The bench process publishes; a receiver process (``python -m handover.bus_bench``) subscribes
through the real :class:`~handover.shared.bus.Bus`, so every figure includes encode, Zenoh over loopback
TCP, and a full decode and validation on the far side. Latency is one-way, from the sender's
``stamp_ns`` to the receiver's decode, both on CLOCK_MONOTONIC (system-wide on Linux, so the
two processes share it). Two payloads: a 640x576 uint16 depth frame (the Azure Kinect's NFOV
image) and a ~1 KiB control message (a TaskerState with a logical state).

Phases per payload: warm-up, then latency (paced, so queues stay empty), then throughput
(back-to-back with blocking congestion control, so the sender goes as fast as the receiver: the
services' publishers of these streams drop samples under congestion instead, see
``handover.shared.topics.Topic.latest``, so the throughput phase puts the same encoded bytes on the
same key with ``Bus.put_raw(block=True)``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np

from handover.shared import topics
from handover.shared.bus import Bus, free_port, wait_for
from handover.shared.codec import encode, zenoh_encoding
from handover.shared.messages import Control, DepthFrame, TaskerState
from handover.shared.settings import BusSettings, Settings

BENCH_CELL = "busbench"
RECEIVER = "bus_bench_receiver"
WARMUP = "warmup"



def bench_settings(listen: list[str], connect: list[str]) -> Settings:
    return Settings(cell=BENCH_CELL, bus=BusSettings(listen=listen, connect=connect))


def small_message(stamp_ns: int, seq: int, phase: str) -> TaskerState:
    """A ~1 KiB control-sized message."""
    state = {f"predicate_{i:02d}_{'x' * 8}": bool(i % 2) for i in range(26)}
    return TaskerState(stamp_ns=stamp_ns, cell=BENCH_CELL, tick=seq, operator="follow_plan", logical_state=state, trial_id=phase)


def depth_message(stamp_ns: int, seq: int, phase: str, depth: np.ndarray) -> DepthFrame:
    return DepthFrame(stamp_ns=stamp_ns, cell=BENCH_CELL, seq=seq, frame_id=phase, depth=depth)


# -- receiver process ---------------------------------------------------------------------------


def receiver_main(port: int) -> None:
    """Listen on ``port``, record arrival latencies per phase, print them as JSON on Control stop."""
    bus = Bus(bench_settings([f"tcp/127.0.0.1:{port}"], []), RECEIVER)
    lock = threading.Lock()
    arrivals: dict[str, list[tuple[int, int]]] = {}  # phase -> [(stamp_ns, recv_ns)]
    done = threading.Event()

    def record(phase: str, stamp_ns: int) -> None:
        now = time.monotonic_ns()
        with lock:
            arrivals.setdefault(phase, []).append((stamp_ns, now))

    bus.subscribe(topics.DEPTH, lambda m: record("depth/" + m.frame_id, m.stamp_ns))
    bus.subscribe(topics.TASKER_STATE, lambda m: record("small/" + m.trial_id, m.stamp_ns))
    bus.subscribe(topics.CONTROL, lambda m: done.set() if m.action == "stop" else None)
    bus.declare_alive()
    done.wait(timeout=300)
    with lock:
        out = {k: v for k, v in arrivals.items() if not k.endswith(WARMUP)}
    print(json.dumps({"arrivals": out, "decode_errors": dict(bus.counters.decode_errors)}), flush=True)
    bus.close()


# -- sender / driver ----------------------------------------------------------------------------


def _percentiles(values_ms: list[float]) -> dict[str, float]:
    a = np.asarray(values_ms)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def run(latency_n: int = 300, throughput_n: int = 600, rate_hz: float = 100.0, log=print) -> dict:
    """Run the bench end to end and return the figures (see the module docstring)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "handover.bus_bench", str(port)], stdout=subprocess.PIPE, text=True)
    bus = Bus(bench_settings([], [f"tcp/127.0.0.1:{port}"]), "bus_bench_sender")
    try:
        if not wait_for(lambda: RECEIVER in bus.alive(timeout=0.5), timeout=20):
            raise RuntimeError("bus bench receiver did not come up within 20 s")
        depth = np.random.default_rng(0).integers(500, 3000, size=(576, 640), dtype=np.uint16)
        payloads = {
            "depth": (topics.DEPTH, lambda ns, i, ph: depth_message(ns, i, ph, depth)),
            "small": (topics.TASKER_STATE, small_message),
        }
        sizes = {}
        sent_at: dict[str, tuple[int, int]] = {}
        for name, (topic, make) in payloads.items():
            sizes[name] = len(encode(make(0, 0, "x")))
            log(f"{name}: warm-up")
            for i in range(30):
                bus.publish(topic, make(time.monotonic_ns(), i, WARMUP))
                time.sleep(0.01)
            time.sleep(0.3)
            log(f"{name}: latency, {latency_n} messages at {rate_hz:.0f} Hz")
            period = 1.0 / rate_hz
            next_t = time.monotonic()
            for i in range(latency_n):
                bus.publish(topic, make(time.monotonic_ns(), i, "latency"))
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            time.sleep(0.3)
            log(f"{name}: throughput, {throughput_n} messages back to back")
            t0 = time.monotonic_ns()
            key, encoding = topic.key(BENCH_CELL), zenoh_encoding(topic.type.__name__)
            for i in range(throughput_n):  # blocking puts: a stream's publisher would drop what the link cannot take
                bus.put_raw(key, encode(make(time.monotonic_ns(), i, "throughput")), encoding, block=True)
            sent_at[name] = (t0, time.monotonic_ns())
            time.sleep(0.5)
        bus.publish(topics.CONTROL, Control(stamp_ns=time.monotonic_ns(), cell=BENCH_CELL, action="stop"))
        out, _ = proc.communicate(timeout=60)
    finally:
        bus.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    report = json.loads(out.strip().splitlines()[-1])
    arrivals = report["arrivals"]
    result: dict = {"transport": "zenoh peer, tcp loopback", "decode_errors": report["decode_errors"]}
    for name in payloads:
        lat = arrivals.get(f"{name}/latency", [])
        thr = arrivals.get(f"{name}/throughput", [])
        entry = {"payload_bytes": sizes[name], "latency_received": len(lat), "latency_sent": latency_n}
        if lat:
            entry.update(_percentiles([(r - s) / 1e6 for s, r in lat]))
        if len(thr) > 1:
            span = (thr[-1][1] - sent_at[name][0]) / 1e9
            entry["throughput_msgs_per_s"] = len(thr) / span
            entry["throughput_MB_per_s"] = len(thr) * sizes[name] / span / 1e6
        entry["throughput_received"] = len(thr)
        entry["throughput_sent"] = throughput_n
        result[name] = entry
    return result


if __name__ == "__main__":
    receiver_main(int(sys.argv[1]))
