"""The hand crop: the points the classifier sees, cut from a depth image around the tracked hand.

One function for training and run time. The dataset (``handover.world.dataset``) and the
classifier service both call :func:`crop_hand`, so a model never meets a crop made differently
from the ones it learned on. Numpy only, and no simulation imports.

How. The tracked HAND joint (palm centre, camera frame) is projected; only the image box that
a sphere of ``radius`` around it can cover is back-projected (the exact bounds of the sphere's
image, from its tangent planes), which at 0.6 m is ~210 x 210 pixels of the 640 x 576 frame.
Points are kept within ``radius`` of the hand in 3-D and within ``radius`` of its depth.

Why a 0.15 m radius. The palm centre is ~0.1 m from the fingertips of a 17-21 cm hand and a
held 6 cm block reaches ~0.13 m from it; the tracker misplaces hands by up to ~5 cm. A 0.15 m
sphere keeps hand and block under a typical tracking error while cutting most of the forearm
(only its first ~7 cm past the wrist stays), the torso behind and the table below. Larger radii
bring in torso and table, smaller ones cut fingertips when the tracker is off.

Output points are centred on the tracked hand (float32, metres, camera axes), plus a fixed-size
resample of ``n_points`` (without repetition when there are enough points, else all points and
random repeats), deterministic given the ``rng``. ``status`` is ``"ok"``, ``"out_of_range"``
(hand behind the camera, outside the image or the depth range) or ``"too_few_points"``, with a
``reason`` in words; the names match ``handover.shared.messages.GraspEstimate.status``.

Lens distortion. A real Azure Kinect's depth camera is not a pinhole: the Azure Kinect ROS
driver writes its factory calibration as ``rational_polynomial`` (OpenCV's model, eight
coefficients k1, k2, p1, p2, k3, k4, k5, k6), and a pixel's ray bends by tens of pixels near
the image border. Back-projecting such an image as a pinhole puts the hand's points where it is
not. So :func:`crop_hand` takes the coefficients (:func:`lens_coefficients` reads them from a
CameraInfo's ``distortion_model`` and ``distortion``; ``plumb_bob``'s five are the first five of
the eight) and back-projects each pixel along its undistorted ray (:func:`undistort`, the
iterative inverse of the model, tabulated once per camera). The crop box is then the bounding
box of the distorted image of the sphere's box. Without coefficients, or with all of them zero
(every simulated feed), none of this runs: the pinhole path is the very same code as before, so
its crops are bit-identical.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

CROP_RADIUS = 0.15
"""Radius (m) of the sphere around the tracked hand that the crop keeps."""
N_POINTS = 512
"""Default size of the resampled cloud."""
MIN_POINTS = 64
"""Fewer valid points than this and there is no hand to classify."""
DEPTH_RANGE = (0.25, 3.86)
"""Hand depths (m) the crop accepts: the union of the Kinect's depth modes."""

LENS_MODELS: dict[str, int] = {"plumb_bob": 5, "rational_polynomial": 8}
"""The ROS ``distortion_model`` names the crop understands, with their coefficient counts
(``sensor_msgs/distortion_models``): plumb_bob k1, k2, p1, p2, k3; rational_polynomial k1, k2, p1,
p2, k3, k4, k5, k6 (OpenCV's order, as the Azure Kinect ROS driver writes them)."""
UNDISTORT_ITERATIONS = 8
"""Fixed-point iterations of :func:`undistort` before its Newton steps (they bring every ray
close enough for Newton to converge; near the border of a strongly distorting lens the
fixed point alone would need a hundred)."""
NEWTON_STEPS = 6
"""Newton steps of :func:`undistort` (quadratic: to float64 round-off over the whole image)."""
UNDISTORT_TOLERANCE = 1e-7
"""A ray whose distortion misses its pixel by more than this (normalised units, ~5e-5 px) lies
where the lens model folds back (beyond its valid radius): no ray, NaN."""

Lens = tuple[float, float, float, float, float, float, float, float]
"""Distortion coefficients k1, k2, p1, p2, k3, k4, k5, k6 (OpenCV's rational model)."""


def lens_coefficients(model: str, coefficients: Sequence[float]) -> Lens | None:
    """The eight rational-model coefficients of a ROS ``distortion_model`` and ``D``, or None
    when there is no distortion (no coefficients, or all zero: the pinhole path). Raises
    ``ValueError`` naming the problem for a model the crop does not know (fisheye
    ``equidistant`` included) or a wrong number of coefficients."""
    d = [float(v) for v in coefficients]
    if not any(d):  # also [] and any model name with zeros: nothing to undo
        return None
    if model not in LENS_MODELS:
        raise ValueError(f"distortion model {model!r} is not supported (expected {' or '.join(LENS_MODELS)})")
    n = LENS_MODELS[model]
    if len(d) != n:
        raise ValueError(f"distortion model {model!r} has {n} coefficients, got {len(d)}")
    if not all(math.isfinite(v) for v in d):
        raise ValueError(f"distortion coefficients {d} are not finite")
    return tuple(d + [0.0] * (8 - n))  # type: ignore[return-value]


def distort(x: np.ndarray, y: np.ndarray, lens: Lens) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ideal coordinates (X/Z, Y/Z) -> normalised distorted ones (the model)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = lens
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r2 = x * x + y * y
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xy = x * y
    return x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x), y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy


def undistort(xd: np.ndarray, yd: np.ndarray, lens: Lens, iterations: int = UNDISTORT_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`distort`: normalised distorted coordinates -> ideal ones,
    vectorised over any array shape. OpenCV's fixed-point iteration (x = (xd - tangential(x)) /
    radial(x)) first, then Newton steps on the model's analytic Jacobian. Where the model has no
    inverse (past the radius where it folds back, or where the iteration does not land on the
    pixel) the result is NaN."""
    k1, k2, p1, p2, k3, k4, k5, k6 = lens
    xd = np.asarray(xd, dtype=np.float64)
    yd = np.asarray(yd, dtype=np.float64)
    x, y = xd.copy(), yd.copy()
    with np.errstate(all="ignore"):
        for _ in range(iterations):
            r2 = x * x + y * y
            inv_radial = (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            xy = x * y
            x = (xd - 2.0 * p1 * xy - p2 * (r2 + 2.0 * x * x)) * inv_radial
            y = (yd - p1 * (r2 + 2.0 * y * y) - 2.0 * p2 * xy) * inv_radial
        for _ in range(NEWTON_STEPS):
            r2 = x * x + y * y
            n = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
            dn = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            dd = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
            radial = n / d
            dradial = (dn * d - n * dd) / (d * d)  # d radial / d r2
            xy = x * y
            fx_ = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x) - xd
            fy_ = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy - yd
            a = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
            b = 2.0 * xy * dradial + 2.0 * p1 * x + 2.0 * p2 * y
            c = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
            det = a * c - b * b
            x = x - (c * fx_ - b * fy_) / det
            y = y - (a * fy_ - b * fx_) / det
        ex, ey = distort(x, y, lens)
        r_max = monotone_radius(lens)
        bad = ~(np.abs(ex - xd) <= UNDISTORT_TOLERANCE) | ~(np.abs(ey - yd) <= UNDISTORT_TOLERANCE) | ~(x * x + y * y <= r_max * r_max)
    if bad.any():
        x = np.where(bad, np.nan, x)
        y = np.where(bad, np.nan, y)
    return x, y


@lru_cache(maxsize=32)
def monotone_radius(lens: Lens, r_limit: float = 10.0) -> float:
    """The ideal radius (normalised) up to which the lens's radial model still grows (r * radial(r)
    increasing): beyond it the model folds back, so a distorted radius there has two ideal
    ones and the nearer is the camera's. ``r_limit`` if it never folds before that."""
    r = np.linspace(0.0, r_limit, 20001)
    rd, _ = distort(r, np.zeros_like(r), lens[:2] + (0.0, 0.0) + lens[4:])
    with np.errstate(invalid="ignore"):
        falls = np.flatnonzero(~(np.diff(rd) > 0))
    return float(r[falls[0]]) if falls.size else r_limit


def project(xyz, fx: float, fy: float, cx: float, cy: float, lens: Lens | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of camera-frame points (..., 3), through the lens when given."""
    p = np.asarray(xyz, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    if lens is not None:
        x, y = distort(x, y, lens)
    return fx * x + cx, fy * y + cy


@lru_cache(maxsize=8)
def ray_map(fx: float, fy: float, cx: float, cy: float, width: int, height: int, lens: Lens) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel (H x W, float32, read-only) the undistorted ray slopes X/Z and Y/Z of a camera
    with ``lens`` (NaN where the model has no inverse): computed once per camera, sliced by
    every crop."""
    u = (np.arange(width, dtype=np.float64) - cx) / fx
    v = (np.arange(height, dtype=np.float64) - cy) / fy
    x, y = undistort(np.broadcast_to(u, (height, width)), np.broadcast_to(v[:, None], (height, width)), lens)
    rx, ry = x.astype(np.float32), y.astype(np.float32)
    rx.setflags(write=False)
    ry.setflags(write=False)
    return rx, ry


@dataclass(frozen=True)
class HandCrop:
    """The result of :func:`crop_hand`."""

    status: str
    """"ok", "out_of_range" or "too_few_points"."""
    reason: str
    """Why not ok, in words ("" when ok)."""
    points: np.ndarray
    """(N, 3) float32 valid points within the radius, minus the hand position."""
    sample: np.ndarray | None
    """(n_points, 3) float32 resample of ``points``; None unless ok."""
    center: np.ndarray
    """(3,) the hand position the crop is centred on (camera frame)."""
    box: tuple[int, int, int, int]
    """The image box (u0, v0, u1, v1) that was back-projected; empty when out of range."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def n_valid(self) -> int:
        return len(self.points)


def crop_box(hand_xyz, fx: float, fy: float, cx: float, cy: float, width: int, height: int, radius: float = CROP_RADIUS) -> tuple[int, int, int, int] | None:
    """The pixel box (u0, v0, u1, v1), clipped to the image, covering the image of the sphere
    of ``radius`` around ``hand_xyz`` (camera frame); None when the sphere is not in front of
    the camera or its image misses the frame."""
    x, y, z = (float(v) for v in hand_xyz)
    z2r2 = z * z - radius * radius
    if z2r2 <= 0 or z <= 0:
        return None
    sx = math.sqrt(x * x + z2r2)
    sy = math.sqrt(y * y + z2r2)
    u0 = fx * (x * z - radius * sx) / z2r2 + cx
    u1 = fx * (x * z + radius * sx) / z2r2 + cx
    v0 = fy * (y * z - radius * sy) / z2r2 + cy
    v1 = fy * (y * z + radius * sy) / z2r2 + cy
    box = (max(0, math.floor(u0)), max(0, math.floor(v0)), min(width, math.ceil(u1) + 1), min(height, math.ceil(v1) + 1))
    if box[0] >= box[2] or box[1] >= box[3]:
        return None
    return box


def crop_box_lens(hand_xyz, fx: float, fy: float, cx: float, cy: float, width: int, height: int, lens: Lens, radius: float = CROP_RADIUS) -> tuple[int, int, int, int] | None:
    """:func:`crop_box` through a distorting lens: the bounding box (plus a pixel) of the
    distorted image of the sphere's ideal box, sampled along its border (the model is smooth and
    one-to-one over the image, so the border's image bounds the inside's). The ideal box is
    first clipped to the rays the image holds, where the model is one-to-one."""
    x, y, z = (float(v) for v in hand_xyz)
    z2r2 = z * z - radius * radius
    if z2r2 <= 0 or z <= 0:
        return None
    sx = math.sqrt(x * x + z2r2)
    sy = math.sqrt(y * y + z2r2)
    x0, x1 = (x * z - radius * sx) / z2r2, (x * z + radius * sx) / z2r2
    y0, y1 = (y * z - radius * sy) / z2r2, (y * z + radius * sy) / z2r2
    rx, ry = ray_map(fx, fy, cx, cy, width, height, lens)
    x0, x1 = max(x0, float(np.nanmin(rx))), min(x1, float(np.nanmax(rx)))
    y0, y1 = max(y0, float(np.nanmin(ry))), min(y1, float(np.nanmax(ry)))
    if not (x0 < x1 and y0 < y1):
        return None
    t = np.linspace(0.0, 1.0, 33)
    bx = np.concatenate([x0 + (x1 - x0) * t, np.full_like(t, x1), x1 + (x0 - x1) * t, np.full_like(t, x0)])
    by = np.concatenate([np.full_like(t, y0), y0 + (y1 - y0) * t, np.full_like(t, y1), y1 + (y0 - y1) * t])
    r = np.hypot(bx, by)
    r_max = monotone_radius(lens)
    shrink = np.where(r > r_max, r_max / np.maximum(r, 1e-12), 1.0)  # past the fold, the fold's edge
    dx, dy = distort(bx * shrink, by * shrink, lens)
    u, v = fx * dx + cx, fy * dy + cy
    box = (max(0, math.floor(u.min()) - 1), max(0, math.floor(v.min()) - 1),
           min(width, math.ceil(u.max()) + 2), min(height, math.ceil(v.max()) + 2))
    if box[0] >= box[2] or box[1] >= box[3]:
        return None
    return box


def resample(points: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n_points`` rows of ``points``: a random subset when there are enough, else
    all of them plus random repeats. Deterministic given ``rng``."""
    n = len(points)
    if n == 0:
        raise ValueError("cannot resample an empty point set")
    if n_points <= 0:
        raise ValueError(f"n_points must be positive, got {n_points}")
    if n >= n_points:
        idx = rng.choice(n, n_points, replace=False, shuffle=False)
    else:
        idx = np.concatenate([np.arange(n), rng.integers(0, n, n_points - n)])
    return points[idx]


def _empty(status: str, reason: str, center: np.ndarray, box=(0, 0, 0, 0)) -> HandCrop:
    return HandCrop(status, reason, np.zeros((0, 3), np.float32), None, center.astype(np.float32), box)


def crop_hand(
    depth: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    hand_xyz,
    radius: float = CROP_RADIUS,
    n_points: int = N_POINTS,
    rng: np.random.Generator | None = None,
    min_points: int = MIN_POINTS,
    depth_range: tuple[float, float] = DEPTH_RANGE,
    *,
    lens: Lens | None = None,
) -> HandCrop:
    """Cut the hand from ``depth`` (H x W uint16 millimetres, 0 invalid) around ``hand_xyz``
    (the tracked hand, metres, camera frame). See the module docstring. ``rng`` drives the
    resample (default: a fixed seed, so a frame always gives the same sample). ``lens``: the
    camera's distortion (:func:`lens_coefficients`); None or all zero is a pinhole."""
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or depth.dtype != np.uint16:
        raise ValueError(f"depth must be a 2-D uint16 array of millimetres, got {getattr(depth, 'dtype', type(depth))} {getattr(depth, 'shape', '')}")
    if not (fx > 0 and fy > 0 and math.isfinite(cx) and math.isfinite(cy)):
        raise ValueError(f"bad intrinsics fx={fx} fy={fy} cx={cx} cy={cy}")
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    center = np.asarray(hand_xyz, dtype=np.float64).reshape(-1)
    if center.shape != (3,):
        raise ValueError(f"hand_xyz must be 3 numbers, got shape {np.asarray(hand_xyz).shape}")
    if not np.all(np.isfinite(center)):
        return _empty("out_of_range", "the hand position is not finite", np.zeros(3))
    x, y, z = center
    if not depth_range[0] <= z <= depth_range[1]:
        return _empty("out_of_range", f"hand at depth {z:.2f} m is outside {depth_range[0]:.2f}-{depth_range[1]:.2f} m", center)
    if lens is not None and any(lens):
        return _crop_lens(depth, fx, fy, cx, cy, center, radius, n_points, rng, min_points, tuple(float(c) for c in lens))
    H, W = depth.shape
    u = fx * x / z + cx
    v = fy * y / z + cy
    if not (0 <= u < W and 0 <= v < H):
        return _empty("out_of_range", f"hand projects to pixel ({u:.0f}, {v:.0f}) outside the {W}x{H} image", center)
    box = crop_box(center, fx, fy, cx, cy, W, H, radius)
    if box is None:
        return _empty("out_of_range", "the crop sphere does not reach the image", center)
    u0, v0, u1, v1 = box
    sub = depth[v0:v1, u0:u1]
    lo, hi = (z - radius) * 1000.0, (z + radius) * 1000.0
    valid = (sub >= max(lo, 1.0)) & (sub <= hi)
    rows, cols = np.divmod(np.flatnonzero(valid), valid.shape[1])  # cheaper than 2-D nonzero
    zz = sub[valid].astype(np.float32) * np.float32(0.001)  # row-major like rows, cols; cheaper than sub[rows, cols]
    pts = np.empty((len(zz), 3), np.float32)
    pts[:, 0] = (cols + np.float32(u0 - cx)) * np.float32(1.0 / fx) * zz - np.float32(x)
    pts[:, 1] = (rows + np.float32(v0 - cy)) * np.float32(1.0 / fy) * zz - np.float32(y)
    pts[:, 2] = zz - np.float32(z)
    return _kept(pts, center, radius, n_points, rng, min_points, box)


def _kept(pts, center, radius, n_points, rng, min_points, box) -> HandCrop:
    """The crop's last step, with or without a lens: the points (relative to the hand) inside the
    sphere, refused when too few, else resampled to ``n_points``."""
    keep = np.einsum("ij,ij->i", pts, pts) <= np.float32(radius * radius)
    pts = pts[keep]
    if len(pts) < min_points:
        return HandCrop("too_few_points", f"{len(pts)} valid points within {radius:.2f} m of the hand (need {min_points})", pts, None, center.astype(np.float32), box)
    if rng is None:
        rng = np.random.default_rng(0)
    return HandCrop("ok", "", pts, resample(pts, n_points, rng), center.astype(np.float32), box)


def _crop_lens(depth, fx, fy, cx, cy, center, radius, n_points, rng, min_points, lens: Lens) -> HandCrop:
    """:func:`crop_hand`'s cut through a distorting lens: the same tests and the same kept
    points, each pixel back-projected along its undistorted ray (:func:`ray_map`)."""
    x, y, z = center
    H, W = depth.shape
    (u,), (v,) = project(center[None], fx, fy, cx, cy, lens)
    if not (0 <= u < W and 0 <= v < H):
        return _empty("out_of_range", f"hand projects to pixel ({u:.0f}, {v:.0f}) outside the {W}x{H} image", center)
    box = crop_box_lens(center, fx, fy, cx, cy, W, H, lens, radius)
    if box is None:
        return _empty("out_of_range", "the crop sphere does not reach the image", center)
    u0, v0, u1, v1 = box
    rx, ry = ray_map(float(fx), float(fy), float(cx), float(cy), W, H, lens)
    sub = depth[v0:v1, u0:u1]
    lo, hi = (z - radius) * 1000.0, (z + radius) * 1000.0
    valid = (sub >= max(lo, 1.0)) & (sub <= hi)
    zz = sub[valid].astype(np.float32) * np.float32(0.001)
    pts = np.empty((len(zz), 3), np.float32)
    pts[:, 0] = rx[v0:v1, u0:u1][valid] * zz - np.float32(x)
    pts[:, 1] = ry[v0:v1, u0:u1][valid] * zz - np.float32(y)
    pts[:, 2] = zz - np.float32(z)
    return _kept(pts, center, radius, n_points, rng, min_points, box)
