"""The planner's small hot loops compiled with numba (issue 20, "the planner, fast"): the
Panda's TCP forward kinematics, the IK's Newton loop, the approach's on-the-line test and the
gripper check's broad phase.

Why. A grasp request runs about a thousand IK iterations (every candidate's grasp and
standoff from up to six seeds, then every 1 cm step of the approaches), a few hundred TCP
checks along the approach's reduced segments and some 70 gripper-alone tests. Through
pinocchio's Python bindings and numpy each IK iteration cost about 25 us, nearly all of it
the crossing into C++ and back (five calls, each making numpy arrays and SE3 objects), where
the arithmetic of a 7-joint chain is about a microsecond; the other two were numpy
per-operation overhead in the same way. Here one call runs a whole seed to convergence (or a
whole segment, or a whole gripper pose).

Same arithmetic as pinocchio. The chain is read from ``load_panda().model`` (each joint's
placement, all seven revolute about their z, and the TCP frame's placement on joint 7), so
there is one robot description. ``converge`` is ``ik.IKSolver``'s damped least-squares loop
step for step: the error is pinocchio's ``log6`` of the TCP's pose relative to the target,
the Jacobian ``-Jlog6(iMd^-1) J_local`` with pinocchio's ``Jlog3``/``Jlog6`` formulas and
Taylor thresholds, the same damping, step clip, clamping and stall rule. It differs from
pinocchio only in the order of floating-point sums (and pinocchio's log3 re-orthonormalizes
its rotation first, which changes nothing for the orthonormal products here but a trace a
rounding above 3, clamped below), so from the same seed both take the same number of steps
to the same solution, within 1e-10 rad on the tests' random reachable poses
(tests/test_planner_speed.py). Rotations near pi use pinocchio's singular branch (the
largest diagonal element's axis). ``segment_on_line`` is approach._tcp_ok's test and
``gripper_near`` scene.GripperCheck's bounding spheres against the obstacles' boxes, formula
for formula; coal still decides every pair they pass.

Importing this module loads numba, which importing the planner must not
(tests/test_sphere_kernel.py): its users import it where they are built or first called.
Compile cost: ``cache=True`` as in sphere_kernel.py, so the first process compiles (several
seconds on a loaded 2-core machine) and later ones load the machine code; ``warm`` does it at
once, and IKSolver calls it when built, outside any request's budget.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

EPS = float(np.finfo(float).eps)
PREC2 = EPS ** (1.0 / 3.0)
"""pinocchio's TaylorSeriesExpansion precision<2>: eps^(1/3)."""
PREC3 = EPS ** (1.0 / 4.0)
"""pinocchio's TaylorSeriesExpansion precision<3>: eps^(1/4)."""


def _jit(fn):
    """njit with numba's on-disk cache, or without it where no cache folder can be written.
    The Taylor branches below never divide by a zero they do not use, but ``error_model
    "numpy"`` also spares every division numba's zero test."""
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:
        return numba.njit(cache=False, nogil=True, error_model="numpy")(fn)


@functools.cache
def chain() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(joint rotations (7, 3, 3), joint translations (7, 3), TCP rotation (3, 3), TCP
    translation (3,)): the arm model's placements, each relative to its parent joint."""
    from handover.shared.panda import load_panda

    panda = load_panda()
    model = panda.model
    if model.nq != 7 or any(model.joints[j].shortname() != "JointModelRZ" or model.parents[j] != j - 1
                            for j in range(1, 8)):
        raise RuntimeError("the compiled kinematics expect a chain of seven revolute-z joints")
    frame = model.frames[panda.tcp_frame]
    if frame.parentJoint != 7:
        raise RuntimeError("the compiled kinematics expect the TCP frame on joint 7")
    JR = np.array([model.jointPlacements[j].rotation for j in range(1, 8)])
    Jp = np.array([model.jointPlacements[j].translation for j in range(1, 8)])
    return JR, Jp, np.array(frame.placement.rotation), np.array(frame.placement.translation)


@_jit
def _fk(q, JR, Jp, FR, Fp, axes, origins, Rf, pf):
    """Forward kinematics into the given buffers: each joint's axis and origin in the base
    frame (for the Jacobian), and the TCP's rotation Rf and position pf."""
    R = np.eye(3)
    p = np.zeros(3)
    M = np.empty((3, 3))
    for j in range(7):
        for r in range(3):
            p[r] += R[r, 0] * Jp[j, 0] + R[r, 1] * Jp[j, 1] + R[r, 2] * Jp[j, 2]
        for r in range(3):
            for c in range(3):
                M[r, c] = R[r, 0] * JR[j, 0, c] + R[r, 1] * JR[j, 1, c] + R[r, 2] * JR[j, 2, c]
        cq, sq = math.cos(q[j]), math.sin(q[j])
        for r in range(3):
            R[r, 0] = M[r, 0] * cq + M[r, 1] * sq
            R[r, 1] = -M[r, 0] * sq + M[r, 1] * cq
            R[r, 2] = M[r, 2]
            axes[j, r] = R[r, 2]
            origins[j, r] = p[r]
    for r in range(3):
        pf[r] = p[r] + R[r, 0] * Fp[0] + R[r, 1] * Fp[1] + R[r, 2] * Fp[2]
        for c in range(3):
            Rf[r, c] = R[r, 0] * FR[0, c] + R[r, 1] * FR[1, c] + R[r, 2] * FR[2, c]


@_jit
def tcp(q, JR, Jp, FR, Fp):
    """The TCP's pose (4x4) at q: shared.panda.tcp_pose without the bindings."""
    axes = np.empty((7, 3))
    origins = np.empty((7, 3))
    Rf = np.empty((3, 3))
    pf = np.empty(3)
    _fk(q, JR, Jp, FR, Fp, axes, origins, Rf, pf)
    T = np.eye(4)
    T[:3, :3] = Rf
    T[:3, 3] = pf
    return T


@_jit
def _theta_axis(i0, val, R):
    """pinocchio's internal::compute_theta_axis<i0> (log3 near pi): (angle, unit axis)."""
    i1 = (i0 + 1) % 3
    i2 = (i0 + 2) % 3
    s = math.sqrt(val + EPS + EPS * EPS) * (1.0 if R[i2, i1] >= R[i1, i2] else -1.0)
    axis = np.empty(3)
    axis[i0] = s / 2.0
    axis[i1] = 1.0 / (2.0 * s) * (R[i1, i0] + R[i0, i1])
    axis[i2] = 1.0 / (2.0 * s) * (R[i2, i0] + R[i0, i2])
    w = 1.0 / (2.0 * s) * (R[i2, i1] - R[i1, i2])
    n = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    return 2.0 * math.atan2(n, w), axis / n


@_jit
def _log3(R, out):
    """pinocchio's log3: writes the rotation vector into out, returns theta."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cos_value = (tr - 1.0) / 2.0
    a0 = 0.5 * (R[2, 1] - R[1, 2])
    a1 = 0.5 * (R[0, 2] - R[2, 0])
    a2 = 0.5 * (R[1, 0] - R[0, 1])
    if cos_value < -1.0 + PREC2:  # the singular branch: theta near pi
        v0 = 2.0 * R[0, 0] - tr + 1.0
        v1 = 2.0 * R[1, 1] - tr + 1.0
        v2 = 2.0 * R[2, 2] - tr + 1.0
        if v0 >= v1:
            i0 = 0 if v0 >= v2 else 2
        else:
            i0 = 1 if v1 >= v2 else 2
        val = v0 if i0 == 0 else (v1 if i0 == 1 else v2)
        theta, axis = _theta_axis(i0, val, R)
        out[0], out[1], out[2] = theta * axis[0], theta * axis[1], theta * axis[2]
        return theta
    # a product of rotations can have a trace a rounding above 3 (pinocchio re-orthonormalizes
    # first): the clamp keeps the root real, theta is then eps as for the exact identity
    acos_expansion = math.sqrt(max(0.0, 2.0 * (1.0 - cos_value)) + EPS * EPS)
    if tr <= 3.0 - PREC2:
        theta = math.acos(cos_value) if tr >= -1.0 + PREC2 else math.pi - acos_expansion
    else:
        theta = acos_expansion
    n2 = a0 * a0 + a1 * a1 + a2 * a2
    t = theta / math.sin(theta) if theta >= PREC2 else 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0
    out[0], out[1], out[2] = t * a0, t * a1, t * a2
    return theta


@_jit
def _log6(R, p, err, w):
    """pinocchio's log6 of (R, p) into err (linear, angular); w is scratch (3,)."""
    theta = _log3(R, w)
    a0 = 0.5 * (R[2, 1] - R[1, 2])
    a1 = 0.5 * (R[0, 2] - R[2, 0])
    a2 = 0.5 * (R[1, 0] - R[0, 1])
    t2 = a0 * a0 + a1 * a1 + a2 * a2
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr >= 3.0 - PREC2:
        alpha = 1.0 - t2 / 12.0 - t2 * t2 / 720.0
        beta = 1.0 / 12.0 + t2 / 720.0
    else:
        st, ct = math.sin(theta), math.cos(theta)
        alpha = theta * st / (2.0 * (1.0 - ct))
        beta = 1.0 / (theta * theta) - st / (2.0 * theta * (1.0 - ct))
    wp = w[0] * p[0] + w[1] * p[1] + w[2] * p[2]
    err[0] = alpha * p[0] - 0.5 * (w[1] * p[2] - w[2] * p[1]) + beta * wp * w[0]
    err[1] = alpha * p[1] - 0.5 * (w[2] * p[0] - w[0] * p[2]) + beta * wp * w[1]
    err[2] = alpha * p[2] - 0.5 * (w[0] * p[1] - w[1] * p[0]) + beta * wp * w[2]
    err[3], err[4], err[5] = w[0], w[1], w[2]


@_jit
def _jlog3(theta, w, A):
    """pinocchio's Jlog3 into A (3x3)."""
    if theta < PREC3:
        alpha = 1.0 / 12.0 + theta * theta / 720.0
        diag = 0.5 * (2.0 - theta * theta / 6.0)
    else:
        st_1mct = math.sin(theta) / (1.0 - math.cos(theta))
        alpha = 1.0 / (theta * theta) - st_1mct / (2.0 * theta)
        diag = 0.5 * (theta * st_1mct)
    for r in range(3):
        for c in range(3):
            A[r, c] = alpha * w[r] * w[c]
        A[r, r] += diag
    A[0, 1] -= 0.5 * w[2]
    A[0, 2] += 0.5 * w[1]
    A[1, 0] += 0.5 * w[2]
    A[1, 2] -= 0.5 * w[0]
    A[2, 0] -= 0.5 * w[1]
    A[2, 1] += 0.5 * w[0]


@_jit
def _jlog6(R, p, out, w, A, C):
    """pinocchio's Jlog6 of (R, p) into out (6x6); w (3,), A and C (3, 3) are scratch."""
    t = _log3(R, w)
    _jlog3(t, w, A)
    t2 = t * t
    if t < PREC3:
        beta = 1.0 / 12.0 + t2 / 720.0
        bdot = 1.0 / 360.0
    else:
        tinv = 1.0 / t
        t2inv = tinv * tinv
        st, ct = math.sin(t), math.cos(t)
        inv_2_2ct = 1.0 / (2.0 * (1.0 - ct))
        beta = t2inv - st * tinv * inv_2_2ct
        bdot = -2.0 * t2inv * t2inv + (1.0 + st * tinv) * t2inv * inv_2_2ct
    wTp = w[0] * p[0] + w[1] * p[1] + w[2] * p[2]
    for r in range(3):
        v = (bdot * wTp) * w[r] - (t2 * bdot + 2.0 * beta) * p[r]
        for c in range(3):
            C[r, c] = v * w[c] + beta * w[r] * p[c]
        C[r, r] += wTp * beta
    C[0, 1] -= 0.5 * p[2]
    C[0, 2] += 0.5 * p[1]
    C[1, 0] += 0.5 * p[2]
    C[1, 2] -= 0.5 * p[0]
    C[2, 0] -= 0.5 * p[1]
    C[2, 1] += 0.5 * p[0]
    for r in range(6):
        for c in range(6):
            out[r, c] = 0.0
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, c]
            out[r + 3, c + 3] = A[r, c]
            out[r, c + 3] = C[r, 0] * A[0, c] + C[r, 1] * A[1, c] + C[r, 2] * A[2, c]


@_jit
def _cholesky_solve(A, b, x):
    """Solve A x = b for a symmetric positive definite 6x6 A (in place on A); False when A is
    not positive definite (cannot happen with damping > 0, as in ik.py)."""
    n = 6
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if s <= 0.0:
            return False
        d = math.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / d
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= A[i, k] * x[k]
        x[i] = s / A[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= A[k, i] * x[k]
        x[i] = s / A[i, i]
    return True


@_jit
def converge(Rt, pt, q0, max_iters, lo, hi, pos_tol, rot_tol, damping, max_step, stall_iters, JR, Jp, FR, Fp):
    """ik.IKSolver's Newton loop from q0 to the target (Rt, pt): (q, position error, rotation
    error, iterations). Gives up when the error has not halved in ``stall_iters`` steps."""
    q = np.minimum(np.maximum(q0, lo), hi)
    axes = np.empty((7, 3))
    origins = np.empty((7, 3))
    Rf = np.empty((3, 3))
    pf = np.empty(3)
    Rd = np.empty((3, 3))
    pd = np.empty(3)
    Ri = np.empty((3, 3))
    pi_ = np.empty(3)
    err = np.empty(6)
    Jl6 = np.empty((6, 6))
    Jloc = np.empty((6, 7))
    J = np.empty((6, 7))
    A = np.empty((6, 6))
    x = np.empty(6)
    dq = np.empty(7)
    w = np.empty(3)
    A3 = np.empty((3, 3))
    C3 = np.empty((3, 3))
    ep = math.inf
    er = math.inf
    best = math.inf
    best_it = 0
    for it in range(1, max_iters + 1):
        _fk(q, JR, Jp, FR, Fp, axes, origins, Rf, pf)
        # iMd = oMf^-1 * target
        for r in range(3):
            pd[r] = Rf[0, r] * (pt[0] - pf[0]) + Rf[1, r] * (pt[1] - pf[1]) + Rf[2, r] * (pt[2] - pf[2])
            for c in range(3):
                Rd[r, c] = Rf[0, r] * Rt[0, c] + Rf[1, r] * Rt[1, c] + Rf[2, r] * Rt[2, c]
        _log6(Rd, pd, err, w)
        ep = math.sqrt(err[0] * err[0] + err[1] * err[1] + err[2] * err[2])
        er = math.sqrt(err[3] * err[3] + err[4] * err[4] + err[5] * err[5])
        if ep < pos_tol and er < rot_tol:
            return q, ep, er, it
        total = ep + er
        if total < 0.5 * best:
            best = total
            best_it = it
        elif it - best_it > stall_iters:
            return q, ep, er, it
        # iMd^-1 = (Rd^T, -Rd^T pd)
        for r in range(3):
            pi_[r] = -(Rd[0, r] * pd[0] + Rd[1, r] * pd[1] + Rd[2, r] * pd[2])
            for c in range(3):
                Ri[r, c] = Rd[c, r]
        _jlog6(Ri, pi_, Jl6, w, A3, C3)
        # the TCP's Jacobian in its own frame: joint j moves it by z_j x (p_tcp - o_j), turns it by z_j
        for j in range(7):
            zx, zy, zz = axes[j, 0], axes[j, 1], axes[j, 2]
            dx, dy, dz = pf[0] - origins[j, 0], pf[1] - origins[j, 1], pf[2] - origins[j, 2]
            vx, vy, vz = zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx
            for r in range(3):
                Jloc[r, j] = Rf[0, r] * vx + Rf[1, r] * vy + Rf[2, r] * vz
                Jloc[r + 3, j] = Rf[0, r] * zx + Rf[1, r] * zy + Rf[2, r] * zz
        for r in range(6):
            for j in range(7):
                s = 0.0
                for k in range(6):
                    s += Jl6[r, k] * Jloc[k, j]
                J[r, j] = -s
        for r in range(6):
            for c in range(r + 1):
                s = 0.0
                for j in range(7):
                    s += J[r, j] * J[c, j]
                A[r, c] = s
                A[c, r] = s
            A[r, r] += damping
        if not _cholesky_solve(A, err, x):
            return q, ep, er, it
        norm2 = 0.0
        for j in range(7):
            s = 0.0
            for r in range(6):
                s += J[r, j] * x[r]
            dq[j] = -s
            norm2 += dq[j] * dq[j]
        norm = math.sqrt(norm2)
        scale = max_step / norm if norm > max_step else 1.0
        for j in range(7):
            q[j] = min(max(q[j] + dq[j] * scale, lo[j]), hi[j])
    return q, ep, er, max_iters


@_jit
def _tcp_ok(q, Rg, start, axis, apex, length, tan_cone, line_tol, rot_tol, apex_tol, JR, Jp, FR, Fp,
            axes, origins, Rf, pf):
    """approach._tcp_ok: the TCP at q within line_tol of the line, within rot_tol of the
    grasp's orientation and inside the cone (approach.in_cone)."""
    _fk(q, JR, Jp, FR, Fp, axes, origins, Rf, pf)
    ox, oy, oz = pf[0] - start[0], pf[1] - start[1], pf[2] - start[2]
    along = ox * axis[0] + oy * axis[1] + oz * axis[2]
    rx, ry, rz = ox - along * axis[0], oy - along * axis[1], oz - along * axis[2]
    if math.sqrt(rx * rx + ry * ry + rz * rz) > line_tol:
        return False
    tr = 0.0
    for r in range(3):
        for c in range(3):
            tr += Rf[r, c] * Rg[r, c]
    cval = (tr - 1.0) / 2.0
    if math.acos(max(-1.0, min(1.0, cval))) > rot_tol:
        return False
    wx, wy, wz = apex[0] - pf[0], apex[1] - pf[1], apex[2] - pf[2]
    a = wx * axis[0] + wy * axis[1] + wz * axis[2]
    ux, uy, uz = wx - a * axis[0], wy - a * axis[1], wz - a * axis[2]
    radial = math.sqrt(ux * ux + uy * uy + uz * uz)
    if math.hypot(a, radial) <= apex_tol:
        return True
    return -apex_tol <= a <= length + apex_tol and radial <= a * tan_cone + apex_tol


@_jit
def segment_on_line(qa, qb, ks, n, Rg, start, axis, apex, length, tan_cone, line_tol, rot_tol, apex_tol,
                    JR, Jp, FR, Fp):
    """approach._segment_on_line: every check point qa + (k / n)(qb - qa), k in ks in that order,
    passes _tcp_ok; stops at the first that does not."""
    axes = np.empty((7, 3))
    origins = np.empty((7, 3))
    Rf = np.empty((3, 3))
    pf = np.empty(3)
    q = np.empty(7)
    for i in range(ks.shape[0]):
        f = ks[i] / n
        for j in range(7):
            q[j] = qa[j] + f * (qb[j] - qa[j])
        if not _tcp_ok(q, Rg, start, axis, apex, length, tan_cone, line_tol, rot_tol, apex_tol, JR, Jp, FR, Fp,
                       axes, origins, Rf, pf):
            return False
    return True


def tcp_pose(q) -> np.ndarray:
    """The TCP's pose (4x4) in panda_link0 at arm configuration q (7,)."""
    return tcp(np.ascontiguousarray(q, dtype=float), *chain())


def warm() -> None:
    """Compile the kernels now (or load them from numba's cache)."""
    c = chain()
    q = np.zeros(7)
    tcp(q, *c)
    lo, hi = np.full(7, -3.0), np.full(7, 3.0)
    converge(np.eye(3), np.array([0.5, 0.0, 0.5]), q, 2, lo, hi, 1e-4, 1e-3, 1e-6, 0.5, 12, *c)
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.0, 0.5)
    first_converged(T, np.zeros((1, 7)), 0, 2, lo, hi, 1e-4, 1e-3, 1e-6, 0.5, 12, *c)
    line_ik(np.eye(3), np.array([0.5, 0.0, 0.5]), np.array([0.5, 0.0, 0.4]), 2, q, 2, lo, hi, 1e-4, 1e-3, 1e-6, 0.5,
            12, 0.25, np.zeros(3), 1.0, *c)
    segment_on_line(q, q, np.array([1], dtype=np.int64), 1, np.eye(3), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                    np.zeros(3), 0.1, 0.1, 0.002, 0.05, 0.001, *c)
    gripper_near(np.eye(4), 0.08, np.zeros((1, 25)), np.zeros((1, 6)), np.empty((1, 3, 3)), np.empty((1, 3)),
                 np.empty((1, 2), dtype=np.int64))


AABB_SLACK = 1e-9
"""Growth (m) of each gripper part's box in ``gripper_near``: rounding never drops a pair that
touches exactly at a face."""


@_jit
def gripper_near(T, w, parts, boxes, Rl, tl, pairs):
    """scene.GripperCheck's broad phase for the TCP at T (4x4) open to w: each gripper part's
    pose (into Rl, tl) and the (part, obstacle) pairs that might touch (into pairs, part by
    part); returns how many pairs. A pair might touch when the part's bounding sphere meets the
    obstacle's box and so does the part's own box (its local box turned into the base frame,
    which holds the part wherever it is: coal's AABB test before, done here). ``parts`` rows
    are a part's closed rotation in the TCP frame (9, row-major), closed translation (3), slide
    per metre of opening (3), bounding-sphere centre (3) and radius (1), local box centre (3)
    and half extents (3); ``boxes`` rows an obstacle's box, lower and upper corners (6)."""
    count = 0
    c = np.empty(3)
    bc = np.empty(3)
    bh = np.empty(3)
    for k in range(parts.shape[0]):
        for r in range(3):
            for col in range(3):
                Rl[k, r, col] = (T[r, 0] * parts[k, col] + T[r, 1] * parts[k, 3 + col]
                                 + T[r, 2] * parts[k, 6 + col])
        for r in range(3):
            tl[k, r] = (T[r, 0] * (parts[k, 9] + w * parts[k, 12]) + T[r, 1] * (parts[k, 10] + w * parts[k, 13])
                        + T[r, 2] * (parts[k, 11] + w * parts[k, 14]) + T[r, 3])
        for r in range(3):
            c[r] = Rl[k, r, 0] * parts[k, 15] + Rl[k, r, 1] * parts[k, 16] + Rl[k, r, 2] * parts[k, 17] + tl[k, r]
            bc[r] = Rl[k, r, 0] * parts[k, 19] + Rl[k, r, 1] * parts[k, 20] + Rl[k, r, 2] * parts[k, 21] + tl[k, r]
            bh[r] = (abs(Rl[k, r, 0]) * parts[k, 22] + abs(Rl[k, r, 1]) * parts[k, 23] + abs(Rl[k, r, 2]) * parts[k, 24]
                     + AABB_SLACK)
        rad = parts[k, 18]
        for i in range(boxes.shape[0]):
            if (c[0] + rad >= boxes[i, 0] and c[1] + rad >= boxes[i, 1] and c[2] + rad >= boxes[i, 2]
                    and c[0] - rad <= boxes[i, 3] and c[1] - rad <= boxes[i, 4] and c[2] - rad <= boxes[i, 5]
                    and bc[0] + bh[0] >= boxes[i, 0] and bc[1] + bh[1] >= boxes[i, 1] and bc[2] + bh[2] >= boxes[i, 2]
                    and bc[0] - bh[0] <= boxes[i, 3] and bc[1] - bh[1] <= boxes[i, 4]
                    and bc[2] - bh[2] <= boxes[i, 5]):
                pairs[count, 0] = k
                pairs[count, 1] = i
                count += 1
    return count


@_jit
def first_converged(T, starts, begin, max_iters, lo, hi, pos_tol, rot_tol, damping, max_step, stall_iters,
                    JR, Jp, FR, Fp):
    """``converge`` from starts[begin], starts[begin + 1], ... until one reaches the target
    (the 4x4 T): (its index, or len(starts) when none did; its solution; its position and
    rotation errors; the iterations spent over the seeds tried; the smallest position +
    rotation residual seen, as (position, rotation), the first at equal sums). One call for
    the seeds ik.IKSolver.solve would try one by one until its caller's accept is asked."""
    Rt = np.ascontiguousarray(T[:3, :3])
    pt = np.ascontiguousarray(T[:3, 3])
    spent = 0
    best_p = math.inf
    best_r = math.inf
    for i in range(begin, starts.shape[0]):
        q, ep, er, it = converge(Rt, pt, starts[i], max_iters, lo, hi, pos_tol, rot_tol, damping, max_step,
                                 stall_iters, JR, Jp, FR, Fp)
        spent += it
        if ep + er < best_p + best_r:
            best_p, best_r = ep, er
        if ep < pos_tol and er < rot_tol:
            return i, q, ep, er, spent, best_p, best_r
    return starts.shape[0], np.zeros(7), math.inf, math.inf, spent, best_p, best_r


@_jit
def line_ik(Rg, start, goal, n, q0, max_iters, lo, hi, pos_tol, rot_tol, damping, max_step, stall_iters,
            max_jump, shoulder, reach, JR, Jp, FR, Fp):
    """approach.straight_approach's dense IK: the TCP at start + (k / n)(goal - start) with
    rotation Rg for k = 1..n, each step one ``converge`` of at most max_iters from the step
    before (q0 first), as ik.IKSolver.solve(T, [previous], n_random=0) would. Returns (status,
    k, dense (n + 1, 7), a, b): status 0 with every step solved; else the first step k that
    failed, 1 out of reach (a: its distance from the shoulder), 2 not converged (a, b: its
    position and rotation residuals) or 3 a joint jump over max_jump (a: the jump)."""
    dense = np.empty((n + 1, 7))
    dense[0] = q0
    Rt = Rg.copy()
    pt = np.empty(3)
    for k in range(1, n + 1):
        f = k / n
        for r in range(3):
            pt[r] = start[r] + f * (goal[r] - start[r])
        dx, dy, dz = pt[0] - shoulder[0], pt[1] - shoulder[1], pt[2] - shoulder[2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dist > reach:
            return 1, k, dense, dist, 0.0
        q, ep, er, _ = converge(Rt, pt, dense[k - 1], max_iters, lo, hi, pos_tol, rot_tol, damping, max_step,
                                 stall_iters, JR, Jp, FR, Fp)
        if not (ep < pos_tol and er < rot_tol):
            return 2, k, dense, ep, er
        jump = 0.0
        for j in range(7):
            jump = max(jump, abs(q[j] - dense[k - 1, j]))
        if jump > max_jump:
            return 3, k, dense, jump, 0.0
        dense[k] = q
    return 0, n, dense, 0.0, 0.0
