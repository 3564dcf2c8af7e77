"""A real uvicorn server in a thread on a free 127.0.0.1 port (service and browser tests)."""

from __future__ import annotations

import base64
import contextlib
import io
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
from PIL import Image


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running(app, **options) -> Iterator[str]:
    """Serve ``app`` on 127.0.0.1:<free port> (``options``: more ``uvicorn.Config`` arguments,
    e.g. ``affcorrs.serve.server.uvicorn_options(limits)``); yields the base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", **options))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.time() + 30
    while not server.started and time.time() < deadline:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        t.join(timeout=10)


def b64png(arr: np.ndarray) -> str:
    """Base64 PNG of an ``(H, W, 3)`` uint8 image, an ``(H, W)`` bool mask or uint16 depth."""
    a = np.asarray(arr)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def unpng(text: str) -> np.ndarray:
    """Array of a base64 PNG."""
    if text.startswith("data:"):
        text = text.split(",", 1)[1]
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(text))))
