"""The whole online loop without hardware: twind + realissim-lab + realissim-follower --lab.

The lab (its own MuJoCo model, mass and friction, an offset block, OpenGL renders)
stands in for the real cell; the twin sees it only through camera frames and must
track its block; the lab's robot follows the twin through the real follower. Lab
and twin run in lockstep (sim time), so a 2-core CPU can render and correct.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np

from realissim.policy.kinematics import PandaKinematics, polyline
from realissim.protocol.messages import LabTruth, State, Trajectory
from realissim.twind.scene import load_scene, parse_scene, with_real_cameras, yaw_from_quat

from .conftest import Collector, Daemon

W, H = 192, 108  # a pixel is ~6 mm on the table: finer than the 5 mm the test asks
SIM_S = 30.0


def small_scene(tmp_path) -> str:
    path = tmp_path / "pusht_small.yaml"
    path.write_text(with_real_cameras(load_scene("pusht").source, W, H))
    return str(path)


BLOCK_OFFSET = (0.012, 0.006, 5.0)  # the lab's block vs the twin's start: x, y (m), yaw (deg)


def push_trajectory(scene, z: float = 0.0125, offset=BLOCK_OFFSET) -> Trajectory:
    """Down behind the stem, push it 7 cm along +y at tip height ``z``, lift: 10 s of 64
    waypoints, aimed at a block ``offset`` from the scene's start (x, y m, yaw deg).

    The push is centred on the rear face of the lab block's stem (where a policy
    watching the real block would push): a push at its corner made the pusher slide off
    on some runs, and whether the block moved 1 or 8 cm then depended on timing."""
    kin = PandaKinematics.from_scene(scene)
    q0 = scene.robot.q_init
    rear = -scene.bodies[0].shape["stem"][1]  # the stem's rear face, block frame (y)
    x = scene.bodies[0].init.pos[0] + offset[0] - rear * math.sin(math.radians(offset[2]))
    tips = polyline([kin.tip(q0), [x, -0.23, 0.06], [x, -0.23, z], [x, -0.08, z],
                     [x, -0.08, 0.06]], 64)
    q = kin.solve_path(tips, q0)
    return Trajectory(np.column_stack([q, np.linspace(0, 1, 64)]), 10.0, id="push")


def lab_capture(width: int, height: int, block_offset):
    """The lab's views at its start (block offset as in the loop), and the block's pose."""
    from realissim.clients.lab import Lab
    from realissim.clients.lab.config import load_config

    cfg = load_config().with_overrides(width=width, height=height, shadows=False,
                                       block_offset=tuple(block_offset))
    with Lab(cfg) as lab:
        tr = lab.truth()
        pos, quat = tr.bodies.pos[0], tr.bodies.quat[0]
        cap = lab.capture()
    return cap, (float(pos[0]), float(pos[1]), float(yaw_from_quat(quat)))


def fitted_scene(folder, width: int = W, height: int = H, iters: int = 150,
                 device: str = "cpu", block_offset=BLOCK_OFFSET) -> str:
    """Fit the appearance to the lab's views; write the loop's scene naming it; its path."""
    import yaml

    from realissim.clients.lab.config import load_config
    from realissim.twind.render.gaussians import save_appearance
    from realissim.twind.scenebuild.appearance import AppearanceOptions, fit_appearance

    cap, pose = lab_capture(width, height, block_offset)
    base = yaml.safe_load(load_scene("pusht").source)
    t = load_config().table
    d = dict(base, ground=dict(base["ground"], center=list(t.center), size=[s / 2 for s in t.size]))
    d["bodies"] = [dict(base["bodies"][0], init_pose={"pos": [pose[0], pose[1], 0.0],
                                                        "yaw_deg": math.degrees(pose[2])})]
    fit = fit_appearance(cap, parse_scene(yaml.safe_dump(d), "fit.yaml"),
                         AppearanceOptions(iters=iters, device=device))
    print("fit PSNR (train):", {n: round(v, 2) for n, v in fit.psnr_after.items()})
    npz = save_appearance(fit.parts, folder / "appearance" / "lab.npz")
    loop = yaml.safe_load(with_real_cameras(load_scene("pusht").source, width, height))
    loop["appearance"] = os.path.abspath(npz)
    out = folder / "pusht_fitted.yaml"
    out.write_text(yaml.safe_dump(loop, sort_keys=False))
    return str(out)


def run_loop(tmp_path, correction: bool, scene_path: str | None = None) -> dict:
    """Run the three processes for SIM_S of sim time; errors of the twin vs lab truth.

    Besides medians: ``rest_before_mm`` (median over 1-3 s in, the block corrected and not
    yet touched) and ``rest_after_mm`` (the last 3 s, at rest after the push): a bias that
    depends on the pose shows as the two differing."""
    scene_path = scene_path or small_scene(tmp_path)
    scene = parse_scene(open(scene_path).read())
    extra = ["--lockstep"] + ([] if correction else ["--no-correction"])
    d = Daemon(*extra, scene=scene_path)
    env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    common = ["--connect", d.endpoint, "--twin", d.twin]
    logs = {n: open(tmp_path / f"{n}-{correction}.log", "w") for n in ("lab", "follower")}
    procs = []
    s = d.client()
    try:
        d.wait_ready(s)
        truth = Collector(s, d.keys.lab_truth, LabTruth.decode)
        states = Collector(s, d.keys.state, State.decode)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "realissim.clients.lab.main", *common, "--lockstep",
             "--width", str(W), "--height", str(H), "--no-shadows", "--fps", "30",
             "--block-offset", *map(str, BLOCK_OFFSET)],
            stdout=logs["lab"], stderr=subprocess.STDOUT, env=env))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "realissim.clients.follower.main", "--lab", *common,
             "--stale-ms", "2000", "--lab-wait-s", "60"],
            stdout=logs["follower"], stderr=subprocess.STDOUT, env=env))
        truth.wait_for(lambda m: True, 90)
        t0 = states.wait_for(lambda m: m.sim_time > 0.5, 90).sim_time
        s.put(d.keys.cmd_trajectory, push_trajectory(scene).encode())
        states.wait_for(lambda m: m.sim_time > t0 + SIM_S, SIM_S * 12)
        for p in procs:
            assert p.poll() is None, f"a client died:\n{open(logs['lab'].name).read()[-2000:]}"
        tr = sorted(truth.snapshot(), key=lambda m: m.sim_time)
        tt = np.array([m.sim_time for m in tr])
        dp, dyaw, moved, ts = [], [], [], []
        for m in states.snapshot():
            if m.sim_time < t0:
                continue
            j = int(np.argmin(np.abs(tt - m.sim_time)))
            if abs(tt[j] - m.sim_time) > 0.02:
                continue
            lab_p, lab_q = tr[j].bodies.pos[0], tr[j].bodies.quat[0]
            dp.append(np.linalg.norm(m.bodies.pos[0, :2] - lab_p[:2]))
            e = yaw_from_quat(m.bodies.quat[0]) - yaw_from_quat(lab_q)
            dyaw.append(abs(math.degrees(math.atan2(math.sin(e), math.cos(e)))))
            moved.append(np.linalg.norm(lab_p[:2] - tr[0].bodies.pos[0, :2]))
            ts.append(m.sim_time - t0)
        dp, ts, moved = np.array(dp), np.array(ts), np.array(moved)
        before = (ts > 1.0) & (ts < 3.0) & (moved < 1e-3)
        after = ts > ts[-1] - 3.0
        every = max(len(dp) // 15, 1)  # a coarse error history, for the printout
        return {"median_mm": 1e3 * float(np.median(dp)), "median_deg": float(np.median(dyaw)),
                "final_mm": 1e3 * float(dp[-1]), "lab_moved_mm": 1e3 * float(max(moved)),
                "rest_before_mm": 1e3 * float(np.median(dp[before])) if before.any() else None,
                "rest_after_mm": 1e3 * float(np.median(dp[after])),
                "n": len(dp), "history_mm": [round(1e3 * float(x), 1) for x in dp[::every]],
                "lab_moved_history_mm": [round(1e3 * float(x), 1) for x in moved[::every]]}
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                assert p.wait(20) == 0, "a client did not exit cleanly"
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
        s.close()
        d.stop()


def test_online_loop_tracks_the_lab_block(tmp_path):
    on = run_loop(tmp_path, correction=True)
    off = run_loop(tmp_path, correction=False)
    print(f"\ncorrections on:  {on}\ncorrections off: {off}")
    assert on["lab_moved_mm"] > 20, f"the lab's block was not pushed: {on}"
    # The lab's OpenGL block and the twin's Gaussians differ in shading and edge
    # softness; with the lab's true calibration that biases the estimate by 1-5 mm
    # depending on the pose (measured: 4.2-4.9 mm at rest before and after this push,
    # ~0.7 px at 6 mm/px). The limit is 1.3 px; without corrections the twin is 20-70 mm off.
    assert on["median_mm"] <= 8.0 and on["median_deg"] <= 3.0, on
    assert off["median_mm"] > 3 * on["median_mm"], (on, off)


def test_the_fitted_appearance_tracks_the_lab_block_within_2_mm(tmp_path):
    """Issue 14: the appearance fitted to the lab's views (not the procedural one) tracks."""
    scene = fitted_scene(tmp_path, iters=150)
    r = run_loop(tmp_path, correction=True, scene_path=scene)
    print(f"\nfitted appearance: {r}")
    assert r["lab_moved_mm"] > 20, f"the lab's block was not pushed: {r}"
    assert r["median_mm"] <= 2.0 and r["median_deg"] <= 1.0, r
    # the fit saw the block only at its start pose; at rest after a 7 cm push (another
    # pose, the table it hid now in view) the estimate must sit as close
    assert r["rest_before_mm"] is not None and r["rest_before_mm"] <= 2.0, r
    assert r["rest_after_mm"] <= 2.0, r
    assert abs(r["rest_after_mm"] - r["rest_before_mm"]) <= 1.0, r


def test_a_high_push_moves_the_twins_block_as_far_as_the_labs():
    """The pusher 2.3 cm up the 2.5 cm block (a policy's tip height wanders): the twin's
    block collides as its shape's boxes and moves with the lab's; one layer of spheres is
    rounded up there and the pusher rode over it (the block moved half as far)."""
    import dataclasses

    from realissim.clients.lab import Lab
    from realissim.clients.lab.config import load_config
    from realissim.twind.twin import Twin

    scene = load_scene("pusht")
    push = push_trajectory(scene, z=0.023, offset=(0.0, 0.0, 0.0))

    def moved(sc) -> tuple[float, float]:
        twin, lab = Twin(sc, mode="offline"), Lab(load_config())
        try:
            twin.apply_trajectory(push)
            out = twin.tick_preview()
            for _ in range(60 * 11):
                lab.set_target(out.state.q)  # the lab's arm follows the twin's, as the follower
                lab.step_to(out.state.sim_time)
                out = twin.tick()
            return float(out.state.bodies.pos[0, 1]), float(lab.world.block_pose()[0][1])
        finally:
            lab.close()

    twin_y, lab_y = moved(scene)
    assert lab_y > 0.07, lab_y  # the lab's block was pushed its 7-8 cm
    assert abs(twin_y - lab_y) < 0.005, (twin_y, lab_y)
    spheres = dataclasses.replace(scene, bodies=[dataclasses.replace(scene.bodies[0],
                                                                     collision="spheres")])
    twin_y, lab_y = moved(spheres)
    assert lab_y - twin_y > 0.02, (twin_y, lab_y)  # what the boxes fixed
