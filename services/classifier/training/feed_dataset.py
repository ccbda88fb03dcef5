"""Labelled hand crops cut from recorded feeds: the paper's own way to make training data.

Why. Yang et al. recorded each subject showing one grasp per recording and labelled the whole
sequence with that grasp. A recording (ours, or one of the Azure Kinect ROS driver, in the feed
format of docs/architecture.md) holds everything the classifier sees at run time: depth frames,
the tracker's body frames and the camera's info. So a crop cut from it here is the crop the
running classifier would cut from the same frame, and a model trained on such crops learns on
what it will meet.

Why here. This is the classifier's offline tooling (docs/architecture.md, "Layout": ``training/``
is the one place under ``services/`` that reads the world, here only for the dataset format it
writes), beside ``evaluate.evaluate_feed``, which scores the running core on the same feeds. It
is not the simulated world (``handover.world``): a recording may come from a real Kinect. The
deployed service never imports it, and it needs no torch.

How a crop is cut. By the classifier core's own :func:`handover.services.classifier.core.cut_hands`
(the tracker's confidence against ``min_confidence``, the HAND joint as the centre, the camera's
lens, the frame's own resampling draws), over every hand of the frame in the core's order, so a
crop here is the crop the running classifier takes from the same frame, draw for draw. The
camera's extrinsics go into the sample too (``R_base_camera``), as the synthetic dataset's do,
so training rotates the crop into the base's axes exactly as the service does.

The label of a hand. A label given for the file (the paper's protocol: one grasp per recording)
wins; else the recording's ``/handover/truth`` names each held hand and its class, frame by
frame; a file with neither is refused before anything is written. Which hand: the side given
for the file, else the truth's hands, else the ``side`` the project's recorder writes into the
file's metadata; a file with none of these is refused (the other hand is not the grasp).
Which body: with truth, the body whose hand is nearest the true hand; without, the only body (a
frame with several is skipped: there is no telling which person showed the grasp).

The subject of a crop (``classifier train`` holds out subjects for validation): the subject
given for the file, else the truth's ``subject``, else the file's name. Subjects are numbered
in the order they first appear, so by default ``classifier train`` holds out the last one named.

What is not cut is counted, per reason, never silently dropped: no camera info yet, no truth
for the frame, no tracked body, several bodies, a hand the tracker is not confident of, a hand
out of range, too few points. A bad file (not MCAP, missing topics, corrupt) is refused by
:func:`handover.shared.feed.open_feed` with its name and the reason, before anything is written.

Output: the synthetic dataset's format exactly (``handover.world.dataset``: the same shards,
written by the same writer, and a ``manifest.json`` with the same format name, version and
columns), so ``classifier train --data`` and ``classifier eval --data`` take it unchanged. Per
crop, ``distance`` is the camera to the true palm centre when the truth gives one, else to the
tracked hand; ``tracker_error`` is NaN without truth. The manifest also lists the feeds, with
each one's crops and skipped hands.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handover.shared.body import HAND_JOINTS
from handover.shared.feed import TRUTH_TOPIC, FeedReader, open_feed
from handover.shared.geometry import pose_matrix
from handover.services.classifier.core import cut_hands
from handover.shared.handcrop import CROP_RADIUS, N_POINTS
from handover.shared.messages import BodyFrame
from handover.shared.settings import Settings
from handover.shared.taxonomy import GRASP_CLASSES, HOLDING_CLASSES
from handover.world.dataset import COLUMNS, SHARD_SIZE, _write_shard, manifest_head
from handover.world.hand import SIDES  # the format's side index: 0 left, 1 right

SKIP_REASONS = ("no_camera_info", "no_truth", "no_body", "several_bodies", "low_confidence", "out_of_range", "too_few_points")
"""Why a hand was not cut, in the order the checks run; the last three are the classifier's own
``GraspEstimate.status`` names for the same cases."""


class FeedDatasetError(ValueError):
    """A feed that cannot be made into labelled crops, or arguments that do not say how: names the
    file (when there is one) and why, in one line."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if path is not None else problem)


@dataclass(frozen=True)
class FeedSource:
    """One recording to cut, with what the caller says about it (None: read it from the file)."""

    path: Path
    label: str | None = None
    """The grasp shown throughout the recording (the paper's protocol), else the truth's."""
    side: str | None = None
    """The hand that shows it, else the truth's hands, else the recorder's metadata."""
    subject: str | None = None
    """Who shows it, else the truth's subject, else the file's name."""


def _per_file(values: Sequence[str], n: int, option: str) -> list[str | None]:
    """One value per file: none given, one for every file, or one per file in order."""
    values = list(values or [])
    if not values:
        return [None] * n
    if len(values) == 1:
        return values * n
    if len(values) == n:
        return values
    raise FeedDatasetError(None, f"{len(values)} {option} values for {n} feeds: give one for every feed, or one per feed in order")


def parse_sources(feeds: Sequence[str], labels: Sequence[str] = (), sides: Sequence[str] = (), subjects: Sequence[str] = ()) -> list[FeedSource]:
    """The feeds as the CLI gives them: ``FILE`` or ``FILE=CLASS``, with ``--label``, ``--side``
    and ``--subject`` each given never, once (for every feed) or once per feed in order.

    ``FILE=CLASS`` splits at the last ``=`` only when what follows is a class, so a path holding
    ``=`` still reads. A single ``--label`` covers the feeds without a ``=CLASS`` of their own; a
    feed labelled both ways by a per-feed ``--label`` list is refused (which one did you mean?).
    Raises :class:`FeedDatasetError` naming the problem."""
    if not feeds:
        raise FeedDatasetError(None, "no feeds given")
    paths, inline = [], []
    for arg in feeds:
        path, sep, cls = str(arg).rpartition("=")
        if sep and cls in GRASP_CLASSES:
            paths.append(Path(path))
            inline.append(cls)
        elif sep and not Path(arg).exists():
            raise FeedDatasetError(path, f"unknown class {cls!r} after '='; expected one of {', '.join(GRASP_CLASSES)}")
        else:
            paths.append(Path(arg))
            inline.append(None)
    given = _per_file(labels, len(paths), "--label")
    out = []
    for path, a, b, side, subj in zip(paths, inline, given, _per_file(sides, len(paths), "--side"), _per_file(subjects, len(paths), "--subject")):
        if a is not None and b is not None and len(labels) > 1:
            raise FeedDatasetError(path, f"labelled twice ({a} after '=', {b} from --label): give one")
        label = a if a is not None else b
        if label is not None and label not in GRASP_CLASSES:
            raise FeedDatasetError(path, f"unknown class {label!r}; expected one of {', '.join(GRASP_CLASSES)}")
        if side is not None and side not in SIDES:
            raise FeedDatasetError(path, f"side {side!r}: expected left or right")
        out.append(FeedSource(path, label, side, subj or None))
    return out


def _label_source(src: FeedSource, reader: FeedReader) -> str:
    """Where the file's labels come from ("given" or "truth"), or a refusal naming the file."""
    if src.label is not None:
        return "given"
    if reader.has_truth:
        return "truth"
    raise FeedDatasetError(src.path, f"no label: the recording has no {TRUTH_TOPIC} topic; say which grasp it shows with --label CLASS or FILE=CLASS")


def _fixed_side(src: FeedSource, reader: FeedReader) -> str | None:
    """The side to cut in every frame, or None when the truth's hands say it frame by frame.
    Refuses a file whose grasp hand nothing names."""
    if src.side is not None:
        return src.side
    if reader.has_truth:
        return None
    side = reader.summary.metadata.get("side")
    if side in SIDES:
        return side
    raise FeedDatasetError(src.path, "which hand shows the grasp? the recording has no truth and no side in its metadata; give --side left|right")


def _nearest_body(body: BodyFrame, side: str, target_cam: np.ndarray | None):
    """The body that showed the grasp: with a true hand position, the body whose ``side`` hand
    is nearest it; without, the only body (None when there are several)."""
    if target_cam is None:
        return body.bodies[0] if len(body.bodies) == 1 else None
    j = HAND_JOINTS[side][1]
    return min(body.bodies, key=lambda b: float(np.linalg.norm(b.positions[j] - target_cam)))


def _cut_feed(src: FeedSource, reader: FeedReader, how: str, side: str | None, subject_of: Callable[[str], int],
              n_points: int, seed: int, min_confidence: int, emit: Callable[[dict], None], tick: Callable[[], None]) -> dict:
    """Cut every labelled hand of one opened feed (see the module docstring); ``emit`` gets each
    sample, ``tick`` each frame. Returns the file's figures."""
    skipped = {r: 0 for r in SKIP_REASONS}
    counts = {c: 0 for c in GRASP_CLASSES}
    disagree = 0
    names: list[str] = []
    for f in reader.frames():
        tick()
        truth = f.truth
        if how == "truth" or side is None:
            if truth is None or not truth.hands:
                skipped["no_truth"] += 1
                continue
            hands = [(h.side, h.label if src.label is None else src.label, h) for h in truth.hands if side is None or h.side == side]
            if not hands:
                skipped["no_truth"] += 1
                continue
        else:
            th = next((h for h in truth.hands if h.side == side), None) if truth is not None else None
            hands = [(side, src.label, th)]
        if f.info is None:
            skipped["no_camera_info"] += len(hands)
            continue
        T = pose_matrix(f.info.base_from_camera)
        R, t = T[:3, :3], T[:3, 3]
        cuts = None  # the classifier's own cut of every hand in the frame, made once, when a hand needs it
        name = src.subject or (truth.subject if truth is not None and truth.subject else None) or src.path.stem
        for hand_side, label, th in hands:
            if f.body is None or not f.body.bodies:
                skipped["no_body"] += 1
                continue
            true_cam = None if th is None else R.T @ (np.asarray(th.hand_position, dtype=np.float64) - t)
            body = _nearest_body(f.body, hand_side, true_cam)
            if body is None:
                skipped["several_bodies"] += 1
                continue
            if cuts is None:
                cuts = cut_hands(f.depth, f.body, f.info, seed, min_confidence, CROP_RADIUS, n_points)
            cut = next(c for c in cuts if c.body is body and c.side == hand_side)
            if not cut.ok:
                skipped[cut.status] += 1
                continue
            crop, hc = cut.crop, body.positions[HAND_JOINTS[hand_side][1]].astype(np.float64)
            if th is not None and th.label != label:
                disagree += 1
            if name not in names:
                names.append(name)
            counts[label] += 1
            emit({
                "points": crop.sample,
                "label": GRASP_CLASSES.index(label),
                "subject": subject_of(name),
                "side": SIDES.index(hand_side),
                "holding": label in HOLDING_CLASSES,
                "distance": float(np.linalg.norm(true_cam if true_cam is not None else hc)),
                "n_valid": crop.n_valid,
                "tracker_error": float(np.linalg.norm(hc - true_cam)) if true_cam is not None else math.nan,
                "hand": hc.astype(np.float32),
                "R_base_camera": R.astype(np.float32),
            })
    return {
        "file": str(src.path),
        "frames": reader.frame_count,
        "crops": sum(counts.values()),
        "skipped": sum(skipped.values()),
        "skipped_by_reason": {k: v for k, v in skipped.items() if v},
        "labels": "given" if how == "given" else "truth",
        "counts": {k: v for k, v in counts.items() if v},
        "side": side or "truth",
        "subjects": names,
        "given_label_disagrees_with_truth": disagree,
        "depth_mode": reader.depth_mode,
    }


def dataset_from_feeds(
    sources: Sequence[FeedSource],
    out_dir,
    n_points: int = N_POINTS,
    seed: int | None = None,
    min_confidence: int | None = None,
    shard_size: int = SHARD_SIZE,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Cut labelled crops from ``sources`` into ``out_dir`` (shards + manifest.json in the
    format of :mod:`handover.world.dataset`). Every feed is opened, verified and checked for a
    label and a hand before anything is written: a bad one raises
    :class:`~handover.shared.feed.FeedError` or :class:`FeedDatasetError`, naming the file.

    ``seed`` and ``min_confidence`` default to the classifier's settings (``HANDOVER_CLASSIFIER__SEED``
    and ``__MIN_CONFIDENCE``, as the service reads them, so the crops are the service's); ``progress(done, total)`` is called per frame. Returns the summary: samples,
    shards, skipped (total and by reason), counts per class, subjects and per-feed figures."""
    if n_points <= 0 or shard_size <= 0:
        raise ValueError(f"n_points ({n_points}) and shard_size ({shard_size}) must be positive")
    defaults = Settings().classifier  # HANDOVER_CLASSIFIER__*, as the service reads them
    seed = defaults.seed if seed is None else int(seed)
    min_confidence = defaults.min_confidence if min_confidence is None else int(min_confidence)
    sources = list(sources)
    if not sources:
        raise FeedDatasetError(None, "no feeds given")
    t0 = time.perf_counter()
    readers: list[FeedReader] = []
    try:
        plans = []
        for src in sources:
            reader = open_feed(src.path)
            readers.append(reader)
            plans.append((src, reader, _label_source(src, reader), _fixed_side(src, reader)))
        total = sum(r.frame_count for r in readers)
        out = Path(out_dir)  # made at the first shard: a refusal leaves nothing behind
        subjects: list[str] = []
        shards, rows, buf = [], [], []
        done = 0

        def subject_of(name: str) -> int:
            if name not in subjects:
                subjects.append(name)
            return subjects.index(name)

        def flush() -> None:
            out.mkdir(parents=True, exist_ok=True)
            info = _write_shard(out, len(shards), buf)
            for i, r in enumerate(buf):
                rows.append([info["file"], i, int(r["subject"]), SIDES[r["side"]], GRASP_CLASSES[r["label"]], round(r["distance"], 4), int(r["n_valid"])])
            shards.append(info)
            buf.clear()

        def emit(sample: dict) -> None:
            buf.append(sample)
            if len(buf) >= shard_size:
                flush()

        def tick() -> None:
            nonlocal done
            done += 1
            if progress:
                progress(done, total)

        feeds = [_cut_feed(src, reader, how, side, subject_of, n_points, seed, min_confidence, emit, tick) for src, reader, how, side in plans]
    finally:
        for r in readers:
            r.close()
    samples = sum(f["crops"] for f in feeds)
    skipped = {k: sum(f["skipped_by_reason"].get(k, 0) for f in feeds) for k in SKIP_REASONS}
    if samples == 0:
        raise FeedDatasetError(None, f"no crops: every labelled hand was skipped ({', '.join(f'{k} {v}' for k, v in skipped.items() if v) or 'no frames'})")
    if buf:
        flush()
    counts = {c: sum(f["counts"].get(c, 0) for f in feeds) for c in GRASP_CLASSES}
    modes = sorted({f["depth_mode"] for f in feeds})
    manifest = {
        **manifest_head(n_points, ",".join(modes), seed),
        "min_confidence": min_confidence,
        "source": "feeds",
        "feeds": feeds,
        "subjects": [{"index": i, "name": name} for i, name in enumerate(subjects)],
        "samples_total": samples,
        "counts": counts,
        "skipped": skipped,
        "shards": shards,
        "columns": list(COLUMNS),
        "rows": rows,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    seconds = time.perf_counter() - t0
    return {
        "out_dir": str(out), "samples": samples, "shards": len(shards), "seconds": seconds,
        "skipped": sum(skipped.values()), "skipped_by_reason": {k: v for k, v in skipped.items() if v},
        "counts": counts, "subjects": subjects, "feeds": feeds,
    }
