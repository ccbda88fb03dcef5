"""Inverse kinematics of the Panda's TCP: damped least squares on SE(3), several seeds.

Why this shape. The loop is pinocchio's own IK example: the error is the SE(3) logarithm of
the TCP's pose relative to the target, expressed in the TCP frame, and the step is the damped
least-squares solution of ``J dq = -err`` with ``J = Jlog6 * J_local``. Damping keeps the step
bounded near singularities; each step is also clipped to ``MAX_STEP`` rad so the iteration
never leaps across the joint space, and the joints are clamped to the solver's joint range (the Panda's, or a model's: ``limits``) after
every step, so a returned solution is always inside the limits.

Compiled. The loop runs in services.planner.kinematics (numba), the same arithmetic without the
bindings' per-call cost (about 25 us an iteration through pinocchio's Python API, 1-2 us
compiled: IK was a third of a grasp request's time, issue 20). ``IKSolver(compiled=False)``
runs pinocchio's own functions instead, the reference the tests compare the compiled loop with.

Seeds: the caller's seeds in order (the current configuration first, so the answer stays close
to where the arm is), then random in-limit configurations from a seeded generator
(deterministic). A solution may be rejected by the caller's ``accept(q)`` (collision,
occlusion); the solver then keeps trying the remaining seeds and, if every converged
solution was rejected, reports the rejection. A failure always carries a reason: out of reach
(the target is farther from the shoulder than the arm can stretch), did not converge (with the
best residual), or the rejection text.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv as _posv  # 6x6 SPD solve: 4x less overhead than np.linalg.solve

from handover.shared.panda import PANDA_LIMITS, Limits, load_panda

MAX_ITERS = 60
"""Newton steps per seed; a converging seed needs 5-15 from a nearby start."""
STALL_ITERS = 12
"""Steps without halving the error after which a seed is abandoned."""
POS_TOL = 1e-4
"""Position tolerance (m)."""
ROT_TOL = 1e-3
"""Orientation tolerance (rad)."""
DAMPING = 1e-6
"""Damping of the least-squares step (squared, m^2 / rad^2 units)."""
MAX_STEP = 0.5
"""Largest joint step per iteration (rad, 2-norm)."""
LIMIT_MARGIN = 1e-4
"""Solutions keep this far (rad) inside the joint limits."""
SHOULDER = np.array([0.0, 0.0, 0.333])
"""Joint 2's axis in panda_link0: the centre of the arm's reachable sphere."""



def _reach() -> float:
    """A bound on the TCP's distance from the shoulder: the sum of the link offsets past joint 2
    plus the TCP offset (nothing beyond it is reachable)."""
    model = load_panda().model
    total = sum(float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(3, model.njoints))
    frame = model.frames[load_panda().tcp_frame]
    return total + float(np.linalg.norm(frame.placement.translation))


REACH = _reach()
"""Upper bound (m) on the TCP's distance from the shoulder (about 1.0 m for the Panda)."""


@dataclass
class IKResult:
    """The outcome of one IK query."""

    ok: bool
    """True when ``q`` reaches the target within tolerance and was accepted."""
    q: np.ndarray | None = None
    """The solution (7,), inside the joint limits; None on failure."""
    reason: str = ""
    """Why there is no solution (empty when ok)."""
    rejected: list[str] = field(default_factory=list)
    """Reasons the caller's ``accept`` gave for converged solutions it refused."""
    position_error: float = math.inf
    """Best position residual seen (m)."""
    rotation_error: float = math.inf
    """Best orientation residual seen (rad)."""
    iterations: int = 0
    """Newton steps spent over all seeds."""


def _take(q: np.ndarray, ep: float, er: float, accept, result: IKResult) -> bool:
    """A converged solution offered to the caller's ``accept``: kept in ``result`` (True) or
    its refusal recorded (False). The one rule both solvers' seed loops share."""
    why = accept(q) if accept is not None else None
    if why is None:
        result.ok, result.q = True, q
        result.position_error, result.rotation_error = ep, er
        return True
    result.rejected.append(why)
    return False


class IKSolver:
    """Damped least-squares IK for the TCP. Owns its pinocchio data: one per thread."""

    def __init__(self, n_seeds: int = 6, seed: int = 0, compiled: bool = True, limits: Limits = PANDA_LIMITS):
        """``limits``: the joint range solutions stay in and random seeds are drawn from (the
        Panda's; a plan for an FR3 passes handover.shared.panda.planning_limits("fr3"))."""
        panda = load_panda()
        self.q_min, self.q_max = np.asarray(limits.q_min, dtype=float), np.asarray(limits.q_max, dtype=float)
        self.lo, self.hi = self.q_min + LIMIT_MARGIN, self.q_max - LIMIT_MARGIN
        self._range = self.q_max - self.q_min
        self._model = panda.model
        self._data = panda.model.createData()
        self._frame = panda.tcp_frame
        self.n_seeds = n_seeds
        self._rng = np.random.default_rng(seed)
        self.compiled = compiled
        if compiled:  # imported here: importing the planner must not load numba (tests/test_sphere_kernel.py)
            from handover.services.planner import kinematics

            kinematics.warm()  # compile (or load from numba's cache) now, not inside a request's budget
            self._first_converged, self._chain = kinematics.first_converged, kinematics.chain()

    def reseed(self, seed: int) -> None:
        """Restart the random seeds' generator (the planner does per request: shared/seeding.py)."""
        self._rng = np.random.default_rng(seed)

    def _converge(self, target: pin.SE3, q0: np.ndarray, max_iters: int) -> tuple[np.ndarray, float, float, int]:
        """Newton-iterate from q0; returns (q, position error, rotation error, iterations).

        Gives up early when the error has not halved in ``STALL_ITERS`` steps (a seed stuck on
        a joint limit or in a local minimum): a fresh seed is cheaper than waiting."""
        model, data, frame = self._model, self._data, self._frame
        q = np.minimum(np.maximum(q0, self.lo), self.hi)
        ep = er = math.inf
        best, best_it = math.inf, 0
        for it in range(1, max_iters + 1):
            pin.framesForwardKinematics(model, data, q)
            iMd = data.oMf[frame].actInv(target)
            err = pin.log6(iMd).vector
            ep, er = math.sqrt(err[:3] @ err[:3]), math.sqrt(err[3:] @ err[3:])
            if ep < POS_TOL and er < ROT_TOL:
                return q, ep, er, it
            total = ep + er
            if total < 0.5 * best:
                best, best_it = total, it
            elif it - best_it > STALL_ITERS:
                return q, ep, er, it
            J = -pin.Jlog6(iMd.inverse()) @ pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL)
            A = J @ J.T
            A.flat[::7] += DAMPING
            _, x, info = _posv(A, err)
            if info != 0:  # not positive definite: cannot happen with damping > 0
                return q, ep, er, it
            dq = -J.T @ x
            norm = math.sqrt(dq @ dq)
            if norm > MAX_STEP:
                dq *= MAX_STEP / norm
            q = np.minimum(np.maximum(q + dq, self.lo), self.hi)
        return q, ep, er, max_iters

    def solve(
        self,
        target: np.ndarray,
        seeds: Sequence[np.ndarray] = (),
        accept: Callable[[np.ndarray], str | None] | None = None,
        n_random: int | None = None,
        max_iters: int = MAX_ITERS,
    ) -> IKResult:
        """A joint configuration putting the TCP at ``target`` (4x4 in panda_link0).

        ``seeds`` are tried first, in order, then ``n_random`` random ones (default: enough to
        make ``n_seeds`` in all, at least one). ``accept(q)`` returns None to take a converged
        solution or a reason to refuse it. Never raises for an unreachable target: the result
        says why."""
        T = np.asarray(target, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"IK target must be a finite 4x4 transform, got shape {T.shape}")
        dx, dy, dz = T[0, 3] - SHOULDER[0], T[1, 3] - SHOULDER[1], T[2, 3] - SHOULDER[2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dist > REACH:
            return IKResult(False, reason=f"out of reach: target {dist:.3f} m from the shoulder, the arm reaches {REACH:.3f} m")
        n_given = len(seeds)
        if n_random is None:
            n_random = max(1, self.n_seeds - n_given)
        starts = np.empty((n_given + n_random, 7))
        for i, s in enumerate(seeds):
            starts[i] = s
        if n_random:  # Generator.uniform(q_min, q_max) bit for bit, without its ~8 us of argument handling
            np.multiply(self._range, self._rng.random((n_random, 7)), out=starts[n_given:])
            starts[n_given:] += self.q_min
        result = IKResult(False)
        if self.compiled:
            self._solve_compiled(np.ascontiguousarray(T), starts, accept, max_iters, result)
        else:
            self._solve_reference(pin.SE3(T[:3, :3], T[:3, 3]), starts, accept, max_iters, result)
        if result.ok:
            return result
        if result.rejected:
            result.reason = f"{len(result.rejected)} solution(s) found, all refused: {result.rejected[0]}"
        else:
            result.reason = (
                f"did not converge from {len(starts)} seeds (joint limits or orientation): best residual "
                f"{result.position_error * 1000:.1f} mm, {math.degrees(result.rotation_error):.1f} deg"
            )
        return result

    def _solve_compiled(self, T: np.ndarray, starts: np.ndarray, accept, max_iters: int, result: IKResult) -> None:
        """The seeds in order, compiled: kinematics.first_converged runs the seeds up to the next
        converged one in one call, and only that one goes to ``accept``."""
        begin, n = 0, len(starts)
        while begin < n:
            i, q, ep, er, spent, best_p, best_r = self._first_converged(
                T, starts, begin, max_iters, self.lo, self.hi, POS_TOL, ROT_TOL, DAMPING, MAX_STEP, STALL_ITERS, *self._chain)
            result.iterations += spent
            if best_p + best_r < result.position_error + result.rotation_error:
                result.position_error, result.rotation_error = best_p, best_r
            if i >= n or _take(q, ep, er, accept, result):
                return
            begin = i + 1

    def _solve_reference(self, target: pin.SE3, starts: np.ndarray, accept, max_iters: int, result: IKResult) -> None:
        """The seeds in order through pinocchio's own functions (``_converge``)."""
        for q0 in starts:
            q, ep, er, it = self._converge(target, q0, max_iters)
            result.iterations += it
            if ep + er < result.position_error + result.rotation_error:
                result.position_error, result.rotation_error = ep, er
            if ep < POS_TOL and er < ROT_TOL and _take(q, ep, er, accept, result):
                return
