"""The README's command-line quick start writes only where git ignores it: run from a checkout,
it leaves ``git status`` clean."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _quick_start_outputs() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Quick start: command line", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, re.S)
    assert blocks, "README.md: no bash block in the command-line quick start"
    outs = []
    for block in blocks:
        outs += [m.group(1) or m.group(2) for m in re.finditer(r"--out[ =](\S+)|>\s*(\S+)", block)]
    return outs


def test_the_quick_start_writes_where_git_ignores_it():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    outs = _quick_start_outputs()
    assert {"result/", "skills-example", "out", "out-skill", "req.json"} <= set(outs)
    for out in outs:
        # a file written there (an output folder's content, or the file itself)
        probe = f"{out.rstrip('/')}/x.png" if not Path(out).suffix else out
        r = subprocess.run(["git", "check-ignore", "-q", "--no-index", probe], cwd=ROOT)
        assert r.returncode == 0, f"README's quick start writes {out}, which git does not ignore (.gitignore)"
