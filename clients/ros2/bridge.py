"""The bridge: the twin's ``state`` (and chosen camera frames) re-published as ROS 2 topics
in rmw_zenoh's key layout on the same Zenoh session, announced by liveliness tokens."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from realissim.protocol.keys import Keys
from realissim.protocol.messages import CameraFrame, CameraInfo, ProtocolError, State

from . import cdr
from .config import BridgeConfig, ImageSource
from .rmw_zenoh import (
    BEST_EFFORT,
    DEFAULT_QOS,
    SENSOR_QOS,
    TF_QOS,
    Node,
    Qos,
    encode_attachment,
    gid_of,
    resolve_topic,
    topic_key,
)

log = logging.getLogger("realissim.ros2")
LOG_EVERY_S = 5.0  # at most one rejection line per source in this time


class Rejections:
    """Counts rejected inputs per source and logs them, one line per source per LOG_EVERY_S."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self._last_log: dict[str, tuple[float, int]] = {}
        self._lock = threading.Lock()

    def add(self, source: str, reason: str) -> None:
        with self._lock:
            n = self.counts[source] = self.counts.get(source, 0) + 1
            last_t, last_n = self._last_log.get(source, (-LOG_EVERY_S, 0))
            now = time.monotonic()
            if now - last_t < LOG_EVERY_S:
                return
            self._last_log[source] = (now, n)
        more = f" ({n - last_n - 1} more since the last line)" if n - last_n > 1 else ""
        log.warning("rejected %s: %s%s", source, reason, more)

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())


@dataclass
class RosPublisher:
    """One ROS topic: a Zenoh publisher on its rmw_zenoh key and its liveliness token."""

    topic: str
    ros_type: str
    key: str
    token_key: str
    publisher: zenoh.Publisher
    token: zenoh.LivelinessToken
    gid: bytes
    seq: int = 0
    sent: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def put(self, payload: bytes) -> None:
        """Publish one CDR payload with the attachment rmw_zenoh subscribers require."""
        with self.lock:
            self.seq += 1  # rmw_zenoh numbers a publisher's samples from 1
            att = encode_attachment(self.seq, time.time_ns(), self.gid)
            self.publisher.put(payload, attachment=att)
            self.sent += 1

    def undeclare(self) -> None:
        self.token.undeclare()
        self.publisher.undeclare()


class Bridge:
    """Declares the ROS node, its publishers and the twin subscriptions; ``close`` undoes it."""

    def __init__(self, session: zenoh.Session, keys: Keys, config: BridgeConfig):
        self.config = config
        self.keys = keys
        self.rejections = Rejections()
        self.states = 0
        self._session = session
        self._next_entity = 1
        self._closed = False
        self.node = Node(config.domain, str(session.info.zid()), 0, config.namespace, config.node)
        self.node_token = session.liveliness().declare_token(self.node.token())
        self.publishers: list[RosPublisher] = []
        self.subscribers: list[zenoh.Subscriber] = []
        self._infos: dict[str, CameraInfo] = {}  # newest camera/<name>/info per camera
        self._infos_lock = threading.Lock()
        try:
            self.joint_states = self._publisher(config.joint_states_topic, cdr.JOINT_STATE,
                                                DEFAULT_QOS)
            self.tf = self._publisher(config.tf_topic, cdr.TF_MESSAGE, TF_QOS)
            self._subscribe(keys.state, self._on_state)
            for src in config.images:
                pub = self._publisher(src.topic, cdr.IMAGE, SENSOR_QOS)
                info_pub = None
                if src.has_info:
                    info_pub = self._publisher(src.info_topic, cdr.CAMERA_INFO, SENSOR_QOS)
                    self._subscribe(src.info_key(keys), self._on_info(src.name))
                self._subscribe(src.key(keys), self._on_frame(src, pub, info_pub))
        except Exception:
            self.close()
            raise

    def _publisher(self, name: str, ros_type: str, qos: Qos) -> RosPublisher:
        topic = resolve_topic(self.config.namespace, name)
        thash = cdr.type_hash(ros_type)
        key = topic_key(self.config.domain, topic, ros_type, thash)
        token_key = self.node.publisher_token(self._next_entity, topic, ros_type, thash, qos)
        self._next_entity += 1
        reliability = (zenoh.Reliability.BEST_EFFORT if qos.reliability == BEST_EFFORT
                       else zenoh.Reliability.RELIABLE)
        # rmw_zenoh drops rather than blocks for keep-last history; so does the bridge
        pub = self._session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                              reliability=reliability)
        token = self._session.liveliness().declare_token(token_key)
        rp = RosPublisher(topic, ros_type, key, token_key, pub, token, gid_of(token_key))
        self.publishers.append(rp)
        log.info("publishing %s [%s] on %s", topic, ros_type, key)
        return rp

    def _subscribe(self, key: str, handler: Callable[[bytes], None]) -> None:
        def cb(sample: zenoh.Sample) -> None:
            try:
                handler(sample.payload.to_bytes())
            except ProtocolError as e:
                self.rejections.add(key, str(e))
            except Exception as e:  # noqa: BLE001 - a message no check foresaw must not stop the bridge
                self.rejections.add(key, f"{type(e).__name__}: {e}")

        self.subscribers.append(self._session.declare_subscriber(key, cb))

    def _on_state(self, payload: bytes) -> None:
        state = State.decode(payload)
        with self._infos_lock:
            cameras = {name: info.T_world_cam for name, info in self._infos.items()}
        js = cdr.joint_state(state)
        tf = cdr.tf_message(state, self.config.world_frame, self.config.frame_prefix, cameras)
        self.joint_states.put(js)
        self.tf.put(tf)
        self.states += 1

    def _on_info(self, name: str) -> Callable[[bytes], None]:
        def handle(payload: bytes) -> None:
            info = CameraInfo.decode(payload)
            with self._infos_lock:
                self._infos[name] = info

        return handle

    def _on_frame(self, src: ImageSource, pub: RosPublisher,
                  info_pub: RosPublisher | None) -> Callable[[bytes], None]:
        frame_id = self.config.frame_prefix + src.name

        def handle(payload: bytes) -> None:
            frame = CameraFrame.decode(payload)
            pub.put(cdr.image(frame, frame_id))
            with self._infos_lock:
                info = self._infos.get(src.name)
            # camera_info goes with each image, same stamp, as ROS image pipelines pair them
            if info_pub is not None and info is not None:
                if (info.width, info.height) != (frame.width, frame.height):
                    raise ValueError(f"frame is {frame.width}x{frame.height} but camera info "
                                     f"says {info.width}x{info.height}")
                info_pub.put(cdr.camera_info(info, frame.stamp, frame_id))

        return handle

    def close(self) -> None:
        """Undeclare subscribers, publishers and tokens (the ROS graph sees the node leave)."""
        if self._closed:
            return
        self._closed = True
        for s in self.subscribers:
            s.undeclare()
        for p in self.publishers:
            p.undeclare()
        self.node_token.undeclare()
