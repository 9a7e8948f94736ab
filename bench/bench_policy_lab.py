"""Issue 10's target: expert demos -> a state policy -> success against the lab.

    python bench/bench_policy_lab.py                       # everything, the issue's sizes
    python bench/bench_policy_lab.py --demos 4 --steps 300 --starts 2 --repeats 1   # smoke
    python bench/bench_policy_lab.py --demos-dir D --checkpoint C   # deploy only

1. demos: ``realissim-teleop --expert --episodes N --record`` through a real ``twind``
   (``--demo-mode offline``: ``twind serve --mode offline``, the default on a CPU;
   ``lab``: twind online in lockstep with ``realissim-lab`` and ``realissim-follower --lab``).
2. train: ``realissim-train --repr state`` on the successful demos.
3. deploy: twind online (visual correction) in lockstep with ``realissim-lab`` and
   ``realissim-follower --lab``; for each of the shipped starts (``twind/scenes/pusht.starts``)
   x repeats the arm drives home, the block is teleported in the lab and then in the twin,
   and the policy runner of ``realissim-policy`` (the same ``PolicyRunner``, in this process)
   acts until its progress passes ``--stop-progress`` (0.9) or ``--max-s``. Success is the
   LAB's ground truth: block within 1 cm / 5 deg of the goal after the runner stopped and
   the twin ran its last chunk out, 0.3 s later (as ``twind eval --score-at-stop``
   scores); whether the
   policy's own progress passed is reported beside it.
   ``--deploy offline`` instead runs ``twind eval --checkpoint --score-at-stop`` (no Zenoh,
   the twin's own physics, ground-truth success scored as in the lab): the quick check of
   the policy itself.

Writes OUT/report.json and prints a table (per start: successes / repeats); a lab deploy also
keeps OUT/lab-runs.json, its episodes so far, after each one.

Training on another machine (only torch there): ``--export-demos D.pkl`` writes the demos
of ``--demos-dir`` (and ``--virtual-demos``); ``--train-demos D.pkl --out RUN`` trains on them
(``realissim-train``'s loop and checkpoints); ``--checkpoint RUN/ckpt-*.pt`` deploys it here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from realissim.policy.base import STOP_PROGRESS
from realissim.policy.pushing import wrap
from realissim.protocol import Keys
from realissim.protocol.messages import LabTruth, ProtocolError, State
from realissim.protocol.poses import yaw_from_quat

PY = sys.executable
POS_TOL, YAW_TOL_DEG = 0.01, 5.0


class Stack:
    """twind (and the lab and follower) as processes on one loopback port; logs in ``logs``."""

    def __init__(self, logs: Path, port: int, twin: str, online: bool, record_dir: Path | None,
                 width: int, height: int, lab_args: list[str],
                 twind_args: list[str] | None = None):
        self.logs, self.port, self.twin = logs, port, twin
        self.ep = f"tcp/127.0.0.1:{port}"
        logs.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        from realissim.clients.lab import headless_gl

        env.setdefault("MUJOCO_GL", headless_gl())
        common = ["--connect", self.ep, "--twin", twin]
        cmds = {"twind": [PY, "-m", "realissim.twind.cli", "serve", "--scene", "pusht.yaml",
                          "--listen", self.ep, "--twin", twin,
                          *(["--record-dir", str(record_dir)] if record_dir else []),
                          *(["--lockstep", "--real-camera-size", str(width), str(height)]
                            if online else ["--mode", "offline"]), *(twind_args or [])]}
        if online:
            cmds["lab"] = [PY, "-m", "realissim.clients.lab.main", *common, "--lockstep",
                           "--width", str(width), "--height", str(height), "--fps", "30",
                           "--no-shadows", *lab_args]
            cmds["follower"] = [PY, "-m", "realissim.clients.follower.main", "--lab", *common,
                                "--stale-ms", "5000", "--lab-wait-s", "120", "--lab-stale-s", "5"]
        self.procs: dict[str, subprocess.Popen] = {}
        self._files = []
        self.session = None
        try:
            self._start("twind", cmds.pop("twind"), env)
            self._connect(logs)
            for name, cmd in cmds.items():  # the clients, once the twin's router is up
                self._start(name, [*cmd, "--wait", "120"], env)
        except BaseException:
            self.close()
            raise

    def _start(self, name: str, cmd: list[str], env: dict) -> None:
        f = open(self.logs / f"{name}.log", "w")
        self._files.append(f)
        self.procs[name] = subprocess.Popen(["nice", *cmd], stdout=f, stderr=subprocess.STDOUT,
                                            env=env)

    def _connect(self, logs: Path) -> None:
        from realissim.protocol.session import SessionError, open_session

        end = time.monotonic() + 180
        while self.session is None:
            self.check()
            if time.monotonic() > end:
                raise RuntimeError(f"twind did not come up; see {logs / 'twind.log'}")
            try:
                self.session = open_session("client", connect=[self.ep], wait=1.0)
            except SessionError:
                pass

    def check(self) -> None:
        """Raise if a process of the stack died."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited ({p.returncode}); see "
                                   f"{self.logs / (name + '.log')}")

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self._files:
            f.close()


def stage_demos(args, out: Path) -> Path:
    """N expert demos through a real twind; returns the folder of MCAP files."""
    rec_root = out / "recordings"
    t0 = time.monotonic()
    online = args.demo_mode == "lab"
    st = Stack(out / "logs-demos", args.port, "benchdemo", online, rec_root, args.width,
               args.height, [])
    try:
        cmd = [PY, "-m", "realissim.clients.teleop.main", "--connect", st.ep, "--twin",
               st.twin, "--expert", "--episodes", str(args.demos), "--record", "demos",
               "--seed", str(args.demo_seed), "--timeout", "60", "--wait", "120",
               "--json", str(out / "demos.json")]
        print("demos:", " ".join(cmd[2:]), flush=True)
        rc = subprocess.call(["nice", *cmd])
        if rc not in (0, 1):
            raise RuntimeError(f"realissim-teleop exited {rc}")
    finally:
        st.close()
    rep = json.loads((out / "demos.json").read_text())
    print(f"demos: {rep['successes']}/{rep['episodes']} expert successes in "
          f"{time.monotonic() - t0:.0f} s wall ({args.demo_mode})", flush=True)
    return rec_root / "demos"


def policy_config(args):
    """The policy trained here: realissim-train's defaults, ``--train-args`` style overrides."""
    from realissim.policy.cfm import PolicyConfig

    return PolicyConfig(**json.loads(args.config_json or "{}"))


def export_demos(args, demos: Path, path: Path) -> None:
    """The demos (and ``--virtual-demos``) as one pickle of state arrays, a few MB: the
    training machine builds the chunk dataset itself, with its run's config."""
    from realissim.clients.train import load_demos

    virtual = load_demos(args.virtual_demos) if args.virtual_demos else []
    if args.virtual_demos and not virtual:
        raise SystemExit(f"--virtual-demos {args.virtual_demos}: no successful recordings in "
                         "that folder (its sub-folders are not read)")
    real = load_demos(demos)
    with open(path, "wb") as f:
        pickle.dump({"real": real, "virtual": virtual}, f)
    print(f"demos: {len(real)} real, {len(virtual)} virtual -> {path}")


def train_exported(args, path: Path, out: Path) -> None:
    """Train on exported demos (the machine needs torch and numpy only), mixed as
    realissim-train mixes them (``--virtual-weight``)."""
    from realissim.policy.cfm import build_mixed_dataset, train

    with open(path, "rb") as f:
        demos = pickle.load(f)  # noqa: S301 - written by export_demos on our own machine
    cfg = policy_config(args)
    ds = build_mixed_dataset(demos["real"], demos["virtual"], cfg, args.virtual_weight)
    print(f"dataset: {len(ds)} chunks of {int(ds.demo.max()) + 1} demos", flush=True)
    t0 = time.monotonic()
    res = train(cfg, ds, out, args.steps, max(1, args.steps // 10), args.device,
                progress=sys.stderr, graph=False if args.eager else None)
    wall = time.monotonic() - t0
    print(json.dumps({"step": res.step, "loss": res.losses[-1] if res.losses else None,
                      "wall_s": wall, "steps_per_s": len(res.losses) / wall,
                      "device": args.device, "graph": not args.eager}))


def stage_train(args, demos: Path, out: Path) -> Path:
    """``realissim-train --repr state``; returns the last checkpoint."""
    run = out / "run"
    t0 = time.monotonic()
    cmd = [PY, "-m", "realissim.clients.train", "--demos", str(demos), "--repr", "state",
           "--out", str(run), "--steps", str(args.steps), "--ckpt-every",
           str(max(1, args.steps // 5)), "--device", args.device, *args.train_args]
    print("train:", " ".join(cmd[2:]), flush=True)
    # one torch thread on a CPU: on a busy 2-core machine two threads ran 10x slower
    env = dict(os.environ, **({"OMP_NUM_THREADS": "1"} if args.device == "cpu" else {}))
    rc = subprocess.call(["nice", *cmd], env=env)
    if rc != 0:
        raise RuntimeError(f"realissim-train exited {rc}")
    ckpts = sorted(run.glob("ckpt-*.pt"))
    print(f"train: {args.steps} steps in {time.monotonic() - t0:.0f} s wall", flush=True)
    return ckpts[-1]


class PoseLog:
    """The block's planar pose per tick from one key (the lab's truth or the twin's state),
    kept so that an episode's twin-vs-lab error can be read along its whole length."""

    def __init__(self, session, key: str, decode):
        self.lock = threading.Lock()
        self.decode = decode
        self.poses: dict[int, np.ndarray] = {}
        self.newest: tuple[float, np.ndarray] | None = None
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        try:
            msg = self.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        b = msg.bodies
        pose = np.array([b.pos[0, 0], b.pos[0, 1], yaw_from_quat(b.quat[0])])
        with self.lock:
            self.poses[int(round(msg.sim_time * 60.0))] = pose
            if self.newest is None or msg.sim_time >= self.newest[0]:
                self.newest = (msg.sim_time, pose)

    def pose(self) -> tuple[float, np.ndarray]:
        with self.lock:
            if self.newest is None:
                raise RuntimeError("no pose received")
            return self.newest

    def since(self, t0: float) -> dict[int, np.ndarray]:
        with self.lock:
            k0 = int(round(t0 * 60.0))
            return {k: p for k, p in self.poses.items() if k >= k0}

    def forget(self) -> None:
        with self.lock:
            self.poses.clear()


def tracking(lab: dict[int, np.ndarray], twin: dict[int, np.ndarray], t0: float) -> dict:
    """The twin-vs-lab error along an episode (ticks both logged): median, p95, max and when
    the max and the first error over 10 mm came (s after ``t0``)."""
    ks = sorted(set(lab) & set(twin))
    if not ks:
        return {"ticks": 0}
    d = np.array([twin[k] - lab[k] for k in ks])
    mm = 1e3 * np.linalg.norm(d[:, :2], axis=1)
    deg = np.abs(np.degrees(wrap(d[:, 2])))
    t = np.array(ks) / 60.0 - t0
    over = np.nonzero(mm > 10.0)[0]
    return {"ticks": len(ks), "median_mm": float(np.median(mm)),
            "p95_mm": float(np.percentile(mm, 95)), "max_mm": float(mm.max()),
            "median_deg": float(np.median(deg)), "max_deg": float(deg.max()),
            "t_max_s": float(t[int(mm.argmax())]),
            "t_first_10mm_s": float(t[over[0]]) if len(over) else None}


def errors(pose: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
    """(m, deg) from the goal."""
    return float(np.linalg.norm(pose[:2] - goal[:2])), abs(math.degrees(wrap(pose[2] - goal[2])))


def stage_deploy_lab(args, ckpt: Path, out: Path) -> dict:
    """The policy against the lab from the shipped starts; success by the lab's truth."""
    import torch

    from realissim.clients.policy_runner import PolicyRunner, RunnerConfig
    from realissim.clients.teleop.client import TwinLink
    from realissim.clients.teleop.episodes import move_home, reset_to
    from realissim.policy.cfm import Policy
    from realissim.policy.driver import TipDriver
    from realissim.policy.ik import PlanarIK
    from realissim.twind.eval_cli import load_starts

    torch.set_num_threads(1)  # as realissim-policy: a batch of one gains nothing from more
    every = load_starts("pusht")
    ids = ([int(i) for i in args.start_ids.split(",")] if args.start_ids
           else list(range(min(args.starts, len(every)))))
    starts = [every[i] for i in ids]
    policy = Policy.from_checkpoint(ckpt, args.device)
    st = Stack(out / "logs-deploy", args.port + 1, "benchlab", True, None, args.width,
               args.height, args.lab_args, args.twind_args)
    runs = []
    t_all = time.monotonic()
    try:
        keys = Keys(st.twin)
        link = TwinLink(st.session, keys, query_timeout=10.0)
        truth = PoseLog(st.session, keys.lab_truth, LabTruth.decode)
        twin_log = PoseLog(st.session, keys.state, State.decode)
        scene = link.scene(wait=120)
        g = scene.body("tblock").goal
        goal = np.array([g.pos[0], g.pos[1], yaw_from_quat(g.quat)])
        driver = TipDriver(PlanarIK.from_scene(scene))
        q_home = np.asarray(scene.robot.q_init)
        link.wait_state(timeout=180)
        k = 0
        # --first-repeat continues a run stopped early with the same runner seeds
        for rep in range(args.first_repeat, args.first_repeat + args.repeats):
            for i, start in zip(ids, starts):
                t_wall = time.monotonic()
                st.check()
                move_home(link, driver, q_home, scene.ground.z, timeout=600)
                after = reset_to(link, "tblock", np.asarray(start), q_home, False, True)
                s0 = link.wait_state(timeout=60, after_seq=after)
                while link.wait_state(timeout=60).sim_time < s0.sim_time + 0.3:
                    time.sleep(0.01)  # the correction settles on the new frames
                truth.forget()
                twin_log.forget()
                runner = PolicyRunner(st.session, keys, policy,
                                      RunnerConfig(period_s=args.period, max_s=args.max_s,
                                                   stop_progress=args.stop_progress,
                                                   stop_hold_s=args.stop_hold,
                                                   twin_timeout_s=30.0, seed=1000 * rep + i,
                                                   flow_steps=args.flow_steps))
                res = runner.run()
                s1 = link.wait_state(timeout=60)
                while not s1.traj_done and s1.sim_time < s0.sim_time + args.max_s + 2.0:
                    s1 = link.wait_state(timeout=60, after_seq=s1.seq)  # the last chunk runs out
                while link.wait_state(timeout=60).sim_time < s1.sim_time + 0.3:
                    time.sleep(0.01)  # the block comes to rest
                t_truth, lab_pose = truth.pose()
                st_twin = link.latest()
                twin_pose = np.array([st_twin.bodies.pos[0, 0], st_twin.bodies.pos[0, 1],
                                      yaw_from_quat(st_twin.bodies.quat[0])])
                dp, dy = errors(lab_pose, goal)
                tp, ty = errors(twin_pose, goal)
                # success by ground truth, as twind eval scores it; the policy's own
                # progress criterion is kept beside it
                ok = dp < POS_TOL and dy < YAW_TOL_DEG
                runs.append({"start": i, "repeat": rep, "pose": [start[0], start[1],
                                                                   math.degrees(start[2])],
                             "success": ok, "progress_success": res.reason == "progress",
                             "reason": res.reason, "progress": res.progress,
                             "chunks": res.chunks, "sim_s": st_twin.sim_time - s0.sim_time,
                             "lab_err_mm": 1e3 * dp, "lab_err_deg": dy,
                             "twin_err_mm": 1e3 * tp, "twin_err_deg": ty,
                             "latency_ms_median": float(np.median(res.latencies_ms))
                             if res.latencies_ms else None,
                             "tracking": tracking(truth.since(s0.sim_time),
                                                  twin_log.since(s0.sim_time), s0.sim_time),
                             "wall_s": time.monotonic() - t_wall})
                k += 1
                # the episodes so far, so a run stopped early keeps them (report.json: at the end)
                (out / "lab-runs.json").write_text(json.dumps(runs, indent=1, default=float))
                n_ok = sum(r["success"] for r in runs)
                print(f"deploy {k}/{len(starts) * args.repeats}: start {i} rep {rep} "
                      f"{'ok  ' if ok else 'FAIL'} {res.reason:8s} progress {res.progress:.2f} "
                      f"lab {1e3 * dp:5.1f} mm {dy:5.1f} deg, twin {1e3 * tp:5.1f} mm "
                      f"{ty:5.1f} deg, twin-vs-lab median/max "
                      f"{runs[-1]['tracking'].get('median_mm', math.nan):.1f}/"
                      f"{runs[-1]['tracking'].get('max_mm', math.nan):.1f} mm, "
                      f"{runs[-1]['sim_s']:.1f} s sim, "
                      f"{runs[-1]['wall_s']:.0f} s wall  ({n_ok}/{k})", flush=True)
        link.close()
    finally:
        st.close()
    return {"mode": "lab", "runs": runs, "wall_s": time.monotonic() - t_all}


def stage_deploy_offline(args, ckpt: Path, out: Path) -> dict:
    """``twind eval --checkpoint`` on the shipped starts (the twin's physics, no Zenoh)."""
    ev = out / "eval-offline"
    cmd = [PY, "-m", "realissim.twind.cli", "eval", "--checkpoint", str(ckpt), "--starts",
           "pusht", "--repeats", str(args.repeats), "--envs", "20", "--max-sim-s",
           str(args.max_s), "--stop-progress", str(args.stop_progress), "--stop-hold",
           str(args.stop_hold), "--score-at-stop", "--out", str(ev),
           "--no-progress"]
    t0 = time.monotonic()
    print("deploy offline:", " ".join(cmd[2:]), flush=True)
    env = dict(os.environ, **({"OMP_NUM_THREADS": "1"} if args.device == "cpu" else {}))
    if subprocess.call(["nice", *cmd], env=env) != 0:
        raise RuntimeError("twind eval failed")
    rep = json.loads((ev / "report.json").read_text())
    return {"mode": "offline", "report": rep, "wall_s": time.monotonic() - t0}


def table(runs: list[dict]) -> str:
    """Per start: successes / episodes, then the total."""
    lines = ["| start | pose (x, y, yaw) | success | lab error (median mm / deg) | "
             "twin vs lab along the episode (worst median / max mm) |",
             "|---|---|---|---|---|"]
    for i in sorted({r["start"] for r in runs}):
        rs = [r for r in runs if r["start"] == i]
        if not rs:
            continue
        p = rs[0]["pose"]
        lines.append(f"| {i} | ({p[0]:.3f}, {p[1]:+.3f}, {p[2]:+.0f}) | "
                     f"{sum(r['success'] for r in rs)}/{len(rs)} | "
                     f"{np.median([r['lab_err_mm'] for r in rs]):.1f} / "
                     f"{np.median([r['lab_err_deg'] for r in rs]):.1f} | "
                     f"{max(r.get('tracking', {}).get('median_mm', math.nan) for r in rs):.1f} / "
                     f"{max(r.get('tracking', {}).get('max_mm', math.nan) for r in rs):.1f} |")
    n, k = len(runs), sum(r["success"] for r in runs)
    lines.append(f"| all | | **{k}/{n} = {100 * k / max(n, 1):.0f} %** | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="bench/data/policy_lab", help="output folder")
    p.add_argument("--demos", type=int, default=30)
    p.add_argument("--demo-seed", type=int, default=1000, help="seed of the demos' starts")
    p.add_argument("--demo-mode", choices=("offline", "lab"), default="offline")
    p.add_argument("--demos-dir", default=None, help="use these demos (skip stage 1)")
    p.add_argument("--steps", type=int, default=20000, help="training steps")
    p.add_argument("--train-args", nargs=argparse.REMAINDER, default=[],
                   help="further realissim-train arguments (last on the line)")
    p.add_argument("--checkpoint", default=None, help="use this checkpoint (skip stages 1-2)")
    p.add_argument("--deploy", choices=("lab", "offline", "both"), default="lab")
    p.add_argument("--starts", type=int, default=20, help="the first K shipped starts")
    p.add_argument("--start-ids", default=None, metavar="I,J",
                   help="deploy from these shipped starts only (instead of --starts)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--first-repeat", type=int, default=0, metavar="R",
                   help="--deploy lab: number the repeats from R (runner seed 1000 R + start), "
                   "to finish a run that was stopped early")
    p.add_argument("--max-s", type=float, default=40.0, help="sim s per deploy episode")
    p.add_argument("--period", type=float, default=0.5, help="replanning period (sim s)")
    p.add_argument("--stop-progress", type=float, default=STOP_PROGRESS,
                   help="the runner stops once the policy's progress passes this (1: never)")
    p.add_argument("--stop-hold", type=float, default=0.0, metavar="S",
                   help="... once it has stayed above it for S s (the runner's --stop-hold)")
    p.add_argument("--flow-steps", type=int, default=None)
    p.add_argument("--device", default="cpu", help="training and inference device")
    p.add_argument("--width", type=int, default=192, help="lab camera width")
    p.add_argument("--height", type=int, default=108, help="lab camera height")
    p.add_argument("--lab-args", nargs="*", default=[],
                   help="sim-to-real gap of the lab, e.g. --lab-args=--friction-scale=1.2")
    p.add_argument("--twind-args", nargs="*", default=[],
                   help="more twind serve arguments, e.g. --twind-args=--device=cuda")
    p.add_argument("--port", type=int, default=7731)
    p.add_argument("--config-json", default=None,
                   help='PolicyConfig fields for --train-demos, e.g. {"goal_hold": 0.15}')
    p.add_argument("--export-demos", default=None, metavar="PKL",
                   help="write --demos-dir (and --virtual-demos) for --train-demos elsewhere")
    p.add_argument("--virtual-demos", default=None, metavar="DIR",
                   help="--export-demos: the virtual demos to mix in (realissim-train's)")
    p.add_argument("--virtual-weight", type=float, default=None, metavar="W",
                   help="--train-demos: a batch's share of virtual pairs (default: by count)")
    p.add_argument("--train-demos", default=None, metavar="PKL",
                   help="train on an --export-demos file, then stop")
    p.add_argument("--eager", action="store_true",
                   help="--train-demos on CUDA: no CUDA graph per step (the A/B baseline)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.export_demos:
        export_demos(args, Path(args.demos_dir), Path(args.export_demos))
        return 0
    if args.train_demos:
        train_exported(args, Path(args.train_demos), out)
        return 0
    report: dict = {"args": {k: v for k, v in vars(args).items()}, "timings_s": {}}
    t0 = time.monotonic()
    ckpt = Path(args.checkpoint) if args.checkpoint else None
    if ckpt is None:
        demos = Path(args.demos_dir) if args.demos_dir else stage_demos(args, out)
        report["timings_s"]["demos"] = time.monotonic() - t0
        if (out / "demos.json").exists():
            report["demos"] = json.loads((out / "demos.json").read_text())
        t1 = time.monotonic()
        ckpt = stage_train(args, demos, out)
        report["timings_s"]["train"] = time.monotonic() - t1
    report["checkpoint"] = str(ckpt)
    if args.deploy in ("offline", "both"):
        r = stage_deploy_offline(args, ckpt, out)
        report["offline"] = r
        report["timings_s"]["deploy_offline"] = r["wall_s"]
        print(json.dumps(r["report"].get("summary", r["report"]), indent=1, default=str)[:2000])
    if args.deploy in ("lab", "both"):
        r = stage_deploy_lab(args, ckpt, out)
        report["lab"] = r
        report["timings_s"]["deploy_lab"] = r["wall_s"]
        n, k = len(r["runs"]), sum(x["success"] for x in r["runs"])
        report["success_rate"] = k / max(n, 1)
        print(table(r["runs"]))
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"report: {out / 'report.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
