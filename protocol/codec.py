"""msgpack encoding with numpy arrays as self-describing ``{dtype, shape, data}`` maps."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_ND = "__nd__"
_DTYPES = {"<f4", "<f8", "|u1", "<u2", "<i4", "<i8", "|b1"}


class DecodeError(ValueError):
    """A payload that is not valid msgpack or holds a malformed array."""


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        a = a.astype(dt, copy=False)
        if dt.str not in _DTYPES:
            a = a.astype("<f8")
        return {_ND: True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(d: dict) -> Any:
    if d.get(_ND) is True:
        try:
            dtype = np.dtype(d["dtype"])
            if d["dtype"] not in _DTYPES:
                raise DecodeError(f"array dtype {d['dtype']!r} not supported")
            if not isinstance(d["shape"], list | tuple) or not all(
                    isinstance(s, int) and not isinstance(s, bool) and s >= 0
                    for s in d["shape"]):
                raise DecodeError(f"array shape must be a list of integers >= 0, "
                                  f"got {d['shape']!r}")
            shape = tuple(d["shape"])
            data = d["data"]
            if not isinstance(data, bytes | bytearray | memoryview):
                raise DecodeError("array data must be bytes")
            count = int(np.prod(shape)) if shape else 1
            if len(data) != count * dtype.itemsize:
                raise DecodeError(
                    f"array data has {len(data)} bytes, shape {list(shape)} needs "
                    f"{count * dtype.itemsize}"
                )
            return np.frombuffer(data, dtype=dtype).reshape(shape)
        except DecodeError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise DecodeError(f"malformed array: {e}") from e
    return d


def encode(obj: Any) -> bytes:
    """Encode a msgpack map; numpy arrays become ``{__nd__, dtype, shape, data}``."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview) -> Any:
    """Decode a msgpack payload; raise DecodeError (never anything else) if it is malformed."""
    try:
        return msgpack.unpackb(
            bytes(payload), object_hook=_hook, raw=False, strict_map_key=False
        )
    except DecodeError:
        raise
    except Exception as e:  # msgpack raises several unrelated exception types
        raise DecodeError(f"not valid msgpack: {type(e).__name__}: {e}") from e
