"""Key expressions of the twin's Zenoh key space, all under ``rs/<twin>/``."""

from __future__ import annotations

import re
from dataclasses import dataclass

SCHEMA_VERSION = 1
PREFIX = "rs"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a legal single key chunk, else raise ValueError."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must match [A-Za-z0-9_-]+ (one key chunk)")
    return name


@dataclass(frozen=True)
class Keys:
    """All key expressions of one twin; ``Keys("lab1").state == "rs/lab1/state"``."""

    twin: str = "twin"

    def __post_init__(self) -> None:
        check_name(self.twin, "twin name")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.twin}"

    # twin -> clients
    @property
    def state(self) -> str:
        return f"{self.root}/state"

    @property
    def robot_q(self) -> str:
        return f"{self.root}/robot/q"

    @property
    def sync(self) -> str:
        return f"{self.root}/sync"

    def render(self, cam: str) -> str:
        return f"{self.root}/render/{check_name(cam, 'camera')}"

    @property
    def render_all(self) -> str:
        return f"{self.root}/render/*"

    def view(self, cam: str) -> str:
        """The twin's image of real camera ``cam``'s view, for dashboards (low rate)."""
        return f"{self.root}/view/{check_name(cam, 'camera')}"

    @property
    def view_all(self) -> str:
        return f"{self.root}/view/*"

    # clients -> twin
    @property
    def cmd_trajectory(self) -> str:
        return f"{self.root}/cmd/trajectory"

    def camera_rgb(self, name: str) -> str:
        return f"{self.root}/camera/{check_name(name, 'camera')}/rgb"

    def camera_info(self, name: str) -> str:
        return f"{self.root}/camera/{check_name(name, 'camera')}/info"

    @property
    def camera_rgb_all(self) -> str:
        return f"{self.root}/camera/*/rgb"

    @property
    def camera_info_all(self) -> str:
        return f"{self.root}/camera/*/info"

    @property
    def robot_measured(self) -> str:
        return f"{self.root}/robot/measured"

    @property
    def events(self) -> str:
        return f"{self.root}/events"

    # ground truth of the stand-in world; the twin never subscribes to it
    @property
    def lab_truth(self) -> str:
        return f"{self.root}/lab/truth"

    # the lab's robot, driven by the follower's `lab` backend
    @property
    def lab_robot_cmd(self) -> str:
        return f"{self.root}/lab/robot/cmd"

    @property
    def lab_robot_state(self) -> str:
        return f"{self.root}/lab/robot/state"

    @property
    def lab_reset(self) -> str:
        # the lab's block teleport (episode resets); a queryable of the lab, not of the twin
        return f"{self.root}/lab/ctl/reset"

    # queryables served by twind
    @property
    def scene(self) -> str:
        return f"{self.root}/scene"

    @property
    def info(self) -> str:
        return f"{self.root}/info"

    @property
    def ctl_reset(self) -> str:
        return f"{self.root}/ctl/reset"

    @property
    def ctl_mode(self) -> str:
        return f"{self.root}/ctl/mode"

    @property
    def ctl_record(self) -> str:
        return f"{self.root}/ctl/record"

    # liveliness tokens: rs/<twin>/alive/<role>/<id>
    def alive(self, role: str, ident: str = "0") -> str:
        return f"{self.root}/alive/{check_name(role, 'role')}/{check_name(ident, 'id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def camera_from_key(self, key: str) -> str | None:
        """Camera name in ``rs/<twin>/camera/<name>/rgb|info``, or None."""
        parts = str(key).split("/")
        if len(parts) == 5 and parts[:3] == [PREFIX, self.twin, "camera"]:
            return parts[3]
        return None
