"""``handover fuzz``: malformed messages against the running services, and what became of them.

Issue 13 asks to show that bad input kills nothing and escapes no count: >= 10^5 malformed
payloads per subscribed topic plus a flood, then crashes (0), uncounted decode failures (0), the
memory each service grew by and its longest heartbeat gap. This module has two parts:

- **The payloads** (:class:`PayloadGenerator`, pure: no bus, no clock). Each kind in
  :data:`KINDS` mutates the valid encoding of an example message (:func:`examples`) or makes
  bytes from scratch, from a seeded RNG, so a run can be repeated. Every payload is checked
  with :func:`handover.shared.codec.decode` before it is handed out and kept only if the codec
  refuses it with a ``DecodeError``: a bit flip in an array buffer, or a cut through trailing
  padding, yields a *valid* message, and a valid ``RobotCommand`` would move the arm and would
  not be a decode failure to count. Anything other than a ``DecodeError`` from the codec is a
  bug in it and propagates.
- **The run** (:func:`run_fuzz`): the six services started as ``handover up`` starts them (one
  :class:`~handover.launcher.Launcher`, its router, on free loopback ports), in a private cache
  folder so the run's generated bus credentials, panel token and trial ledger stay out of the
  user's. The fuzzer joins that router with those credentials, as each topic's rightful
  publisher (the ACL refuses anyone else's put at the router, and a payload the router drops
  tests no service). Decode failures are counted by each service's bus
  (:class:`handover.shared.bus.Counters`) and published per message kind in its heartbeat
  (``ServiceStatus.decode_errors``): the run compares them with what it sent, times how many
  subscriptions the service holds on the topic (:data:`LISTENERS`).

Every put uses Zenoh's BLOCK congestion control, the flood's too, so every payload sent reaches
every subscriber and "sent x subscriptions = counted" must hold exactly.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import struct
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import annotated_types
import numpy as np
from pydantic import BaseModel

from handover.shared import messages as m
from handover.shared import topics
from handover.shared.bus import free_port_block
from handover.shared.codec import (
    MAGIC,
    MAX_ARRAYS,
    MAX_DEPTH,
    MAX_HEADER_BYTES,
    MAX_NDIM,
    SCHEMA_VERSION,
    ArraySpec,
    DecodeError,
    decode,
    encode,
)

KINDS: tuple[str, ...] = (
    "bit_flip", "truncate", "header_corrupt", "deep_nesting", "huge_size", "wrong_field_type", "non_finite",
    "oversize_array", "random_bytes", "wrong_type",
)
"""Every kind of malformed payload, in the order the generator cycles through them."""

MAX_TRIES = 64
"""Candidates a kind may draw before it must have found one the codec refuses."""

_PREFIX = struct.Struct("<4sHHI")  # the wire prefix of docs/architecture.md, "Wire format"


# ---------------------------------------------------------------------------------------------
# The payloads (pure)


def examples(cell: str = "cell0") -> dict[type[m.Message], m.Message]:
    """One valid message of every type, each field filled (arrays included), for mutating."""
    rng = np.random.default_rng(0)
    pose = m.Pose(position=(0.5, 0.0, 0.3), orientation=(0.0, 0.0, 0.0, 1.0))
    n = 12
    traj = m.Trajectory(trajectory_id="fuzz", times=np.linspace(0.1, 1.2, n), positions=rng.uniform(-1, 1, (n, 7)),
                        velocities=rng.uniform(-0.5, 0.5, (n, 7)))
    quats = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (m.JOINT_COUNT, 1))
    bodies = [m.Body(body_id=i, positions=rng.normal(0, 0.3, (m.JOINT_COUNT, 3)).astype(np.float32), orientations=quats,
                     confidence=np.full(m.JOINT_COUNT, 2, np.uint8)) for i in (1, 2)]
    candidate = m.CandidateOutcome(index=0, theta_y=0.1, theta_z=-0.2, outcome="ok", detail="fuzz", grasp_pose=pose, standoff_pose=pose)
    block = (0.05, 0.05, 0.05)
    common = {"stamp_ns": 1_700_000_000_000_000_000, "cell": cell}
    msgs = [
        m.DepthFrame(**common, seq=7, depth=rng.integers(0, 4000, (48, 64), dtype=np.uint16)),
        m.CameraInfo(**common, width=640, height=576, fx=504.0, fy=504.5, cx=320.0, cy=288.0, distortion=[0.1, -0.05, 0.0, 0.0, 0.01],
                     depth_mode="NFOV_UNBINNED", base_from_camera=pose),
        m.BodyFrame(**common, bodies=bodies),
        m.Truth(**common, subject="s01", hands=[m.TruthHand(side="right", label="pinch-side", holding=True, hand_position=(0.5, 0.0, 0.3),
                                                            object_pose=(0.5, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0), object_size=block)]),
        m.GraspEstimate(**common, source_stamp_ns=1, body_id=1, side="right", status="ok", label="pinch-side", probabilities=[1 / 7] * 7,
                        entropy=1.9, hand_has_obj=True, hand_position=(0.5, 0.0, 0.3), hand_pose=pose, grasp_pose=pose, n_points=512,
                        latency_ms=12.5, object_pose=pose, object_size=block, object_sigma_m=0.004, object_points=90,
                        hand_points=[(0.5, 0.01 * i, 0.3) for i in range(8)]),
        m.PlanRequest(**common, request_id="fuzz-1", kind="grasp", q_start=(0.0, -0.78, 0.0, -2.36, 0.0, 1.57, 0.78), label="pinch-side",
                      object_pose=pose, hand_pose=pose, object_size=block, camera_position=(1.2, 0.0, 1.0),
                      obstacles=[m.Sphere(name="head", center=(0.6, 0.0, 0.8), radius=0.1),
                                 m.Capsule(name="arm", a=(0.6, 0.2, 0.3), b=(0.8, 0.3, 0.3), radius=0.05),
                                 m.Box(name="table", pose=pose, size=(1.0, 1.0, 0.05)),
                                 m.Cylinder(name="can", pose=pose, radius=0.03, length=0.1)]),
        m.PlanResult(**common, request_id="fuzz-1", ok=True, trajectory=traj, approach=traj, chosen=0, candidates=[candidate],
                     planning_time_s=0.05),
        m.RobotState(**common, q=(0.0, -0.78, 0.0, -2.36, 0.0, 1.57, 0.78), gripper_width=0.08, mode="executing", trajectory_id="fuzz",
                     trajectory_progress=0.5, object_position=(0.5, 0.0, 0.3)),
        m.RobotCommand(**common, command_id="fuzz-1", kind="trajectory", trajectory=traj),
        m.TaskerState(**common, tick=3, operator="approach", logical_state={"hand_visible": True, "holding": False}, trial_id="trial-1",
                      goal=candidate, note="fuzz", advice="raise the block"),
        m.Control(**common, action="set_method", method="simple"),
        m.TrialRecord(**common, trial_id="trial-1", method="ours", scenario="fuzz", outcome="success", planning_success_rate=1.0,
                      grasp_success_rate=1.0, action_execution_s=3.0, total_execution_s=5.0, trial_duration_s=6.0, plans_followed=1,
                      object_position=(0.5, 0.0, 0.3), ticks=60),
        m.TrialsQuery(**common),
        m.ServiceStatus(**common, service="franka", pid=1, uptime_s=2.5, msgs_in=3, msgs_out=4, decode_errors={"DepthFrame": 1},
                        last_error="none", detail={"rate_hz": 100.0, "mode": "idle", "n": 3}),
    ]
    msgs.append(m.TrialBacklog(**common, records=[x for x in msgs if isinstance(x, m.TrialRecord)]))
    return {type(x): x for x in msgs}


@dataclass(frozen=True)
class Payload:
    """One malformed payload: its kind (:data:`KINDS`) and the codec's reason code for refusing it."""

    kind: str
    data: bytes
    code: str


def refusal(data: bytes, cls: type[BaseModel]) -> str | None:
    """The codec's reason code for refusing ``data`` as ``cls``, or None when it decodes.
    Only ``DecodeError`` is caught: anything else the codec raises is a bug and propagates."""
    try:
        decode(data, cls)
    except DecodeError as exc:
        return exc.code
    return None


def assemble(header: bytes, buffers: bytes = b"", magic: bytes = MAGIC, version: int = SCHEMA_VERSION,
             hlen: int | None = None) -> bytes:
    """A payload from its parts, laid out as the codec lays it out (``hlen``: lie about the
    header's length)."""
    head = _PREFIX.pack(magic, version, 0, len(header) if hlen is None else hlen) + header
    return head + b"\0" * (-len(head) % 8) + buffers


def _dump(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=True).encode()


def _leaves(node: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    """Every (path, value) below ``node`` that is no container, array references excluded."""
    if isinstance(node, dict):
        if len(node) == 1 and "$nd" in node:
            return
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


def _set(node: Any, path: tuple, value: Any) -> None:
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value


_PLACEHOLDER = "\u0000fuzz\u0000"
_WRONG_VALUES: tuple[Any, ...] = (None, True, False, -1, -(2**63), 2**80, 1.5, "", "x", "9" * 40, [], [1, "a", None], {}, {"k": 1},
                                   {"$nd": 9999}, {"$nd": -1}, {"$nd": "0"}, {"$nd": 0.5}, [[[]]], "\ud800")


class _Base:
    """A valid encoding taken apart: prefix fields, header JSON, buffer area."""

    def __init__(self, msg: m.Message):
        self.cls = type(msg)
        self.payload = encode(msg)
        _, _, _, hlen = _PREFIX.unpack_from(self.payload)
        self.header_end = _PREFIX.size + hlen
        self.header_bytes = self.payload[_PREFIX.size:self.header_end]
        start = self.header_end + (-self.header_end % 8)
        self.buffers = self.payload[start:]
        header = json.loads(self.header_bytes)
        self.fields = list(header["body"])
        self.leaves = [p for p, _ in _leaves(header["body"])]
        self.numbers = [p for p, v in _leaves(header["body"]) if type(v) in (int, float)]
        self.specs = header["arrays"]
        self.required = [n for n, f in self.cls.model_fields.items() if f.is_required()]
        self.caps = {n: md.max_length for n, f in self.cls.model_fields.items() for md in f.metadata
                     if isinstance(md, annotated_types.MaxLen)}
        self.array_specs = _array_specs(self.cls)

    def header(self) -> dict:
        """A fresh copy of the header to mutate."""
        return json.loads(self.header_bytes)


def _array_specs(cls: type[BaseModel]) -> list[ArraySpec]:
    """The ArraySpec of every array field reachable from ``cls`` (nested models included)."""
    out: list[ArraySpec] = []
    seen: set[type] = set()

    def walk(t: Any) -> None:
        if isinstance(t, type) and issubclass(t, BaseModel):
            if t in seen:
                return
            seen.add(t)
            for f in t.model_fields.values():
                out.extend(md for md in f.metadata if isinstance(md, ArraySpec))
                walk(f.annotation)
        for a in getattr(t, "__args__", ()) or ():
            walk(a)

    walk(cls)
    return out


class PayloadGenerator:
    """Malformed payloads for one message type, from ``seed``: :meth:`next` cycles through
    :data:`KINDS`, so any ``len(KINDS)`` consecutive payloads hold every kind. Each payload is
    refused by the codec as ``cls`` (checked here, see the module's docstring)."""

    def __init__(self, cls: type[m.Message], seed: int = 0, cell: str = "cell0", kinds: tuple[str, ...] = KINDS):
        unknown = set(kinds) - set(KINDS)
        if unknown or not kinds:
            raise ValueError(f"unknown payload kinds {sorted(unknown)}; expected some of {', '.join(KINDS)}")
        ex = examples(cell)
        if cls not in ex:
            raise ValueError(f"no example message of type {cls.__name__}")
        self.cls = cls
        self.kinds = tuple(kinds)
        self.rng = random.Random(f"{seed}/{cls.__name__}")  # str seeds hash with sha512: the same on every run
        self.base = _Base(ex[cls])
        self.others = {k.__name__: (encode(v), json.loads(_Base(v).header_bytes)) for k, v in ex.items() if k is not cls}
        self._i = 0

    def next(self) -> Payload:
        kind = self.kinds[self._i % len(self.kinds)]
        self._i += 1
        make = getattr(self, f"_{kind}")
        for _ in range(MAX_TRIES):
            data = make()
            code = refusal(data, self.cls)
            if code is not None:
                return Payload(kind, data, code)
        raise RuntimeError(f"{kind}: {MAX_TRIES} candidates for {self.cls.__name__} in a row all decoded (a generator bug)")

    def take(self, n: int) -> list[Payload]:
        return [self.next() for _ in range(n)]

    # -- the kinds ----------------------------------------------------------------------------

    def _with_header(self, header: Any, buffers: bytes | None = None) -> bytes:
        return assemble(_dump(header), self.base.buffers if buffers is None else buffers)

    def _bit_flip(self) -> bytes:
        r, data = self.rng, bytearray(self.base.payload)
        for _ in range(r.randint(1, 8)):
            pos = r.randrange(self.base.header_end) if r.random() < 0.85 else r.randrange(len(data))
            data[pos] ^= 1 << r.randrange(8)
        return bytes(data)

    def _truncate(self) -> bytes:
        return self.base.payload[:self.rng.randrange(len(self.base.payload))]

    def _header_corrupt(self) -> bytes:
        r, b = self.rng, self.base
        hb, bufs, hlen = b.header_bytes, b.buffers, len(b.header_bytes)
        v = r.randrange(12)
        if v == 0:
            magic = r.randbytes(4)
            return assemble(hb, bufs, magic=magic if magic != MAGIC else b"HOVX")
        if v == 1:
            return assemble(hb, bufs, version=r.choice([0, 2, 3, 255, 65535, r.randrange(2, 65536)]))
        if v == 2:  # the length runs into the padding and the buffers, or past the end
            return assemble(hb, bufs, hlen=hlen + r.randint(1, 4096))
        if v == 3:  # the length cuts the JSON short
            return assemble(hb, bufs, hlen=r.randrange(hlen))
        if v == 4:
            return assemble(r.randbytes(r.randint(1, 512)), bufs)
        if v == 5:  # not UTF-8
            return assemble(b'{"type":"' + r.choice([b"\xff\xfe", b"\xc3\x28", b"\xed\xa0\x80"]) + b'","body":{},"arrays":[]}', bufs)
        if v == 6:
            return assemble(r.choice([b"[]", b"null", b"42", b'"DepthFrame"', b"true", b"[1,2,3]", b"{}"]), bufs)
        h = b.header()
        if v == 7:
            del h[r.choice(["type", "body", "arrays"])]
        elif v == 8:
            h["type"] = r.choice([123, None, [], {}, True, [b.cls.__name__]])
        elif v == 9:
            h["arrays"] = r.choice([{}, "x", 5, None, True])
        elif v == 10:  # an integer of 5000 digits: json refuses it (int_max_str_digits)
            h["body"][r.choice(b.fields)] = _PLACEHOLDER
            return assemble(_dump(h).replace(_dump(_PLACEHOLDER), b"7" * 5000), bufs)
        else:
            return assemble(b"", bufs)
        return self._with_header(h)

    def _deep_nesting(self) -> bytes:
        r, b = self.rng, self.base
        depth = r.choice([r.randint(MAX_DEPTH - 4, MAX_DEPTH + 8), r.randint(100, 2000), r.randint(5000, 20000)])
        shape = r.randrange(4)
        if shape == 0:
            nest = b"[" * depth + b"]" * depth
        elif shape == 1:
            nest = b'{"a":' * depth + b"1" + b"}" * depth
        elif shape == 2:  # never closed
            nest = b"[" * depth
        else:  # brackets inside strings count for nothing, the real ones for everything
            nest = b'["[[[[{{{{",' * depth + b"0" + b"]" * depth
        if len(nest) > MAX_HEADER_BYTES - 256:
            nest = b"[" * (MAX_HEADER_BYTES - 256)
        h = b.header()
        where = r.randrange(3)
        if where == 0:  # the whole header
            return assemble(nest, b.buffers)
        if where == 1:
            h["body"][r.choice(b.fields)] = _PLACEHOLDER
        else:
            h["arrays"] = [*h["arrays"], _PLACEHOLDER]
        return assemble(_dump(h).replace(_dump(_PLACEHOLDER), nest), b.buffers)

    def _huge_size(self) -> bytes:
        r, b = self.rng, self.base
        v = r.randrange(8)
        if v == 0:
            return assemble(b.header_bytes, b.buffers, hlen=r.choice([2**32 - 1, MAX_HEADER_BYTES + 1, r.randrange(MAX_HEADER_BYTES + 1, 2**32)]))
        h = b.header()
        big = 2**31 - 1
        if v == 1:
            spec = ["<u2", [big, big], 0, big * big * 2]
        elif v == 2:
            spec = ["|u1", [r.randint(2**20, big)], 0, 0]
            spec[3] = spec[1][0]
        elif v == 3:
            spec = ["<u2", [4], r.randint(len(b.buffers) + 1, big), 8]
        elif v == 4:
            spec = ["<f8", [2**20, 2**20], 0, 8]
        elif v == 5:
            spec = ["<f4", [2**64, 2**64], 0, 0]
        elif v == 6:
            spec = ["|u1", [1] * r.randint(MAX_NDIM + 1, 64), 0, 1]
        else:
            h["arrays"] = h["arrays"] + [["|u1", [0], 0, 0]] * r.randint(MAX_ARRAYS + 1, 2000)
            return self._with_header(h)
        if h["arrays"] and r.random() < 0.5:
            h["arrays"][r.randrange(len(h["arrays"]))] = spec
        else:
            h["arrays"].append(spec)
        return self._with_header(h)

    def _wrong_field_type(self) -> bytes:
        r, b = self.rng, self.base
        h = b.header()
        v = r.randrange(5)
        if v == 0:
            h["body"][r.choice(b.fields)] = r.choice(_WRONG_VALUES)
        elif v == 1 and b.leaves:
            _set(h["body"], r.choice(b.leaves), r.choice(_WRONG_VALUES))
        elif v == 2:
            h["body"]["zz_" + r.choice(["unknown", "extra", "$nd"])] = r.choice(_WRONG_VALUES[1:])
        elif v == 3 and b.required:
            del h["body"][r.choice(b.required)]
        else:
            h["body"] = r.choice([[], "body", 1, None, [h["body"]]])
        return self._with_header(h)

    def _non_finite(self) -> bytes:
        r, b = self.rng, self.base
        floats = [s for s in b.specs if np.dtype(s[0]).kind == "f" and s[3]]
        if floats and r.random() < 0.3:  # into an array's buffer
            dtype, _shape, offset, nbytes = r.choice(floats)
            item = np.dtype(dtype).itemsize
            bufs = bytearray(b.buffers)
            at = offset + item * r.randrange(nbytes // item)
            bufs[at:at + item] = np.array([r.choice([np.nan, np.inf, -np.inf])], dtype).tobytes()
            return assemble(b.header_bytes, bytes(bufs))
        h = b.header()
        if b.numbers and r.random() < 0.8:  # a number of the message turned non-finite
            _set(h["body"], r.choice(b.numbers), _PLACEHOLDER)
        else:  # or any field: a string, a pose, an array reference
            h["body"][r.choice(b.fields)] = _PLACEHOLDER
        literal = r.choice([b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e400"])
        return assemble(_dump(h).replace(_dump(_PLACEHOLDER), literal), b.buffers)

    def _oversize_array(self) -> bytes:
        r, b = self.rng, self.base
        h = b.header()
        if b.specs and r.random() < 0.7:  # an array over its message's cap, its bytes there
            i = r.randrange(len(b.specs))
            dtype, shape, _, _ = b.specs[i]
            spec = self._spec_for(dtype, len(shape))
            new = list(shape)
            if spec is not None and spec.max_len is not None and spec.max_len + 1 < 100_000 and r.random() < 0.6:
                free = [k for k, s in enumerate(spec.shape or [None] * len(shape)) if s is None]
                k = r.choice(free)
                new = [1] * len(shape)
                new[k] = spec.max_len + r.randint(1, 64)
            elif r.random() < 0.5:  # a fixed dimension too large
                k = r.randrange(len(shape))
                new[k] = shape[k] + r.randint(1, 32)
            else:  # a rank too many
                new = [*shape, r.randint(2, 4)]
            # uint8 casts safely to every wire dtype here: the cap, not the cast, must refuse it
            count = math.prod(new)
            extra = bytes(r.randrange(4) for _ in range(min(count, 64))) * (count // 64 + 1)
            offset = len(b.buffers)
            h["arrays"][i] = ["|u1", new, offset, count]
            return assemble(_dump(h), b.buffers + extra[:count] + b"\0" * (-count % 8))
        capped = [f for f in b.caps if f in h["body"]]
        if capped and r.random() < 0.6:  # a list over its cap
            name = r.choice(capped)
            items = h["body"][name] or [None]
            h["body"][name] = [items[k % len(items)] for k in range(b.caps[name] + r.randint(1, 500))]
            return self._with_header(h)
        n = r.choice([1000, 4000, 8000])  # a long list of numbers, or a big array, where neither belongs
        if r.random() < 0.5:
            h["body"][r.choice(b.fields)] = [0.5] * n
            return self._with_header(h)
        h["body"][r.choice(b.fields)] = {"$nd": len(h["arrays"])}
        h["arrays"].append(["<f8", [n], len(b.buffers), 8 * n])
        return assemble(_dump(h), b.buffers + np.zeros(n).tobytes())

    def _spec_for(self, dtype: str, ndim: int) -> ArraySpec | None:
        """The ArraySpec of an array of this dtype and rank in the message (the first that fits)."""
        for s in self.base.array_specs:
            if s.dtype == np.dtype(dtype) and (s.shape is None or len(s.shape) == ndim):
                return s
        return None

    def _random_bytes(self) -> bytes:
        r = self.rng
        n = r.choice([r.randint(0, 64), r.randint(64, 4096), r.randint(4096, 65536)])
        data = r.randbytes(n)
        if r.random() < 0.3:  # past the magic and version, into the length and header checks
            data = _PREFIX.pack(MAGIC, SCHEMA_VERSION, 0, r.randrange(len(data) + 64)) + data
        return data

    def _wrong_type(self) -> bytes:
        r, b = self.rng, self.base
        name = r.choice(sorted(self.others))
        payload, other = self.others[name]
        v = r.randrange(4)
        if v == 0:  # a valid message of another type
            return payload
        h = b.header()
        if v == 1:  # this body, labelled as another type
            h["type"] = name
        elif v == 2:  # another type's body under this type's name
            h["body"] = other["body"]
        else:  # a name close to this one
            h["type"] = r.choice([b.cls.__name__.lower(), b.cls.__name__ + " ", "m." + b.cls.__name__, "", "Message"])
        return self._with_header(h)


# ---------------------------------------------------------------------------------------------
# The run (the shell)

LISTENERS: dict[str, dict[str, int]] = {
    "camera/depth": {"classifier": 1},
    "camera/info": {"classifier": 1, "tasker": 1},
    "body": {"classifier": 1, "tasker": 1},
    "truth": {"robot_sim": 1, "tasker": 1},
    "grasp": {"tasker": 1, "panel": 1},
    "planner/plan": {"planner": 1},
    "tasker/trials": {"tasker": 1},
    "robot/state": {"tasker": 1, "panel": 1},
    "robot/command": {"robot_sim": 1},
    "tasker/state": {"robot_sim": 1, "panel": 1},
    "control": {"tasker": 1, "panel": 1},
    "trial": {"panel": 1},
    "status": {"panel": 2},
}
"""Per topic, the services that subscribe to it and with how many subscriptions: each one decodes
(and counts) every payload. :mod:`handover.shared.topics` names who may *publish*, not who
listens, so the expectation is written here, read off the services' ``setup``: the panel's store
and its HealthMonitor each subscribe to ``status``. A service that stops or starts listening
shows up as a mismatch in the run (uncounted, or counted more than sent), never silently."""

STATUS_TARGET = "franka"
"""Whose heartbeat key the status payloads go to: a stand-in that ``handover fuzz`` does not run,
so no live service's heartbeat is forged, and the fuzzer's own heartbeat watch stays clean."""

BIG_EVERY = 200
"""In the flood, one payload in this many is a large blob of random bytes (64-512 KiB)."""
POOL = 256
"""Distinct payloads per topic the flood cycles through (made before it, so it runs at the bus's pace)."""
QUERY_WINDOW = 256
"""Queries in flight at once, to the planner and the tasker's backlog together (each ends with an error reply, or a timeout)."""


@dataclass(frozen=True)
class Target:
    """One topic the fuzzer sends to: its key, the user it sends as, who listens."""

    topic: topics.Topic
    key: str
    user: str
    listeners: dict[str, int]

    @property
    def query(self) -> bool:
        return self.topic.reply is not None


def targets(cell: str) -> list[Target]:
    """Every subscribed topic of the cell, sent to as a user the ACL lets put (or ask) there:
    the CLI where it may, else the topic's first publisher."""
    out = []
    for t in topics.TOPICS:
        listeners = LISTENERS.get(t.name)
        if not listeners:
            continue
        if t.per_service:
            out.append(Target(t, t.key(cell, STATUS_TARGET), STATUS_TARGET, listeners))
            continue
        allowed = t.askers if t.reply is not None else t.publishers
        out.append(Target(t, t.key(cell), topics.CLI if topics.CLI in allowed else allowed[0], listeners))
    return out


@dataclass
class FuzzOptions:
    per_topic: int = 100_000
    """Malformed payloads per topic, sent one topic after another."""
    flood: int = 10_000
    """Then payloads per topic sent on every topic at once, back to back."""
    seed: int = 0
    heartbeat_s: float | None = None
    """The services' heartbeat period (default: the settings', 1 s)."""
    startup_s: float = 120.0
    settle_s: float = 120.0
    """Longest wait, after the last payload, for the services' counts to catch up."""
    query_timeout_s: float = 10.0


class FuzzError(RuntimeError):
    """The run could not be carried out (the services did not come up)."""


class _Beats:
    """The heartbeats of the running services: the latest of each, and the longest gaps."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last: dict[str, m.ServiceStatus] = {}
        self.heard: dict[str, float] = {}
        self.heard_gap: Counter[str] = Counter()
        self.beat_gap: Counter[str] = Counter()
        self.pids: dict[str, set[int]] = {}

    def on(self, s: m.ServiceStatus) -> None:
        now = time.monotonic()
        with self.lock:
            prev = self.last.get(s.service)
            if prev is not None:
                self.heard_gap[s.service] = max(self.heard_gap[s.service], now - self.heard[s.service])
                if s.pid == prev.pid:
                    self.beat_gap[s.service] = max(self.beat_gap[s.service], (s.stamp_ns - prev.stamp_ns) / 1e9)
            self.last[s.service] = s
            self.heard[s.service] = now
            self.pids.setdefault(s.service, set()).add(s.pid)

    def reset_gaps(self) -> None:
        with self.lock:
            self.heard_gap.clear()
            self.beat_gap.clear()

    def counts(self) -> dict[str, dict[str, int]]:
        with self.lock:
            return {n: dict(s.decode_errors) for n, s in self.last.items()}

    def stamps(self) -> dict[str, int]:
        with self.lock:
            return {n: s.stamp_ns for n, s in self.last.items()}


def rss_kib(pid: int | None) -> tuple[int | None, int | None]:
    """VmRSS and VmHWM (peak) of a process from /proc/<pid>/status, KiB; None when it is gone."""
    if pid is None:
        return None, None
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None, None
    found = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            found[key] = int(value.split()[0])
    return found.get("VmRSS"), found.get("VmHWM")


def free_base_port(n: int, tries: int = 200) -> int:
    """A base port with ``n`` consecutive free loopback ports from it (the launcher's layout)."""
    try:
        return free_port_block(n, tries=tries)
    except ValueError as exc:
        raise FuzzError(str(exc)) from None


class _Senders:
    """One Zenoh session per bus user the fuzzer speaks as, and the counts of what it sent."""

    def __init__(self, settings, endpoint: str, users: set[str], query_timeout_s: float):
        import zenoh

        from handover.launcher import joining
        from handover.shared.bus import zenoh_config

        self._zenoh = zenoh
        self.sessions = {}
        self.publishers: dict[str, Any] = {}
        anonymous = settings.model_copy(update={"bus": settings.bus.model_copy(update={"user": None, "password": None})})
        for user in sorted(users):
            as_user = joining(anonymous, [endpoint], user)  # the launcher's router: its TLS CA too
            self.sessions[user] = zenoh.open(zenoh_config(as_user.bus))
        self.timeout = query_timeout_s
        self.window = threading.Semaphore(QUERY_WINDOW)
        self.lock = threading.Lock()
        self.queries = Counter()  # sent, refused (error reply), answered (a PlanResult!), unanswered

    def put(self, target: Target, data: bytes) -> None:
        if target.query:
            self._ask(target, data)
            return
        pub = self.publishers.get(target.key)
        if pub is None:
            pub = self.sessions[target.user].declare_publisher(target.key, congestion_control=self._zenoh.CongestionControl.BLOCK)
            self.publishers[target.key] = pub
        pub.put(data)

    def _ask(self, target: Target, data: bytes) -> None:
        zenoh = self._zenoh
        got = {"err": 0, "ok": 0}

        def on_reply(reply) -> None:
            got["ok" if reply.ok is not None else "err"] += 1

        def on_done() -> None:
            with self.lock:
                self.queries["answered" if got["ok"] else "refused" if got["err"] else "unanswered"] += 1
            self.window.release()

        self.window.acquire()
        with self.lock:
            self.queries["sent"] += 1
        self.sessions[target.user].get(target.key, zenoh.handlers.Callback(on_reply, on_done), payload=data, timeout=self.timeout,
                                       congestion_control=zenoh.CongestionControl.BLOCK)

    def drain(self, timeout: float) -> bool:
        """Wait until every query has ended; True if they all did."""
        deadline = time.monotonic() + timeout
        taken = 0
        while taken < QUERY_WINDOW:
            if not self.window.acquire(timeout=max(0.0, deadline - time.monotonic())):
                break
            taken += 1
        for _ in range(taken):
            self.window.release()
        return taken == QUERY_WINDOW

    def close(self) -> None:
        for pub in self.publishers.values():
            try:
                pub.undeclare()
            except Exception:  # its session is already gone
                pass
        for s in self.sessions.values():
            try:
                s.close()
            except Exception:
                pass


def run_fuzz(options: FuzzOptions, settings=None, progress: Callable[[int, int, str], None] | None = None,
             say: Callable[[str], None] | None = None, log_path: Path | None = None) -> dict:
    """Start the services, send the payloads, and report what became of them (a JSON-ready dict).

    ``progress(done, total, what)`` follows the payloads; ``say`` gets a line per phase.
    ``log_path``: where the services' own output goes (default: a temporary file, kept and named
    in the report only when the run found something). Raises FuzzError when the services
    do not come up."""
    from handover.launcher import Launcher, joining, section_env, supervise
    from handover.shared.access import AccessError
    from handover.shared.bus import Bus, BusError, wait_for
    from handover.shared.settings import Settings

    if options.per_topic < 0 or options.flood < 0:
        raise ValueError("per_topic and flood must be >= 0")
    say = say or (lambda _line: None)
    progress = progress or (lambda *_: None)
    settings = settings or Settings()
    cache = Path(tempfile.mkdtemp(prefix="handover-fuzz-"))  # 700: the run's credentials, token and ledger
    own_log = log_path is None
    log_path = Path(log_path) if log_path is not None else cache.with_name(cache.name + ".log")
    base = free_base_port(len(topics.SERVICES))
    settings = settings.model_copy(update={"cache_dir": cache, "launcher": settings.launcher.model_copy(update={"base_port": base})})
    panel = settings.panel.model_copy(update={"port": free_base_port(1)})
    env = section_env({"panel": panel}, settings.log_level)
    env["HANDOVER_CACHE_DIR"] = str(cache)
    if options.heartbeat_s is not None:
        env["HANDOVER_HEARTBEAT_S"] = repr(float(options.heartbeat_s))
    heartbeat_s = options.heartbeat_s or settings.heartbeat_s
    plan = targets(settings.cell)
    total = len(plan) * (options.per_topic + options.flood)
    started = time.monotonic()
    stop = threading.Event()
    beats = _Beats()
    runner: threading.Thread | None = None
    senders: _Senders | None = None
    monitor: Bus | None = None
    sent: dict[str, Counter] = {t.topic.name: Counter() for t in plan}
    codes: dict[str, Counter] = {t.topic.name: Counter() for t in plan}
    log_file = open(log_path, "w")  # noqa: SIM115 -- closed in the finally below, with all the run started
    try:
        launcher = Launcher(settings, topics.SERVICES, env=env, output=log_file)
        try:
            runner = supervise(launcher, stop)
            endpoint = launcher.endpoints[topics.SERVICES[0]]
            monitor = Bus(joining(settings, launcher.endpoints.values()), "fuzz")
        except (AccessError, BusError) as exc:  # the router cannot listen, or admits nobody
            raise FuzzError(str(exc)) from None
        for name in topics.SERVICES:
            monitor.subscribe(topics.STATUS, beats.on, service=name)
        say(f"starting {', '.join(topics.SERVICES)} on {endpoint.split('/')[0]}/127.0.0.1:{base}-{base + len(topics.SERVICES) - 1}")
        if not wait_for(lambda: set(topics.SERVICES) <= set(beats.last) and set(topics.SERVICES) <= monitor.alive(0.5), options.startup_s, 0.2):
            raise FuzzError(f"services did not come up within {options.startup_s:.0f} s: heard {sorted(beats.last)}, "
                            f"see {log_path}")
        time.sleep(2 * heartbeat_s)  # past start-up: the memory baseline of a service at rest
        senders = _Senders(settings, endpoint, {t.user for t in plan}, options.query_timeout_s)
        time.sleep(0.5)  # the senders' sessions reach the router's routing tables
        before = beats.counts()
        pids = launcher.pids()
        rss_before = {n: rss_kib(pids.get(n))[0] for n in topics.SERVICES}
        beats.reset_gaps()
        done = 0
        for t in plan:
            gen = PayloadGenerator(t.topic.type, options.seed, settings.cell)
            say(f"{t.topic.name}: {options.per_topic} payloads as {t.user} to {', '.join(t.listeners)}")
            for i in range(options.per_topic):
                p = gen.next()
                senders.put(t, p.data)
                sent[t.topic.name][p.kind] += 1
                codes[t.topic.name][p.code] += 1
                if i % 256 == 255:
                    done += 256
                    progress(done, total, t.topic.name)
            done += options.per_topic % 256
            progress(done, total, t.topic.name)
        if options.flood:
            say(f"flood: {options.flood} payloads on each of {len(plan)} topics at once")
            done = _flood(plan, senders, options, settings.cell, sent, codes, done, total, progress)
        sent_at = time.monotonic()
        drained = senders.drain(options.query_timeout_s + 5)
        expected = {n: Counter() for n in topics.SERVICES}
        for t in plan:
            for svc, k in t.listeners.items():
                expected[svc][t.topic.type.__name__] += k * sum(sent[t.topic.name].values())
        say("waiting for the services' counts to catch up")
        counted = _settle(beats, before, expected, heartbeat_s, options.settle_s)
        pids_after = launcher.pids()
        rss_after = {n: rss_kib(pids_after.get(n)) for n in topics.SERVICES}
        alive = monitor.alive(1.0)
        queries = dict(senders.queries)
        if not drained:
            queries["unanswered"] = queries.get("unanswered", 0) + queries.get("sent", 0) - sum(
                queries.get(k, 0) for k in ("answered", "refused", "unanswered"))
        report = _report(options, plan, launcher, beats, sent, codes, expected, counted, rss_before, rss_after, pids, alive, queries)
        report["wall_s"] = round(time.monotonic() - started, 1)
        report["send_s"] = round(sent_at - started, 1)
    finally:
        if senders is not None:
            senders.close()
        if monitor is not None:
            monitor.close()
        stop.set()
        if runner is not None:
            runner.join(timeout=30)
        log_file.close()
        shutil.rmtree(cache, ignore_errors=True)
    report["log"] = str(log_path) if (not report["ok"] or not own_log) else None
    if own_log and report["ok"]:
        log_path.unlink(missing_ok=True)
    return report


def _flood(plan: list[Target], senders: _Senders, options: FuzzOptions, cell: str, sent, codes, done: int, total: int,
           progress) -> int:
    """Every topic at once, one thread each, back to back: ``options.flood`` payloads per topic
    from a pool made beforehand, one in :data:`BIG_EVERY` a large random blob."""
    rng = random.Random(f"{options.seed}/flood")
    pools = {}
    for t in plan:
        gen = PayloadGenerator(t.topic.type, options.seed + 1, cell)
        pool = gen.take(min(POOL, max(options.flood, 1)))
        pools[t.topic.name] = pool
    bigs = []
    for _ in range(4):
        blob = rng.randbytes(rng.randint(64 * 1024, 512 * 1024))
        bigs.append(Payload("random_bytes", blob, "magic" if blob[:4] != MAGIC else "?"))
    lock = threading.Lock()
    state = {"done": done}
    errors: list[BaseException] = []

    def send(t: Target) -> None:
        pool = pools[t.topic.name]
        try:
            for i in range(options.flood):
                p = bigs[i // BIG_EVERY % len(bigs)] if i % BIG_EVERY == BIG_EVERY - 1 else pool[i % len(pool)]
                if p.code == "?":  # a blob that starts with the magic: let the codec say why it refuses it
                    p = Payload(p.kind, p.data, refusal(p.data, t.topic.type) or "decoded")
                senders.put(t, p.data)
                with lock:
                    sent[t.topic.name][p.kind] += 1
                    codes[t.topic.name][p.code] += 1
                    state["done"] += 1
                    if state["done"] % 256 == 0:
                        progress(state["done"], total, "flood")
        except BaseException as exc:  # reported once the threads are joined
            errors.append(exc)

    threads = [threading.Thread(target=send, args=(t,), name=f"flood-{t.topic.name}", daemon=True) for t in plan]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    progress(state["done"], total, "flood")
    return state["done"]


def _settle(beats: _Beats, before, expected, heartbeat_s: float, settle_s: float) -> dict[str, Counter]:
    """The decode failures each service counted since ``before``, once they match ``expected``,
    or once they stopped changing for a while (``settle_s`` at most)."""
    t0 = time.monotonic()
    deadline = t0 + settle_s
    quiet_for = max(5.0, 5 * heartbeat_s)
    last, last_change = None, time.monotonic()
    start_stamps = beats.stamps()
    while True:
        now_counts = beats.counts()
        counted = {}
        for svc in expected:
            base, cur = before.get(svc, {}), now_counts.get(svc, {})
            counted[svc] = Counter({k: cur.get(k, 0) - base.get(k, 0) for k in set(cur) | set(base)})
            counted[svc] = +counted[svc]
        fresh = all(beats.stamps().get(s, 0) > start_stamps.get(s, 0) for s in expected)
        if fresh and all(counted[s] == +expected[s] for s in expected):
            return counted
        if counted != last:
            last, last_change = counted, time.monotonic()
        if time.monotonic() - last_change > quiet_for and fresh or time.monotonic() > deadline:
            return counted
        time.sleep(min(0.5, heartbeat_s / 2))


def _report(options, plan, launcher, beats, sent, codes, expected, counted, rss_before, rss_after, pids, alive, queries) -> dict:
    services = []
    for name in topics.SERVICES:
        child = launcher.children[name]
        exits = list(child.history)
        seen_pids = sorted(beats.pids.get(name, set()))
        exp, got = expected[name], counted.get(name, Counter())
        kinds = sorted(set(exp) | set(got))
        uncounted = sum(max(0, exp[k] - got.get(k, 0)) for k in kinds)
        over = sum(max(0, got.get(k, 0) - exp[k]) for k in kinds)
        rb = rss_before.get(name)
        ra, peak = rss_after.get(name, (None, None))
        services.append({
            "service": name,
            "alive": name in alive,
            "crashes": len(exits) + (0 if len(seen_pids) <= 1 + len(exits) else len(seen_pids) - 1 - len(exits)),
            "exit_codes": exits,
            "pid": pids.get(name),
            "decode_errors_expected": int(sum(exp.values())),
            "decode_errors_counted": int(sum(got.values())),
            "uncounted": int(uncounted),
            "overcounted": int(over),
            "by_kind": {k: {"expected": int(exp[k]), "counted": int(got.get(k, 0))} for k in kinds},
            "rss_before_mib": None if rb is None else round(rb / 1024, 1),
            "rss_after_mib": None if ra is None else round(ra / 1024, 1),
            "rss_growth_mib": None if rb is None or ra is None else round((ra - rb) / 1024, 1),
            "rss_peak_mib": None if peak is None else round(peak / 1024, 1),
            "heartbeat_gap_s": round(beats.beat_gap.get(name, 0.0), 3),
            "heard_gap_s": round(beats.heard_gap.get(name, 0.0), 3),
        })
    topic_rows = []
    for t in plan:
        n = sum(sent[t.topic.name].values())
        kind = t.topic.type.__name__
        topic_rows.append({
            "topic": t.topic.name, "key": t.key, "as": t.user, "type": kind, "sent": n,
            "kinds": dict(sorted(sent[t.topic.name].items())), "codes": dict(sorted(codes[t.topic.name].items())),
            "listeners": {s: {"subscriptions": k, "expected": k * n, "counted": int(counted.get(s, Counter()).get(kind, 0))}
                          for s, k in t.listeners.items()},
        })
    crashes = sum(s["crashes"] for s in services) + sum(1 for s in services if not s["alive"] and not s["crashes"])
    uncounted = sum(s["uncounted"] for s in services)
    totals = {
        "sent": sum(r["sent"] for r in topic_rows),
        "crashes": crashes,
        "uncounted": uncounted,
        "overcounted": sum(s["overcounted"] for s in services),
        "internal": sum(r["codes"].get("internal", 0) for r in topic_rows),
        "unanswered_queries": queries.get("unanswered", 0),
        "answered_queries": queries.get("answered", 0),
        "max_rss_growth_mib": max((s["rss_growth_mib"] or 0.0) for s in services),
        "max_heartbeat_gap_s": max(s["heartbeat_gap_s"] for s in services),
    }
    # a malformed query must be refused: neither left hanging nor answered with a plan
    ok = totals["crashes"] == 0 and totals["uncounted"] == 0 and totals["unanswered_queries"] == 0 and totals["answered_queries"] == 0
    return {"seed": options.seed, "per_topic": options.per_topic, "flood_per_topic": options.flood, "kinds": list(KINDS),
            "services": services, "topics": topic_rows, "queries": queries, "totals": totals, "ok": ok}
