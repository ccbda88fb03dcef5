"""A simulated Azure Kinect depth camera: depth modes, a z-buffer ray caster, sensor noise.

Why ray casting in numpy. The scene is a few dozen analytic primitives (capsules for fingers,
limbs and palm, ellipsoids for torso and head, boxes for the block, the table, the floor and
the wall), so casting one ray per pixel against each primitive's closed-form intersection is
exact (no tessellation) and vectorizes: each primitive is tested only against the pixels of its
projected bounding box, all (pixel, primitive) pairs of a kind are solved in one batch, and the
nearest hit wins (``np.minimum.at``). Rays are (u - cx)/fx, (v - cy)/fy, 1, so the ray parameter
is the z depth the Kinect reports (its depth image is z, not range).

A region of interest renders only a window of the image (a dataset needs only the pixels of
the hand crop). Primitives that lie entirely *behind* a given depth (``coarse_beyond``) can be
cast on a 4x4-subsampled grid: every pixel they win is farther than the crop keeps, and only
their depth next to a foreground silhouette matters (flying pixels), where a 4-pixel step is
accurate enough. Everything that can reach the crop is cast at full resolution.

Noise (``sensor_noise``), after the Azure Kinect DK hardware specification and the ToF
literature (e.g. Tolgyessy et al., "Evaluation of the Azure Kinect and its comparison to Kinect
V1 and Kinect V2", Sensors 2021): Gaussian depth noise of std 0.5 mm + 1 mm per metre beyond
0.5 m; mixed pixels at depth discontinuities, mostly invalidated by the depth engine, some left
as "flying pixels" between the two surfaces; invalid pixels where the surface is seen at a
grazing angle (from 75 deg, all by 87 deg); a small random dropout; millimetre quantization;
anything outside the mode's operating range reads 0.

Frames: the camera's optical frame, x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class DepthMode:
    """An Azure Kinect depth mode (hardware specification)."""

    name: str
    width: int
    height: int
    hfov_deg: float
    vfov_deg: float
    min_range: float
    """Nearest valid depth (m)."""
    max_range: float
    """Farthest valid depth (m) of the operating range."""

    def intrinsics(self) -> "Intrinsics":
        """Ideal pinhole intrinsics from the nominal field of view, principal point centred."""
        fx = 0.5 * self.width / np.tan(np.deg2rad(0.5 * self.hfov_deg))
        fy = 0.5 * self.height / np.tan(np.deg2rad(0.5 * self.vfov_deg))
        return Intrinsics(float(fx), float(fy), 0.5 * (self.width - 1), 0.5 * (self.height - 1), self.width, self.height)


NFOV_UNBINNED = DepthMode("NFOV_UNBINNED", 640, 576, 75.0, 65.0, 0.5, 3.86)
WFOV_2X2BINNED = DepthMode("WFOV_2X2BINNED", 512, 512, 120.0, 120.0, 0.25, 2.88)
DEPTH_MODES: dict[str, DepthMode] = {m.name: m for m in (NFOV_UNBINNED, WFOV_2X2BINNED)}


def depth_mode(name: str) -> DepthMode:
    if name not in DEPTH_MODES:
        raise ValueError(f"unknown depth mode {name!r}; expected one of {', '.join(DEPTH_MODES)}")
    return DEPTH_MODES[name]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (pixels); pixel (u, v) looks along ((u - cx)/fx, (v - cy)/fy, 1)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass
class Primitives:
    """Shapes to render, all in one frame: capsules (a, b, r; a sphere is a = b), ellipsoids
    (centre, axes R as columns, radii) and boxes (centre, axes R, half extents)."""

    cap_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cap_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cap_r: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ell_c: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ell_R: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    ell_r: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_c: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_R: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    box_h: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def transformed(self, T: np.ndarray) -> "Primitives":
        """The same shapes in another frame: ``T`` maps this frame's points there."""
        R, t = T[:3, :3], T[:3, 3]
        return Primitives(
            self.cap_a @ R.T + t, self.cap_b @ R.T + t, self.cap_r,
            self.ell_c @ R.T + t, R @ self.ell_R, self.ell_r,
            self.box_c @ R.T + t, R @ self.box_R, self.box_h,
        )  # fmt: skip

    def select(self, caps=None, ells=None, boxes=None) -> "Primitives":
        """A subset by boolean masks or index arrays (None keeps a kind whole)."""
        c = slice(None) if caps is None else caps
        e = slice(None) if ells is None else ells
        b = slice(None) if boxes is None else boxes
        return Primitives(self.cap_a[c], self.cap_b[c], self.cap_r[c], self.ell_c[e], self.ell_R[e], self.ell_r[e], self.box_c[b], self.box_R[b], self.box_h[b])

    @staticmethod
    def concat(parts: list["Primitives"]) -> "Primitives":
        return Primitives(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def __len__(self) -> int:
        return len(self.cap_r) + len(self.ell_r) + len(self.box_h)


_FIELDS = ("cap_a", "cap_b", "cap_r", "ell_c", "ell_R", "ell_r", "box_c", "box_R", "box_h")


# --------------------------------------------------------------------------------------------
# Projection bounds


def _sphere_bounds(c: np.ndarray, r: np.ndarray, intr: Intrinsics):
    """Pixel bounds (u0, u1, v0, v1) of spheres' images; spheres crossing z = r get the whole
    image (and those behind the camera an empty box)."""
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    z2r2 = z * z - r * r
    ok = z > r * 1.0001
    with np.errstate(invalid="ignore", divide="ignore"):
        den = np.where(ok, z2r2, 1.0)
        sx = np.sqrt(np.maximum(x * x + z2r2, 0.0))
        sy = np.sqrt(np.maximum(y * y + z2r2, 0.0))
        u0 = intr.fx * (x * z - r * sx) / den + intr.cx
        u1 = intr.fx * (x * z + r * sx) / den + intr.cx
        v0 = intr.fy * (y * z - r * sy) / den + intr.cy
        v1 = intr.fy * (y * z + r * sy) / den + intr.cy
    behind = z < -r
    u0 = np.where(ok, u0, np.where(behind, 1e9, -1e9))
    u1 = np.where(ok, u1, np.where(behind, -1e9, 1e9))
    v0 = np.where(ok, v0, np.where(behind, 1e9, -1e9))
    v1 = np.where(ok, v1, np.where(behind, -1e9, 1e9))
    return u0, u1, v0, v1


def _bounds(p: Primitives, intr: Intrinsics):
    """Pixel bounds of every primitive: capsules (as their two end spheres), ellipsoids and
    boxes (as bounding spheres). Order: capsules, ellipsoids, boxes."""
    ua = _sphere_bounds(p.cap_a, p.cap_r, intr)
    ub = _sphere_bounds(p.cap_b, p.cap_r, intr)
    ue = _sphere_bounds(p.ell_c, p.ell_r.max(axis=1) if len(p.ell_r) else np.zeros(0), intr)
    ubx = _sphere_bounds(p.box_c, np.linalg.norm(p.box_h, axis=1) if len(p.box_h) else np.zeros(0), intr)
    u0 = np.concatenate([np.minimum(ua[0], ub[0]), ue[0], ubx[0]])
    u1 = np.concatenate([np.maximum(ua[1], ub[1]), ue[1], ubx[1]])
    v0 = np.concatenate([np.minimum(ua[2], ub[2]), ue[2], ubx[2]])
    v1 = np.concatenate([np.maximum(ua[3], ub[3]), ue[3], ubx[3]])
    return u0, u1, v0, v1


# --------------------------------------------------------------------------------------------
# Ray-primitive intersections, batched over (ray, primitive) pairs. d: (n, 3), z of d = 1.


def _hit_capsules(dx, dy, a, b, r):
    """Nearest positive hit of rays (dx, dy, 1) with capsules a-b of radius r (per pair)."""
    dd = dx * dx + dy * dy + 1.0
    ba = b - a
    baba = np.einsum("ij,ij->i", ba, ba)
    bard = ba[:, 0] * dx + ba[:, 1] * dy + ba[:, 2]
    da = a[:, 0] * dx + a[:, 1] * dy + a[:, 2]  # d . a
    baoa = -np.einsum("ij,ij->i", ba, a)
    aa = np.einsum("ij,ij->i", a, a)
    rr = r * r
    qa = baba * dd - bard * bard
    qb = -baba * da - baoa * bard
    qc = baba * aa - baoa * baoa - rr * baba
    h = qb * qb - qa * qc
    ok = (h >= 0) & (qa > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-qb - np.sqrt(np.where(ok, h, 0.0))) / np.where(ok, qa, 1.0)
    y = baoa + t * bard
    best = np.where(ok & (y > 0) & (y < baba) & (t > 0), t, np.inf)
    for bs, cs in ((da, aa - rr), (da + bard, aa + 2 * np.einsum("ij,ij->i", a, ba) + baba - rr)):
        hs = bs * bs - dd * cs
        oks = hs >= 0
        ts = (bs - np.sqrt(np.where(oks, hs, 0.0))) / dd
        best = np.minimum(best, np.where(oks & (ts > 0), ts, np.inf))
    return best


def _hit_ellipsoid(dx, dy, c, R, radii):
    """Hits of rays (dx, dy, 1) with one ellipsoid."""
    o = -(R.T @ c) / radii  # camera origin in the unit-sphere frame
    M = R.T / radii[:, None]
    lx = M[:, 0][:, None] * dx + M[:, 1][:, None] * dy + M[:, 2][:, None]  # (3, n)
    A = np.sum(lx * lx, axis=0)
    B = o @ lx
    C = o @ o - 1.0
    h = B * B - A * C
    ok = h >= 0
    t = (-B - np.sqrt(np.where(ok, h, 0.0))) / A
    return np.where(ok & (t > 0), t, np.inf)


def _hit_box(dx, dy, c, R, half):
    """Hits of rays (dx, dy, 1) with one box (slab method in the box frame)."""
    o = -(R.T @ c)
    tmin = np.full(dx.shape, -np.inf)
    tmax = np.full(dx.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            dl = R[0, k] * dx + R[1, k] * dy + R[2, k]
            inv = 1.0 / dl
            t1 = (-half[k] - o[k]) * inv
            t2 = (half[k] - o[k]) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            par = dl == 0  # parallel to the slab: inside it or never
            inside = abs(o[k]) <= half[k]
            lo = np.where(par, -np.inf if inside else np.inf, lo)
            hi = np.where(par, np.inf if inside else -np.inf, hi)
            tmin = np.maximum(tmin, lo)
            tmax = np.minimum(tmax, hi)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


# --------------------------------------------------------------------------------------------
# Rendering


def _check_roi(roi, intr: Intrinsics):
    if roi is None:
        return 0, 0, intr.width, intr.height
    u0, v0, u1, v1 = (int(x) for x in roi)
    if not (0 <= u0 < u1 <= intr.width and 0 <= v0 < v1 <= intr.height):
        raise ValueError(f"roi {roi} must be (u0, v0, u1, v1) with 0 <= u0 < u1 <= {intr.width}, 0 <= v0 < v1 <= {intr.height}")
    return u0, v0, u1, v1


def _cast(p: Primitives, intr: Intrinsics, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Nearest hit depth on the pixel grid us x vs (rows vs, columns us); inf where none."""
    H, W = len(vs), len(us)
    zbuf = np.full(H * W, np.inf)
    n = len(p)
    if n == 0 or H == 0 or W == 0:
        return zbuf.reshape(H, W)
    bu0, bu1, bv0, bv1 = _bounds(p, intr)
    # grid index ranges [i0, i1) of each primitive's box (us, vs are increasing)
    i0 = np.searchsorted(us, bu0, "left")
    i1 = np.searchsorted(us, bu1, "right")
    j0 = np.searchsorted(vs, bv0, "left")
    j1 = np.searchsorted(vs, bv1, "right")
    w = np.maximum(i1 - i0, 0)
    h = np.maximum(j1 - j0, 0)
    sizes = w * h
    rx = (us - intr.cx) / intr.fx
    ry = (vs - intr.cy) / intr.fy
    # capsules: every (pixel, capsule) pair of all bounding boxes in one batch
    nc = len(p.cap_r)
    sel = np.nonzero(sizes[:nc] > 0)[0]
    if len(sel):
        sz = sizes[sel]
        prim = np.repeat(sel, sz)
        local = np.arange(int(sz.sum())) - np.repeat(np.cumsum(sz) - sz, sz)
        ww = w[prim]
        gi = i0[prim] + local % ww
        gj = j0[prim] + local // ww
        t = _hit_capsules(rx[gi], ry[gj], p.cap_a[prim], p.cap_b[prim], p.cap_r[prim])
        hit = np.isfinite(t)
        np.minimum.at(zbuf, (gj * W + gi)[hit], t[hit])
    # ellipsoids and boxes: few and large, one at a time over their pixel box
    for k in np.nonzero(sizes[nc:] > 0)[0]:
        g = nc + k
        sub_u, sub_v = slice(i0[g], i1[g]), slice(j0[g], j1[g])
        dx = np.broadcast_to(rx[sub_u][None, :], (j1[g] - j0[g], i1[g] - i0[g])).ravel()
        dy = np.broadcast_to(ry[sub_v][:, None], (j1[g] - j0[g], i1[g] - i0[g])).ravel()
        if k < len(p.ell_r):
            t = _hit_ellipsoid(dx, dy, p.ell_c[k], p.ell_R[k], p.ell_r[k])
        else:
            b = k - len(p.ell_r)
            t = _hit_box(dx, dy, p.box_c[b], p.box_R[b], p.box_h[b])
        view = zbuf.reshape(H, W)[sub_v, sub_u]
        np.minimum(view, t.reshape(view.shape), out=view)
    return zbuf.reshape(H, W)


def _min_depth(p: Primitives) -> np.ndarray:
    """Each primitive's smallest z, exactly (order: capsules, ellipsoids, boxes)."""
    zc = np.minimum(p.cap_a[:, 2], p.cap_b[:, 2]) - p.cap_r
    ze = p.ell_c[:, 2] - np.sqrt(np.sum((p.ell_R[:, 2, :] * p.ell_r) ** 2, axis=1)) if len(p.ell_r) else np.zeros(0)
    zb = p.box_c[:, 2] - np.sum(np.abs(p.box_R[:, 2, :]) * p.box_h, axis=1) if len(p.box_h) else np.zeros(0)
    return np.concatenate([zc, ze, zb])


def render_depth(prims: Primitives, intr: Intrinsics, roi=None, coarse_beyond: float | None = None) -> np.ndarray:
    """Ideal z-buffer depth (metres, float32, 0 where no surface) of ``prims`` (camera frame)
    over ``roi`` = (u0, v0, u1, v1) or the full image. With ``coarse_beyond``, primitives
    entirely beyond that depth are cast on a 4x-subsampled grid (see the module docstring)."""
    u0, v0, u1, v1 = _check_roi(roi, intr)
    us = np.arange(u0, u1, dtype=float)
    vs = np.arange(v0, v1, dtype=float)
    if coarse_beyond is None:
        z = _cast(prims, intr, us, vs)
    else:
        far = _min_depth(prims) > coarse_beyond
        nc, ne = len(prims.cap_r), len(prims.ell_r)
        near_p = prims.select(~far[:nc], ~far[nc : nc + ne], ~far[nc + ne :])
        far_p = prims.select(far[:nc], far[nc : nc + ne], far[nc + ne :])
        z = _cast(near_p, intr, us, vs)
        if len(far_p):
            s = 4
            cu = us[::s] + 0.5 * (s - 1)
            cv = vs[::s] + 0.5 * (s - 1)
            zc = _cast(far_p, intr, cu, cv)
            zc = np.repeat(np.repeat(zc, s, axis=0), s, axis=1)[: len(vs), : len(us)]
            z = np.minimum(z, zc)
    z = np.where(np.isfinite(z), z, 0.0)
    return z.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Sensor noise


@dataclass(frozen=True)
class NoiseModel:
    """Parameters of :func:`sensor_noise` (defaults: the Azure Kinect, see the module docs)."""

    sigma0: float = 0.0005
    """Depth noise std (m) up to 0.5 m."""
    sigma_slope: float = 0.001
    """Extra std (m) per metre beyond 0.5 m."""
    jump_abs: float = 0.03
    jump_rel: float = 0.02
    """A neighbour differing by more than jump_abs + jump_rel * z (m) is a discontinuity."""
    edge_invalid: float = 0.55
    edge_flying: float = 0.30
    """At a discontinuity: probability of an invalid pixel, of a flying pixel (else kept)."""
    grazing_start_deg: float = 75.0
    grazing_full_deg: float = 87.0
    dropout: float = 0.004
    """Independent invalid pixels, anywhere."""


AZURE_KINECT_NOISE = NoiseModel()


def sensor_noise(z: np.ndarray, intr: Intrinsics, mode: DepthMode, rng: np.random.Generator, roi=None, noise: NoiseModel = AZURE_KINECT_NOISE) -> np.ndarray:
    """Turn an ideal depth image (metres, 0 = no return; the full image or ``roi``) into what
    the sensor reports: uint16 millimetres, 0 = invalid."""
    z = np.asarray(z, dtype=np.float32)
    u0, v0, u1, v1 = _check_roi(roi, intr)
    if z.shape != (v1 - v0, u1 - u0):
        raise ValueError(f"depth shape {z.shape} does not match roi {(u0, v0, u1, v1)}")
    H, W = z.shape
    valid = z > 0
    far = np.where(valid, z, np.float32(100.0))  # no return reads as very far
    pad = np.pad(far, 1, mode="edge")
    nbs = (pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:])
    jumps = np.stack([nb - far for nb in nbs])  # (4, H, W)
    k = np.abs(jumps).argmax(axis=0)
    jump = np.take_along_axis(jumps, k[None], 0)[0]
    thr = noise.jump_abs + noise.jump_rel * np.minimum(far, far + jump)
    edge = valid & (np.abs(jump) > thr)
    # grazing angle from the local depth slope
    pz = np.pad(np.where(valid, z, np.nan), 1, mode="edge")
    gx = (pz[1:-1, 2:] - pz[1:-1, :-2]) * 0.5 * intr.fx / np.where(valid, z, 1.0)
    gy = (pz[2:, 1:-1] - pz[:-2, 1:-1]) * 0.5 * intr.fy / np.where(valid, z, 1.0)
    rx = ((np.arange(u0, u1) - intr.cx) / intr.fx)[None, :]
    ry = ((np.arange(v0, v1) - intr.cy) / intr.fy)[:, None]
    with np.errstate(invalid="ignore"):
        dot = np.abs(-gx * rx - gy * ry + 1.0)
        cos_inc = dot / np.sqrt((gx * gx + gy * gy + 1.0) * (rx * rx + ry * ry + 1.0))
    c0, c1 = np.cos(np.deg2rad(noise.grazing_start_deg)), np.cos(np.deg2rad(noise.grazing_full_deg))
    p_graze = np.clip((c0 - np.nan_to_num(cos_inc, nan=1.0)) / (c0 - c1), 0.0, 1.0)
    u = rng.random((3, H, W), dtype=np.float32)
    out = z + rng.standard_normal((H, W), dtype=np.float32) * (noise.sigma0 + noise.sigma_slope * np.maximum(z - 0.5, 0.0))
    fly = edge & (u[0] >= noise.edge_invalid) & (u[0] < noise.edge_invalid + noise.edge_flying) & (far + jump < 50.0)
    out = np.where(fly, z + jump * (0.15 + 0.7 * u[1]), out)
    bad = ~valid | (edge & (u[0] < noise.edge_invalid)) | (u[2] < p_graze) | (u[2] > 1.0 - noise.dropout)
    bad |= edge & ~fly & (far + jump >= 50.0) & (u[0] < noise.edge_invalid + noise.edge_flying)
    mm = np.rint(out * 1000.0)
    bad |= (mm < mode.min_range * 1000.0) | (mm > mode.max_range * 1000.0)
    return np.where(bad, 0, mm).astype(np.uint16)
