"""Small library supports for the library and service tests."""

from __future__ import annotations

import json
import os
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from helpers.scenes import make_scene

#: the tiny ViT's config: 64 px, stride 8, no CRF, fp32 (fast and deterministic)
TINY_CONFIG = {"load_size": 64, "stride": 8, "crf": False, "precision": "fp32"}


def write_pngs(folder: Path) -> dict[str, Path]:
    """A support (mug) and a shifted target as PNG files: ``support``, ``grasp``, ``body``, ``target``."""
    folder.mkdir(parents=True, exist_ok=True)
    img, parts = make_scene(0)
    tgt, _ = make_scene(6, seed=1)
    out = {
        "support": folder / "support.png",
        "target": folder / "target.png",
        "grasp": folder / "grasp.png",
        "body": folder / "body.png",
    }
    Image.fromarray(img).save(out["support"])
    Image.fromarray(tgt).save(out["target"])
    for k in ("grasp", "body"):
        Image.fromarray(parts[k].astype(np.uint8) * 255).save(out[k])
    return out


def add_mug(lib, name: str = "mug", **kw):
    """Add the generated mug (parts grasp and body) to ``lib``; returns the entry."""
    img, parts = make_scene(0)
    return lib.add(name, img, parts, cls="mug", **kw)


def camera_dict() -> dict:
    return {"fx": 100.0, "fy": 100.0, "cx": 63.5, "cy": 47.5, "depth_scale": 0.001, "pose": None}


def depth_mm(h: int = 96, w: int = 128) -> np.ndarray:
    """A tilted plane 0.6-0.7 m, uint16 millimetres."""
    yy = np.mgrid[0:h, 0:w][0]
    return (600 + yy).astype(np.uint16)


def dump_json(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj))
    return path


def start_forked(op: Callable[[], object]) -> int:
    """Run ``op`` in a forked child process (another process on the same library files, with the
    modules already imported: no interpreter start); its pid. The child exits 0 when ``op``
    returns, 1 when it raises (the traceback on stderr), or with the code ``op`` passes to
    ``os._exit``; it never returns into pytest."""
    pid = os.fork()
    if pid == 0:
        code = 0
        try:
            op()
        except BaseException:  # noqa: BLE001 - reported to the parent as the exit code
            traceback.print_exc()
            code = 1
        finally:
            os._exit(code)
    return pid


def wait_forked(pid: int) -> int:
    """The exit code of a child of :func:`start_forked`, once it has exited."""
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


def poll_forked(pid: int) -> int | None:
    """The exit code of a child of :func:`start_forked`; None while it runs."""
    done, status = os.waitpid(pid, os.WNOHANG)
    return os.waitstatus_to_exitcode(status) if done else None
