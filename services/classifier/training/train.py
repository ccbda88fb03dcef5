"""``handover classifier train``: PointNet++ on simulated hand crops, validated on unseen subjects.

Split. As in the paper, validation uses subjects the network never saw in training: by default
the highest-numbered subject of the dataset is held out (``val_subjects`` overrides). Final
figures come from ``handover classifier eval`` on a dataset of further subjects.

Augmentation that matches the sensor and the tracker: random yaw about gravity (the person can
face the camera from anywhere across the table), a few degrees of tilt (camera extrinsics
error), +-10 % scale (hand sizes), 1.5 mm jitter (depth noise after resampling). Crop-centre
error and depth dropout are already in the data: each crop was cut around the simulated
tracker's hand with the simulated Kinect's noise. Rotations and scaling keep every distance
ratio, so farthest point sampling and the neighbours are computed once per sample and reused.

Outputs in ``out``: ``best.pt`` (highest validation accuracy) and ``last.pt``, ``history.json``
and ``curves.png`` (loss and accuracy per epoch).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handover.services.classifier.features import gravity_aligned, network_inputs
from handover.shared.taxonomy import GRASP_CLASSES

YAW_RANGE = math.pi
TILT_DEG = 6.0
SCALE_RANGE = (0.9, 1.1)
JITTER_M = 0.0015


def _inputs_chunk(xyz: np.ndarray) -> list[np.ndarray]:
    return network_inputs(xyz)


def prepare(points: np.ndarray, R_base_camera: np.ndarray, workers: int = 2, progress: Callable | None = None) -> list[np.ndarray]:
    """Normalised clouds and their sampling indices for a whole dataset (parallel)."""
    xyz = np.stack([gravity_aligned(p, R) for p, R in zip(points, R_base_camera)])
    chunks = np.array_split(xyz, max(1, len(xyz) // 512))
    parts = []
    with mp.get_context("fork").Pool(workers) as pool:
        for part in pool.imap(_inputs_chunk, chunks):
            parts.append(part)
            if progress:
                progress(len(part[0]))
    return [np.concatenate([p[i] for p in parts]) for i in range(len(parts[0]))]


def _rotation(rng: np.random.Generator, n: int) -> np.ndarray:
    yaw = rng.uniform(-YAW_RANGE, YAW_RANGE, n)
    tilt = np.deg2rad(rng.uniform(0, TILT_DEG, n))
    axis_angle = rng.uniform(0, 2 * math.pi, n)
    out = np.empty((n, 3, 3), np.float32)
    for i in range(n):
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        ax = np.array([math.cos(axis_angle[i]), math.sin(axis_angle[i]), 0.0])
        K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
        Rt = np.eye(3) + math.sin(tilt[i]) * K + (1 - math.cos(tilt[i])) * K @ K
        out[i] = Rt @ Rz
    return out


def augment(xyz: np.ndarray, rng: np.random.Generator, radius: float) -> np.ndarray:
    """Rotate, scale and jitter a batch of normalised clouds (B, N, 3)."""
    R = _rotation(rng, len(xyz))
    scale = rng.uniform(*SCALE_RANGE, (len(xyz), 1, 1)).astype(np.float32)
    out = np.einsum("bij,bnj->bni", R, xyz) * scale
    out += rng.normal(0, JITTER_M / radius, out.shape).astype(np.float32)
    return out.astype(np.float32)


class SplitError(ValueError):
    """The dataset cannot be split into training and held-out subjects (the CLI says why in one line)."""


def split_by_subject(subjects: np.ndarray, val_subjects: list[int] | None) -> tuple[np.ndarray, np.ndarray, list[int]]:
    ids = sorted(int(s) for s in np.unique(subjects))
    if len(ids) < 2:
        raise SplitError(f"need at least 2 subjects to hold one out, the dataset has {ids}")
    val = val_subjects if val_subjects else [ids[-1]]
    missing = set(val) - set(ids)
    if missing:
        raise SplitError(f"validation subjects {sorted(missing)} are not in the dataset (it has {ids})")
    is_val = np.isin(subjects, val)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val), val


def data_parameters(manifest: dict) -> dict:
    """What made the dataset, for the model card."""
    keys = ("format", "version", "seed", "per_class", "views_per_take", "n_points", "crop_radius", "depth_mode", "samples_total")
    out = {k: manifest[k] for k in keys if k in manifest}
    out["subjects"] = [s.get("index") for s in manifest.get("subjects", [])]
    return out


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(ep, [h["train_loss"] for h in history], label="train")
    a.plot(ep, [h["val_loss"] for h in history], label="val (unseen subject)")
    a.set_xlabel("epoch"), a.set_ylabel("cross-entropy"), a.legend(), a.grid(alpha=0.3)
    b.plot(ep, [h["train_acc"] for h in history], label="train")
    b.plot(ep, [h["val_acc"] for h in history], label="val (unseen subject)")
    b.set_xlabel("epoch"), b.set_ylabel("accuracy"), b.set_ylim(0, 1), b.legend(), b.grid(alpha=0.3)
    fig.suptitle("grasp classifier learning curves")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def train(
    data_dir: Path,
    out: Path,
    epochs: int = 12,
    batch_size: int = 32,
    lr: float = 2e-3,
    seed: int = 0,
    val_subjects: list[int] | None = None,
    threads: int = 2,
    limit: int | None = None,
    log: Callable[[str], None] = print,
    progress: bool = True,
) -> dict:
    """Train and return the summary (also in ``out/history.json``)."""
    import torch
    from torch import nn
    from tqdm import tqdm

    from handover.services.classifier.arch import CROP_RADIUS_M
    from handover.services.classifier.training.model import PointNet2
    from handover.world.dataset import load_dataset

    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    manifest, arrays = load_dataset(data_dir)
    n = len(arrays["label"]) if limit is None else min(limit, len(arrays["label"]))
    pick = np.arange(len(arrays["label"])) if limit is None else rng.permutation(len(arrays["label"]))[:n]
    labels = arrays["label"][pick].astype(np.int64)
    subjects = arrays["subject"][pick]
    train_idx, val_idx, val_ids = split_by_subject(subjects, val_subjects)
    log(f"{n} crops: {len(train_idx)} train, {len(val_idx)} validation (held-out subjects {val_ids})")

    bar = tqdm(total=n, desc="sampling + grouping", unit="crop", disable=not progress)
    inputs = prepare(arrays["points"][pick], arrays["R_base_camera"][pick], threads, bar.update)
    bar.close()

    model = PointNet2()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * math.ceil(len(train_idx) / batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=0.05)
    history: list[dict] = []
    best = -1.0
    t_start = time.monotonic()

    def batch(idx: np.ndarray, aug: bool):
        xyz = inputs[0][idx]
        if aug:
            xyz = augment(xyz, rng, CROP_RADIUS_M)
        tensors = [torch.from_numpy(np.ascontiguousarray(xyz))] + [torch.from_numpy(a[idx]) for a in inputs[1:]]
        return tensors, torch.from_numpy(labels[idx])

    def evaluate(idx: np.ndarray) -> tuple[float, float, np.ndarray]:
        model.eval()
        losses, preds = [], []
        with torch.no_grad():
            for s in range(0, len(idx), 256):
                x, y = batch(idx[s : s + 256], aug=False)
                logits = model(*x)
                losses.append(loss_fn(logits, y).item() * len(y))
                preds.append(logits.argmax(1).numpy())
        pred = np.concatenate(preds)
        return sum(losses) / len(idx), float((pred == labels[idx]).mean()), pred

    for epoch in range(1, epochs + 1):
        model.train()
        order = rng.permutation(train_idx)
        total, correct, loss_sum = 0, 0, 0.0
        bar = tqdm(range(0, len(order) - batch_size + 1, batch_size), desc=f"epoch {epoch}/{epochs}", unit="batch", disable=not progress)
        for s in bar:
            x, y = batch(order[s : s + batch_size], aug=True)
            logits = model(*x)
            loss = loss_fn(logits, y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += len(y)
            correct += int((logits.argmax(1) == y).sum())
            loss_sum += loss.item() * len(y)
            bar.set_postfix(loss=f"{loss_sum / total:.3f}", acc=f"{correct / total:.3f}")
        val_loss, val_acc, pred = evaluate(val_idx)
        per_class = {c: float((pred[labels[val_idx] == i] == i).mean()) if (labels[val_idx] == i).any() else None for i, c in enumerate(GRASP_CLASSES)}
        history.append(
            {
                "epoch": epoch,
                "train_loss": loss_sum / total,
                "train_acc": correct / total,
                "val_loss": val_loss,
                "val_acc": val_acc,
                "val_per_class": per_class,
                "elapsed_s": time.monotonic() - t_start,
            }
        )
        state = {"model": model.state_dict(), "epoch": epoch, "val_acc": val_acc, "val_subjects": val_ids, "data": str(data_dir), "manifest_parameters": data_parameters(manifest)}
        torch.save(state, out / "last.pt")
        if val_acc > best:
            best = val_acc
            torch.save(state, out / "best.pt")
        log(f"epoch {epoch}: train loss {loss_sum / total:.3f} acc {correct / total:.3f} | val loss {val_loss:.3f} acc {val_acc:.3f} | {time.monotonic() - t_start:.0f} s")
        (out / "history.json").write_text(json.dumps({"history": history, "best_val_acc": best, "val_subjects": val_ids, "seed": seed}, indent=1))
        plot_curves(history, out / "curves.png")
    return {"best_val_acc": best, "epochs": epochs, "train": len(train_idx), "val": len(val_idx), "val_subjects": val_ids, "seconds": time.monotonic() - t_start, "out": str(out)}
