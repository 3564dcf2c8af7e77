"""Run one command that writes a result file, then keep that file, unchanged, in docs/results/
beside a record of the run (a benchmark helper, not a test).

    python bench/record.py NAME --from runs/x/summary.json -- affcorrs eval umdi ... --out runs/x

copies ``runs/x/summary.json`` to ``docs/results/NAME.json`` byte for byte and writes
``docs/results/NAME.run.json``: the command, when it started (UTC), the machine (CPU model,
its ISA as /proc/cpuinfo and torch report it, the precision ``auto`` picks there, cores,
memory), the sha256 of a ``--weights`` file, the load average before and after, the wall and
CPU seconds of the command and the git commit it ran on (and whether the tree had changes). ``bench/tables.py`` prints these
in each table's caption. Nothing is copied when the command fails.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import platform
import resource
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
sys.path.insert(0, str(ROOT / "src"))

from affcorrs.backbones.runtime import cpu_description, resolve_precision, resolve_runtime  # noqa: E402
from affcorrs.threads import wait_policy  # noqa: E402


def machine() -> dict:
    cpu = cpu_description()
    mem_gb = None
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    return {
        "cpu": cpu["model"] or "?",
        "isa": cpu["isa"],
        "torch_cpu_capability": cpu["torch_capability"],
        "precision_auto": resolve_precision("auto", "cpu").used,
        "runtime_auto": resolve_runtime("auto").used,  # for any backbone; a record names its own
        "cores": os.cpu_count(),
        "memory_gb": mem_gb,
        "system": platform.platform(),
        # how torch's idle threads wait in this process (its children inherit the variable)
        "omp_wait_policy": wait_policy()["policy"],
    }


def isa_names(isa: dict | list) -> list[str]:
    """A record's ISA as the flags present: ``{flag: present}`` (:func:`machine`) or, in older
    records, the list of flags present."""
    return [f for f, on in isa.items() if on] if isinstance(isa, dict) else list(isa)


def git(*args: str, root: Path = ROOT) -> str:
    try:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


def versions() -> dict:
    """The versions a benchmark record names: affcorrs, torch, numpy and Python."""
    import numpy as np
    import torch

    import affcorrs

    return {
        "affcorrs": affcorrs.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def git_state(root: Path = ROOT) -> dict:
    """The commit a benchmark ran on, and whether the tracked files had changes (the result files
    under docs/results/ aside: an earlier record of the same session writes them, and they are
    not code)."""
    status = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs/results", root=root)
    return {"git_commit": git("rev-parse", "--short=12", "HEAD", root=root), "git_tree_changed": bool(status)}


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", help="docs/results/NAME.json and NAME.run.json")
    ap.add_argument("--from", dest="src", required=True, help="the result file the command writes")
    ap.add_argument("--weights", help="a weights file the command reads: its name and sha256 are recorded")
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        ap.error("give the command after --")
    cut = argv.index("--")
    args, cmd = ap.parse_args(argv[:cut]), argv[cut + 1 :]
    if not cmd:
        ap.error("no command after --")
    started = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    state = git_state()  # the code the command starts on
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    rc = subprocess.call(cmd, cwd=ROOT)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    if rc != 0:
        print(f"record: the command failed (exit {rc}); nothing kept", file=sys.stderr)
        return rc
    RESULTS.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ROOT / args.src, RESULTS / f"{args.name}.json")
    record = {
        "command": shlex.join(cmd),
        "result_file": args.src,
        "started_utc": started.isoformat(),
        "machine": machine(),
        "load_average_before": [round(x, 2) for x in load0],
        "load_average_after": [round(x, 2) for x in load1],
        "wall_seconds": round(wall, 1),
        "cpu_seconds": round(ru.ru_utime + ru.ru_stime, 1),
        "weights": None if not args.weights else {"file": Path(args.weights).name, "sha256": sha256(args.weights)},
        **state,
    }
    after = git_state()["git_commit"]
    if after != state["git_commit"]:  # commits landed while it ran (its processes imported the code of their start)
        record["git_commit_after"] = after
    (RESULTS / f"{args.name}.run.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    print(f"record: docs/results/{args.name}.json ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
