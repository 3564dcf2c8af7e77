"""What the UMD_i bench scripts share: their common options, and a JSON report written whole or not at all."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

REFUSED = 3  # exit status of a timing run refused for the load


def umdi_parser(doc: str) -> argparse.ArgumentParser:
    """A parser with the options every UMD_i script takes: backbone, weights, data, target mask."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="weights file (default: the backbone's own source)")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument(
        "--target-mask",
        default="object",
        choices=["object", "saliency"],
        help="target foreground: the dataset object mask, or the pipeline's own",
    )
    return ap


def emit(report: dict, out: str | None) -> None:
    """Print ``report`` as JSON and, with ``out``, write it there atomically (temp file + rename)."""
    print(json.dumps(report, indent=2))
    if not out:
        return
    folder = os.path.dirname(out) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(report, fh, indent=2)
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise


def wait_for_quiet(max_load: float, wait_s: float) -> float | None:
    """The 1-minute load average once it is at most ``max_load`` (polling for up to ``wait_s``
    seconds), or None when it stays above."""
    deadline = time.monotonic() + wait_s
    while True:
        load = os.getloadavg()[0]
        if load <= max_load:
            return load
        if time.monotonic() >= deadline:
            return None
        time.sleep(min(15.0, max(0.1, deadline - time.monotonic())))


def add_load_gate(ap: argparse.ArgumentParser) -> None:
    """``--max-load`` and ``--wait``: the options of :func:`quiet_or_refuse`."""
    ap.add_argument("--max-load", type=float, default=1.0, help="refuse a start above this 1-minute load average")
    ap.add_argument("--wait", type=float, default=0.0, help="seconds to wait for the load to fall before refusing")


def quiet_or_refuse(args: argparse.Namespace, script: str) -> float | None:
    """The load at the start of a timing run, or None (after saying why on stderr) when the
    1-minute load average stays above ``args.max_load``: published speeds come from a quiet machine."""
    load = wait_for_quiet(args.max_load, args.wait)
    if load is None:
        print(
            f"{script}: the 1-minute load average is {os.getloadavg()[0]:.2f}, above --max-load {args.max_load}: "
            "refused (published speeds come from a quiet machine; stop the other jobs, or pass --wait SECONDS)",
            file=sys.stderr,
        )
    return load
