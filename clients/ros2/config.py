"""What the bridge publishes and under which ROS names (no ROS libraries needed)."""

from __future__ import annotations

from dataclasses import dataclass

from realissim.protocol.keys import Keys, check_name

from .rmw_zenoh import check_node_name, resolve_topic

IMAGE_SOURCES = ("render", "camera")


@dataclass(frozen=True)
class ImageSource:
    """A twin image stream: ``render/<cam>`` (virtual render) or ``camera/<name>`` (real frames)."""

    kind: str
    name: str

    @classmethod
    def parse(cls, text: str) -> ImageSource:
        kind, _, name = text.strip().partition("/")
        if kind not in IMAGE_SOURCES or not name:
            raise ValueError(f"image source {text!r} must be render/<cam> or camera/<name>")
        return cls(kind, check_name(name, "camera"))

    def key(self, keys: Keys) -> str:
        return keys.render(self.name) if self.kind == "render" else keys.camera_rgb(self.name)

    @property
    def topic(self) -> str:
        """Topic name relative to the node's namespace."""
        return f"{self.kind}/{self.name}/image_raw"

    @property
    def has_info(self) -> bool:
        """Real cameras publish ``camera/<name>/info``; twind's renders have none."""
        return self.kind == "camera"

    def info_key(self, keys: Keys) -> str:
        return keys.camera_info(self.name)

    @property
    def info_topic(self) -> str:
        return f"{self.kind}/{self.name}/camera_info"


@dataclass(frozen=True)
class BridgeConfig:
    """What the bridge publishes and under which ROS names."""

    domain: int = 0
    namespace: str = "/"
    node: str = "realissim"
    images: tuple[ImageSource, ...] = ()
    world_frame: str = "world"
    frame_prefix: str = ""
    joint_states_topic: str = "joint_states"
    tf_topic: str = "/tf"

    def __post_init__(self) -> None:
        if not 0 <= int(self.domain) <= 232:
            raise ValueError(f"ROS domain id {self.domain} must be in 0..232")
        check_node_name(self.node)
        names = [self.joint_states_topic, self.tf_topic]
        names += [t for i in self.images for t in (i.topic, i.info_topic)]
        for name in names:
            resolve_topic(self.namespace, name)
        if not self.world_frame:
            raise ValueError("the world frame name must not be empty")
