"""``handover fuzz``: malformed messages against the services on loopback, and the verdict.

The logic lives in :mod:`handover.fuzz`; this module only turns options into a run and the run's
report into a table (or, with ``--json``, one JSON object on stdout). Exit status 0 when nothing
crashed, every decode failure was counted and every malformed query was refused; 1 otherwise;
2 for bad options or a system that did not come up.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table
from tqdm import tqdm

from handover.cli_output import stderr, stdout


def fuzz(
    per_topic: Annotated[int, typer.Option(min=0, help="Malformed payloads per subscribed topic, one topic after another.")] = 100_000,
    flood: Annotated[int, typer.Option(min=0, help="Then payloads per topic on every topic at once, back to back (1 in 200 a 64-512 KiB blob).")] = 10_000,
    seed: Annotated[int, typer.Option(help="Seed of the payloads: the same seed sends the same bytes.")] = 0,
    heartbeat: Annotated[Optional[float], typer.Option(help="The services' heartbeat period, s (default: HANDOVER_HEARTBEAT_S or 1).")] = None,
    settle: Annotated[float, typer.Option(help="Longest wait after the last payload for the services' counts to catch up, s.")] = 120.0,
    log: Annotated[Optional[Path], typer.Option(help="Write the services' own output here (default: a temporary file, kept only when the run finds something).")] = None,
    cell: Annotated[Optional[str], typer.Option(help="Workcell name (default: HANDOVER_CELL or cell0).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")] = False,
) -> None:
    """Send malformed messages to every subscribed topic of the six services, then report what became of them.

    Starts the services as `handover up` does, on free loopback ports, with fresh bus credentials in a private temporary folder, and joins their router as each topic's rightful publisher. Payloads (mutated valid encodings: bit flips, truncation, header corruption, deep nesting, huge declared sizes, wrong field types, NaN/inf, oversize arrays; random bytes; valid messages of the wrong type) each checked to be refused by the codec. Reports crashes, decode failures sent vs counted by the services (their heartbeats), RSS before and after, and the longest heartbeat gap per service.
    """
    from handover.fuzz import FuzzError, FuzzOptions, run_fuzz
    from handover.shared.settings import Settings

    if not settle > 0:
        raise typer.BadParameter(f"must be a positive number of seconds, got {settle}", param_hint="--settle")
    if heartbeat is not None and not 0 < heartbeat <= 60:
        raise typer.BadParameter(f"must be a period in (0, 60] s, got {heartbeat}", param_hint="--heartbeat")
    if log is not None and log.is_dir():
        raise typer.BadParameter(f"{log} is a directory", param_hint="--log")
    settings = Settings(**({"cell": cell} if cell else {}))
    options = FuzzOptions(per_topic=per_topic, flood=flood, seed=seed, heartbeat_s=heartbeat, settle_s=settle)
    bar = tqdm(desc="fuzz", unit="msg", unit_scale=True, disable=as_json)
    note = stderr()

    def progress(done: int, total: int, what: str) -> None:
        bar.total = total
        bar.set_postfix_str(what, refresh=False)
        bar.update(done - bar.n)

    def say(line: str) -> None:
        if not as_json:
            bar.write(line)

    try:
        report = run_fuzz(options, settings, progress=progress, say=say, log_path=log)
    except (FuzzError, OSError) as exc:
        bar.close()
        note.print(f"[red]error:[/] {escape(str(exc))}", highlight=False)
        raise typer.Exit(2) from None
    finally:
        bar.close()
    if as_json:
        print(json.dumps(report))
    else:
        _print(report)
    if not report["ok"]:
        raise typer.Exit(1)


def _print(report: dict) -> None:
    console = stdout()
    t = Table(title=f"fuzz: {report['totals']['sent']} payloads, seed {report['seed']}, "
                    f"{report['per_topic']} per topic + a flood of {report['flood_per_topic']} per topic")
    for col in ("service", "alive", "crashes", "bad sent", "counted", "uncounted", "RSS before MiB", "after MiB", "growth MiB",
                "heartbeat gap s", "heard gap s"):
        t.add_column(col, no_wrap=True)
    for s in report["services"]:
        t.add_row(
            s["service"], "yes" if s["alive"] else "[red]no[/]",
            str(s["crashes"]) + (f" {s['exit_codes']}" if s["exit_codes"] else ""),
            str(s["decode_errors_expected"]), str(s["decode_errors_counted"]),
            (f"[red]{s['uncounted']}[/]" if s["uncounted"] else "0") + (f" (+{s['overcounted']} over)" if s["overcounted"] else ""),
            _num(s["rss_before_mib"]), _num(s["rss_after_mib"]), _num(s["rss_growth_mib"], sign=True),
            f"{s['heartbeat_gap_s']:.2f}", f"{s['heard_gap_s']:.2f}",
        )
    console.print(t)
    tt = Table(title="per topic (sent as; counted by each subscription of each listener)")
    for col in ("topic", "as", "sent", "listeners: counted / expected", "reason codes (the codec's, at the fuzzer)"):
        tt.add_column(col)
    for r in report["topics"]:
        listeners = ", ".join(f"{s} {v['counted']}/{v['expected']}" for s, v in r["listeners"].items())
        top = sorted(r["codes"].items(), key=lambda kv: -kv[1])
        tt.add_row(r["topic"], r["as"], str(r["sent"]), listeners, " ".join(f"{k} {v}" for k, v in top))
    console.print(tt)
    q, tot = report["queries"], report["totals"]
    console.print(f"planner queries: {q.get('sent', 0)} sent, {q.get('refused', 0)} refused with a reason, "
                  f"{q.get('answered', 0)} answered with a plan, {q.get('unanswered', 0)} unanswered", markup=False, highlight=False)
    if tot["internal"]:
        console.print(f"{tot['internal']} payloads reached the codec's catch-all (code internal): a check it lacks", markup=False)
    verdict = "ok" if report["ok"] else "FAILED"
    console.print(f"{verdict}: crashes {tot['crashes']}, uncounted {tot['uncounted']}, unanswered queries {tot['unanswered_queries']}; "
                  f"largest RSS growth {tot['max_rss_growth_mib']} MiB, longest heartbeat gap {tot['max_heartbeat_gap_s']} s; "
                  f"{report['wall_s']} s", markup=False, highlight=False)
    if report.get("log"):
        console.print(f"the services' output: {report['log']}", markup=False, highlight=False)


def _num(v: float | None, sign: bool = False) -> str:
    if v is None:
        return "-"
    return f"{v:+.1f}" if sign else f"{v:.1f}"
