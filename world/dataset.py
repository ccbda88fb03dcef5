"""Labelled hand crops for the classifier, made the way the classifier makes them at run time.

Why this way. The classifier will see crops cut by ``handover.shared.handcrop.crop_hand`` around the
hand the *body tracker* reports, from a noisy depth frame. So each sample is: a scene (one
subject, one hand posed in one class, the other hand relaxed), the simulated Kinect's noisy
depth, the simulated tracker's hand position (jitter, occasional misplacement), and then the
very same ``crop_hand`` call, resampled to ``n_points``. Only the image box of the crop (plus
a 2-pixel border for the noise model's neighbourhood) is rendered.

Takes. As in the paper's recordings (a subject holds a grasp for 20-60 s and moves), a *take*
is one hand posture (one solved block placement) seen in ``views_per_take`` frames, each with
its own person placement, wrist pose over the table, camera pose, tracker error and noise.
Every take is seeded from (seed, subject, side, class, take), so the data does not depend on
how the work is split across processes.

Output: ``shard-NNNNN.npz`` files (written with fixed zip timestamps, so the same seed gives
the same bytes) holding

- ``points`` (K, N, 3) float32: crop points minus the tracked hand position, camera axes (m)
- ``label`` (K,) int8: index into ``handover.shared.taxonomy.GRASP_CLASSES``
- ``subject`` (K,) int16, ``side`` (K,) int8 (0 left, 1 right), ``holding`` (K,) bool
- ``distance`` (K,) float32: camera to the true palm centre (m)
- ``n_valid`` (K,) int32: valid crop points before resampling
- ``tracker_error`` (K,) float32: tracked minus true palm centre (m)
- ``hand`` (K, 3) float32: the tracked hand position the crop is centred on (camera frame)
- ``R_base_camera`` (K, 3, 3) float32: the camera's orientation in ``panda_link0`` (its
  extrinsics, which a real camera's CameraInfo carries too): the classifier rotates crops
  into the base's axes, so it sees "up" as gravity, whatever the camera's tilt

and ``manifest.json``: format, classes, parameters, subjects (their anthropometry), the shards
(file, count, sha256) and one row per sample (shard, index, subject, side, label, distance,
n_valid).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import tempfile
import time
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from handover.shared.handcrop import CROP_RADIUS, N_POINTS, crop_box, crop_hand
from handover.shared.taxonomy import GRASP_CLASSES, HOLDING_CLASSES
from handover.world.camera import NFOV_UNBINNED, depth_mode, render_depth, sensor_noise_for_crop
from handover.world.hand import SIDES, HandModel, subject
from handover.world.poses import sample_pose
from handover.world.scene import sample_scene
from handover.shared.body import Joint
from handover.world.tracker import BodyTracker, track_scene

FORMAT = "handover-hand-crops"
VERSION = 1
VIEWS_PER_TAKE = 8
SHARD_SIZE = 4096
COLUMNS = ("shard", "index", "subject", "side", "label", "distance", "n_valid")
_HAND = {"left": int(Joint.HAND_LEFT), "right": int(Joint.HAND_RIGHT)}


def _take_rng(seed: int, subj: int, side: str, label: str, take: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xDA7A, subj, SIDES.index(side), GRASP_CLASSES.index(label), take]))


_HANDS: dict[tuple[int, int], HandModel] = {}


def _hand(seed: int, index: int) -> HandModel:
    key = (seed, index)
    if key not in _HANDS:
        _HANDS[key] = HandModel(subject(seed, index))
    return _HANDS[key]


_FRAMES: dict[tuple[int, int], np.ndarray] = {}


def _frame(height: int, width: int) -> np.ndarray:
    """A zeroed full depth frame to paste a sample's region into, reused across samples (the
    caller zeroes its region again after the crop), since ``crop_hand`` takes whole frames."""
    key = (height, width)
    if key not in _FRAMES:
        _FRAMES[key] = np.zeros(key, np.uint16)
    return _FRAMES[key]


def make_sample(rng: np.random.Generator, hand: HandModel, pose, n_points: int = N_POINTS, mode=NFOV_UNBINNED, radius: float = CROP_RADIUS, attempts: int = 20) -> dict:
    """One labelled crop of ``pose``: a fresh scene, the tracked hand, the run-time crop.

    Only the crop's box (plus the noise model's 2-pixel neighbourhood) is rendered, with the
    primitives wholly beyond the crop's depth window on a coarse grid, and the sensor noise
    is simulated only where a pixel can read a depth inside that window
    (:func:`handover.world.camera.sensor_noise_for_crop`): ``crop_hand`` discards every other
    pixel, so the crop is what a full noisy frame would give."""
    intr = mode.intrinsics()
    for _ in range(attempts):
        scene = sample_scene(rng, hand.subject, hand, pose, mode)
        tracked = track_scene(scene, BodyTracker(rng, stationary=True))
        j = _HAND[pose.side]
        hc = tracked.positions[j].astype(np.float64)
        if tracked.confidence[j] == 0:
            continue
        box = crop_box(hc, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, radius)
        if box is None:
            continue
        u0, v0, u1, v1 = box
        roi = (max(0, u0 - 2), max(0, v0 - 2), min(intr.width, u1 + 2), min(intr.height, v1 + 2))
        ideal = render_depth(scene.camera_prims(), intr, roi, coarse_beyond=float(hc[2]) + radius + 0.05)
        sub = sensor_noise_for_crop(ideal, intr, mode, rng, roi, (float(hc[2]) - radius, float(hc[2]) + radius))
        depth = _frame(intr.height, intr.width)
        view = depth[roi[1] : roi[3], roi[0] : roi[2]]
        view[...] = sub
        crop = crop_hand(depth, intr.fx, intr.fy, intr.cx, intr.cy, hc, radius, n_points, rng)
        view[...] = 0
        if not crop.ok:
            continue
        true_hand = scene.joints_camera()[0][j]
        return {
            "points": crop.sample,
            "label": GRASP_CLASSES.index(pose.label),
            "side": SIDES.index(pose.side),
            "holding": pose.label in HOLDING_CLASSES,
            "distance": float(np.linalg.norm(true_hand)),
            "n_valid": crop.n_valid,
            "tracker_error": float(np.linalg.norm(hc - true_hand)),
            "hand": hc.astype(np.float32),
            "R_base_camera": scene.T_base_camera[:3, :3].astype(np.float32),
        }
    raise RuntimeError(f"no valid {pose.label} crop in {attempts} scenes")


def _run_take(task) -> list[dict]:
    seed, subj, side, label, take, views, n_points, mode_name = task
    rng = _take_rng(seed, subj, side, label, take)
    hand = _hand(seed, subj)
    pose = sample_pose(label, hand, side, rng)
    mode = depth_mode(mode_name)
    out = []
    for _ in range(views):
        s = make_sample(rng, hand, pose, n_points, mode)
        s["subject"] = subj
        out.append(s)
    return out


def _tasks(seed: int, subjects, per_class: int, n_points: int, views: int, mode_name: str):
    tasks = []
    for s in subjects:
        for side in SIDES:
            for label in GRASP_CLASSES:
                left = per_class
                take = 0
                while left > 0:
                    k = min(views, left)
                    tasks.append((seed, s, side, label, take, k, n_points, mode_name))
                    left -= k
                    take += 1
    return tasks


def _zip_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write an .npz with fixed timestamps (reproducible bytes); return its sha256."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, b.getvalue())
    data = buf.getvalue()
    path.write_bytes(data)
    return hashlib.sha256(data).hexdigest()


def _write_shard(out: Path, index: int, rows: list[dict]) -> dict:
    arrays = {
        "points": np.stack([r["points"] for r in rows]).astype(np.float32),
        "label": np.array([r["label"] for r in rows], np.int8),
        "subject": np.array([r["subject"] for r in rows], np.int16),
        "side": np.array([r["side"] for r in rows], np.int8),
        "holding": np.array([r["holding"] for r in rows], bool),
        "distance": np.array([r["distance"] for r in rows], np.float32),
        "n_valid": np.array([r["n_valid"] for r in rows], np.int32),
        "tracker_error": np.array([r["tracker_error"] for r in rows], np.float32),
        "hand": np.stack([r["hand"] for r in rows]).astype(np.float32),
        "R_base_camera": np.stack([r["R_base_camera"] for r in rows]).astype(np.float32),
    }
    name = f"shard-{index:05d}.npz"
    sha = _zip_npz(out / name, arrays)
    return {"file": name, "count": len(rows), "sha256": sha}


def manifest_head(n_points: int, depth_mode: str, seed) -> dict:
    """What every dataset's manifest.json begins with, generated or cut from recordings
    (services/classifier/training/feed_dataset.py): the format and its version, the classes in
    the classifier's order, the crop's size and radius, the depth mode and the seed."""
    return {"format": FORMAT, "version": VERSION, "classes": list(GRASP_CLASSES), "n_points": n_points,
            "crop_radius": CROP_RADIUS, "depth_mode": depth_mode, "seed": seed}


def make_dataset(
    out_dir,
    subjects: int | list[int] = 8,
    per_class: int = 100,
    seed: int = 0,
    n_points: int = N_POINTS,
    workers: int = 2,
    progress: bool = True,
    views_per_take: int = VIEWS_PER_TAKE,
    shard_size: int = SHARD_SIZE,
    mode: str = NFOV_UNBINNED.name,
) -> dict:
    """Write a dataset to ``out_dir``: ``per_class`` crops per subject, side and class.

    ``subjects`` is a count (subjects 0..N-1 of population ``seed``) or a list of subject
    indices (to make a held-out subject's split with the same seed). Returns a summary:
    samples, shards, seconds, samples_per_s, counts per class, out_dir."""
    subj_ids = list(range(subjects)) if isinstance(subjects, int) else [int(s) for s in subjects]
    if not subj_ids or min(subj_ids) < 0:
        raise ValueError(f"subjects must be a positive count or non-negative indices, got {subjects!r}")
    for name, v in (("per_class", per_class), ("n_points", n_points), ("workers", workers), ("views_per_take", views_per_take), ("shard_size", shard_size)):
        if int(v) <= 0:
            raise ValueError(f"{name} must be positive, got {v}")
    depth_mode(mode)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks = _tasks(seed, subj_ids, per_class, n_points, views_per_take, mode)
    total = sum(t[5] for t in tasks)
    t0 = time.perf_counter()
    shards, rows, buf = [], [], []
    counts = {c: 0 for c in GRASP_CLASSES}

    def flush():
        info = _write_shard(out, len(shards), buf)
        for i, r in enumerate(buf):
            rows.append([info["file"], i, int(r["subject"]), SIDES[r["side"]], GRASP_CLASSES[r["label"]], round(r["distance"], 4), int(r["n_valid"])])
        shards.append(info)
        buf.clear()

    from tqdm import tqdm

    bar = tqdm(total=total, disable=not progress, unit="sample", desc="hand crops")
    pool = None
    try:
        if workers > 1:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            pool = ctx.Pool(workers)
            results = pool.imap(_run_take, tasks, chunksize=1)
        else:
            results = map(_run_take, tasks)
        for samples in results:
            for s in samples:
                buf.append(s)
                counts[GRASP_CLASSES[s["label"]]] += 1
                if len(buf) >= shard_size:
                    flush()
            bar.update(len(samples))
        if buf:
            flush()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
    seconds = time.perf_counter() - t0
    manifest = {
        **manifest_head(n_points, mode, seed),
        "per_class": per_class,
        "views_per_take": views_per_take,
        "subjects": [asdict(subject(seed, s)) for s in subj_ids],
        "samples_total": total,
        "counts": counts,
        "shards": shards,
        "columns": list(COLUMNS),
        "rows": rows,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return {"out_dir": str(out), "samples": total, "shards": len(shards), "seconds": seconds, "samples_per_s": total / seconds if seconds > 0 else math.inf, "counts": counts, "workers": workers}


def load_dataset(out_dir) -> tuple[dict, dict[str, np.ndarray]]:
    """The manifest and all shards' arrays concatenated (checks the shards' sha256)."""
    out = Path(out_dir)
    manifest = json.loads((out / "manifest.json").read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{out / 'manifest.json'} is not a {FORMAT} manifest")
    parts: dict[str, list[np.ndarray]] = {}
    for sh in manifest["shards"]:
        data = (out / sh["file"]).read_bytes()
        if hashlib.sha256(data).hexdigest() != sh["sha256"]:
            raise ValueError(f"shard {sh['file']} does not match its sha256 in the manifest")
        with np.load(io.BytesIO(data)) as z:
            for k in z.files:
                parts.setdefault(k, []).append(z[k])
    return manifest, {k: np.concatenate(v) for k, v in parts.items()}


def benchmark(n: int = 3000, seed: int = 0, workers: int = 2, n_points: int = N_POINTS) -> dict:
    """Make about ``n`` samples (2 subjects) into a temporary directory on the real code path
    and report samples/s (wall clock, worker start-up and shard writing included)."""
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    groups = 2 * len(SIDES) * len(GRASP_CLASSES)
    per_class = max(1, math.ceil(n / groups))
    with tempfile.TemporaryDirectory() as tmp:
        s = make_dataset(tmp, subjects=2, per_class=per_class, seed=seed, n_points=n_points, workers=workers, progress=False)
    return {
        "samples": s["samples"],
        "seconds": round(s["seconds"], 3),
        "samples_per_s": round(s["samples_per_s"], 1),
        "workers": workers,
        "n_points": n_points,
        "cpu_count": os.cpu_count(),
    }
