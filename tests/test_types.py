"""mypy passes on the core pipeline modules and the skills package: the files and settings are
``[tool.mypy]`` in pyproject.toml, so a bare ``mypy`` from the repo root checks the same thing."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mypy() -> str:
    exe = Path(sys.executable).with_name("mypy")
    found = str(exe) if exe.exists() else shutil.which("mypy")
    if found is None:
        pytest.fail("mypy is not installed (it is in the test extra: pip install -e '.[test]')")
    return found


@pytest.mark.slow  # mypy without a cache: about 17 s
def test_mypy_is_clean():
    # no file arguments: mypy reads `files` (and every other setting) from pyproject.toml
    r = subprocess.run([_mypy()], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"mypy exited {r.returncode}:\n{r.stdout[-6000:]}{r.stderr[-2000:]}"
