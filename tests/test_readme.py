"""README's Python example runs as written against a real twind, and exits."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def readme_block(heading: str) -> str:
    """The first ```python block after ``heading`` in README.md."""
    text = README.read_text()
    start = text.index(heading)
    m = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert m, f"no python block after {heading!r}"
    return m.group(1)


def test_python_example_talks_to_a_real_twin(daemon):
    d, _ = daemon
    code = readme_block("### Talking to the twin from Python")
    assert 'Keys("twin")' in code and "tcp/127.0.0.1:7457" in code
    assert "realissim.twind" not in code  # a client needs only the protocol
    code = code.replace('Keys("twin")', f'Keys("{d.twin}")').replace(
        "tcp/127.0.0.1:7457", d.endpoint)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "pusht goal of the T: BodyPose(" in p.stdout, p.stdout[-2000:]
    assert "'ok': True" in p.stdout and "'seq':" in p.stdout, p.stdout[-2000:]


def test_exit_codes_table_matches_the_shared_cli_module():
    from realissim.protocol import cli

    text = README.read_text()
    table = text[text.index("Exit codes,"):]
    table = table[:table.index("\n\n", table.index("| code |"))]
    codes = {int(m) for m in re.findall(r"^\| (\d+) \|", table, re.M)}
    assert codes == {cli.EXIT_OK, cli.EXIT_FAILURE, cli.EXIT_USAGE, cli.EXIT_REFUSED,
                     cli.EXIT_INTERRUPTED}
    assert "`twind serve -v`" in text and "`--version`" in text


def test_readme_names_the_gamepad_package_teleop_imports():
    text = README.read_text()
    src = (README.parent / "clients" / "teleop" / "inputs.py").read_text()
    assert "import inputs" in src and "pygame" not in src
    assert "`pip install inputs`" in text and "pygame" not in text


def test_pyproject_points_at_nothing_outside_the_repo():
    text = (README.parent / "pyproject.toml").read_text()
    assert "../" not in text and "/work/" not in text
    for path in re.findall(r"\b([\w./-]+\.(?:md|txt|toml))\b", text):
        assert (README.parent / path).is_file(), f"pyproject.toml names {path}, not in the repo"


def test_readme_says_an_offline_twin_stops_the_follower_and_it_does():
    import numpy as np

    from realissim.clients.follower.core import Follower, FollowerConfig

    row = next(ln for ln in README.read_text().splitlines() if "--mode offline` |" in ln)
    assert "`stopped:offline`" in row and "realissim-follower" in row
    q = np.array([-0.365, 0.311, -0.034, -2.527, 0.034, 2.837, 0.356])
    f = Follower(q, FollowerConfig())
    f.on_twin(q, 1, 0.0, mode="offline")
    assert f.status == "stopped:offline"


def test_readmes_say_distortion_is_dropped_and_calibration_refuses_it(tmp_path):
    import pytest

    from realissim.clients.camera.base import CameraConfigError
    from realissim.clients.camera.calib import load_calibration

    text = README.read_text()
    assert "Distortion is dropped everywhere, not carried" in text
    proto = (README.parent / "protocol" / "README.md").read_text()
    assert "No distortion is carried" in proto
    cal = tmp_path / "cal.yaml"
    cal.write_text("K: [[600, 0, 320], [0, 600, 240], [0, 0, 1]]\nD: [0.1, 0, 0, 0, 0]\n")
    with pytest.raises(CameraConfigError, match="unknown keys \\['D'\\]"):
        load_calibration(cal, "front")
