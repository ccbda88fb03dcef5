"""The franky side of the driver: connect, read the robot into an Observation, carry out actions.

The only module that imports franky (``pip install 'handover[franka]'``). It holds no policy:
what to do comes from the core (``core.py``); this module turns each action into franky calls
and franky's exceptions into two kinds, so the shell can tell a motion the robot refused
(:class:`MotionError`, with libfranka's reason) from a robot that is gone (:class:`LinkError`).

What franky does and why it is used so:

- ``Robot.state`` is the control loop's latest state while a motion runs, and one blocking
  read (about 1 ms) when idle. After the robot vanished it may still answer with the last
  state for a while, so a robot clock that stops advancing for ``stall_s`` counts as lost.
- Motions run asynchronously (``move(..., asynchronous=True)``); a new motion of the same kind
  replaces the running one within the control loop, which is what streaming velocities needs.
  An aborted motion's exception comes out of ``poll_motion()``.
- The gripper's commands block until the hand answers, and franky's ``*_async`` variants run
  them one after another on one worker, so a stop would queue behind the move it should
  interrupt. Here a worker thread of our own runs moves and grasps, another reads the
  gripper's state, and a stop goes out on a third at once. Even so libfranka sends it only
  when the running command's receive loop lets go of the connection's lock, which it retakes
  at once (measured on franky-sim: 6 ms to 1.1 s, the whole close), so a stop freezes the
  fingers at best soon, not surely at once. franky-sim never
  answers a command that a stop interrupted (a real hand does), which would leave the worker
  waiting for ever: a command unanswered ``gripper_timeout_s`` past the time its motion takes
  (the width to cover over its speed), or past a stop sent beside it, gets its connection cut
  (``shutdown`` of the socket, which libfranka's blocked read sees as a lost connection) and the
  gripper is connected anew. Those times are counted on the robot's clock: franky-sim's hand
  moves in simulated time, which runs slower than real time on a busy machine (on a real arm the
  two clocks agree).
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from handover.services.franka.core import (
    Action,
    GripperGrasp,
    GripperMove,
    GripperStop,
    MoveTo,
    Observation,
    Recover,
    StopArm,
    Velocity,
)
from handover.shared.panda import ROBOT_LIMITS, Limits
from handover.shared.settings import FrankaSettings

if TYPE_CHECKING:
    import franky

log = logging.getLogger("handover.franka")

ROBOT_PORT = 1337
GRIPPER_PORT = 1338
"""libfranka's robot and gripper service ports on the control box."""


READ_PERIOD_S = 0.008
"""Pause between two gripper state reads (each waits for the hand's next state, about 1 ms)."""


class LinkError(RuntimeError):
    """The robot cannot be reached, or the connection to it was lost."""


class MotionError(RuntimeError):
    """The robot refused or aborted a motion; the message is libfranka's reason."""


def import_franky():
    """franky, or a LinkError saying how to install it (the service keeps running without it)."""
    try:
        import franky
    except ImportError as exc:
        raise LinkError(f"franky is not installed ({exc}): pip install 'handover[franka]'") from None
    return franky


def _reason(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text if text.startswith("libfranka") else f"{type(exc).__name__}: {text}"


def _is_network(exc: BaseException, franky) -> bool:
    """libfranka's lost-connection errors: NetworkException, and the bare RuntimeError('Net
    Exception') franky raises from a state read on a dead connection."""
    return isinstance(exc, franky.NetworkException) or (type(exc) is RuntimeError and "Net Exception" in str(exc))


class GripperLink:
    """One gripper connection: a command worker, a state reader and an immediate stop."""

    def __init__(self, franky_mod, host: str, timeout_s: float):
        self._franky, self.host, self.timeout_s = franky_mod, host, timeout_s
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: GripperMove | GripperGrasp | None = None
        self._running: GripperMove | GripperGrasp | None = None
        self._now = 0.0
        """The robot's clock (s), as :meth:`watch` last heard it."""
        self._deadline = float("inf")
        """The running command's answer is due by then (robot clock)."""
        self._generation = 0
        self._stopper: threading.Thread | None = None
        self.results: list[tuple[GripperMove | GripperGrasp, bool, str]] = []
        self.width: float | None = None
        self.grasped = False
        self.error: str | None = None
        self._closed = threading.Event()
        self._gripper = self._connect()
        self._threads = [threading.Thread(target=self._work, name="franka-gripper", daemon=True),
                         threading.Thread(target=self._read, name="franka-gripper-state", daemon=True)]
        for t in self._threads:
            t.start()

    def _connect(self):
        try:
            g = self._franky.Gripper(self.host)
            st = g.state
        except Exception as exc:
            raise LinkError(f"no gripper at {self.host}: {_reason(exc)}") from None
        self.width, self.grasped = float(st.width), bool(st.is_grasped)
        return g

    # -- the caller's side ----------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._pending is not None or self._running is not None

    def submit(self, action: GripperMove | GripperGrasp) -> None:
        """Run ``action`` next; one not yet started is replaced (the newest command wins)."""
        with self._lock:
            self._pending = action
            self._wake.notify()

    def stop(self) -> None:
        """Stop the fingers: the command not yet started is dropped, and a stop goes out on a
        thread of its own beside the running command (never behind it in franky's queue, and
        never holding up the caller: libfranka lets it through when the running command's
        receive loop releases the connection, which took from 6 ms to 1.1 s on franky-sim)."""
        with self._lock:
            self._pending = None
            running = self._running is not None
            g = self._gripper
            if not running or (self._stopper is not None and self._stopper.is_alive()):
                return
            self._deadline = min(self._deadline, self._now + self.timeout_s)  # the stop is answered, or the command cut

            def send() -> None:
                t0 = time.monotonic()
                try:
                    g.stop()
                    log.info("gripper stop went through after %.3f s", time.monotonic() - t0)
                except Exception as exc:
                    log.warning("gripper stop failed: %s", _reason(exc))

            self._stopper = threading.Thread(target=send, name="franka-gripper-stop", daemon=True)
            self._stopper.start()

    def take_results(self) -> list[tuple[GripperMove | GripperGrasp, bool, str]]:
        with self._lock:
            out, self.results = self.results, []
            return out

    def _due(self, action: GripperMove | GripperGrasp) -> float:
        """When ``action``, starting now, must have been answered: its motion's time plus ``timeout_s``."""
        travel = abs(action.width - self.width) / max(action.speed, 1e-3) if self.width is not None else 0.0
        return self._now + travel + self.timeout_s

    def watch(self, now: float) -> None:
        """Note the robot's clock ``now``; cut and renew the connection of a command whose answer
        is overdue (see the module)."""
        with self._lock:
            self._now = now
            action = self._running
            overdue = action is not None and now > self._deadline
        if not overdue:
            return
        log.warning("gripper command %s unanswered %.1f s past its due time: reconnecting the gripper", action, self.timeout_s)
        with self._lock:
            self._generation += 1  # the blocked call's outcome is no longer ours
            self._running = None
            self.results.append((action, False, f"no answer within {self.timeout_s:g} s of its due time; the gripper was reconnected"))
        _cut(self.host, GRIPPER_PORT)
        try:
            fresh = self._connect()
        except LinkError as exc:
            self.error = str(exc)
            return
        with self._lock:
            self._gripper = fresh

    def close(self) -> None:
        """End the threads before franky's gripper goes away (a C++ object freed under a thread
        still in it aborts the process). A command still blocked gets its connection cut."""
        self._closed.set()
        with self._lock:
            self._wake.notify_all()
            blocked = self._running is not None
        if blocked:
            _cut(self.host, GRIPPER_PORT)
        for t in (*self._threads, self._stopper):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=1.0)

    # -- the threads ----------------------------------------------------------------------------

    def _work(self) -> None:
        while not self._closed.is_set():
            with self._lock:
                while self._pending is None and not self._closed.is_set():
                    self._wake.wait(0.5)
                if self._closed.is_set():
                    return
                action, self._pending = self._pending, None
                self._running, gen, g = action, self._generation, self._gripper
                self._deadline = self._due(action)
            ok, reason = False, ""
            try:
                if isinstance(action, GripperGrasp):
                    ok = bool(g.grasp(action.width, action.speed, action.force, action.epsilon_inner, action.epsilon_outer))
                else:
                    ok = bool(g.move(action.width, action.speed))
            except Exception as exc:  # a CommandException, or the connection cut under it
                reason = _reason(exc)
            if not reason:  # the hand's state as the command left it, before it counts as done: never
                try:       # "stopped, holding nothing" for a moment after a grasp that holds
                    st = g.state
                    self.width, self.grasped = float(st.width), bool(st.is_grasped)
                except Exception as exc:
                    reason = _reason(exc)
            with self._lock:
                if gen == self._generation:
                    self._running = None
                    self.results.append((action, ok, reason))

    def _read(self) -> None:
        while not self._closed.is_set():
            with self._lock:
                g = self._gripper
            try:
                st = g.state
                self.width, self.grasped, self.error = float(st.width), bool(st.is_grasped), None
            except Exception as exc:
                self.error = _reason(exc)
                self._closed.wait(0.1)
            self._closed.wait(READ_PERIOD_S)


def _cut(host: str, port: int) -> None:
    """Shut down this process's TCP connections to ``host:port`` without closing their file
    descriptors (libfranka still owns them): a read blocked on one returns as a lost connection."""
    import psutil

    for c in psutil.Process().net_connections(kind="tcp"):
        if c.raddr and c.raddr.ip == host and c.raddr.port == port and c.fd >= 0:
            s = socket.socket(fileno=socket.dup(c.fd))
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            finally:
                s.close()


class FrankyLink:
    """The robot (and its gripper, when it has one) through franky."""

    def __init__(self, settings: FrankaSettings):
        self.settings = settings
        self.robot: franky.Robot | None = None
        self.gripper: GripperLink | None = None
        self._franky = None
        self._last_time: float | None = None
        self._last_time_wall = 0.0
        self._moving_motion = False

    @property
    def connected(self) -> bool:
        return self.robot is not None

    def connect(self) -> Limits:
        """Connect; franky's caps (its maximum velocity, acceleration and jerk) come back. The
        model's limits are set on franky within them, so its motion generators honour the model."""
        franky = self._franky = self._franky or import_franky()
        s = self.settings
        rt = franky.RealtimeConfig.Enforce if s.realtime else franky.RealtimeConfig.Ignore
        try:
            robot = franky.Robot(s.host, relative_dynamics_factor=s.dynamics_factor, realtime_config=rt)
            caps = Limits(ROBOT_LIMITS[s.model].q_min, ROBOT_LIMITS[s.model].q_max, np.asarray(robot.joint_velocity_limit.max),
                          np.asarray(robot.joint_acceleration_limit.max), np.asarray(robot.joint_jerk_limit.max))
            model = ROBOT_LIMITS[s.model]
            robot.joint_velocity_limit.set(np.minimum(model.v_max, caps.v_max))
            robot.joint_acceleration_limit.set(np.minimum(model.a_max, caps.a_max))
            robot.joint_jerk_limit.set(np.minimum(model.j_max, caps.j_max))
            if robot.has_errors:
                log.warning("the robot reports errors at connect: %s; recovering", robot.state.current_errors)
                robot.recover_from_errors()
        except Exception as exc:
            raise LinkError(f"cannot reach the robot at {s.host}: {_reason(exc)}") from None
        self.robot = robot
        self._last_time, self._moving_motion = None, False
        try:
            self.gripper = GripperLink(franky, s.host, s.gripper_timeout_s)
        except LinkError as exc:
            log.warning("%s: the arm runs without it", exc)
            self.gripper = None
        return caps

    def drop(self) -> None:
        """Forget the connection (after it was lost); the next connect() makes a new one. What
        may still be open is shut down first: a robot serves one client at a time, and would not
        answer the new one while the old connection stands."""
        if self.gripper is not None:
            self.gripper.close()
        if self.robot is not None:
            for port in (ROBOT_PORT, GRIPPER_PORT):
                _cut(self.settings.host, port)
        self.robot, self.gripper = None, None

    def poll(self) -> str | None:
        """The reason of a motion the robot aborted since the last poll (None: none)."""
        if self.robot is None or not self._moving_motion:
            return None
        try:
            still_moving = self.robot.poll_motion()
        except Exception as exc:
            self._moving_motion = False
            if _is_network(exc, self._franky):
                raise LinkError(_reason(exc)) from None
            return _reason(exc)
        self._moving_motion = bool(still_moving)
        return None

    def read(self, wall: float) -> Observation:
        """The robot now, as the core sees it; LinkError when it is gone."""
        robot = self.robot
        try:
            st = robot.state
            t = st.time.to_sec()
            q, dq = np.array(st.q, dtype=float), np.array(st.dq, dtype=float)
            moving = bool(robot.is_in_control)
        except Exception as exc:
            raise LinkError(_reason(exc)) from None
        if self._last_time is None or t != self._last_time:
            self._last_time, self._last_time_wall = t, wall
        elif wall - self._last_time_wall > self.settings.stall_s:
            raise LinkError(f"no new state from the robot for {wall - self._last_time_wall:.2f} s")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise LinkError("the robot reported non-finite joint values")
        g = self.gripper
        if g is not None:
            g.watch(t)
            if g.error is not None and g.width is None:
                g = None
        return Observation(t=t, wall=wall, q=q, dq=dq, moving=moving,
                           gripper_width=None if g is None else g.width, gripper_grasped=False if g is None else g.grasped,
                           gripper_busy=False if g is None else g.busy)

    def execute(self, action: Action) -> None:
        """Carry out one action: MotionError when the robot refuses it, LinkError when it is gone."""
        franky, robot = self._franky, self.robot
        try:
            if isinstance(action, Velocity):
                motion = franky.JointVelocityMotion(action.dq, duration=franky.Duration(max(1, round(action.hold_s * 1000))))
                robot.move(motion, asynchronous=True)
                self._moving_motion = True
            elif isinstance(action, MoveTo):
                robot.move(franky.JointMotion(action.q), asynchronous=True)
                self._moving_motion = True
            elif isinstance(action, StopArm):
                kind = robot.current_control_signal_type
                factor = franky.RelativeDynamicsFactor.MAX_DYNAMICS if action.estop else 1.0
                if kind == franky.ControlSignalType.JointVelocities:
                    robot.move(franky.JointVelocityStopMotion(factor), asynchronous=True)
                elif kind == franky.ControlSignalType.JointPositions:
                    robot.move(franky.JointStopMotion(factor), asynchronous=True)
                elif kind is not None:
                    robot.stop()
            elif isinstance(action, Recover):
                if not robot.recover_from_errors():
                    raise MotionError("automatic error recovery failed")
            elif isinstance(action, GripperStop):
                if self.gripper is not None:
                    self.gripper.stop()
            elif isinstance(action, (GripperMove, GripperGrasp)):
                if self.gripper is None:
                    raise MotionError("no gripper connected")
                self.gripper.submit(action)
        except MotionError:
            raise
        except Exception as exc:
            if _is_network(exc, franky):
                raise LinkError(_reason(exc)) from None
            raise MotionError(_reason(exc)) from None

    def gripper_results(self):
        return [] if self.gripper is None else self.gripper.take_results()

    def close(self) -> None:
        if self.robot is not None:
            try:
                if self.robot.is_in_control:
                    self.execute(StopArm(estop=False))
                    self.robot.join_motion(timeout=1.0)
            except Exception as exc:
                log.warning("stopping the arm on the way out: %s", _reason(exc))
        self.drop()
