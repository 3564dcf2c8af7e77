"""``affcorrs stream`` against ``affcorrs transfer`` on the same frames (a benchmark script, not a test).

Usage:
    python bench/bench_stream.py --frames 300 [--backbone vgg16_hed] [--weights FILE] [--config FILE]
        [--data UMD_i] [--max-load 1.0] [--wait S] [--json OUT]

Frames: the README's skill example scene (UMD_i hammer_01, bowl_01 and spoon_01 composited with
their depth, :func:`affcorrs.skills.composite.compose`), each frame with its own sensor noise
(colour +-2, depth 1 mm); the support knife_01 and its handle (``grasp``) in a temporary
library. They are written twice: as a rosbag2 (sqlite3; rgb8 colour, 16UC1 depth, one
CameraInfo per frame, 30 Hz) and as PNG files. Two child processes, one after the other, each
with its peak RSS (``wait4``):

- ``stream``: ``affcorrs stream --bag ... --support knife --out ...`` (every frame through the
  scene step: instances, per-object transfer, skills; masks, clouds and poses into a bag);
- ``transfer``: ``affcorrs transfer --support knife FRAME.png ...`` on the same frames as files.

The report has each one's wall seconds, frames per second and peak RSS, the stream's own
phases (index, frames, the scene step within them, write; its ``stream.json``), ``bag_seconds``
and ``bag_share`` (what the bag itself costs: the index, decoding the frames, saving the resume
state and writing the output, against the stream's wall time) and ``stream_over_transfer``
(the ratio of wall times; the stream runs the scene step, one transfer per object and the
skills, where ``transfer`` runs one transfer of the whole frame). A run whose 1-minute load average is above ``--max-load`` is refused (exit 3).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(HERE))

from _common import REFUSED, add_load_gate, emit, quiet_or_refuse  # noqa: E402
from affcorrs.datasets.umdi import load_dataset  # noqa: E402
from affcorrs.library import Library  # noqa: E402
from affcorrs.skills.composite import compose  # noqa: E402
from affcorrs.skills.example import OBJECTS, SUPPORT  # noqa: E402
from affcorrs.stream.bag import write_bag  # noqa: E402
from affcorrs.stream.messages import MSG_CAMERA_INFO, MSG_IMAGE, Stamp, camera_info_message, image_message  # noqa: E402
from record import machine  # noqa: E402

TOPICS = {"image": "/camera/color/image_raw", "depth": "/camera/aligned_depth_to_color/image_raw",
          "info": "/camera/color/camera_info"}  # fmt: skip
FRAME_ID = "camera_color_optical_frame"
PERIOD_NS = 33_333_333


def make_inputs(tmp: Path, n: int, data: str | None) -> None:
    """The library (``tmp/lib``), the bag (``tmp/in``) and the frames as files (``tmp/frames``)."""
    s = {x.name: x for x in load_dataset(data)}
    sup = s[SUPPORT]
    Library(tmp / "lib").add("knife", sup.load_rgb(), {"grasp": sup.gt("grasp")}, depth=sup.load_depth())
    c = compose([s[o] for o in OBJECTS])
    rng = np.random.default_rng(0)
    (tmp / "frames").mkdir()
    msgs = []
    for k in range(n):
        rgb = np.clip(c.rgb.astype(np.int16) + rng.integers(-2, 3, c.rgb.shape), 0, 255).astype(np.uint8)
        depth = np.where(c.depth > 0, c.depth.astype(np.int32) + rng.integers(-1, 2, c.depth.shape), 0)
        depth = depth.astype(np.uint16)
        ns = 1_700_000_000_000_000_000 + k * PERIOD_NS
        st = Stamp(ns // 10**9, ns % 10**9, FRAME_ID)
        h, w = depth.shape
        msgs += [
            (TOPICS["info"], MSG_CAMERA_INFO, ns, camera_info_message(st, c.camera, h, w)),
            (TOPICS["image"], MSG_IMAGE, ns, image_message(st, rgb, "rgb8")),
            (TOPICS["depth"], MSG_IMAGE, ns, image_message(st, depth, "16UC1")),
        ]
        Image.fromarray(rgb).save(tmp / "frames" / f"frame{k:04d}.png")
    write_bag(tmp / "in", "sqlite3", msgs)


def child(argv: list[str]) -> dict:
    """Run ``python -m affcorrs.cli ARGV`` in a child: wall seconds and its peak RSS (MB)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "affcorrs.cli", *argv], env=env, stdout=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    out = proc.stdout.read().decode() if proc.stdout else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"affcorrs {argv[0]} failed (exit {os.waitstatus_to_exitcode(status)}):\n{out}")
    return {"seconds": round(wall, 3), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--backbone", default="vgg16_hed")
    ap.add_argument("--weights", help="weights file (default: the backbone's own source)")
    ap.add_argument("--config", help="config file for both commands")
    ap.add_argument("--data", help="UMD_i folder (default: ../shared/data/UMD_i or $AFFCORRS_UMDI)")
    ap.add_argument("--json", help="write the report here")
    add_load_gate(ap)
    args = ap.parse_args(argv)
    load = quiet_or_refuse(args, "bench_stream")
    if load is None:
        return REFUSED
    model = ["--backbone", args.backbone]
    model += ["--weights", args.weights] if args.weights else []
    model += ["--config", args.config] if args.config else []
    with tempfile.TemporaryDirectory(prefix="bench_stream.") as d:
        tmp = Path(d)
        make_inputs(tmp, args.frames, args.data)
        lib = ["--library", str(tmp / "lib")]
        stream = child(["stream", "--bag", str(tmp / "in"), "--image-topic", TOPICS["image"],
                        "--depth-topic", TOPICS["depth"], "--camera-info-topic", TOPICS["info"],
                        "--support", "knife", "--no-progress", "--out", str(tmp / "out"), *lib, *model])  # fmt: skip
        summary = json.loads((tmp / "out" / "stream.json").read_text())
        frames = sorted(str(p) for p in (tmp / "frames").glob("*.png"))
        size = list(np.asarray(Image.open(frames[0])).shape[:2])
        transfer = child(["transfer", "--support", "knife", *frames, "--out", str(tmp / "transfer"), *lib, *model])
    n = args.frames
    for r in (stream, transfer):
        r["frames_per_s"] = round(n / r["seconds"], 3)
    stream["phases_s"] = {k: round(v, 3) for k, v in summary["seconds"].items()}
    stream["processed"], stream["messages"] = summary["processed"], summary["messages"]
    sec = summary["seconds"]
    bag = sec["index"] + sec["write"] + sec["frames"] - sec["scene"]  # reading, decoding, writing: the bag's own
    stream["bag_seconds"] = round(bag, 3)
    stream["bag_share"] = round(bag / stream["seconds"], 4)
    report = {
        "frames": n,
        "size": size,
        "backbone": args.backbone,
        "weights": args.weights,
        "weights_used": summary["run"]["provenance"].get("weights"),
        "config": args.config,
        "stream": stream,
        "transfer": transfer,
        "stream_over_transfer": round(stream["seconds"] / transfer["seconds"], 3),
        "load_start": load,
        "load_end": os.getloadavg()[0],
        "machine": machine(),
    }
    emit(report, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
