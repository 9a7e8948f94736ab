"""The wire contract shared by twind and every client: keys, messages, codec, validation.

The public API; everything else is importable from its module::

    from realissim.protocol import Keys, State, Trajectory, ResetRequest, SceneDescription
    from realissim.protocol import request, open_session

Imports stay light (numpy, msgpack): the Zenoh session helpers load on first use.
This package imports no other realissim package (tests/test_import_rule.py).
"""

from __future__ import annotations

from typing import Any

from .keys import SCHEMA_VERSION, Keys
from .limits import DOF, JOINT_NAMES, Q_MAX, Q_MIN
from .messages import (
    BodyPose,
    CameraFrame,
    CameraInfo,
    Event,
    ModeRequest,
    ProtocolError,
    RecordRequest,
    ResetRequest,
    RobotMeasured,
    RobotQ,
    State,
    Sync,
    Trajectory,
)
from .query import parse_payload, request
from .scene import SceneDescription

_LAZY = {"open_session": "session", "add_session_args": "session",
         "session_from_args": "session", "load_recording": "recording",
         "load_folder": "recording", "iter_messages": "recording",
         "RecordingError": "recording"}


def __getattr__(name: str) -> Any:
    # zenoh and mcap load only when a session or a recording is used
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'realissim.protocol' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{mod}", __name__), name)


__all__ = ["JOINT_NAMES", "DOF", "Q_MAX", "Q_MIN", "SCHEMA_VERSION", "BodyPose", "CameraFrame",
           "CameraInfo", "Event", "Keys", "ModeRequest", "ProtocolError", "RecordRequest",
           "ResetRequest", "RobotMeasured", "RobotQ", "SceneDescription", "State", "Sync",
           "Trajectory", "parse_payload", "request", *_LAZY]
