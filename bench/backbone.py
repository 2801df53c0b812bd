#!/usr/bin/env python3
"""PTv3 backbone benchmark (issue 4, item 6): forward time and peak memory on real scans.

For each scan (a KITTI HDL-64E scan, the nuScenes HDL-32E key frame, an Ouster OS-1-128 scan),
each precision (float32, bfloat16 autocast) and each CPU thread count, the full CVSD network
(PTv3 backbone + descriptor head, the paper's architecture) encodes the scan `--repeats`
times after one warm-up pass, each configuration in a fresh subprocess so that its peak
resident memory (ru_maxrss) is its own. Reported: median and best forward time, input points
and voxels per second, peak RSS of the process and the part the forward adds on top of the
loaded model, and the parameter count. With CUDA available the same runs are added on the GPU
(peak = torch.cuda.max_memory_allocated). A full registration with the cvsd backend (KITTI
000000 -> 000001, both scans encoded, the paper's RANSAC + LGR recipe) is timed as well.
`--profile` instead measures where the time goes on the KITTI scan (torch.profiler, 1 thread,
float32 vs bfloat16) and how close the bfloat16 descriptors are to the float32 ones; it is
stored under "profile" in the results file and rendered below the tables.

Every row records the machine it ran on: the CPU model, its bfloat16-relevant flags (avx2,
avx512f, avx512_bf16, amx_tile, amx_bf16 from /proc/cpuinfo) and what `cvsd.precision: auto`
runs there and why (cvsd_model.precision). Rows are labelled by machine (A, B, ...; "?" for
rows that recorded none) and a paragraph sets float32 against bfloat16 per machine, so that a
reader can tell which rows apply to their CPU.

Weights are randomly initialised (the network is UNTRAINED): timing and memory do not depend
on the weight values, only on the architecture and the scan.

    .venv/bin/python bench/backbone.py                       # all, rewrites the Backbone section of docs/benchmarks.md
    .venv/bin/python bench/backbone.py --scans kitti --threads 2 --precisions float32 --no-write
    .venv/bin/python bench/backbone.py --no-encode --threads 1     # registration rows only, 1 thread
    .venv/bin/python bench/backbone.py --profile                  # profile only (no timing rows)
    .venv/bin/python bench/backbone.py --from-json                # re-render from bench/results/backbone.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cvsd_model.eval.report import write_markdown_section  # noqa: E402
from cvsd_model.precision import RECORDED_CPU_FLAGS  # noqa: E402

SCANS = {
    "kitti": ("kitti_odometry_00/velodyne/000000.bin", "KITTI 00/000000 (HDL-64E)"),
    "nuscenes": ("nuscenes_sample/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin",
                 "nuScenes LIDAR_TOP (HDL-32E)"),
    "ouster": ("ouster/OS-1-128_v2.3.0_1024x10_lb_n3_scan1.npy", "Ouster OS-1-128"),
}
REGISTRATION_PAIR = ("kitti_odometry_00/velodyne/000000.bin", "kitti_odometry_00/velodyne/000001.bin")
TARGET_ENCODE_S = 3.0
TARGET_MEMORY_GIB = 4.0
TARGET_REGISTRATION_S = 8.0


def _rss_bytes() -> int:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def environment() -> dict:
    """What a worker records about the machine it ran on (stored in every row): the CPU, its
    bfloat16-relevant flags (cvsd_model.precision.RECORDED_CPU_FLAGS: True/False, None where
    they cannot be read) and what `cvsd.precision: auto` runs on this CPU and why."""
    import torch

    from cvsd_model.precision import read_cpu_facts, resolve_precision

    facts = read_cpu_facts()
    auto = resolve_precision("auto", "cpu")
    return {"cpu": facts.model or platform.machine(), "cpu_count": os.cpu_count(), "system": platform.system(),
            "torch": torch.__version__, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "cpu_flags": facts.flag_table(), "cpu_flags_source": facts.source,
            "cpu_auto_precision": auto.precision, "cpu_auto_reason": auto.reason}


def worker_encode(spec: dict) -> dict:
    import torch

    from cvsd_model.io import read_points
    from cvsd_model.network import CvsdNetwork
    from cvsd_model.precision import resolve_precision

    torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    # What the cvsd backend runs for this cvsd.precision ("auto" -> bfloat16 or float32 on this device).
    decision = resolve_precision(spec["precision"], device)
    precision = decision.precision
    torch.manual_seed(0)
    network = CvsdNetwork().eval().to(device)
    points = torch.from_numpy(read_points(spec["path"])).to(device)
    use_bf16 = precision == "bfloat16"

    def forward():
        with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
            out = network(points)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return out

    base_rss = _rss_bytes()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base_gpu = torch.cuda.memory_allocated()
    out = forward()  # warm-up: first-call initialisation is not part of the steady state
    walls, cpus = [], []
    for _ in range(spec["repeats"]):
        t0, c0 = time.perf_counter(), time.process_time()
        out = forward()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    result = {
        **spec,
        "precision": precision,
        **({"requested_precision": spec["precision"]} if precision != spec["precision"] else {}),
        "precision_reason": decision.reason,
        "environment": environment(),
        "points": int(points.shape[0]),
        "voxels": out.voxels.num_voxels,
        "wall_s": walls,
        "cpu_s": cpus,
        "peak_rss": _peak_rss_bytes(),
        "base_rss": base_rss,
        "parameters": sum(p.numel() for p in network.parameters()),
    }
    if device.type == "cuda":
        result["peak_gpu"] = torch.cuda.max_memory_allocated()
        result["base_gpu"] = base_gpu
        result["gpu_name"] = torch.cuda.get_device_name(device)
    return result


def worker_registration(spec: dict) -> dict:
    import torch

    from cvsd_model.checkpoint import save_checkpoint
    from cvsd_model.config import load_config
    from cvsd_model.io import read_points
    from cvsd_model.network import CvsdNetwork
    from cvsd_model.registration import Registrator

    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = save_checkpoint(CvsdNetwork(), Path(tmp) / "untrained", stage="init")
        registrator = Registrator(load_config(backend="cvsd", device=spec["device"], **{
            "cvsd.checkpoint": str(checkpoint), "cvsd.precision": spec["precision"]}))
        precision = registrator.backend.precision  # resolved ("auto" -> what this device runs)
        source = read_points(spec["source"])
        target = read_points(spec["target"])
        registrator.register(source, target)  # warm-up
        runs = []
        for _ in range(spec["repeats"]):
            t0, c0 = time.perf_counter(), time.process_time()
            result = registrator.register(source, target)
            runs.append({"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                         "timings": result.timings, "diagnostics": result.diagnostics})
    return {**spec, "precision": precision,
            **({"requested_precision": spec["precision"]} if precision != spec["precision"] else {}),
            "precision_reason": registrator.diagnostics.get("precision_reason", ""),
            "environment": environment(), "runs": runs, "peak_rss": _peak_rss_bytes()}


#: Op groups of the profile, by op-name substring: an op belongs to the first group that its own
#: name or the name of an op that (transitively) called it matches; everything else is "other".
PROFILE_GROUPS = (
    ("attention", ("scaled_dot_product_attention",)),
    ("linear/matmul", ("linear", "matmul", "addmm", "aten::mm", "bmm")),
    ("gathers/scatters", ("index_select", "index_add", "index_copy", "scatter", "gather")),
)


def _profile_groups(events) -> tuple[dict, list]:
    """Self-CPU seconds per PROFILE_GROUPS group (plus "other") and the top ops by self-CPU time."""
    groups = {name: 0.0 for name, _ in PROFILE_GROUPS}
    groups["other"] = 0.0
    per_op: dict[str, float] = {}
    for event in events:
        seconds = event.self_cpu_time_total / 1e6  # microseconds
        per_op[event.name] = per_op.get(event.name, 0.0) + seconds
        names, parent = [event.name], event.cpu_parent
        while parent is not None:
            names.append(parent.name)
            parent = parent.cpu_parent
        group = next((g for g, keys in PROFILE_GROUPS if any(k in n for n in names for k in keys)), "other")
        groups[group] += seconds
    top = sorted(per_op.items(), key=lambda item: -item[1])[:12]
    return groups, [[name, seconds] for name, seconds in top]


def worker_profile(spec: dict) -> dict:
    import torch
    import torch.nn.functional as F
    from torch.profiler import ProfilerActivity, profile

    from cvsd_model.io import read_points
    from cvsd_model.network import CvsdNetwork
    from cvsd_model.precision import fast_bfloat16, resolve_precision

    torch.set_num_threads(spec["threads"])
    device = torch.device("cpu")
    torch.manual_seed(0)
    network = CvsdNetwork().eval()
    points = torch.from_numpy(read_points(spec["path"]))

    def forward(bf16: bool):
        with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            return network(points)

    # (a) one forward each (these also warm up the profiled forwards below).
    outs, walls = {}, {}
    for name, bf16 in (("float32", False), ("bfloat16", True)):
        t0 = time.perf_counter()
        outs[name] = forward(bf16)
        walls[name] = time.perf_counter() - t0
    a = F.normalize(outs["float32"].descriptors.float(), dim=1)
    b = F.normalize(outs["bfloat16"].descriptors.float(), dim=1)
    cosine = (a * b).sum(dim=1)
    same_voxels = bool(torch.equal(outs["float32"].voxels.centroid, outs["bfloat16"].voxels.centroid))
    # (b) torch.profiler over one more forward each.
    profiles = {}
    for name, bf16 in (("float32", False), ("bfloat16", True)):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            forward(bf16)
            wall = time.perf_counter() - t0
        events = prof.events()
        groups, top = _profile_groups(events)
        profiles[name] = {"self_cpu_s": sum(groups.values()), "groups_s": groups, "top_ops_s": top,
                          "profiled_wall_s": wall, "unprofiled_wall_s": walls[name]}
    return {
        **spec,
        "environment": environment(),
        "points": int(points.shape[0]),
        "voxels": outs["float32"].voxels.num_voxels,
        "same_voxels": same_voxels,
        "cosine_min": float(cosine.min()),
        "cosine_mean": float(cosine.mean()),
        "fast_bfloat16": fast_bfloat16(device),
        "auto_precision": resolve_precision("auto", device).precision,
        "auto_reason": resolve_precision("auto", device).reason,
        "groups": {name: list(keys) for name, keys in PROFILE_GROUPS},
        "profiles": profiles,
    }


def record_key(record: dict) -> tuple:
    """A configuration on a machine: rows of the same configuration measured on machines with
    different recorded environments (CPU, CPU flags, ...) are kept side by side."""
    kind = "encode" if "scan" in record else "registration"
    return (kind, record.get("scan", ""), record["device"], record["precision"], record["threads"],
            machine_key(record) or "")


# The results file is a JSON list: one row per measured configuration, and at most one element
# {"profile": {...}} (the latest --profile run), kept last.


def _load_file(path: Path) -> list[dict]:
    return json.loads(path.read_text()) if path.is_file() else []


def _write_file(path: Path, rows: list[dict], profile: dict | None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows + ([{"profile": profile}] if profile else []), indent=1) + "\n")


def load_results(path: Path) -> list[dict]:
    return [r for r in _load_file(path) if "profile" not in r]


def load_profile(path: Path) -> dict | None:
    return next((r["profile"] for r in _load_file(path) if "profile" in r), None)


def store_result(path: Path, record: dict) -> None:
    """Add `record` to the results file, replacing an earlier run of the same configuration on
    the same machine."""
    rows = [r for r in load_results(path) if record_key(r) != record_key(record)]
    _write_file(path, rows + [record], load_profile(path))


def store_profile(path: Path, profile: dict) -> None:
    """Replace the profile in the results file, keeping its rows."""
    _write_file(path, load_results(path), profile)


def ordered(records: list[dict]) -> list[dict]:
    scans = list(SCANS)
    return sorted(records, key=lambda r: (r["device"] != "cpu", r["precision"] != "float32", r["threads"],
                                          scans.index(r["scan"]) if "scan" in r else 0,
                                          machine_key(r) is None, r.get("date", "")))


def wait_for_quiet(max_load: float | None, patience: float) -> float:
    """Wait (up to `patience` s) until the 1-minute load average is <= max_load; return it."""
    load = os.getloadavg()[0]
    deadline = time.monotonic() + patience
    while max_load is not None and load > max_load and time.monotonic() < deadline:
        time.sleep(10)
        load = os.getloadavg()[0]
    return load


def run_worker(kind: str, spec: dict, timeout: float) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, json.dumps(spec)]
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout, cwd=REPO)
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timeout after {timeout:.0f} s"}
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
        return {**spec, "error": tail[0]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure(kind: str, spec: dict, label: str, summary, args, command: str) -> None:
    """Run one configuration in a fresh worker, store its row and print a one-line summary."""
    spec["load"] = wait_for_quiet(args.max_load, args.patience)
    result = run_worker(kind, spec, args.timeout)
    result["date"] = time.strftime("%Y-%m-%d %H:%M")
    result["command"] = command
    store_result(args.results, result)
    print(f"[{kind}] {label}: {result.get('error') or summary(result)}", flush=True)


def registration_run(record: dict) -> dict:
    """The median_low timed run of a registration row: its total and its stages are reported."""
    walls = [run["wall_s"] for run in record["runs"]]
    return record["runs"][walls.index(statistics.median_low(walls))]


def distinct(values) -> str:
    return "/".join(str(v) for v in sorted(set(values)))


def machine_key(record: dict) -> str | None:
    """The machine a row was measured on: its recorded environment (None: not recorded)."""
    env = record.get("environment")
    return json.dumps(env, sort_keys=True) if env else None


def machine_labels(records: list[dict]) -> dict[str, str]:
    """A letter per recorded machine (A, B, ...), in the order of the rows."""
    labels: dict[str, str] = {}
    for r in records:
        key = machine_key(r)
        if key is not None and key not in labels:
            labels[key] = chr(ord("A") + len(labels))
    return labels


def machine_of(record: dict, labels: dict[str, str]) -> str:
    return labels.get(machine_key(record) or "", "?")


def flags_text(env: dict) -> str:
    """The bfloat16-relevant CPU flags a row recorded: "avx512f yes, avx512_bf16 no, ..."."""
    flags = env.get("cpu_flags")
    if not flags:
        return "CPU flags not recorded"
    order = {flag: i for i, flag in enumerate(RECORDED_CPU_FLAGS)}
    shown = ", ".join(f"{flag} {'?' if present is None else 'yes' if present else 'no'}"
                      for flag, present in sorted(flags.items(), key=lambda item: order.get(item[0], len(order))))
    return f"CPU flags {shown} ({env.get('cpu_flags_source', '?')})"


def describe_machine(records: list[dict], labels: dict[str, str]) -> str:
    """What the rows record about the machine(s) they were measured on, nothing more."""
    parts = []
    envs: dict[str, list[dict]] = {}
    for r in records:
        key = machine_key(r)
        if key is not None:
            envs.setdefault(key, []).append(r)
    for key, rows in envs.items():
        env = json.loads(key)
        omp = env.get("omp_wait_policy") or "unset (libgomp default)"
        auto = f"; `cvsd.precision: auto` here: {env['cpu_auto_reason']}" if "cpu_auto_reason" in env else ""
        parts.append(f"machine {labels[key]}, {len(rows)} row(s): {env.get('cpu')}, {env.get('cpu_count')} CPU cores, "
                     f"{env.get('system')}, torch {env.get('torch')}, OMP_WAIT_POLICY={omp}; {flags_text(env)}{auto}")
    bare = [r for r in records if machine_key(r) is None]
    if bare:
        dates = ", ".join(sorted({r.get("date", "?")[:10] for r in bare}))
        parts.append(f"machine ?, {len(bare)} row(s) (measured {dates}): the machine (CPU model and flags included) "
                     f"is not recorded beyond device, thread count and load")
    gpus = sorted({r["gpu_name"] for r in records if "gpu_name" in r})
    devices = distinct(r["device"] for r in records)
    return (f"Machine as recorded in the rows: " + "; ".join(parts) + f". Devices measured: {devices}"
            + (f" ({', '.join(gpus)})" if gpus else "") + ".")


def _ratio(float32_s: float, bfloat16_s: float) -> str:
    if bfloat16_s > float32_s:
        return f"bfloat16 {bfloat16_s / float32_s:.2f}x slower"
    return f"bfloat16 {float32_s / bfloat16_s:.2f}x faster"


#: A row whose median wall time exceeds its median CPU time per thread by more than this factor
#: ran with its threads waiting for cores that other jobs had (clean rows: 1.0-1.05).
CONTENDED = 1.3


def contended(record: dict) -> bool:
    wall, cpu = statistics.median(record["wall_s"]), statistics.median(record["cpu_s"])
    return wall > CONTENDED * cpu / record["threads"]


def precision_paragraph(encode: list[dict], registration: list[dict], labels: dict[str, str]) -> str:
    """Per recorded machine, float32 against bfloat16 on the same scan and thread count, with the
    machine's CPU flags: which rows apply to a reader's CPU."""
    sentences = []
    for key, label in labels.items():
        env = json.loads(key)
        rows = [r for r in encode if machine_key(r) == key and r["device"] == "cpu" and "error" not in r]
        regs = [r for r in registration if machine_key(r) == key and r["device"] == "cpu" and "error" not in r]
        pairs = []
        for scan in SCANS:
            for t in sorted({r["threads"] for r in rows}):
                by = {r["precision"]: r for r in rows if r["scan"] == scan and r["threads"] == t}
                if "float32" in by and "bfloat16" in by:
                    f, b = statistics.median(by["float32"]["wall_s"]), statistics.median(by["bfloat16"]["wall_s"])
                    bad = [p for p in ("float32", "bfloat16") if contended(by[p])]
                    if bad:
                        detail = ", ".join(f"{p} {statistics.median(by[p]['wall_s']):.2f} s wall against "
                                           f"{statistics.median(by[p]['cpu_s']):.2f} s CPU time over {t} threads"
                                           for p in bad)
                        pairs.append(f"{SCANS[scan][1]} forward, {t} thread(s): not compared, other jobs held the "
                                     f"cores ({detail})")
                        continue
                    pairs.append(f"{SCANS[scan][1]} forward, {t} thread(s): float32 {f:.2f} s, bfloat16 {b:.2f} s "
                                 f"({_ratio(f, b)})")
        for t in sorted({r["threads"] for r in regs}):
            runs = {r["precision"]: registration_run(r) for r in regs if r["threads"] == t}
            by = {p: run["timings"] for p, run in runs.items()}
            if "float32" in by and "bfloat16" in by:
                bad = [p for p, run in runs.items() if "cpu_s" in run and run["wall_s"] > CONTENDED * run["cpu_s"] / t]
                if bad:
                    pairs.append(f"`Registrator.describe`, {t} thread(s): not compared, other jobs held the cores "
                                 f"({', '.join(bad)})")
                    continue
                f = [by["float32"].get(k, 0.0) for k in ("describe_source", "describe_target")]
                b = [by["bfloat16"].get(k, 0.0) for k in ("describe_source", "describe_target")]
                pairs.append(f"`Registrator.describe` of KITTI 000000 / 000001 (the registration table), {t} "
                             f"thread(s): float32 {f[0]:.2f} / {f[1]:.2f} s, bfloat16 {b[0]:.2f} / {b[1]:.2f} s "
                             f"({_ratio(sum(f), sum(b))})")
        if not pairs:
            continue
        auto = f"; `auto` runs {env['cpu_auto_precision']} there" if "cpu_auto_precision" in env else ""
        sentences.append(f"Machine {label} ({env.get('cpu')}; {flags_text(env)}): " + "; ".join(pairs) + f"{auto}.")
    if not sentences:
        return ""
    return ("Which precision rows apply to your CPU: bfloat16 is native where "
            "`grep -o -E 'avx512_bf16|amx_bf16' /proc/cpuinfo` prints a flag (AVX512-BF16 or AMX); there "
            "`cvsd.precision: auto` runs bfloat16, elsewhere float32 (CUDA: bfloat16 from compute capability 8.0), "
            "because emulated bfloat16 is slower than float32 (`cvsd_model/precision.py`; the decision and its "
            "reason are logged once per process and kept in every registration's `diagnostics` and in the node's "
            "/diagnostics). Rows of machine ? recorded no CPU flags and cannot be placed. " + " ".join(sentences))


def profile_paragraph(profile: dict) -> str:
    env = profile.get("environment", {})
    omp = env.get("omp_wait_policy") or "unset (libgomp default)"

    def split(name: str, label: str) -> str:
        p = profile["profiles"][name]
        total = p["self_cpu_s"]
        shares = ", ".join(f"{group} {seconds:.2f} s ({100 * seconds / total:.0f}%)"
                           for group, seconds in p["groups_s"].items())
        return f"{label}: {total:.2f} s in all, {shares}"

    f32, b16 = profile["profiles"]["float32"], profile["profiles"]["bfloat16"]
    ratios = ", ".join(f"{group} {seconds / b16['groups_s'][group]:.1f}x"
                       for group, seconds in f32["groups_s"].items() if b16["groups_s"].get(group))
    ratios += f", all {f32['self_cpu_s'] / b16['self_cpu_s']:.1f}x"

    if "cpu_flags" in env:
        auto_note = (f"{flags_text(env)}; `cvsd.precision: auto` here: "
                     f"{profile.get('auto_reason', env.get('cpu_auto_reason', ''))}.")
    else:
        auto_note = (f"This run recorded no CPU flags; the `auto` -> {profile['auto_precision']} it reported came "
                     f"from the check used then, `torch.ops.mkldnn._is_mkldnn_bf16_supported()`, which is True on "
                     f"any AVX-512 CPU, native bfloat16 or not (issue 14), so it does not say whether that CPU has "
                     f"native bfloat16.")
    return (
        f"Where the time goes (`{profile['command']}`, {profile['date']}; {SCANS[profile['scan']][1]}, "
        f"{profile['points']:,} points, {profile['voxels']:,} voxels, {profile['threads']} thread, random weights "
        f"(torch.manual_seed(0)), load {profile['load']:.1f} at the start; {env.get('cpu', '?')}, torch "
        f"{env.get('torch', '?')}, OMP_WAIT_POLICY={omp}): torch.profiler (CPU) over one forward per precision "
        f"after one unprofiled forward each, self-CPU time grouped by op name — an op counts toward the first "
        f"group that its name or the name of an op calling it contains (attention: "
        f"`scaled_dot_product_attention` and what it calls; linear/matmul: `linear`, `matmul`, `addmm`, "
        f"`aten::mm`, `bmm`, which include the sparse convolutions' per-offset `mm`; gathers/scatters: "
        f"`index_select`, `index_add`, `index_copy`, `scatter`, `gather`, which include the sparse "
        f"convolutions' gathers and scatters and the attention's patch gathers). "
        f"{split('float32', 'float32')}; {split('bfloat16', 'bfloat16 (`torch.autocast`)')}; "
        f"float32 / bfloat16 time per group: {ratios}. "
        f"bfloat16 vs float32 descriptors, per voxel, both L2-normalised"
        f"{'' if profile['same_voxels'] else ' (WARNING: the two runs made different voxels)'}: cosine min "
        f"{profile['cosine_min']:.4f}, mean {profile['cosine_mean']:.5f}. "
        f"{auto_note} Raw numbers (and the top ops): `\"profile\"` in "
        f"`bench/results/backbone.json`."
    )


def gib(n: float) -> float:
    return n / 2 ** 30


def report(encode: list[dict], registration: list[dict], meta: dict, profile: dict | None = None) -> str:
    labels = machine_labels(encode + registration)
    cores = {r["environment"]["cpu_count"] for r in encode + registration if "environment" in r}
    if len(cores) == 1 and all("environment" in r for r in encode + registration):
        n = cores.pop()
        load_note = f"{n} cores: above ~{n - 1}, other jobs compete for them"
    else:
        load_note = "above about the number of cores minus one, other jobs compete for them"
    lines = [
        f"Commands: `{meta['command']}`; raw rows in `bench/results/backbone.json` (measured {meta['date']}; "
        f"a run replaces the rows of the configurations it measures on the same machine). "
        f"{describe_machine(encode + registration, labels)}",
        "",
        f"Network: the paper's PTv3 student (Table A1 + PTv3 defaults: encoder channels (32, 64, 128, 256, 512), "
        f"depths (2, 2, 2, 6, 2), patch 1024, 0.1 m voxels) with the 128-d descriptor head; the forward runs "
        f"the backbone and the descriptor head. **{meta['parameters']:,} parameters**, counted over the whole "
        f"`CvsdNetwork`: backbone, descriptor head and correspondence-confidence head. Weights are random "
        f"(untrained): time and memory depend on the architecture and the scan only. Each row is a fresh "
        f"process: one warm-up forward, then {meta['repeats']} timed forwards (median, best in parentheses). "
        f"\"load\" is the machine's 1-minute load average when the run started ({load_note}; multi-thread "
        f"runs suffer most, their threads wait for each other). CPU time is the process's (all its threads): with "
        f"one thread, wall time above CPU time is time the machine gave to other jobs. Peak memory: the "
        f"process's peak RSS (CPU) or `max_memory_allocated` (GPU); \"+forward\" is what the forward adds to "
        f"the loaded model.",
        "",
        "| scan | points | voxels | device | machine | precision | threads | load | forward [s] | CPU time [s] "
        "| points/s | voxels/s | peak memory [GiB] (+forward) |",
        "|---|---:|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in encode:
        label = SCANS[r["scan"]][1]
        if "error" in r:
            lines.append(f"| {label} | | | {r['device']} | {machine_of(r, labels)} | {r['precision']} | {r['threads']} "
                         f"| {r['load']:.1f} | error: {r['error']} | | | | |")
            continue
        med, best = statistics.median(r["wall_s"]), min(r["wall_s"])
        if r["device"].startswith("cuda"):
            mem = f"{gib(r['peak_gpu']):.2f} (+{gib(r['peak_gpu'] - r['base_gpu']):.2f})"
            device = r.get("gpu_name", "cuda")
        else:
            mem = f"{gib(r['peak_rss']):.2f} (+{gib(r['peak_rss'] - r['base_rss']):.2f})"
            device = "cpu"
        cpu = statistics.median(r["cpu_s"])
        lines.append(f"| {label} | {r['points']:,} | {r['voxels']:,} | {device} | {machine_of(r, labels)} | "
                     f"{r['precision']} | {r['threads']} | "
                     f"{r['load']:.1f} | {med:.2f} ({best:.2f}) | {cpu:.2f} | {r['points'] / med:,.0f} | "
                     f"{r['voxels'] / med:,.0f} | {mem} |")
    if registration:
        lines += [
            "",
            "Full registration with the cvsd backend, KITTI 00 000000 -> 000001 (both scans encoded, M_inf = 2048 "
            "FPS superpoints, top-512, RANSAC 20k, LGR 50; `Registrator.register`; one warm-up registration, "
            f"then {meta['registration_repeats']} timed; total and stages from the same run, the median_low "
            "of the timed runs):",
            "",
            "| device | machine | precision | threads | load | total [s] | encode source [s] | encode target [s] "
            "| match [s] | RANSAC [s] | LGR [s] | peak RSS [GiB] |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in registration:
            if "error" in r:
                lines.append(f"| {r['device']} | {machine_of(r, labels)} | {r['precision']} | {r['threads']} "
                             f"| {r['load']:.1f} | error: {r['error']} | | | | | | |")
                continue
            run = registration_run(r)
            pick = run["timings"]
            lines.append(f"| {r['device']} | {machine_of(r, labels)} | {r['precision']} | {r['threads']} | "
                         f"{r['load']:.1f} | {run['wall_s']:.2f} | "
                         f"{pick.get('describe_source', 0):.2f} | {pick.get('describe_target', 0):.2f} | "
                         f"{pick.get('match', 0):.2f} | {pick.get('ransac', 0):.2f} | {pick.get('lgr', 0):.2f} | "
                         f"{gib(r['peak_rss']):.2f} |")
    which = precision_paragraph(encode, registration, labels)
    if which:
        lines += ["", which]
    if profile:
        lines += ["", profile_paragraph(profile)]
    lines += ["", "#### Targets (issue 4)", ""]
    lines += targets(encode, registration, labels)
    return "\n".join(lines)


def targets(encode: list[dict], registration: list[dict], labels: dict[str, str]) -> list[str]:
    out = []
    kitti = [r for r in encode if r["scan"] == "kitti" and r["device"] == "cpu" and "error" not in r]

    def verdict(rows, key, limit, what):
        if not rows:
            return f"- {what}: n/a (not measured)"
        parts = []
        for r in rows:
            value = key(r)
            mark = "met" if value < limit else "**missed**"
            parts.append(f"{r['precision']} / {r['threads']} thread(s) / machine {machine_of(r, labels)}: "
                         f"{value:.2f} {mark}")
        return f"- {what}: " + "; ".join(parts)

    out.append(verdict(kitti, lambda r: statistics.median(r["wall_s"]), TARGET_ENCODE_S,
                       f"one 120k-point KITTI scan encoded in < {TARGET_ENCODE_S:.0f} s on this CPU [s]"))
    out.append(verdict(kitti, lambda r: gib(r["peak_rss"]), TARGET_MEMORY_GIB,
                       f"peak memory < {TARGET_MEMORY_GIB:.0f} GiB [GiB, whole process]"))
    regs = [r for r in registration if r["device"] == "cpu" and "error" not in r]
    out.append(verdict(regs, lambda r: registration_run(r)["wall_s"], TARGET_REGISTRATION_S,
                       f"full cvsd registration (both scans encoded) < {TARGET_REGISTRATION_S:.0f} s on this CPU [s]"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--scans", default=",".join(SCANS))
    parser.add_argument("--threads", default="1,2", help="CPU thread counts (torch.set_num_threads)")
    parser.add_argument("--precisions", default="float32,bfloat16")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-gpu", action="store_true", help="skip the CUDA runs even if a GPU is present")
    parser.add_argument("--no-registration", action="store_true")
    parser.add_argument("--no-encode", action="store_true", help="only the registration rows")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per configuration")
    parser.add_argument("--max-load", type=float, default=None,
                        help="before each configuration wait until the 1-min load average is at most this "
                             "(the CPU is shared; the load at the start of each run is reported)")
    parser.add_argument("--patience", type=float, default=900.0, help="longest wait for --max-load [s]")
    parser.add_argument("--results", type=Path, default=REPO / "bench" / "results" / "backbone.json",
                        help="raw results; each run replaces the rows of the configurations it measured "
                             "on the same machine")
    parser.add_argument("--from-json", action="store_true", help="only re-report the results file")
    parser.add_argument("--profile", action="store_true",
                        help="only profile one float32 and one bfloat16 forward on the KITTI scan (1 thread) and "
                             "compare their descriptors; stored under \"profile\" in the results file")
    parser.add_argument("--worker", nargs=2, metavar=("KIND", "SPEC"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        kind, spec = args.worker[0], json.loads(args.worker[1])
        workers = {"encode": worker_encode, "registration": worker_registration, "profile": worker_profile}
        result = workers[kind](spec)
        print(json.dumps(result))
        return 0

    import torch

    scans = [s for s in args.scans.split(",") if s]
    for s in scans:
        if s not in SCANS:
            parser.error(f"unknown scan {s!r}; choose from {', '.join(SCANS)}")
        if not (args.data / SCANS[s][0]).is_file():
            parser.error(f"scan not found: {args.data / SCANS[s][0]} (needs ../shared/data)")
    if args.profile and not (args.data / SCANS["kitti"][0]).is_file():
        parser.error(f"scan not found: {args.data / SCANS['kitti'][0]} (needs ../shared/data)")
    threads = [int(t) for t in args.threads.split(",") if t]
    precisions = [p for p in args.precisions.split(",") if p]
    devices = [("cpu", t) for t in threads]
    if torch.cuda.is_available() and not args.no_gpu:
        devices.append(("cuda", threads[-1]))

    command = "python bench/backbone.py" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    if args.profile:
        spec = {"scan": "kitti", "path": str(args.data / SCANS["kitti"][0]), "threads": 1,
                "load": wait_for_quiet(args.max_load, args.patience)}
        result = run_worker("profile", spec, args.timeout)
        if "error" in result:
            print(f"[profile] error: {result['error']}", flush=True)
            return 1
        result["date"] = time.strftime("%Y-%m-%d %H:%M")
        result["command"] = command
        store_profile(args.results, result)
        print(f"[profile] cosine min {result['cosine_min']:.4f} mean {result['cosine_mean']:.5f}; self-CPU "
              + ", ".join(f"{name} {p['self_cpu_s']:.2f} s" for name, p in result["profiles"].items()), flush=True)
    if args.from_json or args.profile:
        devices, scans = [], []
    for device, t in devices:
        for precision in precisions:
            for scan in ([] if args.no_encode else scans):
                spec = {"scan": scan, "path": str(args.data / SCANS[scan][0]), "device": device,
                        "precision": precision, "threads": t, "repeats": args.repeats}
                measure("encode", spec, f"{scan} {device} {precision} {t} thread(s)",
                        lambda r: f"{statistics.median(r['wall_s']):.2f} s, {r['voxels']} voxels", args, command)

    if not args.no_registration:
        for device, t in devices:
            if device == "cpu" and t != max(threads):
                continue  # registration at the machine's full thread count only
            for precision in precisions:
                spec = {"source": str(args.data / REGISTRATION_PAIR[0]),
                        "target": str(args.data / REGISTRATION_PAIR[1]),
                        "device": device, "precision": precision, "threads": t, "repeats": max(1, args.repeats - 1)}
                measure("registration", spec, f"{device} {precision} {t} thread(s)",
                        lambda r: f"{registration_run(r)['wall_s']:.2f} s", args, command)

    # Report everything in the results file: this run's rows and earlier runs' other configurations.
    records = ordered(load_results(args.results))
    encode = [r for r in records if "scan" in r]
    registration = [r for r in records if "scan" not in r]
    parameters = next((r["parameters"] for r in encode if "parameters" in r), 0)
    measured = [r for r in records if "error" not in r]
    meta = {
        "command": "`; `".join(dict.fromkeys(r.get("command", "?") for r in records)),
        "date": ", ".join(sorted({r.get("date", "?")[:10] for r in records})),
        "parameters": parameters,
        "repeats": distinct(r["repeats"] for r in measured if "scan" in r) or "?",
        "registration_repeats": distinct(r["repeats"] for r in measured if "scan" not in r) or "?",
    }
    text = report(encode, registration, meta, load_profile(args.results))
    print()
    print(text)
    if not args.no_write:
        write_markdown_section(args.out, "backbone", "Backbone", text)
        print(f"\nwrote the Backbone section of {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
