"""The franka shell: a Franka arm (or franky-sim) on the bus, in robot_sim's place.

It keeps robot_sim's interface (services/robot_sim/service.py) and adds only what a real arm
has: subscribe ``robot/command``, publish ``robot/state`` at ``franka.rate_hz`` (>= 100 Hz) from
the robot's own readings, watch ``tasker/state`` (the watchdog) and the tasker's liveliness token
(its deletion, a dead executive, stops a running trajectory at once: robot_sim's rule). The loop runs in the main
thread at a fixed period on the monotonic clock: read the robot, apply queued commands, let
the core decide, carry out its actions on franky, publish. Commands arrive on Zenoh's thread
and only go into a bounded queue there.

The robot may not be there: at start, or because it went away (franky-sim restarted, a cable,
the control box). Then the service keeps running, refuses motions with the reason, publishes
no RobotState (no arm to describe: the executive sees the robot gone), says ``disconnected``
and why in its heartbeat, and tries again every ``franka.reconnect_s``. When the robot is back
the state flows again and the heartbeat counts the reconnection. An estop latched meanwhile
still holds.

Status detail: connected, host, model, the measured loop rate, reconnections, the connection's
state, the robot's last error, the last trajectory's tracking error, the core's counts.
"""

from __future__ import annotations

import logging
import time
from collections import deque

from handover.services.franka.core import FrankaCore
from handover.services.franka.link import FrankyLink, LinkError, MotionError
from handover.shared import topics
from handover.shared.runtime import CommandInbox, PeerGone, ServiceContext, paced, service_main, tick_rate

NAME = "franka"
QUEUE_DEPTH = 256
"""Commands waiting for the next control step (far more than a 10 Hz executive sends)."""

log = logging.getLogger("handover.franka")


def setup(ctx: ServiceContext):
    cfg = ctx.settings.franka
    core = FrankaCore(cfg)
    link = FrankyLink(cfg)
    commands = CommandInbox(ctx, QUEUE_DEPTH)
    executive = ctx.bus.latest(topics.TASKER_STATE)
    gone = PeerGone(ctx, topics.EXECUTIVE)  # the executive's liveliness token deleted: stop at once (robot_sim's rule)
    ticks: deque[float] = deque(maxlen=int(cfg.rate_hz * 2))
    clocks: deque[tuple[float, float]] = deque(maxlen=int(cfg.rate_hz * 2))
    """(wall, robot) clock pairs: a simulator on a busy machine runs slower than real time."""
    figures = {"reconnects": 0, "connects": 0}
    said: dict[str, str | None] = {"connect_error": None}

    def detail() -> dict:
        rate = tick_rate(ticks)
        tr = core.tracking
        c = list(clocks)
        pace = (c[-1][1] - c[0][1]) / (c[-1][0] - c[0][0]) if len(c) > 1 and c[-1][0] > c[0][0] else None
        return {"connected": int(core.connected), "connection": core.connection,
                "reconnect_error": core.retry_error or None, "host": cfg.host, "model": cfg.model,
                "dynamics_factor": cfg.dynamics_factor, "rate_hz": round(rate, 1) if core.connected else 0.0, "mode": core.mode,
                "robot_clock_rate": None if pace is None or not core.connected else round(pace, 3),
                "robot_error": core.error or None, "last_refusal": core.rejected_reason or None,
                "tracking_trajectory": tr.trajectory_id or None, "tracking_max_rad": None if tr.max_rad is None else round(tr.max_rad, 5),
                "tracking_rms_rad": None if tr.rms_rad is None else round(tr.rms_rad, 5),
                "settle_s": None if tr.settle_s is None else round(tr.settle_s, 3),
                "dropped_commands": commands.dropped,
                "executive_sessions_ended": gone.deletions, **figures, **core.counts}

    ctx.detail_fn = detail
    period = 1.0 / cfg.rate_hz

    def lose(reason: str) -> None:
        was = core.connected
        link.drop()
        core.lost(reason)
        ctx.state = "disconnected"
        if was:
            log.error("lost the robot at %s: %s; trying again every %g s", cfg.host, reason, cfg.reconnect_s)
            ctx.bus.counters.error("robot", f"connection lost: {reason}", decode_error=False)

    def carry_out(actions) -> None:
        for action in actions:
            try:
                link.execute(action)
            except MotionError as exc:
                core.robot_failed(str(exc))
                ctx.bus.counters.error("robot", f"{type(action).__name__}: {exc}", decode_error=False)
                log.warning("the robot refused %s: %s", type(action).__name__, exc)
            except LinkError as exc:
                lose(str(exc))
                return

    def connect() -> None:
        try:
            caps = link.connect()
        except LinkError as exc:
            if str(exc) != said["connect_error"]:  # say it once, not every reconnect_s
                log.warning("%s; trying again every %g s", exc, cfg.reconnect_s)
            said["connect_error"] = str(exc)
            core.lost(str(exc))
            ctx.state = "disconnected"
            return
        said["connect_error"] = None
        figures["connects"] += 1
        if figures["connects"] > 1:
            figures["reconnects"] += 1
        core.reconnected(caps)
        log.info("connected to the robot at %s (%s, gripper %s)", cfg.host, cfg.model, "yes" if link.gripper else "none")

    schedule = {"next_connect": 0.0}

    def tick(now: float) -> None:
        if not link.connected and now >= schedule["next_connect"]:
            connect()
            schedule["next_connect"] = now + cfg.reconnect_s
        if link.connected:
            try:
                reason = link.poll()
                if reason is not None:
                    core.robot_failed(reason)
                    ctx.bus.counters.error("robot", reason, decode_error=False)
                    log.warning("the robot aborted a motion: %s", reason)
                for action, ok, why in link.gripper_results():
                    core.gripper_result(action, ok, why)
                core.observe(link.read(now))
            except LinkError as exc:
                lose(str(exc))
                schedule["next_connect"] = now + cfg.reconnect_s
        for cmd in commands.drain():
            ack, actions = core.command(cmd)
            if not ack.accepted:
                ctx.bus.counters.error("RobotCommand refused", f"{cmd.command_id}: {ack.reason}", decode_error=False)
                log.warning("refused %s %s: %s", cmd.kind, cmd.command_id, ack.reason)
            elif link.connected:
                carry_out(actions)
        told = executive.take(timeout=0)
        if told is not None:
            core.executive_alive(now, told.speed_limit)
        if gone.take() and link.connected:
            stop = core.executive_gone()
            if stop:
                log.warning("the executive's session ended mid-trajectory: stopping the arm")
                carry_out(stop)
        if link.connected:
            carry_out(core.step())
        state = core.state(ctx.clock.now_ns(), ctx.settings.cell)
        if state is not None:
            ctx.bus.publish(topics.ROBOT_STATE, state)
            ticks.append(now)
            clocks.append((now, core.obs.t))
            ctx.state = core.mode

    def loop() -> None:
        for _ in paced(ctx.stop, period):
            try:
                tick(time.monotonic())
            except Exception as exc:  # a bug must not take the arm's driver down: a velocity command runs out by itself
                ctx.bus.counters.error("franka", f"{type(exc).__name__}: {exc}", decode_error=False, code="tick", exc=exc)
        link.close()

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
