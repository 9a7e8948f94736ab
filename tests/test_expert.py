"""The scripted PushT expert: the push model, offline success rate over random starts
(``twind eval-expert``), and a run over Zenoh against a real twind with the twin's scene."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from realissim.clients.teleop.client import TwinLink, run_expert
from realissim.clients.teleop.main import main as teleop_main
from realissim.policy.driver import TipDriver
from realissim.policy.expert import ExpertConfig, PushTExpert
from realissim.policy.pushing import (
    BlockShape,
    first_contact,
    pose_cost,
    simulate_pushes,
)
from realissim.protocol.limits import Q_MAX, Q_MIN
from realissim.twind.cli import main as twind_main
from realissim.twind.describe import describe_scene
from realissim.twind.expert_eval import evaluate, random_start, run_expert_offline
from realissim.twind.scene import load_scene

SCENE = load_scene("pusht")
DESC = describe_scene(SCENE)
BODY = DESC.body("tblock")
GOAL = np.array([0.55, 0.10, math.radians(45)])


@pytest.fixture(scope="module")
def shape() -> BlockShape:
    return BlockShape.from_body(BODY)


def test_block_shape_of_the_t(shape):
    assert shape.sdf(np.array([0.0, 0.025])) < 0  # inside the bar
    assert shape.sdf(np.array([0.0, -0.1])) < 0  # inside the stem
    assert shape.sdf(np.array([0.08, -0.05])) > 0.04  # beside the stem, under the bar
    assert abs(shape.sdf(np.array([0.1, 0.02]))) < 1e-12  # on the bar's end
    assert shape.com[0] == pytest.approx(0.0) and -0.03 < shape.com[1] < 0.0
    p, n = shape.contacts(0.012)
    assert np.abs(shape.sdf(p)).max() < 1e-9
    # a pusher 5 mm off each contact along its normal touches nothing else
    assert (shape.sdf(p + 0.017 * n) > 0.0169).all()
    # concave corners where bar meets stem are left out
    assert not (np.linalg.norm(p - [0.025, 0.0], axis=1) < 0.012).any()


def test_push_model_directions(shape):
    pose = np.array([0.5, 0.0, 0.0])
    # straight through the centre of mass (stem bottom, pushing +y): translation only
    r = simulate_pushes(shape, pose, np.array([[0.0, -0.15]]), np.array([[0.0, -1.0]]),
                        np.array([[0.0, 1.0]]), 0.03, 0.0025, 0.5, np.array([0.03]))
    d = r.poses[0, -1] - pose
    assert d[1] == pytest.approx(0.03, abs=1e-3) and abs(d[0]) < 1e-6 and abs(d[2]) < 1e-6
    # the bar's right end pushed +y turns the block counter-clockwise and moves it less
    r = simulate_pushes(shape, pose, np.array([[0.09, 0.0]]), np.array([[0.0, -1.0]]),
                        np.array([[0.0, 1.0]]), 0.03, 0.0025, 0.5, np.array([0.03]))
    d = r.poses[0, -1] - pose
    assert d[2] > 0.1 and 0 < d[1] < 0.03 and r.valid[0, -1]
    # pushing away from the surface does nothing
    r = simulate_pushes(shape, pose, np.array([[0.0, -0.15]]), np.array([[0.0, -1.0]]),
                        np.array([[0.0, -1.0]]), 0.03, 0.0025, 0.5, np.array([0.03]))
    assert np.allclose(r.poses[0, -1], pose)


def test_first_contact_with_spheres():
    c = np.array([[0.1, 0.0], [0.5, 0.5]])
    s = first_contact(np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 1.0]]),
                      np.broadcast_to(c, (2, 2, 2)), 0.02)
    assert s[0] == pytest.approx(0.08) and s[1] == np.inf
    s = first_contact(np.array([[0.2, 0.0]]), np.array([[1.0, 0.0]]), c, 0.02)
    assert s[0] == np.inf  # the disc is behind the start


def test_random_starts_are_on_the_table_and_not_solved():
    rng = np.random.default_rng(7)
    for _ in range(200):
        p = random_start(rng, GOAL)
        assert 0.40 <= p[0] <= 0.70 and -0.25 <= p[1] <= 0.25 and -math.pi <= p[2] <= math.pi
        assert pose_cost(p, GOAL, 0.115) > 0.04


def test_offline_run_rejects_bad_input():
    with pytest.raises(ValueError, match="period"):
        run_expert_offline(SCENE, (0.5, 0.0, 0.0), period=1)
    with pytest.raises(ValueError, match="start pose"):
        run_expert_offline(SCENE, (0.5, np.nan, 0.0))
    with pytest.raises(KeyError, match="nope"):
        PushTExpert(DESC, body="nope")


def test_expert_solves_pusht_from_random_starts():
    """evaluate(20): >= 90 % within 1 cm and 5 deg in 60 s of sim time, safely."""
    rep = evaluate(n=20, seed=0)
    print("\n" + rep.summary())
    for e in rep.episodes:
        print(f"  start ({e.start[0]:.3f}, {e.start[1]:+.3f}, {math.degrees(e.start[2]):+6.1f})"
              f" {'ok  ' if e.success else 'FAIL'} {e.sim_time:5.1f} s  "
              f"{1e3 * e.pos_err:4.1f} mm {e.yaw_err_deg:4.1f} deg  {e.pushes} pushes")
    assert rep.success_rate >= 0.9, rep.summary()
    for e in rep.episodes:
        assert e.max_q_excess <= 0.0, "a joint left the Franka limits"
        assert e.overlap_ticks == 0, "the pusher went into the block"
        assert e.descents_onto_block == 0, "the pusher was sent down onto the block"
        assert 0.008 < e.tip_z_range[0] and e.tip_z_range[1] < 0.0125, e.tip_z_range
        if e.success:
            assert e.pos_err < 0.01 and e.yaw_err_deg < 5.0 and e.sim_time <= 60.0
    assert rep.mean_time_success < 40.0


def test_cli_evaluate_writes_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert twind_main(["eval-expert", "--episodes", "1", "--seed", "3", "--json", str(out)]) == 0
    assert "expert: " in capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["n"] == 1 and len(rep["episodes"]) == 1
    assert rep["successes"] == int(rep["episodes"][0]["success"])
    assert twind_main(["eval-expert", "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err
    # the offline evaluation lives on the daemon's side now: teleop no longer offers it
    with pytest.raises(SystemExit) as e:
        teleop_main(["--evaluate", "1"])
    assert e.value.code == 2


def test_expert_over_zenoh_makes_progress(daemon):
    """The same expert against a real twind subprocess, at real time, from the twin's scene."""
    d, _ = daemon
    link = TwinLink(d.client(), d.keys)
    try:
        scene = link.scene()  # what the twin runs, not a file of our own
        assert scene.hash == SCENE.hash and scene.encode() == DESC.encode()
        expert = PushTExpert(scene, config=ExpertConfig())
        start = np.array([0.60, -0.05, math.radians(-20.0)])
        ans = link.reset_block("tblock", start, q=SCENE.robot.q_init)
        assert ans["ok"], ans
        r = run_expert(link, expert, TipDriver(expert.ik), rate=30, m=4, timeout=10.0,
                       after_seq=int(ans["seq"]))
        print(f"\nover Zenoh: cost {r.start_cost * 1e3:.0f} -> {r.final_cost * 1e3:.0f} mm-equiv "
              f"in {r.seconds:.1f} s, {r.pushes} pushes, success={r.success}")
        assert r.start_cost == pytest.approx(float(pose_cost(start, GOAL, 0.115)), abs=2e-3)
        assert r.final_cost < 0.5 * r.start_cost, "no progress toward the goal"
        assert r.pushes >= 1 and r.stats.commands > 30
        assert r.stats.max_q_excess <= 0.0
        q = r.stats.last.q
        assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX)
    finally:
        link.close()
        link.session.close()
