"""``handover demo``: the whole system on a recording, watched from the outside.

Composition only: it starts every service through the launcher with the replay pointed at the
recording, joins the bus as one more peer, and reports what a person at the panel would see:
the replay's position, the classifier's label for the presenting hand against the recording's
truth, and who is alive. It stops when the recording ends (unless looping) or on Ctrl-C.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

from rich.console import Console
from rich.table import Table

from services.launcher import Launcher
from shared import topics
from shared.bus import Bus, wait_for
from shared.health import HealthMonitor
from shared.settings import Settings
from shared.taxonomy import GRASP_CLASSES


def _feed_path(scenario: str, feed: Path | None, seed: int, console: Console) -> Path:
    if feed is not None:
        return feed
    from tqdm import tqdm

    from shared.world.episodes import cache_dir, cached_feed

    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            console.print(f"recording scenario {scenario!r} (seed {seed}) into {cache_dir()} on first use")
            bar = tqdm(total=total, unit="frame", desc=scenario)
        bar.update(done - bar.n)

    path = cached_feed(scenario, seed, progress=progress)
    if bar is not None:
        bar.close()
    return path


def run_demo(settings: Settings, scenario: str, feed: Path | None, seed: int, loop: bool, console: Console, stop: threading.Event) -> dict:
    path = _feed_path(scenario, feed, seed, console).resolve()
    os.environ["HANDOVER_REPLAY__FILE"] = str(path)
    os.environ["HANDOVER_REPLAY__LOOP"] = "true" if loop else "false"
    os.environ.setdefault("HANDOVER_REPLAY__START_DELAY_S", "2.0")  # let every subscriber join first
    launcher = Launcher(settings)
    runner = threading.Thread(target=launcher.run, args=(stop,), daemon=True)
    runner.start()
    console.print(f"[bold]handover demo[/]: replaying {path}")
    watch = settings.model_copy(update={"bus": settings.bus.model_copy(update={"connect": list(launcher.endpoints.values())})})
    truth: dict[int, dict[str, str]] = {}
    seen: dict[int, dict[str, str]] = defaultdict(dict)
    with Bus(watch, "demo-cli") as bus:
        health = HealthMonitor(bus)
        bus.subscribe(topics.TRUTH, lambda t: truth.__setitem__(t.stamp_ns, {h.side: h.label for h in t.hands}))
        bus.subscribe(topics.GRASP, lambda e: seen[e.source_stamp_ns].__setitem__(e.side, e.label or e.status))
        wait_for(lambda: len(health.alive()) == len(topics.SERVICES) or stop.is_set(), 30)
        console.print(f"alive: {', '.join(sorted(health.alive()))}")
        while not stop.wait(1.0):
            rows = {h.service: h for h in health.snapshot()}
            rep = rows["camera_replay"].status
            cls = rows["classifier"].status
            last = max(truth, default=None)
            said = seen.get(last, {}) if last else {}
            line = f"replay {rep.state if rep else '?'} {rep.detail.get('position_s', 0) if rep else 0:5.1f}/{rep.detail.get('duration_s', 0) if rep else 0:.1f} s"
            if last:
                for side, label in truth[last].items():
                    line += f" | {side} hand: truth {label}, classifier {said.get(side, '-')}"
            if cls:
                line += f" | classifier {cls.state}, p50 {cls.detail.get('latency_p50_ms')} ms"
            console.print(line)
            if rep and rep.state == "finished" and not loop:
                time.sleep(1.0)  # the last estimates
                break
    stop.set()
    runner.join(timeout=15)
    summary = _agreement(truth, seen)
    table = Table(title=f"classifier vs truth, {path.name}")
    for col in ("class", "frames", "classified", "agree"):
        table.add_column(col)
    for c in GRASP_CLASSES:
        n, k, a = summary["frames"][c], summary["classified"][c], summary["agree"][c]
        if n:
            table.add_row(c, str(n), str(k), f"{a / k:.2f}" if k else "-")
    console.print(table)
    return summary


def _agreement(truth: dict[int, dict[str, str]], seen: dict[int, dict[str, str]]) -> dict:
    frames, classified, agree = Counter(), Counter(), Counter()
    for stamp, hands in truth.items():
        for side, label in hands.items():
            frames[label] += 1
            said = seen.get(stamp, {}).get(side)
            if said in GRASP_CLASSES:
                classified[label] += 1
                agree[label] += said == label
    return {"frames": frames, "classified": classified, "agree": agree}
