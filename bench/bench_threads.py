"""How torch's threads wait, on a quiet and on a busy machine (a benchmark script, not a test).

Usage:
    python bench/bench_threads.py [--workload scene|step] [--backbone vgg16_hed] [--weights FILE]
        [--runs 3] [--rounds 3] [--threads 2] [--data UMD_i] [--max-load 1.0] [--wait S] [--json OUT]

The workload, ``--runs`` timed calls after one warm-up, in child processes of ``--threads``
torch threads each:

- ``scene`` (default): ``affcorrs skill``'s scene step (:func:`affcorrs.scenes.transfer_scene`)
  on the README's skill example (UMD_i hammer_01, bowl_01 and spoon_01 composited with their
  depth, the support knife_01's grasp; ``--data``): instances, one transfer per object, skills;
- ``step``: bench/bench_transfer.py's per-target step (its generated 480 x 640 scene, a
  prepared support, the target's mask given, CRF on);

under two wait policies of libgomp (the OpenMP runtime of torch's CPU kernels,
:mod:`affcorrs.threads`):

- ``passive``: ``OMP_WAIT_POLICY=PASSIVE``, what ``import affcorrs`` sets when the variable is
  unset (idle threads sleep at once);
- ``spin``: the variable unset and torch imported before affcorrs, so libgomp keeps its default
  (idle threads spin before they sleep): what a process got before affcorrs set it.

and two loads:

- ``alone``: one child on the machine;
- ``busy``: two children at once (twice as many torch threads as this machine has cores: what
  two workers, a service beside a labeller, or a simulator beside a transfer make).

Each round runs the four (policy, load) cells, in an order rotated per round; the report has
each cell's median step over every run of every round (in ``busy``, of both children), the
ratios passive / spin, and each child's masks' pixel counts (the policy changes how threads wait,
never what they compute: the counts must be equal). A run whose 1-minute load average is above
``--max-load`` at its start is refused (exit 3).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

# before anything imports affcorrs (record does): with OMP_WAIT_POLICY unset, libgomp then keeps
# its default in the ``spin`` children, since affcorrs sets the variable only before torch loads
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from _common import REFUSED, add_load_gate, emit, quiet_or_refuse  # noqa: E402
from record import machine  # noqa: E402

POLICIES = ("passive", "spin")
LOADS = ("alone", "busy")


def child(args: argparse.Namespace) -> dict:
    """One child: the per-target step ``--runs`` times (its policy set by the parent's env)."""
    import numpy as np

    sys.path.insert(0, str(ROOT / "src"))
    from affcorrs import AffCorrs
    from affcorrs.datasets.umdi import load_dataset
    from affcorrs.scenes import prepare_scene_support, transfer_scene
    from affcorrs.skills.composite import compose
    from affcorrs.skills.example import OBJECTS, SUPPORT
    from affcorrs.threads import wait_policy
    from bench_transfer import scene

    torch.set_num_threads(args.threads)
    model = AffCorrs.from_pretrained(args.backbone, weights=args.weights)
    if args.workload == "step":
        s_img, s_parts = scene(480, 640, 0.0, 0)
        t_img, t_parts = scene(480, 640, 0.05, 1)
        t_mask = t_parts["grasp"] | t_parts["contain"]
        support = model.prepare_support(s_img, s_parts)

        def call() -> dict[str, np.ndarray]:
            return model.transfer(support, t_img, target_mask=t_mask).masks
    else:
        samples = {x.name: x for x in load_dataset(args.data)}
        sup = samples[SUPPORT]
        ss = prepare_scene_support(model, sup.load_rgb(), {"grasp": sup.gt("grasp")}, depth=sup.load_depth())
        c = compose([samples[o] for o in OBJECTS])
        depth_m = c.depth.astype(np.float32) / 1000.0

        def call() -> dict[str, np.ndarray]:
            return transfer_scene(model, ss, c.rgb, depth_m, c.camera).part_masks()

    call()  # warm-up
    times, masks = [], {}
    for _ in range(args.runs):
        t0 = time.perf_counter()
        masks = call()
        times.append(time.perf_counter() - t0)
    return {
        "seconds": times,
        "wait_policy": wait_policy(),
        "mask_pixels": {n: int(m.sum()) for n, m in masks.items()},
        "weights_description": model.provenance().get("weights_description"),
    }


def _spawn(args: argparse.Namespace, policy: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy == "passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    env["PYTHONPATH"] = str(ROOT / "src")
    argv = [sys.executable, str(Path(__file__).resolve()), "--child", "--backbone", args.backbone]
    argv += ["--workload", args.workload, "--runs", str(args.runs), "--threads", str(args.threads)]
    argv += ["--weights", args.weights] if args.weights else []
    argv += ["--data", args.data] if args.data else []
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, text=True)


def _collect(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"bench_threads: a child failed (exit {proc.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def cell(args: argparse.Namespace, policy: str, load: str) -> list[dict]:
    """One (policy, load) cell: one child alone, or two at once."""
    procs = [_spawn(args, policy) for _ in range(1 if load == "alone" else 2)]
    return [_collect(p) for p in procs]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workload", choices=["scene", "step"], default="scene", help="what each child times")
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="weights file (default: the backbone's own source)")
    ap.add_argument("--runs", type=int, default=3, help="timed calls per child")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the four cells")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads per child")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument("--json", help="write the report here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    add_load_gate(ap)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return 0
    load0 = quiet_or_refuse(args, "bench_threads")
    if load0 is None:
        return REFUSED
    t_start = time.perf_counter()
    cells = [(p, lo) for lo in LOADS for p in POLICIES]
    got: dict[tuple[str, str], list[dict]] = {c: [] for c in cells}
    for r in range(args.rounds):
        for c in cells[r % len(cells) :] + cells[: r % len(cells)]:
            got[c] += cell(args, *c)
            print(f"[threads] round {r + 1}: {c[0]:7s} {c[1]:5s} done", file=sys.stderr, flush=True)
    pixels = {json.dumps(x["mask_pixels"], sort_keys=True) for xs in got.values() for x in xs}
    report: dict = {
        "benchmark": "threads",
        "workload": args.workload,
        "backbone": args.backbone,
        "weights": args.weights,
        "weights_description": next(iter(got.values()))[0]["weights_description"],
        "threads_per_child": args.threads,
        "runs": args.runs,
        "rounds": args.rounds,
        "cells": {},
        "same_masks": len(pixels) == 1,
        "load_start": load0,
    }
    for (p, lo), xs in got.items():
        secs = [s for x in xs for s in x["seconds"]]
        report["cells"][f"{p}/{lo}"] = {
            "median_s": statistics.median(secs),
            "runs_s": secs,
            "children": len(xs),
            "wait_policy": xs[0]["wait_policy"],
        }
    c = report["cells"]
    report["passive_over_spin"] = {lo: c[f"passive/{lo}"]["median_s"] / c[f"spin/{lo}"]["median_s"] for lo in LOADS}
    report["busy_over_alone"] = {p: c[f"{p}/busy"]["median_s"] / c[f"{p}/alone"]["median_s"] for p in POLICIES}
    report["load_end"] = os.getloadavg()[0]
    report["wall_s"] = time.perf_counter() - t_start
    report["machine"] = machine()
    for k, v in c.items():
        print(f"[threads] {k:15s} median {v['median_s']:.3f} s ({v['wait_policy']['policy']})", file=sys.stderr)
    emit(report, args.json)
    return 0 if report["same_masks"] else 1


if __name__ == "__main__":
    sys.exit(main())
