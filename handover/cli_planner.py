"""``handover planner ...``: benchmark the motion planner, generate MotionBenchMaker-style sets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table
from tqdm import tqdm

from handover.cli_output import stderr, stdout

app = typer.Typer(help="The motion planner: benchmarks and MoveIt-format problem sets.", no_args_is_help=True)


def _bar(desc: str):
    bar = tqdm(desc=desc, unit="problem")

    def progress(done: int, total: int, *_):
        bar.total = total
        bar.update(done - bar.n)

    return bar, progress


@app.command()
def bench(
    mbm: Annotated[Optional[Path], typer.Option(help="A folder of problem sets (sceneNNNN.yaml + requestNNNN.yaml per sub-folder).")] = None,
    n: Annotated[int, typer.Option(min=1, help="Handover scenes to plan (without --mbm).")] = 100,
    seed: int = 0,
    time_limit: Annotated[float, typer.Option(help="Seconds per MBM problem.")] = 1.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    compare_naive: Annotated[bool, typer.Option(
        "--compare-naive", help="Also run OMPL's RRT-Connect over the exact meshes only, on the same problems in the "
                                "same run, and print the ratio of medians (naive / fast).")] = False,
    sphere_kernel: Annotated[Optional[str], typer.Option(
        "--sphere-kernel", help="The sphere model's checks: numba (compiled; the default where numba imports) or "
                                "numpy (the reference).")] = None,
) -> None:
    """Handover scenes (goals + RRT-Connect to the standoff; targets p50 <= 10 ms, p95 <= 50 ms), or with --mbm
    every MoveIt problem pair (target >= 99 % solved within 1 s)."""
    from handover.services.planner import bench as b

    from handover.services.planner.spheres import KERNELS

    if not time_limit > 0:
        raise typer.BadParameter(f"must be a positive number of seconds, got {time_limit}", param_hint="--time-limit")
    if sphere_kernel is not None and sphere_kernel not in KERNELS:
        raise typer.BadParameter(f"must be one of {', '.join(KERNELS)}, got {sphere_kernel!r}", param_hint="--sphere-kernel")
    bar, progress = _bar("mbm" if mbm else "handover scenes")
    if mbm is not None:
        if not mbm.is_dir():
            raise typer.BadParameter(f"{mbm}: no such directory", param_hint="--mbm")
        try:
            result = b.run_mbm(mbm, time_limit, progress=progress, compare_naive=compare_naive, kernel=sphere_kernel)
        except ValueError as exc:  # no problem pairs under the folder: a usage error, not a traceback
            bar.close()
            raise typer.BadParameter(" ".join(str(exc).split()), param_hint="--mbm") from None
    else:
        result = b.run_handover(n, seed, progress=progress, compare_naive=compare_naive, kernel=sphere_kernel)
    bar.close()
    if compare_naive:
        ratio = result["overall"]["ratio_p50"] if mbm is not None else result["ratio_p50"]
        per_set = "".join(f", {k} {v['ratio_p50']}" for k, v in result.get("sets", {}).items())
        stderr().print(f"naive / fast median planning time: {ratio}{per_set}" if ratio is not None
                       else "naive / fast median planning time: none (no problem solved by both)", highlight=False)
    if as_json:
        print(json.dumps(result))
        return
    t = Table(title="planner bench")
    t.add_column("what"), t.add_column("value")
    for k, v in result.items():
        t.add_row(k, json.dumps(v) if isinstance(v, (dict, list)) else str(v))
    stdout().print(t)


@app.command("mbm-generate")
def mbm_generate(
    out: Annotated[Path, typer.Option(help="Folder to write <set>/sceneNNNN.yaml + requestNNNN.yaml into.")],
    per_set: Annotated[int, typer.Option(min=1)] = 25,
    seed: int = 0,
) -> None:
    """Generate MotionBenchMaker-style Panda problem sets (table_pick, shelf, box, cage) in MoveIt's YAML format."""
    from handover.services.planner import mbm

    bar = tqdm(desc="problems", unit="problem")
    counts = mbm.generate(out, per_set, seed=seed, progress=lambda *_: bar.update(1))
    bar.close()
    stderr().print(f"wrote {sum(counts.values())} problems to {out}: {counts}")
