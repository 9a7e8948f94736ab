"""How well the corrected twin keeps the lab's block while the arm pushes it (issue 10).

    python bench/bench_tracking.py --starts 0-3 --max-s 20          # the shipped starts
    python bench/bench_tracking.py --lab friction_scale=1.4 mass_scale=1.5 \
        --variant base: --variant stiff:kp_torque=2400,ki_torque=6000
    python bench/bench_tracking.py --policy RUN/ckpt-0020000.pt     # a trained policy pushes
    python bench/bench_tracking.py --follow-lag 3 --variant twin-arm:measured_arm_s=0 \
        --variant measured-arm:                                     # where the arm is drawn

In one process, in lockstep and without Zenoh (so a 2-core CPU runs it in about real
time at 192x108): the twin (``Twin`` with the ``VisualCorrector`` twind builds) and the
lab (``Lab``: its own model, mass and friction, OpenGL or warp renders) step together;
the lab's arm is commanded the twin's joints (the follower's job; ``--follow-lag`` ticks
late) and its joints reach the twin as the follower's ``robot/measured`` would;
each camera's frame reaches the twin at ``--fps``; the scripted expert pushes the block
*the twin sees* (as a policy on the twin does), from each shipped start, until the lab's
block is held at the goal or ``--max-s`` (``--policy``: a checkpoint pushes instead, as
``realissim-policy`` would, without its stop on progress; ``--pusher random``: straight
off-centre pushes from random sides). For every variant of the correction config
(``--variant name:key=value,...``, fields of the scene's ``correction``; all variants
run the same episodes) it reports the twin-vs-lab block error along each episode
(median, p95, max, first time over 10 mm / 5 deg) and whether the LAB's block reached
the goal. JSON in ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

from realissim.clients.lab import headless_gl

os.environ.setdefault("MUJOCO_GL", headless_gl())

from realissim.clients.lab import Lab  # noqa: E402
from realissim.clients.lab.config import load_config  # noqa: E402
from realissim.policy.driver import TipDriver  # noqa: E402
from realissim.policy.expert import ExpertConfig, PushTExpert  # noqa: E402
from realissim.policy.kinematics import (  # noqa: E402
    KinematicsError,
    PandaKinematics,
    polyline,
)
from realissim.policy.pushing import wrap  # noqa: E402
from realissim.protocol.messages import (  # noqa: E402
    BodyPose,
    CameraFrame,
    ResetRequest,
    RobotMeasured,
    Trajectory,
)
from realissim.protocol.poses import quat_from_yaw, yaw_from_quat  # noqa: E402
from realissim.twind.correction import SimClock, VisualCorrector  # noqa: E402
from realissim.twind.describe import describe_scene  # noqa: E402
from realissim.twind.eval_cli import load_starts  # noqa: E402
from realissim.twind.scene import load_scene, with_real_camera_size  # noqa: E402
from realissim.twind.twin import Twin  # noqa: E402

GOAL_POS, GOAL_YAW_DEG = 0.01, 5.0


def parse_variant(text: str) -> tuple[str, dict]:
    """``name:key=value,...`` -> (name, {key: float})."""
    name, _, rest = text.partition(":")
    over = {}
    for kv in filter(None, rest.split(",")):
        k, _, v = kv.partition("=")
        over[k.strip()] = float(v)
    return name or "base", over


def parse_ids(text: str, n: int) -> list[int]:
    """``0-3,7`` -> [0, 1, 2, 3, 7]."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    if any(not 0 <= i < n for i in out):
        raise SystemExit(f"--starts: ids must lie in 0..{n - 1}")
    return out


class Episode:
    """One episode from a start, twin and lab in lockstep."""

    def __init__(self, scene, lab_cfg, start, args, policy=None):
        self.args, self.scene = args, scene
        self.twin = Twin(scene, mode="online")
        m = self.twin.model
        self.twin.corrector = VisualCorrector(scene, m.mjm, m.idx, device=args.device,
                                              clock=SimClock())
        self.lab = Lab(lab_cfg)
        for name in self.lab.camera_names:
            why = self.twin.corrector.set_calibration(name, self.lab.camera_info(name))
            if why:
                raise SystemExit(why)
        x, y, yaw = start
        body = scene.bodies[0]
        self.twin.apply_reset(ResetRequest(bodies={body.name: BodyPose(
            np.array([x, y, body.init.pos[2]]), quat_from_yaw(yaw))}))
        self.lab.world.set_block_pose((x, y), yaw)
        desc = describe_scene(scene)
        self.expert = PushTExpert(desc, body.name, config=ExpertConfig(), seed=0)
        self.driver = TipDriver(self.expert.ik)
        self.hold = self.expert.holding()
        self.policy = policy  # None: the expert pushes (or --pusher random)
        self.kin = PandaKinematics.from_scene(scene) if args.pusher == "random" else None
        self.push_until = -1.0
        self.rng = np.random.default_rng(int(1000 * x) + 7)
        self.frame_dt = 1.0 / args.fps
        self.latency = lab_cfg.gap.frame_latency  # s of sim time from capture to the twin
        self.next_frame = 0.0
        self.queue: list[tuple[float, str, CameraFrame]] = []
        self.seq = 0
        # the twin's joints of the last follow_lag + 1 ticks: the lab's arm gets the oldest
        self.qs: deque[np.ndarray] = deque(maxlen=args.follow_lag + 1)

    def frames(self, t: float) -> None:
        """Capture when a frame is due; hand the twin the frames whose latency has passed."""
        if t + 1e-9 >= self.next_frame:
            self.next_frame += self.frame_dt
            for name, img in self.lab.render_all().items():
                h, w = img.shape[:2]
                f = CameraFrame(self.seq, time.time(), w, h, img.tobytes(), "rgb8", sim_time=t)
                self.queue.append((t + self.latency, name, f))
            self.seq += 1
        while self.queue and self.queue[0][0] <= t + 1e-9:
            _, name, f = self.queue.pop(0)
            self.twin.apply_frame(name, f)

    @property
    def period(self) -> int:
        return max(1, round(self.args.period * self.scene.physics.rate))

    def chunk(self, st) -> Trajectory:
        """The policy's next chunk from the twin's state (as realissim-policy builds it)."""
        pol = self.policy
        b = st.bodies.names.index(pol.cfg.body)
        w = pol.act(st.q, st.q_des, st.bodies.pos[b], st.bodies.quat[b],
                    seed=int(self.rng.integers(2**31)))
        return Trajectory(w, pol.cfg.horizon, st.seq, "policy")

    def random_push(self, st) -> Trajectory:
        """A straight 9 cm push through the block the twin sees, from a random side and up to
        ``--push-offset`` off its centre (off-centre pushes turn the block and slide along its
        edges: where contact is least predictable), then a lift; ``--push-s`` s in all."""
        c = st.bodies.pos[0, :2]
        z0, z1 = 0.06, self.args.push_z
        tip = self.kin.tip(st.q)
        for _ in range(20):  # sides the arm cannot reach (near its base) are drawn again
            th = self.rng.uniform(-np.pi, np.pi)
            u, n = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
            a = c - 0.13 * u + self.rng.uniform(-1, 1) * self.args.push_offset * n
            b = a + 0.09 * u
            tips = polyline([tip, [*a, z0], [*a, z1], [*b, z1], [*b, z0]], 64)
            try:
                q = self.kin.solve_path(tips, st.q)
            except KinematicsError:
                continue
            return Trajectory(np.column_stack([q, np.linspace(0, 1, 64)]), self.args.push_s,
                              st.seq, "push")
        raise SystemExit(f"no reachable push around the block at {np.round(c, 3).tolist()}")

    def run(self) -> dict:
        a = self.args
        out = self.twin.tick_preview()
        log, lab_done = [], None
        t0 = time.perf_counter()
        for k in range(int(a.max_s * self.scene.physics.rate)):
            st = out.state
            # the lab's arm is commanded the twin's joints (the follower's job), --follow-lag
            # ticks late
            self.qs.append(st.q.copy())
            self.lab.set_target(self.qs[0])
            self.lab.step_to(st.sim_time)
            # what the follower reports: the lab arm's joints, following the tick it was sent
            q_lab, dq_lab = self.lab.joint_state()
            self.twin.apply_measured(RobotMeasured(k, time.time(), q_lab, dq_lab, "following",
                                                   0.0, max(0, st.seq - a.follow_lag)))
            self.frames(st.sim_time)
            lab_pose = self.lab.world.block_pose()
            lp = np.array([*lab_pose[0][:2], yaw_from_quat(lab_pose[1])])
            tp = np.array([*st.bodies.pos[0, :2], yaw_from_quat(st.bodies.quat[0])])
            log.append((st.sim_time, *tp, *lp, float(np.linalg.norm(out.wrenches[
                self.scene.bodies[0].name][:3])) if out.wrenches else 0.0, st.ee_pos[2]))
            if lab_done is None and self.hold.update(st.sim_time, st.ee_pos[:2], lp):
                lab_done = st.sim_time
                break
            if self.policy is not None:
                if k % self.period == 0:  # the runner's receding horizon, without its latency
                    self.twin.apply_trajectory(self.chunk(st))
            elif self.kin is not None:
                if st.sim_time >= self.push_until:
                    tr = self.random_push(st)
                    self.push_until = st.sim_time + tr.horizon + 0.5
                    self.twin.apply_trajectory(tr)
            elif k % 2 == 0:  # the teleop client's schedule: a trajectory every second tick
                self.twin.apply_trajectory(self.driver.trajectory(
                    st.q_des, self.expert.tips(st, 4), st.seq, "expert"))
            out = self.twin.tick()
        wall = time.perf_counter() - t0
        self.lab.close()
        arr = np.array(log)
        dp = np.linalg.norm(arr[:, 1:3] - arr[:, 4:6], axis=1)
        dy = np.degrees(np.abs(wrap(arr[:, 3] - arr[:, 6])))
        over = np.nonzero((dp > 0.01) | (dy > 5.0))[0]
        low = arr[arr[:, 8] < 0.04, 8]  # the tip near the table: pushing height
        final_lab = arr[-1, 4:7]
        goal = self.expert.goal
        gp = float(np.linalg.norm(final_lab[:2] - goal[:2]))
        gy = float(np.degrees(abs(wrap(final_lab[2] - goal[2]))))
        return {"sim_s": float(arr[-1, 0]), "wall_s": wall,
                "success": bool(gp < GOAL_POS and gy < GOAL_YAW_DEG),
                "lab_goal_mm": 1e3 * gp, "lab_goal_deg": gy,
                "median_mm": 1e3 * float(np.median(dp)),
                "p95_mm": 1e3 * float(np.percentile(dp, 95)),
                "max_mm": 1e3 * float(dp.max()), "median_deg": float(np.median(dy)),
                "p95_deg": float(np.percentile(dy, 95)), "max_deg": float(dy.max()),
                "first_over_s": float(arr[over[0], 0]) if len(over) else None,
                "ticks_over": int(len(over)),
                "tip_z_low_mm": [round(1e3 * float(np.percentile(low, q)), 1) for q in (5, 50, 95)]
                if len(low) else None,
                # the correction pushing at its cap: the twin and the frames disagree
                "force_at_cap_frac": float(np.mean(arr[:, 7] > 0.99 * self.scene.correction
                                                   .max_force)),
                "history_mm": [round(1e3 * float(x), 1) for x in dp[::max(len(dp) // 20, 1)]]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="pusht", help="the twin's scene (name or path)")
    p.add_argument("--starts", default="0-3", help="shipped start ids, e.g. 0-3,7")
    p.add_argument("--starts-file", default="twind/scenes/pusht.starts")
    p.add_argument("--max-s", type=float, default=25.0)
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--height", type=int, default=108)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--follow-lag", type=int, default=0, metavar="TICKS",
                   help="the lab's arm gets the twin's joints this many ticks late")
    p.add_argument("--renderer", default=None, help="the lab's: opengl | warp | auto")
    p.add_argument("--lab", nargs="*", default=[], metavar="KNOB=V",
                   help="the lab's sim-to-real gap, e.g. friction_scale=1.4 mass_scale=1.5")
    p.add_argument("--variant", action="append", default=[], metavar="NAME:K=V,...",
                   help="a correction config to compare (default: the scene's)")
    p.add_argument("--policy", default=None, metavar="CKPT",
                   help="a realissim-train checkpoint pushes (on the twin's state) instead of "
                   "the expert, replanning every --period s, never stopping on its progress")
    p.add_argument("--period", type=float, default=0.5)
    p.add_argument("--pusher", choices=("expert", "random"), default="expert",
                   help="random: straight off-centre pushes from random sides (tracking "
                   "stress; no goal)")
    p.add_argument("--push-offset", type=float, default=0.05, help="m, random pushes")
    p.add_argument("--push-s", type=float, default=10.0, help="s per random push")
    p.add_argument("--push-z", type=float, default=0.0125,
                   help="m, the pusher tip's height during random pushes (the block is 2.5 cm)")
    p.add_argument("--out", default="bench/out/tracking.json")
    a = p.parse_args(argv)
    starts = load_starts(a.starts_file)
    ids = parse_ids(a.starts, len(starts))
    gap = {k: float(v) for k, v in (kv.split("=") for kv in a.lab)}
    lab_cfg = load_config().with_overrides(width=a.width, height=a.height, shadows=False,
                                           renderer=a.renderer, fps=a.fps, **gap)
    base = with_real_camera_size(load_scene(a.scene), a.width, a.height)
    variants = [parse_variant(v) for v in (a.variant or ["base:"])]
    policy = None
    if a.policy:
        import torch

        from realissim.policy.cfm import Policy

        torch.set_num_threads(1)
        policy = Policy.from_checkpoint(a.policy, scene_hash=base.hash)
    doc = {"args": vars(a), "variants": {}}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    for name, over in variants:
        scene = dataclasses.replace(base, correction=dataclasses.replace(base.correction,
                                                                         **over))
        rows = []
        for i in ids:
            r = Episode(scene, lab_cfg, starts[i], a, policy).run()
            r["start"] = i
            rows.append(r)
            print(f"{name:10s} start {i:2d}: {'ok  ' if r['success'] else 'FAIL'} "
                  f"{r['sim_s']:5.1f} s  track median {r['median_mm']:5.1f} mm / "
                  f"{r['median_deg']:4.1f} deg, max {r['max_mm']:6.1f} mm / {r['max_deg']:5.1f} "
                  f"deg, over 10 mm/5 deg at {r['first_over_s']}  ({r['wall_s']:.0f} s wall)",
                  flush=True)
            doc["variants"][name] = {"overrides": over, "episodes": rows}
            Path(a.out).write_text(json.dumps(doc, indent=1))
        ok = sum(r["success"] for r in rows)
        worst = max(r["max_mm"] for r in rows)
        print(f"{name:10s} {ok}/{len(rows)} lab successes; tracking median of medians "
              f"{np.median([r['median_mm'] for r in rows]):.1f} mm, worst max {worst:.1f} mm",
              flush=True)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
