"""The LeRobot export: real recordings go through ``realissim-export`` in the lerobot venv
(.ci/lerobot-venv), lerobot's own ``LeRobotDataset`` loads the result there, and every
number it hands out equals the MCAP's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from realissim.clients.camera.publisher import encode_frame
from realissim.clients.export import LEROBOT_HINT, SOURCES_FILE, image_key, main
from realissim.protocol.recording import Recording, load_folder, load_recording
from realissim.twind.recording import Recorder
from realissim.twind.scene import load_scene

from .policy_demos import record_expert_demos
from .recording_helpers import RATE, synth_frame, synth_state

REPO = Path(__file__).resolve().parents[1]
VENV_SCRIPT = REPO / ".ci" / "lerobot-venv"
READBACK = Path(__file__).resolve().parent / "lerobot_readback.py"
STARTS = [(0.50, 0.05, 0.3), (0.58, 0.14, 1.2)]
IMG_W, IMG_H = 32, 24


@pytest.fixture(scope="module")
def venv() -> Path:
    """The lerobot venv, built by .ci/lerobot-venv if it is not there (no skip: a failure fails)."""
    r = subprocess.run(["bash", str(VENV_SCRIPT)], capture_output=True, text=True, timeout=3000)
    if r.returncode != 0:
        pytest.fail(f".ci/lerobot-venv could not build the lerobot venv (rc {r.returncode}):\n"
                    f"{r.stderr[-6000:]}")
    return Path(r.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def scene():
    return load_scene("pusht")


def _env(tmp: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # only the venv's packages
    return {**env, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp / "hf")}


def _export(venv: Path, demos: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(venv / "bin" / "realissim-export"), "--demos", str(demos),
                           "--to", "lerobot", str(out), *extra], capture_output=True, text=True,
                          timeout=900, env=_env(out.parent))


def _readback(venv: Path, out: Path, repo_id: str) -> tuple[dict, dict]:
    dump = out.parent / f"{out.name}-dump.npz"
    r = subprocess.run([str(venv / "bin" / "python"), str(READBACK), str(out), repo_id,
                        str(dump)], capture_output=True, text=True, timeout=900,
                       env=_env(out.parent))
    assert r.returncode == 0, r.stderr[-4000:]
    with np.load(dump) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(dump.with_suffix(".json").read_text())


def _synth_recording(path: Path, scene, ticks: list[int], success: bool | None = True,
                     render_shape_from: int | None = None) -> None:
    """Synthetic states on ``ticks`` (a jump makes a gap), a real camera (JPEG, as the grabber
    sends it) at a third of the tick rate and off the tick times, and a twin render every tick."""
    rec = Recorder(path, scene, {"source": "test-export"})
    for i in ticks:
        s = synth_state(scene, i)
        rec.write_state(s)
        if i % 3 == 0:
            img = synth_frame("front", IMG_W, IMG_H, i).image()
            rec.write_frame("front", encode_frame(img, i, s.wall_time, "jpeg"),
                            log_time=s.sim_time + 0.004)
        w = IMG_W + 8 if render_shape_from is not None and i >= render_shape_from else IMG_W
        rec.write_frame("static", synth_frame("static", w, IMG_H, i, sim_time=s.sim_time),
                        render=True)
    assert rec.close(success=success)["error"] is None


@pytest.fixture(scope="module")
def expert_dir(scene, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("expert")
    record_expert_demos(scene, STARTS, d, max_sim_s=2.0)  # too short to finish: failed demos
    return d


@pytest.fixture(scope="module")
def image_dir(scene, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("images")
    _synth_recording(d / "a.mcap", scene, [*range(0, 50), *range(55, 90)])
    _synth_recording(d / "b.mcap", scene, list(range(200, 230)), success=None)
    return d


def _episodes(recs: list[Recording]) -> list[tuple[Recording, slice]]:
    return [(rec, slice(r.start, r.stop)) for rec in recs for r in rec.runs]


def _check_numbers(arrays: dict, meta: dict, sources: dict, folder: Path, task: str) -> None:
    """Every tick of every run of the MCAP files equals the dataset's frame, in order."""
    eps = _episodes(load_folder(folder))
    assert meta["num_episodes"] == len(eps) == len(sources["episodes"])
    assert meta["episode_lengths"] == [s.stop - s.start for _, s in eps]
    assert meta["fps"] == RATE and meta["robot_type"] == "franka_panda"
    assert set(meta["tasks"]) == {task}
    n = sum(s.stop - s.start for _, s in eps)
    assert meta["num_frames"] == n == len(arrays["index"])
    np.testing.assert_array_equal(arrays["index"], np.arange(n))
    row = 0
    for k, ((rec, sl), src) in enumerate(zip(eps, sources["episodes"])):
        m = sl.stop - sl.start
        rows = slice(row, row + m)
        assert src["recording"] == rec.path.name and src["ticks"] == [sl.start, sl.stop]
        np.testing.assert_array_equal(arrays["episode_index"][rows], k)
        np.testing.assert_array_equal(arrays["frame_index"][rows], np.arange(m))
        np.testing.assert_allclose(arrays["timestamp"][rows], rec.t[sl] - rec.t[sl][0],
                                   atol=1e-4)
        f32 = np.float32
        np.testing.assert_array_equal(arrays["observation.state"][rows], rec.q[sl].astype(f32))
        np.testing.assert_array_equal(arrays["observation.velocity"][rows],
                                      rec.qd[sl].astype(f32))
        np.testing.assert_array_equal(arrays["action"][rows], rec.q_des[sl].astype(f32))
        env = arrays["observation.environment_state"][rows].reshape(m, len(rec.body_names), 7)
        np.testing.assert_array_equal(env[:, :, :3], rec.body_pos[sl].astype(f32))
        np.testing.assert_array_equal(env[:, :, 3:], rec.body_quat[sl].astype(f32))
        for kind, render in (("frames", False), ("renders", True)):
            for cam, fs in getattr(rec, kind).items():
                key = image_key(cam, render)
                assert key in meta["camera_keys"]
                got = arrays[key][rows]
                for j, t in enumerate(rec.t[sl]):
                    np.testing.assert_array_equal(got[j], fs.image(fs.nearest(t)))
        row += m


def test_expert_demos_hold_the_mcap_numbers(venv, expert_dir, tmp_path):
    out = tmp_path / "expert-ds"
    r = _export(venv, expert_dir, out, "--include-failed", "--task", "push the T home")
    assert r.returncode == 0, r.stderr[-4000:]
    assert "2 episodes, 240 frames at 60 fps" in r.stdout
    arrays, meta = _readback(venv, out, "realissim/expert-ds")
    sources = json.loads((out / SOURCES_FILE).read_text())
    assert sources["scene_hash"] == load_recording(expert_dir / "demo-000.mcap").scene_hash
    assert [e["success"] for e in sources["episodes"]] == [False, False]
    names = meta["features"]["observation.environment_state"]["names"]
    assert names == ["tblock.x", "tblock.y", "tblock.z", "tblock.qw", "tblock.qx", "tblock.qy",
                     "tblock.qz"]
    assert meta["camera_keys"] == []
    _check_numbers(arrays, meta, sources, expert_dir, "push the T home")
    # the arm moved and the block was pushed: the comparison is not of constants
    assert np.ptp(arrays["action"], axis=0).max() > 0.01
    assert np.ptp(arrays["observation.environment_state"][:, :2], axis=0).max() > 1e-3


def test_images_and_gaps_hold_the_mcap_numbers(venv, image_dir, tmp_path):
    out = tmp_path / "img-ds"
    r = _export(venv, image_dir, out)
    assert r.returncode == 0, r.stderr[-4000:]
    arrays, meta = _readback(venv, out, "realissim/img-ds")
    sources = json.loads((out / SOURCES_FILE).read_text())
    # a.mcap's gap splits it in two episodes; b.mcap is one
    assert [(e["recording"], e["ticks"]) for e in sources["episodes"]] == [
        ("a.mcap", [0, 50]), ("a.mcap", [50, 85]), ("b.mcap", [0, 30])]
    assert sorted(meta["camera_keys"]) == ["observation.images.front",
                                           "observation.images.static_render"]
    assert arrays["observation.images.front"].shape == (115, IMG_H, IMG_W, 3)
    assert load_recording(image_dir / "a.mcap").frames["front"][0].encoding == "jpeg"
    _check_numbers(arrays, meta, sources, image_dir, "pusht")


def test_a_frame_that_changes_shape_mid_write_leaves_no_dataset(venv, scene, tmp_path):
    demos = tmp_path / "demos"
    demos.mkdir()
    _synth_recording(demos / "a.mcap", scene, list(range(40)), render_shape_from=20)
    out = tmp_path / "bad-ds"
    r = _export(venv, demos, out)
    assert r.returncode == 2
    assert "render/static frame 20 is (24, 40, 3), not (24, 32, 3)" in r.stderr
    assert {p.name for p in tmp_path.iterdir()} - {"hf"} == {"demos"}  # no OUT, no staging


def test_bad_input_is_refused_before_anything_is_written(scene, tmp_path, capsys):
    failed = tmp_path / "failed"
    failed.mkdir()
    _synth_recording(failed / "f.mcap", scene, list(range(10)), success=False)
    assert main(["--demos", str(failed), "--to", "lerobot", str(tmp_path / "o1")]) == 2
    assert "only failed demos: --include-failed" in capsys.readouterr().err
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    assert main(["--demos", str(failed), "--to", "lerobot", str(existing),
                 "--include-failed"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in existing.iterdir()] == ["keep.txt"]
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "x.mcap").write_bytes(b"not an mcap file at all")
    assert main(["--demos", str(garbage), "--to", "lerobot", str(tmp_path / "o2")]) == 2
    assert "x.mcap" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--demos", str(failed), "--to", "parquet", str(tmp_path / "o3")])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing", "failed", "garbage"]


def test_without_lerobot_it_says_how_to_get_it(scene, tmp_path, monkeypatch, capsys):
    demos = tmp_path / "demos"
    demos.mkdir()
    _synth_recording(demos / "a.mcap", scene, list(range(10)))
    monkeypatch.setitem(sys.modules, "lerobot", None)  # import fails as if not installed
    monkeypatch.setitem(sys.modules, "lerobot.datasets.lerobot_dataset", None)
    assert main(["--demos", str(demos), "--to", "lerobot", str(tmp_path / "out")]) == 2
    assert LEROBOT_HINT in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


def test_the_venv_script_fails_loudly_where_it_cannot_build(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    env = {**os.environ, "REALISSIM_LEROBOT_VENV": str(blocker / "venv")}
    r = subprocess.run(["bash", str(VENV_SCRIPT)], capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode != 0 and r.stdout == ""
    assert f"building {blocker / 'venv'}" in r.stderr
