"""Shared fixtures: free loopback ports, a twind subprocess, client sessions, collectors."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from realissim.protocol.keys import Keys
from realissim.protocol.session import open_session


def square_dilate(mask, r: int):
    """(C, H, W) bool mask grown by a square of ``r`` pixels each way (the host reference of
    the correction's arm margin)."""
    import numpy as np

    c, h, w = mask.shape
    pad = np.pad(mask, ((0, 0), (r, r), (r, r)))
    out = np.zeros_like(mask)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out |= pad[:, dy:dy + h, dx:dx + w]
    return out


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Collector:
    """Subscribes a key and keeps (arrival time, decoded message) pairs."""

    def __init__(self, session, key: str, decode: Callable[[bytes], Any]):
        self.items: list[tuple[float, Any]] = []
        self.lock = threading.Lock()
        self._decode = decode
        self.sub = session.declare_subscriber(key, self._cb)

    def _cb(self, sample) -> None:
        msg = self._decode(sample.payload.to_bytes())
        with self.lock:
            self.items.append((time.monotonic(), msg))

    def snapshot(self) -> list[Any]:
        with self.lock:
            return [m for _, m in self.items]

    def clear(self) -> None:
        with self.lock:
            self.items.clear()

    def wait_for(self, pred: Callable[[Any], bool], timeout: float = 10.0) -> Any:
        """The first message (new or old) satisfying ``pred``; fail after ``timeout`` s."""
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            items = self.snapshot()
            for m in items[seen:]:
                if pred(m):
                    return m
            seen = len(items)
            time.sleep(0.01)
        raise AssertionError(f"no matching message on {self.sub.key_expr} within {timeout} s "
                             f"({seen} messages seen)")

    def latest(self) -> Any:
        items = self.snapshot()
        return items[-1] if items else None

    def close(self) -> None:
        self.sub.undeclare()


class Daemon:
    """``twind serve`` as a real subprocess on a free loopback port."""

    def __init__(self, *extra: str, twin: str | None = None, scene: str = "pusht.yaml",
                 port: int | None = None, listen: bool = True):
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.twin = twin or f"t{uuid.uuid4().hex[:8]}"
        self.keys = Keys(self.twin)
        cmd = [sys.executable, "-m", "realissim.twind.cli", "serve", "--scene", scene,
               "--twin", self.twin, *(["--listen", self.endpoint] if listen else []), *extra]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.log_path = f"/tmp/twind-{self.twin}.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env)

    def client(self):
        """A Zenoh client session connected to this daemon."""
        return open_session("client", connect=[self.endpoint], wait=120.0)  # twind may start slowly

    def wait_ready(self, session, timeout: float = 60.0) -> None:
        from realissim.protocol.messages import State

        c = Collector(session, self.keys.state, State.decode)
        try:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                if self.proc.poll() is not None:
                    raise AssertionError(f"twind exited with {self.proc.returncode}:\n"
                                         + open(self.log_path).read()[-3000:])
                if c.snapshot():
                    return
                time.sleep(0.05)
            raise AssertionError("twind published no state within the timeout:\n"
                                 + open(self.log_path).read()[-3000:])
        finally:
            c.close()

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return open(self.log_path).read()


@pytest.fixture(scope="module")
def daemon() -> Iterator[tuple[Daemon, Any]]:
    """One twind for a test module, with a connected client session."""
    d = Daemon()
    s = d.client()
    try:
        d.wait_ready(s)
        yield d, s
    finally:
        s.close()
        rc = d.stop()
        assert rc == 0, f"twind exited with {rc} on SIGTERM:\n{d.output()[-3000:]}"


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One torch intra-op thread for a module: on the small shared CI box it is several times
    faster than the default."""
    import torch  # only the policy tests ask for it

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
