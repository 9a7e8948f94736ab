"""Buffers that are zeroed together, with one memset instead of one per buffer.

A correction refinement zeroed some fifty small buffers one by one (each a memset node in
the tick's CUDA graph, each a launch's latency); carved out of one allocation they clear
with one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import warp as wp

_ALIGN = 16  # bytes; every part starts aligned for vector loads


class ZeroGroup:
    """Arrays of the given ``(shape, dtype)`` parts; :meth:`zero` clears them all.

    ``batched``: the parts are views of one allocation and ``zero`` is one memset; else
    (the reference path) they are separate allocations zeroed one by one.
    """

    def __init__(self, parts: Sequence[tuple[int | tuple[int, ...], Any]], device: Any,
                 batched: bool = True):
        self.batched = batched
        if not batched:
            self.arrays = [wp.zeros(shape, dtype=dtype, device=device) for shape, dtype in parts]
            return
        sizes, offsets, total = [], [], 0
        for shape, dtype in parts:
            n = 1
            for s in (shape if isinstance(shape, tuple) else (shape,)):
                n *= int(s)
            nbytes = n * wp.types.type_size_in_bytes(dtype)
            offsets.append(total)
            sizes.append(nbytes)
            total += (nbytes + _ALIGN - 1) // _ALIGN * _ALIGN
        self._base = wp.zeros(max(total, _ALIGN), dtype=wp.uint8, device=device)
        self.arrays = []
        for (shape, dtype), off in zip(parts, offsets):
            a = wp.array(ptr=self._base.ptr + off, dtype=dtype, shape=shape,
                         device=self._base.device, copy=False)
            a._zero_group_base = self._base  # the view must not outlive its memory
            self.arrays.append(a)

    def zero(self) -> None:
        """Zero every part (one memset when batched)."""
        if self.batched:
            self._base.zero_()
            return
        for a in self.arrays:
            a.zero_()
