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
