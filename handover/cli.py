"""The ``handover`` command line: run the system, look at it, measure it.

Every command reads the same settings as the services (``HANDOVER_`` environment variables and
``.env``); its options override them for this run. ``handover COMMAND --help`` (or ``-h``)
explains each; ``handover --version`` names the installed version.

A command's result (a table, or with ``--json`` one JSON object) goes to stdout; progress, notes
and errors go to stderr, and an error exits non-zero, so ``handover run ... --json | jq`` and
``handover status | less`` get only the result. :mod:`handover.cli_output` says how a piped
table keeps its full width.
"""

from __future__ import annotations

import json
import time
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from handover.cli_bench import bench as bench_command
from handover.cli_classifier import app as classifier_app
from handover.cli_franka import app as franka_app
from handover.cli_fuzz import fuzz as fuzz_command
from handover.cli_output import flags_without_placeholder, lines, stderr, stdout
from handover.cli_planner import app as planner_app
from handover.cli_world import app as world_app
from handover.shared.runtime import stop_on_signals
from handover.shared.settings import Settings
from handover.shared.topics import EXTRAS, SERVICES

def input_error_lines(exc: BaseException) -> list[str] | None:
    """The lines to print for an error of the user's input (a bad recording, a bad model, a bad
    ``HANDOVER_*`` value), or None for anything else (a bug: its traceback is worth having).
    Each of these names the file or the setting and the problem already."""
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from handover.services.classifier.model import ModelError  # onnxruntime loads only in GraspModel.load
    from handover.shared.feed.contract import FeedError
    from handover.shared.settings import settings_errors

    if isinstance(exc, (ValidationError, SettingsError)):
        return settings_errors(exc)
    if isinstance(exc, (FeedError, ModelError)):
        return [str(exc)]
    return None


class _App(typer.Typer):
    """The command group, run so that bad input ends in one line on stderr and exit status 2,
    not a traceback, and a mistyped ``HANDOVER_*`` variable is named before the command runs."""

    def __call__(self, *args, **kwargs):
        import os

        from handover.shared.settings import unknown_settings

        for line in unknown_settings(os.environ):
            stderr().print(f"warning: {line}", highlight=False, markup=False)
        try:
            return super().__call__(*args, **kwargs)
        except Exception as exc:
            lines_ = input_error_lines(exc)
            if lines_ is None:
                raise
            for line in lines_:
                stderr().print(f"error: {line}", highlight=False, markup=False)
            raise SystemExit(2) from None


app = _App(
    help="Reactive human-to-robot handovers (Yang et al., IROS 2020): grasp classification, "
    "planning and a reactive executive as processes over Zenoh.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},  # inherited by every subcommand
)
flags_without_placeholder()
bus_app = typer.Typer(help="The message bus: measure it.", no_args_is_help=True)
app.add_typer(bus_app, name="bus")
app.add_typer(classifier_app, name="classifier")
app.add_typer(world_app, name="world")
app.add_typer(planner_app, name="planner")
app.add_typer(franka_app, name="franka")
panel_app = typer.Typer(help="The operator panel: measure it.", no_args_is_help=True)
app.add_typer(panel_app, name="panel")
app.command("bench")(bench_command)
app.command("fuzz")(fuzz_command)

CellOpt = Annotated[Optional[str], typer.Option(help="Workcell name (default: HANDOVER_CELL or cell0).")]
PortOpt = Annotated[
    Optional[int], typer.Option(help="Service i joins the router on tls/127.0.0.1:<base-port + i>, tcp/ with HANDOVER_BUS__TLS=false (default: HANDOVER_LAUNCHER__BASE_PORT or 7450).")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]


def _version() -> str:
    """The installed package's version: pyproject.toml is its one source, read through the
    metadata the install wrote (a bare source tree without an install has none)."""
    try:
        return package_version("handover")
    except PackageNotFoundError:
        return "unknown (not installed; pip install -e .)"


def _print_version(value: bool) -> None:
    if value:
        print(f"handover {_version()}")
        raise typer.Exit()


@app.callback()
def _root(
    show_version: Annotated[
        bool, typer.Option("--version", callback=_print_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    # no docstring on purpose: the Typer's help above is the root's help text
    pass


def _settings(cell: str | None = None, base_port: int | None = None, connect: list[str] | None = None) -> Settings:
    over: dict = {}
    if cell:
        over["cell"] = cell
    if base_port:
        over["launcher"] = {"base_port": base_port}
    if connect:
        over["bus"] = {"connect": connect}
    return Settings(**over)


def _configure_logging() -> None:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s launcher %(levelname)s: %(message)s")


@app.command()
def up(
    cell: CellOpt = None,
    base_port: PortOpt = None,
    only: Annotated[Optional[str], typer.Option(help=f"Comma-separated subset of: {', '.join(SERVICES)}; franka (a real arm "
                                                     "or franky-sim, docs/franka.md) in robot_sim's place; ros_bridge "
                                                     "(ROS 2 and Foxglove, docs/ros2.md).")] = None,
    with_: Annotated[Optional[str], typer.Option("--with", help=f"Comma-separated optional extras to start beside the services: "
                                                                f"{', '.join(EXTRAS)} (docs/ros2.md).")] = None,
) -> None:
    """Start every service as its own process on loopback; restart crashed ones; Ctrl-C stops all.

    Each service listens on its own loopback port and connects to the others (explicit
    endpoints, no multicast). A service that crashes is restarted with a doubling back-off.
    SIGINT or SIGTERM stops every service (SIGKILL after a timeout) and leaves no process behind.
    """
    from handover.launcher import Launcher

    _configure_logging()
    settings = _settings(cell, base_port)
    services = tuple(s.strip() for s in only.split(",")) if only else SERVICES
    extras = tuple(s.strip() for s in with_.split(",")) if with_ else ()
    if set(extras) - set(EXTRAS):
        raise typer.BadParameter(f"unknown extras {sorted(set(extras) - set(EXTRAS))}; expected some of {', '.join(EXTRAS)}",
                                 param_hint="--with")
    services = tuple(dict.fromkeys((*services, *extras)))
    try:
        launcher = Launcher(settings, services)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--only") from None
    console = stdout()
    console.print(f"[bold]handover up[/]: cell {settings.cell}; endpoints:")
    for name in services:
        console.print(f"  {name:14s} {launcher.endpoint(name)}")
    console.print("`handover status` shows who is alive; Ctrl-C stops everything.")
    launcher.run(stop_on_signals())


def _status_rows(settings: Settings, wait_s: float) -> list[dict]:
    from handover.launcher import endpoints, joining
    from handover.shared.bus import Bus
    from handover.shared.health import HealthMonitor

    # the launcher's router (or the one --connect names) admits clients with credentials only
    settings = joining(settings, settings.bus.connect or endpoints(settings.launcher.base_port).values())
    with Bus(settings, "status-cli") as bus:
        monitor = HealthMonitor(bus)
        time.sleep(wait_s)
        rows = []
        for h in monitor.snapshot():
            s = h.status
            rows.append(
                {
                    "service": h.service,
                    "alive": h.alive,
                    "heard_s_ago": None if h.heard_s_ago is None else round(h.heard_s_ago, 2),
                    "pid": s.pid if s else None,
                    "uptime_s": round(s.uptime_s, 1) if s else None,
                    "state": s.state if s else None,
                    "msgs_in": s.msgs_in if s else None,
                    "msgs_out": s.msgs_out if s else None,
                    "decode_errors": sum(s.decode_errors.values()) if s else None,
                    "last_error": s.last_error if s else None,
                }
            )
    return rows


def _print_status(rows: list[dict]) -> None:
    table = Table(title="handover services")
    for col in ("service", "alive", "pid", "uptime s", "state", "in", "out", "bad msgs", "heard", "last error"):
        table.add_column(col)
    for r in rows:
        dash = "-"
        table.add_row(
            r["service"],
            "[green]yes[/]" if r["alive"] else "[red]no[/]",
            str(r["pid"] or dash),
            str(r["uptime_s"] if r["uptime_s"] is not None else dash),
            r["state"] or dash,
            str(r["msgs_in"] if r["msgs_in"] is not None else dash),
            str(r["msgs_out"] if r["msgs_out"] is not None else dash),
            str(r["decode_errors"] if r["decode_errors"] is not None else dash),
            f"{r['heard_s_ago']} s ago" if r["heard_s_ago"] is not None else "never",
            r["last_error"] or "",
        )
    stdout().print(table)


@app.command()
def status(
    cell: CellOpt = None,
    base_port: PortOpt = None,
    connect: Annotated[
        Optional[list[str]], typer.Option(help="Endpoint to join (repeatable); default: the endpoints `handover up` uses.")
    ] = None,
    wait: Annotated[float, typer.Option(help="Seconds to listen for heartbeats.")] = 1.5,
    as_json: JsonOpt = False,
) -> None:
    """Who is alive (liveliness tokens) and each service's last heartbeat."""
    from handover.shared.bus import BusError

    try:
        rows = _status_rows(_settings(cell, base_port, connect), wait)
    except BusError as exc:  # no router to join: nothing is up (or the endpoint or password is wrong)
        if as_json:
            print(json.dumps({"services": [], "error": str(exc)}))
        stderr().print(f"no bus to join: {exc}")
        stderr().print("start the services with `handover up` (or check --cell and --connect)")
        raise typer.Exit(1) from None
    if as_json:
        print(json.dumps({"services": rows}))
    else:
        _print_status(rows)
    if not any(r["alive"] for r in rows):
        stderr().print("no service is alive: start them with `handover up` (or check --cell and --connect)")
        raise typer.Exit(1)


@app.command()
def demo(
    closed_loop: Annotated[
        bool, typer.Option("--closed-loop", help="The closed loop instead of a recording: simulated persons present blocks "
                           "and react to the robot (the services over Zenoh take each block, the person lets go, the next "
                           "one offers another). `make demo` runs this.")
    ] = False,
    trials: Annotated[Optional[int], typer.Option(help="--closed-loop: how many persons, one after another (default 2).")] = None,
    scenario: Annotated[
        Optional[str], typer.Option(help="Replay a generated scenario (`handover world scenarios`), recorded on first use into the cache.")
    ] = None,
    feed: Annotated[Optional[Path], typer.Option(help="Replay this recording (default: the bundled data/hold-pinch-side.mcap).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of a generated scenario, or of the closed loop's persons (default 0; "
                                                "closed loop: 1, whose first person is taken).")] = None,
    loop: Annotated[bool, typer.Option("--loop", help="Replay forever (Ctrl-C stops).")] = False,
    rrd: Annotated[Optional[Path], typer.Option(help="Where the rerun recording goes (default: in the cache).")] = None,
    no_telemetry: Annotated[bool, typer.Option("--no-telemetry", help="No rerun recording.")] = False,
    settle: Annotated[Optional[float], typer.Option(help="Seconds to wait after the recording ends for the trial to close.")] = None,
    cell: CellOpt = None,
    base_port: PortOpt = None,
) -> None:
    """Run the whole system: every service on loopback, on a recording (the default: the bundled one, replayed at 30 fps) or in the closed loop (--closed-loop).

    Prints the panel's URL and the .rrd path, what the classifier and the executive do, and at the end the trial table. Why the recording stays the default: it is the regression artefact (the same frames every run) and what `handover demo` has always meant to scripts; the closed loop is one flag away, and is what `make demo` shows.
    """
    from handover.demo import run_closed_loop, run_demo
    from handover.world.episodes import SCENARIOS

    if closed_loop:
        replay_only = {"--scenario": scenario is not None, "--feed": feed is not None, "--loop": loop, "--settle": settle is not None}
        given = [flag for flag, on in replay_only.items() if on]
        if given:
            raise typer.BadParameter(f"{', '.join(given)} {'replays' if len(given) == 1 else 'replay'} a recording; --closed-loop plays the simulated persons instead",
                                     param_hint="--closed-loop")
        if trials is not None and not 1 <= trials <= 100:
            raise typer.BadParameter(f"{trials}: expected 1 to 100 persons", param_hint="--trials")
        _configure_logging()
        from handover.demo import CLOSED_LOOP_SEED, CLOSED_LOOP_TRIALS

        run_closed_loop(_settings(cell, base_port), trials or CLOSED_LOOP_TRIALS, stdout(), stop_on_signals(),
                        seed=CLOSED_LOOP_SEED if seed is None else seed, rrd=rrd, telemetry=not no_telemetry)
        return
    if trials is not None:
        raise typer.BadParameter("--trials counts the closed loop's persons: give --closed-loop with it", param_hint="--trials")
    if scenario is not None and scenario not in SCENARIOS:
        raise typer.BadParameter(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}", param_hint="--scenario")
    if feed is not None and not feed.is_file():
        raise typer.BadParameter(f"{feed}: no such file", param_hint="--feed")
    if feed is not None and scenario is not None:
        raise typer.BadParameter("give --feed or --scenario, not both")
    _configure_logging()
    run_demo(
        _settings(cell, base_port), scenario, feed, 0 if seed is None else seed, loop, stdout(), stop_on_signals(),
        rrd=rrd, telemetry=not no_telemetry, settle_s=settle,
    )


@bus_app.command("bench")
def bus_bench(
    latency_n: Annotated[int, typer.Option(help="Messages per latency run (paced).")] = 300,
    throughput_n: Annotated[int, typer.Option(help="Messages per throughput run (back to back).")] = 600,
    rate: Annotated[float, typer.Option(help="Publish rate of the latency runs, Hz.")] = 100.0,
    as_json: JsonOpt = False,
) -> None:
    """Publish-to-receive latency and throughput across two processes over loopback Zenoh.

    Payloads: a 640x576 uint16 depth frame and a ~1 KiB message. Targets: depth frame p99 <= 5 ms
    and >= 200 depth frames/s.
    """
    from handover import bus_bench as bb

    result = bb.run(latency_n, throughput_n, rate, log=(lambda _m: None) if as_json else lines(stderr()))
    result["targets"] = {
        "depth_p99_ms<=5": result["depth"].get("p99_ms", float("inf")) <= 5.0,
        "depth_fps>=200": result["depth"].get("throughput_msgs_per_s", 0.0) >= 200.0,
    }
    if as_json:
        print(json.dumps(result))
        return
    table = Table(title="bus bench (two processes, loopback)")
    for col in ("payload", "bytes", "p50 ms", "p99 ms", "max ms", "msgs/s", "MB/s", "lost"):
        table.add_column(col)
    for name in ("depth", "small"):
        e = result[name]
        lost = (e["latency_sent"] - e["latency_received"]) + (e["throughput_sent"] - e["throughput_received"])
        table.add_row(
            name,
            str(e["payload_bytes"]),
            f"{e.get('p50_ms', float('nan')):.3f}",
            f"{e.get('p99_ms', float('nan')):.3f}",
            f"{e.get('max_ms', float('nan')):.3f}",
            f"{e.get('throughput_msgs_per_s', 0):.0f}",
            f"{e.get('throughput_MB_per_s', 0):.1f}",
            str(lost),
        )
    console = stdout()
    console.print(table)
    console.print(f"targets: {result['targets']}")


@app.command()
def run(
    feed: Annotated[Path, typer.Option(help="An MCAP recording in the feed format of docs/architecture.md.")],
    method: Annotated[str, typer.Option(help="ours (grasp classification), simple (one fixed grasp) or handpose (grasp from the hand pose).")] = "ours",
    cell: CellOpt = None,
    base_port: PortOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run every process on a recorded feed until it ends and print the trial records (the paper's metrics)."""
    from handover.run import RunError, run_feed
    from handover.shared.feed import FeedError

    if method not in ("ours", "simple", "handpose"):
        raise typer.BadParameter(f"unknown method {method!r}; expected ours, simple or handpose", param_hint="--method")
    if not feed.is_file():
        raise typer.BadParameter(f"{feed}: no such file", param_hint="--feed")
    _configure_logging()
    try:
        records = run_feed(feed, method, _settings(cell, base_port), progress=None if as_json else lines(stderr()))
    except (FeedError, RunError) as exc:
        stderr().print(f"[red]error:[/] {escape(str(exc))}", highlight=False)
        raise typer.Exit(2) from None
    if as_json:
        print(json.dumps({"feed": str(feed), "method": method, "trials": records}))
        return
    table = Table(title=f"trials on {feed.name} ({method})")
    labels = {
        "trial_id": "trial", "outcome": "outcome", "planning_success_rate": "plan ok", "grasp_success_rate": "grasp ok",
        "action_execution_s": "action s", "total_execution_s": "total s", "trial_duration_s": "trial s",
        "replans": "replans", "backoffs": "back-offs", "hand_contacts": "contacts",
    }
    cols = tuple(labels)
    for c in cols:
        table.add_column(labels[c], no_wrap=True)
    for r in records:
        table.add_row(*["-" if r.get(c) is None else (f"{r[c]:.2f}" if isinstance(r[c], float) else str(r[c])) for c in cols])
    stdout().print(table)


@panel_app.command("bench")
def panel_bench(
    n: Annotated[int, typer.Option(min=1, help="Estops to send.")] = 200,
    no_robot: Annotated[bool, typer.Option("--no-robot", help="Measure POST -> RobotCommand only, without the robot stand-in.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Estop latency: POST /api/control -> the robot stand-in stopped, over the bus (target p99 <= 50 ms)."""
    from handover.services.panel import bench as pb

    args = [str(n)] + (["--no-robot"] if no_robot else []) + (["--json"] if as_json else [])
    raise typer.Exit(pb.main(args))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
