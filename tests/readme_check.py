"""The check that an output directory describes itself (README.md), shared by every area's tests."""

from __future__ import annotations

import re
from fnmatch import fnmatch
from pathlib import Path

from toolstudio.describe import OPENERS


def assert_self_describing(directory: Path, command: str) -> None:
    """README.md names every file of `directory` (how to open it where a program does), and
    the command that made it."""
    readme = (directory / "README.md").read_text()
    assert f"\n    {command}\n" in readme
    listed = dict(re.findall(r"^- `([^`]+?)/?`(.*)$", readme, re.M))
    assert set(listed) == {p.name for p in directory.iterdir()}
    for name, line in listed.items():
        if any(fnmatch(name, pattern) for pattern, _ in OPENERS):
            assert "open with" in line, name
