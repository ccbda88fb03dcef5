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
from functools import lru_cache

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


def _ellipsoid_bounds(c: np.ndarray, R: np.ndarray, radii: np.ndarray, intr: Intrinsics):
    """Exact pixel bounds of ellipsoids' images: the planes x = m z (and y = m z) through the
    camera tangent to the ellipsoid, (n . c)^2 = n^T S n with S = R diag(r^2) R^T. An
    ellipsoid not wholly in front of the camera (cz^2 <= S_zz) falls back to its bounding
    sphere's bounds."""
    if len(c) == 0:
        return (np.zeros(0),) * 4
    S = np.einsum("nij,nj,nkj->nik", R, radii * radii, R)
    cz = c[:, 2]
    a = cz * cz - S[:, 2, 2]
    ok = (a > 1e-9) & (cz > 0)
    out = []
    for i, (f, cc) in enumerate(((intr.fx, intr.cx), (intr.fy, intr.cy))):
        b = c[:, i] * cz - S[:, i, 2]
        disc = np.sqrt(np.maximum(b * b - np.where(ok, a, 1.0) * (c[:, i] ** 2 - S[:, i, i]), 0.0))
        den = np.where(ok, a, 1.0)
        out += [f * (b - disc) / den + cc, f * (b + disc) / den + cc]
    sph = _sphere_bounds(c, radii.max(axis=1), intr)
    return tuple(np.where(ok, o, s) for o, s in zip(out, sph))


_BOX_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


def _box_bounds(c: np.ndarray, R: np.ndarray, half: np.ndarray, intr: Intrinsics):
    """Pixel bounds of boxes' images: of their eight projected corners (the image of a convex
    shape in front of the camera is the convex hull of its corners' images), or of the
    bounding sphere when a corner is not in front of the camera."""
    if len(c) == 0:
        return (np.zeros(0),) * 4
    corners = c[:, None, :] + np.einsum("nij,nkj->nki", R, _BOX_CORNERS[None] * half[:, None, :])  # (n, 8, 3)
    z = corners[..., 2]
    ok = (z > 1e-6).all(axis=1)
    zs = np.where(ok[:, None], z, 1.0)
    u = intr.fx * corners[..., 0] / zs + intr.cx
    v = intr.fy * corners[..., 1] / zs + intr.cy
    sph = _sphere_bounds(c, np.linalg.norm(half, axis=1), intr)
    tight = (u.min(axis=1), u.max(axis=1), v.min(axis=1), v.max(axis=1))
    return tuple(np.where(ok, t, s) for t, s in zip(tight, sph))


def _bounds(p: Primitives, intr: Intrinsics):
    """Pixel bounds of every primitive: capsules (the union of their end spheres' images, which
    is exact: a capsule is the convex hull of its end spheres), ellipsoids (exact) and boxes
    (their corners). Order: capsules, ellipsoids, boxes."""
    ua = _sphere_bounds(p.cap_a, p.cap_r, intr)
    ub = _sphere_bounds(p.cap_b, p.cap_r, intr)
    ue = _ellipsoid_bounds(p.ell_c, p.ell_R, p.ell_r, intr)
    ubx = _box_bounds(p.box_c, p.box_R, p.box_h, intr)
    u0 = np.concatenate([np.minimum(ua[0], ub[0]), ue[0], ubx[0]])
    u1 = np.concatenate([np.maximum(ua[1], ub[1]), ue[1], ubx[1]])
    v0 = np.concatenate([np.minimum(ua[2], ub[2]), ue[2], ubx[2]])
    v1 = np.concatenate([np.maximum(ua[3], ub[3]), ue[3], ubx[3]])
    return u0, u1, v0, v1


# --------------------------------------------------------------------------------------------
# Ray-primitive intersections. Rays are (dx, dy, 1); for boxes and ellipsoids the per-pixel
# terms are separable (a column term plus a row term), so they are formed on the (rows, cols)
# grid by broadcasting instead of being gathered pixel by pixel.


def _capsule_consts(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Per-capsule terms of the ray-capsule quadratic that do not depend on the ray, (11, n):
    ba (3), a (3), |ba|^2, -ba.a, the cylinder's constant term, and |c|^2 - r^2 of both end
    spheres. Computed once per capsule, not once per (pixel, capsule) pair."""
    ba = b - a
    baba = ba[:, 0] * ba[:, 0] + ba[:, 1] * ba[:, 1] + ba[:, 2] * ba[:, 2]
    aba = a[:, 0] * ba[:, 0] + a[:, 1] * ba[:, 1] + a[:, 2] * ba[:, 2]
    aa = a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1] + a[:, 2] * a[:, 2]
    baoa = -aba
    rr = r * r
    qc = baba * aa - baoa * baoa - rr * baba
    return np.stack([ba[:, 0], ba[:, 1], ba[:, 2], a[:, 0], a[:, 1], a[:, 2], baba, baoa, qc, aa - rr, aa + 2 * aba + baba - rr])


def _hit_capsules(dx, dy, k):
    """Nearest positive hit of rays (dx, dy, 1) with capsules, per pair; ``k`` holds each
    pair's :func:`_capsule_consts` column. The infinite cylinder contains the capsule, so a
    ray that misses it misses the capsule, and its first hit is the capsule's when it lies
    between the end planes; only the remaining pairs (near the ends) test the end spheres."""
    ba0, ba1, ba2, a0, a1, a2, baba, baoa, qc, csa, csb = k
    dd = dx * dx + dy * dy + 1.0
    bard = ba0 * dx + ba1 * dy + ba2
    da = a0 * dx + a1 * dy + a2  # d . a
    qa = baba * dd - bard * bard
    qb = -baba * da - baoa * bard
    h = qb * qb - qa * qc
    cyl = h >= 0
    ok = cyl & (qa > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-qb - np.sqrt(np.where(ok, h, 0.0))) / np.where(ok, qa, 1.0)
    y = baoa + t * bard
    body = ok & (y > 0) & (y < baba) & (t > 0)
    best = np.where(body, t, np.inf)
    rest = np.flatnonzero(cyl & ~body)
    if len(rest):
        ddr, dar = dd[rest], da[rest]
        tb = best[rest]
        for bs, cs in ((dar, csa[rest]), (dar + bard[rest], csb[rest])):
            hs = bs * bs - ddr * cs
            oks = hs >= 0
            ts = (bs - np.sqrt(np.where(oks, hs, 0.0))) / ddr
            tb = np.minimum(tb, np.where(oks & (ts > 0), ts, np.inf))
        best[rest] = tb
    return best


def _hit_ellipsoid(rx, ry, c, R, radii):
    """Hits of the ray grid rows ``ry`` x columns ``rx`` with one ellipsoid, (len(ry), len(rx))."""
    o = -(R.T @ c) / radii  # camera origin in the unit-sphere frame
    M = R.T / radii[:, None]
    lx = [(M[i, 0] * rx)[None, :] + (M[i, 1] * ry)[:, None] + M[i, 2] for i in range(3)]
    A = lx[0] * lx[0] + lx[1] * lx[1] + lx[2] * lx[2]
    B = o[0] * lx[0] + o[1] * lx[1] + o[2] * lx[2]
    C = o @ o - 1.0
    h = B * B - A * C
    ok = h >= 0
    t = (-B - np.sqrt(np.where(ok, h, 0.0))) / A
    return np.where(ok & (t > 0), t, np.inf)


def _hit_box(rx, ry, c, R, half):
    """Hits of the ray grid rows ``ry`` x columns ``rx`` with one box (slab method in the box
    frame). A ray parallel to a slab gets 1/0 = inf, whose products with the slab's two
    offsets are -inf/+inf inside it and equal infinities outside, which the min/max below
    turn into "always" and "never" without a special case."""
    o = -(R.T @ c)
    tmin = tmax = None
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / ((R[0, k] * rx)[None, :] + (R[1, k] * ry)[:, None] + R[2, k])
            t1 = (-half[k] - o[k]) * inv
            t2 = (half[k] - o[k]) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            tmin = lo if tmin is None else np.maximum(tmin, lo)
            tmax = hi if tmax is None else np.minimum(tmax, hi)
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


@lru_cache(maxsize=32)
def _ray_table(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Ray slopes (u - cx)/fx of every column and (v - cy)/fy of every row, computed once per
    set of intrinsics (read-only; every render slices them)."""
    rx = (np.arange(intr.width, dtype=float) - intr.cx) / intr.fx
    ry = (np.arange(intr.height, dtype=float) - intr.cy) / intr.fy
    rx.setflags(write=False)
    ry.setflags(write=False)
    return rx, ry


def _cast(p: Primitives, intr: Intrinsics, us: np.ndarray, vs: np.ndarray, rx: np.ndarray | None = None, ry: np.ndarray | None = None) -> np.ndarray:
    """Nearest hit depth on the pixel grid us x vs (rows vs, columns us); inf where none.
    ``rx``/``ry`` are the grid's ray slopes when the caller has them."""
    H, W = len(vs), len(us)
    zbuf = np.full((H, W), np.inf)
    n = len(p)
    if n == 0 or H == 0 or W == 0:
        return zbuf
    if rx is None:
        rx = (us - intr.cx) / intr.fx
        ry = (vs - intr.cy) / intr.fy
    bu0, bu1, bv0, bv1 = _bounds(p, intr)
    # grid index ranges [i0, i1) of each primitive's box (us, vs are increasing)
    i0 = np.searchsorted(us, bu0, "left")
    i1 = np.searchsorted(us, bu1, "right")
    j0 = np.searchsorted(vs, bv0, "left")
    j1 = np.searchsorted(vs, bv1, "right")
    w = np.maximum(i1 - i0, 0)
    h = np.maximum(j1 - j0, 0)
    sizes = w * h
    # capsules: every (pixel, capsule) pair of all bounding boxes in one batch
    nc = len(p.cap_r)
    sel = np.flatnonzero(sizes[:nc] > 0)
    if len(sel):
        sz = sizes[sel]
        prim = np.repeat(sel, sz)
        local = np.arange(int(sz.sum())) - np.repeat(np.cumsum(sz) - sz, sz)
        ww = w[prim]
        row = local // ww
        gi = i0[prim] + (local - row * ww)
        gj = j0[prim] + row
        k = _capsule_consts(p.cap_a[sel], p.cap_b[sel], p.cap_r[sel])
        t = _hit_capsules(rx[gi], ry[gj], k[:, np.repeat(np.arange(len(sel)), sz)])
        hit = np.flatnonzero(t < np.inf)
        np.minimum.at(zbuf.reshape(-1), gj[hit] * W + gi[hit], t[hit])
    # ellipsoids and boxes: few and large, one at a time over their pixel box
    ne = len(p.ell_r)
    for kk in np.flatnonzero(sizes[nc:] > 0):
        g = nc + kk
        sub_u, sub_v = slice(i0[g], i1[g]), slice(j0[g], j1[g])
        if kk < ne:
            t = _hit_ellipsoid(rx[sub_u], ry[sub_v], p.ell_c[kk], p.ell_R[kk], p.ell_r[kk])
        else:
            b = kk - ne
            t = _hit_box(rx[sub_u], ry[sub_v], p.box_c[b], p.box_R[b], p.box_h[b])
        view = zbuf[sub_v, sub_u]
        np.minimum(view, t, out=view)
    return zbuf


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
    rx_all, ry_all = _ray_table(intr)
    rx, ry = rx_all[u0:u1], ry_all[v0:v1]
    if coarse_beyond is None:
        z = _cast(prims, intr, us, vs, rx, ry)
    else:
        far = _min_depth(prims) > coarse_beyond
        nc, ne = len(prims.cap_r), len(prims.ell_r)
        near_p = prims.select(~far[:nc], ~far[nc : nc + ne], ~far[nc + ne :])
        far_p = prims.select(far[:nc], far[nc : nc + ne], far[nc + ne :])
        z = _cast(near_p, intr, us, vs, rx, ry)
        if len(far_p):
            s = 4
            cu = us[::s] + 0.5 * (s - 1)
            cv = vs[::s] + 0.5 * (s - 1)
            zc = _cast(far_p, intr, cu, cv)
            zc = np.repeat(np.repeat(zc, s, axis=0), s, axis=1)[: len(vs), : len(us)]
            np.minimum(z, zc, out=z)
    out = z.astype(np.float32)
    out[z == np.inf] = 0.0
    return out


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


@lru_cache(maxsize=32)
def _ray_norm2(intr: Intrinsics) -> np.ndarray:
    """|(rx, ry, 1)|^2 of every pixel's ray, once per set of intrinsics (read-only)."""
    rx, ry = _ray_table(intr)
    n2 = rx[None, :] * rx[None, :] + ry[:, None] * ry[:, None] + 1.0
    n2.setflags(write=False)
    return n2


def _largest_jump(far: np.ndarray) -> np.ndarray:
    """Per pixel, the depth step to the 4-neighbour (up, down, left, right; the image border
    repeats itself) with the largest magnitude, signed (neighbour minus pixel); the first of
    equal steps in that order wins."""
    H, W = far.shape
    dv = far[1:] - far[:-1]  # down-step of row i = dv[i], up-step of row i + 1 = -dv[i]
    dh = far[:, 1:] - far[:, :-1]
    jump = np.zeros_like(far)
    jump[1:] = -dv
    mag = np.abs(jump)
    for d, sl in ((dv, np.s_[:-1]), (dh, np.s_[:, :-1]), (-dh, np.s_[:, 1:])):
        j, m = jump[sl], mag[sl]
        a = np.abs(d)
        take = a > m
        np.copyto(j, d, where=take)
        np.copyto(m, a, where=take)
    return jump


def sensor_noise(z: np.ndarray, intr: Intrinsics, mode: DepthMode, rng: np.random.Generator, roi=None, noise: NoiseModel = AZURE_KINECT_NOISE) -> np.ndarray:
    """Turn an ideal depth image (metres, 0 = no return; the full image or ``roi``) into what
    the sensor reports: uint16 millimetres, 0 = invalid.

    Written for speed (it runs once per dataset sample): each image-sized quantity is formed
    once, the discontinuity terms are evaluated only at the (few) discontinuity pixels, and the
    per-ray norms come from a per-intrinsics cache."""
    z = np.asarray(z, dtype=np.float32)
    u0, v0, u1, v1 = _check_roi(roi, intr)
    if z.shape != (v1 - v0, u1 - u0):
        raise ValueError(f"depth shape {z.shape} does not match roi {(u0, v0, u1, v1)}")
    H, W = z.shape
    valid = z > 0
    far = np.where(valid, z, np.float32(100.0))  # no return reads as very far
    jump = _largest_jump(far)
    # discontinuities: a neighbour farther or nearer than jump_abs + jump_rel * (nearer depth)
    edge = np.abs(jump) > noise.jump_abs + noise.jump_rel * np.minimum(far, far + jump)
    edge &= valid
    # grazing angle from the local depth slope (central differences; one-sided at the border,
    # undefined next to an invalid pixel)
    zn = np.where(valid, z, np.float32(np.nan))
    zd = np.where(valid, z, np.float32(1.0))
    gx = np.empty_like(z)
    gy = np.empty_like(z)
    if W > 1:
        gx[:, 1:-1] = zn[:, 2:] - zn[:, :-2]
        gx[:, 0] = zn[:, 1] - zn[:, 0]
        gx[:, -1] = zn[:, -1] - zn[:, -2]
    else:
        gx[:] = 0.0
    if H > 1:
        gy[1:-1] = zn[2:] - zn[:-2]
        gy[0] = zn[1] - zn[0]
        gy[-1] = zn[-1] - zn[-2]
    else:
        gy[:] = 0.0
    gx *= np.float32(0.5 * intr.fx)
    gx /= zd
    gy *= np.float32(0.5 * intr.fy)
    gy /= zd
    rx_all, ry_all = _ray_table(intr)
    rx, ry = rx_all[None, u0:u1], ry_all[v0:v1, None]
    with np.errstate(invalid="ignore"):
        dot = np.abs(1.0 - gx * rx - gy * ry)
        cos_inc = dot / np.sqrt((gx * gx + gy * gy + 1.0) * _ray_norm2(intr)[v0:v1, u0:u1])
    c0, c1 = np.cos(np.deg2rad(noise.grazing_start_deg)), np.cos(np.deg2rad(noise.grazing_full_deg))
    u = rng.random((3, H, W), dtype=np.float32)
    out = z + rng.standard_normal((H, W), dtype=np.float32) * (noise.sigma0 + noise.sigma_slope * np.maximum(z - 0.5, 0.0))
    # grazing (NaN slopes compare false: no grazing loss next to an invalid pixel) and dropout
    with np.errstate(invalid="ignore"):
        bad = (u[2] < (c0 - cos_inc) / (c0 - c1)) | (u[2] > 1.0 - noise.dropout)
    bad |= ~valid
    # discontinuity pixels: invalid, flying (between the two surfaces) or kept
    e = np.flatnonzero(edge)
    if len(e):
        ue = u[0].reshape(-1)[e]
        je = jump.reshape(-1)[e]
        other_valid = far.reshape(-1)[e] + je < 50.0
        fly = (ue >= noise.edge_invalid) & (ue < noise.edge_invalid + noise.edge_flying)
        kill = (ue < noise.edge_invalid) | (fly & ~other_valid)
        fly &= other_valid
        f = e[fly]
        out.reshape(-1)[f] = z.reshape(-1)[f] + je[fly] * (0.15 + 0.7 * u[1].reshape(-1)[f])
        bad.reshape(-1)[e[kill]] = True
    mm = np.rint(out * 1000.0)
    bad |= (mm < mode.min_range * 1000.0) | (mm > mode.max_range * 1000.0)
    mm[bad] = 0
    return mm.astype(np.uint16)
