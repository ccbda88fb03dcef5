"""The run-time hand crop: centring, radius, box, resampling, reasons (its speed: `handover
classifier bench`)."""

import numpy as np
import pytest

from handover.shared.handcrop import CROP_RADIUS, crop_box, crop_hand, resample
from handover.world.camera import NFOV_UNBINNED, Primitives, render_depth

INTR = NFOV_UNBINNED.intrinsics()


def _frame(hand=(0.05, -0.02, 0.9)):
    """A sphere 'hand' in front of a wall 0.5 m behind it."""
    h = np.array(hand)
    prims = Primitives(
        cap_a=h[None], cap_b=(h + [0.0, 0.0, 0.0])[None], cap_r=np.array([0.06]),
        box_c=np.array([[0.0, 0.0, h[2] + 0.51]]), box_R=np.eye(3)[None], box_h=np.array([[3.0, 3.0, 0.01]]),
    )  # fmt: skip
    mm = np.rint(render_depth(prims, INTR) * 1000).astype(np.uint16)
    return mm, h


def test_crop_is_centred_and_respects_the_radius():
    depth, h = _frame()
    c = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, h, n_points=512, rng=np.random.default_rng(0))
    assert c.ok and c.reason == ""
    assert c.points.dtype == np.float32 and c.sample.shape == (512, 3) and c.sample.dtype == np.float32
    r = np.linalg.norm(c.points, axis=1)
    assert r.max() <= CROP_RADIUS + 1e-6
    assert np.abs(c.points[:, :2].mean(axis=0)).max() < 0.005  # centred on the hand
    assert c.points[:, 2].min() > -0.06 - 0.003  # the visible near cap of the sphere
    assert np.all(c.points[:, 2] < 0.06)  # the wall 0.5 m behind is cut
    # the box covers exactly the image of the crop sphere
    u0, v0, u1, v1 = c.box
    ys, xs = np.nonzero(depth)
    pts = np.stack([(xs - INTR.cx) / INTR.fx, (ys - INTR.cy) / INTR.fy, np.ones_like(xs, float)], 1) * depth[ys, xs, None] / 1000
    inside = np.linalg.norm(pts - h, axis=1) <= CROP_RADIUS
    assert np.all((xs[inside] >= u0) & (xs[inside] < u1) & (ys[inside] >= v0) & (ys[inside] < v1))
    assert inside.sum() == c.n_valid


def test_points_come_in_row_major_pixel_order():
    """The resample picks points by index, so their order is part of what a seed reproduces
    (the dataset's crops and the service's must be the same ones): row by row, left to right."""
    depth, h = _frame()
    c = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, h, rng=np.random.default_rng(0))
    p = c.points.astype(np.float64) + h
    u = np.rint(p[:, 0] / p[:, 2] * INTR.fx + INTR.cx).astype(int)
    v = np.rint(p[:, 1] / p[:, 2] * INTR.fy + INTR.cy).astype(int)
    assert len(p) > 1000 and np.all(np.diff(v * depth.shape[1] + u) > 0)
    assert np.array_equal(depth[v, u], np.rint(p[:, 2] * 1000).astype(np.uint16))


def test_resample_is_deterministic_and_repeats_when_short():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    a = resample(pts, 25, np.random.default_rng(1))
    b = resample(pts, 25, np.random.default_rng(1))
    assert np.array_equal(a, b) and len(a) == 25
    assert len(np.unique(a[:, 0])) == 10  # every point kept, then repeats
    c = resample(np.arange(300, dtype=np.float32).reshape(100, 3), 50, np.random.default_rng(2))
    assert len(np.unique(c[:, 0])) == 50
    with pytest.raises(ValueError):
        resample(pts[:0], 5, np.random.default_rng(0))


def test_reasons():
    depth, h = _frame()
    f = (INTR.fx, INTR.fy, INTR.cx, INTR.cy)
    assert crop_hand(depth, *f, (0.0, 0.0, 5.0)).status == "out_of_range"
    assert crop_hand(depth, *f, (0.0, 0.0, -1.0)).status == "out_of_range"
    assert crop_hand(depth, *f, (3.0, 0.0, 1.0)).status == "out_of_range"
    assert crop_hand(depth, *f, (np.nan, 0.0, 1.0)).status == "out_of_range"
    empty = crop_hand(np.zeros_like(depth), *f, h)
    assert empty.status == "too_few_points" and "valid points" in empty.reason and empty.sample is None
    with pytest.raises(ValueError, match="uint16"):
        crop_hand(depth.astype(np.float32), *f, h)
    with pytest.raises(ValueError, match="hand_xyz"):
        crop_hand(depth, *f, (1.0, 2.0))
    assert crop_box((0.0, 0.0, 0.1), *f, 640, 576) is None


def test_holes_in_the_depth_are_left_out_not_filled():
    """The nearest working distance (the largest box: the crop's worst case for time, which
    ``handover classifier bench`` measures, target p50 <= 1 ms a hand) with a grid of dropouts:
    the crop loses exactly the dropped pixels inside the sphere, and still cuts the hand."""
    depth, _ = _frame((0.0, 0.0, 0.6))
    noisy = depth.copy()
    noisy[::7, ::5] = 0
    h = np.array([0.0, 0.0, 0.6])
    clean = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, h, rng=np.random.default_rng(0))
    holed = crop_hand(noisy, INTR.fx, INTR.fy, INTR.cx, INTR.cy, h, rng=np.random.default_rng(0))
    ys, xs = np.nonzero(depth)
    pts = np.stack([(xs - INTR.cx) / INTR.fx, (ys - INTR.cy) / INTR.fy, np.ones_like(xs, float)], 1) * depth[ys, xs, None] / 1000
    inside = np.linalg.norm(pts - h, axis=1) <= CROP_RADIUS
    dropped = inside & (ys % 7 == 0) & (xs % 5 == 0)
    assert clean.ok and holed.ok and dropped.sum() > 0
    assert holed.n_valid == clean.n_valid - dropped.sum()
    assert np.array_equal(holed.points, clean.points[~dropped[inside]])  # the same points, less the holes
