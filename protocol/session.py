"""Opening Zenoh sessions with safe defaults: loopback only, no multicast scouting.

twind runs a Zenoh *router* (the hub every client connects to, so clients also
reach one another through it); clients run in ``client`` mode and connect to it.
A full Zenoh config file (routers, TLS, access control) replaces the defaults;
``secure`` adds user-password authentication and role-based access control
(:mod:`realissim.protocol.secure`).

Connecting never blocks without end: each attempt is bounded (``TRY_S`` doubling to
``TRY_MAX_S``) inside Zenoh's native code, and the retries happen in Python, where
Ctrl-C and SIGTERM are handled between attempts.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import zenoh

# Not Zenoh's own 7447: zenohd and ROS 2's rmw_zenoh router listen there by default, and a
# client that joined one of them would wait for a twin that never speaks.
DEFAULT_PORT = 7457
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_WAIT_S = 5.0  # how long a client looks for its router before giving up
# One connect attempt inside native code (Ctrl-C is seen between attempts): the first is
# short, later ones double up to TRY_MAX_S so a slow handshake (a loaded router, TLS over
# a WAN) still completes
TRY_S, TRY_MAX_S = 0.5, 2.0
EXIT_UNREACHABLE = 1  # exit status of a CLI whose router did not answer / could not listen

# Handshake limits of the unicast transport (Zenoh 1.10 defaults in brackets). A peer that
# opens TCP but never finishes the handshake holds one of `accept_pending` slots for
# `accept_timeout`: with the defaults (100, 10 s) ~150 idle connections made every new
# client wait 9-9.4 s. A handshake takes milliseconds on a LAN, so 2 s is generous, and
# 400 pending slots leave room for a cell's clients next to a flood of idle sockets.
TRANSPORT_DEFAULTS = {
    "transport/unicast/accept_timeout": 2000,  # ms a handshake may take on the router [10000]
    "transport/unicast/accept_pending": 400,  # handshakes in progress at once [100]
    "transport/unicast/open_timeout": 2000,  # ms a client waits for the router's answer [10000]
    "transport/unicast/max_sessions": 1000,  # live sessions [1000]
}
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|vsock)/\S+$")
log = logging.getLogger("realissim.session")


class SessionError(RuntimeError):
    """A session could not be opened; the message is one line that names the fix."""


def make_config(mode: str = "client", listen: Sequence[str] = (), connect: Sequence[str] = (),
                config_file: str | Path | None = None, shm: bool = True,
                secure: str | Path | None = None) -> zenoh.Config:
    """Zenoh config for ``mode`` (router/peer/client) with explicit endpoints.

    Without a config file nothing listens on a non-loopback address and
    multicast scouting is off; the caller's endpoints are used as given.
    ``secure`` is a users file (router) or a credentials file (client, peer).
    """
    if mode not in ("router", "peer", "client"):
        raise ValueError(f"zenoh mode must be router, peer or client, got {mode!r}")
    for ep in (*listen, *connect):
        if not isinstance(ep, str) or not _ENDPOINT.match(ep):
            raise ValueError(f"zenoh endpoint {ep!r} is not of the form "
                             f"PROTOCOL/ADDRESS:PORT, e.g. {DEFAULT_ENDPOINT}")
    if config_file:
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as e:
            raise ValueError(f"zenoh config {config_file}: {_first_line(e)}") from None
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "true")
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        for key, value in TRANSPORT_DEFAULTS.items():
            cfg.insert_json5(key, json.dumps(value))
        cfg.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
        cfg.insert_json5("adminspace/enabled", "false")
    if mode != "router" and connect:
        # one bounded attempt; open_session retries in Python (native code ignores signals)
        cfg.insert_json5("connect/timeout_ms", str(int(TRY_S * 1000)))
        cfg.insert_json5("connect/exit_on_failure", "true")
    if secure:
        from .secure import apply_secure

        apply_secure(cfg, mode, secure)
    return cfg


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return re.sub(r" at /\S+\.rs:\d+\.?", "", text)  # Zenoh appends its Rust source location


def _listen_error(listen: Sequence[str], e: BaseException) -> SessionError:
    what = _first_line(e)
    busy = "in use" in what.lower()
    hint = ("another twind or Zenoh router (zenohd, a ROS 2 rmw_zenoh router) holds the port: "
            "stop it, or pick a free one with --listen tcp/127.0.0.1:PORT (clients then "
            "need --connect with it)" if busy else
            "check the --listen endpoint (an address of this machine, a free port)")
    return SessionError(f"cannot listen on {', '.join(listen) or 'the configured endpoints'}: "
                        f"{what}; {hint}")


def open_session(mode: str = "client", listen: Sequence[str] = (),
                 connect: Sequence[str] = (), config_file: str | Path | None = None,
                 shm: bool = True, wait: float | None = DEFAULT_WAIT_S,
                 secure: str | Path | None = None) -> zenoh.Session:
    """Open a session; a client with no endpoint connects to the local twind hub.

    A client (or a peer with ``connect``) retries for ``wait`` seconds (None or inf:
    until interrupted) and then raises :class:`SessionError`; a router that cannot
    listen raises it at once. Ctrl-C raises KeyboardInterrupt between attempts.
    """
    if mode == "client" and not connect and not config_file:
        connect = (DEFAULT_ENDPOINT,)
    wait = math.inf if wait is None else float(wait)
    if not wait >= 0:
        raise ValueError(f"wait must be >= 0 seconds (or None to wait forever), got {wait}")
    cfg = make_config(mode, listen, connect, config_file, shm, secure)
    retry = mode != "router" and bool(connect)
    log.info("zenoh %s session: listen=%s connect=%s%s", mode, list(listen), list(connect),
             "" if not retry else " (waiting forever)" if math.isinf(wait)
             else f" (waiting up to {wait:g} s)")
    if not retry:
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as e:
            raise _listen_error(listen, e) from None
    deadline = time.monotonic() + wait
    attempts = 0
    while True:
        attempts += 1
        left = deadline - time.monotonic()
        try_s = min(TRY_MAX_S, TRY_S * 2 ** (attempts - 1), max(left, TRY_S))
        cfg.insert_json5("connect/timeout_ms", str(int(try_s * 1000)))
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as e:
            last = e
        left = deadline - time.monotonic()
        if left <= 0:
            break
        if attempts == 1:
            log.info("no Zenoh router at %s yet; retrying%s (Ctrl-C to stop)", list(connect),
                     " until it answers" if math.isinf(wait) else f" for {wait:g} s")
        time.sleep(min(0.1, left))  # a signal handler runs here at the latest
    if listen and "listener" in str(last).lower():
        raise _listen_error(listen, last)
    # a secure router drops a client with missing or wrong credentials exactly like this
    creds = ("check the user:password in --secure" if secure else
             "pass --secure FILE if the twin runs with --secure")
    raise SessionError(
        f"no Zenoh router answered at {', '.join(connect)} within {wait:g} s: start "
        "`twind serve` (or `twind router`) first, check --connect (default "
        f"{DEFAULT_ENDPOINT}), {creds}, or pass --wait forever to wait for it")


def parse_wait(text: str) -> float:
    """--wait value: seconds >= 0, or 'forever'."""
    if text.strip().lower() in ("forever", "inf", "infinite"):
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"--wait {text!r} is not a number of seconds or 'forever'") from None
    if not v >= 0 or math.isnan(v):
        raise ValueError(f"--wait must be >= 0 seconds or 'forever', got {text!r}")
    return v


def add_session_args(parser, default_mode: str = "client") -> None:
    """Add --connect/--listen/--zenoh-config/--secure/--wait/--twin/--no-shm to a parser."""
    import argparse

    def wait_type(text: str) -> float:
        try:
            return parse_wait(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help=f"Zenoh endpoint to connect to (default {DEFAULT_ENDPOINT} "
                        f"for clients), e.g. tcp/gpu-box:{DEFAULT_PORT}; repeatable")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help=f"Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:{DEFAULT_PORT} to "
                        "accept other machines; repeatable")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="full Zenoh JSON5 config (routers, TLS, access control)")
    parser.add_argument("--secure", metavar="FILE", default=None,
                        help="user-password authentication and access control: the twin's "
                        "users file (router) or this client's 'user:password' file; see "
                        "protocol/README.md, Security")
    if default_mode != "router":
        parser.add_argument("--wait", metavar="SECONDS", type=wait_type, default=DEFAULT_WAIT_S,
                            help="how long to look for the twin's router before giving up "
                            "('forever': until Ctrl-C; default %(default)s s)")
    parser.add_argument("--twin", default="twin", help="twin name: keys live under rs/<twin>/")
    parser.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")
    parser.set_defaults(zenoh_mode=default_mode)


class _Interrupted(BaseException):
    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


@contextmanager
def _signals_interrupt() -> Iterator[None]:
    """SIGINT and SIGTERM interrupt the block (from the main thread), whatever was installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise _Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def session_from_args(args) -> zenoh.Session:
    """Open the session described by ``add_session_args`` options.

    A CLI helper: on failure it prints one line and exits (status 1; 128 + signal
    number when SIGINT/SIGTERM arrive while it waits).
    """
    mode = args.zenoh_mode
    if mode == "client" and args.listen:
        mode = "peer"  # a client cannot listen; a listening peer can be connected to
    prog = os.path.basename(sys.argv[0])
    prog = "realissim" if not prog or prog.endswith(".py") else prog
    try:
        with _signals_interrupt():
            return open_session(mode, args.listen, args.connect, args.zenoh_config,
                                not args.no_shm, getattr(args, "wait", DEFAULT_WAIT_S),
                                getattr(args, "secure", None))
    except (SessionError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(EXIT_UNREACHABLE) from None
    except _Interrupted as e:
        print(f"{prog}: {signal.Signals(e.signum).name} while connecting: stopped",
              file=sys.stderr)
        raise SystemExit(128 + e.signum) from None
