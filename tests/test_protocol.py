"""Codec round trips and validation reasons of the wire protocol."""

from __future__ import annotations

import numpy as np
import pytest

from realissim.protocol.codec import DecodeError, decode, encode
from realissim.protocol.keys import SCHEMA_VERSION, Keys
from realissim.protocol.limits import Q_MIN
from realissim.protocol.messages import (
    BodyState,
    CameraFrame,
    CameraInfo,
    ProtocolError,
    ResetRequest,
    RobotQ,
    State,
    Trajectory,
)


def test_arrays_round_trip_with_dtype_and_shape():
    for a in [np.arange(12, dtype=np.float32).reshape(3, 4), np.zeros((2, 2, 3), np.uint8),
              np.array([1.5, -2.0])]:
        b = decode(encode({"a": a}))["a"]
        assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)


def test_truncated_array_is_a_decode_error():
    raw = encode({"a": np.zeros(4)})
    with pytest.raises(DecodeError):
        decode(raw[:-5])


def test_state_round_trip():
    b = BodyState(["tblock"], np.ones((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)),
                  np.zeros((1, 3)))
    s = State(5, 1.5, 100.0, "online", np.zeros(7), np.ones(7), np.zeros(7), b, np.ones(3),
              "abc", 3, 0.4, False)
    r = State.decode(s.encode())
    assert r.seq == 5 and r.traj_id == "abc" and r.traj_index == 3 and not r.traj_done
    assert np.array_equal(r.bodies.pos, b.pos) and r.bodies.names == ["tblock"]


Q_OK = [0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0]


def _wp(n: int, progress=None) -> np.ndarray:
    p = np.linspace(0, 1, n) if progress is None else progress
    return np.column_stack([np.tile(Q_OK, (n, 1)), p])


@pytest.mark.parametrize("fields, reason", [
    ({"waypoints": _wp(32), "horizon": -1.0}, "'horizon': must be >= 0.001"),
    ({"waypoints": np.zeros((0, 8))}, "1..1024 rows"),
    ({"waypoints": _wp(3, [0, 2, 1])}, "progress"),
    ({"waypoints": [Q_OK + [0], Q_OK]}, "not a numeric array"),
    ({"waypoints": _wp(3), "horizon": "1"}, "'horizon': must be a finite number"),
])
def test_trajectory_validation_reasons(fields, reason):
    with pytest.raises(ProtocolError, match=reason):
        Trajectory.from_wire({"v": SCHEMA_VERSION, **fields})


def test_joint_limit_names_the_joint():
    q = np.array(Q_OK)
    q[5] = Q_MIN[5] - 0.5
    with pytest.raises(ProtocolError, match="joint 6"):
        RobotQ.from_wire({"v": SCHEMA_VERSION, "seq": 1, "stamp": 0.0, "q": q})


def test_lists_accepted_for_small_vectors():
    r = ResetRequest.from_wire({"v": SCHEMA_VERSION, "q": [0, 0, 0, -1.5, 0, 1.5, 0],
                                "bodies": {"tblock": {"pos": [0.5, 0, 0], "quat": [2, 0, 0, 0]}}})
    assert np.allclose(r.bodies["tblock"].quat, [1, 0, 0, 0])


def test_camera_frame_size_and_info_checks():
    img = np.zeros((4, 6, 3), np.uint8)
    f = CameraFrame.from_image(img, 1, 2.0)
    assert CameraFrame.decode(f.encode()).image().shape == (4, 6, 3)
    d = decode(f.encode())
    d["width"] = 7
    with pytest.raises(ProtocolError, match="rgb8 7x4 needs"):
        CameraFrame.from_wire(d)
    T = np.eye(4)
    T[0, 0] = 2
    with pytest.raises(ProtocolError, match="orthonormal"):
        CameraInfo.from_wire({"v": 1, "width": 6, "height": 4, "K": np.eye(3), "T_world_cam": T})


def test_keys():
    k = Keys("lab1")
    assert k.state == "rs/lab1/state" and k.camera_rgb("front") == "rs/lab1/camera/front/rgb"
    assert k.camera_from_key("rs/lab1/camera/front/rgb") == "front"
    with pytest.raises(ValueError):
        Keys("a/b")
