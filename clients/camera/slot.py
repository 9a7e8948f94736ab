"""A one-slot handoff between a producer and a consumer thread: the newest item wins."""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """Holds at most one item; ``put`` never blocks and replaces an item not yet taken.

    This is how a grabber drops rather than queues: when the consumer (encoding and
    the network) is slower than the camera, the frame it has not picked up yet is
    replaced by the newer one and counted in ``dropped``.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._full = False
        self._closed = False
        self.puts = 0
        self.takes = 0
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Store ``item``; True if it replaced (dropped) an item nobody took."""
        with self._cond:
            replaced = self._full
            self._item, self._full = item, True
            self.puts += 1
            if replaced:
                self.dropped += 1
            self._cond.notify()
        return replaced

    def take(self, timeout: float | None = None) -> T | None:
        """The item, waiting up to ``timeout`` s for one; None on timeout or when closed empty."""
        with self._cond:
            if not self._full and not self._closed:
                self._cond.wait(timeout)
            if not self._full:
                return None
            item, self._item, self._full = self._item, None, False
            self.takes += 1
            return item

    @property
    def pending(self) -> int:
        """Items waiting: 0 or 1."""
        with self._cond:
            return int(self._full)

    def close(self) -> None:
        """Wake a waiting ``take``; the slot keeps working for a last ``take``."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
