"""What a backbone's forward pass runs on: the precision ``auto`` stands for on this device,
the runtime ``auto`` stands for, and what the CPU computes natively.

:func:`resolve_precision` is the one place ``Config.precision`` is resolved; a model calls it
once, when it is built (:meth:`affcorrs.pipeline.AffCorrs.from_pretrained`), and keeps the
answer in its config, so every stamp, cache key and provenance names the precision used.
``auto`` takes bf16 only where the device computes it natively -- a CPU with AMX-BF16 or
AVX512-BF16 as torch reports it, a CUDA device that supports bf16 without emulation -- and
fp32 everywhere else: on a CPU without those instructions bf16 arithmetic is emulated, and
slower than fp32.  fp16 runs on CUDA only.

:func:`resolve_runtime` is the one place ``Config.runtime`` is resolved (``auto | torch |
onnxruntime | openvino``), and :func:`resolve_forward` resolves both keys together, as a model
is built.  The graph runtimes (:mod:`.export`) run an exported fp32 graph of the backbone on the
CPU; ``auto`` takes one only where :data:`AUTO_RULES` -- filled from ``bench/bench_runtime.py``'s
quiet measurements -- says it is the fastest on a CPU with that ISA, and torch everywhere else.
"""

from __future__ import annotations

import importlib
import logging
import platform
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Protocol

import torch

from ..config import PRECISIONS
from ..config import RUNTIMES as CONFIG_RUNTIMES
from ..errors import ConfigError

log = logging.getLogger(__name__)

AUTO = "auto"
#: the torch dtype each concrete precision computes in
DTYPES: Mapping[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
#: the CPU capabilities (torch's names, :func:`cpu_capabilities`) that compute bf16 natively
NATIVE_BF16_ISA = ("amx_bf16", "avx512_bf16")
#: the runtimes a backbone forward can run on (``Config.runtime`` without ``auto``)
RUNTIMES = tuple(r for r in CONFIG_RUNTIMES if r != AUTO)
#: each graph runtime: (the module it imports, the extra that installs it)
RUNTIME_EXTRAS: Mapping[str, tuple[str, str]] = {
    "onnxruntime": ("onnxruntime", "onnx"),
    "openvino": ("openvino", "openvino"),
}
#: the instruction sets a bug report names (``/proc/cpuinfo``'s flag names): the ones the
#: backbone's speed depends on
ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")
#: torch's capability name (:func:`cpu_capabilities`) of each of :data:`ISA_FLAGS`
_TORCH_ISA = {"avx2": "avx2", "avx512f": "avx512_f", "avx512_bf16": "avx512_bf16", "amx_tile": "amx_tile",
              "amx_bf16": "amx_bf16"}  # fmt: skip
CPUINFO = Path("/proc/cpuinfo")

__all__ = [
    "AUTO",
    "CPUINFO",
    "DTYPES",
    "ISA_FLAGS",
    "NATIVE_BF16_ISA",
    "AUTO_RULES",
    "AutoRule",
    "ForwardRunner",
    "PrecisionChoice",
    "RUNTIMES",
    "RUNTIME_EXTRAS",
    "RuntimeChoice",
    "backbone_precision",
    "cpu_capabilities",
    "cpu_capability",
    "cpu_description",
    "parse_cpuinfo",
    "native_bf16",
    "resolve_forward",
    "resolve_precision",
    "resolve_runtime",
    "runtime_module",
]


@dataclass(frozen=True)
class PrecisionChoice:
    """What a model's backbone computes in, and why.

    Attributes:
        requested: ``Config.precision`` as given (``auto | fp32 | bf16 | fp16``).
        used: what the forward pass computes in (``fp32 | bf16 | fp16``).
        device: the torch device it was resolved for (``cpu``, ``cuda``, ``cuda:1`` ...).
        why: one line on how ``used`` was chosen.
    """

    requested: str
    used: str
    device: str
    why: str

    def to_dict(self) -> dict[str, str]:
        return {"requested": self.requested, "used": self.used, "device": self.device, "why": self.why}


def cpu_capabilities() -> dict[str, object]:
    """The CPU's instruction sets as torch detects them (``torch.cpu.get_capabilities()``:
    ``{"avx2": True, "avx512_bf16": False, "amx_bf16": False, ...}``); on a torch without it,
    what its ISA helpers answer (``avx2``, ``avx512_f``, ``avx512_bf16``, ``amx_tile``)."""
    get = getattr(torch.cpu, "get_capabilities", None)
    if get is not None:
        return dict(get())
    helpers = {
        "avx2": "_is_avx2_supported",
        "avx512_f": "_is_avx512_supported",
        "avx512_bf16": "_is_avx512_bf16_supported",
        "amx_tile": "_is_amx_tile_supported",
    }
    out: dict[str, object] = {}
    for key, name in helpers.items():
        fn = getattr(torch.cpu, name, None)
        if fn is not None:
            out[key] = bool(fn())
    if out.get("amx_tile"):  # an older torch names the AMX tiles only; every AMX CPU has AMX-BF16
        out.setdefault("amx_bf16", True)
    return out


def cpu_capability() -> str:
    """The vector kernels torch dispatches to on this CPU (``torch.backends.cpu.get_cpu_capability()``:
    ``DEFAULT``, ``AVX2``, ``AVX512``, ``SVE256`` ...)."""
    return str(torch.backends.cpu.get_cpu_capability())


def parse_cpuinfo(text: str) -> tuple[str | None, frozenset[str]]:
    """The CPU model (``model name``) and instruction-set flags (``flags``; ARM's ``Features``)
    of the first processor listed in ``/proc/cpuinfo`` text; ``(None, frozenset())`` for what is
    not there."""
    model: str | None = None
    flags: frozenset[str] | None = None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip().lower()
        if key == "model name" and model is None:
            model = value.strip() or None
        elif key in ("flags", "features") and flags is None:
            flags = frozenset(value.split())
    return model, flags if flags is not None else frozenset()


def cpu_description(cpuinfo: Path | None = None) -> dict[str, object]:
    """This machine's CPU for a bug report or a benchmark record, from ``cpuinfo`` (default
    :data:`CPUINFO`) and torch.

    Returns:
        ``model`` (``/proc/cpuinfo``'s model name, else ``platform.processor()``, else None),
        ``isa`` (each of :data:`ISA_FLAGS` -> bool), ``isa_source`` (``/proc/cpuinfo``, or
        ``torch`` where that file cannot be read or lists no flags), ``torch_capability``
        (:func:`cpu_capability`) and ``torch_isa`` (each of :data:`ISA_FLAGS` -> what torch
        detects).
    """
    cpuinfo = CPUINFO if cpuinfo is None else cpuinfo
    try:
        model, flags = parse_cpuinfo(cpuinfo.read_text(errors="replace"))
    except OSError:
        model, flags = None, frozenset()
    caps = cpu_capabilities()
    torch_isa = {f: bool(caps.get(_TORCH_ISA[f], False)) for f in ISA_FLAGS}
    return {
        "model": model or platform.processor() or None,
        "isa": {f: f in flags for f in ISA_FLAGS} if flags else dict(torch_isa),
        "isa_source": str(cpuinfo) if flags else "torch",
        "torch_capability": cpu_capability(),
        "torch_isa": torch_isa,
    }


def native_bf16(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """Whether ``device`` computes bf16 natively, and the evidence.

    CPU: torch reports AMX-BF16 or AVX512-BF16 (:data:`NATIVE_BF16_ISA`).  CUDA:
    ``torch.cuda.is_bf16_supported(including_emulation=False)``.  Any other device: no.
    """
    dev = torch.device(device)
    if dev.type == "cpu":
        caps = cpu_capabilities()
        isa = [k for k in NATIVE_BF16_ISA if caps.get(k)]
        if isa:
            return True, f"the CPU computes bf16 natively ({', '.join(isa)})"
        return False, (
            f"the CPU has no native bf16 (torch's CPU capability {cpu_capability()}, no AMX-BF16 or AVX512-BF16): "
            "bf16 would be emulated, slower than fp32"
        )
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return False, "CUDA is not available"
        try:
            ok = bool(torch.cuda.is_bf16_supported(including_emulation=False))
        except TypeError:  # a torch whose check has no emulation path
            ok = bool(torch.cuda.is_bf16_supported())
        name = torch.cuda.get_device_name(dev)
        return ok, f"{name} {'supports' if ok else 'does not support'} bf16 natively"
    return False, f"no native-bf16 check for {dev.type} devices"


def resolve_precision(requested: str = AUTO, device: str | torch.device = "cpu") -> PrecisionChoice:
    """What ``Config.precision = requested`` computes in on ``device``.

    ``auto`` -> ``bf16`` when :func:`native_bf16` says so, else ``fp32``; ``fp32`` and ``bf16``
    as asked (bf16 on a CPU without it is emulated: allowed, with a warning); ``fp16`` on a
    CUDA device only.

    Raises:
        ConfigError: an unknown precision, or fp16 on a device that is not CUDA.
    """
    if requested not in PRECISIONS:
        raise ConfigError(
            f"precision must be one of {PRECISIONS}, got {requested!r}",
            "auto picks bf16 where the device computes it natively, else fp32; fp16 needs a CUDA device",
        )
    dev = torch.device(device)
    where = str(dev)
    if requested == "fp16":
        if dev.type != "cuda":
            raise ConfigError(
                f"precision fp16 runs on a CUDA device only, and this model runs on {where}",
                "use --precision auto (bf16 where the CPU computes it natively, else fp32), fp32 or bf16; "
                "or --device cuda",
            )
        return PrecisionChoice(requested, "fp16", where, "asked for")
    if requested == "fp32":
        return PrecisionChoice(requested, "fp32", where, "asked for")
    native, evidence = native_bf16(dev)
    if requested == "bf16":
        if not native:
            log.warning("precision bf16 on %s: %s (precision auto would take fp32)", where, evidence)
        return PrecisionChoice(requested, "bf16", where, f"asked for; {evidence}")
    return PrecisionChoice(requested, "bf16" if native else "fp32", where, evidence)


def backbone_precision(precision: str = AUTO) -> str:
    """The concrete precision a backbone is built with: ``auto`` resolved for the CPU (a
    backbone is built on the CPU; :meth:`affcorrs.pipeline.AffCorrs.from_pretrained` resolves
    for the model's device first and passes the answer), else ``precision`` itself.

    Raises:
        ConfigError: not one of :data:`affcorrs.config.PRECISIONS`.
    """
    if precision == AUTO:
        return resolve_precision(AUTO, "cpu").used
    if precision not in DTYPES:
        raise ConfigError(f"precision must be one of {PRECISIONS}, got {precision!r}", "use auto, fp32, bf16 or fp16")
    return precision


@dataclass(frozen=True)
class RuntimeChoice:
    """What a model's backbone forward runs on, and why.

    Attributes:
        requested: ``Config.runtime`` as given (``auto | torch | onnxruntime | openvino``).
        used: the runtime it runs on (one of :data:`RUNTIMES`).
        why: one line on how ``used`` was chosen.
        version: the version of the package of ``used`` (torch's for ``torch``).
    """

    requested: str
    used: str
    why: str
    version: str

    def to_dict(self) -> dict[str, str]:
        return {"requested": self.requested, "used": self.used, "why": self.why, "version": self.version}


@dataclass(frozen=True)
class AutoRule:
    """One row of :data:`AUTO_RULES`: on a CPU with every flag of ``isa``, ``auto`` runs
    ``backbone`` on ``runtime`` (when that runtime is installed).

    Attributes:
        backbone: a registry name (``vgg16_hed``, ``dinov2_vits14_focus`` ...), or ``*`` for any.
        isa: :data:`ISA_FLAGS` the CPU must have (``/proc/cpuinfo``'s names, :func:`cpu_description`).
        runtime: one of :data:`RUNTIMES`.
        source: the benchmark record that measured it faster than torch there.
    """

    backbone: str
    isa: tuple[str, ...]
    runtime: str
    source: str


#: what ``runtime: auto`` takes: a runtime ``bench/bench_runtime.py`` measured at least 10% faster
#: than torch for that backbone on a CPU with that ISA, and with which UMD_i's figures equal torch's
#: to three decimals.  The first row that matches the backbone and the CPU's ISA, and whose runtime
#: is installed, wins; torch when none does (docs/performance.md, "Runtimes")
AUTO_RULES: tuple[AutoRule, ...] = (
    AutoRule(
        "vgg16_hed",
        ("avx2",),
        "onnxruntime",
        "docs/results/runtime.json; UMD_i: docs/results/umdi_vgg16_hed_{intra,inter}_saliency_rt_onnxruntime.json",
    ),
)


class ForwardRunner(Protocol):
    """Runs part of a backbone's forward on a graph runtime (:class:`.export.GraphRunner`).

    ``runner(what, x, reference)``: the outputs of the graph that ``what`` names (a hashable
    description of the outputs, made by the backbone) on input ``x``; ``reference(x)`` computes
    the same outputs in torch fp32, to check the graph against on its first use.
    """

    choice: RuntimeChoice

    def __call__(
        self, what: tuple, x: torch.Tensor, reference: Callable[[torch.Tensor], tuple[torch.Tensor, ...]]
    ) -> tuple[torch.Tensor, ...]: ...


def runtime_module(name: str) -> ModuleType:
    """The package of graph runtime ``name`` (``onnxruntime`` / ``openvino``), imported.

    Raises:
        ConfigError: it is not installed (naming the extra that installs it).
    """
    module, extra = RUNTIME_EXTRAS[name]
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConfigError(
            f"runtime {name} needs the package {module}, which is not installed",
            f"pip install 'affcorrs[{extra}]' (or use --runtime torch, or auto)",
        ) from None


def runtime_version(name: str) -> str:
    """The version of runtime ``name``'s package (ConfigError naming the extra when it is missing)."""
    if name == "torch":
        return str(torch.__version__)
    mod = runtime_module(name)
    return str(getattr(mod, "__version__", None) or mod.get_version())


def runtime_versions(names: Iterable[str] = RUNTIMES) -> dict[str, str | None]:
    """Each runtime of ``names`` -> the version of its package, or None when it is not installed."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = runtime_version(name)
        except ConfigError:
            out[name] = None
    return out


def _installed(name: str) -> bool:
    try:
        runtime_module(name)
    except ConfigError:
        return False
    return True


def resolve_runtime(
    requested: str = AUTO,
    backbone: str = "*",
    device: str | torch.device = "cpu",
    precision: str = "fp32",
    isa: Mapping[str, bool] | None = None,
) -> RuntimeChoice:
    """The runtime a forward of ``backbone`` on ``device`` in ``precision`` runs on for
    ``Config.runtime = requested``.

    ``auto``: the first of :data:`AUTO_RULES` whose backbone matches, whose ISA flags the CPU has
    (``isa``, default :func:`cpu_description`'s) and whose runtime is installed; torch when
    none does, off the CPU, and for a precision other than fp32.  ``torch``: as asked.  A graph
    runtime: it must be installed, the device a CPU and the precision fp32 (the exported graphs
    compute in fp32).

    Raises:
        ConfigError: an unknown runtime; a graph runtime that is not installed (naming its extra),
            asked for off the CPU or in bf16 / fp16.
    """
    if requested != AUTO and requested not in RUNTIMES:
        raise ConfigError(
            f"runtime must be auto or one of {RUNTIMES}, got {requested!r}",
            "use auto (the fastest measured here), torch, onnxruntime or openvino",
        )
    dev = torch.device(device)
    if requested == "torch":
        return RuntimeChoice(requested, "torch", "asked for", runtime_version("torch"))
    if requested != AUTO:
        if dev.type != "cpu":
            raise ConfigError(
                f"runtime {requested} runs on the CPU only, and this model runs on {dev}",
                "use --runtime torch (or auto) on a GPU, or --device cpu",
            )
        if precision != "fp32":
            raise ConfigError(
                f"runtime {requested} computes in fp32, and precision {precision} was asked for",
                f"use --precision fp32 (or auto) with --runtime {requested}, or --runtime torch for {precision}",
            )
        return RuntimeChoice(requested, requested, "asked for", runtime_version(requested))
    if dev.type != "cpu":
        return RuntimeChoice(AUTO, "torch", f"the graph runtimes run on the CPU, and this model runs on {dev}",
                             runtime_version("torch"))  # fmt: skip
    if precision != "fp32":
        return RuntimeChoice(AUTO, "torch", f"precision {precision} runs in torch (the graph runtimes compute fp32)",
                             runtime_version("torch"))  # fmt: skip
    flags = cpu_description()["isa"] if isa is None else isa
    assert isinstance(flags, Mapping)
    skipped = []
    for rule in AUTO_RULES:
        if rule.backbone not in ("*", backbone) or not all(flags.get(f) for f in rule.isa):
            continue
        if not _installed(rule.runtime):
            skipped.append(rule.runtime)
            continue
        why = f"measured fastest for {rule.backbone} on a CPU with {', '.join(rule.isa) or 'any ISA'} ({rule.source})"
        return RuntimeChoice(AUTO, rule.runtime, why, runtime_version(rule.runtime))
    why = "no measurement (runtime.AUTO_RULES) finds a runtime faster than torch for this backbone on this CPU"
    if skipped:
        why = f"{', '.join(skipped)} would be faster here but is not installed (pip install 'affcorrs[onnx]' / [openvino])"
    return RuntimeChoice(AUTO, "torch", why, runtime_version("torch"))


def resolve_forward(
    precision: str = AUTO, runtime: str = AUTO, backbone: str = "*", device: str | torch.device = "cpu"
) -> tuple[PrecisionChoice, RuntimeChoice]:
    """``Config.precision`` and ``Config.runtime`` resolved together for a model of ``backbone``
    on ``device``: :func:`resolve_precision`, then :func:`resolve_runtime` for the precision
    used -- except that ``precision: auto`` with a graph runtime asked for is fp32 (what the
    graphs compute in).

    Raises:
        ConfigError: as the two do.
    """
    if precision == AUTO and runtime not in (AUTO, "torch") and torch.device(device).type == "cpu":
        if runtime not in RUNTIMES:
            resolve_runtime(runtime)  # the error naming the runtimes
        choice = PrecisionChoice(AUTO, "fp32", str(torch.device(device)), f"runtime {runtime} computes in fp32")
    else:
        choice = resolve_precision(precision, device)
    return choice, resolve_runtime(runtime, backbone, device, choice.used)
