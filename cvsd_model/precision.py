"""Which arithmetic the network runs in: float32, or bfloat16 under torch.autocast.

`resolve_precision(name, device)` turns a requested precision ("auto", "float32", "bfloat16")
into a `PrecisionDecision`: the precision to run, one sentence saying why, and the hardware
facts the choice rested on. The cvsd backend (cvsd.precision) and the Stage-1 trainer use it.

"auto" picks bfloat16 only where the hardware runs it natively, since emulated bfloat16 is
slower than float32 (issue 14: a KITTI scan took 17.1-17.7 s in bfloat16 against 11.7 s in
float32 on an AVX-512 CPU without AVX512-BF16/AMX):

- CUDA: `torch.cuda.is_bf16_supported(including_emulation=False)` and compute capability
  >= 8.0 (Ampere and later; ROCm: the first test alone);
- CPU: the flags `amx_bf16` or `avx512_bf16` in /proc/cpuinfo (Linux). Elsewhere the flags
  are not read and "auto" stays float32 (set "bfloat16" explicitly on such a CPU).
  `torch.ops.mkldnn._is_mkldnn_bf16_supported()` is not used: it is True on any AVX-512 CPU,
  where oneDNN emulates bfloat16 (the signal that made issue 14).
- any other device type: float32.

The hardware facts come from `Probes` (injectable, so tests run anywhere); the real probes run
once per process and device (cached). Each distinct decision is logged once per process on the
logger "cvsd_model.precision": INFO for what "auto" picked, WARNING for an explicit "bfloat16"
on hardware that would emulate it.
"""
from __future__ import annotations

import functools
import logging
import platform
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

from cvsd_model.config import PRECISION_CHOICES

LOGGER = logging.getLogger("cvsd_model.precision")

#: The requested precisions: "auto", "float32", "bfloat16" (the cvsd.precision choices).
PRECISIONS = PRECISION_CHOICES
#: x86 CPU flags (Linux /proc/cpuinfo names) that mean native bfloat16 matmuls.
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")
#: Flags recorded with every CPU decision (and by bench/backbone.py).
RECORDED_CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")
#: Lowest CUDA compute capability with native bfloat16 (Ampere).
CUDA_BF16_CAPABILITY = (8, 0)
CPUINFO = "/proc/cpuinfo"


@dataclass(frozen=True)
class CpuFacts:
    """What the CPU probe found. `flags` is None where they could not be read (not Linux)."""

    model: str
    flags: frozenset[str] | None
    source: str  # where the flags came from, or why there are none
    machine: str = ""

    def flag_table(self) -> dict[str, bool | None]:
        """RECORDED_CPU_FLAGS -> present (None: unknown)."""
        return {f: (None if self.flags is None else f in self.flags) for f in RECORDED_CPU_FLAGS}


@dataclass(frozen=True)
class CudaFacts:
    """What the CUDA probe found for one device."""

    name: str
    capability: tuple[int, int]
    bf16_supported: bool  # torch.cuda.is_bf16_supported(including_emulation=False)
    hip: bool = False


def read_cpu_facts(cpuinfo: str = CPUINFO) -> CpuFacts:
    """The CPU's model name and flags from /proc/cpuinfo (Linux); flags None elsewhere."""
    machine = platform.machine()
    model = platform.processor() or machine
    system = platform.system()
    if system != "Linux":
        return CpuFacts(model, None, f"{system}: no {cpuinfo}, CPU flags not read", machine)
    try:
        with open(cpuinfo) as handle:
            text = handle.read()
    except OSError as exc:
        return CpuFacts(model, None, f"{cpuinfo} unreadable ({exc.strerror or exc})", machine)
    return parse_cpuinfo(text, machine=machine, source=cpuinfo, default_model=model)


def parse_cpuinfo(text: str, machine: str = "", source: str = CPUINFO, default_model: str = "") -> CpuFacts:
    """CpuFacts from /proc/cpuinfo text: the first processor's "model name" and "flags"
    (x86) or "Features" (ARM) line."""
    model, flags = "", None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "features") and flags is None:
            flags = frozenset(value.split())
        if model and flags is not None:
            break
    if flags is None:
        return CpuFacts(model or default_model, None, f"{source} has no flags line", machine)
    return CpuFacts(model or default_model, flags, source, machine)


def read_cuda_facts(device: torch.device) -> CudaFacts:
    index = device.index if device.index is not None else torch.cuda.current_device()
    try:
        native = bool(torch.cuda.is_bf16_supported(including_emulation=False))
    except TypeError:  # torch without the including_emulation argument: no emulation reported
        native = bool(torch.cuda.is_bf16_supported())
    return CudaFacts(name=torch.cuda.get_device_name(index),
                     capability=tuple(torch.cuda.get_device_capability(index)),
                     bf16_supported=native, hip=torch.version.hip is not None)


@functools.lru_cache(maxsize=1)
def _cached_cpu_facts() -> CpuFacts:
    return read_cpu_facts()


@functools.lru_cache(maxsize=None)
def _cached_cuda_facts(index: int) -> CudaFacts:
    return read_cuda_facts(torch.device("cuda", index))


def _real_cuda_facts(device: torch.device) -> CudaFacts:
    index = device.index if device.index is not None else torch.cuda.current_device()
    return _cached_cuda_facts(index)


@dataclass(frozen=True)
class Probes:
    """The hardware probes `resolve_precision` asks; tests pass their own."""

    cpu: Callable[[], CpuFacts] = _cached_cpu_facts
    cuda: Callable[[torch.device], CudaFacts] = _real_cuda_facts


REAL_PROBES = Probes()


@dataclass(frozen=True)
class PrecisionDecision:
    requested: str            # "auto" | "float32" | "bfloat16"
    precision: str            # "float32" | "bfloat16": what runs
    reason: str               # one sentence
    device: str               # e.g. "cpu", "cuda:0"
    native_bfloat16: bool | None  # does the hardware run bfloat16 natively (None: unknown)
    facts: dict[str, Any] = field(default_factory=dict, compare=False)  # the probe facts used

    @property
    def use_bfloat16(self) -> bool:
        return self.precision == "bfloat16"

    def summary(self) -> str:
        return f"{self.precision} (requested {self.requested}): {self.reason}"

    def as_dict(self) -> dict[str, Any]:
        return {"requested": self.requested, "precision": self.precision, "reason": self.reason,
                "device": self.device, "native_bfloat16": self.native_bfloat16, "facts": dict(self.facts)}


def _cpu_verdict(facts: CpuFacts) -> tuple[bool | None, str, dict[str, Any]]:
    """(native bfloat16?, why, facts) for a CPU."""
    recorded = {"cpu_model": facts.model, "cpu_flags_source": facts.source, "machine": facts.machine,
                **{f"cpu_{flag}": present for flag, present in facts.flag_table().items()}}
    if facts.flags is None:
        return None, f"CPU bfloat16 support unknown ({facts.source})", recorded
    present = [f for f in BF16_CPU_FLAGS if f in facts.flags]
    if present:
        return True, f"CPU has {'/'.join(present)} (native bfloat16)", recorded
    base = "AVX-512 CPU" if "avx512f" in facts.flags else "CPU without AVX-512"
    return False, f"{base} lacks {'/'.join(BF16_CPU_FLAGS)} (bfloat16 would be emulated)", recorded


def _cuda_verdict(facts: CudaFacts) -> tuple[bool, str, dict[str, Any]]:
    major, minor = facts.capability
    recorded = {"gpu": facts.name, "compute_capability": f"{major}.{minor}",
                "cuda_bf16_supported": facts.bf16_supported, "hip": facts.hip}
    label = f"{facts.name} (compute capability {major}.{minor})"
    if not facts.bf16_supported:
        return False, f"{label} has no native bfloat16", recorded
    if not facts.hip and (major, minor) < CUDA_BF16_CAPABILITY:
        return False, (f"{label} is below {CUDA_BF16_CAPABILITY[0]}.{CUDA_BF16_CAPABILITY[1]} "
                       f"(bfloat16 would be emulated)"), recorded
    return True, f"{label} has native bfloat16", recorded


def _device(device: str | torch.device) -> torch.device:
    return device if isinstance(device, torch.device) else torch.device(device)


def native_bfloat16(device: str | torch.device, probes: Probes | None = None) -> tuple[bool | None, str, dict]:
    """(native?, why, facts) for `device`: True/False, or None where it cannot be told."""
    device = _device(device)
    probes = probes or REAL_PROBES
    if device.type == "cuda":
        try:
            facts = probes.cuda(device)
        except (RuntimeError, AssertionError) as exc:  # no CUDA build / no such device
            return None, f"CUDA bfloat16 support unknown (probe failed: {exc})", {}
        return _cuda_verdict(facts)
    if device.type == "cpu":
        return _cpu_verdict(probes.cpu())
    return None, f"no native-bfloat16 probe for device type {device.type!r}", {}


def fast_bfloat16(device: str | torch.device, probes: Probes | None = None) -> bool:
    """Whether `device` runs bfloat16 matmuls natively (CUDA >= 8.0 with bf16, CPU with AMX-BF16
    or AVX512-BF16); False where unknown."""
    return bool(native_bfloat16(device, probes)[0])


def resolve_precision(name: str, device: str | torch.device, probes: Probes | None = None) -> PrecisionDecision:
    """The precision to run for the requested `name` on `device` (see the module docstring)."""
    if not isinstance(name, str) or name not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    device = _device(device)
    native, why, facts = native_bfloat16(device, probes)
    facts = {"device": str(device), **facts}
    if name == "auto":
        precision = "bfloat16" if native else "float32"
        reason = f"{why}: auto runs {precision}"
    elif name == "bfloat16" and native is False:
        precision, reason = name, f"bfloat16 requested explicitly; {why}: likely slower than float32"
    else:
        precision, reason = name, f"{name} requested explicitly; {why}"
    decision = PrecisionDecision(requested=name, precision=precision, reason=reason, device=str(device),
                                 native_bfloat16=native, facts=facts)
    _log_once(decision)
    return decision


_logged: set[tuple[str, str, str]] = set()
_logged_lock = threading.Lock()


def _log_once(decision: PrecisionDecision) -> None:
    key = (decision.requested, decision.device, decision.reason)
    with _logged_lock:
        if key in _logged:
            return
        _logged.add(key)
    level = logging.WARNING if decision.use_bfloat16 and decision.native_bfloat16 is False else logging.INFO
    LOGGER.log(level, "precision %s on %s (requested %s): %s", decision.precision, decision.device,
               decision.requested, decision.reason)


def reset_cache() -> None:
    """Forget the cached probe results and the decisions already logged (tests)."""
    _cached_cpu_facts.cache_clear()
    _cached_cuda_facts.cache_clear()
    with _logged_lock:
        _logged.clear()


__all__ = ["BF16_CPU_FLAGS", "CpuFacts", "CudaFacts", "PRECISIONS", "PrecisionDecision", "Probes",
           "RECORDED_CPU_FLAGS", "fast_bfloat16", "native_bfloat16", "parse_cpuinfo", "read_cpu_facts",
           "reset_cache", "resolve_precision"]
