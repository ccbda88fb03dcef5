"""The bus: a Zenoh session with typed publish, subscribe, latest-value, query and queryable.

Every payload goes through :mod:`handover.shared.codec`; every topic is bound to its message type in
:mod:`handover.shared.topics`, so the helpers take a :class:`~handover.shared.topics.Topic` and check that the
message matches it. A received payload that does not decode or validate is counted per message
kind and per reason code (the codec raises nothing but :class:`~handover.shared.codec.DecodeError`,
whatever the bytes), logged with the reason, and dropped: a service never dies of bad input.
An exception raised by a subscriber's callback is counted and logged the same way. Every sample
it sends names its Zenoh encoding (:func:`~handover.shared.codec.zenoh_encoding`:
``application/octet-stream;handover/<Type>/v<version>``), for tools; decoding never depends on it. Logging is
rate-limited per kind of failure (:class:`Counters`): a flood of bad payloads costs a few log
lines, not a line -- or a traceback -- per payload.

Zenoh runs callbacks on its own threads, so callbacks must be quick: :meth:`Bus.latest` keeps
only the newest message (what a 10 Hz executive wants) and counts what it overwrote.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from handover.shared import access, topics
from handover.shared.codec import ENCODING_MIME, DecodeError, decode, encode, zenoh_encoding
from handover.shared.messages import Message
from handover.shared.settings import BusSettings, Settings

log = logging.getLogger("handover.bus")


class BusError(RuntimeError):
    """A bus operation failed: no reply, an error reply, or a closed session."""


def zenoh_config(bus: BusSettings) -> zenoh.Config:
    """The Zenoh configuration for these settings (explicit endpoints, no surprises). With
    ``bus.user`` set the session authenticates as that user (:mod:`handover.shared.access`): the
    routers of ``handover up`` and compose refuse a connection without valid credentials. A user
    without a password raises :class:`~handover.shared.access.AccessError`, saying what to set.
    With ``bus.root_ca_file`` set its ``tls/`` links verify the router's certificate with that CA; a
    ``tls/`` endpoint to connect to without it is an AccessError too (the router's certificate is
    signed by the project's private CA, which no system trust store holds)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(bus.mode))
    conf.insert_json5("listen/endpoints", json.dumps(bus.listen))
    conf.insert_json5("connect/endpoints", json.dumps(bus.connect))
    conf.insert_json5("connect/timeout_ms", json.dumps(int(bus.connect_timeout_s * 1000)))
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(bus.gossip_scouting))
    auth = access.usrpwd(bus)
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if bus.root_ca_file is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(bus.root_ca_file)))
    elif any(ep.startswith("tls/") for ep in bus.connect):
        raise access.AccessError(f"{', '.join(ep for ep in bus.connect if ep.startswith('tls/'))}: a tls/ endpoint needs the router's "
                                 "CA to verify it with: set HANDOVER_BUS__ROOT_CA_FILE")
    return conf


def publisher_qos(topic: topics.Topic) -> dict:
    """How a publisher of ``topic`` behaves under congestion (see ``Topic.latest``): a stream
    drops its samples rather than wait, at the data priority; every other topic blocks until
    its sample is queued, at the interactive priority, so a command never waits behind a
    camera frame in the same queue."""
    if topic.latest:
        return {"congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.DATA}
    return {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.INTERACTIVE_HIGH}


LOG_INTERVAL_S = 10.0
"""Least time between two log lines about the same kind of failure."""


class Counters:
    """What a service reports in its heartbeat: traffic, decode errors per kind, last error.

    The one place errors are counted and logged. ``decode_errors`` counts per message kind
    (the heartbeat's figure); ``errors`` counts every error by (kind, reason code). A kind of
    failure -- one (kind, code) pair -- is logged when first seen, then at most once every
    ``log_interval_s`` with how many were dropped since its last line, so the log stays bounded
    however fast bad payloads come.
    """

    def __init__(self, log_interval_s: float = LOG_INTERVAL_S, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self.msgs_in = 0
        self.msgs_out = 0
        self.decode_errors: Counter[str] = Counter()
        self.errors: Counter[tuple[str, str]] = Counter()
        self.last_error: str | None = None
        self._log_interval_s = log_interval_s
        self._clock = clock
        self._last_logged: dict[tuple[str, str], tuple[float, int]] = {}  # key -> (when, count then)

    def received(self) -> None:
        with self._lock:
            self.msgs_in += 1

    def sent(self) -> None:
        with self._lock:
            self.msgs_out += 1

    def error(self, kind: str, reason: str, decode_error: bool = True, code: str = "error",
              exc: BaseException | None = None) -> None:
        """Count an error of ``kind`` with its reason ``code``; log it unless this kind of
        failure was logged less than ``log_interval_s`` ago (``exc``: add its traceback)."""
        key = (kind, code)
        with self._lock:
            if decode_error:
                self.decode_errors[kind] += 1
            self.errors[key] += 1
            count = self.errors[key]
            self.last_error = f"{kind}: {reason}" if not reason.startswith(kind) else reason
            now = self._clock()
            last = self._last_logged.get(key)
            if last is not None and now - last[0] < self._log_interval_s:
                return
            self._last_logged[key] = (now, count)
        what = f"dropped a bad {kind}" if decode_error else f"{kind} failed"
        since = f"{count - last[1] - 1} more since the last line" if last is not None else "first of its kind"
        log.log(logging.ERROR if exc is not None else logging.WARNING, "%s (%s; %s, logged at most every %g s): %s",
                what, code, since, self._log_interval_s, reason, exc_info=exc)


class Latest:
    """The newest message of one topic, with a count of those overwritten before being read."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: Any = None
        self._version = 0
        self._read_version = 0
        self.dropped = 0

    def _put(self, msg: Any) -> None:
        with self._cond:
            if self._version != self._read_version and self._value is not None:
                self.dropped += 1
            self._value = msg
            self._version += 1
            self._cond.notify_all()

    def get(self) -> Any:
        """The newest message (or None), without marking it read."""
        with self._cond:
            return self._value

    def take(self, timeout: float | None = None) -> Any:
        """The newest unread message, waiting up to ``timeout`` s for one; None if none came."""
        with self._cond:
            if self._version == self._read_version:
                self._cond.wait_for(lambda: self._version != self._read_version, timeout)
            if self._version == self._read_version:
                return None
            self._read_version = self._version
            return self._value


class Bus:
    """One process's Zenoh session, bound to a cell and a service name."""

    def __init__(self, settings: Settings, service: str, counters: Counters | None = None):
        self.settings = settings
        self.cell = settings.cell
        self.service = service
        self.counters = counters or Counters()
        try:
            self._session = zenoh.open(zenoh_config(settings.bus))
        except zenoh.ZError as exc:  # a client that reaches no router: say where and as whom
            who = f" as {settings.bus.user}" if settings.bus.user else " without credentials"
            raise BusError(f"{service} cannot join the bus at {', '.join(settings.bus.connect) or '(no endpoint)'}{who}: {exc} "
                           "(is the router up, and are the credentials right?)") from None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._keep: list[Any] = []  # subscribers, queryables, tokens: alive as long as the bus
        self._lock = threading.Lock()
        self._closed = False

    # -- publish / subscribe ------------------------------------------------------------------

    def publish(self, topic: topics.Topic, msg: Message, service: str | None = None) -> None:
        """Encode and put ``msg`` on ``topic`` (its type must be the topic's)."""
        if not isinstance(msg, topic.type):
            raise TypeError(f"{topic.name} carries {topic.type.__name__}, not {type(msg).__name__}")
        key = topic.key(self.cell, service)
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self._session.declare_publisher(key, encoding=zenoh.Encoding(zenoh_encoding(topic.type.__name__)),
                                                          **publisher_qos(topic))
                    self._publishers[key] = pub
        pub.put(encode(msg))
        self.counters.sent()

    def put_raw(self, key: str, payload: bytes, encoding: str = ENCODING_MIME, attachment: bytes | None = None,
                block: bool = True) -> None:
        """Put bytes on a key as they are, with the Zenoh ``encoding`` named (tests use it to send
        malformed payloads, the ROS 2 bridge its CDR samples with rmw_zenoh's ``attachment``). With
        ``block`` it blocks rather than drops under congestion, so every one of them arrives."""
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._session.put(key, payload, encoding=zenoh.Encoding(encoding), attachment=attachment, congestion_control=cc)

    def subscribe(self, topic: topics.Topic, callback: Callable[[Any], None], service: str | None = None) -> None:
        """Call ``callback(msg)`` for each valid message on ``topic``; bad ones are counted."""
        kind = topic.type.__name__

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), topic.type)
            except DecodeError as exc:  # the codec raises nothing else
                self.counters.error(kind, str(exc), code=exc.code)
                return
            self.counters.received()
            try:
                callback(msg)
            except Exception as exc:  # a bug in a handler must not kill the session's thread
                self.counters.error(f"{kind} handler", f"{type(exc).__name__}: {exc}", decode_error=False,
                                    code=type(exc).__name__, exc=exc)

        self._keep.append(self._session.declare_subscriber(topic.key(self.cell, service), on_sample))

    def latest(self, topic: topics.Topic, service: str | None = None) -> Latest:
        """A :class:`Latest` slot that always holds the newest message of ``topic``."""
        slot = Latest()
        self.subscribe(topic, slot._put, service)
        return slot

    # -- query / queryable --------------------------------------------------------------------

    def query(self, topic: topics.Topic, request: Message, timeout: float = 5.0) -> Message:
        """Send ``request`` to the queryable on ``topic`` and return its reply, decoded as the
        topic's ``reply`` type."""
        if topic.reply is None:
            raise TypeError(f"{topic.name} is not a queryable")
        if not isinstance(request, topic.type):
            raise TypeError(f"{topic.name} takes {topic.type.__name__}, not {type(request).__name__}")
        replies = self._session.get(topic.key(self.cell), payload=encode(request), timeout=timeout,
                                    encoding=zenoh.Encoding(zenoh_encoding(topic.type.__name__)))
        self.counters.sent()
        for reply in replies:
            if reply.ok is not None:
                self.counters.received()
                return decode(reply.ok.payload.to_bytes(), topic.reply)
            raise BusError(f"{topic.name}: {reply.err.payload.to_string()}")
        raise BusError(f"{topic.name}: no reply within {timeout:.1f} s (is the service up?)")

    def queryable(self, topic: topics.Topic, handler: Callable[[Any], Message]) -> None:
        """Serve ``topic``: decode each request, reply with ``handler(request)``.

        A request that does not decode gets an error reply naming the field and the reason; so
        does one whose handler raises ``ValueError``. The handler runs on a Zenoh thread.
        """
        kind = topic.type.__name__

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            try:
                request = decode(payload.to_bytes() if payload is not None else b"", topic.type)
            except DecodeError as exc:
                self.counters.error(kind, str(exc), code=exc.code)
                query.reply_err(f"bad request: {exc}", encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            self.counters.received()
            try:
                reply = handler(request)
            except ValueError as exc:
                self.counters.error(f"{kind} handler", str(exc), decode_error=False)
                query.reply_err(f"bad request: {exc}", encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            except Exception as exc:
                self.counters.error(f"{kind} handler", f"{type(exc).__name__}: {exc}", decode_error=False,
                                    code=type(exc).__name__, exc=exc)
                query.reply_err(f"internal error: {type(exc).__name__}: {exc}", encoding=zenoh.Encoding.TEXT_PLAIN)
                return
            query.reply(query.key_expr, encode(reply), encoding=zenoh.Encoding(zenoh_encoding(type(reply).__name__)))
            self.counters.sent()

        self._keep.append(self._session.declare_queryable(topic.key(self.cell), on_query))

    # -- liveliness ---------------------------------------------------------------------------

    def declare_alive(self) -> None:
        """Declare this service's liveliness token; it vanishes when the session ends."""
        self._keep.append(self._session.liveliness().declare_token(topics.alive_key(self.cell, self.service)))

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token on ``key`` (the ROS 2 bridge's discovery tokens); it vanishes
        with the session."""
        self._keep.append(self._session.liveliness().declare_token(key))

    @property
    def zid(self) -> str:
        """This session's Zenoh id (rmw_zenoh puts it in a node's liveliness tokens)."""
        return str(self._session.info.zid())

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(service, alive)`` as tokens appear and vanish (present ones first)."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(topics.service_of(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)

        key = topics.alive_key(self.cell)
        self._keep.append(self._session.liveliness().declare_subscriber(key, on_sample, history=True))

    def alive(self, timeout: float = 1.0) -> set[str]:
        """The services of this cell whose liveliness tokens are visible now."""
        names = set()
        for reply in self._session.liveliness().get(topics.alive_key(self.cell), timeout=timeout):
            if reply.ok is not None:
                names.add(topics.service_of(str(reply.ok.key_expr)))
        return names

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for obj in reversed(self._keep):
            try:
                obj.undeclare()
            except Exception:  # already gone with a dead session
                pass
        self._keep.clear()
        self._publishers.clear()
        self._session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now, for an explicit loopback endpoint."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_port_block(n: int, host: str = "127.0.0.1", tries: int = 200) -> int:
    """A base port with ``n`` consecutive ports free on ``host`` from it (the launcher's layout:
    a router and one port per service); ValueError when none is found in ``tries`` draws."""
    import random

    rng = random.Random()
    for _ in range(tries):
        base = rng.randint(20000, 60000)
        socks = []
        try:
            for i in range(n):
                s = socket.socket()
                socks.append(s)
                s.bind((host, base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise ValueError(f"no {n} consecutive free ports on {host} found in {tries} tries")


def wait_for(predicate: Callable[[], bool], timeout: float, period: float = 0.05) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` s pass; True if it held."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(period)
