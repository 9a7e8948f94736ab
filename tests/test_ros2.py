"""realissim-ros2: rmw_zenoh's layout against values captured from ROS 2 Jazzy, and a real
twind + bridge pair whose ROS messages decode with rosbags to the twin's own state."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rosbags  # noqa: F401  - the [ros2] extra; .ci/run installs it (no silent skip)

from realissim.clients.ros2 import cdr, xxh3  # noqa: E402
from realissim.clients.ros2.config import ImageSource  # noqa: E402
from realissim.clients.ros2.main import main as bridge_main  # noqa: E402
from realissim.clients.ros2.rmw_zenoh import (  # noqa: E402
    BEST_EFFORT,
    SENSOR_QOS,
    TF_QOS,
    TRANSIENT_LOCAL,
    Node,
    Qos,
    RmwZenohError,
    dds_type_name,
    decode_attachment,
    encode_attachment,
    gid_of,
    parse_token,
    resolve_topic,
    topic_key,
)
from realissim.protocol.messages import CameraFrame, CameraInfo, State  # noqa: E402
from realissim.protocol.poses import quat_to_matrix  # noqa: E402

from .conftest import Daemon  # noqa: E402

# Captured from ROS 2 Jazzy demo nodes on domain 87 with rmw_zenoh_cpp 0.2.13 (talker,
# listener, tf2_ros static_transform_publisher), as published in a public test suite.
TALKER_ZID = "78cf7f7f723020cd89f943acf3eb2710"
TALKER_NODE = f"@ros2_lv/87/{TALKER_ZID}/0/0/NN/%/%/talker"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
TALKER_CHATTER = (f"@ros2_lv/87/{TALKER_ZID}/0/11/MP/%/%/talker/%chatter/"
                  f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
LISTENER_CHATTER = ("@ros2_lv/87/f54a4cdf922715d7d8be8d57bc314b9b/0/11/MS/%/%/listener/%chatter/"
                    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,")
TF_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
STATIC_TF = ("@ros2_lv/87/35014fbe89d585c32f08f47d73e62323/0/11/MP/%/%/"
             "static_transform_publisher_QjRTOJWJVsBx8onc/%tf_static/"
             f"tf2_msgs::msg::dds_::TFMessage_/{TF_HASH}/:1:,1:,:,:,,")
CHATTER_KEY = f"87/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
CHATTER_ATTACHMENT = bytes.fromhex(
    "0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748")
CHATTER_PAYLOAD = bytes.fromhex("000100000f00000048656c6c6f20576f726c643a203300")
# Type hashes as `ros2 topic info --verbose` prints them on Jazzy machines.
JAZZY_HASHES = {
    "sensor_msgs/msg/JointState":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "sensor_msgs/msg/Image":
        "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "tf2_msgs/msg/TFMessage": TF_HASH,
    "sensor_msgs/msg/CameraInfo":
        "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "std_msgs/msg/String": STRING_HASH,
}


# ---------------------------------------------------------------- layout, no network
def test_type_hashes_are_ross_own():
    for ros_type, h in JAZZY_HASHES.items():
        assert cdr.type_hash(ros_type) == h, ros_type


def test_data_key_of_the_talker():
    assert topic_key(87, "/chatter", "std_msgs/msg/String", STRING_HASH) == CHATTER_KEY
    assert dds_type_name("sensor_msgs/msg/Image") == "sensor_msgs::msg::dds_::Image_"
    for bad in ("sensor_msgs/Image", "sensor_msgs/msg/image", ""):
        with pytest.raises(RmwZenohError):
            dds_type_name(bad)
    with pytest.raises(RmwZenohError, match="fully qualified"):
        topic_key(0, "chatter", "std_msgs/msg/String", STRING_HASH)
    with pytest.raises(RmwZenohError, match="RIHS01"):
        topic_key(0, "/chatter", "std_msgs/msg/String", "RIHS01_abc")


def test_tokens_are_written_as_rmw_zenoh_writes_them():
    talker = Node(87, TALKER_ZID, 0, "/", "talker")
    assert talker.token() == TALKER_NODE
    assert talker.publisher_token(11, "/chatter", "std_msgs/msg/String", STRING_HASH,
                                  Qos(depth=7)) == TALKER_CHATTER
    tf = Node(87, "35014fbe89d585c32f08f47d73e62323", 0, "/",
              "static_transform_publisher_QjRTOJWJVsBx8onc")
    assert tf.publisher_token(11, "/tf_static", "tf2_msgs/msg/TFMessage", TF_HASH,
                              Qos(durability=TRANSIENT_LOCAL, depth=1)) == STATIC_TF
    ns = Node(0, "ab", 0, "/lab/cell1", "twin").publisher_token(
        3, "/lab/cell1/joint_states", "sensor_msgs/msg/JointState",
        JAZZY_HASHES["sensor_msgs/msg/JointState"], Qos())
    assert "/NN/" not in ns and "/MP/%/%lab%cell1/twin/%lab%cell1%joint_states/" in ns


def test_tokens_read_back():
    for key in (TALKER_NODE, TALKER_CHATTER, LISTENER_CHATTER, STATIC_TF):
        t = parse_token(key)
        node = Node(t.domain, t.zid, int(t.node_id), t.namespace, t.node, t.enclave)
        if t.kind == "NN":
            assert node.token() == key
        elif t.kind == "MP":
            ros_type = t.dds_type.replace("::dds_::", "/").replace("::", "/").rstrip("_")
            assert node.publisher_token(int(t.entity_id), t.topic, ros_type, t.type_hash,
                                        t.qos) == key
    lt = parse_token(LISTENER_CHATTER)
    assert (lt.kind, lt.topic, lt.qos) == ("MS", "/chatter", Qos(depth=10))
    assert parse_token(STATIC_TF).qos == Qos(durability=TRANSIENT_LOCAL, depth=1)
    for bad in ("@ros2_lv/87/x", TALKER_CHATTER.replace("/MP/", "/XX/"), TALKER_NODE + "/x",
                TALKER_CHATTER.replace("::,7:", ":7:"), TALKER_CHATTER.replace("@ros2_lv", "@x"),
                TALKER_NODE.replace("/0/0/NN", "/0/0/MP")):
        with pytest.raises(RmwZenohError):
            parse_token(bad)


def test_qos_strings():
    assert TF_QOS.keyexpr() == "::,100:,:,:,,"  # tf2_ros's dynamic broadcaster
    assert SENSOR_QOS.keyexpr() == "2::,5:,:,:,,"
    assert Qos(depth=42).keyexpr() == "::,:,:,:,,"
    assert Qos.parse("2::,5:,:,:,,") == Qos(reliability=BEST_EFFORT, depth=5)
    for bad in ("::,7:,:,:", "::7:,:,:,,", "x::,7:,:,:,,", "::,7:,:10,0:,,"):
        with pytest.raises(RmwZenohError):
            Qos.parse(bad)


def test_attachment_of_a_talker_sample():
    seq, stamp_ns, gid = decode_attachment(CHATTER_ATTACHMENT)
    assert seq == 3 and stamp_ns > 1_700_000_000 * 10**9 and len(gid) == 16
    assert encode_attachment(seq, stamp_ns, gid) == CHATTER_ATTACHMENT
    for bad in (b"", CHATTER_ATTACHMENT[:-1], CHATTER_ATTACHMENT + b"\0",
                CHATTER_ATTACHMENT[:16] + b"\x0f" + CHATTER_ATTACHMENT[17:]):
        with pytest.raises(RmwZenohError):
            decode_attachment(bad)
    with pytest.raises(RmwZenohError):
        encode_attachment(1, 2, b"short")
    assert gid_of(TALKER_CHATTER) == gid  # rmw_zenoh's GID: XXH3-128 of the publisher's token


def test_xxh3_128_matches_the_reference():
    # rmw_zenoh 0.10.6 (ROS 2 Lyrical) image publisher token and the GID in its samples
    lyrical = ("@ros2_lv/77/1b98790c445491809533e78cc3304fd5/0/10/MP/%/%/cam2image/%lyrg%image_raw/"
               "sensor_msgs::msg::dds_::Image_/" + JAZZY_HASHES["sensor_msgs/msg/Image"]
               + "/::2,10:,:,:,,/backends:cpu:")
    assert xxh3.gid(lyrical).hex() == "3d71c655915d7801d6885bcb18590281"
    # every branch (17-128, 129-240, long with a full block) against libxxhash 0.8.2
    for n, want in ((17, "179272f73d236ec07f057db358c45b68"),
                    (100, "1ec03ef0a50bb229f36695fd16ef95da"),
                    (241, "026d1c4295cde802a1a2b8bc61cba11d"),
                    (1100, "86363ee010fed7fa03e5115df973bfe4")):
        lo, hi = xxh3.xxh3_128(bytes(i % 256 for i in range(n)))
        assert (lo.to_bytes(8, "little") + hi.to_bytes(8, "little")).hex() == want, n
    with pytest.raises(ValueError):
        xxh3.xxh3_128(b"0123456789abcdef")


def test_cdr_payload_of_a_talker_sample():
    msg = cdr._T["std_msgs/msg/String"](data="Hello World: 3")
    assert cdr.serialize(msg, "std_msgs/msg/String") == CHATTER_PAYLOAD


def test_stamps_and_names():
    t = cdr.stamp(1_765_000_000.25)
    assert (t.sec, t.nanosec) == (1_765_000_000, 250_000_000)
    t = cdr.stamp(1.9999999999)
    assert (t.sec, t.nanosec) == (2, 0)
    for bad in (float("nan"), -1.0, float("inf")):
        with pytest.raises(ValueError):
            cdr.stamp(bad)
    assert resolve_topic("/", "joint_states") == "/joint_states"
    assert resolve_topic("/lab", "render/top/image_raw") == "/lab/render/top/image_raw"
    assert resolve_topic("/lab", "/tf") == "/tf"
    for ns, name in (("lab", "x"), ("/", "a//b"), ("/", "3d/points"), ("/a-b", "x")):
        with pytest.raises(RmwZenohError):
            resolve_topic(ns, name)
    assert ImageSource.parse("render/wrist").topic == "render/wrist/image_raw"
    for bad in ("wrist", "video/x", "camera/", "camera/a/b"):
        with pytest.raises(ValueError):
            ImageSource.parse(bad)


def test_bad_options_fail_before_connecting(capsys):
    for argv in (["--images", "nope"], ["--node-name", "3d"], ["--domain", "500"],
                 ["--namespace", "lab"], ["--tf-topic", "/t f"]):
        assert bridge_main(argv + ["--connect", "tcp/127.0.0.1:1"]) == 2
        assert "realissim-ros2:" in capsys.readouterr().err


def test_missing_rosbags_is_reported_before_connecting():
    code = ("import sys; sys.modules['rosbags'] = None\n"
            "from realissim.clients.ros2.main import main\n"
            "sys.exit(main(['--connect', 'tcp/127.0.0.1:1']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "pip install 'realissim[ros2]'" in p.stderr


def test_bridge_imports_the_protocol_not_the_daemon():
    code = ("import sys, realissim.clients.ros2.main, realissim.clients.ros2.bridge\n"
            "print([m for m in sys.modules if m.startswith('realissim.twind')\n"
            "       or m in ('mujoco', 'warp', 'torch')])")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"


# ---------------------------------------------------------------- a real twind and bridge
class Raw:
    """Every sample on a key: (key, payload, attachment)."""

    def __init__(self, session, key: str):
        self.items: list[tuple[str, bytes, bytes | None]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._cb)

    def _cb(self, s) -> None:
        att = s.attachment.to_bytes() if s.attachment is not None else None
        with self.lock:
            self.items.append((str(s.key_expr), s.payload.to_bytes(), att))

    def wait(self, n: int, timeout: float = 30.0) -> list[tuple[str, bytes, bytes | None]]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if len(self.items) >= n:
                    return list(self.items)
            time.sleep(0.02)
        raise AssertionError(f"{len(self.items)} of {n} samples on {self.sub.key_expr}")


def _tokens(session) -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**",
                                                                       timeout=2.0) if r.ok)


def _wait_tokens(session, n: int, proc, log_path: str, timeout: float = 60.0) -> list[str]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"bridge exited {proc.returncode}:\n{open(log_path).read()}")
        toks = _tokens(session)
        if len(toks) >= n:
            return toks
        time.sleep(0.2)
    raise AssertionError(f"bridge tokens did not appear:\n{open(log_path).read()}")


@pytest.fixture(scope="module")
def twin_and_bridge(tmp_path_factory):
    d = Daemon("--mode", "offline")
    s = d.client()
    log_path = str(tmp_path_factory.mktemp("ros2") / "bridge.log")
    log = open(log_path, "w")
    proc = None
    try:
        d.wait_ready(s)
        proc = subprocess.Popen(
            [sys.executable, "-m", "realissim.clients.ros2.main", "--connect", d.endpoint,
             "--twin", d.twin, "--images", "camera/rostest", "--images", "render/top", "-v"],
            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        tokens = _wait_tokens(s, 6, proc, log_path)  # the node and 5 publishers
        yield d, s, proc, tokens, log_path
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        s.close()
        d.stop()


def _key(topic: str, ros_type: str) -> str:
    return topic_key(0, topic, ros_type, cdr.type_hash(ros_type))


def test_bridge_announces_a_node_and_its_publishers(twin_and_bridge):
    _, _, _, tokens, _ = twin_and_bridge
    parsed = [parse_token(t) for t in tokens]
    assert len({t.zid for t in parsed}) == 1  # one session, one ROS node
    nodes = [t for t in parsed if t.kind == "NN"]
    assert [(t.namespace, t.node, t.enclave) for t in nodes] == [("/", "realissim", "/")]
    pubs = {t.topic: t for t in parsed if t.kind == "MP"}
    want = {"/joint_states": "sensor_msgs/msg/JointState", "/tf": "tf2_msgs/msg/TFMessage",
            "/camera/rostest/image_raw": "sensor_msgs/msg/Image",
            "/camera/rostest/camera_info": "sensor_msgs/msg/CameraInfo",
            "/render/top/image_raw": "sensor_msgs/msg/Image"}
    assert set(pubs) == set(want)
    for topic, ros_type in want.items():
        t = pubs[topic]
        assert (t.dds_type, t.type_hash) == (dds_type_name(ros_type), JAZZY_HASHES[ros_type])
        assert t.node == "realissim" and t.node_id == nodes[0].node_id
    assert pubs["/tf"].qos == TF_QOS and pubs["/render/top/image_raw"].qos == SENSOR_QOS
    assert len({t.entity_id for t in pubs.values()}) == len(pubs)


def test_joint_states_and_tf_are_the_twins_state(twin_and_bridge):
    d, s, _, tokens, _ = twin_and_bridge
    states: dict[tuple[int, int], State] = {}
    lock = threading.Lock()

    def on_state(sample):
        st = State.decode(sample.payload.to_bytes())
        t = cdr.stamp(st.wall_time)
        with lock:
            states[(t.sec, t.nanosec)] = st

    def joint_state_matches(payload: bytes) -> bool:
        m = cdr.deserialize(payload, cdr.JOINT_STATE)
        assert m.name == [f"panda_joint{i}" for i in range(1, 8)]
        with lock:
            st = states.get((m.header.stamp.sec, m.header.stamp.nanosec))
        if st is None:
            return False  # a state this test missed (state is sent with congestion DROP)
        np.testing.assert_array_equal(m.position, st.q)
        np.testing.assert_array_equal(m.velocity, st.qd)
        return True

    def tf_matches(payload: bytes) -> bool:
        m = cdr.deserialize(payload, cdr.TF_MESSAGE)
        with lock:
            st = states.get((m.transforms[0].header.stamp.sec,
                             m.transforms[0].header.stamp.nanosec))
        if st is None:
            return False
        frames = {t.child_frame_id: t for t in m.transforms}
        assert set(frames) - {"rostest"} == set(st.bodies.names) | {"ee"}
        assert all(t.header.frame_id == "world" for t in m.transforms)
        for i, name in enumerate(st.bodies.names):
            tr, rot = frames[name].transform.translation, frames[name].transform.rotation
            np.testing.assert_array_equal([tr.x, tr.y, tr.z], st.bodies.pos[i])
            np.testing.assert_array_equal([rot.w, rot.x, rot.y, rot.z], st.bodies.quat[i])
        ee = frames["ee"].transform.translation
        np.testing.assert_array_equal([ee.x, ee.y, ee.z], st.ee_pos)
        return True

    sub = s.declare_subscriber(d.keys.state, on_state)
    js = Raw(s, _key("/joint_states", cdr.JOINT_STATE))
    tf = Raw(s, _key("/tf", cdr.TF_MESSAGE))
    try:
        end = time.monotonic() + 60
        while True:
            js_items, tf_items = js.wait(1), tf.wait(1)
            js_ok = sum(joint_state_matches(p) for _, p, _ in js_items)
            tf_ok = sum(tf_matches(p) for _, p, _ in tf_items)
            if (js_ok >= 10 and tf_ok >= 10) or time.monotonic() > end:
                break
            time.sleep(0.2)
    finally:
        for x in (sub, js.sub, tf.sub):
            x.undeclare()
    assert js_ok >= 10 and tf_ok >= 10, (js_ok, tf_ok, len(js_items), len(states))
    # the attachment rmw_zenoh subscribers require: numbered samples of one publisher gid
    by_topic = {parse_token(t).topic: t for t in tokens if "/MP/" in t}
    for items, topic in ((js_items, "/joint_states"), (tf_items, "/tf")):
        atts = [decode_attachment(a) for _, _, a in items]
        seqs = [a[0] for a in atts]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs) and seqs[0] >= 1
        assert {a[2] for a in atts} == {gid_of(by_topic[topic])}
        assert all(abs(a[1] / 1e9 - time.time()) < 60 for a in atts)


def test_camera_frames_become_images(twin_and_bridge):
    d, s, _, _, _ = twin_and_bridge
    img = Raw(s, _key("/camera/rostest/image_raw", cdr.IMAGE))
    rgb = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    try:
        frame = CameraFrame.from_image(rgb, 7, 1_765_000_000.5)
        s.put(d.keys.camera_rgb("rostest"), frame.encode())
        (_, payload, att), = img.wait(1)
    finally:
        img.sub.undeclare()
    m = cdr.deserialize(payload, cdr.IMAGE)
    assert (m.height, m.width, m.encoding, m.step, m.is_bigendian) == (4, 6, "rgb8", 18, 0)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1_765_000_000, 500_000_000)
    assert m.header.frame_id == "rostest"
    np.testing.assert_array_equal(np.asarray(m.data).reshape(4, 6, 3), rgb)
    first_seq = decode_attachment(att)[0]
    # a JPEG frame (real cameras may send them) arrives decoded, as rgb8
    import cv2

    ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(np.tile(rgb, (4, 4, 1))[:, :, ::-1]))
    assert ok
    jframe = CameraFrame(8, 1_765_000_001.0, 24, 16, jpg.tobytes(), "jpeg")
    img = Raw(s, _key("/camera/rostest/image_raw", cdr.IMAGE))
    try:
        s.put(d.keys.camera_rgb("rostest"), jframe.encode())
        (_, payload, att), = img.wait(1)
    finally:
        img.sub.undeclare()
    m = cdr.deserialize(payload, cdr.IMAGE)
    assert (m.height, m.width, m.encoding, m.step) == (16, 24, "rgb8", 72)
    np.testing.assert_array_equal(np.asarray(m.data).reshape(16, 24, 3), jframe.image())
    assert decode_attachment(att)[0] == first_seq + 1


def test_camera_info_goes_with_images_and_places_the_camera_in_tf(twin_and_bridge):
    d, s, _, _, _ = twin_and_bridge
    K = np.array([[60.0, 0, 3.5], [0, 61.0, 2.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.array([0.2, -0.9, 0.3, 0.1]))
    T[:3, 3] = [1.2, -0.3, 0.7]
    s.put(d.keys.camera_info("rostest"), CameraInfo(8, 6, K, T).encode())
    info = Raw(s, _key("/camera/rostest/camera_info", cdr.CAMERA_INFO))
    tf = Raw(s, _key("/tf", cdr.TF_MESSAGE))
    frame = CameraFrame.from_image(np.full((6, 8, 3), 9, np.uint8), 9, 1_765_000_002.25)
    try:
        end = time.monotonic() + 30
        while not info.items and time.monotonic() < end:  # until the info has arrived
            s.put(d.keys.camera_rgb("rostest"), frame.encode())
            time.sleep(0.2)
        (_, payload, _), *_ = info.wait(1)

        def placed(items) -> bool:
            return any("rostest" in {t.child_frame_id for t in
                                     cdr.deserialize(p, cdr.TF_MESSAGE).transforms}
                       for _, p, _ in items)

        while not placed(tf.items) and time.monotonic() < end:
            time.sleep(0.1)
        tf_items = tf.wait(1)
    finally:
        info.sub.undeclare()
        tf.sub.undeclare()
    m = cdr.deserialize(payload, cdr.CAMERA_INFO)
    assert (m.width, m.height, m.header.frame_id, m.distortion_model) == (8, 6, "rostest",
                                                                         "plumb_bob")
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1_765_000_002, 250_000_000)
    np.testing.assert_array_equal(np.asarray(m.k).reshape(3, 3), K)
    np.testing.assert_array_equal(np.asarray(m.p).reshape(3, 4)[:, :3], K)
    assert placed(tf_items)
    cam = next(t for _, p, _ in tf_items for t in cdr.deserialize(p, cdr.TF_MESSAGE).transforms
               if t.child_frame_id == "rostest")
    tr, q = cam.transform.translation, cam.transform.rotation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(np.array([q.w, q.x, q.y, q.z])), T[:3, :3],
                               atol=1e-9)
    assert cam.header.frame_id == "world"


def test_bridge_survives_malformed_input(twin_and_bridge):
    d, s, proc, _, log_path = twin_and_bridge
    garbage = [b"", b"\xc1", b"\x93\x01\x02\x03", b"\x81\xa1v\x07"]
    for g in garbage:
        s.put(d.keys.state, g)
        s.put(d.keys.camera_rgb("rostest"), g)
    bad_stamp = CameraFrame.from_image(np.zeros((2, 2, 3), np.uint8), 1, -5.0).encode()
    s.put(d.keys.camera_rgb("rostest"), bad_stamp)
    js = Raw(s, _key("/joint_states", cdr.JOINT_STATE))
    try:
        js.wait(5)  # states still bridged after the garbage
    finally:
        js.sub.undeclare()
    assert proc.poll() is None
    time.sleep(0.3)
    text = open(log_path).read()
    assert f"rejected {d.keys.state}:" in text
    assert f"rejected {d.keys.camera_rgb('rostest')}:" in text
    # rate-limited: far fewer lines than rejections
    assert text.count("rejected ") <= 4


def test_sigint_undeclares_everything(twin_and_bridge):
    _, s, proc, _, log_path = twin_and_bridge
    proc.send_signal(signal.SIGINT)
    assert proc.wait(20) == 0, open(log_path).read()
    end = time.monotonic() + 10
    while _tokens(s) and time.monotonic() < end:
        time.sleep(0.2)
    assert _tokens(s) == []
    text = open(log_path).read()
    assert "states bridged" in text and "inputs rejected" in text
