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
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """On franky-sim (started here, headless): the executed trajectories' tracking error against the plan (max and RMS,
    rad), estop from the command to the arm standing still (p50, p99), and the RobotState rate."""
    from handover import franka_bench as fb
    from handover.frankysim import available

    why = available()
    if why is not None:
        stderr().print(f"error: {why}", highlight=False, markup=False)
        raise typer.Exit(1)
    result = fb.run(estops, log=None if as_json else lines(stderr()))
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
    t.add_row("RobotState rate", f"{rate['mean_hz']} Hz (slowest second: {rate['slowest_1s_window']})")
    t.add_row("franky-sim pace", f"{rate.get('robot_clock_rate')} simulated s per s (below 1: the machine is too busy for real time)")
    stdout().print(t)
