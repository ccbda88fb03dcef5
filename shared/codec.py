"""One wire codec for every message: a small JSON header plus raw little-endian array buffers.

Why not JSON for everything: a 20k-point cloud as JSON float lists is ~50x larger and ~1000x
slower to decode than its raw buffer. So a message is encoded as

    b"HOVR" | u16 schema version | u16 flags (0) | u32 header length | header JSON | buffers

where the header holds the message type, the schema version, the model's fields with every
array replaced by ``{"$nd": i}``, and for array ``i`` its dtype, shape, offset and size. Each
buffer starts on an 8-byte boundary so ``np.frombuffer`` gives an aligned view: decoding never
copies array data (the arrays come back read-only, backed by the payload).

A payload that does not decode raises :class:`DecodeError`, which names the message type, the
field (dotted path) and the reason; the bus counts and drops such payloads.

Array fields are declared with :func:`ArrayOf`. In JSON (the panel's REST API, OpenAPI) an
array is ``{"dtype": "<u2", "shape": [576, 640], "data": <base64>}``.
"""

from __future__ import annotations

import base64
import json
import struct
from typing import Annotated, Any, TypeVar

import numpy as np
from pydantic import BaseModel, PlainSerializer, PlainValidator, ValidationError, WithJsonSchema

SCHEMA_VERSION = 1
"""Bumped whenever a message changes incompatibly; a payload of another version is refused."""

MAGIC = b"HOVR"
_PREFIX = struct.Struct("<4sHHI")
_ALIGN = 8
_ALLOWED_KINDS = "biuf"  # bool, signed, unsigned, float: no objects, no strings on the wire

M = TypeVar("M", bound=BaseModel)


class DecodeError(ValueError):
    """A payload that is not a valid message. ``kind`` is the expected message type."""

    def __init__(self, kind: str, field: str | None, reason: str):
        self.kind = kind
        self.field = field
        self.reason = reason
        where = f" field {field!r}" if field else ""
        super().__init__(f"{kind}{where}: {reason}")


# --------------------------------------------------------------------------------------------
# Array fields


def _wire_dtype(dtype: np.dtype) -> np.dtype:
    """The little-endian twin of a numeric dtype."""
    return dtype.newbyteorder("<") if dtype.byteorder not in ("<", "|", "=") else dtype


def _array_from_json(value: dict) -> np.ndarray:
    try:
        dtype = np.dtype(value["dtype"])
        shape = tuple(int(s) for s in value["shape"])
        raw = base64.b64decode(value["data"], validate=True)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"array object needs dtype, shape and base64 data ({exc})") from exc
    if dtype.kind not in _ALLOWED_KINDS:
        raise ValueError(f"dtype {dtype.str} is not numeric")
    count = int(np.prod(shape)) if shape else 1
    if len(raw) != count * dtype.itemsize:
        raise ValueError(f"data holds {len(raw)} bytes, shape {list(shape)} of {dtype.str} needs {count * dtype.itemsize}")
    return np.frombuffer(raw, dtype=_wire_dtype(dtype), count=count).reshape(shape)


class ArraySpec:
    """Marker in an array field's metadata: its dtype and shape (tools and tests read it)."""

    def __init__(self, dtype: np.dtype, shape: tuple[int | None, ...] | None):
        self.dtype = dtype
        self.shape = shape

    def __repr__(self) -> str:
        return f"ArraySpec({self.dtype.name}, {self.shape})"


def ArrayOf(dtype: str, shape: tuple[int | None, ...] | None = None):
    """An ndarray field of one dtype, optionally with a fixed shape (None = any length).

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
        return value

    def to_json(value: np.ndarray) -> dict:
        arr = np.ascontiguousarray(value, dtype=_wire_dtype(value.dtype))
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": base64.b64encode(arr.tobytes()).decode()}

    schema = {
        "type": "object",
        "description": f"array of {want.name}"
        + (f", shape [{', '.join('N' if s is None else str(s) for s in shape)}]" if shape else "")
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
        ArraySpec(want, shape),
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


def _parse(payload: bytes | memoryview, kind: str) -> tuple[dict, int]:
    if len(payload) < _PREFIX.size:
        raise DecodeError(kind, None, f"payload of {len(payload)} bytes is shorter than the {_PREFIX.size}-byte prefix")
    magic, version, _flags, hlen = _PREFIX.unpack_from(payload, 0)
    if magic != MAGIC:
        raise DecodeError(kind, None, f"bad magic {bytes(magic)!r}, expected {MAGIC!r} (not a handover message)")
    if version != SCHEMA_VERSION:
        raise DecodeError(kind, None, f"schema version {version}, this build speaks {SCHEMA_VERSION}")
    end = _PREFIX.size + hlen
    if end > len(payload):
        raise DecodeError(kind, None, f"header of {hlen} bytes runs past the {len(payload)}-byte payload")
    try:
        header = json.loads(bytes(payload[_PREFIX.size:end]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DecodeError(kind, None, f"header is not JSON ({exc})") from exc
    if not isinstance(header, dict) or not {"type", "body", "arrays"} <= header.keys():
        raise DecodeError(kind, None, "header lacks type, body or arrays")
    return header, end + _pad(end)


def decode(payload: bytes | memoryview, cls: type[M]) -> M:
    """Decode a payload into ``cls``; arrays are zero-copy read-only views of ``payload``."""
    kind = cls.__name__
    header, data_start = _parse(payload, kind)
    if header["type"] != kind:
        raise DecodeError(kind, None, f"payload is a {header['type']}, not a {kind}")
    buf = memoryview(payload)
    arrays = []
    for i, spec in enumerate(header["arrays"]):
        try:
            dtype_str, shape, offset, nbytes = spec
            dtype = np.dtype(dtype_str)
            shape = tuple(int(s) for s in shape)
        except (TypeError, ValueError) as exc:
            raise DecodeError(kind, None, f"array {i} has a malformed spec {spec!r} ({exc})") from exc
        if dtype.kind not in _ALLOWED_KINDS:
            raise DecodeError(kind, None, f"array {i} has non-numeric dtype {dtype.str}")
        count = int(np.prod(shape)) if shape else 1
        if count * dtype.itemsize != nbytes or min(shape, default=0) < 0:
            raise DecodeError(kind, None, f"array {i}: shape {list(shape)} of {dtype.str} does not make {nbytes} bytes")
        start = data_start + int(offset)
        if offset < 0 or start + nbytes > len(buf):
            raise DecodeError(kind, None, f"array {i} ({nbytes} bytes at {offset}) runs past the payload")
        arrays.append(np.frombuffer(buf, dtype=dtype, count=count, offset=start).reshape(shape))

    def lower(node: Any) -> Any:
        if isinstance(node, dict):
            if len(node) == 1 and "$nd" in node:
                idx = node["$nd"]
                if not isinstance(idx, int) or not 0 <= idx < len(arrays):
                    raise DecodeError(kind, None, f"array reference {idx!r} is out of range")
                return arrays[idx]
            return {k: lower(v) for k, v in node.items()}
        if isinstance(node, list):
            return [lower(v) for v in node]
        return node

    try:
        return cls.model_validate(lower(header["body"]))
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or None
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        raise DecodeError(kind, field, err["msg"] + more) from None
