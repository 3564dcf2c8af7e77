"""How long the per-target step takes, against a yardstick timed in the same run (a benchmark
script, not a test).

Usage:
    python bench/bench_transfer.py --backbone dino_vits8 --weights random [--size 480x640]
        [--runs 5] [--rounds 2] [--target-mask] [--no-crf] [--threads 2] [--config FILE]
        [--precision P] [--runtime R] [--crop C] [--baseline REV|DIR] [--no-stock]
        [--max-load 1.0] [--wait SECONDS] [--json OUT]

One run times, in alternating child processes (each with its own peak RSS):

- ``stock``: the yardstick, a stock forward of the same backbone on the full image in fp32 --
  timm's ``forward_features`` of the ViT the backbone is built on (random weights, its patch
  embedding at the config's stride, the input the backbone sees: the image resized so its
  shorter side is ``load_size``), or for ``vgg16_hed`` a plain torch VGG16 conv stack (13
  convolutions and ReLUs, 4 max-pools) on that input;
- ``baseline`` (with ``--baseline``): the per-target step, prepared support given, of another
  version of affcorrs -- a git revision (exported with ``git archive`` into a temporary folder)
  or a checkout folder -- with its own defaults (``--precision`` applies to both; keys the
  baseline does not know, such as ``--crop`` or ``--runtime``, go to the current code only);
- ``current``: the same step of this checkout, with ``--config`` / ``--precision`` /
  ``--runtime`` / ``--crop`` applied.

Each step record names the precision and runtime the backbone computed with and its stage
medians; the report names the CPU model and ISA (``bench/record.py``'s ``machine()``), the
versions, the git commit and the load average before and after every child.  The ratios
(``current / stock``, ``current / baseline``, ``baseline / stock``) are of the medians of all
runs of all rounds.  Images are generated (no data needed): a two-part object on a plain
background, the target shifted.

A run whose 1-minute load average is above ``--max-load`` at the start is refused (exit 3), or
waits up to ``--wait`` seconds for it to fall, so that no published speed comes from a shared
machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _common import REFUSED, add_load_gate, emit, quiet_or_refuse  # noqa: E402

SRC_ENV = "AFFCORRS_BENCH_SRC"  # the affcorrs source folder a step child imports


def scene(h: int, w: int, shift: float, seed: int, scale: float = 1.0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A generated ``(h, w, 3)`` uint8 image with a body and a handle, and their masks; ``scale``
    sizes the object (its tight box covers about ``(0.44 * scale) ** 2`` of the image)."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(190, 12, (h, w, 3)), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[:h, :w]
    cx = w * (0.42 + shift)
    body = ((yy - h * 0.5) / (h * 0.22 * scale)) ** 2 + ((xx - cx) / (w * 0.16 * scale)) ** 2 < 1
    handle = (np.abs(yy - h * 0.5) < h * 0.08 * scale) & (xx > cx + w * 0.13 * scale) & (xx < cx + w * 0.28 * scale)
    img[body] = (170, 50, 40)
    img[handle] = (40, 50, 170)
    return img, {"grasp": handle, "contain": body}


def box_fraction(mask: np.ndarray) -> float:
    """The share of the image that the tight box of ``mask`` ``(H, W)`` bool covers."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return float((rows[-1] - rows[0] + 1) * (cols[-1] - cols[0] + 1) / mask.size)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _user_config(args: argparse.Namespace) -> dict:
    """The config mapping of ``--config``, ``--no-crf``, ``--precision``, ``--runtime`` and ``--crop``."""
    from affcorrs.config import read_config_file

    cfg = dict(read_config_file(args.config)) if args.config else {}
    if args.no_crf:
        cfg["crf"] = False
    for key in ("precision", "runtime", "crop"):
        if getattr(args, key):
            cfg[key] = getattr(args, key)
    return cfg


# ---------------------------------------------------------------------------- children
def child_step(args: argparse.Namespace) -> dict:
    """The per-target step of the affcorrs in ``$AFFCORRS_BENCH_SRC`` (prepared support, ``runs``
    timed transfers after one warm-up)."""
    import torch

    from affcorrs import AffCorrs
    from affcorrs.config import Config

    torch.set_num_threads(args.threads)
    want = os.path.realpath(os.environ.get(SRC_ENV) or os.path.join(os.path.dirname(HERE), "src"))
    got = os.path.realpath(os.path.dirname(os.path.dirname(sys.modules["affcorrs"].__file__)))
    if got != want:
        raise SystemExit(f"bench_transfer: the step child imported affcorrs from {got}, not {want}")
    h, w = (int(v) for v in args.size.split("x"))
    s_img, s_parts = scene(h, w, 0.0, 0, args.object_scale)
    t_img, t_parts = scene(h, w, 0.05, 1, args.object_scale)
    t_mask = (t_parts["grasp"] | t_parts["contain"]) if args.target_mask else None
    cfg = _user_config(args)
    known = set(Config.keys())
    dropped = sorted(k for k in cfg if k not in known)
    if "precision" in dropped and "bf16" in known:  # a checkout older than the precision key
        cfg["bf16"] = cfg["precision"] == "bf16"
    cfg = {k: v for k, v in cfg.items() if k in known}
    model = AffCorrs.from_pretrained(args.backbone, weights=args.weights, config=cfg)
    t0 = time.perf_counter()
    support = model.prepare_support(s_img, s_parts)
    t_support = time.perf_counter() - t0
    model.transfer(support, t_img, target_mask=t_mask)  # warm-up
    totals, stages, res = [], {}, None
    for _ in range(args.runs):
        t0 = time.perf_counter()
        res = model.transfer(support, t_img, target_mask=t_mask)
        totals.append(time.perf_counter() - t0)
        for k, v in res.seconds.items():
            stages.setdefault(k, []).append(v)
    assert res is not None
    prov = model.provenance()
    prec = prov.get("precision")
    old_prec = "bf16" if getattr(model.config, "bf16", False) else "fp32"  # a checkout before the precision key
    return {
        "affcorrs_src": os.path.dirname(os.path.dirname(os.path.abspath(sys.modules["affcorrs"].__file__))),
        "config_dropped": dropped,
        "precision": prec["used"] if isinstance(prec, dict) else old_prec,
        "runtime": _runtime_used(prov),
        "crop": getattr(model.config, "crop", "none"),
        "crf": model.config.crf,
        "weights_description": prov.get("weights_description"),
        "grid": list(support.features.grid.shape),
        "support_seconds": t_support,
        "seconds": totals,
        "stage_median_seconds": {k: statistics.median(v) for k, v in stages.items()},
        "mask_pixels": {n: int(m.sum()) for n, m in res.masks.items()},
        "peak_rss_mb": peak_rss_mb(),
    }


def _runtime_used(prov: dict) -> str:
    rt = prov.get("runtime")
    if isinstance(rt, dict):
        return str(rt.get("used", rt))
    return str(rt) if rt else "torch"


def _vgg16_stack():
    """A plain VGG16 conv stack (torchvision's ``vgg16().features[:30]`` layout, random weights)."""
    import torch.nn as nn

    layers: list[nn.Module] = []
    c_in = 3
    for block, n_convs, c_out in ((0, 2, 64), (1, 2, 128), (2, 3, 256), (3, 3, 512), (4, 3, 512)):
        if block:
            layers.append(nn.MaxPool2d(2, 2))
        for _ in range(n_convs):
            layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True)]
            c_in = c_out
    return nn.Sequential(*layers)


def child_stock(args: argparse.Namespace) -> dict:
    """The yardstick: a stock fp32 forward of the backbone's architecture on the full image."""
    import torch

    from affcorrs.backbones import get_spec
    from affcorrs.descriptors import resized_shape
    from affcorrs.pipeline import resolve_config

    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    cfg = resolve_config(args.backbone, {k: v for k, v in _user_config(args).items() if k in ("load_size", "stride")})
    hr, wr = resized_shape(h, w, cfg.load_size)
    spec = get_spec(args.backbone)
    if args.backbone == "vgg16_hed":
        model = _vgg16_stack().eval()
        what = "torch VGG16 conv stack (13 conv + ReLU, 4 max-pools), random weights"
        forward = model
    elif "timm" in spec.extra:
        import timm

        kw = dict(spec.extra.get("timm_kwargs", {}))
        model = timm.create_model(
            spec.extra["timm"], pretrained=False, num_classes=0, dynamic_img_size=True, **kw
        ).eval()
        model.patch_embed.proj.stride = (cfg.stride, cfg.stride)
        model.patch_embed.img_size = None  # any input size, as the backbone's own grid takes it
        what = f"timm {spec.extra['timm']} forward_features, patch stride {cfg.stride}, random weights"
        forward = model.forward_features
    else:
        raise SystemExit(f"no stock forward is defined for {args.backbone} (ViTs with a timm name, vgg16_hed)")
    x = torch.rand(1, 3, hr, wr, generator=torch.Generator().manual_seed(0))
    times = []
    with torch.inference_mode():
        forward(x)  # warm-up
        for _ in range(args.runs):
            t0 = time.perf_counter()
            forward(x)
            times.append(time.perf_counter() - t0)
    return {"what": what, "precision": "fp32", "input": [hr, wr], "stride": cfg.stride, "seconds": times,
            "peak_rss_mb": peak_rss_mb()}  # fmt: skip


# ---------------------------------------------------------------------------- parent
def _export(rev: str, into: str) -> str:
    """``git archive REV`` of this repository unpacked into ``into``; returns the folder."""
    root = os.path.dirname(HERE)
    arch = subprocess.run(["git", "archive", rev], cwd=root, capture_output=True, check=False)
    if arch.returncode != 0:
        raise SystemExit(f"--baseline {rev}: not a folder with src/affcorrs, nor a git revision of this repository")
    os.makedirs(into, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", into], input=arch.stdout, check=True)
    return into


def _child_argv(args: argparse.Namespace, kind: str, out: str) -> list[str]:
    argv = [sys.executable, os.path.abspath(__file__), "--child", kind, "--json-child", out]
    for key in ("backbone", "weights", "size", "object_scale", "runs", "threads", "config", "precision", "runtime",
                "crop"):  # fmt: skip
        v = getattr(args, key)
        if v is not None:
            argv += [f"--{key.replace('_', '-')}", str(v)]
    return argv + (["--no-crf"] if args.no_crf else []) + (["--target-mask"] if args.target_mask else [])


def summarise(recs: list[dict]) -> dict:
    """The rounds of one kind of child as one record: every run's seconds, their median, the
    stage medians' medians and the largest peak RSS."""
    out = {k: v for k, v in recs[0].items() if k not in ("seconds", "stage_median_seconds", "peak_rss_mb")}
    out["seconds"] = [t for r in recs for t in r["seconds"]]
    out["median_seconds"] = statistics.median(out["seconds"])
    if "stage_median_seconds" in recs[0]:
        out["stage_median_seconds"] = {
            k: statistics.median(r["stage_median_seconds"][k] for r in recs) for k in recs[0]["stage_median_seconds"]
        }
    out["peak_rss_mb"] = max(r["peak_rss_mb"] for r in recs)
    out["load_average"] = [r["load_average"] for r in recs]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="dino_vits8")
    ap.add_argument("--weights", default="random", help="'random' (real shapes, random values) or a file")
    ap.add_argument("--size", default="480x640", help="HxW of the generated images (UMD_i is 480x640)")
    ap.add_argument("--runs", type=int, default=5, help="timed runs per child, after one warm-up")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the children")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--target-mask", action="store_true", help="give the target's object mask")
    ap.add_argument(
        "--object-scale",
        type=float,
        default=1.3,
        help="size of the generated object (1.3: its box with a 10%% margin covers about 47%% of the image, "
        "the mean of UMD_i's objects)",
    )
    ap.add_argument("--no-crf", action="store_true")
    ap.add_argument("--config", help="extra config (YAML/JSON) of the current code")
    ap.add_argument("--precision", help="config precision: auto | fp32 | bf16 | fp16")
    ap.add_argument("--runtime", help="config runtime of the current code")
    ap.add_argument("--crop", help="config crop of the current code")
    ap.add_argument(
        "--baseline", metavar="REV|DIR", help="also time this version of affcorrs (a git rev or a checkout)"
    )
    ap.add_argument("--no-stock", action="store_true", help="skip the stock forward (no ratios to it)")
    add_load_gate(ap)
    ap.add_argument("--json", help="write the report here (whole or not at all)")
    ap.add_argument("--child", choices=["step", "stock"], help=argparse.SUPPRESS)
    ap.add_argument("--json-child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.runs < 1 or args.rounds < 1:
        ap.error("--runs and --rounds must be at least 1")
    if args.child:
        sys.path.insert(0, os.environ.get(SRC_ENV) or os.path.join(os.path.dirname(HERE), "src"))
        rec = child_step(args) if args.child == "step" else child_stock(args)
        with open(args.json_child, "w") as fh:
            json.dump(rec, fh)
        return 0

    # record.py imports this checkout's affcorrs: the parent only (a child imports the one it times)
    from record import git_state, machine, versions

    load0 = quiet_or_refuse(args, "bench_transfer")
    if load0 is None:
        return REFUSED
    here = os.path.join(os.path.dirname(HERE), "src")
    with tempfile.TemporaryDirectory() as tmp:
        kinds: list[tuple[str, str, str]] = [] if args.no_stock else [("stock", "stock", here)]
        base_src = None
        if args.baseline:
            root = args.baseline if os.path.isdir(args.baseline) else _export(args.baseline, os.path.join(tmp, "base"))
            base_src = os.path.abspath(os.path.join(root, "src"))
            if not os.path.isdir(os.path.join(base_src, "affcorrs")):
                raise SystemExit(f"--baseline {args.baseline}: no src/affcorrs in it")
            kinds.append(("baseline", "step", base_src))
        kinds.append(("current", "step", here))
        recs: dict[str, list[dict]] = {k: [] for k, _, _ in kinds}
        started = time.time()
        for r in range(args.rounds):
            for label, child, src in kinds:
                out = os.path.join(tmp, f"{label}_{r}.json")
                before = os.getloadavg()[0]
                env = {**os.environ, SRC_ENV: src, "PYTHONPATH": src}
                subprocess.run(_child_argv(args, child, out), env=env, check=True, stdout=subprocess.DEVNULL)
                rec = json.load(open(out))
                rec["load_average"] = [round(before, 2), round(os.getloadavg()[0], 2)]
                recs[label].append(rec)
    sizes = [int(v) for v in args.size.split("x")]
    report: dict = {
        "backbone": args.backbone,
        "weights": args.weights,
        "size": sizes,
        "runs": args.runs,
        "rounds": args.rounds,
        "threads": args.threads,
        "target_mask": bool(args.target_mask),
        "object_scale": args.object_scale,
        "target_box_fraction": box_fraction(np.logical_or(*scene(*sizes, 0.05, 1, args.object_scale)[1].values())),
        "options": {k: getattr(args, k) for k in ("config", "precision", "runtime", "crop", "no_crf")},
        "baseline": args.baseline,
        "machine": machine(),
        "versions": versions(),
        **git_state(),
        "load_average_start": round(load0, 2),
        "load_average_end": round(os.getloadavg()[0], 2),
        "wall_seconds": round(time.time() - started, 1),
        "runs_by_kind": {k: summarise(v) for k, v in recs.items()},
    }
    med = {k: v["median_seconds"] for k, v in report["runs_by_kind"].items()}
    report["ratios"] = {
        f"{a}_vs_{b}": med[a] / med[b]
        for a, b in (("current", "stock"), ("current", "baseline"), ("baseline", "stock"))
        if a in med and b in med
    }
    _print(report)
    emit(report, args.json) if args.json else None
    return 0


def _print(report: dict) -> None:
    from record import isa_names

    m = report["machine"]
    print(
        f"{report['backbone']} weights={report['weights']} {report['size'][0]}x{report['size'][1]}, "
        f"target mask={report['target_mask']}, {report['rounds']} rounds x {report['runs']} runs; "
        f"{m['cpu']} ({', '.join(isa_names(m['isa']))}), "
        f"{report['threads']} threads; load {report['load_average_start']} -> {report['load_average_end']}",
        file=sys.stderr,
    )
    for label, v in report["runs_by_kind"].items():
        extra = ""
        if "stage_median_seconds" in v:
            st = v["stage_median_seconds"]
            extra = f" [{v['precision']}, {v['runtime']}, crop {v['crop']}] " + ", ".join(
                f"{k} {x:.3f}" for k, x in st.items() if k != "transfer_total"
            )
        else:
            extra = f" [{v['what']}, input {v['input']}]"
        print(
            f"  {label:8s} median {v['median_seconds']:.3f} s, peak RSS {v['peak_rss_mb']:.0f} MB{extra}",
            file=sys.stderr,
        )
    for k, r in report["ratios"].items():
        print(f"  {k}: {r:.3f}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
