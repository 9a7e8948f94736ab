"""Where a ``ctl/record`` request may write: inside the record folder, nowhere else."""

from __future__ import annotations

import re
from pathlib import Path

# one file name chunk: no separators, no leading dot, no control characters
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")
MAX_FILES = 10_000  # recordings one folder may hold before starts are refused


class RecordPathError(ValueError):
    """A recording target outside the record folder, or otherwise unusable."""


def resolve_record_path(folder: str | Path, requested: str | None, fresh) -> Path:
    """The file a recording request may write, confined to ``folder``.

    ``requested`` is empty (a fresh name from ``fresh(folder)``), a file name
    ``name.mcap`` or a sub-folder name (a fresh file inside it), all relative to
    ``folder``. Absolute paths, ``..``, separators into deeper folders, links and
    existing files are refused.
    """
    root = Path(folder).resolve()
    if requested is None or requested == "":
        target_dir, name = root, None
    else:
        if not isinstance(requested, str) or "\x00" in requested:
            raise RecordPathError("path must be a plain string without NUL bytes")
        if "/" in requested or "\\" in requested or not _NAME.match(requested) or \
                requested in (".", ".."):
            raise RecordPathError(f"path {requested!r} must be one file or folder name inside "
                                  f"the record folder {root} (letters, digits, _ . -)")
        if requested.endswith(".mcap"):
            target_dir, name = root, requested
        else:
            target_dir, name = root / requested, None
    for p in (root, target_dir):
        if p.is_symlink():
            raise RecordPathError(f"{p} is a symbolic link; recordings never follow links")
    if target_dir.exists() and not target_dir.is_dir():
        raise RecordPathError(f"{target_dir} exists and is not a folder")
    if target_dir.is_dir() and sum(1 for _ in target_dir.iterdir()) >= MAX_FILES:
        raise RecordPathError(f"{target_dir} already holds {MAX_FILES} entries")
    if name is None:
        return Path(fresh(target_dir))
    target_dir.mkdir(parents=True, exist_ok=True)
    path = target_dir / name
    if path.exists() or path.is_symlink():
        raise RecordPathError(f"{path} exists; recordings never overwrite a file")
    return path
