"""The classifier core: depth frame + body frame + camera info -> one GraspEstimate per hand.

Pure: numpy, onnxruntime and typed messages; no Zenoh, no clock, no threads. For every tracked
hand it runs the run-time crop (handover.shared.handcrop, the same call the dataset made, through the
camera's lens distortion when CameraInfo carries one), rotates the
crop into the base's axes, samples and groups it, and classifies both hands of a body in one
batch. What it cannot classify it says, with the reason: no body (``no_hand``), a hand joint the
tracker does not see well enough (``low_confidence``), a hand outside the camera's range
(``out_of_range``) or too few valid depth pixels around it (``too_few_points``). Never a guess.

For a holding class the estimate carries the class's canonical grasp pose (handover.shared.taxonomy),
placed on the tracked wrist frame, and the block measured from the crop's points (an oriented
box with its uncertainty, and the hand's points around it, handover.services.classifier.block;
``measure_block``), or no block fields when the crop does not show one well enough. The hand position is low-pass filtered per (body, side), so
the executive's "stable" predicate sees the hand, not the tracker's jitter.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from handover.services.classifier.block import fit_block, hand_points
from handover.services.classifier.features import gravity_aligned, network_inputs
from handover.services.classifier.model import GraspModel, entropy, softmax
from handover.shared.body import HAND_JOINTS, wrist_frame
from handover.shared.geometry import matrix_pose, pose_matrix
from handover.shared.handcrop import HandCrop, crop_hand, lens_coefficients
from handover.shared.messages import Body, BodyFrame, CameraInfo, DepthFrame, GraspEstimate
from handover.shared.seeding import derived_rng
from handover.shared.settings import ClassifierSettings
from handover.shared.taxonomy import (
    CANONICAL_FRAMES,
    GRASP_CLASSES,
    HOLDING_CLASSES,
    _mirror,
    canonical_grasp_pose,
)

SIDES = ("left", "right")


@dataclass
class _Filter:
    """Exponential smoothing of one hand's base-frame position."""

    alpha: float
    reset: float
    value: np.ndarray | None = None

    def update(self, x: np.ndarray) -> np.ndarray:
        if self.value is None or np.linalg.norm(x - self.value) > self.reset:
            self.value = x.copy()
        else:
            self.value = self.value + self.alpha * (x - self.value)
        return self.value


@dataclass(frozen=True)
class HandCut:
    """One tracked hand of a body, cut as the classifier cuts it: the crop, or why not."""

    body: Body
    side: str
    crop: HandCrop | None
    """None: the tracker's confidence in the hand is under ``min_confidence`` (no crop made)."""
    status: str
    """``ok``, ``low_confidence``, or the crop's own refusal (``out_of_range``, ``too_few_points``)."""
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.crop is not None and self.crop.ok


def cut_hands(depth: DepthFrame, body: BodyFrame, info: CameraInfo, seed: int, min_confidence: int,
              radius: float, n_points: int) -> list[HandCut]:
    """Every hand of every body in ``body``, in the classifier's order (body by body, left then
    right), cut by the run-time crop through the camera's lens with this frame's own draws
    (``derived_rng(seed, depth stamp)``). The one place a crop is cut: the classifier and the
    datasets cut from recordings (training/feed_dataset.py) both call it, so a crop cut for
    training is the very crop the running classifier takes from that frame, draw for draw."""
    rng = derived_rng(seed, depth.stamp_ns)  # this frame's draws, whatever came before
    lens = lens_coefficients(info.distortion_model, info.distortion)  # None for a pinhole: the crop as ever
    out: list[HandCut] = []
    for b in body.bodies:
        for side in SIDES:
            conf = int(b.confidence[HAND_JOINTS[side][1]])
            if conf < min_confidence:
                out.append(HandCut(b, side, None, "low_confidence", f"tracker confidence {conf} < {min_confidence}"))
                continue
            hand_cam = b.positions[HAND_JOINTS[side][1]].astype(np.float64)
            crop = crop_hand(depth.depth, info.fx, info.fy, info.cx, info.cy, hand_cam, radius, n_points, rng, lens=lens)
            out.append(HandCut(b, side, crop, "ok" if crop.ok else crop.status, "" if crop.ok else crop.reason))
    return out


@dataclass
class Classifier:
    """Classifies the hands in a depth frame (see the module docstring)."""

    model: GraspModel
    settings: ClassifierSettings = field(default_factory=ClassifierSettings)
    _filters: dict[tuple[int, str], _Filter] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.radius = float(self.model.card["crop_radius_m"])
        self.n_points = int(self.model.card["n_points"])

    def classify(self, depth: DepthFrame, body: BodyFrame | None, info: CameraInfo) -> list[GraspEstimate]:
        t0 = time.perf_counter()
        if (depth.width, depth.height) != (info.width, info.height):
            raise ValueError(f"depth frame is {depth.width}x{depth.height} but camera info says {info.width}x{info.height}")
        T_base_cam = pose_matrix(info.base_from_camera)
        R = T_base_cam[:3, :3]
        base = dict(stamp_ns=depth.stamp_ns, cell=depth.cell, source_stamp_ns=depth.stamp_ns)
        if body is None or not body.bodies:
            why = "no body frame near this depth frame's stamp" if body is None else "the body tracker sees no body"
            return [GraspEstimate(**base, side=s, status="no_hand", reason=why) for s in SIDES]

        out: list[GraspEstimate | None] = []
        pending: list[tuple[int, dict, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        # (slot in out, fields, cloud, T_base_wrist, crop points in the camera frame, T_cam_wrist)
        for cut in cut_hands(depth, body, info, self.settings.seed, self.settings.min_confidence, self.radius, self.n_points):
            b, side, crop = cut.body, cut.side, cut.crop
            fields = dict(base, body_id=b.body_id, side=side)
            if not cut.ok:
                extra = {} if crop is None else {"n_points": crop.n_valid}
                out.append(GraspEstimate(**fields, status=cut.status, reason=cut.reason, **extra))
                continue
            filt = self._filters.setdefault((b.body_id, side), _Filter(self.settings.smoothing, self.settings.reset_distance_m))
            hand_base = filt.update(R @ b.positions[HAND_JOINTS[side][1]].astype(np.float64) + T_base_cam[:3, 3])
            T_cam_wrist = wrist_frame(b.positions, b.orientations, side)
            T_base_wrist = T_base_cam @ T_cam_wrist
            fields.update(n_points=crop.n_valid, hand_position=tuple(float(v) for v in hand_base), hand_pose=matrix_pose(T_base_wrist))
            out.append(None)
            pending.append((len(out) - 1, fields, gravity_aligned(crop.sample, R), T_base_wrist,
                            crop.points + crop.center, T_cam_wrist))

        if pending:
            logits = self.model.logits(network_inputs(np.stack([p[2] for p in pending])))
            probs = softmax(logits.astype(np.float64))
            ent = entropy(probs)
            ms = (time.perf_counter() - t0) * 1e3
            for (slot, fields, _, T_wrist, pts, T_cw), p, h in zip(pending, probs, ent):
                label = GRASP_CLASSES[int(p.argmax())]
                holding = label in HOLDING_CLASSES
                grasp = matrix_pose(canonical_grasp_pose(label, T_wrist, fields["side"])) if holding else None
                if holding and self.settings.measure_block:
                    fields.update(self._block(label, fields["side"], pts, T_cw, T_base_cam))
                out[slot] = GraspEstimate(
                    **fields, status="ok", label=label, probabilities=[float(v) for v in p], entropy=float(h),
                    hand_has_obj=holding, grasp_pose=grasp, latency_ms=ms,
                )
        return [e for e in out if e is not None]

    @staticmethod
    def _block(label: str, side: str, points: np.ndarray, T_cam_wrist: np.ndarray, T_base_cam: np.ndarray) -> dict:
        """The block fitted to the crop (handover.services.classifier.block), as estimate fields
        in panda_link0; no fields when it cannot be measured."""
        nominal = T_cam_wrist[:3, 3] + T_cam_wrist[:3, :3] @ _mirror(CANONICAL_FRAMES[label].nominal_center, side)
        fit = fit_block(points, T_cam_wrist, nominal)
        if fit is None:
            return {}
        fingers = hand_points(points, fit) @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]
        return {"object_pose": matrix_pose(T_base_cam @ fit.T), "object_size": tuple(float(v) for v in fit.size),
                "object_sigma_m": fit.sigma_m, "object_points": fit.n_points,
                "hand_points": [tuple(float(v) for v in p) for p in fingers]}
