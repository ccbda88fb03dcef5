"""The Franka driver's pure core, without a robot: translation, checks, stops, errors, state.

The arm here is a small kinematic model of what franky does with each action (velocity commands
reached within a tick and held, then brought to rest; point-to-point motions; stops at a
deceleration), enough to close the core's tracking loop; franky itself is tested against
franky-sim in tests/test_franka.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from handover.services.franka.core import (
    FrankaCore,
    GripperGrasp,
    GripperMove,
    GripperStop,
    MoveTo,
    Observation,
    Recover,
    StopArm,
    Velocity,
)
from handover.services.planner.timing import parameterize
from handover.shared.messages import RobotCommand, Trajectory
from handover.shared.panda import FR3_LIMITS, FR3_Q_MAX, PANDA_LIMITS, Q_HOME, Q_MAX
from handover.shared.settings import FrankaSettings, RobotSimSettings

DT = 0.01
FR3 = FR3_LIMITS.scaled(1.0, PANDA_LIMITS)
"""The FR3's limits within franky's (Panda) caps: what the core checks once connected."""


class Arm:
    """A kinematic stand-in for franky + the arm: one tick of lag on velocity commands."""

    def __init__(self, q=Q_HOME, width=0.04):
        self.t, self.q, self.dq = 0.0, np.array(q, dtype=float), np.zeros(7)
        self.target_dq: np.ndarray | None = None
        self.hold_until = 0.0
        self.goal: np.ndarray | None = None
        self.decel: float | None = None
        self.width, self.grasped, self.gripper_busy = width, False, False
        self.log: list = []

    def apply(self, actions) -> None:
        for a in actions:
            self.log.append(a)
            if isinstance(a, Velocity):
                self.target_dq, self.hold_until, self.goal, self.decel = a.dq.copy(), self.t + a.hold_s, None, None
            elif isinstance(a, MoveTo):
                self.goal, self.target_dq, self.decel = a.q.copy(), None, None
            elif isinstance(a, StopArm):
                self.target_dq, self.goal, self.decel = None, None, 30.0 if a.estop else 10.0
            elif isinstance(a, GripperGrasp):
                self.width, self.grasped, self.gripper_busy = a.width, True, False
            elif isinstance(a, GripperMove):
                self.width, self.grasped, self.gripper_busy = a.width, False, False

    @property
    def moving(self) -> bool:
        return self.target_dq is not None or self.goal is not None or self.decel is not None

    def tick(self) -> None:
        self.t += DT
        if self.target_dq is not None:
            if self.t > self.hold_until:
                self.target_dq, self.decel = None, 10.0
            else:
                self.dq = self.target_dq.copy()
        if self.goal is not None:
            step = np.clip(self.goal - self.q, -2.0 * DT, 2.0 * DT)
            self.dq = step / DT
            if np.abs(self.goal - self.q).max() < 1e-9:
                self.goal, self.dq = None, np.zeros(7)
        if self.decel is not None and self.target_dq is None and self.goal is None:
            speed = np.abs(self.dq).max()
            if speed <= self.decel * DT:
                self.dq, self.decel = np.zeros(7), None
            else:
                self.dq = self.dq * (1 - self.decel * DT / speed)
        self.q = self.q + self.dq * DT

    def obs(self, wall: float | None = None) -> Observation:
        return Observation(t=self.t, wall=self.t if wall is None else wall, q=self.q.copy(), dq=self.dq.copy(),
                           moving=self.moving, gripper_width=self.width, gripper_grasped=self.grasped, gripper_busy=self.gripper_busy)


def connected(model="fr3", arm=None, **kw) -> tuple[FrankaCore, Arm]:
    core = FrankaCore(FrankaSettings(model=model, **kw))
    core.reconnected(PANDA_LIMITS)  # franky's caps are the Panda's
    arm = arm or Arm()
    core.observe(arm.obs())
    return core, arm


def cmd(kind="trajectory", **kw) -> RobotCommand:
    cmd.n = getattr(cmd, "n", 0) + 1
    return RobotCommand(stamp_ns=0, command_id=f"c{cmd.n}", kind=kind, **kw)


def tick(core: FrankaCore, arm: Arm, n: int = 1, wall=None) -> None:
    for _ in range(n):
        arm.tick()
        core.observe(arm.obs(wall))
        arm.apply(core.step())


def plan(*goals, limits=FR3, start=Q_HOME) -> Trajectory:
    return parameterize(np.array([start, *goals]), max_velocity=limits.v_max, max_acceleration=limits.a_max, trajectory_id="t")


GOAL = Q_HOME + np.array([0.5, 0.3, -0.3, 0.4, 0.3, -0.3, 0.5])


def test_a_trajectory_is_streamed_as_velocities_tracked_and_landed_on_its_last_sample():
    core, arm = connected()
    traj = plan(GOAL)
    ack, actions = core.command(cmd(trajectory=traj))
    assert ack.accepted and actions == [Recover()]  # the first motion after connecting recovers first
    arm.apply(actions)
    states = []
    for _ in range(round((traj.duration + 2.0) / DT)):
        tick(core, arm)
        states.append(core.state(0))
        if core.mode == "idle":
            break
    assert core.mode == "idle" and states[-1].trajectory_progress == 1.0 and states[-1].rejected_reason == ""
    assert np.abs(arm.q - GOAL).max() <= core.settings.settle_tolerance_rad
    velocities = [a for a in arm.log if isinstance(a, Velocity)]
    assert len(velocities) >= round(traj.duration / DT) - 1 and any(isinstance(a, MoveTo) for a in arm.log)
    for v in velocities:  # never beyond what franky may command
        assert np.all(np.abs(v.dq) <= FR3.v_max) and v.hold_s == core.settings.hold_s
    progress = [s.trajectory_progress for s in states if s.mode == "executing"]
    assert progress == sorted(progress) and 0.4 < max(p for p in progress if p < 1) <= 1.0
    # one tick of lag at up to 2 rad/s: a couple of centiradians, and the feedback keeps it there
    assert core.tracking.max_rad is not None and core.tracking.max_rad < 0.05 and core.tracking.rms_rad < 0.02
    assert core.counts["completed"] == 1


@pytest.mark.parametrize("model, case, needle", [
    ("fr3", "outside the fr3 range", "outside"),
    ("panda", "outside the panda range", "outside"),
    ("fr3", "too fast for the fr3", "A_MAX"),
    ("fr3", "not at rest at its end", "at rest"),
    ("fr3", "far from the arm", "starts"),
    ("fr3", "times not increasing", "increase strictly"),
    ("fr3", "not finite", "non-finite"),
])
def test_a_trajectory_that_breaks_the_models_limits_is_refused_with_the_reason(model, case, needle):
    core, arm = connected(model)
    q = Q_HOME.copy()
    if case == "outside the fr3 range":  # within the Panda's range: only the chosen model refuses it
        far = q.copy()
        far[0] = FR3_Q_MAX[0] + 0.05
        assert far[0] < Q_MAX[0]
        traj = plan(far, limits=PANDA_LIMITS)
    elif case == "outside the panda range":
        far = q.copy()
        far[3] = Q_MAX[3] + 0.1
        traj = Trajectory(times=np.array([0.0, 2.0]), positions=np.array([q, far]), velocities=np.zeros((2, 7)))
    elif case == "too fast for the fr3":  # timed at the Panda's 15 rad/s^2 on joint 1
        traj = plan(q + np.array([0.6, 0, 0, 0, 0, 0, 0]), limits=PANDA_LIMITS)
    elif case == "not at rest at its end":
        traj = Trajectory(times=np.array([0.0, 0.5]), positions=np.array([q, q + 0.01]), velocities=np.array([np.zeros(7), np.full(7, 0.02)]))
    elif case == "far from the arm":
        traj = plan(GOAL, start=Q_HOME + 0.05)
    else:  # built without validation: the driver checks again
        P, V = np.array([q, q, q]), np.zeros((3, 7))
        t = np.array([0.0, 0.5, 0.5]) if case == "times not increasing" else np.array([0.0, 0.5, 1.0])
        if case == "not finite":
            P[1, 2] = np.nan
        traj = Trajectory.model_construct(trajectory_id="bad", times=t, positions=P, velocities=V)
    c = cmd(trajectory=traj) if not case.startswith(("times", "not finite")) else \
        RobotCommand.model_construct(stamp_ns=0, cell="cell0", command_id=f"c{cmd.n}", kind="trajectory", trajectory=traj)
    ack, actions = core.command(c)
    assert not ack.accepted and needle in ack.reason, ack.reason
    assert actions == [] and core.mode == "idle"
    st = core.state(1)
    assert st.rejected_reason == ack.reason and st.rejected_command_id == c.command_id
    if "range" in case or case == "too fast for the fr3":
        assert f"({model}, dynamics factor 1)" in ack.reason


def test_the_dynamics_factor_scales_the_limits_a_plan_is_checked_against():
    traj = plan(GOAL)
    core, _ = connected(dynamics_factor=0.5)
    ack, _ = core.command(cmd(trajectory=traj))
    assert not ack.accepted and "dynamics factor 0.5" in ack.reason and ("V_MAX" in ack.reason or "A_MAX" in ack.reason)
    core, _ = connected(dynamics_factor=0.5)
    slow = plan(GOAL, limits=FR3.scaled(0.5))
    assert core.command(cmd(trajectory=slow))[0].accepted


def test_the_check_is_robot_sims_own_check():
    """One source of truth: robot_sim refuses the same trajectory for the same reason (Panda)."""
    from handover.services.robot_sim.core import RobotSim

    far = Q_HOME.copy()
    far[3] = Q_MAX[3] + 0.1
    traj = Trajectory(times=np.array([0.0, 2.0]), positions=np.array([Q_HOME, far]), velocities=np.zeros((2, 7)))
    sim_reason = RobotSim(RobotSimSettings()).command(cmd(trajectory=traj)).reason
    core, _ = connected("panda")
    franka_reason = core.command(cmd(trajectory=traj))[0].reason
    assert franka_reason.startswith(sim_reason) and franka_reason != sim_reason  # the driver adds which limits


def test_estop_stops_the_arm_at_once_latches_and_only_a_reset_clears_it():
    core, arm = connected()
    traj = plan(GOAL)
    arm.apply(core.command(cmd(trajectory=traj))[1])
    tick(core, arm, round(0.4 * traj.duration / DT))
    assert core.mode == "executing" and np.abs(arm.dq).max() > 0.5
    arm.gripper_busy = True
    core.observe(arm.obs())
    ack, actions = core.command(cmd("stop", estop=True))
    assert ack.accepted and GripperStop() in actions and StopArm(estop=True) in actions
    arm.apply(actions)
    assert core.mode == "stopping"
    tick(core, arm, 50)
    assert core.mode == "estopped" and np.abs(arm.dq).max() == 0.0
    assert not any(isinstance(a, Velocity) for a in arm.log[arm.log.index(StopArm(estop=True)):])  # nothing moved it after
    for c in (cmd(trajectory=plan(GOAL, start=arm.q)), cmd("gripper", gripper_width=0.0)):
        ack, actions = core.command(c)
        assert not ack.accepted and ack.reason == "estopped: send a stop with reset first" and actions == []
    assert core.state(2).rejected_reason == "estopped: send a stop with reset first"
    assert core.command(cmd("stop", estop=True, reset=True))[0].reason == "a stop cannot both latch (estop) and reset"
    ack, actions = core.command(cmd("stop", reset=True))
    assert ack.accepted and actions == [] and core.mode == "idle"
    assert core.command(cmd(trajectory=plan(Q_HOME, start=arm.q)))[0].accepted


def test_a_plain_stop_decelerates_without_latching():
    core, arm = connected()
    traj = plan(GOAL)
    arm.apply(core.command(cmd(trajectory=traj))[1])
    tick(core, arm, 20)
    ack, actions = core.command(cmd("stop"))
    assert ack.accepted and actions == [StopArm(estop=False)]
    arm.apply(actions)
    tick(core, arm, 50)
    assert core.mode == "idle" and not core.latched and core.state(3).trajectory_progress < 1.0


def test_closing_is_a_grasp_opening_a_move_and_holding_is_the_grippers_own_result():
    core, arm = connected(grasp_force_n=25.0)
    ack, actions = core.command(cmd("gripper", gripper_width=0.015, gripper_speed=0.2))
    (grasp,) = actions
    assert ack.accepted and isinstance(grasp, GripperGrasp)
    assert grasp.width == 0.015 and grasp.speed == 0.1  # the hand's fastest
    assert grasp.force == 25.0 and grasp.epsilon_inner == core.settings.grasp_epsilon_m
    assert grasp.epsilon_outer == pytest.approx(0.04 - 0.015, abs=2e-4)  # anything between the target and where it started
    (forced,) = core.command(cmd("gripper", gripper_width=0.01, gripper_force=120.0))[1]
    assert forced.force == 70.0  # the hand's continuous force
    arm.apply([grasp])
    core.observe(arm.obs())
    assert core.state(4).gripper_holding
    (move,) = core.command(cmd("gripper", gripper_width=0.08))[1]
    assert move == GripperMove(0.08, 0.1)
    arm.apply([move])
    core.observe(arm.obs())
    st = core.state(5)
    assert not st.gripper_holding and st.gripper_width == 0.08
    core.gripper_result(move, False, "")
    assert core.state(6).error == "gripper: move to 0.0800 m did not complete"
    core.gripper_result(grasp, False, "")  # a grasp that holds nothing is no error
    assert core.counts["gripper_errors"] == 1


def test_no_gripper_refuses_gripper_commands():
    core = FrankaCore(FrankaSettings())
    core.reconnected(None)
    core.observe(Observation(t=0.0, wall=0.0, q=Q_HOME.copy(), dq=np.zeros(7), moving=False, gripper_width=None))
    ack, actions = core.command(cmd("gripper", gripper_width=0.0))
    assert not ack.accepted and ack.reason == "no gripper connected"
    assert core.state(0).gripper_width == 0.0


def test_a_motion_the_robot_aborts_ends_the_trajectory_with_frankas_reason_and_recovers_before_the_next():
    core, arm = connected()
    c = cmd(trajectory=plan(GOAL))
    arm.apply(core.command(c)[1])
    tick(core, arm, 10)
    reason = 'libfranka: Move command aborted: motion aborted by reflex! ["joint_motion_generator_acceleration_discontinuity"]'
    core.robot_failed(reason)
    arm.apply([StopArm(estop=True)])  # a reflex stops the arm by itself
    tick(core, arm, 40)
    st = core.state(7)
    assert core.mode == "idle" and st.error == reason
    assert st.rejected_command_id == c.command_id and st.rejected_reason == f"t: the robot aborted it: {reason}"
    ack, actions = core.command(cmd(trajectory=plan(GOAL, start=arm.q)))
    assert ack.accepted and actions == [Recover()]


def test_a_lost_connection_aborts_the_trajectory_publishes_nothing_and_keeps_the_latch():
    core, arm = connected()
    c = cmd(trajectory=plan(GOAL))
    arm.apply(core.command(c)[1])
    tick(core, arm, 10)
    core.lost("libfranka: UDP receive: Timeout")
    assert core.state(8) is None and not core.connected and core.counts["connections_lost"] == 1
    assert core.connection == "lost: libfranka: UDP receive: Timeout"
    core.lost("cannot reach the robot at 127.0.0.1: libfranka: Connection to FCI refused.")  # a reconnection fails
    assert core.connection == "lost: libfranka: UDP receive: Timeout" and core.retry_error.startswith("cannot reach")
    assert core.counts["connections_lost"] == 1
    assert core.rejected_command_id == c.command_id and core.rejected_reason == \
        "t: connection to the robot lost: libfranka: UDP receive: Timeout"
    ack, _ = core.command(cmd(trajectory=plan(GOAL)))
    assert not ack.accepted and ack.reason.startswith("not connected to the robot at 127.0.0.1 (lost:")
    assert core.command(cmd("stop", estop=True))[0].accepted  # a stop is never refused, and it latches
    core.reconnected(PANDA_LIMITS)
    core.observe(Arm(arm.q).obs())
    st = core.state(9)
    assert st.mode == "estopped" and st.error == "connection lost: libfranka: UDP receive: Timeout"


def test_the_watchdog_stops_a_trajectory_when_the_executive_falls_silent():
    core, arm = connected(watchdog_s=0.5)
    core.executive_alive(0.0)
    traj = plan(Q_HOME + np.array([2.0, 0, 0, 0, 0, 0, 0]))
    assert traj.duration > 1.0
    arm.apply(core.command(cmd(trajectory=traj))[1])
    for k in range(30):
        tick(core, arm, wall=arm.t)
    assert core.mode == "executing"
    core.executive_alive(arm.t)
    for k in range(60):
        tick(core, arm, wall=arm.t)
    assert core.mode in ("stopping", "idle") and "watchdog: no executive state for" in core.rejected_reason
    assert core.counts["watchdog_stops"] == 1


def test_a_busy_arm_refuses_a_second_trajectory_and_a_moving_one_refuses_to_start():
    core, arm = connected()
    arm.apply(core.command(cmd(trajectory=plan(GOAL)))[1])
    tick(core, arm, 5)
    ack, _ = core.command(cmd(trajectory=plan(GOAL, start=arm.q)))
    assert not ack.accepted and ack.reason == "busy (executing t): stop first"
    core, arm = connected(arm=Arm())
    arm.dq[:] = 0.05
    core.observe(arm.obs())
    ack, _ = core.command(cmd(trajectory=plan(GOAL)))
    assert not ack.accepted and ack.reason == "the arm is moving: stop it first"


def test_the_launcher_runs_franka_in_robot_sims_place_never_beside_it(tmp_path):
    from handover.launcher import Launcher
    from handover.shared.settings import LauncherSettings, Settings

    settings = Settings(cell="c", cache_dir=tmp_path, launcher=LauncherSettings(base_port=41000))
    launcher = Launcher(settings, ("planner", "tasker", "franka"))
    assert launcher.endpoint("franka") == launcher.endpoints["robot_sim"]  # the router listens on the same ports
    child = launcher.children["franka"]
    assert child.argv[-1] == "handover.services.franka" and child.env["HANDOVER_BUS__USER"] == "franka"
    assert child.env["HANDOVER_BUS__CONNECT"] == f'["{launcher.endpoints["robot_sim"]}"]'
    with pytest.raises(ValueError, match="franka stands in for robot_sim"):
        Launcher(settings, ("robot_sim", "franka"))
