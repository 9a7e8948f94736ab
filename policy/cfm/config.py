"""The policy's configuration: chunk shape, representation, network size and training knobs."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from realissim.protocol.limits import DOF

REPRESENTATIONS = ("state", "static", "wrist", "real")
VIRTUAL_PROGRESS = ("elapsed", "remaining")
IMAGE_REPRS = ("static", "wrist", "real")
# the camera an image representation sees unless told otherwise (pusht.yaml's names)
DEFAULT_CAMERA = {"static": "top", "wrist": "wrist", "real": "front"}
# fields that fix the checkpoint's tensor shapes or meaning: a resume or load must match them
SHAPE_FIELDS = ("repr", "chunk", "horizon", "obs_dim", "channels", "cond_dim", "body",
                "rotation", "camera", "image_size", "vision_width", "vision_dim")
# how the state representation writes the object's orientation (see dataset.observation)
ROTATIONS = ("quat", "matrix6")
ROTATION_DIM = {"quat": 4, "matrix6": 6}


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that defines a policy; saved in every checkpoint."""

    repr: str = "state"
    body: str = "tblock"  # the object the state representation observes
    # "quat" (w >= 0: jumps where the yaw wraps through 180 deg) or "matrix6" (the rotation
    # matrix's first two columns: continuous everywhere, as Zhou et al. 2019 recommend)
    rotation: str = "quat"
    chunk: int = 32  # waypoints per chunk (m)
    horizon: float = 1.0  # seconds the chunk spans (H)
    channels: tuple[int, ...] = (64, 128)  # U-Net widths, one per level
    cond_dim: int = 128  # width of the observation + time embedding
    lr: float = 1e-3
    # cosine decay of the learning rate from ``lr`` to 0 at this step, held at 0 after (0: a
    # constant rate, as every run before the eighteenth session)
    lr_decay_steps: int = 0
    weight_decay: float = 1e-6
    batch: int = 128
    ema_decay: float = 0.995
    flow_steps: int = 10  # Euler steps at inference
    seed: int = 0
    # image representations only (ignored by ``state``)
    camera: str = ""  # "" = DEFAULT_CAMERA[repr]
    image_size: tuple[int, int] = (96, 96)  # (height, width) the encoder sees
    vision_width: int = 64  # ResNet-18's first width (64 = torchvision's)
    vision_dim: int = 64  # the image feature the denoiser is conditioned on
    aug_shift: int = 4  # random-shift augmentation in pixels at training (0: none)
    # every demo gets this fraction of its length appended as a hold at its last state (the
    # goal), so that progress 0.9 falls where the block is at the goal, not a second before
    goal_hold: float = 0.0
    # progress labels of virtual demos (mixed with real ones): "elapsed", from 0 at their start
    # as every demo; "remaining", against the real demos' median length (a mined state near
    # the goal starts near 1). Measured no better so far (bench/RESULTS.md, fourteenth session)
    virtual_progress: str = "elapsed"

    def __post_init__(self) -> None:
        if self.repr not in REPRESENTATIONS:
            raise ValueError(f"repr {self.repr!r} is not one of {REPRESENTATIONS}")
        if self.repr in IMAGE_REPRS:
            if not self.camera:
                object.__setattr__(self, "camera", DEFAULT_CAMERA[self.repr])
        elif self.camera:
            raise ValueError(f"repr 'state' sees no camera (got camera {self.camera!r})")
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if len(self.image_size) != 2 or min(self.image_size) < 16 or max(self.image_size) > 512:
            raise ValueError(f"image_size {self.image_size} must be (height, width), 16..512 px")
        if self.vision_width < 16 or self.vision_width % 16 or self.vision_dim < 1:
            raise ValueError(f"vision_width {self.vision_width} must be a multiple of 16 "
                             f"(GroupNorm of channels // 16 groups), vision_dim >= 1")
        if not 0 <= self.aug_shift < min(self.image_size) // 2:
            raise ValueError(f"aug_shift {self.aug_shift} px must lie in [0, "
                             f"{min(self.image_size) // 2})")
        if self.chunk < 4 or self.chunk % (2 ** (len(self.channels) - 1)):
            raise ValueError(f"chunk {self.chunk} must be >= 4 and divisible by "
                             f"{2 ** (len(self.channels) - 1)} (one halving per U-Net level)")
        if not 0 < self.horizon <= 60:
            raise ValueError(f"horizon {self.horizon} s must lie in (0, 60]")
        if not self.channels or min(self.channels) < 8 or any(c % 8 for c in self.channels):
            raise ValueError(f"channels {self.channels} must be multiples of 8 (GroupNorm)")
        if not 0.0 <= self.goal_hold <= 1.0:
            raise ValueError(f"goal_hold {self.goal_hold} must lie in [0, 1] (a fraction of "
                             "each demo's length)")
        if self.virtual_progress not in VIRTUAL_PROGRESS:
            raise ValueError(f"virtual_progress {self.virtual_progress!r} is not one of "
                             f"{VIRTUAL_PROGRESS}")
        if self.rotation not in ROTATIONS:
            raise ValueError(f"rotation {self.rotation!r} is not one of {ROTATIONS}")
        if self.lr_decay_steps < 0:
            raise ValueError(f"lr_decay_steps {self.lr_decay_steps} must be >= 0 (0: constant)")
        if self.flow_steps < 1 or self.batch < 1 or not 0 <= self.ema_decay < 1:
            raise ValueError("flow_steps and batch must be >= 1, ema_decay in [0, 1)")

    @property
    def action_dim(self) -> int:
        """Per waypoint: 7 joint targets and progress."""
        return DOF + 1

    @property
    def images(self) -> bool:
        """True for the representations that see a camera."""
        return self.repr in IMAGE_REPRS

    @property
    def lowdim(self) -> int:
        """Width of the non-image observation: joints, q' (and the object pose for state)."""
        return 2 * DOF if self.images else 2 * DOF + 3 + ROTATION_DIM[self.rotation]

    @property
    def obs_dim(self) -> int:
        """Width of what conditions the denoiser: the low-dim part (+ the image feature)."""
        return self.lowdim + (self.vision_dim if self.images else 0)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (saved with the checkpoint)."""
        d = asdict(self)
        d["channels"] = list(self.channels)
        d["image_size"] = list(self.image_size)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        """Inverse of ``to_dict``; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        extra = set(d) - names
        if extra:
            raise ValueError(f"unknown policy config keys {sorted(extra)}")
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(int(c) for c in d["channels"])
        if "image_size" in d:
            d["image_size"] = tuple(int(c) for c in d["image_size"])
        return cls(**d)

    def shape_signature(self) -> dict[str, Any]:
        """The fields a checkpoint must share with whoever loads it."""
        d = self.to_dict()
        sig = {k: (d[k] if k in d else getattr(self, k)) for k in SHAPE_FIELDS}
        if not self.images:  # a state policy has no camera: its image knobs mean nothing
            for k in ("camera", "image_size", "vision_width", "vision_dim"):
                sig[k] = None
        return sig
