"""``handover classifier ...``: train, export, evaluate, calibrate and benchmark the grasp classifier."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from handover.cli_output import lines, stderr, stdout
from handover.shared.taxonomy import GRASP_CLASSES

app = typer.Typer(help="The grasp classifier: train it, export it to ONNX, evaluate it, calibrate it, benchmark it.", no_args_is_help=True)
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]


def _need(path: Path, what: str) -> None:
    if not path.exists():
        raise typer.BadParameter(f"{path}: no such {what}")


@app.command()
def train(
    data: Annotated[Path, typer.Option(help="Dataset directory from `handover world dataset`.")],
    out: Annotated[Path, typer.Option(help="Where checkpoints, history.json and curves.png go.")] = Path("out/classifier"),
    epochs: Annotated[int, typer.Option(min=1)] = 12,
    batch_size: Annotated[int, typer.Option(min=2)] = 32,
    lr: Annotated[float, typer.Option(help="Peak learning rate (one-cycle schedule).")] = 2e-3,
    seed: int = 0,
    val_subject: Annotated[Optional[list[int]], typer.Option(help="Subject id(s) held out for validation (default: the last).")] = None,
    threads: Annotated[int, typer.Option(min=1, help="torch threads and sampler processes.")] = 2,
    limit: Annotated[Optional[int], typer.Option(help="Use a random subset of this many crops (quick runs).")] = None,
) -> None:
    """Train PointNet++ on hand crops; validate on subjects never seen in training (needs the `train` extra)."""
    from handover.services.classifier.training.train import SplitError
    from handover.services.classifier.training.train import train as run

    _need(data, "dataset directory")
    try:
        summary = run(data, out, epochs, batch_size, lr, seed, val_subject, threads, limit, log=lines(stderr()))
    except SplitError as exc:  # one subject, or a held-out subject it lacks: one line, no traceback
        stderr().print(f"[red]error:[/] {data}: {exc}", highlight=False)
        raise typer.Exit(2) from None
    stderr().print(f"best validation accuracy {summary['best_val_acc']:.4f}; checkpoints and curves in {out}")
    print(json.dumps(summary))


@app.command()
def export(
    checkpoint: Annotated[Path, typer.Option(help="A .pt checkpoint from `train`.")] = Path("out/classifier/best.pt"),
    out: Annotated[Path, typer.Option(help="The .onnx to write; the card goes beside it (.json).")] = Path("models/grasp_pointnet2.onnx"),
) -> None:
    """Export a checkpoint to ONNX and write its model card (classes, inputs, training, sha256)."""
    from handover.services.classifier.training.export import export as run

    _need(checkpoint, "checkpoint")
    card = run(checkpoint, out)
    stderr().print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and its card; sha256 {card['sha256'][:16]}...")


@app.command("eval")
def evaluate(
    data: Annotated[Optional[Path], typer.Option(help="Dataset directory (crops of unseen subjects).")] = None,
    feed: Annotated[Optional[Path], typer.Option(help="An MCAP feed with /handover/truth: runs the service's own crop.")] = None,
    model: Annotated[Optional[Path], typer.Option(help="The .onnx (default: the shipped model).")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="Confusion matrix + detection rate PNG.")] = None,
    update_card: Annotated[bool, typer.Option("--update-card", help="Record the figures in the model card (accuracy.<source>).")] = False,
    block: Annotated[bool, typer.Option("--block", help="Instead: the measured block against the truth, on fresh scenes of unseen subjects.")] = False,
    first_subject: Annotated[int, typer.Option(help="--block: first subject (the shipped model trained on 0-9).")] = 10,
    subjects: Annotated[int, typer.Option(help="--block: how many subjects.")] = 4,
    per_class: Annotated[int, typer.Option(help="--block: scenes per holding class and subject.")] = 4,
    seed: Annotated[int, typer.Option(help="--block: seed of the scenes.")] = 0,
    depth_mode: Annotated[str, typer.Option(help="--block: the Kinect depth mode the crops are rendered in "
                                                 "(NFOV_UNBINNED, as the dataset; WFOV_2X2BINNED, as the closed-loop bench).")] = "NFOV_UNBINNED",
    as_json: JsonOpt = False,
) -> None:
    """Accuracy, per-class accuracy, confusion matrix (Fig. 6a) and object detection rate (Fig. 6b);
    with --block, the block measured from the crop: position (cm) and size (mm) errors, p50 and p90."""
    from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
    from handover.services.classifier.training import evaluate as ev

    net = GraspModel.load(model or DEFAULT_MODEL)
    if block:
        try:
            result = ev.evaluate_block(net, first_subject, subjects, per_class, seed, depth_mode)
        except ValueError as exc:  # an unknown depth mode
            raise typer.BadParameter(str(exc), param_hint="--depth-mode") from None
        if as_json:
            print(json.dumps(result))
            return
        table = Table(title=f"measured block, subjects {first_subject}-{first_subject + subjects - 1}, {result['depth_mode']} "
                            f"({result['measured']} of {result['n']} crops measured)")
        for col in ("class", "n", "measured", "position p50 / p90 (cm)", "size p50 / p90 (mm)"):
            table.add_column(col)

        def pq(d, k=1):
            return "-" if d["p50"] is None else f"{d['p50']:.{k}f} / {d['p90']:.{k}f}"

        for c, r in result["per_class"].items():
            table.add_row(c, str(r["n"]), str(r["measured"]), pq(r["position_cm"], 2), pq(r["size_mm"]))
        table.add_row("all", str(result["n"]), str(result["measured"]), pq(result["position_cm"], 2), pq(result["size_mm"]))
        table.add_row("nominal place (fallback)", str(result["n"]), "", pq(result["nominal_position_cm"], 2), "")
        table.add_row(f"used by the tasker (sigma <= {100 * result['used_sigma_max_m']:.1f} cm)", str(result["n"]), "",
                      pq(result["used_position_cm"], 2), "")
        stdout().print(table)
        return
    if (data is None) == (feed is None):
        raise typer.BadParameter("give exactly one of --data or --feed")
    if data is not None:
        _need(data, "dataset directory")
        result = ev.evaluate_dataset(net, data)
    else:
        _need(feed, "feed")
        result = ev.evaluate_feed(net, feed)
    if plot:
        ev.plot_confusion(result, plot)
    if update_card:
        from handover.services.classifier.model import card_path

        key = "unseen_subjects" if data is not None else f"feed:{feed.name}"
        card = dict(net.card)
        entry = {k: result[k] for k in ("n", "accuracy", "per_class", "detection_rate", "source")}
        entry["ece"] = result["calibration"]["ece"]
        if result.get("steady"):
            entry["steady"] = {k: result["steady"][k] for k in ("n", "accuracy", "per_class")}
        card.setdefault("accuracy", {})[key] = entry
        card_path(net.path).write_text(json.dumps(card, indent=1))
        stderr().print(f"recorded under accuracy.{key} in {card_path(net.path)}")
    if as_json:
        print(json.dumps(result))
        return
    table = Table(title=f"{net.path.name} on {data or feed} (n={result['n']})")
    for col in ("class", "n", "accuracy", "detection rate"):
        table.add_column(col)
    for c in GRASP_CLASSES:
        acc, det = result["per_class"][c], result["detection_rate"][c]
        table.add_row(c, str(result["counts"][c]), "-" if acc is None else f"{acc:.3f}", "-" if det is None else f"{det:.3f}")
    table.add_row("all", str(result["n"]), f"{result['accuracy']:.3f}", "")
    if result.get("steady"):
        st = result["steady"]
        table.add_row("steady hand over the table", str(st["n"]), f"{st['accuracy']:.3f}", "")
    ece = result["calibration"]["ece"]
    table.add_row(f"expected calibration error ({ev.ECE_BINS} bins, temperature {net.temperature:.4g})", str(result["n"]),
                  "-" if ece is None else f"{ece:.4f}", "")
    sp = result["confidence"]
    if sp["n"]:
        table.add_row("entropy p50 / p90 / p99 (nats)", str(sp["n"]),
                      f"{sp['entropy_p50']:.3f} / {sp['entropy_p90']:.3f} / {sp['entropy_p99']:.3f}", "")
        table.add_row("top probability p1", str(sp["n"]), f"{sp['top_p1']:.3f}", "")
    stdout().print(table)


@app.command()
def calibrate(
    data: Annotated[Path, typer.Option(help="Dataset directory of held-out subjects (never the training ones) to fit the temperature on.")],
    check: Annotated[Optional[Path], typer.Option(help="Another dataset of unseen subjects, none of --data's, to report the fit on "
                                                       "(the figure that counts).")] = None,
    model: Annotated[Optional[Path], typer.Option(help="The .onnx whose card gets the temperature (default: the shipped model).")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Fit and print, but leave the card as it is.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Temperature scaling: fit the temperature minimising the negative log-likelihood on --data's crops,
    print ECE, NLL and accuracy before (the card's temperature) and after, and write it into the model's
    card (the .onnx and its sha256 stay as they are)."""
    from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
    from handover.services.classifier.training import calibrate as cal
    from handover.services.classifier.training import evaluate as ev

    _need(data, "dataset directory")
    if check is not None:
        _need(check, "dataset directory")
    net = GraspModel.load(model or DEFAULT_MODEL)
    try:
        result = cal.calibrate(net, data, check)
    except cal.CalibrationError as exc:  # training subjects, an unusable set: one line, no traceback
        stderr().print(f"error: {exc}", highlight=False, markup=False)
        raise typer.Exit(2) from None
    command = f"handover classifier calibrate --data {data.name}" + (f" --check {check.name}" if check is not None else "")
    result["written"] = None if dry_run else str(cal.write_temperature(net.path, result, command))
    if as_json:
        print(json.dumps(result))
    else:
        table = Table(title=f"{net.path.name}: temperature {result['temperature_before']:.4g} -> {result['temperature']:.4f} "
                            f"(fitted on {data}, {ev.ECE_BINS}-bin ECE)")
        for col in ("set", "subjects", "n", "temperature", "ECE", "NLL (nats)", "accuracy", "entropy p50 / p90 / p99", "top p1"):
            table.add_column(col)
        for key, name in (("fit", f"fit: {data}"), ("check", f"check: {check}")):
            if key not in result:
                continue
            r = result[key]
            subj = r["source"]["subjects"]
            for when in ("before", "after"):
                f, sp = r[when], r[when]["spread"]
                table.add_row(f"{name} ({when})", f"{subj[0]}-{subj[-1]}", str(r["n"]), f"{f['temperature']:.4f}", f"{f['ece']:.4f}",
                              f"{f['nll']:.4f}", f"{f['accuracy']:.4f}",
                              f"{sp['entropy_p50']:.3f} / {sp['entropy_p90']:.3f} / {sp['entropy_p99']:.3f}", f"{sp['top_p1']:.3f}")
        stdout().print(table)
    if dry_run:
        stderr().print("dry run: the card is unchanged", highlight=False)
    else:
        stderr().print(f"wrote temperature {result['temperature']:.6g} into {result['written']}", highlight=False, markup=False)


@app.command()
def bench(
    model: Annotated[Optional[Path], typer.Option(help="The .onnx (default: the shipped model).")] = None,
    feed: Annotated[Optional[Path], typer.Option(help="Recorded feed to classify (default: the bundled recording).")] = None,
    frames: Annotated[int, typer.Option(min=10)] = 300,
    as_json: JsonOpt = False,
) -> None:
    """Crop + inference per frame on one thread, throughput on two cores, onnxruntime vs eager torch.

    Targets: p50 <= 10 ms per frame, the crop alone p50 <= 1 ms per hand, >= 90 frames/s on two
    cores, onnxruntime >= 1.5x torch at batch 1 and >= 2.5x at batch 8, depth frame -> estimate
    over the bus p99 <= 30 ms.
    """
    from handover.services.classifier import bench as b
    from handover.services.classifier.model import DEFAULT_MODEL

    r = b.run(model or DEFAULT_MODEL, feed or b.BUNDLED_FEED, frames)
    if as_json:
        print(json.dumps(r))
        return
    t = Table(title="classifier bench")
    t.add_column("figure"), t.add_column("value"), t.add_column("target")
    t.add_row("crop + inference p50, one thread", f"{r['one_thread']['p50_ms']:.2f} ms / frame", "<= 10 ms")
    t.add_row("crop + inference p99, one thread", f"{r['one_thread']['p99_ms']:.2f} ms / frame", "")
    c = r["crop"]
    t.add_row("crop alone, one thread", "no hand cut" if c["p50_ms_per_hand"] is None else
              f"p50 {c['p50_ms_per_hand']:.2f} ms, p99 {c['p99_ms_per_hand']:.2f} ms / hand", "p50 <= 1 ms")
    t.add_row("throughput, two cores", f"{r['two_cores']['frames_per_s']:.0f} frames/s", ">= 90")
    bus = r["bus"]
    t.add_row("depth published -> estimate received (bus)", f"p50 {bus['p50_ms']:.1f} ms, p99 {bus['p99_ms']:.1f} ms ({bus['answered']}/{bus['frames']})", "p99 <= 30 ms")
    for k, target in (("batch1", 1.5), ("batch8", 2.5)):
        n = r["network"][k]
        torch_ms = "n/a (no torch)" if n["torch_ms"] is None else f"{n['torch_ms']:.2f} ms"
        sp = "" if n["speedup"] is None else f" = {n['speedup']:.2f}x"
        t.add_row(f"network {k}: onnxruntime vs torch", f"{n['onnxruntime_ms']:.2f} ms vs {torch_ms}{sp}", f">= {target}x")
    stdout().print(t)
