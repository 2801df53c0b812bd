"""cvsd_model.precision: what `auto` picks, why, logged once, recorded (issue 14).

The hardware probes are injected, so every case runs on any machine; one test checks that the
real probe on this machine agrees with its /proc/cpuinfo flags.
"""
from __future__ import annotations

import logging
import platform

import pytest
import torch

from cvsd_model import precision as P
from cvsd_model.precision import CpuFacts, CudaFacts, Probes, parse_cpuinfo, reset_cache, resolve_precision

AVX512 = frozenset({"sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni"})
AVX2 = frozenset({"sse4_2", "avx", "avx2", "fma"})


def cpu(flags, model="Test CPU") -> Probes:
    def fail(device):
        raise AssertionError("a CPU decision must not probe CUDA")
    return Probes(cpu=lambda: CpuFacts(model, None if flags is None else frozenset(flags), "test", "x86_64"),
                  cuda=fail)


def cuda(name, capability, bf16_supported, hip=False) -> Probes:
    def fail():
        raise AssertionError("a CUDA decision must not probe the CPU")
    return Probes(cpu=fail, cuda=lambda device: CudaFacts(name, capability, bf16_supported, hip))


@pytest.fixture(autouse=True)
def fresh():
    reset_cache()
    yield
    reset_cache()


# --------------------------------------------------------------------------- CPU


@pytest.mark.parametrize("flag", ["amx_bf16", "avx512_bf16"])
def test_auto_picks_bfloat16_on_a_cpu_with_native_bfloat16(flag):
    flags = AVX512 | {flag} | ({"amx_tile"} if flag == "amx_bf16" else set())
    d = resolve_precision("auto", "cpu", probes=cpu(flags))
    assert (d.requested, d.precision, d.native_bfloat16, d.device) == ("auto", "bfloat16", True, "cpu")
    assert flag in d.reason and "native" in d.reason
    assert d.facts[f"cpu_{flag}"] is True and d.facts["cpu_model"] == "Test CPU"
    assert P.fast_bfloat16("cpu", probes=cpu(flags)) is True


def test_auto_picks_float32_on_avx512_without_bfloat16():
    """The issue-14 machine: AVX-512 (so mkldnn claims bf16 support) but no AVX512-BF16/AMX."""
    d = resolve_precision("auto", torch.device("cpu"), probes=cpu(AVX512))
    assert (d.precision, d.native_bfloat16) == ("float32", False)
    assert d.reason == "AVX-512 CPU lacks avx512_bf16/amx_bf16 (bfloat16 would be emulated): auto runs float32"
    assert d.facts["cpu_avx512f"] is True and d.facts["cpu_avx512_bf16"] is False and d.facts["cpu_amx_bf16"] is False
    assert P.fast_bfloat16("cpu", probes=cpu(AVX512)) is False


def test_auto_picks_float32_without_avx512():
    d = resolve_precision("auto", "cpu", probes=cpu(AVX2))
    assert (d.precision, d.native_bfloat16) == ("float32", False)
    assert d.reason.startswith("CPU without AVX-512 lacks avx512_bf16/amx_bf16")
    assert d.facts["cpu_avx512f"] is False and d.facts["cpu_avx2"] is True


def test_auto_picks_float32_where_the_cpu_flags_cannot_be_read():
    d = resolve_precision("auto", "cpu", probes=cpu(None))
    assert (d.precision, d.native_bfloat16) == ("float32", None)
    assert "unknown" in d.reason and d.facts["cpu_avx512_bf16"] is None


def test_parse_cpuinfo_reads_the_first_model_name_and_flags():
    text = ("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\n"
            "flags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n\n"
            "processor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
    facts = parse_cpuinfo(text)
    assert facts.model == "Intel(R) Xeon(R) Platinum 8480+"
    assert {"avx512_bf16", "amx_bf16", "avx512f"} <= facts.flags and "fpu" in facts.flags
    assert facts.flag_table() == {"avx2": True, "avx512f": True, "avx512_bf16": True, "amx_tile": True,
                                  "amx_bf16": True}
    # ARM lists "Features"; no flags line at all -> unknown.
    assert "asimd" in parse_cpuinfo("Features\t: fp asimd bf16\n").flags
    assert parse_cpuinfo("processor: 0\n").flags is None


def test_the_real_probe_agrees_with_this_machines_cpu_flags_and_never_asks_mkldnn(monkeypatch):
    """On Linux auto is bfloat16 exactly when /proc/cpuinfo lists avx512_bf16 or amx_bf16
    (`torch.ops.mkldnn._is_mkldnn_bf16_supported()` is True on any AVX-512 CPU: not the signal)."""
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported",
                        lambda: pytest.fail("mkldnn's bf16 check must not decide"), raising=False)
    d = resolve_precision("auto", "cpu")
    if platform.system() != "Linux":
        assert d.precision == "float32" and d.native_bfloat16 is None
        return
    with open("/proc/cpuinfo") as handle:
        flags = next(line.split(":", 1)[1].split() for line in handle if line.startswith("flags"))
    native = "avx512_bf16" in flags or "amx_bf16" in flags
    assert d.precision == ("bfloat16" if native else "float32") and d.native_bfloat16 is native
    assert d.facts["cpu_flags_source"] == "/proc/cpuinfo"
    assert d.facts["cpu_avx512f"] is ("avx512f" in flags)


def test_the_real_cpu_probe_runs_once_per_process(monkeypatch):
    calls = []
    real = P.read_cpu_facts
    monkeypatch.setattr(P, "read_cpu_facts", lambda: calls.append(1) or real())
    for name in ("auto", "float32", "auto", "bfloat16"):
        resolve_precision(name, "cpu")
    assert len(calls) == 1


# --------------------------------------------------------------------------- CUDA and others


def test_auto_picks_bfloat16_on_cuda_with_native_bfloat16():
    d = resolve_precision("auto", "cuda:0", probes=cuda("NVIDIA H100 80GB HBM3", (9, 0), True))
    assert (d.precision, d.native_bfloat16, d.device) == ("bfloat16", True, "cuda:0")
    assert d.reason == "NVIDIA H100 80GB HBM3 (compute capability 9.0) has native bfloat16: auto runs bfloat16"
    assert d.facts["compute_capability"] == "9.0" and d.facts["cuda_bf16_supported"] is True
    assert resolve_precision("auto", "cuda", probes=cuda("A100", (8, 0), True)).precision == "bfloat16"
    assert resolve_precision("auto", "cuda", probes=cuda("MI300X", (9, 4), True, hip=True)).precision == "bfloat16"


def test_auto_picks_float32_on_cuda_without_native_bfloat16():
    d = resolve_precision("auto", "cuda", probes=cuda("Tesla V100-SXM2-16GB", (7, 0), False))
    assert (d.precision, d.native_bfloat16) == ("float32", False)
    assert "no native bfloat16" in d.reason
    # A pre-Ampere GPU that reports bf16 (emulated) is not native either.
    d = resolve_precision("auto", "cuda", probes=cuda("Tesla T4", (7, 5), True))
    assert (d.precision, d.native_bfloat16) == ("float32", False) and "emulated" in d.reason


def test_a_failing_cuda_probe_and_other_devices_give_float32():
    def boom(device):
        raise RuntimeError("Found no NVIDIA driver on your system")
    d = resolve_precision("auto", "cuda", probes=Probes(cuda=boom))
    assert (d.precision, d.native_bfloat16) == ("float32", None) and "probe failed" in d.reason
    d = resolve_precision("auto", "meta", probes=Probes(cpu=None, cuda=None))
    assert (d.precision, d.native_bfloat16) == ("float32", None) and "'meta'" in d.reason


# --------------------------------------------------------------------------- explicit names


def test_explicit_precisions_are_honoured():
    native, emulated = cpu(AVX512 | {"amx_bf16"}), cpu(AVX512)
    assert resolve_precision("float32", "cpu", probes=native).precision == "float32"
    d = resolve_precision("bfloat16", "cpu", probes=emulated)
    assert (d.requested, d.precision, d.native_bfloat16) == ("bfloat16", "bfloat16", False)
    assert d.reason.startswith("bfloat16 requested explicitly") and "slower than float32" in d.reason
    d = resolve_precision("bfloat16", "cuda", probes=cuda("Tesla V100", (7, 0), False))
    assert d.precision == "bfloat16"
    assert resolve_precision("float32", "cuda", probes=cuda("H100", (9, 0), True)).precision == "float32"


@pytest.mark.parametrize("name", ["float16", "fp32", "BFLOAT16", "", None, 32])
def test_bad_names_are_rejected(name):
    with pytest.raises(ValueError, match="precision must be one of auto, float32, bfloat16"):
        resolve_precision(name, "cpu", probes=cpu(AVX512))


# --------------------------------------------------------------------------- logged once


def test_each_decision_is_logged_once_per_process(caplog):
    caplog.set_level(logging.INFO, logger="cvsd_model.precision")
    for _ in range(3):
        resolve_precision("auto", "cpu", probes=cpu(AVX512))
    records = [r for r in caplog.records if r.name == "cvsd_model.precision"]
    assert len(records) == 1 and records[0].levelno == logging.INFO
    assert "float32" in records[0].getMessage() and "lacks avx512_bf16/amx_bf16" in records[0].getMessage()
    # A different decision is logged (once); an explicit bfloat16 that would be emulated warns.
    for _ in range(2):
        resolve_precision("bfloat16", "cpu", probes=cpu(AVX512))
    records = [r for r in caplog.records if r.name == "cvsd_model.precision"]
    assert len(records) == 2 and records[1].levelno == logging.WARNING


# --------------------------------------------------------------------------- recorded


@pytest.fixture()
def tiny_checkpoint(tmp_path):
    from cvsd_model.cli.model import main as cvsd_model_main
    from test_checkpoint import TINY_SETS

    path = tmp_path / "untrained"
    assert cvsd_model_main(["init", str(path)] + [a for s in TINY_SETS for a in ("--set", s)]) == 0
    return path


def test_the_cvsd_backend_and_every_registration_record_the_decision(tiny_checkpoint):
    from cvsd_model.config import load_config
    from cvsd_model.registration import Registrator
    from test_ptv3 import synthetic_cloud

    config = load_config(backend="cvsd", device="cpu", min_points=10, **{
        "cvsd.checkpoint": str(tiny_checkpoint), "matching.num_superpoints": 64, "ransac.num_hypotheses": 200})
    registrator = Registrator(config)
    decision = registrator.backend.precision_decision
    assert decision == resolve_precision("auto", "cpu")  # what the real probes say here
    assert registrator.backend.precision == decision.precision
    source = synthetic_cloud(num_cells=400, seed=8, dtype=torch.float32)
    target = source.clone()
    target[:, :3] += torch.tensor([0.5, -0.2, 0.0])
    result = registrator.register(source, target)
    expected = {"precision": decision.precision, "precision_requested": "auto", "precision_reason": decision.reason}
    assert result.diagnostics == expected == registrator.diagnostics
    assert result.as_dict()["diagnostics"] == expected
    assert all(isinstance(v, float) for v in result.timings.values())  # timings stay seconds
    # Other backends have no precision: nothing recorded.
    assert Registrator(load_config(backend="fpfh")).diagnostics == {}


def test_the_node_diagnostics_carry_the_decision(tiny_checkpoint):
    rclpy = pytest.importorskip("rclpy")
    from cvsd_model.config import load_config
    from cvsd_model.registration import Registrator
    from cvsd_ros.register_node import RegisterNode

    registrator = Registrator(load_config(backend="cvsd", device="cpu", **{"cvsd.checkpoint": str(tiny_checkpoint)}))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=94)
    try:
        node = RegisterNode(context=context, registrator=registrator, start_worker=False)
        try:
            values = {kv.key: kv.value for kv in node.diagnostic_status().values}
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    decision = registrator.backend.precision_decision
    assert values["precision"] == decision.precision and values["precision_reason"] == decision.reason
    assert values["precision_requested"] == "auto"
