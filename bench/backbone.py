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

Weights are randomly initialised (the network is UNTRAINED): timing and memory do not depend
on the weight values, only on the architecture and the scan.

    .venv/bin/python bench/backbone.py                       # all, rewrites the Backbone section of docs/benchmarks.md
    .venv/bin/python bench/backbone.py --scans kitti --threads 2 --precisions float32 --no-write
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


def worker_encode(spec: dict) -> dict:
    import torch

    from cvsd_model.io import read_points
    from cvsd_model.network import CvsdNetwork

    torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    torch.manual_seed(0)
    network = CvsdNetwork().eval().to(device)
    points = torch.from_numpy(read_points(spec["path"])).to(device)
    use_bf16 = spec["precision"] == "bfloat16"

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
    import dataclasses

    import torch

    from cvsd_model.checkpoint import save_checkpoint
    from cvsd_model.config import CvsdConfig, load_config
    from cvsd_model.io import read_points
    from cvsd_model.network import CvsdNetwork
    from cvsd_model.registration import Registrator

    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = save_checkpoint(CvsdNetwork(), Path(tmp) / "untrained", stage="init")
        overrides = {"backend": "cvsd", "device": spec["device"], "cvsd.checkpoint": str(checkpoint)}
        has_precision = "precision" in {f.name for f in dataclasses.fields(CvsdConfig)}
        if has_precision:
            overrides["cvsd.precision"] = spec["precision"]
        registrator = Registrator(load_config(**overrides))
        if not has_precision:  # the config does not carry the key yet: set it on the backend
            registrator.backend.precision = spec["precision"]
        source = read_points(spec["source"])
        target = read_points(spec["target"])
        registrator.register(source, target)  # warm-up
        runs = []
        for _ in range(spec["repeats"]):
            t0 = time.perf_counter()
            result = registrator.register(source, target)
            runs.append({"wall_s": time.perf_counter() - t0, "timings": result.timings})
    return {**spec, "runs": runs, "peak_rss": _peak_rss_bytes()}


def record_key(record: dict) -> tuple:
    kind = "encode" if "scan" in record else "registration"
    return (kind, record.get("scan", ""), record["device"], record["precision"], record["threads"])


def load_results(path: Path) -> list[dict]:
    return json.loads(path.read_text()) if path.is_file() else []


def store_result(path: Path, record: dict) -> None:
    """Add `record` to the results file, replacing an earlier run of the same configuration."""
    records = [r for r in load_results(path) if record_key(r) != record_key(record)]
    records.append(record)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(records, indent=1) + "\n")


def ordered(records: list[dict]) -> list[dict]:
    scans = list(SCANS)
    return sorted(records, key=lambda r: (r["device"] != "cpu", r["precision"] != "float32", r["threads"],
                                          scans.index(r["scan"]) if "scan" in r else 0))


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
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=worker_env())
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
        return {**spec, "error": tail[0]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def worker_env() -> dict:
    # The workers inherit the environment as is. OMP_WAIT_POLICY matters on this shared CPU:
    # libgomp's default (threads spin while waiting) is fastest on an otherwise idle machine,
    # but with other jobs running a spinning thread holds a core its partner needs and a
    # 2-thread forward ran 3-10x slower; PASSIVE avoids that and costs ~30% on an idle machine.
    return dict(os.environ)


def gib(n: float) -> float:
    return n / 2 ** 30


def report(encode: list[dict], registration: list[dict], meta: dict) -> str:
    lines = [
        f"Commands: `{meta['command']}`; raw rows in `bench/results/backbone.json` (measured {meta['date']}; "
        f"a run replaces the rows of the configurations it measures). "
        f"{meta['machine']}",
        "",
        f"Network: the paper's PTv3 student (Table A1 + PTv3 defaults: encoder channels (32, 64, 128, 256, 512), "
        f"depths (2, 2, 2, 6, 2), patch 1024, 0.1 m voxels) with the 128-d descriptor head: "
        f"**{meta['parameters']:,} parameters**. Weights are random (untrained): time and memory depend on "
        f"the architecture and the scan only. Each row is a fresh process: one warm-up forward, then "
        f"{meta['repeats']} timed forwards (median, best in parentheses). \"load\" is the machine's 1-minute "
        f"load average when the run started (2 cores: above ~1, other jobs compete for them; 2-thread runs "
        f"suffer most, their threads wait for each other). CPU time is the process's (all its threads): with "
        f"one thread, wall time above CPU time is time the machine gave to other jobs. Peak memory: the "
        f"process's peak RSS (CPU) or `max_memory_allocated` (GPU); \"+forward\" is what the forward adds to "
        f"the loaded model.",
        "",
        "| scan | points | voxels | device | precision | threads | load | forward [s] | CPU time [s] | points/s "
        "| voxels/s | peak memory [GiB] (+forward) |",
        "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in encode:
        label = SCANS[r["scan"]][1]
        if "error" in r:
            lines.append(f"| {label} | | | {r['device']} | {r['precision']} | {r['threads']} | {r['load']:.1f} "
                         f"| error: {r['error']} | | | | |")
            continue
        med, best = statistics.median(r["wall_s"]), min(r["wall_s"])
        if r["device"].startswith("cuda"):
            mem = f"{gib(r['peak_gpu']):.2f} (+{gib(r['peak_gpu'] - r['base_gpu']):.2f})"
            device = r.get("gpu_name", "cuda")
        else:
            mem = f"{gib(r['peak_rss']):.2f} (+{gib(r['peak_rss'] - r['base_rss']):.2f})"
            device = "cpu"
        cpu = statistics.median(r["cpu_s"])
        lines.append(f"| {label} | {r['points']:,} | {r['voxels']:,} | {device} | {r['precision']} | {r['threads']} | "
                     f"{r['load']:.1f} | {med:.2f} ({best:.2f}) | {cpu:.2f} | {r['points'] / med:,.0f} | "
                     f"{r['voxels'] / med:,.0f} | {mem} |")
    if registration:
        lines += [
            "",
            "Full registration with the cvsd backend, KITTI 00 000000 -> 000001 (both scans encoded, M_inf = 2048 "
            "FPS superpoints, top-512, RANSAC 20k, LGR 50; `Registrator.register`, median of the timed runs):",
            "",
            "| device | precision | threads | load | total [s] | encode source [s] | encode target [s] | match [s] "
            "| RANSAC [s] | LGR [s] | peak RSS [GiB] |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in registration:
            if "error" in r:
                lines.append(f"| {r['device']} | {r['precision']} | {r['threads']} | {r['load']:.1f} "
                             f"| error: {r['error']} | | | | | | |")
                continue
            walls = [run["wall_s"] for run in r["runs"]]
            pick = r["runs"][walls.index(statistics.median_low(walls))]["timings"]
            lines.append(f"| {r['device']} | {r['precision']} | {r['threads']} | {r['load']:.1f} | "
                         f"{statistics.median(walls):.2f} | "
                         f"{pick.get('describe_source', 0):.2f} | {pick.get('describe_target', 0):.2f} | "
                         f"{pick.get('match', 0):.2f} | {pick.get('ransac', 0):.2f} | {pick.get('lgr', 0):.2f} | "
                         f"{gib(r['peak_rss']):.2f} |")
    lines += [
        "",
        "Where the time goes (torch.profiler, KITTI scan, 1 thread, 2026-12-13): float32 ~8 s CPU, of which "
        "serialized attention (`scaled_dot_product_attention`, 2.6 G softmax entries: every block attends "
        "over 1024-voxel patches and the head dim is 16 at every stage) ~3.0 s, linear layers ~1.9 s, "
        "sparse convolutions (stem + xCPE) ~1.1 s, gathers/scatters ~1.2 s, neighbour rulebooks ~0.2 s. "
        "bfloat16 (`torch.autocast`; this CPU has AMX) makes the matmuls ~4x faster while the CPU attention "
        "kernel gains little, so attention is ~half of the bfloat16 time. bfloat16 descriptors stay within "
        "cosine 0.996 of float32 (mean 0.99994) on this scan. `cvsd.precision: auto` (the backend's "
        "default) picks bfloat16 where the device has fast bfloat16 and float32 elsewhere.",
    ]
    lines += ["", "#### Targets (issue 4)", ""]
    lines += targets(encode, registration)
    return "\n".join(lines)


def targets(encode: list[dict], registration: list[dict]) -> list[str]:
    out = []
    kitti = [r for r in encode if r["scan"] == "kitti" and r["device"] == "cpu" and "error" not in r]

    def verdict(rows, key, limit, what):
        if not rows:
            return f"- {what}: n/a (not measured)"
        parts = []
        for r in rows:
            value = key(r)
            mark = "met" if value < limit else "**missed**"
            parts.append(f"{r['precision']} / {r['threads']} thread(s): {value:.2f} {mark}")
        return f"- {what}: " + "; ".join(parts)

    out.append(verdict(kitti, lambda r: statistics.median(r["wall_s"]), TARGET_ENCODE_S,
                       f"one 120k-point KITTI scan encoded in < {TARGET_ENCODE_S:.0f} s on this CPU [s]"))
    out.append(verdict(kitti, lambda r: gib(r["peak_rss"]), TARGET_MEMORY_GIB,
                       f"peak memory < {TARGET_MEMORY_GIB:.0f} GiB [GiB, whole process]"))
    regs = [r for r in registration if r["device"] == "cpu" and "error" not in r]
    out.append(verdict(regs, lambda r: statistics.median(run["wall_s"] for run in r["runs"]), TARGET_REGISTRATION_S,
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
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per configuration")
    parser.add_argument("--max-load", type=float, default=None,
                        help="before each configuration wait until the 1-min load average is at most this "
                             "(the CPU is shared; the load at the start of each run is reported)")
    parser.add_argument("--patience", type=float, default=900.0, help="longest wait for --max-load [s]")
    parser.add_argument("--results", type=Path, default=REPO / "bench" / "results" / "backbone.json",
                        help="raw results; each run replaces the rows of the configurations it measured")
    parser.add_argument("--from-json", action="store_true", help="only re-report the results file")
    parser.add_argument("--worker", nargs=2, metavar=("KIND", "SPEC"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        kind, spec = args.worker[0], json.loads(args.worker[1])
        result = worker_encode(spec) if kind == "encode" else worker_registration(spec)
        print(json.dumps(result))
        return 0

    import torch

    scans = [s for s in args.scans.split(",") if s]
    for s in scans:
        if s not in SCANS:
            parser.error(f"unknown scan {s!r}; choose from {', '.join(SCANS)}")
        if not (args.data / SCANS[s][0]).is_file():
            parser.error(f"scan not found: {args.data / SCANS[s][0]} (needs ../shared/data)")
    threads = [int(t) for t in args.threads.split(",") if t]
    precisions = [p for p in args.precisions.split(",") if p]
    devices = [("cpu", t) for t in threads]
    if torch.cuda.is_available() and not args.no_gpu:
        devices.append(("cuda", threads[-1]))

    command = "python bench/backbone.py" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    if args.from_json:
        devices, scans = [], []
    encode = []
    for device, t in devices:
        for precision in precisions:
            for scan in scans:
                spec = {"scan": scan, "path": str(args.data / SCANS[scan][0]), "device": device,
                        "precision": precision, "threads": t, "repeats": args.repeats}
                spec["load"] = wait_for_quiet(args.max_load, args.patience)
                result = run_worker("encode", spec, args.timeout)
                result["date"] = time.strftime("%Y-%m-%d %H:%M")
                result["command"] = command
                store_result(args.results, result)
                encode.append(result)
                shown = result.get("error") or f"{statistics.median(result['wall_s']):.2f} s, {result['voxels']} voxels"
                print(f"[encode] {scan} {device} {precision} {t} thread(s): {shown}", flush=True)

    registration = []
    if not args.no_registration and not args.from_json:
        for device, t in devices:
            if device == "cpu" and t != max(threads):
                continue  # registration at the machine's full thread count only
            for precision in precisions:
                spec = {"source": str(args.data / REGISTRATION_PAIR[0]),
                        "target": str(args.data / REGISTRATION_PAIR[1]),
                        "device": device, "precision": precision, "threads": t, "repeats": max(1, args.repeats - 1)}
                spec["load"] = wait_for_quiet(args.max_load, args.patience)
                result = run_worker("registration", spec, args.timeout)
                result["date"] = time.strftime("%Y-%m-%d %H:%M")
                result["command"] = command
                store_result(args.results, result)
                registration.append(result)
                shown = result.get("error") or f"{statistics.median(r['wall_s'] for r in result['runs']):.2f} s"
                print(f"[registration] {device} {precision} {t} thread(s): {shown}", flush=True)

    # Report everything in the results file: this run's rows and earlier runs' other configurations.
    records = ordered(load_results(args.results))
    encode = [r for r in records if "scan" in r]
    registration = [r for r in records if "scan" not in r]
    parameters = next((r["parameters"] for r in encode if "parameters" in r), 0)
    meta = {
        "command": "`; `".join(dict.fromkeys(r.get("command", "?") for r in records)),
        "date": ", ".join(sorted({r.get("date", "?")[:10] for r in records})),
        "machine": (f"{platform.processor() or platform.machine()} Linux, {os.cpu_count()} CPU cores "
                    f"shared with other engineers' jobs (timings are noisy and pessimistic; see the load "
                    f"column), torch {torch.__version__}, "
                    f"OMP_WAIT_POLICY={worker_env().get('OMP_WAIT_POLICY', 'unset (libgomp default)')}"
                    + (f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU") + "."),
        "parameters": parameters,
        "repeats": args.repeats,
    }
    text = report(encode, registration, meta)
    print()
    print(text)
    if not args.no_write:
        write_markdown_section(args.out, "backbone", "Backbone", text)
        print(f"\nwrote the Backbone section of {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
