"""JSON merge patches (RFC 7386), so the event stream sends what changed instead of the whole
status document five times a second.

:func:`diff` is the inverse of RFC 7386's apply: ``apply(old, diff(old, new)) == new`` for JSON
documents, with RFC 7386's one blind spot: a member cannot be *set* to null, a null in a patch
removes it. The page reads an absent member and a null one alike (``x == null``), so a member
that became null is sent as null and arrives as absent. Arrays are values in RFC 7386, sent
whole when anything in them changed; objects are compared member by member, so a heartbeat
that changed one counter sends that counter, not the service's whole status.
"""

from __future__ import annotations

from typing import Any

UNCHANGED: dict = {}
"""What :func:`diff` returns when nothing changed (an empty patch changes nothing)."""


def diff(old: Any, new: Any) -> Any:
    """The merge patch that turns ``old`` into ``new`` (``{}`` when they are equal)."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return UNCHANGED if old == new and type(old) is type(new) else new
    patch: dict[str, Any] = {k: None for k in old if k not in new}  # null: the member is gone
    for k, v in new.items():
        if k not in old:
            patch[k] = v
        elif isinstance(v, dict) and isinstance(old[k], dict):
            sub = diff(old[k], v)
            if sub != UNCHANGED:
                patch[k] = sub
        elif v != old[k] or type(v) is not type(old[k]):  # 1 == 1.0 == True in Python, not in JSON
            patch[k] = v
    return patch


def apply(target: Any, patch: Any) -> Any:
    """RFC 7386 section 2, as the page applies it (``static/merge-patch.js``): for the tests."""
    if not isinstance(patch, dict):
        return patch
    out = dict(target) if isinstance(target, dict) else {}
    for k, v in patch.items():
        if v is None:
            out.pop(k, None)
        else:
            out[k] = apply(out.get(k), v)
    return out
