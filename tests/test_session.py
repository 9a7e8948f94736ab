"""Opening sessions: bounded waits, signals while waiting, busy ports, idle sockets, --secure."""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

from realissim.protocol import secure
from realissim.protocol.messages import RobotQ
from realissim.protocol.session import (
    DEFAULT_ENDPOINT,
    SessionError,
    make_config,
    open_session,
    parse_wait,
)

from .conftest import Collector, Daemon, free_port

PY = sys.executable
FOLLOWER = [PY, "-m", "realissim.clients.follower.main", "--fake"]


class Proc:
    """A subprocess whose stderr is read on a thread, so tests can wait for a line."""

    def __init__(self, cmd: list[str]):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True, env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, text: str, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in ln for ln in self.lines):
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no line with {text!r}; got:\n" + "\n".join(self.lines[-20:]))

    def finish(self, timeout: float) -> int:
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise AssertionError("process did not exit in time:\n"
                                 + "\n".join(self.lines[-20:])) from None
        self._t.join(5)
        return rc

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)


# ---------------------------------------------------------------- no silent hangs
def test_default_endpoint_is_not_zenohs_own_port():
    # 7447 is zenohd's and rmw_zenoh's router: a client there would wait for a silent twin
    assert not DEFAULT_ENDPOINT.endswith(":7447") and DEFAULT_ENDPOINT.startswith("tcp/127.0.0.1:")


def test_client_without_a_router_exits_within_its_wait_naming_the_endpoint():
    ep = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    p = Proc([*FOLLOWER, "--connect", ep, "--wait", "1.5"])
    rc = p.finish(60)
    elapsed = time.monotonic() - t0
    assert rc == 1, p.stderr
    assert elapsed >= 1.5
    err = [ln for ln in p.lines if "error" in ln]
    assert len(err) == 1, p.stderr
    assert f"no Zenoh router answered at {ep} within 1.5 s" in err[0]
    assert "twind serve" in err[0] and "--wait forever" in err[0]
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_client_waiting_forever_honours_sigint_and_sigterm(sig):
    # the follower installs its own SIGINT/SIGTERM handlers; they must not swallow the signal
    p = Proc([*FOLLOWER, "--connect", f"tcp/127.0.0.1:{free_port()}", "--wait", "forever"])
    p.wait_line("retrying until it answers")
    time.sleep(1.0)  # well inside the retry loop, past several attempts
    p.p.send_signal(sig)
    rc = p.finish(10)
    assert rc == 128 + sig, p.stderr
    assert f"{signal.Signals(sig).name} while connecting" in p.stderr
    assert "Traceback" not in p.stderr


def test_plain_open_session_is_interruptible_and_waits_for_a_late_router():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    code = ("import logging, sys; from realissim.protocol.session import open_session; "
            "logging.basicConfig(level=logging.INFO); "
            f"s = open_session('client', connect=['{ep}'], wait=None); "
            "print('connected', file=sys.stderr); s.close()")
    waiting = Proc([PY, "-c", code])
    waiting.wait_line("retrying until it answers")
    waiting.p.send_signal(signal.SIGINT)
    assert waiting.finish(10) != 0
    assert "KeyboardInterrupt" in waiting.stderr
    late = Proc([PY, "-c", code])
    late.wait_line("retrying until it answers")
    router = open_session("router", listen=[ep])  # the router comes up after the client
    try:
        assert late.finish(30) == 0, late.stderr
        assert "connected" in late.stderr
    finally:
        router.close()


def test_open_session_raises_a_session_error_after_its_wait():
    with pytest.raises(SessionError, match="no Zenoh router answered at tcp/127.0.0.1:.* 0.6 s"):
        open_session("client", connect=[f"tcp/127.0.0.1:{free_port()}"], wait=0.6)
    with pytest.raises(ValueError, match="not of the form"):
        open_session("client", connect=["127.0.0.1:7457"])


def test_wait_option_values():
    assert parse_wait("forever") == float("inf") and parse_wait("2.5") == 2.5
    for bad in ("-1", "soon", "nan"):
        with pytest.raises(ValueError, match="--wait"):
            parse_wait(bad)
    p = Proc([*FOLLOWER, "--wait", "soon"])
    assert p.finish(60) == 2 and "--wait 'soon' is not a number" in p.stderr


def test_a_busy_port_is_reported_in_one_line_with_the_fix():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        ep = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        p = Proc([PY, "-m", "realissim.twind.cli", "router", "--listen", ep, "--duration", "1"])
        rc = p.finish(60)
    assert rc == 1, p.stderr
    err = [ln for ln in p.lines if "error" in ln]
    assert len(err) == 1 and err[0].startswith(f"twind: error: cannot listen on {ep}"), p.stderr
    assert "Address already in use" in err[0] and "--listen tcp/127.0.0.1:PORT" in err[0]
    assert "Traceback" not in p.stderr and "/root/.cargo" not in p.stderr


# ---------------------------------------------------------------- idle sockets
def test_idle_tcp_connections_do_not_lock_out_a_new_client():
    # 150 sockets that never start the Zenoh handshake held every pending slot for 10 s with
    # Zenoh's defaults (a new client waited 9.1-9.4 s)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session("router", listen=[ep])
    port = int(ep.rsplit(":", 1)[1])
    idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(150)]
    try:
        time.sleep(0.3)
        t0 = time.monotonic()
        client = open_session("client", connect=[ep], wait=20)
        elapsed = time.monotonic() - t0
        got = threading.Event()
        sub = router.declare_subscriber("rs/idle/probe", lambda s: got.set())
        time.sleep(0.3)
        client.put("rs/idle/probe", b"x")
        assert got.wait(5)
        assert elapsed < 5.0, elapsed  # generous: the defaults took > 9 s
        sub.undeclare()
        client.close()
    finally:
        for s in idle:
            s.close()
        router.close()


# ---------------------------------------------------------------- --secure
@pytest.fixture(scope="module")
def secure_twin(tmp_path_factory):
    folder = tmp_path_factory.mktemp("secure")
    paths = secure.init_files(folder, ["follower", "grabber-front", "operator"])
    d = Daemon("--secure", str(paths["users"]))
    try:
        op = open_session("client", connect=[d.endpoint], wait=120, secure=paths["operator"])
        d.wait_ready(op)
        yield d, paths, op
    finally:
        op.close()
        rc = d.stop()
        assert rc == 0, d.output()[-3000:]


def test_secure_router_refuses_unauthenticated_and_wrong_password_clients(secure_twin, tmp_path):
    d, paths, _ = secure_twin
    with pytest.raises(SessionError, match="pass --secure FILE if the twin runs with --secure"):
        open_session("client", connect=[d.endpoint], wait=1.5, secure=None)
    wrong = tmp_path / "wrong.cred"
    wrong.write_text("follower:not-the-password\n")
    wrong.chmod(0o600)
    with pytest.raises(SessionError, match="check the user:password in --secure"):
        open_session("client", connect=[d.endpoint], wait=1.5, secure=wrong)


def test_secure_roles_decide_who_may_put_robot_q_and_camera_frames(secure_twin):
    d, paths, op = secure_twin
    k = d.keys
    fol = open_session("client", connect=[d.endpoint], wait=10, secure=paths["follower"])
    cam = open_session("client", connect=[d.endpoint], wait=10, secure=paths["grabber-front"])
    robot_q = Collector(fol, k.robot_q, lambda b: b)  # what the follower would obey
    seen_by_op = Collector(op, f"{k.root}/**", lambda b: b)
    try:
        # the twin's own robot/q reaches an authenticated follower
        robot_q.wait_for(lambda b: RobotQ.decode(b).seq >= 0, timeout=20)
        time.sleep(0.5)
        # a session sees its own puts locally; what matters is what reaches the others
        for who, s in (("fol", fol), ("cam", cam), ("op", op)):
            s.put(k.robot_q, f"q-from-{who}".encode())
            s.put(f"{k.root}/robot/*", f"wild-from-{who}".encode())  # no wildcard loophole
        fol.put(k.camera_rgb("front"), b"follower-frame")
        cam.put(k.camera_rgb("front"), b"grabber-frame")
        fol.put(k.robot_measured, b"follower-measured")
        cam.put(k.robot_measured, b"grabber-measured")
        seen_by_op.wait_for(lambda b: b == b"grabber-frame", timeout=10)
        seen_by_op.wait_for(lambda b: b == b"follower-measured", timeout=10)
        time.sleep(1.0)
        to_follower = robot_q.snapshot()
        for b in (b"q-from-cam", b"q-from-op", b"wild-from-cam", b"wild-from-op"):
            assert b not in to_follower, b
        seen = seen_by_op.snapshot()
        for b in (b"q-from-fol", b"q-from-cam", b"wild-from-fol", b"wild-from-cam"):
            assert b not in seen, b
        assert b"follower-frame" not in seen
        assert b"grabber-measured" not in seen
        # only operators may call ctl/*; every role may read the scene
        from realissim.protocol import request
        from realissim.protocol.messages import ResetRequest

        assert request(op, k.ctl_reset, ResetRequest(to_initial=True), timeout=10.0)["ok"]
        with pytest.raises(TimeoutError):  # denied at the router: no answer at all
            request(fol, k.ctl_reset, ResetRequest(to_initial=True), timeout=2.0)
        assert any(r.ok for r in fol.get(k.scene, timeout=10.0))
    finally:
        robot_q.close()
        seen_by_op.close()
        fol.close()
        cam.close()


def test_secure_files_are_checked_before_connecting(tmp_path):
    paths = secure.init_files(tmp_path / "s", ["follower", "operator-alice"])
    for p in paths.values():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert paths["users"].read_text().count("\n") == 2
    with pytest.raises(secure.SecureError, match="refusing to overwrite"):
        secure.init_files(tmp_path / "s", ["follower"])
    # a client handed the twin's users file, a readable file, a user without a role
    with pytest.raises(secure.SecureError, match="holds its own one 'user:password' line"):
        make_config("client", connect=["tcp/127.0.0.1:1"], secure=paths["users"])
    loose = tmp_path / "loose.cred"
    loose.write_text("follower:pw\n")
    loose.chmod(0o644)
    with pytest.raises(secure.SecureError, match="chmod 600"):
        make_config("client", connect=["tcp/127.0.0.1:1"], secure=loose)
    odd = tmp_path / "odd.txt"
    odd.write_text("root:pw\n")
    odd.chmod(0o600)
    with pytest.raises(secure.SecureError, match=r"odd.txt:1: user 'root' must be a role"):
        make_config("router", listen=["tcp/127.0.0.1:1"], secure=odd)
    p = Proc([*FOLLOWER, "--connect", "tcp/127.0.0.1:1", "--secure", str(loose)])
    assert p.finish(60) == 1 and "chmod 600" in p.stderr and "Traceback" not in p.stderr


def test_demo_on_a_busy_port_stops_with_twinds_one_line_error():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        r = subprocess.run([PY, "-m", "realissim.twind.cli", "demo", "--port", str(port)],
                           capture_output=True, text=True, timeout=180)
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert (f"demo: twind exited (1): twind: error: cannot listen on tcp/127.0.0.1:{port}"
            in r.stdout), r.stdout[-2000:]
    assert "demo: stopped" in r.stdout
