"""The twind command line: clean shutdown, config files, scene checks, safe defaults."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from realissim.protocol.messages import State
from realissim.protocol.session import make_config

from .conftest import Collector, Daemon, free_port


def test_sigint_shuts_down_cleanly():
    d = Daemon()
    s = d.client()
    try:
        d.wait_ready(s)
    finally:
        s.close()
    assert d.stop(signal.SIGINT) == 0
    out = d.output()
    assert "shutting down" in out and "twind stopped after" in out


def test_zenoh_config_file(tmp_path):
    port = free_port()
    cfg = {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
           "scouting": {"multicast": {"enabled": False}}}
    path = tmp_path / "zenoh.json5"
    path.write_text(json.dumps(cfg))
    d = Daemon("--zenoh-config", str(path), port=port, listen=False)
    s = d.client()  # waits until the router from the config file accepts it
    try:
        d.wait_ready(s)
        c = Collector(s, d.keys.state, State.decode)
        c.wait_for(lambda m: m.seq > 0, 5)
        c.close()
    finally:
        s.close()
        assert d.stop() == 0


def test_default_config_is_loopback_without_multicast():
    cfg = make_config("router", ["tcp/127.0.0.1:7457"])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7457"]


def test_check_scene_reports_bad_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: {q_init: [0, 0, 0, -1, 0, 1, 0], kp: [1,1,1,1,1,1,1], "
                   "kv: [1,1,1,1,1,1,1]}\nbodies: [{name: b, sphere_radius: -1}]\n")
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "check-scene", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "bodies[0].sphere_radius: must be > 0" in r.stderr
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "check-scene", "pusht"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "tblock: 28 spheres" in r.stdout


def test_check_scene_refuses_unknown_robot_links(tmp_path):
    from realissim.twind.scene import load_scene

    text = load_scene("pusht").source
    assert "attach: panda_hand" in text and "tool: {link: panda_hand," in text
    for field, bad_text in (
            ("cameras[4].attach (camera 'wrist')", text.replace("attach: panda_hand",
                                                                "attach: panda_hnd")),
            ("robot.tool.link", text.replace("tool: {link: panda_hand,", "tool: {link: hand,"))):
        bad = tmp_path / "bad.yaml"
        bad.write_text(bad_text)
        r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "check-scene", str(bad)],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stdout + r.stderr
        assert f"{field}: unknown robot link" in r.stderr, r.stderr
        assert "links: panda_link0, " in r.stderr and "panda_hand_tcp" in r.stderr


def test_demo_runs_the_whole_loop_and_stops_cleanly():
    port = free_port()
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "demo", "--duration", "1.5",
                        "--port", str(port), "--width", "96", "--height", "54"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "ticks compared; median error" in r.stdout and "demo: stopped" in r.stdout
    assert "exited" not in r.stdout, r.stdout  # no process died on the way
    # the expert starts only once the follower follows: a twin moved first leaves the robot
    # too far from it, and the follower refuses to start (as it did on the GPU machine)
    folder = re.search(r"logs in (\S+);", r.stdout).group(1)
    follower = (Path(folder) / "follower.log").read_text()
    twind = (Path(folder) / "twind.log").read_text()
    t_follow = re.search(r"^(\S+ \S+) .*waiting -> following", follower, re.M).group(1)
    t_expert = re.search(r"^(\S+ \S+) .*presence: \[teleop/\S+\] \S+ joined", twind,
                         re.M).group(1)
    assert t_expert >= t_follow, (t_expert, t_follow)


def test_demo_with_a_policy_drives_the_lab_through_the_twin_and_reports_the_goal(tmp_path):
    from .test_eval_scale import make_checkpoint

    ckpt = make_checkpoint(tmp_path / "ckpt-0000100.pt", seed=3, step=100)
    port = free_port()
    # 4 s of twin time: the policy process joins a second or so in (torch's import)
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "demo", "--duration", "4",
                        "--port", str(port), "--width", "96", "--height", "54", "--policy",
                        str(ckpt), "--stop-progress", "1"],
                       capture_output=True, text=True, timeout=400)
    out = r.stdout
    assert r.returncode == 0, out[-2000:] + r.stderr[-2000:]
    assert "started policy" in out and "started expert" not in out
    assert "ticks compared; median error" in out and "exited" not in out, out
    assert "demo: the lab's tblock ended " in out and "from its goal" in out, out
    logs = out.split("realissim demo: logs in ")[1].split(";")[0]
    with open(f"{logs}/policy.log") as f:
        log = f.read()
    m = re.search(r"realissim-policy: \w+: (\d+) chunks", log)
    assert m and int(m.group(1)) >= 2, log[-2000:]  # the runner sent its chunks to the twin
    for bad, why in ((["--policy", str(tmp_path / "none.pt")], "no such checkpoint file"),
                     (["--stop-progress", "1"], "--stop-progress needs --policy")):
        r = subprocess.run([sys.executable, "-m", "realissim.clients.demo", *bad],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and why in r.stderr, r.stderr
    # a [demo] install has no torch: --policy says so up front instead of a dead runner
    code = ("import importlib.util, runpy, sys\n"
            "real = importlib.util.find_spec\n"
            "importlib.util.find_spec = lambda n, *a: None if n == 'torch' else real(n, *a)\n"
            f"sys.argv = ['realissim-demo', '--policy', {str(ckpt)!r}]\n"
            "runpy.run_module('realissim.clients.demo', run_name='__main__')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--policy needs torch" in r.stderr, r.stderr


def _modules_after_import(module: str) -> list[str]:
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


def test_the_demo_is_a_client_and_twind_only_runs_it():
    # the launcher reads the wire like any client: nothing of the daemon (nor MuJoCo) loads
    mods = _modules_after_import("realissim.clients.demo")
    assert not [m for m in mods if m.startswith("realissim.twind") or m == "mujoco"]
    # and the daemon's command line never imports a client: `twind demo` execs it
    mods = _modules_after_import("realissim.twind.cli")
    assert not [m for m in mods if m.startswith("realissim.clients")]
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "demo", "--width", "2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "realissim-demo: error: --width/--height" in r.stderr


def test_the_gpu_demo_runs_the_lab_in_real_time_without_opengl():
    """--device cuda: no lockstep, 480x270 at 60 fps, the lab's renderer auto (warp where OpenGL
    does not start, as on a headless GPU server); the CPU demo keeps OpenGL in lockstep."""
    from realissim.clients.demo import build_parser, commands

    gpu = commands(build_parser().parse_args(["--device", "cuda"]), "tcp/127.0.0.1:1")
    lab = gpu["lab"]
    assert "--lockstep" not in lab and "--lockstep" not in gpu["twind"]
    assert lab[lab.index("--renderer") + 1] == "auto" and lab[lab.index("--fps") + 1] == "60"
    assert lab[lab.index("--width") + 1:lab.index("--width") + 4] == ["480", "--height", "270"]
    cpu = commands(build_parser().parse_args(["--renderer", "warp", "--fps", "45"]), "x")
    assert "--lockstep" in cpu["lab"] and cpu["lab"][cpu["lab"].index("--renderer") + 1] == "warp"
    assert cpu["lab"][cpu["lab"].index("--fps") + 1] == "45"
    r = subprocess.run([sys.executable, "-m", "realissim.clients.demo", "--fps", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--fps must lie in 1..240" in r.stderr


def test_the_real_time_demo_pairs_twin_and_lab_by_wall_clock():
    """In real time the twin's and the lab's sim clocks start apart (each counts from its own
    start): the GPU demo pairs a state with the truth of the same wall time, where pairing by
    sim time (the lockstep demo's one clock) finds nothing and the demo never reported."""
    from realissim.clients.demo import _Tracker
    from realissim.protocol.messages import BodyState, LabTruth, State

    class Sample:
        def __init__(self, msg):
            self.payload = type("P", (), {"to_bytes": staticmethod(msg.encode)})

    def bodies(x):
        return BodyState(["tblock"], np.array([[x, 0.0, 0.02]]), np.array([[1.0, 0, 0, 0]]),
                         np.zeros((1, 3)), np.zeros((1, 3)))

    truth = LabTruth(0, 1000.0, 7.0, np.zeros(7), bodies(0.500))
    state = State(3, 2.0, 1000.005, "online", np.zeros(7), np.zeros(7), np.zeros(7),
                  bodies(0.503), np.zeros(3), "", 0, 0.0, False)
    for by_wall, n in ((False, 0), (True, 1)):
        tr = _Tracker(by_wall=by_wall)
        tr.on_truth(Sample(truth))
        tr.on_state(Sample(state))
        assert len(tr.errors) == n
    assert tr.errors[0][0] == 2.0 and abs(tr.errors[0][1] - 3.0) < 1e-6  # the wall-clock pair


ENTRY_POINTS = {  # console script -> the module whose main() it runs (pyproject.toml)
    "twind": "realissim.twind.cli", "realissim-lab": "realissim.clients.lab.main",
    "realissim-teleop": "realissim.clients.teleop.main",
    "realissim-follower": "realissim.clients.follower.main",
    "realissim-viz": "realissim.clients.viz", "realissim-camera": "realissim.clients.camera.main",
    "realissim-ros2": "realissim.clients.ros2.main", "realissim-demo": "realissim.clients.demo",
    "realissim-train": "realissim.clients.train",
    "realissim-policy": "realissim.clients.policy_runner",
    "realissim-export": "realissim.clients.export",
    "realissim-capture": "realissim.clients.capture",
}


def test_every_console_script_is_covered_here():
    from .test_packaging import _project

    scripts = _project()["scripts"]
    assert {k: v.split(":")[0] for k, v in scripts.items()} == ENTRY_POINTS


def _run_main(module: str, argv: list[str], capsys) -> tuple[int, str, str]:
    import importlib

    main = importlib.import_module(module).main
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_version_on_every_entry_point(capsys):
    from realissim.protocol.cli import version

    assert version() != "unknown"
    for prog, module in ENTRY_POINTS.items():
        rc, out, _ = _run_main(module, ["--version"], capsys)
        assert rc == 0 and out.strip() == f"{prog} {version()}", (prog, rc, out)


def _parsers(parser, path=()):
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def _builders():
    import importlib

    for prog, module in ENTRY_POINTS.items():
        m = importlib.import_module(module)
        if hasattr(m, "build_parser"):
            yield prog, m.build_parser()


def test_every_help_has_a_description_and_shows_each_default():
    for prog, top in _builders():
        for path, p in _parsers(top):
            where = " ".join((prog, *path))
            if not p.add_help:  # twind demo: forwards everything to realissim-demo
                continue
            assert p.description and p.description.strip(), f"{where}: no description"
            fmt = p._get_formatter()
            for action in p._actions:
                d = action.default
                if not action.option_strings or action.nargs == 0 or d is None or d == []:
                    continue
                line = fmt._format_action(action)
                assert "default" in line, f"{where} {action.option_strings[0]}: {line!r}"


def test_viz_help_shows_its_defaults(capsys):  # viz builds its parser inside parse_args
    rc, out, _ = _run_main("realissim.clients.viz", ["--help"], capsys)
    assert rc == 0 and "(default: 9876)" in out and "Rerun" in out.split("options:")[0]


def test_verbose_is_accepted_after_the_subcommand():
    from realissim.twind.cli import build_parser

    p = build_parser()
    assert p.parse_args(["serve", "-v"]).verbose is True
    assert p.parse_args(["-v", "serve"]).verbose is True  # the top level's -v survives
    assert p.parse_args(["serve"]).verbose is False
    assert p.parse_args(["check-scene", "x.yaml", "--verbose"]).verbose is True
    assert p.parse_args(["eval", "-v"]).verbose is True
    from realissim.clients.camera.main import build_parser as camera

    assert camera().parse_args(["replay", "--recording", "r.mcap", "-v"]).verbose is True


def test_usage_errors_exit_2_on_every_entry_point(capsys):
    for prog, module in ENTRY_POINTS.items():
        rc, _, err = _run_main(module, ["--no-such-option"], capsys)
        assert rc == 2 and f"{prog}: error: " in err, (prog, rc, err)


def test_ctrl_c_outside_a_commands_own_handling_exits_130(capsys):
    from realissim.protocol.cli import EXIT_INTERRUPTED, entry

    @entry
    def main(argv=None):
        raise KeyboardInterrupt

    assert main() == EXIT_INTERRUPTED == 130
    assert capsys.readouterr().err.strip().endswith(": interrupted")


def test_yaml_errors_name_the_file_and_line(tmp_path):
    from realissim.clients.lab.config import LabConfigError, load_config

    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nphysics:\n  rate: [60\nbodies: []\n")
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "check-scene", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"invalid: {bad}:4:7: not valid YAML: expected ',' or ']', "
                                "but got ':' (while parsing a flow sequence)"), r.stderr
    try:
        load_config(bad)
    except LabConfigError as e:
        assert str(e).startswith(f"{bad}:4:7: not valid YAML: expected ','"), e
    else:
        raise AssertionError("a broken lab YAML loaded")


def test_twind_logs_each_event_once_and_a_client_leaving_is_no_warning():
    import time

    d = Daemon()  # online, with the visual corrector: warp is initialised on the CPU
    s = d.client()
    try:
        d.wait_ready(s)
        token = s.liveliness().declare_token(d.keys.alive("follower", "pkgtest"))
        end = time.monotonic() + 20
        while "follower/pkgtest joined" not in d.output() and time.monotonic() < end:
            time.sleep(0.05)
        token.undeclare()
        while "follower/pkgtest left" not in d.output() and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        s.close()
        assert d.stop() == 0
    out = d.output()
    assert "follower/pkgtest left" in out, out[-3000:]
    lines = out.splitlines()
    assert not [ln for ln in lines if " WARNING " in ln], out[-3000:]  # a normal run, a normal exit
    assert "Warp" not in out and "CUDA" not in out, out[:2000]  # no banner on a CPU run
    assert "OpenGL" not in out, out[:2000]
    assert sum("twind started" in ln for ln in lines) == 1, out[:3000]
    assert "visual correction 3 iterations per frame" in out  # the scene's
    assert [ln.split("presence: ", 1)[1] for ln in lines if "presence: " in ln] == [
        "[follower/pkgtest] follower/pkgtest joined", "[follower/pkgtest] follower/pkgtest left"]


def _serve_once(*args: str) -> str:
    """What a daemon started with ``args`` logs by the time it is ready and stopped."""
    d = Daemon(*args)
    s = d.client()
    try:
        d.wait_ready(s)
    finally:
        s.close()
        assert d.stop() == 0
    return d.output()


def _serve_refused(*args: str) -> str:
    """stderr of ``twind serve args`` that must exit 2 before it starts anything."""
    r = subprocess.run([sys.executable, "-m", "realissim.twind.cli", "serve", *args,
                        "--listen", "tcp/127.0.0.1:1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    return r.stderr


def test_serve_takes_fewer_correction_iterations_and_refuses_absurd_ones():
    out = _serve_once("--correction-iterations", "1", "--correction-pipelined")
    assert "visual correction 1 iterations per frame, pipelined" in out, out[-2000:]
    assert "--correction-iterations must lie in 0..50" in _serve_refused(
        "--correction-iterations", "99")


def test_serve_sets_the_gil_switch_interval_and_refuses_absurd_ones():
    out = _serve_once("--switch-interval-ms", "0.25")
    assert "GIL switch 0.25 ms" in out, out[-2000:]
    assert "--switch-interval-ms must lie in [0.01, 100]" in _serve_refused(
        "--switch-interval-ms", "0")


def test_serve_pins_its_tick_thread_and_refuses_unusable_cpus():
    cpu = min(os.sched_getaffinity(0))
    out = _serve_once("--tick-cpus", str(cpu))
    assert f"tick thread CPUs [{cpu}], normal" in out, out[-2000:]
    assert "not usable here" in _serve_refused("--tick-cpus", "9999")
    assert "is not a CPU id" in _serve_refused("--tick-cpus", "two")
    assert "1..99" in _serve_refused("--tick-priority", "100")
