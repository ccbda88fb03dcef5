"""One wire codec for every message: a small JSON header plus raw little-endian array buffers.

Why not JSON for everything: a 20k-point cloud as JSON float lists is ~50x larger and ~1000x
slower to decode than its raw buffer. So a message is encoded as

    b"HOVR" | u16 schema version | u16 flags (0) | u32 header length | header JSON | buffers

where the header holds the message type, the schema version, the model's fields with every
array replaced by ``{"$nd": i}``, and for array ``i`` its dtype, shape, offset and size. The
offsets count from the start of the buffer area (``12 + header length`` rounded up to a multiple
of 8), not from the payload's start; docs/ros2.md gives the layout byte by byte. Each buffer
starts on an 8-byte boundary so ``np.frombuffer`` gives an aligned view: decoding never copies
array data (the arrays come back read-only, backed by the payload). Every sample carries the Zenoh
encoding :func:`zenoh_encoding` names; decoding never reads it.

A payload that does not decode raises :class:`DecodeError`, which names the message type, the
field (dotted path), the reason and a reason ``code`` from :data:`REASONS`; the bus counts and
drops such payloads. :func:`decode` raises nothing else, whatever the bytes: a hole in the
checks still comes out as a ``DecodeError`` (code ``internal``), never as a crash of the
subscriber's thread.

Bounded inputs. Payloads come from anyone on the bus, so decoding must cost little however
hostile they are. Before any JSON is parsed the header's length is capped
(:data:`MAX_HEADER_BYTES`) and its nesting depth is measured with a flat scan and capped
(:data:`MAX_DEPTH`): ``json.loads`` and the walk over the body recurse, and a deep header would
otherwise end in ``RecursionError``. Then the number of arrays (:data:`MAX_ARRAYS`) and their
rank (:data:`MAX_NDIM`) are capped, and each top-level list's ``max_length`` declared on the
model (e.g. ``BodyFrame.bodies``) is checked before a single array view is built. What a message
may hold (bodies per frame, samples per trajectory, pixels per side) is declared on the model in
:mod:`handover.shared.messages`; the codec only guards its own work.

Array fields are declared with :func:`ArrayOf`. In JSON (the panel's REST API, OpenAPI) an
array is ``{"dtype": "<u2", "shape": [576, 640], "data": <base64>}``.
"""

from __future__ import annotations

import base64
import functools
import json
import math
import re
import struct
from typing import Annotated, Any, TypeVar

import annotated_types
import numpy as np
from pydantic import BaseModel, PlainSerializer, PlainValidator, ValidationError, WithJsonSchema

SCHEMA_VERSION = 1
"""Bumped whenever a message changes incompatibly; a payload of another version is refused."""

MAGIC = b"HOVR"
_PREFIX = struct.Struct("<4sHHI")

ENCODING_MIME = "application/octet-stream"
"""The Zenoh encoding of every payload of this codec: binary, with :func:`zenoh_encoding`'s schema."""
CDR_MIME = "application/cdr"
"""The Zenoh encoding of the ROS 2 messages the bridge republishes (schema: the ROS 2 type)."""


def zenoh_encoding(type_name: str) -> str:
    """The Zenoh encoding a sample of message ``type_name`` carries:
    ``application/octet-stream;handover/<Type>/v<schema version>``. It names the payload for tools
    (zenoh-cli, a recorder); decoding never reads it, so a sample without it still decodes."""
    return f"{ENCODING_MIME};{ENCODING_SCHEMA_PREFIX}{type_name}/v{SCHEMA_VERSION}"


ENCODING_SCHEMA_PREFIX = "handover/"
_ALIGN = 8
_ALLOWED_KINDS = "biuf"  # bool, signed, unsigned, float: no objects, no strings on the wire

MAX_HEADER_BYTES = 64 * 1024
"""Largest JSON header accepted. Arrays travel outside it, so real headers are small: a full
BodyFrame (10 bodies) is ~2 KB, a PlanResult with ten candidates ~5 KB."""
MAX_DEPTH = 16
"""Deepest nesting of the header's JSON (the header object is depth 1). The deepest message,
an obstacle's pose in a PlanRequest, reaches 6."""
MAX_ARRAYS = 64
"""Most array buffers in one payload; a full BodyFrame holds 30 (three per body)."""
MAX_NDIM = 8
"""Highest array rank accepted on the wire (messages use at most 2)."""
_MAX_DIM = 2**31 - 1  # numpy's limit on one dimension, and far past any payload

REASONS = (
    "short", "magic", "version", "header_size", "header_depth", "header_json", "header_shape",
    "wrong_type", "too_many_arrays", "too_long", "array_spec", "array_size", "array_bounds",
    "array_ref", "invalid", "internal",
)
"""Every reason ``code`` a :class:`DecodeError` carries: a closed set, so counting and
rate-limited logging by code stay bounded."""

M = TypeVar("M", bound=BaseModel)


class DecodeError(ValueError):
    """A payload that is not a valid message. ``kind`` is the expected message type, ``code``
    one of :data:`REASONS` (what the bus counts by), ``reason`` the words for people."""

    def __init__(self, kind: str, field: str | None, reason: str, code: str = "invalid"):
        if code not in REASONS:
            raise ValueError(f"unknown decode reason code {code!r}")
        self.kind = kind
        self.field = field
        self.reason = reason
        self.code = code
        where = f" field {field!r}" if field else ""
        super().__init__(f"{kind}{where}: {reason}")


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` clipped: a hostile value must not become a 60 KB log line."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} chars)"


def _is_size(value: Any) -> bool:
    """A JSON integer usable as a size, offset or dimension (bools are not sizes)."""
    return type(value) is int and 0 <= value <= _MAX_DIM


# --------------------------------------------------------------------------------------------
# Array fields


def _wire_dtype(dtype: np.dtype) -> np.dtype:
    """The little-endian twin of a numeric dtype."""
    return dtype.newbyteorder("<") if dtype.byteorder not in ("<", "|", "=") else dtype


def _array_from_json(value: dict) -> np.ndarray:
    try:
        dtype = np.dtype(value["dtype"])
        shape = tuple(value["shape"])
        raw = base64.b64decode(value["data"], validate=True)
    except (KeyError, TypeError, ValueError, SyntaxError) as exc:  # SyntaxError: numpy parses ",f4" with ast
        raise ValueError(f"array object needs dtype, shape and base64 data ({exc})") from exc
    if len(shape) > MAX_NDIM or not all(_is_size(s) for s in shape):
        raise ValueError(f"shape {_short(list(shape))} is not at most {MAX_NDIM} non-negative integers")
    if dtype.kind not in _ALLOWED_KINDS:
        raise ValueError(f"dtype {dtype.str} is not numeric")
    count = math.prod(shape)  # Python integers: no silent int64 overflow
    if len(raw) != count * dtype.itemsize:
        raise ValueError(f"data holds {len(raw)} bytes, shape {list(shape)} of {dtype.str} needs {count * dtype.itemsize}")
    return np.frombuffer(raw, dtype=_wire_dtype(dtype), count=count).reshape(shape)


class ArraySpec:
    """Marker in an array field's metadata: its dtype, shape and the cap on its free
    dimensions (tools and tests read it)."""

    def __init__(self, dtype: np.dtype, shape: tuple[int | None, ...] | None, max_len: int | None = None):
        self.dtype = dtype
        self.shape = shape
        self.max_len = max_len

    def __repr__(self) -> str:
        return f"ArraySpec({self.dtype.name}, {self.shape}, max_len={self.max_len})"


def ArrayOf(dtype: str, shape: tuple[int | None, ...] | None = None, max_len: int | None = None):
    """An ndarray field of one dtype, optionally with a fixed shape (None = any length).

    ``max_len`` caps every free dimension (a None in ``shape``, or every one without a shape):
    the message says how big its data may be, so a consumer never meets a 100 MB image.
    Accepts an ndarray (cast only when the cast is safe, e.g. float32 -> float64), a nested
    list, or the JSON array object. Anything else is refused with a reason.
    """
    want = np.dtype(dtype)
    if want.kind not in _ALLOWED_KINDS:
        raise TypeError(f"ArrayOf({dtype!r}): only numeric dtypes travel on the wire")

    def validate(value: Any) -> np.ndarray:
        if isinstance(value, dict):
            value = _array_from_json(value)
        elif isinstance(value, (list, tuple)):
            try:
                value = np.asarray(value, dtype=want)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"cannot read a {want.name} array from the list ({exc})") from exc
        elif not isinstance(value, np.ndarray):
            raise ValueError(f"expected an array of {want.name}, got {type(value).__name__}")
        if value.dtype.kind not in _ALLOWED_KINDS:
            raise ValueError(f"dtype {value.dtype.str} is not numeric")
        if value.dtype.newbyteorder("=") != want.newbyteorder("="):
            if not np.can_cast(value.dtype, want, casting="safe"):
                raise ValueError(f"dtype {value.dtype.name} cannot be safely cast to {want.name}")
            value = value.astype(want)
        if shape is not None:
            if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape)):
                expected = "x".join("N" if s is None else str(s) for s in shape)
                raise ValueError(f"shape {list(value.shape)} does not match {expected}")
        if max_len is not None:
            free = value.shape if shape is None else [d for s, d in zip(shape, value.shape) if s is None]
            if any(d > max_len for d in free):
                raise ValueError(f"shape {list(value.shape)} is too large: free dimensions are at most {max_len}")
        return value

    def to_json(value: np.ndarray) -> dict:
        arr = np.ascontiguousarray(value, dtype=_wire_dtype(value.dtype))
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": base64.b64encode(arr.tobytes()).decode()}

    schema = {
        "type": "object",
        "description": f"array of {want.name}"
        + (f", shape [{', '.join('N' if s is None else str(s) for s in shape)}]" if shape else "")
        + (f", free dimensions at most {max_len}" if max_len is not None else "")
        + ": raw little-endian bytes, base64",
        "properties": {
            "dtype": {"type": "string", "examples": [want.newbyteorder("<").str]},
            "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
        "required": ["dtype", "shape", "data"],
    }
    return Annotated[
        np.ndarray,
        ArraySpec(want, shape, max_len),
        PlainValidator(validate),
        PlainSerializer(to_json, when_used="json"),
        WithJsonSchema(schema),
    ]


# --------------------------------------------------------------------------------------------
# Encode / decode


def _pad(n: int) -> int:
    return (-n) % _ALIGN


def encode(msg: BaseModel) -> bytes:
    """Encode a message: JSON header with array references, then the aligned raw buffers."""
    arrays: list[np.ndarray] = []

    def lift(node: Any) -> Any:
        if isinstance(node, np.ndarray):
            arrays.append(np.ascontiguousarray(node, dtype=_wire_dtype(node.dtype)))
            return {"$nd": len(arrays) - 1}
        if isinstance(node, dict):
            return {k: lift(v) for k, v in node.items()}
        if isinstance(node, (list, tuple)):
            return [lift(v) for v in node]
        return node

    body = lift(msg.model_dump(mode="python"))
    specs = []
    offset = 0
    for arr in arrays:
        specs.append([arr.dtype.str, list(arr.shape), offset, arr.nbytes])
        offset += arr.nbytes + _pad(arr.nbytes)
    header = json.dumps(
        {"type": type(msg).__name__, "v": SCHEMA_VERSION, "body": body, "arrays": specs},
        separators=(",", ":"),
        allow_nan=False,
    ).encode()
    parts = [_PREFIX.pack(MAGIC, SCHEMA_VERSION, 0, len(header)), header, b"\0" * _pad(_PREFIX.size + len(header))]
    for arr in arrays:
        parts.append(arr.data if arr.nbytes else b"")
        parts.append(b"\0" * _pad(arr.nbytes))
    return b"".join(parts)


def peek_type(payload: bytes | memoryview) -> str:
    """The message type a payload claims to be, without validating it."""
    return _parse(payload, "message")[0]["type"]


_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)
"""A JSON string literal, escapes included; an unterminated one runs to the end (so the scan
stays linear on hostile input)."""
_NEST_STEP = np.zeros(256, np.int8)
_NEST_STEP[[ord("["), ord("{")]] = 1
_NEST_STEP[[ord("]"), ord("}")]] = -1


def _nesting(raw: bytes) -> int:
    """How deep the JSON in ``raw`` nests, measured without parsing (so without recursing):
    strings are cut out, then brackets counted. Exact for valid JSON; for broken JSON it is
    exact up to where the parser would stop."""
    steps = _NEST_STEP[np.frombuffer(_JSON_STRING.sub(b"", raw), np.uint8)]
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0))


def _parse(payload: bytes | memoryview, kind: str) -> tuple[dict, int]:
    """The header of ``payload`` and where its buffers start, every bound checked on the way."""
    if len(payload) < _PREFIX.size:
        raise DecodeError(kind, None, f"payload of {len(payload)} bytes is shorter than the {_PREFIX.size}-byte prefix", "short")
    magic, version, _flags, hlen = _PREFIX.unpack_from(payload, 0)
    if magic != MAGIC:
        raise DecodeError(kind, None, f"bad magic {bytes(magic)!r}, expected {MAGIC!r} (not a handover message)", "magic")
    if version != SCHEMA_VERSION:
        raise DecodeError(kind, None, f"schema version {version}, this build speaks {SCHEMA_VERSION}", "version")
    if hlen > MAX_HEADER_BYTES:
        raise DecodeError(kind, None, f"header of {hlen} bytes is over the {MAX_HEADER_BYTES}-byte cap", "header_size")
    end = _PREFIX.size + hlen
    if end > len(payload):
        raise DecodeError(kind, None, f"header of {hlen} bytes runs past the {len(payload)}-byte payload", "header_size")
    raw = bytes(payload[_PREFIX.size:end])
    depth = _nesting(raw)
    if depth > MAX_DEPTH:
        raise DecodeError(kind, None, f"header nests {depth} deep, over the cap of {MAX_DEPTH}", "header_depth")
    try:
        header = json.loads(raw)
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of 5000 digits
        raise DecodeError(kind, None, f"header is not JSON ({_short(str(exc), 120)})", "header_json") from None
    if not isinstance(header, dict) or not {"type", "body", "arrays"} <= header.keys():
        raise DecodeError(kind, None, "header lacks type, body or arrays", "header_shape")
    if not isinstance(header["type"], str):
        raise DecodeError(kind, None, f"header type {_short(header['type'])} is not a string", "header_shape")
    if not isinstance(header["arrays"], list):
        raise DecodeError(kind, None, f"header arrays {_short(header['arrays'])} is not a list", "header_shape")
    return header, end + _pad(end)


@functools.cache
def _list_caps(cls: type[BaseModel]) -> dict[str, int]:
    """The ``max_length`` the model declares on its top-level fields, by name."""
    return {
        name: m.max_length
        for name, f in cls.model_fields.items()
        for m in f.metadata
        if isinstance(m, annotated_types.MaxLen)
    }


def _array(i: int, spec: Any, buf: memoryview, data_start: int, kind: str) -> np.ndarray:
    """Array ``i`` of the payload: a read-only view, once its spec is known to fit the buffer."""
    if not (isinstance(spec, list) and len(spec) == 4):
        raise DecodeError(kind, None, f"array {i} spec {_short(spec)} is not [dtype, shape, offset, nbytes]", "array_spec")
    dtype_str, shape, offset, nbytes = spec
    if not (isinstance(dtype_str, str) and isinstance(shape, list) and len(shape) <= MAX_NDIM
            and all(_is_size(s) for s in shape) and _is_size(offset) and _is_size(nbytes)):
        raise DecodeError(kind, None, f"array {i} spec {_short(spec)} needs a dtype string, at most {MAX_NDIM} "
                          "non-negative integer dimensions, and integer offset and size", "array_spec")
    try:
        dtype = np.dtype(dtype_str)
    except (TypeError, ValueError, SyntaxError) as exc:  # numpy parses ",f4" with ast: SyntaxError
        raise DecodeError(kind, None, f"array {i} has a malformed dtype {_short(dtype_str)} ({exc})", "array_spec") from None
    if dtype.kind not in _ALLOWED_KINDS:
        raise DecodeError(kind, None, f"array {i} has non-numeric dtype {dtype.str}", "array_spec")
    if dtype.byteorder == ">":
        raise DecodeError(kind, None, f"array {i} is big-endian ({dtype.str}); the wire is little-endian", "array_spec")
    count = math.prod(shape)  # Python integers: a [2**32, 2**32] shape cannot wrap to 0
    if count * dtype.itemsize != nbytes:
        raise DecodeError(kind, None, f"array {i}: shape {shape} of {dtype.str} does not make {nbytes} bytes", "array_size")
    start = data_start + offset
    if start + nbytes > len(buf):
        raise DecodeError(kind, None, f"array {i} ({nbytes} bytes at {offset}) runs past the payload", "array_bounds")
    return np.frombuffer(buf, dtype=dtype, count=count, offset=start).reshape(shape)


def decode(payload: bytes | memoryview, cls: type[M]) -> M:
    """Decode a payload into ``cls``; arrays are zero-copy read-only views of ``payload``.

    Raises :class:`DecodeError` and nothing else: the bus relies on it to count and drop."""
    try:
        return _decode(payload, cls)
    except DecodeError:
        raise
    except Exception as exc:  # a hole in the checks: still a refusal, never a dead subscriber
        raise DecodeError(cls.__name__, None, f"unexpected {type(exc).__name__}: {_short(str(exc), 120)}", "internal") from None


def _decode(payload: bytes | memoryview, cls: type[M]) -> M:
    kind = cls.__name__
    header, data_start = _parse(payload, kind)
    if header["type"] != kind:
        raise DecodeError(kind, None, f"payload is a {header['type'][:60]}, not a {kind}", "wrong_type")
    body = header["body"]
    if isinstance(body, dict):  # the model's list caps, before any work scales with the list
        for name, cap in _list_caps(cls).items():
            items = body.get(name)
            if isinstance(items, list) and len(items) > cap:
                raise DecodeError(kind, name, f"{len(items)} items, at most {cap} allowed", "too_long")
    if len(header["arrays"]) > MAX_ARRAYS:
        raise DecodeError(kind, None, f"header declares {len(header['arrays'])} arrays, over the cap of {MAX_ARRAYS}", "too_many_arrays")
    buf = memoryview(payload)
    arrays = [_array(i, spec, buf, data_start, kind) for i, spec in enumerate(header["arrays"])]

    def lower(node: Any) -> Any:  # recursion is bounded: the header nests at most MAX_DEPTH deep
        if isinstance(node, dict):
            if len(node) == 1 and "$nd" in node:
                idx = node["$nd"]
                if type(idx) is not int or not 0 <= idx < len(arrays):
                    raise DecodeError(kind, None, f"array reference {_short(idx)} is out of range", "array_ref")
                return arrays[idx]
            return {k: lower(v) for k, v in node.items()}
        if isinstance(node, list):
            return [lower(v) for v in node]
        return node

    try:
        return cls.model_validate(lower(body))
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or None
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise DecodeError(kind, field, err["msg"] + more, "invalid") from None
