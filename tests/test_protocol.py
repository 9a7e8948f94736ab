"""Codec round trips and validation reasons of the wire protocol."""

from __future__ import annotations

import re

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
    skip_due,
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


# ---------------------------------------------------------------- scene description
@pytest.fixture(scope="module")
def description():
    from realissim.twind.describe import describe_scene
    from realissim.twind.scene import load_scene

    return describe_scene(load_scene("pusht"))


def test_scene_description_round_trips_as_the_scene_answer(description):
    from realissim.protocol import SceneDescription
    from realissim.protocol.messages import reply

    payload = reply(True, **description.to_fields())
    d = decode(payload)
    # the queryable's documented top-level fields
    assert {"v", "ok", "name", "hash", "scene_yaml", "static"} <= set(d)
    back = SceneDescription.decode(payload)
    assert back.encode() == description.encode()
    t = back.body("tblock")
    assert t.goal is not None and t.goal.pos.shape == (3,) and t.shape["kind"] == "tblock"
    assert np.allclose(t.com, t.spheres.mean(axis=0))  # origin vs centre of mass
    assert back.robot.tool.tip_offset == pytest.approx(
        back.robot.tool.offset + back.robot.tool.length)
    assert back.robot.joints == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert back.camera("front").K.shape == (3, 3) and back.rate == 60.0
    with pytest.raises(KeyError, match="no body 'nope'.*tblock"):
        back.body("nope")


def test_a_description_without_radii_has_equal_spheres(description):
    """An older twind's answer (no per-sphere radii) still parses: every sphere is 'radius'."""
    from realissim.protocol import SceneDescription

    d = _wire(description)
    d["static"]["bodies"][0].pop("radii")
    t = SceneDescription.from_wire(d).body("tblock")
    assert t.radii.shape == (len(t.spheres),) and np.all(t.radii == t.radius)


def _wire(description):
    return decode(description.encode())


@pytest.mark.parametrize("edit, reason", [
    (lambda d: d.pop("static"), "missing field 'static'"),
    (lambda d: d["static"]["bodies"][0].pop("com"), "missing field 'bodies.tblock.com'"),
    (lambda d: d["static"]["bodies"][0]["goal"].update(quat=[0, 0, 0, 0]),
     "field 'bodies.tblock.goal.quat': is a zero quaternion"),
    (lambda d: d["static"]["cameras"][0].update(K=[[0, 0, 0], [0, 0, 0], [0, 0, 1]]),
     "cameras.front: field 'K' needs positive focal lengths"),
    (lambda d: d["static"]["robot"].update(q_init=[9.0] * 7), "q_init' lies outside"),
    (lambda d: d["static"]["robot"]["tool"].update(tip_offset=1.0), "must equal offset"),
    (lambda d: d["static"]["bodies"].append(d["static"]["bodies"][0]), "names repeat"),
    (lambda d: d["static"].update(bodies={"a": 1}), "field 'bodies' must be a list"),
    (lambda d: d["static"]["ground"].update(size=[1.0, float("nan")]), "NaN"),
    (lambda d: d["static"]["bodies"][0].update(radii=[0.01]), "field 'bodies.tblock.radii'"),
    (lambda d: d["static"]["bodies"][0].update(
        radii=[1.0] * len(d["static"]["bodies"][0]["spheres"])), "at most 'radius'"),
])
def test_scene_description_rejections_name_the_field(description, edit, reason):
    from realissim.protocol import SceneDescription

    d = _wire(description)
    edit(d)
    with pytest.raises(ProtocolError, match=re.escape(reason)):
        SceneDescription.from_wire(d)


def test_public_api_imports_light():
    import subprocess
    import sys

    code = ("import sys\nfrom realissim.protocol import Keys, State, Trajectory, ResetRequest, "
            "SceneDescription, request, open_session\n"
            "bad = [m for m in ('mujoco', 'warp', 'pinocchio', 'realissim.twind', 'mcap')"
            " if m in sys.modules]\nassert not bad, bad\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr

# ---------------------------------------------------------------- strict decoding (issue 12.3)
@pytest.mark.parametrize("v", [np.array([1]), [1], True, 1.0, "1", None, {"a": 1}])
def test_schema_version_must_be_the_integer(v):
    d = {"v": v, "seq": 1, "stamp": 0.0, "q": np.array(Q_OK)}
    with pytest.raises(ProtocolError, match="robot/q: .*'v'"):
        RobotQ.decode(encode(d))


@pytest.mark.parametrize("seq", [True, 1.0, [1], np.array([1]), "1"])
def test_integer_fields_refuse_bools_floats_and_arrays(seq):
    d = {"v": SCHEMA_VERSION, "seq": seq, "stamp": 0.0, "q": np.array(Q_OK)}
    with pytest.raises(ProtocolError, match="field 'seq': must be an integer"):
        RobotQ.decode(encode(d))


def _valid_payloads() -> dict:
    from realissim.protocol import messages as m

    b = BodyState(["tblock"], np.ones((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)),
                  np.zeros((1, 3)))
    return {
        m.Trajectory: m.Trajectory(_wp(4)),
        m.State: State(5, 1.5, 100.0, "online", np.zeros(7), np.ones(7), np.zeros(7), b),
        m.RobotQ: RobotQ(1, 2.0, 0.5, np.array(Q_OK)),
        m.Event: m.Event("info", "hello", detail={"a": 1}),
        m.Sync: m.Sync(1, 2.0, 16.6, 3.0, {"tick": 1.0}, 0, {"front": {"age_ms": 3.0}},
                       {"tblock": np.zeros(6)}),
        m.CameraFrame: CameraFrame.from_image(np.zeros((2, 3, 3), np.uint8), 1, 2.0),
        m.CameraInfo: CameraInfo(6, 4, np.eye(3), np.eye(4)),
        m.RobotMeasured: m.RobotMeasured(1, 2.0, np.array(Q_OK), np.zeros(7), "following", 0.0),
        m.ResetRequest: ResetRequest({"tblock": m.BodyPose(np.zeros(3), np.array([1.0, 0, 0, 0]))},
                                     np.array(Q_OK), True),
        m.ModeRequest: m.ModeRequest("online"),
        m.RecordRequest: m.RecordRequest("start", "a.mcap", "note", True, False),
        m.JointState: m.JointState(1, 2.0, np.array(Q_OK), np.zeros(7)),
        m.LabTruth: m.LabTruth(1, 2.0, 0.5, np.array(Q_OK), b),
    }


BAD_VALUES = [None, True, False, 1, -1, 2 ** 63, 1.5, 1e300, float("nan"), float("-inf"), "x",
              "", b"\x00" * 3, [], [1], [[1, 2], [3]], ["a"], {}, {"x": [1]},
              np.array([1.0, 2.0]), np.zeros((0, 3)), np.array(7.0), np.array([True])]


def _mutations(d: dict):
    """Every field (and every nested map's field) replaced by every bad value, and removed."""
    for k, val in d.items():
        for bad in BAD_VALUES:
            yield {**d, k: bad}
        yield {x: y for x, y in d.items() if x != k}
        if isinstance(val, dict):
            for sub in _mutations(val):
                yield {**d, k: sub}


def test_every_malformed_message_is_a_protocol_error_with_a_reason():
    n = 0
    for cls, msg in _valid_payloads().items():
        good = decode(msg.encode())
        assert cls.decode(msg.encode()) is not None  # the unmutated message is valid
        for d in _mutations(good):
            try:
                cls.decode(encode(d))
            except ProtocolError as e:
                assert str(e).startswith(f"{cls.KIND}: ") and len(str(e)) < 400, str(e)
            n += 1
    assert n > 2000


def test_strict_reader_paths_unknown_fields_and_error_type():
    from realissim.protocol.strict import Fields, StrictError

    class MyError(ValueError):
        pass

    f = Fields({"a": {"b": True, "typo": 1}, "n": "", "k": 3}, error=MyError, root="cfg")
    a = f.sub("a")
    with pytest.raises(MyError, match=r"^a\.b: must be a finite number, got True$"):
        a.num("b")
    assert a.bool("b") is True
    with pytest.raises(MyError, match=r"a\.typo: unknown field \(known: \['b'\]\)"):
        a.done()
    with pytest.raises(MyError, match="n: must be a non-empty string"):
        f.str("n", nonempty=True)
    assert f.str("n") == ""
    with pytest.raises(MyError, match="k: must be >= 4, got 3"):
        f.int("k", lo=4)
    with pytest.raises(MyError, match="missing: required field is missing"):
        f.num("missing")
    assert f.num("missing", 2.5) == 2.5
    with pytest.raises(StrictError, match="cfg: must be a map, got list"):
        Fields([1], root="cfg")
    q = Fields({"q": [1, 2]}, error=MyError, quote=True)
    with pytest.raises(MyError, match=r"field 'q': must be a list of 3 numbers, got shape 2"):
        q.array("q", 3)
    with pytest.raises(MyError, match="missing field 'z'"):
        q.get("z")


@pytest.mark.parametrize("q", [
    ["0", -0.5, 0.0, "-2", 0.0, 2.0, 0.7],          # numbers as strings
    [True, False, 0.0, -2.0, 0.0, 2.0, 0.7],         # booleans are not numbers
    np.array([1, 0, 0, 1, 0, 1, 1], bool),           # nor is a boolean array
    [[0.0], 0.0, 0.0, -2.0, 0.0, 2.0, 0.7],          # ragged
])
def test_arrays_hold_numbers_only(q):
    """Inside arrays too, numbers are never booleans or strings (numpy would read them)."""
    with pytest.raises(ProtocolError, match="field 'q': is not a numeric array"):
        RobotQ.from_wire({"v": SCHEMA_VERSION, "seq": 1, "stamp": 1.0, "q": q})
    ok = RobotQ.from_wire({"v": SCHEMA_VERSION, "seq": 1, "stamp": 1.0,
                           "q": np.array([0, 0, 0, -2, 0, 2, 1], np.int64)})
    assert ok.q.dtype == np.float64 and ok.q[3] == -2.0


@pytest.mark.parametrize("shape", [[7.0], [True], [-7], 7])
def test_an_array_shape_must_be_a_list_of_integers(shape):
    import msgpack

    raw = msgpack.packb({"__nd__": True, "dtype": "<f8", "shape": shape, "data": b"\0" * 56})
    with pytest.raises(DecodeError, match="array shape must be a list of integers"):
        decode(raw)


def test_a_late_chunk_keeps_only_the_waypoints_still_ahead():
    w = np.column_stack([np.zeros((32, 7)), np.linspace(0, 1, 32)])
    late, span = skip_due(w, 1.0, 0.04)  # 1.3 waypoints of 31.25 ms gone by: one dropped
    assert np.array_equal(late, w[1:]) and span == pytest.approx(31 / 32)
    same, span = skip_due(w, 1.0, 0.0)
    assert np.array_equal(same, w) and span == 1.0
    last, span = skip_due(w[None], 1.0, 5.0)  # a batch, and never fewer than the last one
    assert last.shape == (1, 1, 8) and np.array_equal(last[0, 0], w[-1]) and span == 1 / 32
