"""The robot_sim shell: the stand-in for the Franka driver on the bus.

The interface a real driver must keep (and all it must keep):

- subscribe ``robot/command`` (RobotCommand): ``trajectory`` (time-parameterized joint
  trajectory, started only at rest and near its first point), ``gripper`` (width, speed),
  ``stop`` (smooth; ``estop`` latches until a stop with ``reset``). Refused commands are
  reported, never half-executed.
- publish ``robot/state`` (RobotState) at ``robot_sim.rate_hz`` (>= 100 Hz): joints, gripper
  width and whether it holds something, mode, trajectory progress, last accepted and last
  refused command with the reason.

Simulation only: it also reads ``truth`` (the world's block pose) to decide whether the closing
gripper holds the block, and publishes where the block is. The loop runs in the main thread at
a fixed period on the monotonic clock, applying queued commands first, then stepping the core
by the elapsed time in sub-steps of at most one period, then publishing. Commands arrive on
Zenoh's thread and only go into a bounded queue there.

The watchdog: it also reads ``tasker/state``. Once the executive has spoken, a trajectory
running while it has been silent for ``robot_sim.watchdog_s`` is stopped smoothly, and the stop
is reported as the last refusal (killing the tasker mid-trial used to leave the arm finishing
its trajectory with no one watching the person). A dead executive is not waited for: robot_sim
also watches the tasker's liveliness token (``alive/tasker``, declared by every service's runner),
and its deletion (the tasker's session ended: killed, crashed, stopped) stops a running
trajectory at the next control step, the same smooth stop, with its own reason
(``RobotSim.executive_gone``). The watchdog stays for an executive that hangs with its session up.

Status detail: the measured loop rate, the core's counts (accepted, refused, stops, grasps
held, closes on nothing, watchdog stops, stops for a
vanished executive), the mode, and the last refusal.
"""

from __future__ import annotations

import logging
import time
from collections import deque

from handover.services.robot_sim.core import RobotSim
from handover.shared import topics
from handover.shared.runtime import CommandInbox, PeerGone, ServiceContext, paced, service_main, tick_rate

NAME = "robot_sim"
QUEUE_DEPTH = 256
"""Commands waiting for the next control step (far more than a 10 Hz executive sends)."""

log = logging.getLogger("handover.robot_sim")


def setup(ctx: ServiceContext):
    cfg = ctx.settings.robot_sim
    sim = RobotSim(cfg)
    commands = CommandInbox(ctx, QUEUE_DEPTH)
    truth = ctx.bus.latest(topics.TRUTH)
    executive = ctx.bus.latest(topics.TASKER_STATE)  # the watchdog's input: the executive's 10 Hz state
    gone = PeerGone(ctx, topics.EXECUTIVE)  # the fast path: the executive's liveliness token deleted
    ticks: deque[float] = deque(maxlen=int(cfg.rate_hz * 2))

    def detail() -> dict:
        return {"rate_hz": round(tick_rate(ticks), 1), "mode": sim.mode, "gripper_width": round(sim.width, 4),
                "holding": int(sim.holding), "dropped_commands": commands.dropped,
                "executive_sessions_ended": gone.deletions, "last_refusal": sim.rejected_reason or None, **sim.counts}

    ctx.detail_fn = detail
    period = 1.0 / cfg.rate_hz

    def loop() -> None:
        last = time.monotonic()
        for _ in paced(ctx.stop, period):
            for cmd in commands.drain():
                ack = sim.command(cmd)
                if not ack.accepted:
                    ctx.bus.counters.error("RobotCommand refused", f"{cmd.command_id}: {ack.reason}", decode_error=False)
                    log.warning("refused %s %s: %s", cmd.kind, cmd.command_id, ack.reason)
            seen = truth.take(timeout=0)
            if seen is not None:
                sim.observe_truth(seen)
            said = executive.take(timeout=0)
            if said is not None:
                sim.executive_alive(said.speed_limit)
            if gone.take() and sim.executive_gone():
                log.warning("the executive's session ended mid-trajectory: stopping the arm")
            now = time.monotonic()
            elapsed, last = now - last, now
            while elapsed > 1e-9:
                d = min(elapsed, period)
                sim.step(d)
                elapsed -= d
            ctx.bus.publish(topics.ROBOT_STATE, sim.state(ctx.clock.now_ns(), ctx.settings.cell))
            ticks.append(now)
            ctx.state = sim.mode

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
