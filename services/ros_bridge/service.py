"""The ros_bridge shell: the cell's messages in, rmw_zenoh samples and Foxglove messages out.

Why a bridge and not ROS 2 in every service: the services speak the project's own wire format
(docs/architecture.md), which no ROS 2 tool reads; a separate, optional process turns what they
say into ROS 2 messages (:mod:`handover.services.ros_bridge.core`) without the services knowing,
and a deployment that needs no ROS 2 runs without it.

What it does on the bus, as user ``ros_bridge`` (whose rights :mod:`handover.shared.access`
limits to reading the cell and putting exactly the keys of :data:`handover.shared.ros2.ROS_TOPICS`):

- subscribes to the cell's topics the core reads; a payload that does not decode is counted and
  dropped by the bus, as in every service;
- declares one ROS 2 node (``/<cell>/handover_bridge``) and one publisher per ROS 2 topic as
  rmw_zenoh's liveliness tokens, so ``ros2 topic list`` and zenoh-ros2-sdk find them;
- puts each ROS 2 message on ``<domain>/<topic>/<DDS type>/<type hash>`` with its CDR payload,
  the Zenoh encoding ``application/cdr;<ROS type>`` and rmw_zenoh's attachment (sequence number,
  source timestamp, this publisher's GID). Samples are dropped, not queued, when the network is
  congested: a viewer wants the newest frame.

With ``ros_bridge.foxglove_port`` (``--foxglove-port``) it also runs a Foxglove WebSocket server
(foxglove-sdk) with one channel per ROS 2 topic, same name, ``ros2msg`` schema, CDR messages.

Zenoh calls back on its own threads, so the callbacks only queue the message (at most
:data:`QUEUE` waiting; the oldest is dropped and counted beyond that) and the main thread converts
and publishes.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections import Counter, deque

from handover.services.ros_bridge.core import INPUTS, Out, RosView
from handover.shared import ros2, topics
from handover.shared.codec import CDR_MIME
from handover.shared.messages import Message
from handover.shared.runtime import ServiceContext, service_main

NAME = "ros_bridge"
QUEUE = 64
"""Most messages waiting for conversion; beyond it the oldest is dropped (and counted)."""
WAIT_S = 0.1
"""Longest wait for a message before the stop event is looked at again."""
SOURCES: tuple[topics.Topic, ...] = tuple(t for t in topics.TOPICS if t.type in INPUTS and t.reply is None)
"""The cell's topics the bridge subscribes to."""

log = logging.getLogger("handover.ros_bridge")


class FoxgloveSink:
    """A Foxglove WebSocket server with one CDR channel per ROS 2 topic (foxglove-sdk)."""

    def __init__(self, host: str, port: int, name: str):
        import foxglove

        from handover.shared.feed.msgdefs import msgdef

        self._context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        self.channels = {
            t.name: foxglove.Channel(t.name, message_encoding="cdr", context=self._context,
                                     schema=foxglove.Schema(name=t.type, encoding="ros2msg", data=msgdef(t.type).encode()))
            for t in ros2.ROS_TOPICS
        }
        log.info("Foxglove WebSocket server on ws://%s:%d", host, self.server.port)

    def log(self, out: Out) -> None:
        self.channels[out.topic.name].log(out.cdr, log_time=out.stamp_ns)

    def close(self) -> None:
        self.server.stop()


class Bridge:
    """The shell of one bridge process: queue, convert, publish."""

    def __init__(self, ctx: ServiceContext, view: RosView, foxglove: FoxgloveSink | None = None):
        self.ctx = ctx
        self.view = view
        self.foxglove = foxglove
        self.domain = ctx.settings.ros_bridge.domain_id
        self._queue: deque[Message] = deque()
        self._cond = threading.Condition()
        self.dropped = 0
        self.published: Counter[str] = Counter()
        self._seq: Counter[str] = Counter()
        self._gids = {t.name: os.urandom(ros2.GID_SIZE) for t in ros2.ROS_TOPICS}

    def declare(self) -> None:
        """The ROS 2 graph's view of the bridge: one node, one publisher per topic."""
        bus, cell = self.ctx.bus, self.ctx.settings.cell
        bus.declare_token(ros2.node_token(self.domain, bus.zid, cell))
        for i, t in enumerate(ros2.ROS_TOPICS, 1):
            bus.declare_token(ros2.publisher_token(self.domain, bus.zid, cell, t, entity_id=i))
        for source in SOURCES:
            bus.subscribe(source, self.enqueue)

    def enqueue(self, msg: Message) -> None:
        """Zenoh's callback: queue and return at once."""
        with self._cond:
            if len(self._queue) >= QUEUE:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(msg)
            self._cond.notify()

    def publish(self, out: Out) -> None:
        t = out.topic
        self._seq[t.name] += 1
        att = ros2.attachment(self._seq[t.name], time.time_ns(), self._gids[t.name])
        self.ctx.bus.put_raw(t.key(self.domain), out.cdr, encoding=f"{CDR_MIME};{t.type}", attachment=att, block=False)
        self.published[t.name] += 1
        self.ctx.bus.counters.sent()
        if self.foxglove is not None:
            self.foxglove.log(out)

    def step(self, timeout: float = WAIT_S) -> bool:
        """Convert and publish the oldest queued message; False when none came within ``timeout``."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: bool(self._queue), timeout):
                return False
            msg = self._queue.popleft()
        try:
            outs = self.view.convert(msg)
        except Exception as exc:  # a message the core cannot map must not stop the bridge
            self.ctx.bus.counters.error(f"{type(msg).__name__} conversion", f"{type(exc).__name__}: {exc}",
                                        decode_error=False, code=type(exc).__name__, exc=exc)
            return True
        for out in outs:
            self.publish(out)
        return True

    def run(self) -> None:
        try:
            while not self.ctx.stop.is_set():
                self.step()
        finally:
            if self.foxglove is not None:
                self.foxglove.close()

    def detail(self) -> dict:
        d: dict[str, float | int | str | None] = {"domain_id": self.domain, "dropped": self.dropped,
                                                  "robot_skipped": self.view.skipped}
        d.update({f"out{t.name.replace('/', '_')}": self.published[t.name] for t in ros2.ROS_TOPICS})
        if self.foxglove is not None:
            d["foxglove_port"] = self.foxglove.server.port
        return d


def setup(ctx: ServiceContext):
    from handover.shared.panda import tcp_pose

    cfg = ctx.settings.ros_bridge
    foxglove = FoxgloveSink(cfg.foxglove_host, cfg.foxglove_port, f"handover {ctx.settings.cell}") if cfg.foxglove_port else None
    bridge = Bridge(ctx, RosView(cfg.robot_rate_hz, tcp_pose), foxglove)
    bridge.declare()
    ctx.detail_fn = bridge.detail
    return bridge.run


def cli_args(argv: list[str]) -> list[str]:
    """The bridge's own short flag: ``--foxglove-port N`` is ``--ros_bridge.foxglove_port N``."""
    out = []
    for a in argv:
        if a == "--foxglove-port" or a.startswith("--foxglove-port="):
            a = a.replace("--foxglove-port", "--ros_bridge.foxglove_port", 1)
        out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, cli_args(sys.argv[1:] if argv is None else argv))
