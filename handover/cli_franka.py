"""``handover franka ...``: the Franka driver measured on franky-sim."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.table import Table

from handover.cli_output import lines, stderr, stdout

app = typer.Typer(help="The Franka driver (services/franka): measure it on franky-sim.", no_args_is_help=True)


@app.command()
def bench(
    estops: Annotated[int, typer.Option(min=1, help="Estops to send (each on a trajectory under way).")] = 10,
    estop_trials: Annotated[int, typer.Option(min=0, help="E-stops POSTed to the panel's /api/estop, through the deployed "
                                                          "router to the franka service, each on a trajectory under way (0: none).")] = 20,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """On franky-sim (started here, headless): the executed trajectories' tracking error against the plan (max and RMS,
    rad), estop from the command to the arm standing still (p50, p99), the same from the panel's POST /api/estop through
    the deployed processes (launcher's router, TLS) with the target verdict, and the RobotState rate."""
    from handover import franka_bench as fb
    from handover.frankysim import available

    why = available()
    if why is not None:
        stderr().print(f"error: {why}", highlight=False, markup=False)
        raise typer.Exit(1)
    result = fb.run(estops, log=None if as_json else lines(stderr()), n_panel=estop_trials)
    if as_json:
        print(json.dumps(result))
        return
    tr, es, rate = result["tracking"], result["estop"], result["rate"]
    t = Table(title=f"franka bench: {result['robot']}")
    t.add_column("figure"), t.add_column("value")
    t.add_row("tracking max / rms", f"{tr['max_rad']:.4f} / {tr['rms_rad']:.4f} rad over {tr['states']} states, "
                                    f"{len(tr['trajectories'])} trajectories")
    for name in ("to_stop_begun", "to_standing_still"):
        s = es[name]
        t.add_row(f"estop {name.replace('_', ' ')}", "-" if s is None else f"p50 {s['p50_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms "
                                                                            f"(n {s['n']}, max {s['max_ms']:.1f})")
    t.add_row("speed at estop", f"{es['speed_at_estop_rad_s']} rad/s (median); stayed still {es['stayed_still']}/{es['n']}, "
                                f"missed {es['missed']}")
    pe = result.get("panel_estop")
    if pe is not None:
        for name, label in (("to_stop_begun", "stop begun"), ("to_standing_still", "standing still"),
                            ("physical_min", "physics' least stop")):
            s = pe[name]
            t.add_row(f"panel POST /api/estop: {label}", "-" if s is None else f"p50 {s['p50_ms']:.1f} ms, p99 {s['p99_ms']:.1f} ms "
                                                                              f"(n {s['n']}, max {s['max_ms']:.1f})")
        verdict = {True: "met", False: "NOT met", None: "not judged (missed e-stops)"}[pe["target_met_stop_begun"]]
        t.add_row("panel e-stop target", f"stop begun p99 <= {pe['target_p99_ms']:.0f} ms: {verdict}; standing still is physics "
                                          f"(from {pe['speed_at_estop_rad_s']} rad/s median, {pe['speed_at_estop_max_rad_s']} max)")
        t.add_row("panel e-stops", f"stayed still {pe['stayed_still']}/{pe['n']}, missed {pe['missed']}; "
                                   f"HTTP round trip p50 {pe['http_round_trip']['p50_ms']:.1f} ms; franky-sim at {pe['robot_clock_rate']}x")
    t.add_row("RobotState rate", f"{rate['mean_hz']} Hz (slowest second: {rate['slowest_1s_window']})")
    t.add_row("franky-sim pace", f"{rate.get('robot_clock_rate')} simulated s per s (below 1: the machine is too busy for real time)")
    stdout().print(t)
