"""The import rule: which realissim package may import which, checked on the source with ``ast``.

    protocol  imports no other realissim package (the contract stands alone)
    policy    imports only protocol (shared by clients and the daemon's evaluator)
    clients   import protocol and policy, never twind (a thin client pulls in no physics)
    twind     imports protocol and policy, never clients

Absolute and relative imports count, at module level and inside functions alike.
"""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ALLOWED = {
    "protocol": {"protocol"},
    "policy": {"protocol", "policy"},
    "clients": {"protocol", "policy", "clients"},
    "twind": {"protocol", "policy", "twind"},
}


def _module_name(root: Path, path: Path) -> list[str]:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ["realissim", *parts]


def imported_packages(root: Path, path: Path) -> list[tuple[int, str]]:
    """(line, realissim top-level package) of every realissim import in one file."""
    mod = _module_name(root, path)
    is_pkg = path.name == "__init__.py"
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[list[str]] = []
        if isinstance(node, ast.Import):
            targets = [a.name.split(".") for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = mod if is_pkg else mod[:-1]
                base = pkg[:len(pkg) - (node.level - 1)] if node.level > 1 else pkg
                if node.level - 1 > len(pkg):
                    raise AssertionError(f"{path}:{node.lineno}: relative import beyond the top")
            else:
                base = []
            head = base + (node.module.split(".") if node.module else [])
            # "from realissim import twind" / "from .. import twind" name packages themselves
            targets = [head + [a.name] for a in node.names] if len(head) < 2 else [head]
        for t in targets:
            if len(t) >= 2 and t[0] == "realissim":
                out.append((node.lineno, t[1]))
    return out


def violations(root: Path) -> list[str]:
    """Every import that breaks the rule, as ``file:line: pkg imports other``."""
    bad = []
    for pkg, allowed in ALLOWED.items():
        for path in sorted((root / pkg).rglob("*.py")):
            for line, other in imported_packages(root, path):
                if other not in allowed:
                    bad.append(f"{path.relative_to(root)}:{line}: {pkg} imports "
                               f"realissim.{other} (allowed: {sorted(allowed)})")
    return bad


def test_the_source_follows_the_import_rule():
    found = violations(ROOT)
    assert not found, "import rule broken:\n" + "\n".join(found)
    # the scan saw the real trees (an empty scan would pass anything)
    assert sum(1 for p in ALLOWED for _ in (ROOT / p).rglob("*.py")) > 40


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name in ALLOWED:
        (tmp_path / name).mkdir(exist_ok=True)
        (tmp_path / name / "__init__.py").write_text("")
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))
    return tmp_path


def test_the_checker_catches_every_form_of_a_forbidden_import(tmp_path):
    root = _tree(tmp_path, {
        "clients/cam/__init__.py": "",
        "clients/cam/a.py": "import realissim.twind.scene\n",
        "clients/cam/b.py": "def f():\n    from realissim.twind.server import request\n",
        "clients/cam/c.py": "from ...twind import scene\n",
        "clients/cam/d.py": "from ... import twind\n",
        "clients/cam/e.py": "from realissim import twind\n",
        "policy/p.py": "from realissim.clients import viz\n",
        "protocol/q.py": "from ..policy import kinematics\n",
        "twind/t.py": "import realissim.clients.viz as v\n",
    })
    found = violations(root)
    assert len(found) == 8, found
    for where in ("clients/cam/a.py:1", "clients/cam/b.py:2", "clients/cam/c.py:1",
                  "clients/cam/d.py:1", "clients/cam/e.py:1", "policy/p.py:1",
                  "protocol/q.py:1", "twind/t.py:1"):
        assert any(f.startswith(where) for f in found), (where, found)


def test_the_checker_allows_what_the_rule_allows(tmp_path):
    root = _tree(tmp_path, {
        "clients/cam/__init__.py": "",
        "clients/cam/a.py": "from realissim.protocol import Keys\nfrom realissim.policy import x\n"
                            "from . import b\nfrom ..viz import Dashboard\n",
        "policy/p.py": "from realissim.protocol.scene import SceneDescription\nfrom .q import y\n",
        "protocol/q.py": "from .keys import Keys\nimport numpy\n",
        "twind/t.py": "from realissim.policy.expert import PushTExpert\nfrom .scene import S\n",
    })
    assert violations(root) == []
