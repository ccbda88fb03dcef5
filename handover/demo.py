"""``handover demo``: the whole system on a recording or in the closed loop, watched through the
panel and rerun.

Two demos. The replay (the default, :func:`run_demo`) plays a recording: the bundled one, the
regression artefact whose every run sees the same frames, or a generated scenario. A recording
cannot answer the robot: once the robot takes the block the recorded hand still shows it. The
closed loop (``--closed-loop``, :func:`run_closed_loop`, what ``make demo`` runs) plays the
bench's simulated persons instead (:mod:`handover.world_player`, shared with ``handover bench
--distributed``): planner, classifier, robot_sim, tasker and panel run as processes, this
process stands in for the camera and the person, each person presents a block, the services
over Zenoh take it, the person lets go and walks off, and the next one offers another. Its
persons are fixed (:data:`CLOSED_LOOP_SEED`, :data:`CLOSED_LOOP_FIRST`), its panel keeps this
run's trials only, and it ends by itself after ``--trials`` persons (each at most
:data:`CLOSED_LOOP_MAX_TRIAL_S`), printing the panel's trial table and each person's outcome as
the distributed bench scores it. Why a flag and not the default: scripts and the
installed-package check run ``handover demo`` on the bundled recording, and the replay options
(``--scenario``, ``--feed``, ``--loop``, ``--settle``) mean nothing to the closed loop.

The replay: composition only (no service is imported): it starts a rerun gRPC proxy that saves the run's one
recording, starts every service through the launcher with the replay pointed at the recording,
telemetry pointed at the proxy and a panel token it knows, then reads the system through the
panel's own API, as a person at the page would. It prints the panel URL (with the token in the
fragment, so the page's buttons work) and the .rrd path, a line a second (feed, grasp, operator,
robot), and at the end the trial table from ``/api/trials`` and the classifier's agreement with
the recording's truth. It stops when the recording ends and the executive has closed its trial
(or after ``settle_s``), unless looping; Ctrl-C stops it any time.

The closed loop does the same with the world player in camera_replay's place: it streams what
it publishes as the camera (depth, camera pose, bodies) to the same proxy under ``world``.

Why a proxy, not a file per service: every process streams to the proxy, so the run is one
.rrd with one recording id. The proxy writes a stream without an index; at the end the demo
rewrites it with its footer (``rerun.chunk``), so ``RrdReader(path).store()`` opens it, and saves
the blueprint beside it (``.rbl``). ``telemetry=False`` runs without rerun at all.

Why the recording is bounded under ``--loop``. A looping demo never ends, and everything the
services log (depth images, crops, robot states) used to go to the proxy's file, about 1.4 MB/s
without bound. With ``loop`` the proxy saves nothing as it goes: it keeps the newest
:data:`LOOP_RRD_LIMIT` of the stream in memory (``--server-memory-limit``; rerun drops the oldest
data beyond it, as it does for late-joining viewers), and when the demo stops it downloads what the
proxy holds into the .rrd (``RerunProxy.download``). The file is then at most about that limit (the
last minutes of the run), the demo's memory stays bounded too, and a live viewer that connects
late still gets the same window. A demo that ends by itself saves the whole run as before.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import signal
import socket
import subprocess
import threading
import time
import uuid
from collections import Counter, defaultdict
from pathlib import Path

import httpx
from rich.console import Console
from rich.table import Table

from handover.launcher import Launcher, StartupError, await_alive, joining, supervise
from handover.shared import topics
from handover.shared.bus import Bus, free_port, wait_for
from handover.shared.feed.contract import BUNDLED_FEED
from handover.shared.health import HealthMonitor
from handover.shared.settings import Settings
from handover.shared.taxonomy import GRASP_CLASSES

LOOP_RRD_LIMIT = "256MiB"
"""What the proxy keeps of a looping demo's stream, hence the most its .rrd holds."""
BUNDLED = BUNDLED_FEED
"""The recording shipped with the project (handover.shared.feed.BUNDLED_FEED)."""


def _feed_path(scenario: str | None, feed: Path | None, seed: int, console: Console) -> Path:
    if feed is not None:
        return feed
    if scenario is None:
        return BUNDLED
    from tqdm import tqdm

    from handover.world.episodes import cache_dir, cached_feed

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


def _port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class RerunProxy:
    """``rerun --serve-grpc``: receives every service's stream. Unbounded (``memory_limit=None``)
    it saves the stream to ``raw`` as it comes (``--save``); bounded, it keeps the newest
    ``memory_limit`` in memory and :meth:`download` writes that to ``raw`` at the end."""

    def __init__(self, raw: Path, port: int, memory_limit: str | None = None):
        import rerun_cli

        self.raw, self.port, self.memory_limit = raw, port, memory_limit
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        self.binary = Path(rerun_cli.__file__).parent / "rerun"
        raw.parent.mkdir(parents=True, exist_ok=True)
        args = [str(self.binary), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)]
        args += ["--save", str(raw)] if memory_limit is None else ["--server-memory-limit", memory_limit]
        self.saver: subprocess.Popen | None = None
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def download(self, timeout: float = 60.0, settle_s: float = 1.0) -> None:
        """Bounded proxy: connect a saver (``rerun <url> --save raw``) that receives what the proxy
        holds, and wait until the file stops growing. :meth:`stop` then ends the stream and the
        saver writes the file out. Call it after the services have stopped logging."""
        if self.memory_limit is None or self.proc.poll() is not None:
            return
        self.raw.unlink(missing_ok=True)
        self.saver = subprocess.Popen(
            [str(self.binary), self.url, "--save", str(self.raw), "--bind", "127.0.0.1", "--port", str(free_port())],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        deadline, last, since = time.monotonic() + timeout, -1, time.monotonic()
        while time.monotonic() < deadline and self.saver.poll() is None:
            size = self.raw.stat().st_size if self.raw.exists() else -1
            if size != last:
                last, since = size, time.monotonic()
            elif size > 0 and time.monotonic() - since >= settle_s:
                return
            time.sleep(0.1)

    def ready(self, timeout: float = 15.0) -> bool:
        def listening() -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", self.port)) == 0

        return wait_for(lambda: self.proc.poll() is None and listening(), timeout, 0.1)

    def stop(self) -> None:
        """Stop the proxy (SIGINT: it closes its streams); a saver sees the end and writes out."""
        for proc in (self.proc, self.saver):
            if proc is None:
                continue
            if proc is self.proc and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def finalize_rrd(raw: Path, out: Path, application_id: str, recording_id: str) -> Path:
    """Rewrite the proxy's stream as one indexed .rrd (footer and manifest) of the recording,
    and save the blueprint beside it."""
    import warnings

    from rerun.chunk import RrdReader

    from handover.shared.telemetry import blueprint

    with warnings.catch_warnings():  # "no footer": exactly what this function is here to fix
        warnings.simplefilter("ignore")
        reader = RrdReader(raw)
    rec = next((r for r in reader.recordings() if r.recording_id == recording_id), None)
    if rec is None:
        raise RuntimeError(f"{raw} holds no recording {recording_id}")
    reader.stream(store=rec).collect().write_rrd(out, application_id=application_id, recording_id=recording_id)
    blueprint().save(application_id, str(out.with_suffix(".rbl")))
    raw.unlink(missing_ok=True)
    return out


def _check_inputs(feed: Path, settings: Settings) -> None:
    """Fail at once, naming the path, when the recording or the model is missing or broken
    (FeedError, ModelError), instead of starting six services that wait for what never comes."""
    from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
    from handover.shared.feed import FeedError, open_feed

    if not feed.is_file():
        raise FeedError(feed, None, "no such recording (the bundled one is package data of handover: reinstall it, or give --feed)")
    with open_feed(feed):
        pass
    GraspModel.load(settings.classifier.model or DEFAULT_MODEL)


def _panel_env(settings: Settings) -> tuple[str, str, dict[str, str]]:
    """(panel URL, bearer token, the children's panel variables): the configured port if free."""
    token = settings.panel.token or uuid.uuid4().hex
    port = settings.panel.port if _port_free(settings.panel.port, settings.panel.host) else free_port()
    host = settings.panel.host if settings.panel.host not in ("0.0.0.0", "::") else "127.0.0.1"
    return f"http://{host}:{port}/", token, {"HANDOVER_PANEL__TOKEN": token, "HANDOVER_PANEL__PORT": str(port)}


def _open_proxy(settings: Settings, rid: str, rrd: Path | None, loop: bool, console: Console) -> tuple[RerunProxy | None, Path | None, dict]:
    """The run's rerun proxy, where its .rrd goes and the children's telemetry variables; no
    proxy (sink off) when rerun-sdk is not installed."""
    if importlib.util.find_spec("rerun") is None:
        # rerun-sdk is the `telemetry` extra (pip install 'handover[telemetry]'): a plain install runs without it
        console.print("[yellow]rerun-sdk is not installed (pip install 'handover[telemetry]'): running without telemetry[/]")
        return None, None, {"HANDOVER_TELEMETRY__SINK": "off"}
    from handover.world.episodes import cache_dir

    rrd = (rrd or cache_dir() / "runs" / f"{rid}.rrd").resolve()
    proxy = RerunProxy(rrd.with_suffix(".stream.rrd"), free_port(), memory_limit=LOOP_RRD_LIMIT if loop else None)
    if not proxy.ready():
        proxy.stop()
        raise RuntimeError("the rerun gRPC proxy did not start")
    return proxy, rrd, {"HANDOVER_TELEMETRY__SINK": "grpc", "HANDOVER_TELEMETRY__URL": proxy.url,
                        "HANDOVER_TELEMETRY__RECORDING_ID": rid,
                        "HANDOVER_TELEMETRY__APPLICATION_ID": settings.telemetry.application_id,
                        "HANDOVER_TELEMETRY__VIEWER_URL": proxy.url}


def _close_proxy(proxy: RerunProxy | None) -> None:
    if proxy is not None:
        time.sleep(0.5)  # the last batches
        proxy.download()  # bounded (--loop): what the proxy holds; unbounded: nothing to do
        proxy.stop()


def _announce(console: Console, panel_url: str, token: str, proxy: RerunProxy | None, rid: str, rrd: Path | None) -> None:
    console.print(f"panel: [bold]{panel_url}#token={token}[/]  (bearer token {token})")
    if proxy is not None:
        console.print(f"rerun: recording {rid} -> {rrd}  (live: rerun --connect {proxy.url})")


def _finish_rrd(console: Console, proxy: RerunProxy | None, rrd: Path | None, settings: Settings, rid: str) -> None:
    if proxy is not None:
        finalize_rrd(proxy.raw, rrd, settings.telemetry.application_id, rid)
        console.print(f"rerun recording: [bold]{rrd}[/]  (open: rerun {rrd} {rrd.with_suffix('.rbl')})")


def _new_recording_id() -> str:
    return f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


def run_demo(
    settings: Settings, scenario: str | None, feed: Path | None, seed: int, loop: bool, console: Console, stop: threading.Event,
    *, rrd: Path | None = None, telemetry: bool = True, settle_s: float | None = None, start_timeout_s: float = 90.0,
) -> dict:
    """Replay a recording through the system until it ends (or ``stop``); the run's summary.

    ``scenario=None`` and ``feed=None``: the bundled recording. ``rrd``: where the recording goes
    (default: ``<cache>/runs/<recording id>.rrd``). ``settle_s``: how long after the recording
    ends to wait for the executive to close its trial (default: its ``hand_gone_s`` + 3 s)."""
    logging.getLogger("httpx").setLevel(logging.WARNING)  # not a line per status poll
    path = _feed_path(scenario, feed, seed, console).resolve()
    _check_inputs(path, settings)
    rid = _new_recording_id()
    panel_url, token, panel_env = _panel_env(settings)
    env = {
        "HANDOVER_REPLAY__FILE": str(path),
        "HANDOVER_REPLAY__LOOP": "true" if loop else "false",
        # the others take the replay's time base before their first stamp: one time line in rerun
        "HANDOVER_REPLAY__CLOCK_WAIT_S": "5",
        "HANDOVER_REPLAY__START_DELAY_S": os.environ.get("HANDOVER_REPLAY__START_DELAY_S", "2.0"),
        # the first frames of a short recording must reach a classifier and an executive that are up
        "HANDOVER_REPLAY__AWAIT_SERVICES": '["classifier", "tasker", "robot_sim", "planner"]',
        **panel_env,
        "HANDOVER_TELEMETRY__SINK": "off",
    }
    proxy = None
    if telemetry:
        proxy, rrd, tel_env = _open_proxy(settings, rid, rrd, loop, console)
        env.update(tel_env)
    telemetry = proxy is not None
    launcher = Launcher(settings, env=env)
    runner = supervise(launcher, stop)
    console.print(f"[bold]handover demo[/]: replaying {path}")
    watch = joining(settings, launcher.endpoints.values())
    truth: dict[int, dict[str, str]] = {}
    seen: dict[int, dict[str, str]] = defaultdict(dict)
    summary: dict = {"feed": str(path), "panel_url": panel_url, "rrd": str(rrd) if telemetry else None, "recording_id": rid if telemetry else None}
    trials: dict = {"trials": [], "table": []}
    http = httpx.Client(base_url=panel_url, timeout=5.0, headers={"Authorization": f"Bearer {token}"})  # reads need it beyond loopback
    try:
        with Bus(watch, "demo-cli") as bus:
            health = HealthMonitor(bus)
            bus.subscribe(topics.TRUTH, lambda t: truth.__setitem__(t.stamp_ns, {h.side: h.label for h in t.hands}))
            bus.subscribe(topics.GRASP, lambda e: seen[e.source_stamp_ns].__setitem__(e.side, e.label or e.status))
            try:
                await_alive(health, topics.SERVICES, start_timeout_s, stop)
                console.print(f"alive: {', '.join(sorted(health.alive()))}")
            except StartupError as e:
                console.print(f"[red]{e}[/]")
            if not wait_for(lambda: _ok(http, "/healthz") or stop.is_set(), 30, 0.2):
                console.print("[red]the panel does not answer[/]")
            _announce(console, panel_url, token, proxy, rid, rrd)
            finished_at = None
            trials_at_end = None
            settle = settle_s if settle_s is not None else settings.tasker.hand_gone_s + 3.0
            while not stop.wait(1.0):
                status = _get(http, "/api/status")
                if status is None:
                    continue
                console.print(_line(status))
                if status["feed"]["state"] == "finished" and not loop:
                    if finished_at is None:
                        finished_at, trials_at_end = time.monotonic(), status["trials_finished"]
                        console.print("the recording ended; waiting for the executive to close its trial")
                    tasker_alive = any(s["service"] == "tasker" and s["alive"] for s in status["services"])
                    closed = status["trials_finished"] > trials_at_end or (status["trial"] is None and not tasker_alive)
                    if closed or time.monotonic() - finished_at >= settle:
                        break
            trials = _get(http, "/api/trials") or trials
    finally:
        http.close()
        stop.set()
        runner.join(timeout=20)
        _close_proxy(proxy)
    summary["trials"] = trials
    summary["agreement"] = _agreement(truth, seen)
    _print_trials(console, trials)
    _print_agreement(console, summary["agreement"], path)
    _finish_rrd(console, proxy, rrd, settings, rid)
    return summary


CLOSED_LOOP_SERVICES = ("planner", "classifier", "robot_sim", "tasker", "panel")
"""The closed loop's processes: the world player in this process stands in for camera_replay."""
CLOSED_LOOP_SEED = 1
CLOSED_LOOP_FIRST = 0
"""The persons of the closed-loop demo: attentive trials 0, 1, ... of seed 1 (an on-open-palm
offer, then a pinch-bottom one). Chosen on this code so that the first handover shows the loop
working, not the planner's luck: through the processes both were taken in every run tried, and
the lockstep bench takes them too. (The third, a pinch-top offer, is often not: the demo shows
what the system does, failures included.)"""
CLOSED_LOOP_TRIALS = 2
"""Persons by default: one handover, then the next person offering another block, within a
minute on two cores."""
CLOSED_LOOP_MAX_TRIAL_S = 20.0
"""The executive's trial timeout in the demo (a handover here takes 5 to 12 s): a failing trial
ends the demo within its minute, not after the bench's 40 s."""


def run_closed_loop(
    settings: Settings, trials: int, console: Console, stop: threading.Event, *, seed: int = CLOSED_LOOP_SEED,
    first: int = CLOSED_LOOP_FIRST, rrd: Path | None = None, telemetry: bool = True, start_timeout_s: float = 90.0,
    max_trial_s: float = CLOSED_LOOP_MAX_TRIAL_S,
) -> dict:
    """The closed loop through the deployed processes: ``trials`` simulated persons (attentive,
    ``seed``, trials ``first`` on) each present a block to the planner, classifier, robot_sim and
    tasker over Zenoh, let go once the robot holds it, and the next one steps up; the panel and
    rerun watch. Returns the summary: the world's rows (``handover.bench.result_row``) and the
    panel's ``/api/trials``."""
    from handover.bench import BenchOptions, jobs
    from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
    from handover.shared.telemetry import open_telemetry
    from handover.world_player import WorldPlayer

    if trials < 1:
        raise ValueError(f"trials must be at least 1, not {trials}")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    GraspModel.load(settings.classifier.model or DEFAULT_MODEL)  # a missing model fails here, naming the path
    options = BenchOptions(max_trial_s=max_trial_s)
    rid = _new_recording_id()
    panel_url, token, panel_env = _panel_env(settings)
    tasker = settings.tasker.model_copy(update={"trial_timeout_s": max_trial_s, "scenario": "closed-loop"})
    # the trial table is this run's: the panel keeps its trials in memory, not in the cell's ledger
    env = {**panel_env, "HANDOVER_PANEL__TRIALS_DB": ":memory:", "HANDOVER_TASKER": tasker.model_dump_json(),
           "HANDOVER_TELEMETRY__SINK": "off"}
    proxy = None
    if telemetry:
        proxy, rrd, tel_env = _open_proxy(settings, rid, rrd, False, console)
        env.update(tel_env)
    telemetry = proxy is not None
    launcher = Launcher(settings, CLOSED_LOOP_SERVICES, env=env)
    todo = jobs(["ours"], ["attentive"], trials, seed, first)
    summary: dict = {"mode": "closed-loop", "seed": seed, "first": first, "panel_url": panel_url,
                     "rrd": str(rrd) if telemetry else None, "recording_id": rid if telemetry else None,
                     "rows": [], "trials": {"trials": [], "table": []}, "alive": []}
    http = httpx.Client(base_url=panel_url, timeout=5.0, headers={"Authorization": f"Bearer {token}"})
    t0 = time.monotonic()
    runner = tel = None
    console.print(f"[bold]handover demo[/]: the closed loop, {trials} simulated person(s) (attentive, seed {seed}, "
                  f"trials {first}..{first + trials - 1})")
    try:
        runner = supervise(launcher, stop)
        if telemetry:  # this process draws what it publishes as the camera: depth, camera, bodies
            tel = open_telemetry(settings.model_copy(update={"telemetry": settings.telemetry.model_copy(update={
                "sink": "grpc", "url": proxy.url, "recording_id": rid})}), "world")
        with WorldPlayer(settings, launcher.endpoints.values(), on_frame=tel.feed if tel is not None else None) as world:
            try:
                await_alive(world.health, CLOSED_LOOP_SERVICES, start_timeout_s, stop)
            except StartupError as e:
                console.print(f"[red]{e}[/]")
                raise
            summary["alive"] = sorted(world.health.alive())
            console.print(f"alive: {', '.join(summary['alive'])}")
            if not wait_for(lambda: _ok(http, "/healthz") or stop.is_set(), 30, 0.2):
                console.print("[red]the panel does not answer[/]")
            if not wait_for(lambda: world.inputs.robot is not None or stop.is_set(), 10.0):
                raise RuntimeError("robot_sim publishes no RobotState")
            _announce(console, panel_url, token, proxy, rid, rrd)
            console.print(f"up in {time.monotonic() - t0:.1f} s")
            rows: list[dict] = summary["rows"]
            failed: list[BaseException] = []

            def play() -> None:
                try:
                    for job in todo:
                        if stop.is_set():
                            return
                        row = world.trial(job, options, lambda m: console.print(f"[yellow]{m}[/]"), stop, leave=True)
                        row["stopped"] = stop.is_set() and row["tasker_outcome"] == "not_started"
                        rows.append(row)
                        console.print(_row_line(row))
                except BaseException as exc:  # reported by the main thread
                    failed.append(exc)

            player = threading.Thread(target=play, name="world", daemon=True)
            player.start()
            while player.is_alive() and not stop.wait(1.0):
                status = _get(http, "/api/status")
                if status is not None:
                    console.print(_line(status))
            player.join()
            if failed:
                raise failed[0]
            wanted = len(rows)
            wait_for(lambda: (_get(http, "/api/status") or {}).get("trials_finished", 0) >= wanted or stop.is_set(), 5.0, 0.2)
            summary["trials"] = _get(http, "/api/trials") or summary["trials"]
    finally:
        http.close()
        stop.set()
        if runner is not None:
            runner.join(timeout=20)
        if tel is not None:
            tel.close()
        _close_proxy(proxy)
    summary["wall_s"] = round(time.monotonic() - t0, 1)
    _print_trials(console, summary["trials"])
    _print_rows(console, summary["rows"])
    _finish_rrd(console, proxy, rrd, settings, rid)
    console.print(f"closed loop: {sum(r['tasker_outcome'] == 'success' for r in summary['rows'])} of {len(summary['rows'])} "
                  f"handovers succeeded, {summary['wall_s']:.1f} s from start to the last trial's end")
    return summary


def _row_line(r: dict) -> str:
    grasp = r["person"].get("grasp")
    if r.get("stopped"):
        return f"person {r['index']} ({grasp}): stopped before the executive closed the trial"
    sec = "-" if r.get("trial_duration_s") is None else f"{r['trial_duration_s']:.1f} s"
    return (f"person {r['index']} ({grasp}): {r['tasker_outcome']} (HandoverSim: {r['handoversim']}), trial {sec}, "
            f"block on the {r['person'].get('block')}")


def _print_rows(console: Console, rows: list[dict]) -> None:
    sec = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    table = Table(title="the persons (the world's account, as handover bench --distributed)")
    for col in ("person", "grasp", "tasker", "HandoverSim", "at (s)", "trial (s)", "contacts", "block"):
        table.add_column(col)
    for r in rows:
        if r.get("stopped"):
            table.add_row(str(r["index"]), str(r["person"].get("grasp")), "stopped", "-", "-", "-", "-", str(r["person"].get("block")))
            continue
        table.add_row(str(r["index"]), str(r["person"].get("grasp")), r["tasker_outcome"], r["handoversim"], sec(r["handoversim_time_s"]),
                      sec(r.get("trial_duration_s")), str(r["world_contacts"] + r["arm_contacts"]), str(r["person"].get("block")))
    console.print(table)


def _ok(http: httpx.Client, path: str) -> bool:
    try:
        return http.get(path).status_code == 200
    except httpx.HTTPError:
        return False


def _get(http: httpx.Client, path: str) -> dict | None:
    try:
        r = http.get(path)
        return r.json() if r.status_code == 200 else None
    except (httpx.HTTPError, ValueError):
        return None


def _line(s: dict) -> str:
    d = s["feed"]["detail"]
    if "person" in d:  # the closed loop's world (handover.world_player) says what the person does
        line = f"world: {s['feed']['state'] or '?'}"
    else:
        line = f"feed {s['feed']['state'] or '?'} {d.get('position_s') or 0:5.1f}/{d.get('duration_s') or 0:.1f} s"
    e = s["grasp"]["by_side"].get("right") or s["grasp"]["latest"]
    if e:
        line += f" | {e['side']} hand: {e['label'] or e['status']}" + (f" {max(e['probabilities']):.2f}" if e["probabilities"] else "")
    t = s["tasker"]
    line += f" | operator {t['operator']}" + (" (paused)" if t["paused"] else "") if t else " | no tasker"
    line += f" | robot {s['robot']['mode']}" if s["robot"] else " | no robot"
    line += f" | trials {s['trials_finished']}"
    return line


def _print_trials(console: Console, trials: dict) -> None:
    pct = lambda x: "-" if x is None else f"{100 * x:.1f}%"  # noqa: E731
    sec = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    table = Table(title="trials (Table I columns, this run)")
    for col in ("method", "trials", "success", "planning success", "grasp success", "action exec (s)", "total exec (s)", "trial (s)", "contacts"):
        table.add_column(col)
    for r in trials["table"]:
        table.add_row(r["method"], str(r["trials"]), str(r["successes"]), pct(r["planning_success_rate"]), pct(r["grasp_success_rate"]),
                      sec(r["action_execution_s"]), sec(r["total_execution_s"]), sec(r["trial_duration_s"]), str(r["hand_contacts"]))
    console.print(table)
    for t in trials["trials"]:
        console.print(f"  {t['trial_id']} ({t['method']}): {t['outcome']}, total {sec(t['total_execution_s'])} s, "
                      f"trial {sec(t['trial_duration_s'])} s, replans {t['replans']}")


def _print_agreement(console: Console, summary: dict, path: Path) -> None:
    table = Table(title=f"classifier vs truth, {path.name}")
    for col in ("class", "frames", "classified", "agree"):
        table.add_column(col)
    for c in GRASP_CLASSES:
        n, k, a = summary["frames"][c], summary["classified"][c], summary["agree"][c]
        if n:
            table.add_row(c, str(n), str(k), f"{a / k:.2f}" if k else "-")
    console.print(table)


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
