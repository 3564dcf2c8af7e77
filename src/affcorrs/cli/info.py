"""``affcorrs info``: what a bug report needs -- versions, the machine, what ``auto`` picks here,
the installed weights and the library.  It downloads nothing and loads no model."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import backbones
from ..backbones.registry import installed_weights
from ..backbones.runtime import (
    ISA_FLAGS,
    RUNTIME_EXTRAS,
    cpu_description,
    native_bf16,
    resolve_precision,
    resolve_runtime,
    runtime_versions,
)
from ..backbones.weights import ENV_WEIGHTS, SHA256_RECORD, cache_root, sha256_remembered
from ..errors import LibraryError
from ..library.store import Library, default_library_dir
from ..provenance import __version__
from ..threads import wait_policy
from .library import add_library_arg

#: the keys of ``affcorrs info --json`` and what each holds (the command's help lists them)
JSON_KEYS: dict[str, str] = {
    "affcorrs": "affcorrs' version (str)",
    "python": "Python's version (str)",
    "torch": "torch's version (str)",
    "numpy": "numpy's version (str)",
    "system": "platform.platform() (str)",
    "cpu": "model (str or null), cores (int), isa ({flag: bool} for "
    + ", ".join(ISA_FLAGS)
    + "), isa_source (/proc/cpuinfo or torch), torch_capability (str), torch_isa ({flag: bool})",
    "threads": "torch.get_num_threads() (int)",
    "wait_policy": "policy (str: PASSIVE, ACTIVE or libgomp's default), set_by (user, affcorrs or nobody): how "
    "torch's idle OpenMP threads wait (affcorrs.threads)",
    "cuda": "available (bool), torch_cuda (str or null: the CUDA torch was built for), devices "
    "([{index, name, bf16_native}])",
    "precision_auto": "{device: {requested, used, device, why}}: what precision auto resolves to on the "
    "CPU and on each CUDA device",
    "runtime_auto": "{backbone: {requested, used, why, version}}: what runtime auto resolves to on the CPU "
    "for each backbone (at the precision auto picks there)",
    "runtimes": "{runtime: version (str) or null: not installed, with the extra that installs it}",
    "backbones": "[{name, installed (bool or null: unknown builder), files ([{path, bytes, sha256 (str or "
    "null), sha256_remembered (bool)}]), fix (str or null: how to install them)}]",
    "weights_env": f"${ENV_WEIGHTS} (str or null)",
    "library": "path (str), exists (bool), entries (int or null), bytes (int or null: the sizes of its "
    "files), error (str or null)",
    "seconds": "how long gathering this took (float)",
}


def add_info_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``affcorrs info``."""
    p = sub.add_parser(
        "info",
        help="print versions, the machine, what auto picks here, installed weights and the library (bug reports)",
        description="What a bug report needs: the versions of affcorrs, Python, torch and numpy; the CPU "
        "(model, ISA flags from /proc/cpuinfo and as torch detects them), torch's threads and CUDA devices; "
        "the precision and runtime `auto` picks here; every backbone whose weights are installed, with "
        "the sha256 of each file; the library's folder, entries and size. Downloads nothing, loads no "
        "model. Hashing reads each installed weights file once (a few seconds for the offline wheels, "
        "longer for a multi-GB file); the digests are remembered in "
        f"{cache_root() / SHA256_RECORD} and reused while a file's size and mtime stay the same "
        "(--no-hash skips hashing).",
        epilog="--json keys: " + "; ".join(f"{k}: {v}" for k, v in JSON_KEYS.items()),
    )
    p.add_argument("--json", action="store_true", help="print one JSON object (keys below) instead of text")
    p.add_argument("--no-hash", action="store_true", help="do not compute the weights files' sha256")
    add_library_arg(p)
    p.set_defaults(func=cmd_info)


def gather(library: str | os.PathLike | None = None, hash_weights: bool = True) -> dict[str, Any]:
    """Everything ``affcorrs info`` prints, as :data:`JSON_KEYS` describes it."""
    t0 = time.perf_counter()
    cpu = {**cpu_description(), "cores": os.cpu_count()}
    cuda = _cuda()
    precision = {"cpu": resolve_precision("auto", "cpu").to_dict()}
    for d in cuda["devices"]:
        precision[f"cuda:{d['index']}"] = resolve_precision("auto", f"cuda:{d['index']}").to_dict()
    return {
        "affcorrs": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "system": platform.platform(),
        "cpu": cpu,
        "threads": torch.get_num_threads(),
        "wait_policy": wait_policy(),
        "cuda": cuda,
        "precision_auto": precision,
        "runtime_auto": {
            n: resolve_runtime("auto", n, precision=precision["cpu"]["used"]).to_dict() for n in backbones.available()
        },
        "runtimes": runtime_versions(),
        "backbones": [_backbone(n, hash_weights) for n in backbones.available()],
        "weights_env": os.environ.get(ENV_WEIGHTS) or None,
        "library": library_state(library),
        "seconds": round(time.perf_counter() - t0, 3),
    }


def _cuda() -> dict[str, Any]:
    available = bool(torch.cuda.is_available())
    devices = []
    if available:
        for i in range(torch.cuda.device_count()):
            devices.append(
                {"index": i, "name": torch.cuda.get_device_name(i), "bf16_native": native_bf16(f"cuda:{i}")[0]}
            )
    return {"available": available, "torch_cuda": torch.version.cuda, "devices": devices}


def _backbone(name: str, hash_weights: bool) -> dict[str, Any]:
    spec = backbones.get_spec(name)
    found = installed_weights(name)
    files = []
    for f in found or ():
        digest, remembered = sha256_remembered(f) if hash_weights else (None, False)
        files.append({"path": str(f), "bytes": f.stat().st_size, "sha256": digest, "sha256_remembered": remembered})
    return {
        "name": name,
        "installed": None if found is None else bool(found),
        "files": files,
        "fix": None if found or not spec.weight_sources else "one of: " + " | ".join(spec.weight_sources),
    }


def library_state(library: str | os.PathLike | None = None) -> dict[str, Any]:
    """The library folder (``--library``, else :func:`~affcorrs.library.store.default_library_dir`):
    whether it exists, its entries and the bytes of its files.  Nothing is created: a folder
    without the library's index is reported, neither opened nor walked."""
    root = Path(library).expanduser() if library is not None else default_library_dir()
    out: dict[str, Any] = {"path": str(root), "exists": root.is_dir(), "entries": None, "bytes": None, "error": None}
    if not root.is_dir():
        return out
    if not (root / "index.sqlite").is_file():
        out["error"] = "not a library: no index.sqlite in it"
        return out
    out["bytes"] = _tree_bytes(root)
    try:
        out["entries"] = len(Library(root).names())
    except LibraryError as exc:
        out["error"] = exc.message
    return out


def _tree_bytes(root: Path) -> int:
    """The sizes of the regular files under ``root`` (symbolic links not followed)."""
    total = 0
    for d, _, names in os.walk(root):
        for n in names:
            try:
                st = os.lstat(os.path.join(d, n))
            except OSError:
                continue
            if not os.path.islink(os.path.join(d, n)):
                total += st.st_size
    return total


def _mb(n: int | None) -> str:
    return "?" if n is None else f"{n / 2**20:.1f} MB"


def format_text(info: dict[str, Any]) -> str:
    """The human-readable report of :func:`gather`'s answer."""
    cpu = info["cpu"]
    isa = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in cpu["isa"].items())
    lines = [
        f"affcorrs   {info['affcorrs']} (python {info['python']}, torch {info['torch']}, numpy {info['numpy']})",
        f"system     {info['system']}",
        f"cpu        {cpu['model'] or 'unknown'} ({cpu['cores']} cores)",
        f"isa        {isa} (from {cpu['isa_source']}); torch's CPU capability {cpu['torch_capability']}",
        f"threads    {info['threads']} (torch), waiting {info['wait_policy']['policy']} "
        f"(set by {info['wait_policy']['set_by']})",
    ]
    cuda = info["cuda"]
    if cuda["devices"]:
        lines += [f"cuda       {d['index']}: {d['name']}" for d in cuda["devices"]]
    else:
        lines.append(f"cuda       not available (torch built for CUDA {cuda['torch_cuda'] or 'none'})")
    for dev, p in info["precision_auto"].items():
        lines.append(f"precision  auto -> {p['used']} on {dev}: {p['why']}")
    rts = ", ".join(
        f"{k} {v}" if v else f"{k} not installed (pip install 'affcorrs[{RUNTIME_EXTRAS[k][1]}]')"
        for k, v in info["runtimes"].items()
    )
    lines.append(f"runtimes   {rts}")
    picks: dict[str, list[str]] = {}
    for name, r in info["runtime_auto"].items():
        picks.setdefault(f"{r['used']}: {r['why']}", []).append(name)
    for pick, names in picks.items():
        lines.append(f"runtime    auto -> {pick} ({', '.join(names)})")
    lines.append("backbones")
    for b in info["backbones"]:
        if b["installed"] is None:
            lines.append(f"  {b['name']:20s} unknown (its builder does not say where its weights are)")
        elif not b["installed"]:
            lines.append(f"  {b['name']:20s} not installed: {b['fix']}")
        else:
            for i, f in enumerate(b["files"]):
                sha = f"sha256 {f['sha256']}" if f["sha256"] else "sha256 not computed (--no-hash)"
                head = f"{b['name']:20s} installed:" if i == 0 else f"{'':20s} and"
                lines.append(f"  {head} {f['path']} ({_mb(f['bytes'])}, {sha})")
    if info["weights_env"]:
        lines.append(f"weights    ${ENV_WEIGHTS} = {info['weights_env']}")
    lib = info["library"]
    if not lib["exists"]:
        state = "not created yet"
    elif lib["error"]:
        state = lib["error"] if lib["bytes"] is None else f"{lib['error']} ({_mb(lib['bytes'])})"
    else:
        state = f"{lib['entries']} entries, {_mb(lib['bytes'])}"
    lines.append(f"library    {lib['path']}: {state}")
    return "\n".join(lines)


def cmd_info(args: argparse.Namespace) -> int:
    info = gather(getattr(args, "library", None), hash_weights=not args.no_hash)
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_text(info))
    return 0
