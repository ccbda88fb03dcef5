"""``handover bench``: the closed-loop evaluation (the paper's Table I / II) from the command line."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer
from tqdm import tqdm

from handover.cli_output import stdout

DEFAULT_OUT = Path("runs/bench")


def _choice(value: str, allowed: tuple[str, ...], what: str) -> list[str]:
    if value == "all":
        return list(allowed)
    picked = [v.strip() for v in value.split(",") if v.strip()]
    bad = [v for v in picked if v not in allowed]
    if bad or not picked:
        raise typer.BadParameter(f"unknown {what} {', '.join(bad) or value!r}; expected all or any of {', '.join(allowed)}",
                                 param_hint=f"--{what}")
    return picked


def bench(
    method: Annotated[str, typer.Option(help="ours, simple, handpose, a comma-separated list, or all.")] = "all",
    scenario: Annotated[str, typer.Option(help="Person model: attentive, freeform, distracted, a comma-separated list, or all.")] = "all",
    trials: Annotated[int, typer.Option(min=1, help="Trials per method and condition (trial i meets the same person for every method).")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the persons, their grasps and the sensors.")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="Processes that run trials side by side (lockstep mode).")] = 2,
    camera_hz: Annotated[float, typer.Option(min=1.0, max=30.0, help="Classifier cadence on the simulated clock (lockstep).")] = 5.0,
    max_trial: Annotated[float, typer.Option(min=5.0, help="Executive trial timeout (s) in the bench.")] = 40.0,
    out: Annotated[Path, typer.Option(help="Folder for the tables (markdown, CSV), trials.jsonl, summary.json and bench.png.")] = DEFAULT_OUT,
    distributed: Annotated[bool, typer.Option("--distributed", help="Run the trials through the real processes over Zenoh "
                                                                   "(world_sim, classifier, planner, tasker, robot_sim) in real time.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object (the tables and the run's figures).")] = False,
    speed_limit: Annotated[bool, typer.Option(help="Slow the gripper near the person's hands (tasker.speed_limit); "
                                                   "--no-speed-limit measures what the limit costs in trial time.")] = True,
) -> None:
    """Closed-loop handover trials: the simulated person presents a block and reacts to the robot.

    Lockstep (default): the real cores (world render -> classifier on ONNX -> tasker -> planner -> robot stand-in) on a simulated clock, many times faster than real time, in --workers processes.

    Writes Table I (per method) and Table II (per condition) as markdown and CSV with the paper's numbers beside ours and 95% Wilson intervals on every rate, HandoverSim's outcome per trial (success: the block held in the goal sphere for 0.1 s; contact: any robot link on any part of the person; object drop; timeout at 13 s from the episode's start), trials.jsonl and a plot, under --out. --distributed runs the trials through the deployed processes over Zenoh instead, in real time.
    """
    from handover import bench as b
    from handover import bench_report as report
    from handover.world.closed_loop import CONDITIONS

    if not speed_limit:  # through the environment, so that every worker and every deployed service sees it
        os.environ["HANDOVER_TASKER__SPEED_LIMIT"] = "false"
    methods = _choice(method, b.METHODS, "method")
    conditions = _choice(scenario, CONDITIONS, "scenario")
    options = b.BenchOptions(camera_hz=camera_hz, max_trial_s=max_trial)
    total = len(methods) * len(conditions) * trials
    bar = tqdm(total=total, desc="distributed trials" if distributed else "trials", unit="trial", disable=as_json)
    outcomes: dict[str, int] = {}

    def progress(row: dict) -> None:
        outcomes[row["handoversim"]] = outcomes.get(row["handoversim"], 0) + 1
        bar.set_postfix_str(" ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
        bar.update(1)

    if distributed:
        from handover.bench_distributed import run_distributed

        result = run_distributed(methods, conditions, trials, seed, options, progress=progress,
                                 log=(lambda _m: None) if as_json else (lambda m: bar.write(m)))
    else:
        result = b.run_bench(methods, conditions, trials, seed, workers, options, progress=progress)
    bar.close()
    from handover.shared.settings import Settings

    result["meta"]["speed_limit"] = Settings().tasker.speed_limit
    slowed = [r["slowed_s"] for r in result["rows"] if r.get("slowed_s") is not None]
    result["meta"]["slowed_s_mean"] = round(sum(slowed) / len(slowed), 2) if slowed else None
    files = report.write(out, result["rows"], result["meta"])
    t = report.tables(result["rows"])
    if as_json:
        print(json.dumps({**result["meta"], **t, "files": files}))
        return
    console = stdout()  # the tables are the result: stdout; the progress bar is on stderr
    console.print(report.markdown(t), markup=False, highlight=False)
    m = result["meta"]
    console.print(f"{len(result['rows'])} trials, {m['simulated_s']:.0f} s simulated in {m['wall_s']:.0f} s wall: "
                  f"{m['realtime_factor']}x real time ({m.get('per_worker_realtime_factor')}x per worker)")
    if m["speed_limit"]:
        console.print(f"speed limit near the person: on; the arm ran slowed {m['slowed_s_mean']} s per trial on average "
                      "(--no-speed-limit measures the trials without it)")
    else:
        console.print("speed limit near the person: off (--no-speed-limit)")
    console.print(f"files in {out}: " + ", ".join(Path(p).name for p in files.values()))
