"""Offline demonstrations at scale: the scripted expert in N worlds of the batched core.

The paper's offline data collection without a daemon or Zenoh: ``evaluate`` runs the
expert (``ExpertPolicy``: the same planner and tip driver as ``realissim-teleop
--expert``) from seeded random starts in batches of worlds, and ``DemoWriter`` records
every episode as the daemon records one (``Recorder``: the ``State`` of every tick, each
trajectory that started as a command, success at the end), one MCAP file per episode, so
``realissim-train --demos``, ``realissim-export`` and Foxglove read them unchanged.

With ``start_states`` (the states ``twind eval --save-failures`` keeps) each episode starts
from one of them exactly, as ``realissim-teleop --expert --from-starts`` demonstrates from a
twin started there: the virtual demos of the paper's offline augmentation.

An episode ends, a success, when the expert's own rule holds (``GoalHold``: the block within
``end_within`` x the tolerances, 1 cm / 5 deg, with the pusher clear, for ``settle_s``), as
``realissim-teleop --expert`` ends one; at ``max_sim_s`` it is a failed demo, written only with
``keep_failed``. The expert stops pushing at ``aim`` times the tolerances, so ``aim`` and
``end_within`` below their defaults ask for demos that end nearer the goal (a policy learns
where to stop from where its demos end).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from realissim.policy.batched import ExpertPolicy
from realissim.policy.expert import ExpertConfig
from realissim.policy.starts import random_starts
from realissim.protocol.messages import Trajectory
from realissim.protocol.poses import yaw_from_quat

from .core import TwinModel, TwinState
from .core.state import Observation
from .describe import describe_scene
from .evaluate import Episode, EvalConfig, Outcome, episodes_from_states, evaluate, world_state
from .recording import Recorder
from .trajectory import TrajectoryPoints


@dataclass
class CollectReport:
    """What a collection made."""

    episodes: int
    kept: list[Path]  # the recordings written, in episode (seed) order
    successes: int
    wall_s: float
    sim_s: float


class DemoWriter:
    """An ``EpisodeObserver`` that writes each episode to ``folder`` as one MCAP file.

    Messages are kept per world while its episode runs (encoded at once) and written in one
    go when it ends (the recorder's queue sized to hold them all); files are named by the episode's
    seed (``<prefix>-s<seed>.mcap``), so a collection re-run from the same seeds is the
    same set of files.
    """

    def __init__(self, model: TwinModel, folder: str | Path, prefix: str = "collect",
                 keep_failed: bool = False, metadata: dict | None = None):
        self.model, self.folder, self.prefix = model, Path(folder), prefix
        self.keep_failed, self.metadata = keep_failed, dict(metadata or {})
        self.folder.mkdir(parents=True, exist_ok=True)
        self.kept: list[Path] = []
        self._eps: list[Episode] = []
        self._items: list[list[tuple[str, float, bytes]]] = []
        self._seq: np.ndarray = np.zeros(0, np.int64)  # each world's last recorded state

    def path(self, ep: Episode) -> Path:
        """Where episode ``ep`` is written."""
        return self.folder / f"{self.prefix}-s{ep.seed:06d}.mcap"

    def begin(self, episodes: Sequence[Episode]) -> None:
        """A new batch: an empty message list per world."""
        self._eps = list(episodes)
        self._items = [[] for _ in episodes]
        self._seq = np.full(len(episodes), -1, np.int64)

    def tick(self, st: TwinState, obs: Observation, pts: TrajectoryPoints,
             worlds: np.ndarray) -> None:
        """The ``State`` each running world publishes now, as the daemon would."""
        for w in worlds.tolist():
            msg = world_state(self.model, st, obs, pts, w)
            self._items[w].append(("state", msg.sim_time, msg.encode()))
            self._seq[w] = msg.seq

    def chunk(self, worlds: np.ndarray, waypoints: np.ndarray, horizon: float,
              ident: str) -> None:
        """Each world's new trajectory, as the ``cmd/trajectory`` the twin accepted."""
        for k, w in enumerate(np.asarray(worlds).tolist()):
            items = self._items[w]
            t = items[-1][1] if items else 0.0
            msg = Trajectory(np.asarray(waypoints[k]), float(horizon), int(self._seq[w]), ident)
            items.append(("command", t, msg.encode()))

    def end(self, world: int, outcome: Outcome) -> None:
        """Write world ``world``'s episode (a failed one only with ``keep_failed``)."""
        items, self._items[world] = self._items[world], []
        success = outcome.success and outcome.progress_success
        if not (success or self.keep_failed):
            return
        ep = self._eps[world]
        meta = {**self.metadata, "source": "twind collect", "seed": ep.seed,
                "start": {"x": ep.pose[0], "y": ep.pose[1], "yaw_deg": math.degrees(ep.pose[2]),
                          "saved_state": ep.state is not None},
                "pos_err": outcome.pos_err, "yaw_err_deg": outcome.yaw_err_deg}
        # every message of the episode is queued at once: room for all of them
        rec = Recorder(self.path(ep), self.model.scene, meta, max_queue=len(items) + 16,
                       overwrite=True)
        for kind, t, payload in items:
            if kind == "state":
                rec.write_state(payload, t)
            else:
                rec.write_command(payload, t)
        rec.close(success=bool(success),
                  note=f"{1e3 * outcome.pos_err:.1f} mm / {outcome.yaw_err_deg:.1f} deg")
        self.kept.append(self.path(ep))


def collect(model: TwinModel, folder: str | Path, episodes: int, seed: int = 0,
            nworld: int = 60, aim: float | None = None, end_within: float = 1.0,
            max_sim_s: float = 60.0, keep_failed: bool = False, prefix: str = "collect",
            progress: bool = False, start_states: np.ndarray | None = None
            ) -> CollectReport:
    """``episodes`` expert demos from random starts drawn from ``seed`` (or from the first
    ``episodes`` of ``start_states``, exact state rows such as ``twind eval
    --save-failures`` writes), written to ``folder``."""
    if episodes < 1 or nworld < 1:
        raise ValueError(f"episodes ({episodes}) and nworld ({nworld}) must be >= 1")
    body = model.scene.bodies[model.body_index("tblock")]
    if body.goal is None:
        raise ValueError("the scene's tblock has no goal_pose")
    cfg = ExpertConfig() if aim is None else replace(ExpertConfig(), aim=float(aim))
    if not 0.0 < cfg.aim <= 1.0:
        raise ValueError(f"aim {cfg.aim} must lie in (0, 1] (a fraction of the tolerances)")
    goal = np.array([*body.goal.pos[:2], yaw_from_quat(body.goal.quat)])
    # seeds as realissim-teleop --expert numbers its episodes' experts
    if start_states is not None:
        eps = episodes_from_states(model, start_states, seed * 1000)[:episodes]
    else:
        starts = random_starts(episodes, seed, goal, rho=cfg.rho)
        eps = [Episode(i, 0, seed * 1000 + i, (float(x), float(y), float(yaw)))
               for i, (x, y, yaw) in enumerate(starts)]
    # the expert says when it is done (its success rule, as realissim-teleop --expert ends
    # an episode): the episode ends there and is scored by ground truth at that tick
    if not 0.0 < end_within <= 1.0:
        raise ValueError(f"end_within {end_within} must lie in (0, 1] (a fraction of the "
                         "tolerances)")
    policy = ExpertPolicy(describe_scene(model.scene), config=cfg, report_done=True,
                          done_within=end_within)
    writer = DemoWriter(model, folder, prefix, keep_failed,
                        {"aim": cfg.aim, "end_within": end_within, "collect_seed": seed})
    ecfg = EvalConfig(max_sim_s=max_sim_s, pos_tol=cfg.pos_tol,
                      yaw_tol_deg=math.degrees(cfg.yaw_tol), stop_progress=0.5,
                      finish_chunk=False, score_at_stop=True, stuck_s=2 * max_sim_s)
    res = evaluate(model, policy, eps, nworld, ecfg, progress=progress, observer=writer)
    ok = sum(o.success and o.progress_success for o in res.outcomes)
    return CollectReport(len(eps), sorted(writer.kept), ok, res.wall_s, res.sim_s)

