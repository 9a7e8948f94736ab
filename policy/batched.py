"""The scripted expert as a policy of many worlds: one expert and tip driver per world."""

from __future__ import annotations

from collections.abc import Sequence

from realissim.protocol.messages import State
from realissim.protocol.scene import SceneDescription

from .base import Chunk
from .driver import TipDriver
from .expert import TICK_DT, ExpertConfig, PushTExpert
from .ik import PlanarIK


class ExpertPolicy:
    """``PushTExpert`` behind the ``Policy`` interface: m waypoints every ``period`` ticks.

    The defaults are the Zenoh client's (2 waypoints every 2 ticks); the expert reports no
    progress of its own, so its episodes end by ground truth or at the time limit.
    """

    def __init__(self, scene: SceneDescription, body: str = "tblock",
                 config: ExpertConfig | None = None, period: int = 2, m: int = 2):
        if period < 2:
            raise ValueError("period must be >= 2 ticks (a new trajectory holds its first tick)")
        self.scene, self.body, self.cfg = scene, body, config or ExpertConfig()
        self.period, self.m = period, m
        self.ik = PlanarIK.from_scene(scene, height=self.cfg.push_height)
        self.experts: list[PushTExpert] = []
        self.drivers: list[TipDriver] = []

    @classmethod
    def from_scene_description(cls, scene: SceneDescription, **kw) -> ExpertPolicy:
        """An expert policy for ``scene`` (keyword arguments as the constructor's)."""
        return cls(scene, **kw)

    def reset(self, nworld: int, seeds: Sequence[int]) -> None:
        """One fresh expert per world, seeded."""
        self.experts = [PushTExpert(self.scene, self.body, ik=self.ik, config=self.cfg,
                                    seed=int(s)) for s in seeds]
        self.drivers = [TipDriver(self.ik, TICK_DT) for _ in seeds]

    def act(self, states: Sequence[State | None]) -> list[Chunk | None]:
        """The next ``m`` tip targets of every active world's expert, as joint waypoints."""
        out: list[Chunk | None] = []
        for st, ex, dr in zip(states, self.experts, self.drivers):
            if st is None:
                out.append(None)
                continue
            t = dr.trajectory(st.q_des, ex.tips(st, self.m), st.seq, "expert")
            w = t.waypoints.copy()
            w[:, -1] = 0.0  # the driver's column is progress through the chunk, not the task
            out.append(Chunk(w, t.horizon, t.id))
        return out
