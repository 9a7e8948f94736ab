"""The scripted expert as a policy of many worlds: one expert and tip driver per world."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from realissim.protocol.messages import State
from realissim.protocol.scene import SceneDescription

from .base import Chunk
from .driver import TipDriver
from .expert import TICK_DT, ExpertConfig, GoalHold, PushTExpert, body_pose
from .ik import PlanarIK


class ExpertPolicy:
    """``PushTExpert`` behind the ``Policy`` interface: m waypoints every ``period`` ticks.

    The defaults are the Zenoh client's (2 waypoints every 2 ticks). The expert reports no
    progress of its own, so its episodes end by ground truth or at the time limit; with
    ``report_done`` a world whose expert's success rule holds (``GoalHold``: within
    tolerance, the pusher clear, for ``settle_s``, as ``realissim-teleop --expert`` ends an
    episode) gets a chunk holding still with progress 1, so a stop on progress ends it there
    (``done_within`` < 1: the rule within that fraction of the tolerances).
    """

    def __init__(self, scene: SceneDescription, body: str = "tblock",
                 config: ExpertConfig | None = None, period: int = 2, m: int = 2,
                 report_done: bool = False, done_within: float = 1.0):
        if period < 2:
            raise ValueError("period must be >= 2 ticks (a new trajectory holds its first tick)")
        self.scene, self.body, self.cfg = scene, body, config or ExpertConfig()
        self.period, self.m, self.report_done = period, m, report_done
        self.done_within = float(done_within)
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
        self.holds = [GoalHold(ex, self.done_within) for ex in self.experts]

    def act(self, states: Sequence[State | None]) -> list[Chunk | None]:
        """The next ``m`` tip targets of every active world's expert, as joint waypoints."""
        out: list[Chunk | None] = []
        for st, ex, dr, hold in zip(states, self.experts, self.drivers, self.holds):
            if st is None:
                out.append(None)
                continue
            if self.report_done and hold.update(st.sim_time, st.ee_pos[:2],
                                                body_pose(st, ex.body)):
                w = np.column_stack([np.tile(st.q_des, (self.m, 1)), np.ones(self.m)])
                out.append(Chunk(w, self.m * TICK_DT, "expert-done"))
                continue
            t = dr.trajectory(st.q_des, ex.tips(st, self.m), st.seq, "expert")
            w = t.waypoints.copy()
            w[:, -1] = 0.0  # the driver's column is progress through the chunk, not the task
            out.append(Chunk(w, t.horizon, t.id))
        return out
