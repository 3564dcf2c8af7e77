"""bench/record.py: the git state a record names (a changed result file is not a changed tree)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from helpers.bench import load_bench


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_git_state_counts_code_changes_and_not_result_files(tmp_path):
    record = load_bench("record")

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)  # fmt: skip

    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "x.json").write_text("{}")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", "-A")
    git("commit", "-q", "-m", "start")
    clean = record.git_state(tmp_path)
    assert clean["git_tree_changed"] is False and len(clean["git_commit"]) == 12
    (tmp_path / "docs" / "results" / "x.json").write_text('{"a": 1}')  # an earlier record's file
    (tmp_path / "new.py").write_text("")  # untracked: not a change of the tree either
    assert record.git_state(tmp_path) == clean
    (tmp_path / "a.py").write_text("x = 2\n")
    assert record.git_state(tmp_path)["git_tree_changed"] is True
