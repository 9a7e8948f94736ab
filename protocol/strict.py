"""Strict, typed reading of maps (wire messages, scene and lab YAML) with errors naming the path.

One reader for every schema in the project: each field is read with its type and
bounds (``bodies[0].mass: must be > 0, got -1.0``), bools are never numbers, floats
never integers, arrays never scalars, and ``done()`` turns any field nobody read
into an error. Callers keep their own exception type through ``error=``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

MISSING: Any = ...  # the "no default: the field is required" marker
_SHOW = 48  # characters of a bad value quoted in an error (input may be huge)
# tuples, not unions: isinstance is on every field of every message (hot at 1 kHz)
_INTS = (int, np.integer)
_NUMBERS = (int, float, np.integer, np.floating)
_BOOLS = (bool, np.bool_)
_NOT_ARRAYS = (str, bytes, bytearray, dict)


class StrictError(ValueError):
    """A map that breaks its schema; the message names the field's path."""


class _Bad(ValueError):
    """Internal: an unnamed array error, renamed by the reader that caught it."""


def show(v: Any) -> str:
    """A short description of a value for an error message (never its whole contents)."""
    if isinstance(v, np.ndarray):
        return f"array of shape {list(v.shape)}"
    if isinstance(v, bytes | bytearray | memoryview):
        return f"{type(v).__name__} of {len(v)} bytes"
    if isinstance(v, dict | list | tuple) and len(v) > 8:
        return f"{type(v).__name__} of {len(v)} items"
    r = repr(v)
    return r if len(r) <= _SHOW else r[:_SHOW] + "…"


def is_int(v: Any) -> bool:
    """True for Python and numpy integers, False for bools, floats and arrays."""
    return isinstance(v, _INTS) and not isinstance(v, _BOOLS)


def is_number(v: Any) -> bool:
    """True for int/float scalars (Python or numpy), False for bools and arrays."""
    return isinstance(v, _NUMBERS) and not isinstance(v, _BOOLS)


def to_array(v: Any, name: str, shape: Sequence[int], error: type[Exception] = StrictError,
             finite: bool = True, lo: float | None = None) -> np.ndarray:
    """``v`` as float64 of ``shape`` (-1: any length on that axis), or ``error`` naming ``name``."""
    if isinstance(v, _NOT_ARRAYS):
        raise error(f"{name}: is not a numeric array, got {show(v)}")
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "fiu":  # numpy would read True as 1.0 and "2" as 2.0
            raise error(f"{name}: is not a numeric array (dtype {v.dtype})")
    elif isinstance(v, list | tuple):
        bad = _non_number(v)
        if bad is not None:
            raise error(f"{name}: is not a numeric array (holds {show(bad)})")
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise error(f"{name}: is not a numeric array ({type(e).__name__})") from None
    if a.shape == tuple(shape):  # the common case, checked cheaply
        if finite and not np.isfinite(a).all():
            raise error(f"{name}: contains NaN or Inf")
        if lo is not None and (a < lo).any():
            raise error(f"{name}: values must be >= {lo}")
        return a
    if a.ndim != len(shape) or any(s != -1 and s != n for s, n in zip(shape, a.shape)):
        got = "x".join(str(n) for n in a.shape) or "scalar"
        if len(shape) == 1 and shape[0] != -1:
            raise error(f"{name}: must be a list of {shape[0]} numbers, got shape {got}")
        want = "x".join("N" if s == -1 else str(s) for s in shape) or "scalar"
        raise error(f"{name}: has shape {got}, expected {want}")
    if finite and not np.all(np.isfinite(a)):
        raise error(f"{name}: contains NaN or Inf")
    if lo is not None and np.any(a < lo):
        raise error(f"{name}: values must be >= {lo}")
    return a


def _non_number(v: list | tuple) -> Any:
    """The first item of nested lists that is not an int or float (bools are not), or None."""
    stack = [v]
    while stack:
        for x in stack.pop():
            if isinstance(x, list | tuple):
                stack.append(x)
            elif not is_number(x):
                return x
    return None


class Fields:
    """Typed access to one map that knows its path, for error messages and unknown fields.

    ``quote=True`` names fields as ``field 'a.b'`` (wire messages), otherwise as the bare
    path ``a.b`` (configuration files); ``nonempty=True`` makes every string required
    non-empty unless a call says otherwise. Nested readers inherit all of these.
    """

    def __init__(self, d: Any, path: str = "", error: type[Exception] = StrictError,
                 root: str = "map", quote: bool = False, nonempty: bool = False):
        self.error, self.quote, self.root, self.nonempty = error, quote, root, nonempty
        self.path = path
        if not isinstance(d, dict):
            raise error(f"{self._label(path) if path else root}: must be a map, "
                        f"got {type(d).__name__}")
        self.d = d
        self.used: set[Any] = set()

    # ------------------------------------------------------------ naming
    def _label(self, path: str) -> str:
        return f"field '{path}'" if self.quote else path

    def name(self, key: Any) -> str:
        """The full, printable name of ``key`` in this map."""
        return self._label(f"{self.path}.{key}" if self.path else str(key))

    def fail(self, key: Any, problem: str) -> None:
        """Raise the reader's error for ``key``: ``<name>: <problem>``."""
        raise self.error(f"{self.name(key) if key is not None else self.where}: {problem}")

    @property
    def where(self) -> str:
        """This map's own printable name."""
        return self._label(self.path) if self.path else self.root

    # ------------------------------------------------------------ access
    def has(self, key: Any) -> bool:
        """Whether ``key`` is present (does not mark it read)."""
        return key in self.d

    def get(self, key: Any, default: Any = MISSING) -> Any:
        """The raw value (marked read), ``default`` if absent, or an error if required."""
        self.used.add(key)
        if key in self.d:
            return self.d[key]
        if default is MISSING:
            if self.quote:  # reads as a sentence on the wire: "missing field 'q'"
                raise self.error(f"missing {self.name(key)}")
            self.fail(key, "required field is missing")
        return default

    raw = get

    def num(self, key: Any, default: Any = MISSING, lo: float | None = None,
            hi: float | None = None, above: float | None = None) -> float:
        """A finite number (not a bool) within ``[lo, hi]`` and ``> above``."""
        v = self.get(key, default)
        if not (isinstance(v, _NUMBERS) and not isinstance(v, _BOOLS) and math.isfinite(v)):
            self.fail(key, f"must be a finite number, got {show(v)}")
        v = float(v)
        if lo is not None and v < lo:
            self.fail(key, f"must be >= {lo}, got {v}")
        if above is not None and v <= above:
            self.fail(key, f"must be > {above}, got {v}")
        if hi is not None and v > hi:
            self.fail(key, f"must be <= {hi}, got {v}")
        return v

    def int(self, key: Any, default: Any = MISSING, lo: int | None = None,
            hi: int | None = None) -> int:
        """An integer (bools and floats such as 1.0 are not integers) within ``[lo, hi]``."""
        v = self.get(key, default)
        if not isinstance(v, _INTS) or isinstance(v, _BOOLS):
            self.fail(key, f"must be an integer, got {show(v)}")
        v = int(v)
        if lo is not None and v < lo:
            self.fail(key, f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            self.fail(key, f"must be <= {hi}, got {v}")
        return v

    def bool(self, key: Any, default: Any = MISSING) -> bool:
        """``true`` or ``false`` (0 and 1 are not booleans)."""
        v = self.get(key, default)
        if not isinstance(v, _BOOLS):
            self.fail(key, f"must be true or false, got {show(v)}")
        return bool(v)

    def opt_bool(self, key: Any) -> bool | None:
        """``true``, ``false`` or nil/absent (None)."""
        v = self.get(key, None)
        if v is not None and not isinstance(v, bool):
            self.fail(key, f"must be true, false or nil, got {show(v)}")
        return v

    def str(self, key: Any, default: Any = MISSING, choices: Sequence[str] | None = None,
            nonempty: bool | None = None) -> str:
        """A string (non-empty if asked), one of ``choices`` if given."""
        nonempty = self.nonempty if nonempty is None else nonempty
        v = self.get(key, default)
        if not isinstance(v, str) or (nonempty and not v):
            self.fail(key, f"must be a {'non-empty ' if nonempty else ''}string, got {show(v)}")
        if choices is not None and v not in choices:
            self.fail(key, f"must be one of {list(choices)}, got {show(v)}")
        return v

    def array(self, key: Any, shape: int | Sequence[int], default: Any = MISSING,
              lo: float | None = None, finite: bool = True) -> np.ndarray:
        """A float64 array of ``shape`` (an int n: a list of n numbers; -1: any length)."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        v = self.get(key, default)
        try:
            return to_array(v, "", shape, _Bad, finite, lo)
        except _Bad as e:  # named only on failure: building names is most of the cost
            raise self.error(f"{self.name(key)}{e}") from None

    vec = array

    def map(self, key: Any, default: Any = MISSING) -> dict:
        """A nested map, unread (for maps whose keys are names, not fields)."""
        v = self.get(key, default)
        if not isinstance(v, dict):
            self.fail(key, f"must be a map, got {type(v).__name__}")
        return v

    def list(self, key: Any, default: Any = MISSING, nonempty: bool = False) -> list:
        """A list (non-empty if asked)."""
        v = self.get(key, default)
        if not isinstance(v, list) or (nonempty and not v):
            self.fail(key, f"must be a {'non-empty ' if nonempty else ''}list, got {show(v)}")
        return v

    def sub(self, key: Any, default: Any = MISSING) -> Fields:
        """A reader of the nested map at ``key``."""
        path = f"{self.path}.{key}" if self.path else str(key)
        return Fields(self.get(key, default), path, self.error, self.root, self.quote,
                      self.nonempty)

    def done(self) -> None:
        """Raise for the first field present but never read (a typo or an unknown field)."""
        extra = [k for k in self.d if k not in self.used]
        if extra:
            known = sorted(map(str, self.used))
            self.fail(sorted(map(str, extra))[0], f"unknown field (known: {known})")


def yaml_error(where: str, e: Exception) -> str:
    """One line for a YAML syntax error: ``FILE:LINE:COL: not valid YAML: the problem``."""
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    at = f"{where}:{mark.line + 1}:{mark.column + 1}" if mark is not None else where
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    context = getattr(e, "context", None)
    return f"{at}: not valid YAML: {problem}" + (f" ({context})" if context else "")
