"""Opening Zenoh sessions with safe defaults: loopback only, no multicast scouting.

twind runs a Zenoh *router* (the hub every client connects to, so clients also
reach one another through it); clients run in ``client`` mode and connect to it.
A full Zenoh config file (routers, TLS, access control) replaces the defaults.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
log = logging.getLogger("realissim.session")


def make_config(mode: str = "client", listen: Sequence[str] = (), connect: Sequence[str] = (),
                config_file: str | Path | None = None, shm: bool = True) -> zenoh.Config:
    """Zenoh config for ``mode`` (router/peer/client) with explicit endpoints.

    Without a config file nothing listens on a non-loopback address and
    multicast scouting is off; the caller's endpoints are used as given.
    """
    if mode not in ("router", "peer", "client"):
        raise ValueError(f"zenoh mode must be router, peer or client, got {mode!r}")
    if config_file:
        cfg = zenoh.Config.from_file(str(config_file))
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        return cfg
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "true")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "client":
        # a client started before twind waits for it (zenoh.open blocks until connected)
        cfg.insert_json5("connect/timeout_ms", "-1")
    cfg.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    cfg.insert_json5("adminspace/enabled", "false")
    return cfg


def open_session(mode: str = "client", listen: Sequence[str] = (),
                 connect: Sequence[str] = (), config_file: str | Path | None = None,
                 shm: bool = True) -> zenoh.Session:
    """Open a session; a client with no endpoint connects to the local twind hub."""
    if mode == "client" and not connect and not config_file:
        connect = (DEFAULT_ENDPOINT,)
    cfg = make_config(mode, listen, connect, config_file, shm)
    log.info("zenoh %s session: listen=%s connect=%s%s", mode, list(listen), list(connect),
             " (waiting until it answers)" if mode == "client" else "")
    return zenoh.open(cfg)


def add_session_args(parser, default_mode: str = "client") -> None:
    """Add --connect/--listen/--zenoh-config/--twin/--no-shm to an argparse parser."""
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help=f"Zenoh endpoint to connect to (default {DEFAULT_ENDPOINT} "
                        "for clients), e.g. tcp/gpu-box:7447; repeatable")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 to accept "
                        "other machines; repeatable")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="full Zenoh JSON5 config (routers, TLS, access control)")
    parser.add_argument("--twin", default="twin", help="twin name: keys live under rs/<twin>/")
    parser.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")
    parser.set_defaults(zenoh_mode=default_mode)


def session_from_args(args) -> zenoh.Session:
    """Open the session described by ``add_session_args`` options."""
    mode = args.zenoh_mode
    if mode == "client" and args.listen:
        mode = "peer"  # a client cannot listen; a listening peer can be connected to
    return open_session(mode, args.listen, args.connect, args.zenoh_config, not args.no_shm)
