"""``handover world ...``: datasets (simulated, or cut from labelled recordings), recorded feeds and pictures from the simulated world."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from handover.cli_output import stderr, stdout

app = typer.Typer(help="The simulated world: hands holding blocks, a simulated Azure Kinect, datasets and feeds.", no_args_is_help=True)
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]


FEEDS_HELP = ("A recorded feed (MCAP or rosbag2 folder) to cut crops from instead of the simulated world; repeat it for more. "
              "FILE=CLASS labels the whole recording with one grasp (the paper's protocol).")


@app.command()
def dataset(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option(help="Directory for the shards and manifest.json.")],
    subjects: Annotated[int, typer.Option(min=1, help="Subjects 0..N-1 of the population (one fixed draw each).")] = 8,
    per_class: Annotated[int, typer.Option(min=1, help="Crops per subject, hand and class.")] = 100,
    seed: Annotated[int, typer.Option(help="Population and sampling seed: the same seed gives the same bytes "
                                           "(--from-feeds: the crops' resampling seed; default the classifier's, HANDOVER_CLASSIFIER__SEED).")] = 0,
    first_subject: Annotated[int, typer.Option(min=0, help="Start at this subject index (held-out test subjects).")] = 0,
    points: Annotated[int, typer.Option(min=16, help="Points per crop.")] = 512,
    workers: Annotated[int, typer.Option(min=1)] = 2,
    from_feeds: Annotated[Optional[list[str]], typer.Option("--from-feeds", metavar="FILE[=CLASS]", help=FEEDS_HELP)] = None,
    label: Annotated[Optional[list[str]], typer.Option(metavar="CLASS", help="--from-feeds: the grasp each recording shows, "
                                                       "once for all or once per feed in order (default: the recording's /handover/truth).")] = None,
    side: Annotated[Optional[list[str]], typer.Option(metavar="left|right", help="--from-feeds: the hand that shows it, once for all or per feed "
                                                      "(default: the truth's hands, else the side in the recording's metadata).")] = None,
    subject: Annotated[Optional[list[str]], typer.Option(metavar="NAME", help="--from-feeds: who shows it, once for all or per feed "
                                                         "(default: the truth's subject, else the file's name); `classifier train` holds out the last.")] = None,
) -> None:
    """Labelled hand crops, cut around the tracked hand exactly as the classifier cuts them at run time:
    from the simulated world, or with --from-feeds from labelled recordings (one grasp per file, as in the paper)."""
    if from_feeds:
        return _dataset_from_feeds(ctx, out, from_feeds, label or [], side or [], subject or [], points, seed)
    for name, opt in (("label", "--label"), ("side", "--side"), ("subject", "--subject")):
        if ctx.params.get(name):
            raise typer.BadParameter(f"{opt} applies to --from-feeds only", param_hint=opt)
    from handover.world.dataset import make_dataset

    ids = list(range(first_subject, first_subject + subjects))
    s = make_dataset(out, subjects=ids, per_class=per_class, seed=seed, n_points=points, workers=workers, progress=True)
    stderr().print(f"{s['samples']} crops in {s['shards']} shards at {s['samples_per_s']:.0f} samples/s -> {out}")
    print(json.dumps(s))


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether option ``name`` was given on the command line (not its default). By the source's
    name: typer vendors its own click, with its own enum."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def _dataset_from_feeds(ctx: typer.Context, out: Path, feeds: list[str], labels: list[str], sides: list[str], subjects: list[str], points: int, seed: int) -> None:
    """``world dataset --from-feeds``: the shell around :func:`handover.services.classifier.training.feed_dataset.dataset_from_feeds`
    (options, progress bar, one-line refusals, the summary)."""
    from rich.markup import escape
    from tqdm import tqdm

    from handover.shared.feed import FeedError
    from handover.services.classifier.training.feed_dataset import FeedDatasetError, dataset_from_feeds, parse_sources

    for name in ("subjects", "per_class", "first_subject", "workers"):
        if _given(ctx, name):
            opt = "--" + name.replace("_", "-")
            raise typer.BadParameter(f"{opt} is for the simulated world; --from-feeds takes the recordings' own frames", param_hint=opt)
    bars: list[tqdm] = []  # made at the first frame cut: every feed is verified by then, and a refusal shows no bar

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, unit="frame", desc="feed crops"))
        bars[0].update(done - bars[0].n)

    try:
        given_seed = seed if _given(ctx, "seed") else None  # else the classifier's own (HANDOVER_CLASSIFIER__SEED)
        s = dataset_from_feeds(parse_sources(feeds, labels, sides, subjects), out, n_points=points, seed=given_seed, progress=progress)
    except (FeedError, FeedDatasetError) as exc:
        stderr().print(f"[red]error:[/] {escape(str(exc))}", highlight=False)
        raise typer.Exit(2) from None
    finally:
        for bar in bars:
            bar.close()
    err = stderr()
    for f in s["feeds"]:
        why = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in f["skipped_by_reason"].items())
        labels_ = ", ".join(f"{k} {v}" for k, v in f["counts"].items()) or "none"
        err.print(f"{f['file']}: {f['crops']} crops ({labels_}; labels {'given' if f['labels'] == 'given' else 'from the truth'}), "
                  f"{f['skipped']} skipped{f' ({why})' if why else ''}", highlight=False, markup=False)
    err.print(f"{s['samples']} crops of {len(s['subjects'])} subject(s) in {s['shards']} shards, {s['skipped']} hands skipped -> {out}",
              highlight=False, markup=False)
    if len(s["subjects"]) < 2:
        err.print("note: one subject: enough for `classifier eval`, but `classifier train` holds one out for validation and needs two "
                  "(--subject names who shows each feed)", highlight=False, markup=False)
    print(json.dumps(s))


@app.command()
def bench(
    n: Annotated[int, typer.Option(min=50, help="About this many samples.")] = 3000,
    workers: Annotated[int, typer.Option(min=1)] = 2,
    as_json: JsonOpt = False,
) -> None:
    """Dataset throughput on the real code path (target >= 300 samples/s on two cores)."""
    from handover.world.dataset import benchmark

    r = benchmark(n, 0, workers)
    r["target_samples_per_s"] = 300
    r["meets_target"] = r["samples_per_s"] >= 300
    if as_json:
        print(json.dumps(r))
        return
    t = Table(title="world dataset bench")
    for k in r:
        t.add_column(k)
    t.add_row(*[str(v) for v in r.values()])
    stdout().print(t)


@app.command()
def record(
    scenario: Annotated[str, typer.Option(help="Scenario name (see `handover world scenarios`).")],
    out: Annotated[Path, typer.Option(help="The .mcap to write.")],
    seed: int = 0,
    side: Annotated[str, typer.Option(help="The presenting hand: left or right.")] = "right",
    duration: Annotated[Optional[float], typer.Option(help="Cut or extend the episode to this many seconds.")] = None,
    start: Annotated[float, typer.Option(min=0, help="Skip the first seconds of the script.")] = 0.0,
    workers: Annotated[int, typer.Option(min=1)] = 2,
) -> None:
    """Record one handover episode as a feed in the MCAP format of docs/architecture.md, at 30 fps, with truth."""
    from tqdm import tqdm

    from handover.world.episodes import SCENARIOS, record as run

    if scenario not in SCENARIOS:
        raise typer.BadParameter(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}", param_hint="--scenario")
    if side not in ("left", "right"):
        raise typer.BadParameter("left or right", param_hint="--side")
    bar = tqdm(unit="frame", desc=scenario)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    s = run(scenario, out, seed, side, duration, workers, progress, start=start)
    bar.close()
    stderr().print(f"{s['frames']} frames ({s['seconds']:.1f} s) -> {out} ({s['bytes'] / 1e6:.1f} MB)")
    print(json.dumps(s))


@app.command()
def scenarios() -> None:
    """List the recordable scenarios with their length."""
    from handover.world.episodes import SCENARIOS

    t = Table(title="scenarios")
    t.add_column("name"), t.add_column("seconds"), t.add_column("script")
    for name, make in SCENARIOS.items():
        segs = make()
        t.add_row(name, f"{sum(s.duration for s in segs):.1f}", " -> ".join(f"{s.label}{'' if s.end is not None else ' (rest)'}" for s in segs))
    stdout().print(t)


@app.command()
def show(
    out: Annotated[Path, typer.Option(help="PNG to write.")],
    data: Annotated[Optional[Path], typer.Option(help="A dataset: draw crop --index.")] = None,
    index: int = 0,
    feed: Annotated[Optional[Path], typer.Option(help="A feed: draw frame --frame.")] = None,
    frame: int = 0,
    grid: Annotated[bool, typer.Option("--grid", help="One fresh sample per class (the README's picture).")] = False,
    seed: int = 0,
) -> None:
    """Render a dataset sample, a feed frame, or the seven-class grid to PNG."""
    from handover.world import show as sh

    chosen = sum(x is not None and x is not False for x in (data, feed, grid or None))
    if chosen != 1:
        raise typer.BadParameter("give exactly one of --data, --feed or --grid")
    if data is not None:
        sh.dataset_sample(data, index, out)
    elif feed is not None:
        sh.feed_frame(feed, frame, out)
    else:
        sh.class_grid(out, seed)
    stderr().print(f"wrote {out}")
