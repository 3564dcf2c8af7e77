"""How ``affcorrs serve`` sheds load (a benchmark script, not a test).

Usage:
    python bench/service_load.py [--backbone dino_vits8] [--weights random|FILE] [--transfers 45]
        [--slow 1100] [--slow-every 5] [--slow-for 30] [--size 240x320] [--out FILE.json]
        [-- SERVE FLAGS...]

Starts ``affcorrs serve`` on a free 127.0.0.1 port with a temporary library holding one
generated support (anything after ``--`` goes to ``affcorrs serve``, e.g. ``--max-queue 8``),
then:

1. sends ``--transfers`` transfers at once and, while they run, ``GET /v1/supports`` every
   0.1 s: the transfers' statuses, the latencies of those answered 200, the ``Retry-After``
   values of those answered 503, and the latencies of ``/v1/supports``;
2. opens ``--slow`` connections sending one byte of a request head every ``--slow-every``
   seconds for ``--slow-for`` seconds: how many the server closed, and when.

Images are generated (no data needed).
"""

from __future__ import annotations

import argparse
import base64
import io
import os
import resource
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import httpx
import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import emit  # noqa: E402


def png(a: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def scene(h: int, w: int, shift: float) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[:h, :w]
    img = np.full((h, w, 3), 200, np.uint8)
    body = ((yy - h * 0.5) / (h * 0.22)) ** 2 + ((xx - w * (0.42 + shift)) / (w * 0.16)) ** 2 < 1
    handle = (np.abs(yy - h * 0.5) < h * 0.08) & (xx > w * (0.55 + shift)) & (xx < w * (0.7 + shift))
    img[body], img[handle] = (170, 50, 40), (40, 50, 170)
    return img, handle


def summary(xs: list[float]) -> dict:
    return {"n": len(xs), "median": statistics.median(xs), "max": max(xs)} if xs else {"n": 0}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def burst(url: str, n: int, body: dict) -> dict:
    results: list[tuple[int, float, str | None]] = []
    reads: list[float] = []
    done = threading.Event()

    def one() -> None:
        t0 = time.perf_counter()
        try:
            r = httpx.post(f"{url}/v1/transfer", json=body, timeout=600)
            results.append((r.status_code, time.perf_counter() - t0, r.headers.get("retry-after")))
        except httpx.HTTPError as exc:
            results.append((-1, time.perf_counter() - t0, type(exc).__name__))

    def poll() -> None:
        while not done.is_set():
            t0 = time.perf_counter()
            httpx.get(f"{url}/v1/supports", timeout=600)
            reads.append(time.perf_counter() - t0)
            time.sleep(0.1)

    threads = [threading.Thread(target=one) for _ in range(n)]
    poller = threading.Thread(target=poll)
    poller.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done.set()
    poller.join()
    statuses: dict[str, int] = {}
    for s, _, _ in results:
        statuses[str(s)] = statuses.get(str(s), 0) + 1
    return {
        "statuses": statuses,
        "latency_200_s": summary([t for s, t, _ in results if s == 200]),
        "latency_503_s": summary([t for s, t, _ in results if s == 503]),
        "retry_after_s": sorted({int(r) for s, _, r in results if s == 503 and r}),
        "supports_latency_s": summary(reads),
    }


def slowloris(port: int, n: int, every: float, duration: float) -> dict:
    head = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: " + b"a" * 4000
    socks, refused = [], 0
    for _ in range(n):
        try:
            socks.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        except OSError:
            refused += 1
    opened = time.monotonic()
    closed_at: dict[int, float] = {}
    sent = 0
    next_send = opened
    while time.monotonic() - opened < duration and len(closed_at) < len(socks):
        if time.monotonic() >= next_send:
            for i, s in enumerate(socks):
                if i not in closed_at:
                    try:
                        s.send(head[sent : sent + 1])
                    except OSError:
                        closed_at[i] = time.monotonic() - opened
            sent += 1
            next_send += every
        live = [s for i, s in enumerate(socks) if i not in closed_at]
        for s in select.select(live, [], [], 0.1)[0]:
            i = socks.index(s)
            try:
                if s.recv(65536):
                    continue
            except OSError:
                pass
            closed_at[i] = time.monotonic() - opened
    for s in socks:
        s.close()
    return {
        "connections": n,
        "refused_at_connect": refused,
        "closed_by_server": len(closed_at),
        "still_open_after_s": {"seconds": duration, "open": len(socks) - len(closed_at)},
        "closed_after_s": summary(list(closed_at.values())),
    }


def main() -> int:
    argv = sys.argv[1:]
    serve_flags = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="dino_vits8")
    ap.add_argument("--weights", default="random")
    ap.add_argument("--transfers", type=int, default=45)
    ap.add_argument("--slow", type=int, default=1100)
    ap.add_argument("--slow-every", type=float, default=5.0)
    ap.add_argument("--slow-for", type=float, default=30.0)
    ap.add_argument("--size", default="240x320")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    h, w = (int(x) for x in args.size.split("x"))
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)  # room for --slow sockets, here and in the server
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, args.slow + 256)), hard))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as lib:
        cmd = [sys.executable, "-m", "affcorrs.cli", "serve", "--port", str(port), "--library", lib]
        cmd += ["--backbone", args.backbone, "--weights", args.weights, *serve_flags]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 300
            while True:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"affcorrs serve did not start: {' '.join(cmd)}")
                try:
                    if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    time.sleep(0.2)
            img, grasp = scene(h, w, 0.0)
            r = httpx.post(
                f"{url}/v1/supports",
                json={"name": "mug", "image": png(img), "parts": {"grasp": png(grasp.astype(np.uint8) * 255)}},
                timeout=60,
            )
            r.raise_for_status()
            target = png(scene(h, w, 0.05)[0])
            body = {"support": "mug", "target": target, "overlay": False}
            httpx.post(f"{url}/v1/transfer", json=body, timeout=600).raise_for_status()  # warm: features cached
            report = {
                "command": cmd[2:],
                "health": httpx.get(f"{url}/healthz", timeout=10).json(),
                "burst": burst(url, args.transfers, body),
                "slowloris": slowloris(port, args.slow, args.slow_every, args.slow_for),
            }
        finally:
            proc.terminate()
            proc.wait(30)
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
