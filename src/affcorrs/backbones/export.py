"""The backbone forward exported once as an fp32 ONNX graph and run on ONNX Runtime or OpenVINO.

:func:`attach` gives a built backbone a :class:`GraphRunner` for the runtime
:func:`~.runtime.resolve_runtime` chose.  The backbone calls it with a description of the outputs
it wants (``what``) and its input; the graph of each ``what`` is:

* ``vgg16_hed``: the conv stack from the normalised image ``(B, 3, H, W)`` to the deepest
  requested conv, the post-ReLU maps of the requested convs (pooling as ``nn.MaxPool2d`` with
  the backbone's ceil mode: the same maxima as :class:`.vgg.MaxPool2x2`, in an op whose
  output size follows a dynamic input size);
* the ViTs: the blocks from the tokens after the position embedding ``(B, N, D)`` (the
  embedding stays in torch: it resamples the position embedding per grid) to the facet of the
  requested blocks, the CLS-attention saliency of the last block and the class token, as asked.

Batch and spatial sizes are dynamic axes, so one graph serves every input shape (crops
included).  Graphs are kept in ``$AFFCORRS_CACHE/graphs`` (:func:`graphs_dir`, beside the
feature cache), one ``.onnx`` file per key -- backbone, weights sha256, outputs, runtime and its
version, torch's version, the graph format -- written atomically beside a JSON sidecar holding
the key's material and the file's sha256.  The cache is not trusted: a sidecar that does not
parse or name this key, a file of another size or digest, a file the runtime cannot load is
exported again, with a warning.

On its first use in a process each graph is checked against torch fp32 on that input: the
largest relative difference ``max |a - b| / max |a|`` over its outputs must be at most
:data:`TOLERANCE`; a cached graph over it is exported again, and a fresh one over it is a
ConfigError (use ``--runtime torch``).  Every check's difference goes into the provenance.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, InputError
from ..inputs import MAX_JSON_BYTES, read_file
from ..outputs import write_bytes_atomic
from .concat import ConcatBackbone
from .runtime import RuntimeChoice, runtime_module
from .vgg import FEATURE_INDICES, MaxPool2x2, VGGBackbone
from .vit import ViTBackbone
from .weights import cache_root, sha256_file

log = logging.getLogger(__name__)
_M = TypeVar("_M", bound=nn.Module)

__all__ = [
    "GRAPH_FORMAT",
    "OPSET",
    "TOLERANCE",
    "GraphRunner",
    "attach",
    "graph_provenance",
    "graphs_dir",
    "relative_difference",
]

#: the largest relative difference ``max |a - b| / max |a|`` an exported graph's output may
#: have from torch fp32 on the same input (fp32 kernels that sum in another order differ by a
#: few units in the last place of the largest value)
TOLERANCE = 1e-4
#: the ONNX opset the graphs are exported in (LayerNormalization is an op from 17)
OPSET = 17
#: the layout of the graphs and sidecars here; part of every key
GRAPH_FORMAT = 1
_SIDECAR_MAX = MAX_JSON_BYTES


def graphs_dir() -> Path:
    """Where exported graphs are kept: ``$AFFCORRS_CACHE`` (else ``~/.cache/affcorrs``) ``/graphs``."""
    return cache_root() / "graphs"


def relative_difference(a: tuple[torch.Tensor, ...], b: tuple[torch.Tensor, ...]) -> float:
    """The largest over the output pairs of ``max |a - b| / max |a|`` (0 for an all-zero ``a``
    equal to ``b``; inf for another number of outputs, outputs of different shapes or a
    non-finite difference)."""
    if len(a) != len(b):
        return float("inf")
    worst = 0.0
    for x, y in zip(a, b, strict=True):
        if tuple(x.shape) != tuple(y.shape):
            return float("inf")
        x, y = x.float(), y.float()
        diff = float((x - y).abs().max()) if x.numel() else 0.0
        scale = float(x.abs().max()) if x.numel() else 0.0
        rel = diff / scale if scale > 0 else (0.0 if diff == 0 else float("inf"))
        if not np.isfinite(rel):
            return float("inf")
        worst = max(worst, rel)
    return worst


# --------------------------------------------------------------------------- the graphs


class _VGGGraph(nn.Module):
    """The conv stack of a :class:`.vgg.VGGBackbone` to its deepest conv of ``layers`` (sorted),
    returning each of their post-ReLU maps ``(B, C, H / 2**k, W / 2**k)``."""

    def __init__(self, net: VGGBackbone, layers: tuple[int, ...]) -> None:
        super().__init__()
        taps = [FEATURE_INDICES[ly] + 1 for ly in layers]  # the ReLU after each conv
        mods: list[nn.Module] = []
        for mod in list(net.features)[: max(taps) + 1]:
            if isinstance(mod, MaxPool2x2):
                mod = nn.MaxPool2d(2, 2, ceil_mode=mod.ceil_mode)
            elif isinstance(mod, nn.ReLU):
                mod = nn.ReLU()
            mods.append(mod)
        self.features = nn.ModuleList(mods)
        self.taps = taps

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = []
        for i, mod in enumerate(self.features):
            x = mod(x)
            if i in self.taps:
                out.append(x)
        return tuple(out)


class _ViTGraph(nn.Module):
    """The blocks of a :class:`.vit.ViTBackbone` from the embedded tokens (``ViTBackbone.blocks_forward``)."""

    def __init__(self, net: ViTBackbone, what: tuple) -> None:
        super().__init__()
        self.net, self.what = net, what

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.net.blocks_forward(tokens, *self.what[1:])


@dataclass(frozen=True)
class _Part:
    """One backbone a runner serves: its registry name, the module and what identifies its weights."""

    name: str
    net: nn.Module
    weights_id: str


def _weights_id(net: nn.Module) -> str:
    """The sha256 of the weights file the backbone was built from (and of its conversion), else of
    its parameters' bytes (random weights, a backbone built from tensors)."""
    info = getattr(net, "weights", None)
    sha = getattr(info, "sha256", None)
    if isinstance(sha, str) and sha:
        conv = getattr(info, "converted_sha256", None)
        return f"file:{sha}" + (f"+{conv}" if conv else "")
    h = hashlib.sha256()
    for k, v in net.state_dict().items():
        h.update(k.encode())
        h.update(str(v.dtype).encode())
        h.update(str(tuple(v.shape)).encode())
        h.update(v.detach().contiguous().cpu().numpy().tobytes())
    return f"params:{h.hexdigest()}"


def _graph_module(net: nn.Module, what: tuple) -> nn.Module:
    if isinstance(net, VGGBackbone):
        return _VGGGraph(net, what[1])
    if isinstance(net, ViTBackbone):
        return _ViTGraph(net, what)
    raise TypeError(f"no graph export for {type(net).__name__}")


def _layout(net: nn.Module) -> dict[str, Any]:
    """What, besides the weights, shapes the graph: the architecture."""
    if isinstance(net, VGGBackbone):
        return {"kind": "vgg", "channels": list(net.channels), "convention": net.convention,
                "ceil_pool": any(getattr(m, "ceil_mode", False) for m in net.features)}  # fmt: skip
    assert isinstance(net, ViTBackbone)
    m = net.model
    return {"kind": "vit", "depth": len(m.blocks), "dim": int(m.embed_dim), "heads": net.num_heads,
            "prefix": net.num_prefix, "layerscale": not isinstance(m.blocks[0].ls1, nn.Identity)}  # fmt: skip


def _export(module: nn.Module, sample: torch.Tensor, n_out: int, spatial: bool) -> bytes:
    """``module`` traced on ``sample`` into ONNX bytes, the batch and spatial axes dynamic."""
    axes_in = {0: "batch", 2: "height", 3: "width"} if spatial else {0: "batch", 1: "tokens"}
    names = [f"out{i}" for i in range(n_out)]
    dyn: dict[str, dict[int, str]] = {"x": axes_in}
    for i, n in enumerate(names):
        dyn[n] = {0: "batch", 1: f"d{i}_1", 2: f"d{i}_2", 3: f"d{i}_3"} if spatial else {0: "batch", 1: f"d{i}_1"}
    buf = io.BytesIO()
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on shapes read as Python numbers
        torch.onnx.export(module, (sample,), buf, dynamo=False, input_names=["x"], output_names=names,
                          dynamic_axes=dyn, opset_version=OPSET, do_constant_folding=True)  # fmt: skip
    return buf.getvalue()


# --------------------------------------------------------------------------- the runtimes


class _Session:
    """A loaded graph on one runtime: ``session(x)`` -> its outputs as float32 tensors."""

    def __init__(self, runtime: str, path: Path) -> None:
        mod = runtime_module(runtime)
        threads = max(1, torch.get_num_threads())
        self.runtime = runtime
        if runtime == "onnxruntime":
            opts = mod.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.log_severity_level = 3
            self._sess = mod.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        else:
            core = mod.Core()
            config = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": threads}
            self._compiled = core.compile_model(core.read_model(str(path)), "CPU", config)
            self._lock = threading.Lock()

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        arr = np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())
        if self.runtime == "onnxruntime":
            outs = self._sess.run(None, {"x": arr})
        else:
            with self._lock:  # a compiled model's own infer request serves one call at a time
                res = self._compiled(arr)
                outs = [np.array(res[o], copy=True) for o in self._compiled.outputs]
        return tuple(torch.from_numpy(np.asarray(o, dtype=np.float32)) for o in outs)


@dataclass
class _Graph:
    session: _Session
    record: dict[str, Any]


class GraphRunner:
    """Runs the exported graphs of one backbone on one graph runtime (a :class:`~.runtime.ForwardRunner`).

    Args:
        net: the backbone (fp32; a :class:`.vgg.VGGBackbone` or :class:`.vit.ViTBackbone`).
        name: its registry name.
        choice: the runtime (its ``used`` is ``onnxruntime`` or ``openvino``).
        cache: the graphs' folder (default :func:`graphs_dir`, read when a graph is first needed).

    Attributes:
        exports: how many graphs this runner exported (a cached graph is not exported again).
    """

    def __init__(self, net: nn.Module, name: str, choice: RuntimeChoice, cache: Path | None = None) -> None:
        if getattr(net, "precision", "fp32") != "fp32":
            raise ConfigError(
                f"runtime {choice.used} computes in fp32 and {name} is built in {net.precision}",
                f"use --precision fp32 (or auto) with --runtime {choice.used}, or --runtime torch",
            )
        self.choice = choice
        self.part = _Part(name, net, _weights_id(net))
        self._cache = cache
        self._graphs: dict[tuple, _Graph] = {}
        self._lock = threading.Lock()
        self.exports = 0

    @property
    def cache(self) -> Path:
        return self._cache if self._cache is not None else graphs_dir()

    def __call__(
        self, what: tuple, x: torch.Tensor, reference: Callable[[torch.Tensor], tuple[torch.Tensor, ...]]
    ) -> tuple[torch.Tensor, ...]:
        g = self._graphs.get(what)
        if g is not None:
            return g.session(x)
        with self._lock:  # one export (and check) per graph, however many threads ask for it
            g = self._graphs.get(what)
            if g is not None:
                return g.session(x)
            g, outs = self._first_use(what, x, reference)
            self._graphs[what] = g
        return outs

    def provenance(self) -> list[dict[str, Any]]:
        """Each graph used so far: its outputs, file, whether it came from the cache, and its check
        against torch fp32 (``max_rel_diff``, ``tolerance``, the ``input_shape`` checked on)."""
        return [g.record for g in self._graphs.values()]

    # -- keys and files

    def material(self, what: tuple) -> dict[str, Any]:
        """What the graph of ``what`` depends on: its key is the sha256 of this (as sorted JSON)."""
        return {
            "format": GRAPH_FORMAT,
            "backbone": self.part.name,
            "weights": self.part.weights_id,
            "layout": _layout(self.part.net),
            "outputs": json.loads(json.dumps(what)),
            "shape": "dynamic",
            "runtime": self.choice.used,
            "runtime_version": self.choice.version,
            "torch": str(torch.__version__),
            "opset": OPSET,
        }

    def _paths(self, material: dict[str, Any]) -> tuple[str, Path, Path]:
        key = hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()
        stem = f"{self.part.name}-{self.choice.used}-{key[:24]}"
        return key, self.cache / f"{stem}.onnx", self.cache / f"{stem}.json"

    def _cached(self, key: str, material: dict[str, Any], path: Path, sidecar: Path) -> _Session | None:
        """The cached graph of ``key`` loaded, or None (with a warning when a file is there but unfit)."""
        if not sidecar.exists() and not path.exists():
            return None
        why = None
        try:
            meta = json.loads(read_file(sidecar, "graph sidecar", max_bytes=_SIDECAR_MAX))
            if not isinstance(meta, dict) or meta.get("key") != key or meta.get("material") != material:
                why = "its sidecar names another graph"
            elif not path.is_file() or path.stat().st_size != meta.get("bytes"):
                why = "the graph file is missing or of another size"
            elif sha256_file(path) != meta.get("sha256"):
                why = "the graph file's sha256 is not the sidecar's"
        except (InputError, ValueError, OSError) as exc:
            why = f"its sidecar cannot be read ({type(exc).__name__})"
        if why is None:
            try:
                return _Session(self.choice.used, path)
            except ConfigError:
                raise
            except Exception as exc:  # noqa: BLE001 - any loader failure is the file's
                why = f"{self.choice.used} cannot load it ({str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})"
        log.warning("cached graph %s is not usable (%s): exporting it again", path, why)
        return None

    def _build(self, what: tuple, x: torch.Tensor, key: str, material: dict, path: Path, sidecar: Path) -> _Session:
        """Export the graph of ``what`` (traced on an input of ``x``'s shape), write it and its
        sidecar atomically, and load it."""
        log.info("exporting the %s graph of %s for %s (once; cached in %s)", self.choice.used, self.part.name,
                 what, self.cache)  # fmt: skip
        module = _graph_module(self.part.net, what).eval()
        with torch.inference_mode(False):
            sample = torch.rand(tuple(x.shape), generator=torch.Generator().manual_seed(0))
        data = _export(module, sample, _n_outputs(self.part.net, what), spatial=x.ndim == 4)
        self.exports += 1
        write_bytes_atomic(path, data)
        meta = {"key": key, "material": material, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        write_bytes_atomic(sidecar, json.dumps(meta, indent=1, sort_keys=True).encode())
        return _Session(self.choice.used, path)

    def _first_use(
        self, what: tuple, x: torch.Tensor, reference: Callable[[torch.Tensor], tuple[torch.Tensor, ...]]
    ) -> tuple[_Graph, tuple[torch.Tensor, ...]]:
        material = self.material(what)
        key, path, sidecar = self._paths(material)
        session = self._cached(key, material, path, sidecar)
        with torch.inference_mode():
            ref = tuple(t.float() for t in reference(x))
        outs: tuple[torch.Tensor, ...] | None = None
        if session is not None:
            try:
                outs = session(x)
            except Exception as exc:  # noqa: BLE001 - a graph that loads but does not run is the file's
                log.warning("cached graph %s does not run (%s): exporting it again", path, type(exc).__name__)
                session = None
        from_cache = session is not None
        if session is None or outs is None:
            session = self._build(what, x, key, material, path, sidecar)
            outs = session(x)
        diff = relative_difference(ref, outs)
        if diff > TOLERANCE and from_cache:
            log.warning("cached graph %s differs from torch by %.3g (tolerance %g): exporting it again", path, diff,
                        TOLERANCE)  # fmt: skip
            session, from_cache = self._build(what, x, key, material, path, sidecar), False
            outs = session(x)
            diff = relative_difference(ref, outs)
        if diff > TOLERANCE:
            raise ConfigError(
                f"the {self.choice.used} graph of {self.part.name} differs from torch fp32 by {diff:.3g} "
                f"(largest relative difference; the tolerance is {TOLERANCE:g})",
                "use --runtime torch (config runtime: torch), and please report this with `affcorrs info`",
            )
        record = {
            "backbone": self.part.name,
            "outputs": material["outputs"],
            "file": path.name,
            "from_cache": from_cache,
            "check": {"max_rel_diff": diff, "tolerance": TOLERANCE, "input_shape": list(x.shape)},
        }
        log.info("%s graph of %s: largest relative difference from torch fp32 %.3g", self.choice.used,
                 self.part.name, diff)  # fmt: skip
        return _Graph(session, record), outs


def _n_outputs(net: nn.Module, what: tuple) -> int:
    if isinstance(net, VGGBackbone):
        return len(what[1])
    _, want, _facet, saliency, _heads, cls = what
    return len(want) + int(saliency) + int(cls)


# --------------------------------------------------------------------------- attaching


def attach(net: _M, name: str, choice: RuntimeChoice, cache: Path | None = None) -> _M:
    """Give backbone ``net`` (registry name ``name``) the runtime ``choice``: a :class:`GraphRunner`
    in its ``runner`` for a graph runtime (both parts of a :class:`.concat.ConcatBackbone`), none for
    torch.  The choice is kept in ``net.runtime_choice``.

    Raises:
        ConfigError: a graph runtime for a backbone that has no graph export here, or one not in fp32.
    """
    net.runtime_choice = choice  # type: ignore[assignment]
    if isinstance(net, ConcatBackbone):
        for part_name, part in zip(net.spec.extra["parts"], (net.vgg, net.vit), strict=True):
            attach(part, part_name, choice, cache)
        return net
    if choice.used == "torch":
        if hasattr(net, "runner"):
            net.runner = None
        return net
    if not isinstance(net, (VGGBackbone, ViTBackbone)):
        raise ConfigError(
            f"runtime {choice.used} has no graph export for backbone {name} ({type(net).__name__})",
            "use --runtime torch (or auto) for it",
        )
    net.runner = GraphRunner(net, name, choice, cache)
    return net


def graph_provenance(net: object) -> list[dict[str, Any]]:
    """The graphs ``net``'s runners have used (:meth:`GraphRunner.provenance`; both parts of a concat)."""
    parts = (net.vgg, net.vit) if isinstance(net, ConcatBackbone) else (net,)
    out: list[dict[str, Any]] = []
    for p in parts:
        runner = getattr(p, "runner", None)
        if isinstance(runner, GraphRunner):
            out += runner.provenance()
    return out
