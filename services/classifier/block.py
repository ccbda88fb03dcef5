"""The held block measured from the hand crop: an oriented box fitted to the points the hand
does not explain.

Why measure it. The canonical grasp puts the gripper around a block at the class's nominal place
on the tracked wrist (handover.shared.taxonomy ``nominal_center``). Real blocks are 2.5-6 cm and
sit up to 2 cm off that place (docs/bench.md), which uses up the 1 cm per side the gripper opens
beyond the block. The crop already holds the block's visible faces; fitting a box to them costs
a few hundred microseconds of numpy and moves the goal to where the block is.

How (all in the camera frame, then handed to the base frame):

1. **Candidates.** The crop's points within ``search_radius`` of the nominal block centre (the
   biggest block's half diagonal, 5.2 cm, plus the 2 cm the block strays from its nominal place)
   and on the block's side of the palm: more than ``palm_half_thickness`` out of the palm plane
   (wrist frame z). The palm and the extended fingers lie in that plane; curled fingertips that
   touch the block stay in the candidates and are dealt with by the robust extents below.
2. **One cluster.** Thinned at random to ``MAX_POINTS``, then cut again to 3/4 of the search
   radius around the candidates' median (a forearm or a finger at the edge of the search ball).
3. **Faces.** A cuboid shows the camera one to three faces. RANSAC finds the plane with most
   candidates (the front face, within ``PLANE_TOL``); among the rest, a second plane square to
   it (sampled as two points and the first normal, so it is square by construction). Fingers
   are curved and rarely give a plane as large. The two normals, turned to the camera, and
   their cross product are the box axes; with one face only, its long in-plane axis.
4. **Extents.** Along each axis, the 2-98 percentile range of the face points that span it
   (face 1 spans axes 2 and 3, face 2 spans axes 1 and 3), over the run of points around their
   median with no gap wider than ``GAP``, widened by the 4 % the percentiles leave out. A face
   is bounded by the other face it meets (the edge), so the centre is half a length behind
   each face. A face longer than the largest block is one continued by coplanar fingers: it is
   cut to that length about its median.
5. **The hidden depth.** The camera sees only the faces turned to it: with one face seen, or a
   second face that shows less than the smallest block behind the first, the length behind the
   front face is not in the picture. It is set to the mean of the two seen lengths (clipped to
   the block range: handover blocks are roughly cubic), and the centre sits half of it behind
   the front face.
6. **Uncertainty.** ``sigma_m`` combines the fit residual (the RMS distance of the face points
   to their planes: fingers, clutter or a non-box shape make it large) and, for each axis whose
   length is a guess (the hidden depth, or a face cut to the longest block because coplanar
   fingers continued it), the spread of that guess: a length uniform over the block range has
   a standard deviation of (max - min) / sqrt(12), and the centre moves by half of it.

7. **Faces, not fingers.** Each fitted face's points must cover at least ``FILL_MIN`` of its
   rectangle (``_fill``): a small block hidden in a pinch leaves RANSAC the fingers, which give
   a plane within the tolerance in strips, and a box fitted to them puts the gripper on them.

No block (None) when fewer than ``min_points`` candidates remain, a fitted extent falls outside
the block range by more than the percentile slack, or a face is not filled: a guess is worse
than the nominal place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SEARCH_RADIUS = 0.072
"""m: the largest block's half diagonal (0.06 * sqrt(3) / 2 = 0.052) plus its 2 cm p90 offset."""
PALM_HALF_THICKNESS = 0.015
"""m: half a 2.5 cm palm plus 2-3 mm of depth noise; nearer the palm plane is hand. The
smallest nominal block (on-open-palm, centre 3.4 cm out of the palm) keeps its bottom 2.2 cm
out, above it."""
BLOCK_RANGE = (0.025, 0.06)
"""m: the side lengths of the blocks handed over (the world's blocks; the paper's are in range)."""
MIN_POINTS = 30
"""Fewer block points than this do not fix three extents (at 0.6 m a Kinect pixel is ~1.5 mm,
so a 2.5 cm face seen whole gives ~250; 30 is a face mostly hidden)."""
PCT = (2.0, 98.0)
"""Percentiles that bound a face's extent (the few points beyond are noise or a fingertip)."""
PLANE_TOL = 0.004
"""m: a point within this of a face plane lies on it (the Kinect's depth noise at 0.6-1 m is
1-2 mm; the tolerance takes 2-3 sigma)."""
GAP = 0.004
"""m: a gap this wide between face points along an axis ends the face (the Kinect samples a
surface at 0.6-1 m every 1.5-2.5 mm)."""
MAX_POINTS = 400
"""Candidates beyond this are thinned at random (a 6 cm face at 0.6 m is ~1500 pixels): a few
hundred points, 3-4 mm apart on a face, fix its plane and its extents to about their spacing,
and keep the fit under a millisecond beside the network's ~8 ms per frame."""
FILL_MIN = 0.7
"""A fitted face whose points cover its rectangle less evenly than this (``_fill``) is refused:
no block. Why: a face of the block seen by the camera is covered evenly by its points, while a
"face" RANSAC found on fingers (curved, with gaps between them) is a few strips. On the
closed-loop bench (seed 0, 40 attentive pinch trials, 1,962 crops captured with the world's
truth), 282 of 1,009 fits were more than 2.5 cm off the block, mostly small blocks hidden in the
pinch with the box fitted to the fingers; at 0.7, 545 fits are kept, 89 of them that far off,
and with the nominal place for the others the place used is that far off 175 times instead of
282. 100 attentive trials (seed 0): 65 successes and 19 trials with a contact without the rule,
71 and 19 with it (and with a cruder fill at 0.3 / 0.5 / 0.7: 70 / 74 / 73 successes)."""
FILL_PER_CELL = 3.0
"""Points per cell of ``_fill`` were they spread evenly: a cell of an evenly sampled face is
then empty with probability e^-3 = 5 % (points at random) or never (a pixel grid)."""
RANSAC_ITERS = 64
"""Minimal samples per plane. With half the candidates on the face, a 3-point sample is all on
it with probability 1/8, so 64 samples miss it with probability (7/8)^64 = 2e-4."""


@dataclass(frozen=True)
class BlockFit:
    """An oriented box fitted to the block's visible points (camera frame)."""

    T: np.ndarray
    """4x4: the box centre and its axes (columns), camera frame."""
    size: np.ndarray
    """(3,) full extents along the box axes (m)."""
    sigma_m: float
    """1-sigma uncertainty of the centre (m), see the module docstring."""
    n_points: int
    hidden_axis: int | None
    """The axis whose length was guessed (seen only as its front face), or None."""
    fill: float = 1.0
    """The least share of a fitted face's rectangle its points cover (``_fill``)."""


def _ransac_plane(P: np.ndarray, rng: np.random.Generator, tol: float, iters: int,
                  normal_of=None) -> tuple[np.ndarray, float, np.ndarray] | None:
    """The plane (unit normal n, offset d: n.x = d) with the most points of ``P`` within ``tol``,
    from ``iters`` random minimal samples, refined by least squares on its inliers.
    ``normal_of(a, b)`` makes a normal from two points (a plane constrained to be perpendicular
    to a known face); default: three points."""
    n_pts = len(P)
    if n_pts < 3:
        return None
    k = 2 if normal_of is not None else 3
    idx = rng.integers(0, n_pts, (iters, k))
    if normal_of is not None:
        N = normal_of(P[idx[:, 0]], P[idx[:, 1]])
    else:
        N = np.cross(P[idx[:, 1]] - P[idx[:, 0]], P[idx[:, 2]] - P[idx[:, 0]])
    norm = np.linalg.norm(N, axis=1)
    ok = norm > 1e-9
    if not ok.any():
        return None
    N, A = N[ok] / norm[ok, None], P[idx[ok, 0]]
    D = np.einsum("ij,ij->i", N, A)
    score = (np.abs(P @ N.T - D) <= tol).sum(axis=0)
    b = int(np.argmax(score))
    n, d = N[b], D[b]
    inl = np.abs(P @ n - d) <= tol
    if normal_of is None and inl.sum() >= 3:  # refine: the smallest principal axis of the inliers
        Q = P[inl]
        m = Q.mean(axis=0)
        n2 = np.linalg.eigh(np.cov((Q - m).T))[1][:, 0]
        n = n2 * math.copysign(1.0, float(n2 @ n))
        d = float(n @ m)
        inl = np.abs(P @ n - d) <= tol
    return n, float(d), inl


def _sorted_percentile(x: np.ndarray, q: float) -> float:
    """``np.percentile(x, q)`` (its default linear method) of a sorted float64 array, bit for
    bit: the same virtual index ``(n - 1) * q / 100``, the same neighbours and numpy's own
    two-sided interpolation (``_lerp``: from the upper neighbour when the weight is >= 0.5).

    Why: ``_range`` runs 2-3 times per fitted block on an array it has just sorted, and
    np.percentile's generic path (a copy, a partition, index bookkeeping) cost more than the
    rest of ``_range``; here it is two reads and a multiply-add. tests/test_bench_speed.py
    holds it to np.percentile on thousands of arrays."""
    n = len(x)
    v = (n - 1) * (q / 100.0)
    if v >= n - 1:
        return float(x[-1])
    i = math.floor(v)
    g = v - i
    a, b = float(x[i]), float(x[i + 1])
    d = b - a
    return b - d * (1.0 - g) if g >= 0.5 else a + d * g


def _range(x: np.ndarray, longest: float = BLOCK_RANGE[1], gap: float = GAP, cut: list | None = None) -> tuple[float, float]:
    """The extent of one face's points along an axis: the 2-98 percentile range of the run of
    points around their median with no gap wider than ``gap`` (a finger beyond a gap is not
    the block), at most ``longest`` (a longer face is a face continued by coplanar fingers: it
    is cut to the longest block, about the median, and ``cut`` gets True)."""
    x = np.sort(x)
    m = len(x) // 2
    steps = np.diff(x) > gap
    lo_i = int(np.flatnonzero(steps[:m])[-1] + 1) if steps[:m].any() else 0
    hi_i = int(m + np.flatnonzero(steps[m:])[0]) if steps[m:].any() else len(x) - 1
    run = x[lo_i:hi_i + 1]
    lo, hi = _sorted_percentile(run, PCT[0]), _sorted_percentile(run, PCT[1])
    pad = (hi - lo) * ((100.0 / (PCT[1] - PCT[0])) - 1.0) / 2.0
    lo, hi = float(lo - pad), float(hi + pad)
    if hi - lo > longest:
        if cut is not None:
            cut.append(True)
        n = len(run)
        med = float(run[n // 2]) if n % 2 else (float(run[n // 2 - 1]) + float(run[n // 2])) / 2.0  # np.median's
        lo, hi = max(lo, med - longest / 2.0), min(hi, med + longest / 2.0)
        if hi - lo > longest:
            lo, hi = med - longest / 2.0, med + longest / 2.0
    return lo, hi


def fit_block(points: np.ndarray, T_wrist: np.ndarray, nominal: np.ndarray, search_radius: float = SEARCH_RADIUS,
              palm_half_thickness: float = PALM_HALF_THICKNESS, block_range: tuple[float, float] = BLOCK_RANGE,
              min_points: int = MIN_POINTS, plane_tol: float = PLANE_TOL) -> BlockFit | None:
    """Fit the held block (see the module docstring). ``points``: (N, 3) crop points, camera
    frame (absolute, not hand-centred); ``T_wrist``: the tracked wrist frame in the camera frame;
    ``nominal``: the class's nominal block centre, camera frame."""
    P = np.asarray(points, dtype=np.float64)
    nominal = np.asarray(nominal, dtype=np.float64)
    Rw, pw = T_wrist[:3, :3], T_wrist[:3, 3]
    near = np.einsum("ij,ij->i", P - nominal, P - nominal) <= search_radius ** 2
    # the block's side of the palm plane: the side the nominal centre is on
    z_nom = float((nominal - pw) @ Rw[:, 2])
    z = (P - pw) @ Rw[:, 2]
    off_palm = z * math.copysign(1.0, z_nom if z_nom != 0 else 1.0) > palm_half_thickness
    C = P[near & off_palm]
    if len(C) < min_points:
        return None
    rng = np.random.default_rng(len(C))  # deterministic per crop
    if len(C) > MAX_POINTS:  # a random thinning: the faces keep their extents, the fit its cost
        C = C[np.sort(rng.choice(len(C), MAX_POINTS, replace=False))]
    med = np.median(C, axis=0)
    C = C[np.einsum("ij,ij->i", C - med, C - med) <= (search_radius * 0.75) ** 2]
    if len(C) < min_points:
        return None

    toward = -C.mean(axis=0)  # towards the camera (at the origin)
    f1 = _ransac_plane(C, rng, plane_tol, RANSAC_ITERS)
    if f1 is None or f1[2].sum() < min_points:
        return None
    n1, _, in1 = f1
    if n1 @ toward < 0:
        n1 = -n1
    F1, rest = C[in1], C[~in1]
    F2 = None
    if len(rest) >= min_points // 2:
        def perpendicular(a, b, n1=n1):
            return np.cross(n1, b - a)  # the plane through a and b that contains n1: square to face 1
        f2 = _ransac_plane(rest, rng, plane_tol, RANSAC_ITERS, perpendicular)
        if f2 is not None and f2[2].sum() >= min_points // 2:
            n2 = f2[0] - (f2[0] @ n1) * n1
            n2 /= np.linalg.norm(n2)
            if n2 @ toward < 0:
                n2 = -n2
            F2 = rest[f2[2]]
    if F2 is None:  # one face: its long in-plane axis
        Q = F1 - F1.mean(axis=0)
        Q = Q - np.outer(Q @ n1, n1)
        n2 = np.linalg.eigh(np.cov(Q.T))[1][:, 2]
    n3 = np.cross(n1, n2)
    R = np.stack([n1, n2, n3], axis=1)  # right-handed; faces 1 and 2 turned to the camera

    lo, hi = block_range
    size, c = np.zeros(3), np.zeros(3)
    d1 = float(np.median(F1 @ n1))
    cut: list = []
    a2, b2 = _range(F1 @ n2, cut=cut)
    faces = F1 if F2 is None else np.vstack([F1, F2])
    a3, b3 = _range(faces @ n3, cut=cut)
    size[2], c[2] = b3 - a3, (a3 + b3) / 2.0
    hidden = None
    if F2 is not None:
        # face 2 spans the depth behind face 1 (along n1); face 1 spans the box along n2 up to face 2
        d2 = float(np.median(F2 @ n2))
        a1, _ = _range(F2 @ n1)
        size[0] = d1 - a1
        size[1] = d2 - a2
        for k in (0, 1):  # an edge-to-edge length past the largest block ran on into the hand: a guess
            if size[k] > hi:
                size[k] = hi
                cut.append(k)
        c[1] = d2 - size[1] / 2.0
    else:
        size[1], c[1] = b2 - a2, (a2 + b2) / 2.0
    if F2 is None or size[0] < lo:
        # seen only as its front face: the length behind it is not in the picture
        size[0] = float(np.clip((size[1] + size[2]) / 2.0, lo, hi))
        hidden = 0
    c[0] = d1 - size[0] / 2.0
    slack = 1.5
    if np.any(size < lo / slack) or np.any(size > hi * slack):
        return None

    resid = np.abs(F1 @ n1 - d1)
    if F2 is not None:
        resid = np.concatenate([resid, np.abs(F2 @ n2 - d2)])
    sigma_fit = float(np.sqrt(np.mean(resid ** 2)))
    guessed = (hidden is not None) + len(cut)  # axes whose length is a guess within the block range
    sigma_guess = math.sqrt(guessed) * (hi - lo) / math.sqrt(12.0) / 2.0
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, R @ c
    fills = [_fill(F1 @ n2, F1 @ n3, (a2, b2), (a3, b3))]
    if F2 is not None and hidden is None:  # face 2 measured the depth: it must be a face too
        fills.append(_fill(F2 @ n1, F2 @ n3, (a1, d1), (a3, b3)))
    fill = min(fills)
    if fill < FILL_MIN:
        return None
    return BlockFit(T, size, float(math.hypot(sigma_fit, sigma_guess)), len(faces), hidden, fill)


def _fill(u: np.ndarray, v: np.ndarray, ru: tuple[float, float], rv: tuple[float, float]) -> float:
    """How evenly a face's points ``(u, v)`` cover its rectangle ``ru`` x ``rv`` (its extents in
    face coordinates): the rectangle cut into square cells that would hold ``FILL_PER_CELL``
    points each if the points were spread evenly, the share of cells holding one. A face seen
    whole fills nearly all of them, whatever the camera's sampling, the slant and the thinning;
    fingers, or a face half hidden, leave cells empty."""
    du, dv = ru[1] - ru[0], rv[1] - rv[0]
    if len(u) < 3 or du <= 0 or dv <= 0:
        return 0.0
    cell = math.sqrt(FILL_PER_CELL * du * dv / len(u))
    nu, nv = max(1, round(du / cell)), max(1, round(dv / cell))
    iu = np.floor((u - ru[0]) / du * nu).astype(int)
    iv = np.floor((v - rv[0]) / dv * nv).astype(int)
    ok = (iu >= 0) & (iu < nu) & (iv >= 0) & (iv < nv)
    return len(set(zip(iu[ok].tolist(), iv[ok].tolist()))) / float(nu * nv)


# -- the fingers around the block ---------------------------------------------------------------
#
# Why: the canonical grasp says from which side the gripper comes, and the class says roughly
# where the person's fingers are, but a person's fingers are not where a class's picture puts
# them: three fingertips over a 4 cm block reach past its side faces, a power grasp's fingers
# curl down further on a small block than on a large one. Measured on the closed-loop bench
# (seed 0), most robot-hand contacts were the gripper, at the very grasp it planned, on a
# fingertip (index_3, middle_3, ring_3) the tracker's hand capsule does not cover. The crop
# shows those fingers: the points near the block that the block does not explain. Sent to the
# planner as small spheres, they refuse the candidates whose fingers or approach would go
# through them, and the ranked candidates pick one that clears them.

FINGER_REACH = 0.06
"""m: crop points this far from the block's surface are kept as the hand's (a fingertip on a
face, a finger curled round an edge, the thumb's tip): beyond the gripper's reach at the grasp
(its fingers are 5 cm long) they do not decide a candidate."""
BLOCK_MARGIN = 0.006
"""m: points within this of the fitted box are the block's own (its faces, at 1-2 mm depth
noise, and the fit's error along their normals)."""
FINGER_DEPTH = 0.007
"""m: each point is moved this far along its camera ray, away from the camera: the camera sees a
finger's near surface, its axis is about a radius (7-9 mm) behind it."""
FINGER_CELL = 0.012
"""m: the points are thinned to one per cube of this edge (their mean): a finger is ~1.6 cm
thick, so a cell per finger segment, and a few dozen spheres per request."""
MAX_FINGER_POINTS = 48
"""At most this many (the nearest to the block first): the collision checks grow with them."""


def hand_points(points: np.ndarray, fit: BlockFit, reach: float = FINGER_REACH, margin: float = BLOCK_MARGIN,
                depth: float = FINGER_DEPTH, cell: float = FINGER_CELL, limit: int = MAX_FINGER_POINTS) -> np.ndarray:
    """The hand's visible surface near the block (see above): (k, 3) centres, camera frame, of
    the crop ``points`` (camera frame) within ``reach`` of the fitted box ``fit`` but outside it
    by more than ``margin``, each moved ``depth`` away from the camera, thinned to one per
    ``cell`` cube, at most ``limit``, nearest the box first. Empty when none is near."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) == 0:
        return np.zeros((0, 3))
    R, c = fit.T[:3, :3], fit.T[:3, 3]
    local = (P - c) @ R
    outside = np.maximum(np.abs(local) - 0.5 * fit.size, 0.0)
    gap = np.linalg.norm(outside, axis=1)  # distance to the box (0 inside)
    keep = (gap > margin) & (gap <= reach)
    if not keep.any():
        return np.zeros((0, 3))
    Q, g = P[keep], gap[keep]
    ray = Q / np.maximum(np.linalg.norm(Q, axis=1, keepdims=True), 1e-9)
    Q = Q + depth * ray
    keys = np.floor(Q / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1
    counts = np.bincount(inverse, minlength=n).astype(np.float64)
    centres = np.stack([np.bincount(inverse, weights=Q[:, k], minlength=n) for k in range(3)], axis=1) / counts[:, None]
    nearest = np.full(n, np.inf)
    np.minimum.at(nearest, inverse, g)
    return centres[np.argsort(nearest, kind="stable")[:limit]]
