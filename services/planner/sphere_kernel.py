"""The sphere model's checks compiled with numba: a batch of states, or an edge's (issue 20).

Why a compiled kernel. In numpy the sphere model (spheres.SphereScene) costs 8-15 us a state
plus a few hundred us a call, most of it the ~150 array operations' own overhead: slower than
coal's exact check (about 7 us). Compiled (``run``), the same arithmetic runs state by state
with no temporaries, 0.8-2 us a state (under 1 along edges): forward kinematics, then each
geometry's bounding ball against the obstacles and, only where it touches one, the geometry's
own spheres; then the self pairs the same way. A state stops at its first contact, and an edge
at its first touched state, in the order the caller gives (``edge_order``: the coarsest states
first, so a blocked edge is usually refused after a handful of them). Along an edge, each run of
``CHUNK`` neighbouring steps first tests its balls grown by the lever bound once against every
obstacle and self pair, and its states then test only what the grown balls touched.

Same decisions as numpy. Every test is written as spheres.py writes it, operation for
operation (the squared norms summed x, y, z; boxes and cylinders put into their frames with
the same two formulas, ``c R - t R`` for the bounding balls and ``(c - t) R`` for the spheres;
the same clip for capsules; the same ``<=``), on the same padded obstacles and the same self
pairs, so a state is called touching here when SphereScene's numpy path calls it so. Where
the two differ at all it is in the last bit of a translation (numpy's BLAS sums its 3-term
products in its own order; the rotations and cosines come out bit for bit the same): only a
contact exactly at a boundary could turn on it. The culling steps (grown balls per run, a
sphere against the other geometry's ball) only skip tests that would say "no".
tests/test_sphere_kernel.py compares both on thousands of states and edges. The grown-sphere
pass numpy's edge check takes (spheres.py, ``edge_collides``) is not needed: every state of an
edge is checked as itself, the set that pass is exact for.

Compile cost. numba is imported only when a SphereScene is built with this kernel (importing
the planner does not load it); ``run`` compiles on its first call, one signature for batches
and edges, with ``cache=True`` so that later processes load the machine code from numba's
cache (measured: 6.5-7.7 s to compile on a loaded 2-core machine, 0.3-0.4 s to load).
The planner service compiles it in its setup (rrt.warm_fast). An install whose source folder
cannot be written (the service image has a read-only root) needs ``NUMBA_CACHE_DIR`` pointed at
a writable folder (the Dockerfile does); without any writable cache location ``run`` still
compiles, in memory, in each process.
"""

from __future__ import annotations

import functools
import math
import time

import numba
import numpy as np

BATCH, EDGE = 0, 1
"""The kernel's modes: the states of a batch; the states of an edge, in a given order."""
SPHERE, CAPSULE, BOX, CYLINDER = 0, 1, 2, 3
"""Obstacle kinds, column 0 of a row of ``Kernel.obs``."""
CHUNK = 8
"""Edge states per culling step (see ``run``)."""


def _jit(fn):
    """njit with numba's on-disk cache, or without it where no cache folder can be written
    (numba refuses ``cache=True`` there, at decoration time). The helpers (a leading
    underscore) are inlined into ``run`` at numba's own level: called, they cost about twice
    as much per state (measured), mostly in reference counts of the arrays they take."""
    inline = "always" if fn.__name__.startswith("_") else "never"
    try:
        return numba.njit(cache=True, nogil=True, inline=inline)(fn)
    except RuntimeError:
        return numba.njit(cache=False, nogil=True, inline=inline)(fn)


# --- pieces ------------------------------------------------------------------------------------
#
# No array is re-bound to another name in a branch (``o = a if ... else b``): numba then
# reference-counts it on every pass with an atomic operation, which measured several times the
# arithmetic in the per-state loop (5.7 us a state against 0.5 us).


@_jit
def _frames(q, rot, trans, R, t):
    """Joint frames 0 (the base) .. 7 of one state into R (8, 3, 3), t (8, 3), as
    spheres.Kinematics.frames computes them: the parent's frame times the joint's placement,
    then the rotation about the joint's z."""
    for a in range(3):
        for b in range(3):
            R[0, a, b] = 1.0 if a == b else 0.0
        t[0, a] = 0.0
    for j in range(7):
        c = math.cos(q[j])
        s = math.sin(q[j])
        for a in range(3):
            p0, p1, p2 = R[j, a, 0], R[j, a, 1], R[j, a, 2]
            r0 = p0 * rot[j, 0, 0] + p1 * rot[j, 1, 0] + p2 * rot[j, 2, 0]
            r1 = p0 * rot[j, 0, 1] + p1 * rot[j, 1, 1] + p2 * rot[j, 2, 1]
            r2 = p0 * rot[j, 0, 2] + p1 * rot[j, 1, 2] + p2 * rot[j, 2, 2]
            t[j + 1, a] = t[j, a] + (p0 * trans[j, 0] + p1 * trans[j, 1] + p2 * trans[j, 2])
            R[j + 1, a, 0] = r0 * c + r1 * s
            R[j + 1, a, 1] = r1 * c - r0 * s
            R[j + 1, a, 2] = r2


@_jit
def _place(R, t, f, local, i, out, o):
    """out[o] = R[f] @ local[i, :3] + t[f], as spheres.py's products and sums."""
    x, y, z = local[i, 0], local[i, 1], local[i, 2]
    for a in range(3):
        out[o, a] = (R[f, a, 0] * x + R[f, a, 1] * y + R[f, a, 2] * z) + t[f, a]


@_jit
def _capsule_d2(px, py, pz, ax, ay, az):
    """Squared distance from p (relative to the segment's start) to the segment 0 -> a."""
    u = (px * ax + py * ay + pz * az) / max(ax * ax + ay * ay + az * az, 1e-18)
    u = min(max(u, 0.0), 1.0)
    ex, ey, ez = px - u * ax, py - u * ay, pz - u * az
    return ex * ex + ey * ey + ez * ez


@_jit
def _framed_d2(kind, p0, p1, p2, e0, e1, e2):
    """Squared distance from p, in a box's or cylinder's frame, to it: half sides e, or
    (radius, half length, -)."""
    if kind == BOX:
        q0 = max(abs(p0) - e0, 0.0)
        q1 = max(abs(p1) - e1, 0.0)
        q2 = max(abs(p2) - e2, 0.0)
        return q0 * q0 + q1 * q1 + q2 * q2
    radial = max(math.sqrt(p0 ** 2 + p1 ** 2) - e0, 0.0)
    axial = max(abs(p2) - e1, 0.0)
    return radial ** 2 + axial ** 2


@_jit
def _ball_near(obs, k, x, y, z, rr):
    """A geometry's bounding ball against obstacle k, as spheres._near writes it (boxes and
    cylinders: c R - t R)."""
    kind = int(obs[k, 0])
    if kind == SPHERE:
        return (x - obs[k, 1]) ** 2 + (y - obs[k, 2]) ** 2 + (z - obs[k, 3]) ** 2 <= (rr + obs[k, 4]) ** 2
    if kind == CAPSULE:
        return _capsule_d2(x - obs[k, 1], y - obs[k, 2], z - obs[k, 3], obs[k, 4], obs[k, 5],
                           obs[k, 6]) <= (rr + obs[k, 7]) ** 2
    p0 = (x * obs[k, 1] + y * obs[k, 4] + z * obs[k, 7]) - obs[k, 13]
    p1 = (x * obs[k, 2] + y * obs[k, 5] + z * obs[k, 8]) - obs[k, 14]
    p2 = (x * obs[k, 3] + y * obs[k, 6] + z * obs[k, 9]) - obs[k, 15]
    return _framed_d2(kind, p0, p1, p2, obs[k, 16], obs[k, 17], obs[k, 18]) <= rr ** 2


@_jit
def _sphere_touch(obs, k, x, y, z, rr):
    """One sphere of the arm against obstacle k, as spheres._touch_pairs writes it (boxes and
    cylinders: (c - t) R)."""
    kind = int(obs[k, 0])
    if kind == SPHERE:
        dx, dy, dz = x - obs[k, 1], y - obs[k, 2], z - obs[k, 3]
        return dx * dx + dy * dy + dz * dz <= (rr + obs[k, 4]) ** 2
    if kind == CAPSULE:
        return _capsule_d2(x - obs[k, 1], y - obs[k, 2], z - obs[k, 3], obs[k, 4], obs[k, 5],
                           obs[k, 6]) <= (rr + obs[k, 7]) ** 2
    dx, dy, dz = x - obs[k, 10], y - obs[k, 11], z - obs[k, 12]
    p0 = dx * obs[k, 1] + dy * obs[k, 4] + dz * obs[k, 7]
    p1 = dx * obs[k, 2] + dy * obs[k, 5] + dz * obs[k, 8]
    p2 = dx * obs[k, 3] + dy * obs[k, 6] + dz * obs[k, 9]
    return _framed_d2(kind, p0, p1, p2, obs[k, 16], obs[k, 17], obs[k, 18]) <= rr ** 2


@_jit
def _cull(bc, gbound, grow, scene_g, pairs, obs, cand, ncand, pcand):
    """The obstacles each scene geometry's bounding ball, grown by grow[g], touches (cand[g,
    :ncand[g]]) and the self pairs whose grown balls touch (pcand[1:1 + pcand[0]])."""
    for i in range(scene_g.shape[0]):
        g = scene_g[i]
        m = 0
        for k in range(obs.shape[0]):
            if _ball_near(obs, k, bc[g, 0], bc[g, 1], bc[g, 2], gbound[g, 3] + grow[g]):
                cand[g, m] = k
                m += 1
        ncand[g] = m
    m = 0
    for pp in range(pairs.shape[0]):
        a, b = pairs[pp, 0], pairs[pp, 1]
        dx, dy, dz = bc[a, 0] - bc[b, 0], bc[a, 1] - bc[b, 1], bc[a, 2] - bc[b, 2]
        if dx * dx + dy * dy + dz * dz <= (gbound[a, 3] + grow[a] + gbound[b, 3] + grow[b]) ** 2:
            pcand[1 + m] = pp
            m += 1
    pcand[0] = m


# --- the kernel ---------------------------------------------------------------------------------


@_jit
def run(mode, qs, qa, qb, n, order, start, limit, chunk, rot, trans, sph, g_off, gframe, gbound, lever, scene_g, pairs,
        obs, out):
    """The sphere checks of many states (see the module docstring for why they decide as
    SphereScene's numpy path does).

    mode BATCH: the states qs[p] for p >= start; out[p] = touching; returns how many touch.
    mode EDGE: the states qa + (order[p] / n)(qb - qa) for p >= start, in that order; the
    positions p of the touching ones go to out[0:count], and the scan stops once ``limit`` of
    them are found (early exit: the states after are not looked at); returns count.

    Per state: forward kinematics; each scene geometry's bounding ball against the obstacles
    and, where it touches one, the geometry's spheres against it; then each self pair's
    bounding balls and, where they touch, the pair's spheres. A state stops at its first
    contact.

    Culling (edges, ``chunk`` > 0). The positions p // chunk = j form a chunk; at the middle of
    its lowest and highest step the balls are grown by how far they can move to any of them
    (spheres.geometry_levers' bound, as the numpy edge check uses it) and tested once: an
    obstacle or a self pair those grown balls miss cannot touch any state of the chunk, so the
    chunk's states test only the rest. This only skips tests that would say "no"."""
    G, S, K, P = gframe.shape[0], sph.shape[0], obs.shape[0], pairs.shape[0]
    R = np.empty((8, 3, 3))
    t = np.empty((8, 3))
    bc = np.empty((G, 3))
    cw = np.empty((S, 3))
    done = np.zeros(G, dtype=np.bool_)
    grow = np.zeros(G)
    cand = np.empty((G, K), dtype=np.int64)
    ncand = np.zeros(G, dtype=np.int64)
    pcand = np.empty(P + 1, dtype=np.int64)
    near = np.empty(K, dtype=np.int64)
    step = np.empty(7)
    q = np.empty(7)
    cull = mode != BATCH and chunk > 0
    if not cull:  # every obstacle and every pair is a candidate
        for i in range(scene_g.shape[0]):
            for k in range(K):
                cand[scene_g[i], k] = k
            ncand[scene_g[i]] = K
        pcand[0] = P
        for pp in range(P):
            pcand[1 + pp] = pp
    else:
        for j in range(7):
            step[j] = abs(qb[j] - qa[j]) / n
    total = qs.shape[0] if mode == BATCH else order.shape[0]
    current = -1
    count = 0
    for p in range(start, total):
        if cull and p // chunk != current:
            current = p // chunk
            lo, hi = order[p], order[p]
            for pos in range(current * chunk, min(current * chunk + chunk, total)):
                lo, hi = min(lo, order[pos]), max(hi, order[pos])
            u = 0.5 * (lo + hi) / n
            for j in range(7):
                q[j] = qa[j] + u * (qb[j] - qa[j])
            _frames(q, rot, trans, R, t)
            span = 0.5 * (hi - lo)
            for g in range(G):
                _place(R, t, gframe[g], gbound, g, bc, g)
                reach = 0.0
                for j in range(7):
                    reach += lever[g, j] * step[j]
                grow[g] = span * reach
            _cull(bc, gbound, grow, scene_g, pairs, obs, cand, ncand, pcand)
        if mode == BATCH:
            for j in range(7):
                q[j] = qs[p, j]
        else:
            u = order[p] / n
            for j in range(7):
                q[j] = qa[j] + u * (qb[j] - qa[j])
        _frames(q, rot, trans, R, t)
        for g in range(G):
            _place(R, t, gframe[g], gbound, g, bc, g)
            done[g] = False
        hit = False
        # the scene: bounding ball, then the geometry's spheres against the obstacles it touches
        for i in range(scene_g.shape[0]):
            g = scene_g[i]
            m = 0
            for c in range(ncand[g]):
                k = cand[g, c]
                if _ball_near(obs, k, bc[g, 0], bc[g, 1], bc[g, 2], gbound[g, 3]):
                    near[m] = k
                    m += 1
            if m == 0:
                continue
            for s_ in range(g_off[g], g_off[g + 1]):
                _place(R, t, gframe[g], sph, s_, cw, s_)
            done[g] = True
            for c in range(m):
                for s_ in range(g_off[g], g_off[g + 1]):
                    if _sphere_touch(obs, near[c], cw[s_, 0], cw[s_, 1], cw[s_, 2], sph[s_, 3]):
                        hit = True
                        break
                if hit:
                    break
            if hit:
                break
        # the self pairs: bounding balls, then the two geometries' spheres
        c = 0
        while not hit and c < pcand[0]:
            pp = pcand[1 + c]
            c += 1
            a, b = pairs[pp, 0], pairs[pp, 1]
            dx, dy, dz = bc[a, 0] - bc[b, 0], bc[a, 1] - bc[b, 1], bc[a, 2] - bc[b, 2]
            if dx * dx + dy * dy + dz * dz > (gbound[a, 3] + gbound[b, 3]) ** 2:
                continue
            for g in (a, b):
                if not done[g]:
                    for s_ in range(g_off[g], g_off[g + 1]):
                        _place(R, t, gframe[g], sph, s_, cw, s_)
                    done[g] = True
            for sa in range(g_off[a], g_off[a + 1]):
                # a sphere that misses b's bounding ball misses every sphere of b
                dx, dy, dz = cw[sa, 0] - bc[b, 0], cw[sa, 1] - bc[b, 1], cw[sa, 2] - bc[b, 2]
                if dx * dx + dy * dy + dz * dz > (sph[sa, 3] + gbound[b, 3]) ** 2:
                    continue
                for sb in range(g_off[b], g_off[b + 1]):
                    dx, dy, dz = cw[sa, 0] - cw[sb, 0], cw[sa, 1] - cw[sb, 1], cw[sa, 2] - cw[sb, 2]
                    if dx * dx + dy * dy + dz * dz <= (sph[sa, 3] + sph[sb, 3]) ** 2:
                        hit = True
                        break
                if hit:
                    break
        if mode == BATCH:
            out[p] = hit
            count += hit
        elif hit:
            out[count] = p
            count += 1
            if count >= limit:
                break
    return count


# --- the packed model ------------------------------------------------------------------------


def pack_obstacles(ob) -> np.ndarray:
    """spheres.Obstacles as one array, a row per obstacle in _near's order (spheres, capsules,
    boxes, cylinders): kind, then a sphere's centre and radius; a capsule's start, its axis
    (b - a, as spheres.py computes it) and radius; a box's or cylinder's rotation (row-major),
    position, position times rotation (spheres.py's own einsum, so the same bits) and half
    sides, or radius and half length."""
    rows = []
    for c, r in zip(ob.sphere_c, ob.sphere_r, strict=True):
        rows.append([SPHERE, *c, r])
    ab = ob.capsule_b - ob.capsule_a
    for a, d, r in zip(ob.capsule_a, ab, ob.capsule_r, strict=True):
        rows.append([CAPSULE, *a, *d, r])
    box_off, cyl_off = ob.box_offset.reshape(-1, 3), ob.cyl_offset.reshape(-1, 3)
    for R, t, off, h in zip(ob.box_R, ob.box_t, box_off, ob.box_half, strict=True):
        rows.append([BOX, *R.ravel(), *t, *off, *h])
    for R, t, off, r, h in zip(ob.cyl_R, ob.cyl_t, cyl_off, ob.cyl_r, ob.cyl_half, strict=True):
        rows.append([CYLINDER, *R.ravel(), *t, *off, r, h, 0.0])
    out = np.zeros((len(rows), 19))
    for i, row in enumerate(rows):
        out[i, :len(row)] = row
    return out


class Kernel:
    """One SphereScene's arrays packed for ``run``: its spheres (grouped by geometry), the
    geometries' bounding balls, frames and levers, the scene geometries, the self pairs, the
    joint placements and the obstacles. Built from the scene's own numpy arrays, so both paths
    check the very same model."""

    def __init__(self, scene):
        arm, kin = scene.arm, scene.kin

        def own(x, dtype=float):  # a writable copy: numba compiles again for read-only arrays
            return np.array(x, dtype=dtype, order="C", copy=True)

        order = scene._g_members  # sphere indices grouped by geometry
        self.sph = own(np.column_stack([arm.local[order], arm.radius[order]]))
        self.g_off = own(np.r_[0, np.cumsum(scene._g_count)], np.int64)
        self.gframe = own(arm.bound_frame, np.int64)
        self.gbound = own(np.column_stack([arm.bound_local, arm.bound_radius]))
        self.lever = own(scene.lever)
        self.scene_g = own(scene._scene_geoms, np.int64)
        self.pairs = own(np.reshape(scene._pairs, (-1, 2)), np.int64)
        self.rot = own(kin.rot)
        self.trans = own(kin.trans)
        self.obs = pack_obstacles(scene.obstacles)
        self._model = (self.rot, self.trans, self.sph, self.g_off, self.gframe, self.gbound, self.lever, self.scene_g,
                       self.pairs, self.obs)

    def collides(self, qs: np.ndarray) -> np.ndarray:
        """(N,) True where the spheres of qs[n] (N, 7) touch."""
        qs = np.array(qs, dtype=float, order="C", copy=True).reshape(-1, 7)
        out = np.empty(len(qs), dtype=np.int64)
        run(BATCH, qs, _NO_Q, _NO_Q, 1, _NO_ORDER, 0, 0, 0, *self._model, out)
        return out.astype(bool)

    def touches(self, qa: np.ndarray, qb: np.ndarray, n: int, order: np.ndarray, start: int, limit: int,
                out: np.ndarray, chunk: int = CHUNK) -> int:
        """The positions p >= start in ``order`` (int64 steps in 1..n; ``edge_order(n)`` is the
        fastest) whose states on qa -> qb the spheres call touching, the first ``limit`` of them
        into out (int64, at least ``limit`` long); returns how many. Culling takes ``chunk``
        positions at a time (0: none). The hot path: nothing is converted, so every array must
        be writable and C-contiguous, qa and qb float64 (numba compiles anew for other types)."""
        return run(EDGE, _NO_QS, qa, qb, n, order, start, limit, chunk, *self._model, out)

    def edge_collides(self, qa, qb, n: int, chunk: int = CHUNK) -> np.ndarray:
        """Steps k in 1..n of the states qa + (k / n)(qb - qa) the spheres call touching,
        ascending (SphereScene.edge_collides' answer)."""
        qa, qb = np.array(qa, dtype=float, copy=True), np.array(qb, dtype=float, copy=True)
        n = int(n)
        steps = np.arange(1, n + 1, dtype=np.int64)
        out = np.empty(max(n, 1), dtype=np.int64)
        return steps[out[:self.touches(qa, qb, n, steps, 0, n, out, chunk)]]


@functools.lru_cache(maxsize=4096)
def edge_order(n: int, chunk: int = CHUNK) -> np.ndarray:
    """The steps 1..n of an edge in the order ``Kernel.first`` takes them best: the ``chunk``
    coarsest first (the goal end n, then bisection order: a blocked edge is usually refused by
    one of them), then the rest in runs of ``chunk`` neighbouring steps (culled together), the
    runs coarse first (bit-reversed run index), a shorter last run last (so that runs start at
    multiples of ``chunk``). Cached: the array is shared between calls, never to be written
    (it stays writable: numba compiles anew for read-only arrays)."""
    n = int(n)
    steps = np.arange(1, n + 1, dtype=np.int64)
    interior = _coarse_first(steps[:-1])
    if n <= chunk:
        out = np.r_[n, interior]
    else:
        coarse = np.r_[n, interior[:chunk - 1]]
        taken = np.zeros(n + 1, dtype=bool)
        taken[coarse] = True
        rest = steps[~taken[1:]]
        whole = len(rest) // chunk
        runs = rest[:whole * chunk].reshape(whole, chunk)[_coarse_first(np.arange(1, whole + 1)) - 1]
        out = np.r_[coarse, runs.ravel(), rest[whole * chunk:]]
    return out


def _coarse_first(values: np.ndarray) -> np.ndarray:
    """Positive integers sorted by their bit-reversed binary (coarse first), as
    rrt._bisection_order orders an edge's interior steps."""
    if len(values) <= 1:
        return values
    bits = int(values.max()).bit_length()
    key = np.zeros(len(values), dtype=np.int64)
    for b in range(bits):
        key |= ((values >> b) & 1) << (bits - 1 - b)
    return values[np.argsort(key, kind="stable")]


_NO_QS = np.zeros((0, 7))
_NO_Q = np.zeros(7)
_NO_ORDER = np.zeros(0, dtype=np.int64)


def warm() -> float:
    """Compile the kernel now, or load it from numba's cache; returns the seconds that took.
    One compiled signature serves batches and edges alike. A process that must not pay this
    on its first fast plan (the planner service) calls it at start."""
    from handover.services.planner.spheres import SphereScene

    kernel = Kernel(SphereScene.from_primitives(spheres=[((0.5, 0.0, 0.5), 0.05)], kernel="numpy"))
    t0 = time.perf_counter()
    kernel.collides(np.zeros((1, 7)))
    kernel.edge_collides(np.zeros(7), np.ones(7), 2)
    return time.perf_counter() - t0
