"""threads: the wait policy ``import affcorrs`` gives torch's OpenMP threads, in fresh processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

REPORT = "import json, os; print(json.dumps([os.environ.get('OMP_WAIT_POLICY'), affcorrs.threads.wait_policy()]))"


def _run(code: str, env_policy: str | None) -> list:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # three fresh interpreters, two of them importing torch
def test_affcorrs_sets_passive_unless_the_user_did_or_torch_came_first():
    # unset, affcorrs first: it sets PASSIVE before torch loads libgomp
    env, got = _run("import affcorrs; import torch; " + REPORT, None)
    assert env == "PASSIVE" and got == {"policy": "PASSIVE", "set_by": "affcorrs"}
    # the user's choice is kept
    env, got = _run("import affcorrs; " + REPORT, "active")
    assert env == "active" and got == {"policy": "ACTIVE", "set_by": "user"}
    # torch imported first: libgomp has read the environment already, so nothing is set
    env, got = _run("import torch; import affcorrs; " + REPORT, None)
    assert env is None and got == {"policy": "libgomp default (spin, then sleep)", "set_by": "nobody"}
