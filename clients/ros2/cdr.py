"""ROS 2 messages made from the twin's messages, CDR-encoded by rosbags' Jazzy typestore."""

from __future__ import annotations

import math

import numpy as np
from rosbags.typesys import Stores, get_typestore

from realissim.protocol.limits import DOF
from realissim.protocol.messages import CameraFrame, CameraInfo, State
from realissim.protocol.poses import matrix_to_quat

JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
JOINT_NAMES = [f"panda_joint{i}" for i in range(1, DOF + 1)]
EE_FRAME = "ee"

_STORE = get_typestore(Stores.ROS2_JAZZY)
_T = _STORE.types
Time = _T["builtin_interfaces/msg/Time"]
Header = _T["std_msgs/msg/Header"]
JointState = _T[JOINT_STATE]
TFMessage = _T[TF_MESSAGE]
TransformStamped = _T["geometry_msgs/msg/TransformStamped"]
Transform = _T["geometry_msgs/msg/Transform"]
Vector3 = _T["geometry_msgs/msg/Vector3"]
Quaternion = _T["geometry_msgs/msg/Quaternion"]
Image = _T[IMAGE]
RosCameraInfo = _T[CAMERA_INFO]
RegionOfInterest = _T["sensor_msgs/msg/RegionOfInterest"]
_EMPTY = np.zeros(0, np.float64)


def type_hash(ros_type: str) -> str:
    """The REP-2011 RIHS01 hash of ``ros_type`` in ROS 2 Jazzy."""
    return _STORE.hash_rihs01(ros_type)


def serialize(msg, ros_type: str) -> bytes:
    """``msg`` as little-endian CDR with its 4-byte encapsulation header, as rmw_zenoh sends it."""
    return bytes(_STORE.serialize_cdr(msg, ros_type))


def deserialize(data: bytes, ros_type: str):
    """A CDR payload back to a rosbags message (for tests and tools)."""
    return _STORE.deserialize_cdr(data, ros_type)


def stamp(t: float) -> Time:
    """Unix seconds as builtin_interfaces/Time (nanoseconds rounded, carried into seconds)."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"stamp {t} is not a finite time after 1970")
    sec = math.floor(t)
    nsec = round((t - sec) * 1e9)  # t - sec is exact; t * 1e9 would lose ~100 ns at 2026's epoch
    if nsec == 1_000_000_000:
        sec, nsec = sec + 1, 0
    return Time(sec=int(sec), nanosec=int(nsec))


def joint_state(state: State) -> bytes:
    """sensor_msgs/JointState of the twin's q and qd, stamped with the state's wall time."""
    msg = JointState(header=Header(stamp=stamp(state.wall_time), frame_id=""),
                     name=JOINT_NAMES, position=np.asarray(state.q, np.float64),
                     velocity=np.asarray(state.qd, np.float64), effort=_EMPTY)
    return serialize(msg, JOINT_STATE)


def _transform(t: Time, parent: str, child: str, pos: np.ndarray, quat_wxyz: np.ndarray):
    w, x, y, z = (float(v) for v in quat_wxyz)
    return TransformStamped(
        header=Header(stamp=t, frame_id=parent), child_frame_id=child,
        transform=Transform(translation=Vector3(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                            rotation=Quaternion(x=x, y=y, z=z, w=w)))


def tf_message(state: State, world: str = "world", prefix: str = "",
               cameras: dict[str, np.ndarray] | None = None) -> bytes:
    """tf2_msgs/TFMessage: world -> each body's origin frame, world -> the pusher tip and
    world -> each camera of ``cameras`` (name -> camera-to-world 4x4, OpenCV axes)."""
    t = stamp(state.wall_time)
    b = state.bodies
    tfs = [_transform(t, world, prefix + name, b.pos[i], b.quat[i])
           for i, name in enumerate(b.names)]
    tfs.append(_transform(t, world, prefix + EE_FRAME, state.ee_pos, np.array([1.0, 0, 0, 0])))
    for name, T in (cameras or {}).items():
        tfs.append(_transform(t, world, prefix + name, T[:3, 3], matrix_to_quat(T[:3, :3])))
    return serialize(TFMessage(transforms=tfs), TF_MESSAGE)


def image(frame: CameraFrame, frame_id: str) -> bytes:
    """sensor_msgs/Image (rgb8) of a camera frame or render; JPEG frames are decoded first."""
    rgb = frame.image() if frame.encoding != "rgb8" else None
    data = np.frombuffer(frame.data if rgb is None else rgb.tobytes(), np.uint8)
    msg = Image(header=Header(stamp=stamp(frame.stamp), frame_id=frame_id), height=frame.height,
                width=frame.width, encoding="rgb8", is_bigendian=0, step=frame.width * 3, data=data)
    return serialize(msg, IMAGE)


def camera_info(info: CameraInfo, t: float, frame_id: str) -> bytes:
    """sensor_msgs/CameraInfo of a pinhole camera (no distortion: the protocol carries none),
    stamped ``t`` so image pipelines pair it with the image of the same stamp."""
    K = np.asarray(info.K, np.float64)
    P = np.hstack([K, np.zeros((3, 1))])
    msg = RosCameraInfo(
        header=Header(stamp=stamp(t), frame_id=frame_id), height=info.height, width=info.width,
        distortion_model="plumb_bob", d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(),
        p=P.ravel(), binning_x=0, binning_y=0,
        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    return serialize(msg, CAMERA_INFO)
