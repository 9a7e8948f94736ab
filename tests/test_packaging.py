"""Packaging: ranges in pyproject, the tested set in constraints.txt, and a follower machine
that installs only ``.[follower]`` (no warp, mujoco-warp, rerun or pink) and still runs."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from .conftest import Daemon, free_port

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("warp", "mujoco_warp", "rerun", "pink", "mujoco", "torch")


def _project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _constraints() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[canonicalize_name(name)] = Version(version)
    return pins


def _requirements() -> list[Requirement]:
    p = _project()
    reqs = [Requirement(r) for r in p["dependencies"]]
    for extra in p["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra if not r.startswith("realissim[")]
    return [r for r in reqs if r.marker is None or r.marker.evaluate()]


def test_pyproject_states_ranges_and_constraints_pin_a_version_inside_each():
    pins = _constraints()
    for req in _requirements():
        assert not any(s.operator in ("==", "===") for s in req.specifier), \
            f"{req}: a library states a range, the exact version belongs in constraints.txt"
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"constraints.txt pins {req.name}=={pins[name]}, outside {req}"


def test_ci_and_readme_install_with_the_constraints():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "-c constraints.txt" in ci and "torch==2.13.0" in ci
    assert ci.index("torch==2.13.0") < ci.index("-c constraints.txt")  # CPU torch first
    readme = (ROOT / "README.md").read_text()
    cmd2 = next(line for line in readme.splitlines() if "python -m pytest -q" in line
                and line.startswith("pip install"))
    assert "-c constraints.txt" in cmd2 and cmd2.index("torch==2.13.0") < cmd2.index("-c ")
    extras = set(_project()["optional-dependencies"])
    assert {"follower", "viz", "teleop", "gpu", "twin", "all"} <= extras
    for extra in ("follower", "viz", "teleop", "gpu", "twin"):
        assert f'".[{extra}]"' in readme, f"README does not say what [{extra}] is for"


def _copy_source(dest: Path) -> Path:
    """The project's source, without caches or build outputs (pip builds in the tree)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build", ".pytest_cache")
    for name in ("twind", "protocol", "policy", "clients"):
        shutil.copytree(ROOT / name, dest / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md", "constraints.txt"):
        shutil.copy(ROOT / name, dest / name)
    return dest


def test_follower_extra_installs_without_the_heavy_stack_and_follows_a_real_twin(tmp_path):
    src = _copy_source(tmp_path / "src")
    venv = tmp_path / "venv"
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py, bin_ = venv / "bin" / "python", venv / "bin"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "-c", "constraints.txt",
                        ".[follower]"], cwd=src, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    print(f"fresh venv + pip install .[follower]: {time.monotonic() - t0:.1f} s")
    probe = ("import importlib.util as u; print(' '.join(m for m in "
             f"{HEAVY!r} if u.find_spec(m) is not None))")
    found = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, timeout=60)
    assert found.returncode == 0 and found.stdout.split() == [], found.stdout + found.stderr

    follower = [str(bin_ / "realissim-follower"), "--fake"]
    # no twin: out within its --wait with one clear line, not a hang
    r = subprocess.run([*follower, "--connect", f"tcp/127.0.0.1:{free_port()}", "--wait", "1"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    assert "realissim-follower: error: no Zenoh router answered" in r.stderr, r.stderr

    # a real twind (the full install) on loopback: the bare install follows it, stops on SIGINT
    d = Daemon("--no-correction")
    s = d.client()
    try:
        d.wait_ready(s)
        # the fake counts a slow cycle as a lost one; this 2-core machine is shared
        p = subprocess.Popen([*follower, "--connect", d.endpoint, "--twin", d.twin,
                              "--fake-max-lost", "1000000"], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            out = []
            end = time.monotonic() + 60
            while time.monotonic() < end:
                line = p.stdout.readline()
                out.append(line)
                if "-> following" in line or not line:  # engaged: it tracks the twin's q
                    break
            assert "-> following" in out[-1], "".join(out)
            p.send_signal(signal.SIGINT)
            rest, _ = p.communicate(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        log = "".join(out) + rest
        assert p.returncode == 0, log
        assert "stopped after" in log, log
        # Ctrl-C is its normal way to stop: no WARNING for the shutdown itself
        assert "following -> stopping:shutdown" in log, log
        assert not [ln for ln in log.splitlines() if " WARNING " in ln and "shutdown" in ln], log
    finally:
        s.close()
        assert d.stop() == 0, d.output()[-3000:]
