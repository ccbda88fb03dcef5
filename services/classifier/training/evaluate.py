"""Scoring the classifier: accuracy, per-class accuracy, confusion, and object detection rate.

The detection rate is the paper's Fig. 6b question, "is there an object in the hand": for a
holding class, the share of crops classified as any holding class; for an empty-hand class,
the share classified as empty. The confusion matrix is Fig. 6a (rows: truth, columns: predicted,
normalised per row).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handover.shared.taxonomy import GRASP_CLASSES, HOLDING_CLASSES

_HOLDING = np.array([c in HOLDING_CLASSES for c in GRASP_CLASSES])
STEADY_SPEED = 0.05
"""m/s: slower than this, the hand counts as steady (sway is ~2 cm/s, presenting ~0.5 m/s)."""
OVER_TABLE_Z = 0.05
"""m above the table top (panda_link0 z = 0)."""


def score(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Metrics for predicted and true class indices."""
    pred, truth = np.asarray(pred), np.asarray(truth)
    if pred.shape != truth.shape or pred.ndim != 1:
        raise ValueError(f"pred {pred.shape} and truth {truth.shape} must be equal 1-D arrays")
    k = len(GRASP_CLASSES)
    conf = np.zeros((k, k), np.int64)
    np.add.at(conf, (truth, pred), 1)
    per_class, detection, counts = {}, {}, {}
    for i, c in enumerate(GRASP_CLASSES):
        sel = truth == i
        counts[c] = int(sel.sum())
        per_class[c] = float((pred[sel] == i).mean()) if sel.any() else None
        detection[c] = float((_HOLDING[pred[sel]] == _HOLDING[i]).mean()) if sel.any() else None
    return {
        "n": int(len(truth)),
        "accuracy": float((pred == truth).mean()) if len(truth) else None,
        "per_class": per_class,
        "detection_rate": detection,
        "counts": counts,
        "confusion": conf.tolist(),
        "classes": list(GRASP_CLASSES),
    }


def plot_confusion(result: dict, path: Path, title: str = "grasp classification, unseen subjects") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conf = np.asarray(result["confusion"], dtype=float)
    norm = conf / np.maximum(conf.sum(axis=1, keepdims=True), 1)
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.3, 1]})
    im = a.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    k = len(GRASP_CLASSES)
    a.set_xticks(range(k), GRASP_CLASSES, rotation=40, ha="right")
    a.set_yticks(range(k), GRASP_CLASSES)
    for i in range(k):
        for j in range(k):
            if conf[i, j]:
                a.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black", fontsize=8)
    a.set_xlabel("predicted"), a.set_ylabel("true")
    a.set_title(f"{title}\naccuracy {result['accuracy']:.3f} (n={result['n']})")
    fig.colorbar(im, ax=a, fraction=0.046)
    det = [result["detection_rate"][c] or 0 for c in GRASP_CLASSES]
    b.barh(range(k), det, color=["tab:green" if h else "tab:gray" for h in _HOLDING])
    b.set_yticks(range(k), GRASP_CLASSES), b.invert_yaxis(), b.set_xlim(0, 1)
    for i, v in enumerate(det):
        b.text(min(v, 0.9), i, f"{v:.3f}", va="center", ha="right" if v > 0.15 else "left", fontsize=8)
    b.set_title("object detection rate (is there an object in the hand?)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


ECE_BINS = 15
"""Equal-width confidence bins of the expected calibration error (Guo et al., ICML 2017, use 15)."""


def calibration(probs: np.ndarray, truth: np.ndarray, bins: int = ECE_BINS) -> dict:
    """The expected calibration error of class probabilities ``probs`` (N, classes) against the
    true class indices: the top probability's bins (equal width over (0, 1]), each bin's
    |accuracy - mean confidence| weighted by its share of the crops. Why it matters: the
    executive's gate reads the top probability and the entropy as if they were calibrated (a
    0.9 that is right 90 % of the time); an ECE of 0.03 means they are, to 3 points. Also the
    per-bin figures (count, confidence, accuracy) for a reliability diagram."""
    probs, truth = np.asarray(probs, dtype=np.float64), np.asarray(truth)
    if probs.ndim != 2 or len(probs) != len(truth):
        raise ValueError(f"probs {probs.shape} must be (N, classes) for {len(truth)} true labels")
    if len(truth) == 0:
        return {"ece": None, "bins": []}
    conf, right = probs.max(axis=1), probs.argmax(axis=1) == truth
    which = np.clip(np.ceil(conf * bins).astype(int) - 1, 0, bins - 1)
    ece, table = 0.0, []
    for b in range(bins):
        sel = which == b
        if not sel.any():
            continue
        c, a = float(conf[sel].mean()), float(right[sel].mean())
        ece += sel.mean() * abs(a - c)
        table.append({"upper": (b + 1) / bins, "n": int(sel.sum()), "confidence": c, "accuracy": a})
    return {"ece": float(ece), "bins": table}


def confidence_spread(probs: np.ndarray) -> dict:
    """The figures the entropy gate is set on: entropy (nats) at p50 / p90 / p99 / max, and the
    top probability at p1 / p50. The gate's descriptions (shared/settings.py) cite the p99 entropy
    and the p1 top probability of in-taxonomy crops."""
    from handover.services.classifier.model import entropy

    probs = np.asarray(probs, dtype=np.float64)
    if len(probs) == 0:
        return {"n": 0}
    h, top = entropy(probs), probs.max(axis=1)
    return {"n": len(probs),
            "entropy_p50": float(np.percentile(h, 50)), "entropy_p90": float(np.percentile(h, 90)),
            "entropy_p99": float(np.percentile(h, 99)), "entropy_max": float(h.max()),
            "top_p1": float(np.percentile(top, 1)), "top_p50": float(np.percentile(top, 50))}


def predict_clouds(model, points: np.ndarray, R_base_camera: np.ndarray, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """The network's logits (before the card's temperature: what the ONNX file computes, checked
    against torch, and what a temperature is fitted on) and predicted classes of dataset crops
    (hand-centred camera-frame points). Probabilities: ``model.probabilities(logits)``."""
    from handover.services.classifier.features import gravity_aligned, network_inputs

    logits = []
    for s in range(0, len(points), batch):
        xyz = np.stack([gravity_aligned(p, R) for p, R in zip(points[s : s + batch], R_base_camera[s : s + batch])])
        logits.append(model.network_logits(network_inputs(xyz)))
    out = np.concatenate(logits) if logits else np.zeros((0, len(GRASP_CLASSES)), np.float32)
    return out, out.argmax(axis=1)


def evaluate_dataset(model, data_dir: Path) -> dict:
    """Score the model on every crop of a dataset (make it from subjects it never saw)."""
    from handover.world.dataset import load_dataset

    manifest, arrays = load_dataset(data_dir)
    logits, pred = predict_clouds(model, arrays["points"], arrays["R_base_camera"])
    result = score(pred, arrays["label"].astype(np.int64))
    probs = model.probabilities(logits)  # the card's temperature, as the service core applies it
    result["calibration"] = calibration(probs, arrays["label"].astype(np.int64))
    result["calibration"]["temperature"] = model.temperature
    result["confidence"] = confidence_spread(probs)
    result["source"] = {"data": str(data_dir), "subjects": sorted(int(s) for s in np.unique(arrays["subject"])), "seed": manifest.get("seed")}
    return result


def evaluate_feed(model, feed_path: Path) -> dict:
    """Run the service's own core over a labelled feed and score it against /handover/truth.

    Frames are grouped by stamp (depth, body and truth of one frame share it). A hand counts
    when the truth names it; hands the core could not classify are reported, not scored. As in
    the paper, a recording is labelled with its grasp throughout, including the hand's travel
    from the side; ``steady`` scores the frames where the true hand is still (under
    STEADY_SPEED) and over the table: the frames the executive acts on.
    """
    from handover.services.classifier.core import Classifier
    from handover.shared.feed import open_feed

    core = Classifier(model)
    preds, truths, steady, probs = [], [], [], []
    statuses: dict[str, int] = {}
    last_pos: dict[str, tuple[int, np.ndarray]] = {}
    with open_feed(feed_path) as reader:
        for f in reader.frames():
            if f.truth is None or f.info is None:
                continue
            body_id = f.body.bodies[0].body_id if f.body and f.body.bodies else 0
            by_side = {e.side: e for e in core.classify(f.depth, f.body, f.info) if e.body_id == body_id}
            for hand in f.truth.hands:
                est = by_side.get(hand.side)
                status = est.status if est else "no_hand"
                statuses[status] = statuses.get(status, 0) + 1
                pos = np.asarray(hand.hand_position)
                prev = last_pos.get(hand.side)
                last_pos[hand.side] = (f.stamp_ns, pos)
                if est is not None and est.status == "ok":
                    preds.append(GRASP_CLASSES.index(est.label))
                    truths.append(GRASP_CLASSES.index(hand.label))
                    probs.append(est.probabilities)
                    speed = None if prev is None else np.linalg.norm(pos - prev[1]) / max((f.stamp_ns - prev[0]) / 1e9, 1e-6)
                    steady.append(speed is not None and speed < STEADY_SPEED and pos[2] > OVER_TABLE_Z)
    preds, truths, steady = np.asarray(preds, np.int64), np.asarray(truths, np.int64), np.asarray(steady, bool)
    result = score(preds, truths)
    probs = np.asarray(probs, dtype=np.float64).reshape(len(truths), -1)  # the core's, at the card's temperature
    result["calibration"] = calibration(probs, truths)
    result["calibration"]["temperature"] = model.temperature
    result["confidence"] = confidence_spread(probs)
    result["source"] = {"feed": str(feed_path)}
    result["hand_status"] = statuses
    result["steady"] = score(preds[steady], truths[steady]) if steady.any() else None
    return result


def block_errors(est, T_true: np.ndarray, size_true: np.ndarray) -> dict | None:
    """Position error (m) and per-side size error (m) of an estimate's measured block against the
    truth; the sizes are compared sorted (a box's axes have no order), None when not measured."""
    if est is None or est.object_pose is None:
        return None
    from handover.shared.geometry import pose_matrix

    T = pose_matrix(est.object_pose)
    return {"position": float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
            "size": np.abs(np.sort(est.object_size) - np.sort(size_true)).tolist(),
            "sigma": float(est.object_sigma_m)}


def _percentiles(x) -> dict:
    x = np.asarray(x, dtype=float)
    return {"p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90))} if len(x) else {"p50": None, "p90": None}


def classify_scene(core, sc, rng: np.random.Generator, side: str = "right"):
    """The service core's estimate of ``side``'s hand in a world scene: tracked as the body
    tracker would, rendered (with sensor noise) around the tracked hand only, as the dataset
    does; None when the crop box misses the image."""
    from handover.shared.body import HAND_JOINTS
    from handover.shared.geometry import matrix_pose
    from handover.shared.handcrop import CROP_RADIUS, crop_box
    from handover.shared.messages import CameraInfo, DepthFrame
    from handover.world.camera import render_depth, sensor_noise_for_crop
    from handover.world.tracker import BodyTracker, body_frame, track_scene

    mode, intr = sc.mode, sc.intrinsics
    tracked = track_scene(sc, BodyTracker(rng, stationary=True))
    hc = tracked.positions[HAND_JOINTS[side][1]].astype(np.float64)
    box = crop_box(hc, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, CROP_RADIUS)
    if box is None:
        return None
    u0, v0, u1, v1 = box
    roi = (max(0, u0 - 2), max(0, v0 - 2), min(intr.width, u1 + 2), min(intr.height, v1 + 2))
    ideal = render_depth(sc.camera_prims(), intr, roi, coarse_beyond=float(hc[2]) + CROP_RADIUS + 0.05)
    depth = np.zeros((intr.height, intr.width), np.uint16)
    depth[roi[1]:roi[3], roi[0]:roi[2]] = sensor_noise_for_crop(
        ideal, intr, mode, rng, roi, (float(hc[2]) - CROP_RADIUS, float(hc[2]) + CROP_RADIUS))
    info = CameraInfo(stamp_ns=0, width=intr.width, height=intr.height, fx=intr.fx, fy=intr.fy, cx=intr.cx,
                      cy=intr.cy, depth_mode=mode.name, base_from_camera=matrix_pose(sc.T_base_camera))
    core._filters.clear()  # independent scenes: no smoothing across them
    return {e.side: e for e in core.classify(DepthFrame(stamp_ns=0, depth=depth), body_frame(tracked, 0), info)}.get(side)


def evaluate_block(model, first_subject: int = 10, subjects: int = 4, per_class: int = 4, seed: int = 0,
                   depth_mode: str = "NFOV_UNBINNED") -> dict:
    """The measured block against the truth on unseen subjects: for each holding class, fresh
    scenes of ``subjects`` subjects from ``first_subject`` on (the shipped model trained on the
    first ten), rendered around the tracked hand, run through the service's own core. Reports
    the position error (cm) and size error (mm, per side) at p50 and p90, the share of crops
    measured, the same position error of the nominal place (the fallback) for comparison, and
    that of the place the tasker uses (measured when its sigma is within TaskerSettings'
    ``block_sigma_max_m``, else nominal). ``depth_mode``: the Kinect mode the crops are rendered
    in (the dataset's NFOV unbinned; the closed-loop bench's camera runs WFOV_2X2BINNED, with a
    quarter of the pixels per degree, so fewer points per face)."""
    from handover.services.classifier.core import Classifier
    from handover.shared.geometry import pose_matrix
    from handover.shared.settings import TaskerSettings
    from handover.shared.taxonomy import CANONICAL_FRAMES, _mirror
    from handover.world.camera import depth_mode as mode_named
    from handover.world.dataset import _hand
    from handover.world.poses import sample_pose
    from handover.world.scene import sample_scene

    max_sigma = TaskerSettings().block_sigma_max_m
    core = Classifier(model)
    mode = mode_named(depth_mode)
    rows = []
    for subj in range(first_subject, first_subject + subjects):
        hand = _hand(seed, subj)
        for label in HOLDING_CLASSES:
            rng = np.random.default_rng([seed, subj, GRASP_CLASSES.index(label), 0xB10C])
            for _ in range(per_class):
                pose = sample_pose(label, hand, "right", rng)
                sc = sample_scene(rng, hand.subject, hand, pose, mode)
                T_true = sc.object_pose("right")
                est = classify_scene(core, sc, rng)
                if est is None or T_true is None:
                    continue
                size_true = 2.0 * np.asarray(sc.hands["right"].pose.block.half, dtype=float)
                err = block_errors(est, T_true, size_true)
                nominal = None
                if est is not None and est.status == "ok" and est.hand_pose is not None:
                    T_w = pose_matrix(est.hand_pose)  # the nominal place of the true class on the tracked wrist
                    p_nom = T_w[:3, 3] + T_w[:3, :3] @ _mirror(CANONICAL_FRAMES[label].nominal_center, "right")
                    nominal = float(np.linalg.norm(p_nom - T_true[:3, 3]))
                used = err["position"] if err is not None and err["sigma"] <= max_sigma else nominal
                rows.append({"label": label, "subject": subj, "err": err, "nominal": nominal, "used": used,
                             "classified": est.label if est is not None else None})
    measured = [r for r in rows if r["err"] is not None]
    out = {"n": len(rows), "measured": len(measured), "first_subject": first_subject, "subjects": subjects, "seed": seed,
           "depth_mode": mode.name,
           "position_cm": _percentiles([100 * r["err"]["position"] for r in measured]),
           "size_mm": _percentiles([1000 * v for r in measured for v in r["err"]["size"]]),
           "sigma_cm": _percentiles([100 * r["err"]["sigma"] for r in measured]),
           "nominal_position_cm": _percentiles([100 * r["nominal"] for r in rows if r["nominal"] is not None]),
           "used_position_cm": _percentiles([100 * r["used"] for r in rows if r["used"] is not None]),
           "used_sigma_max_m": max_sigma,
           "per_class": {}}
    for label in HOLDING_CLASSES:
        m = [r for r in measured if r["label"] == label]
        out["per_class"][label] = {"n": sum(r["label"] == label for r in rows), "measured": len(m),
                                   "position_cm": _percentiles([100 * r["err"]["position"] for r in m]),
                                   "size_mm": _percentiles([1000 * v for r in m for v in r["err"]["size"]])}
    return out
