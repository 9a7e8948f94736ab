"""The twind command line: clean shutdown, config files, scene checks, safe defaults."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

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
