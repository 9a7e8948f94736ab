"""Asking the twin's queryables (``scene``, ``info``, ``ctl/*``): one request, one answer map."""

from __future__ import annotations

from typing import Any

from .codec import DecodeError, decode, encode
from .keys import SCHEMA_VERSION
from .messages import Message, ProtocolError


def parse_payload(payload: bytes) -> Any:
    """Decode an arbitrary reply payload; a malformed one raises ProtocolError."""
    try:
        return decode(payload)
    except DecodeError as e:
        raise ProtocolError(str(e)) from None


def request(session: Any, key: str, msg: Message | dict | None = None,
            timeout: float = 5.0) -> dict:
    """Query a twin queryable and return its decoded answer map.

    ``msg`` is a message, a plain map (``v`` added) or None for queryables without a
    request payload. Raises TimeoutError when nobody answers, ProtocolError when the
    answer is an error or not a msgpack map.
    """
    payload = None
    if isinstance(msg, Message):
        payload = msg.encode()
    elif isinstance(msg, dict):
        payload = encode({"v": SCHEMA_VERSION, **msg})
    elif msg is not None:
        raise TypeError(f"msg must be a Message, a dict or None, got {type(msg).__name__}")
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            d = parse_payload(r.ok.payload.to_bytes())
            if not isinstance(d, dict):
                raise ProtocolError(f"query {key}: the answer is not a map")
            return d
        raise ProtocolError(f"query {key} failed: {r.err.payload.to_bytes()!r}")
    raise TimeoutError(f"no answer from {key} within {timeout} s (is twind running?)")
