"""The backbone forward on each runtime: torch, ONNX Runtime and OpenVINO (a benchmark script, not a test).

Usage:
    python bench/bench_runtime.py [--backbones vgg16_hed,dinov2_vits14_focus,dino_vits8]
        [--runtimes torch,onnxruntime,openvino] [--shapes 256x341,181x241] [--runs 5] [--threads 2]
        [--vit-weights random|FILE] [--out docs/results/runtime.json]

For each backbone (its own weights source; ``dino_vits8`` with ``--vit-weights``, random by
default: the time does not depend on the weights' values) and each input shape -- the UMD_i
input at load size 256 (256 x 341) and a crop-like shape of about half its area (181 x 241) --
times one backbone pass (``extract`` of the layers, facet and saliency the backbone's
calibrated config reads) on every runtime, the runtimes alternating in each of ``--runs``
rounds, after one untimed pass each (the graph runtimes export or load their graph there and
check it against torch fp32).  The record gives the median seconds of each runtime, its ratio
to torch measured in the same run, the graph's largest relative difference from torch, the CPU
model and ISA (``record.machine()``), the versions, the load average before and after, and the
``AUTO_RULES`` row each backbone's numbers suggest (a runtime at least 10% faster than torch at
every shape), for ``affcorrs/backbones/runtime.py``'s table.  A backbone whose weights are not
installed is skipped, and so is a runtime that is not installed.  Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "src"))

import torch  # noqa: E402

from _common import REFUSED, add_load_gate, emit, quiet_or_refuse  # noqa: E402
from affcorrs.backbones.export import attach, graph_provenance  # noqa: E402
from affcorrs.backbones.registry import get_spec  # noqa: E402
from affcorrs.backbones.runtime import ISA_FLAGS, resolve_runtime, runtime_versions  # noqa: E402
from affcorrs.errors import AffCorrsError  # noqa: E402
from affcorrs.pipeline import resolve_config  # noqa: E402
from record import git_state, machine, versions  # noqa: E402

#: a graph runtime is suggested for ``auto`` when its median is at most this fraction of torch's at every shape
SUGGEST_RATIO = 0.9


def _shape(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def _build(name: str, runtime: str, vit_weights: str):
    """The backbone ``name`` in fp32 on ``runtime`` and the extract arguments its config reads."""
    spec = get_spec(name)
    cfg = resolve_config(name, {"precision": "fp32"})
    weights = vit_weights if name == "dino_vits8" else None
    net = spec.builder(spec, weights, stride=cfg.stride, precision="fp32", seed=cfg.seed)
    attach(net, name, resolve_runtime(runtime, name))
    layers = tuple(dict.fromkeys((cfg.layer, *cfg.extra_layers)))
    saliency = spec.has_saliency and cfg.foreground == "saliency"
    kw = {"saliency_heads": tuple(cfg.saliency_heads)} if saliency else {}
    return net, (layers, cfg.facet, saliency), kw


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbones", default="vgg16_hed,dinov2_vits14_focus,dino_vits8")
    ap.add_argument("--runtimes", default="torch,onnxruntime,openvino")
    ap.add_argument("--shapes", default="256x341,181x241", help="input shapes HxW (default: UMD_i's, and a crop's)")
    ap.add_argument("--runs", type=int, default=5, help="timed rounds (runtimes alternate in each)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--vit-weights", default="random", help="dino_vits8's weights (default random)")
    ap.add_argument("--out", help="also write the JSON record here")
    add_load_gate(ap)
    args = ap.parse_args(argv)
    if quiet_or_refuse(args, "bench_runtime") is None:
        return REFUSED
    if args.threads:
        torch.set_num_threads(args.threads)
    shapes = [_shape(s) for s in args.shapes.split(",")]
    load_before = os.getloadavg()
    entries, skipped = [], []
    for name in args.backbones.split(","):
        nets = {}
        for rt in args.runtimes.split(","):
            try:
                nets[rt] = _build(name, rt, args.vit_weights)
            except AffCorrsError as exc:
                skipped.append({"backbone": name, "runtime": rt, "why": exc.message})
                print(f"skipping {name} on {rt}: {exc.message}", file=sys.stderr)
        if "torch" not in nets:
            continue
        for h, w in shapes:
            img = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(h * w))
            for net, (layers, facet, sal), kw in nets.values():  # untimed: export / load and check
                net.extract_batch(img, layers, facet, sal, **kw)
            times: dict[str, list[float]] = {rt: [] for rt in nets}
            for _ in range(args.runs):
                for rt, (net, (layers, facet, sal), kw) in nets.items():
                    t0 = time.perf_counter()
                    net.extract_batch(img, layers, facet, sal, **kw)
                    times[rt].append(time.perf_counter() - t0)
            med = {rt: statistics.median(v) for rt, v in times.items()}
            entry = {
                "backbone": name,
                "shape": [h, w],
                "layers": list(nets["torch"][1][0]),
                "facet": nets["torch"][1][1],
                "saliency": nets["torch"][1][2],
                "median_seconds": med,
                "ratio_to_torch": {rt: med[rt] / med["torch"] for rt in med},
                "seconds": times,
                "graphs": {rt: graph_provenance(net) for rt, (net, _, _) in nets.items() if rt != "torch"},
            }
            entries.append(entry)
            print(
                f"{name} {h}x{w}: " + ", ".join(f"{rt} {med[rt]:.3f} s ({med[rt] / med['torch']:.2f}x)" for rt in med)
            )
    isa = machine()["isa"]
    have = tuple(f for f in ISA_FLAGS if isa.get(f))
    suggest = []
    for name in dict.fromkeys(e["backbone"] for e in entries):
        rows = [e for e in entries if e["backbone"] == name]
        best = [
            rt
            for rt in rows[0]["median_seconds"]
            if rt != "torch" and all(e["ratio_to_torch"][rt] <= SUGGEST_RATIO for e in rows)
        ]
        if best:
            rt = min(best, key=lambda r: max(e["ratio_to_torch"][r] for e in rows))
            suggest.append({"backbone": name, "isa": list(have), "runtime": rt})
    report = {
        "what": "one backbone pass per runtime (bench/bench_runtime.py)",
        "machine": machine(),
        "versions": {**versions(), **runtime_versions(args.runtimes.split(","))},
        **git_state(),
        "threads": torch.get_num_threads(),
        "runs": args.runs,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "entries": entries,
        "skipped": skipped,
        "suggested_auto_rules": suggest,
    }
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
