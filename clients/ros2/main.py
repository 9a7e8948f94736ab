"""realissim-ros2: the twin as ROS 2 topics for rmw_zenoh (ROS 2 Jazzy).

    realissim-ros2                                   # /joint_states and /tf of the local twin
    realissim-ros2 --images render/wrist,camera/front

Subscribes the twin's ``state`` (and the named ``render/<cam>`` / ``camera/<name>/rgb``
streams) and publishes sensor_msgs/JointState, tf2_msgs/TFMessage and sensor_msgs/Image
in CDR on the same Zenoh session, in rmw_zenoh_cpp's key layout with its liveliness
tokens, so ``ros2 topic echo /joint_states`` on a ROS 2 Jazzy machine using rmw_zenoh
sees them once the two Zenoh networks meet (see README, "ROS 2"). Ctrl-C or SIGTERM
undeclares everything and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from realissim.protocol.cli import add_common, entry
from realissim.protocol.keys import Keys
from realissim.protocol.session import add_session_args, session_from_args

from .config import BridgeConfig, ImageSource
from .rmw_zenoh import RmwZenohError

log = logging.getLogger("realissim.ros2")
EXIT_OK, EXIT_USAGE = 0, 2


def build_parser() -> argparse.ArgumentParser:
    """The command line of realissim-ros2."""
    d = BridgeConfig()
    p = argparse.ArgumentParser(prog="realissim-ros2", description=__doc__.split("\n")[0])
    p.add_argument("--domain", type=int, default=None,
                   help="ROS domain id (default $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--namespace", default=d.namespace, help="ROS namespace of the node and "
                   "its relative topics (default %(default)s)")
    p.add_argument("--node-name", default=d.node, help="ROS node name (default %(default)s)")
    p.add_argument("--images", action="append", default=[], metavar="SRC[,SRC...]",
                   help="image streams to publish as <kind>/<name>/image_raw: render/<cam> "
                   "(virtual renders) or camera/<name> (real frames); repeatable")
    p.add_argument("--world-frame", default=d.world_frame,
                   help="TF parent frame of the bodies and the tip (default %(default)s)")
    p.add_argument("--frame-prefix", default=d.frame_prefix,
                   help="prefix of the bodies', tip's and cameras' frame ids (default none)")
    p.add_argument("--joint-states-topic", default=d.joint_states_topic,
                   help="(default %(default)s, relative to the namespace)")
    p.add_argument("--tf-topic", default=d.tf_topic, help="(default %(default)s)")
    p.add_argument("-v", "--verbose", action="store_true", help="log every declared topic")
    add_session_args(p)
    return add_common(p)


def domain_from(value: int | None) -> int:
    """The ROS domain id: the option, else $ROS_DOMAIN_ID, else 0."""
    if value is not None:
        return value
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not env:
        return 0
    if not env.isdigit():
        raise ValueError(f"ROS_DOMAIN_ID={env!r} is not a domain id (0..232)")
    return int(env)


def config_from_args(args: argparse.Namespace) -> BridgeConfig:
    """BridgeConfig from the command line (ValueError names the bad option)."""
    images = tuple(dict.fromkeys(ImageSource.parse(s) for arg in args.images
                                 for s in arg.split(",") if s))
    return BridgeConfig(domain=domain_from(args.domain), namespace=args.namespace,
                        node=args.node_name, images=images, world_frame=args.world_frame,
                        frame_prefix=args.frame_prefix,
                        joint_states_topic=args.joint_states_topic, tf_topic=args.tf_topic)


@entry
def main(argv: list[str] | None = None) -> int:
    """Entry point of ``realissim-ros2``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
        keys = Keys(args.twin)
    except (ValueError, RmwZenohError) as e:
        print(f"realissim-ros2: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        from .bridge import Bridge
    except ImportError as e:  # rosbags is the optional extra [ros2]
        print(f"realissim-ros2: {e}; install it with pip install 'realissim[ros2]'",
              file=sys.stderr)
        return EXIT_USAGE
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = session_from_args(args)
    try:
        bridge = Bridge(session, keys, config)
        topics = ", ".join(p.topic for p in bridge.publishers)
        print(f"realissim-ros2: node {config.namespace.rstrip('/')}/{config.node} on domain "
              f"{config.domain} publishes {topics}", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        finally:
            bridge.close()
        sent = ", ".join(f"{p.topic} {p.sent}" for p in bridge.publishers)
        print(f"realissim-ros2: {bridge.states} states bridged ({sent}); "
              f"{bridge.rejections.total()} inputs rejected", flush=True)
    finally:
        session.close()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
