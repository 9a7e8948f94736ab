"""The lab backend: drive the stand-in world's robot (``realissim-lab``) over Zenoh.

Commands go out as ``JointState`` on ``lab/robot/cmd`` (every cycle, express, dropped
rather than queued when the link is congested: a newer command supersedes an older
one); the lab's measured ``JointState`` comes back on ``lab/robot/state``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from realissim.protocol.keys import Keys
from realissim.protocol.messages import JointState, ProtocolError

from .backend import BackendError

log = logging.getLogger("realissim.follower.lab")


class LabBackend:
    """Joint position commands to the lab robot; its measured state as the robot's."""

    paced = False
    elapsed_cycles = 0

    def __init__(self, session: zenoh.Session, keys: Keys, wait_s: float = 10.0,
                 stale_s: float = 0.5):
        self.keys, self.stale_s = keys, float(stale_s)
        self._lock = threading.Lock()
        self._state: tuple[np.ndarray, np.ndarray, float] | None = None
        self._seq = 0
        self.rejected = 0
        self._sub = session.declare_subscriber(keys.lab_robot_state, self._on_state)
        self._pub = session.declare_publisher(keys.lab_robot_cmd, express=True,
                                              congestion_control=zenoh.CongestionControl.DROP)
        end = time.monotonic() + wait_s
        while self._latest() is None:
            if time.monotonic() > end:
                self.close()
                raise BackendError(f"no lab robot state on {keys.lab_robot_state} within "
                                   f"{wait_s:.0f} s: is realissim-lab running for twin "
                                   f"{keys.twin!r}?")
            time.sleep(0.01)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            m = JointState.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self.rejected += 1
            if self.rejected == 1 or self.rejected % 1000 == 0:
                log.warning("rejected lab robot state (%d so far): %s", self.rejected, e)
            return
        with self._lock:
            self._state = (m.q, m.dq, time.monotonic())

    def _latest(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        with self._lock:
            return self._state

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest measured (q, dq) of the lab robot; BackendError if it went quiet."""
        st = self._latest()
        if st is None:
            raise BackendError("lab backend closed")
        age = time.monotonic() - st[2]
        if age > self.stale_s:
            raise BackendError(f"lab robot state is {age:.2f} s old (> {self.stale_s} s): "
                               "the lab stopped publishing")
        return st[0].copy(), st[1].copy()

    def command(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Publish one joint command to the lab."""
        self._pub.put(JointState(self._seq, time.time(), np.asarray(q, np.float64),
                                 np.asarray(dq, np.float64)).encode())
        self._seq += 1

    def stop(self) -> None:
        """Stop commanding (the lab holds the last command) and release the keys."""
        self.close()

    def close(self) -> None:
        for h in (self._sub, self._pub):
            try:
                h.undeclare()
            except Exception as e:  # a closed session has undeclared already
                log.debug("undeclare failed: %s", e)
        with self._lock:
            self._state = None
