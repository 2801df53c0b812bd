#!/usr/bin/env python3
"""GPU figures of issue 22 in one short run (sized for a 10-minute device slot): both training
stages at the paper's configuration, the data-wait share, the learned backend's describe time
and the relocalizer's per-query time with `backend: cvsd`. The same script runs on the CPU
(`--device cpu`), which is what the docs show until a GPU is lent.

Parts, each in its own subprocess with its own time limit (a part that runs out is reported as
such, the others still run):

1. train: bench/train.py's Stage-1 and Stage-2 rows (config/train/stage1.yaml / stage2.yaml: the
   paper's network, a teacher of DINOv2 ViT-L/14's architecture at 448 x 896, the full KITTI
   scans) in float32 and bfloat16: step time, samples per second, peak memory;
2. data-wait: bench/train.py --data-wait's rows (share of the step spent waiting for data,
   with and without DataLoader workers and the teacher cache);
3. describe: `Registrator.describe` of the cvsd backend (the paper's network, random weights:
   time does not depend on them) on KITTI 00/000000, float32 and bfloat16, median of repeats;
4. relocalize: register_node's relocalizer with `backend: cvsd` against a simulated town (200 m),
   live queries of four sensor kinds: seconds per query (the poses are not judged: the network
   is untrained).

Data: ../shared/data, or $CVSD_DATA (a device machine has no ../shared: copy the few files the
parts read, KITTI object 000000 and KITTI 00 frames 0 and 5 with their calibration, into an
ignored folder of the checkout, carry it, and point CVSD_DATA at it; `--prepare-town` writes the
relocalize part's simulated town there too, since the simulator ray-casts with Open3D). Needs
torch, safetensors, transformers, small_gicp, scipy, yaml, tqdm; not Open3D (the cvsd parts use
the torch implementations).

    .venv/bin/python bench/gpu.py --device cpu --threads 2 --train-steps 1 --precisions float32 \
        --repeats 2 --town-m 150 --part-timeout 420             # CPU figures, rewrites the docs section
    python bench/gpu.py --device cuda --out $OUT                 # on a device machine
    .venv/bin/python bench/gpu.py --from-json bench/results/gpu.json   # re-render
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SECTION = "gpu"
TITLE = "GPU figures (issue 22)"
RESULTS = REPO / "bench" / "results" / "gpu.json"


def data_root() -> Path:
    return Path(os.environ.get("CVSD_DATA", REPO.parent / "shared" / "data"))


def run_json(argv: list[str], timeout: float) -> tuple[dict | list | None, str]:
    """The last JSON line a child prints, or None with the reason."""
    try:
        proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    except subprocess.TimeoutExpired:
        return None, f"did not finish within {timeout:.0f} s"
    if proc.returncode:
        return None, f"exit {proc.returncode}: {proc.stderr.strip()[-1500:]}"
    for line in reversed(proc.stdout.strip().splitlines()):
        if line.startswith(("{", "[")):
            return json.loads(line), ""
    return None, "printed no result"


# ----------------------------------------------------------------------------- parts (children)


def random_checkpoint(directory: Path) -> Path:
    """The paper's network with random weights, as a checkpoint directory."""
    from cvsd_model.checkpoint import save_checkpoint
    from cvsd_model.network import CvsdNetwork, NetworkConfig

    path = directory / "random_paper_network"
    save_checkpoint(CvsdNetwork(NetworkConfig()), path, stage="stage2", steps=0)
    return path


def describe_part(args) -> dict:
    import torch

    from cvsd_model.io import read_points
    from cvsd_model.registration import Registrator

    torch.set_num_threads(args.threads)
    scan = read_points(data_root() / "kitti_odometry_00" / "velodyne" / "000000.bin")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = random_checkpoint(Path(tmp))
        for precision in ("float32", "bfloat16"):
            registrator = Registrator(**{"backend": "cvsd", "cvsd.checkpoint": str(checkpoint), "device": args.device,
                                         "cvsd.precision": precision, "fpfh.implementation": "torch"})
            seconds = []
            for k in range(args.repeats + 1):
                if args.device.startswith("cuda"):
                    torch.cuda.synchronize()
                tic = time.perf_counter()
                described = registrator.describe(scan)
                if args.device.startswith("cuda"):
                    torch.cuda.synchronize()
                if k:  # the first is warm-up (kernel selection, allocator)
                    seconds.append(time.perf_counter() - tic)
            rows.append({"precision": precision, "ran": registrator.backend.precision_decision.precision,
                         "points": int(len(scan)), "superpoints": len(described), "seconds": seconds,
                         "median_s": statistics.median(seconds)})
    return {"rows": rows}


QUERY_SENSORS = ("vlp16", "hdl32e", "os1_128", "solid_state")


def town_file(town_m: float, queries_per_kind: int) -> Path:
    return data_root() / f"gpu_town_{town_m:g}m_q{queries_per_kind}.npz"


def town_arrays(town_m: float, queries_per_kind: int) -> dict:
    """The relocalize part's town: its 64-beam map and live queries of four sensor kinds at street
    poses the drive never visited (any heading). Read from CVSD_DATA where `--prepare-town` wrote
    it (the simulator ray-casts with Open3D, which a device image lacks), else simulated here."""
    import numpy as np

    path = town_file(town_m, queries_per_kind)
    if path.is_file():
        return dict(np.load(path))
    from cvsd_model.sim.scenarios import TownScenario

    town = TownScenario.build(seed=3, size_m=town_m, map_sensor="hdl64e")
    queries = [q for k, sensor in enumerate(QUERY_SENSORS) for q in town.live_queries(sensor, queries_per_kind, seed=40 + k)]
    return {"map_points": town.map_points.astype(np.float32),
            "query_points": np.concatenate([q.points for q in queries]).astype(np.float32),
            "query_sizes": np.array([len(q.points) for q in queries]),
            "query_poses": np.array([q.T_map_sensor for q in queries]),
            "query_sensors": np.array([q.sensor for q in queries])}


def relocalize_part(args) -> dict:
    import numpy as np
    import torch

    sys.path.insert(0, str(REPO / "bench"))
    from relocalization import node_relocalizer, run_query

    torch.set_num_threads(args.threads)
    town = town_arrays(args.town_m, args.queries_per_kind)
    starts = np.concatenate([[0], np.cumsum(town["query_sizes"])])
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = random_checkpoint(Path(tmp))
        reloc = node_relocalizer(None, recipe_overrides={
            "backend": "cvsd", "cvsd.checkpoint": str(checkpoint), "device": args.device,
            "fpfh.implementation": "torch"})
        tic = time.perf_counter()
        reloc.load_map(town["map_points"], "town")
        map_seconds = time.perf_counter() - tic
        rows = []
        for k, (T, sensor) in enumerate(zip(town["query_poses"], town["query_sensors"])):
            points = town["query_points"][starts[k]:starts[k + 1]]
            row = run_query(reloc, points, T, np.eye(4))
            rows.append({"sensor": str(sensor), "points": int(len(points)), "seconds": row["seconds"],
                         "accepted": bool(row["accepted"])})
    seconds = [r["seconds"] for r in rows]
    return {"town_m": args.town_m, "map_points": int(len(town["map_points"])), "map_seconds": map_seconds,
            "rows": rows, "median_s": statistics.median(seconds), "max_s": max(seconds),
            "heading_note": f"{len(rows)} live queries (VLP-16, HDL-32, OS1-128, solid-state) at street poses "
                            "the 64-beam mapping drive never visited, any heading"}


# ----------------------------------------------------------------------------- orchestration


def run_all(args) -> dict:
    from cvsd_model.eval.report import run_record

    started = time.perf_counter()
    parts: dict = {}
    train_rows, failures = [], {}
    device_name = args.device
    if args.device.startswith("cuda"):
        import torch

        device_name = torch.cuda.get_device_name() if torch.cuda.is_available() else "cuda (not available)"
    command = "python bench/gpu.py " + " ".join(args.argv)
    record = run_record(command, REPO)

    def document() -> dict:
        return {"record": record, "device": device_name, "threads": args.threads,
                "parts": parts, "failures": failures, "seconds": time.perf_counter() - started}

    def part_timeout() -> float:
        # Each part gets its own limit, cut to what is left of the whole run's budget (a device
        # command is killed at its limit, and then only what is already written comes back).
        left = args.budget - (time.perf_counter() - started) if args.budget else math.inf
        return max(1.0, min(args.part_timeout, left))

    def done_part() -> None:
        if args.out:   # what a killed device run still brings back
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "gpu.json").write_text(json.dumps(document(), indent=1) + "\n")

    for stage, precision in ((s, p) for s in ("stage1", "stage2") for p in args.precisions):
        spec = {"stage": stage, "precision": precision, "threads": args.threads, "steps": args.train_steps,
                "warmup": 1, "frame": 0, "device": args.device}
        row, why = run_json(["bench/train.py", "--worker", json.dumps(spec)], part_timeout())
        print(f"train {stage} {precision}: " + (f"step {row['step_median_s']:.2f} s" if row else why), flush=True)
        if row:
            train_rows.append(row)
        else:
            failures[f"train {stage} {precision}"] = why
        parts["train"] = train_rows
        done_part()
    if args.data_wait:
        with tempfile.TemporaryDirectory() as scratch:
            rows = Path(scratch) / "data_wait.json"
            # It prints its markdown, not JSON: its rows are read from --data-json.
            _, why = run_json(["bench/train.py", "--data-wait", "--no-write", "--data-json", str(rows), "--device",
                               args.device, "--threads", str(args.threads), "--data-steps", "6",
                               "--data-steps-uncached", "2"], part_timeout())
            doc = json.loads(rows.read_text()) if rows.is_file() else None
        parts["data_wait"] = doc
        if doc is None:
            failures["data-wait"] = why
        print("data-wait: " + ("done" if doc else failures["data-wait"]), flush=True)
        done_part()
    for name in ("describe", "relocalize"):
        doc, why = run_json([__file__, "--part", name, "--device", args.device, "--threads", str(args.threads),
                             "--repeats", str(args.repeats), "--queries-per-kind", str(args.queries_per_kind),
                             "--town-m", str(args.town_m)],
                            part_timeout())
        parts[name] = doc
        if doc is None:
            failures[name] = why
        print(f"{name}: " + ("done" if doc else why), flush=True)
        done_part()
    return document()


def render(doc: dict) -> str:
    record, parts = doc["record"], doc["parts"]
    on_gpu = not doc["device"].startswith("cpu")
    lines = [f"Command: `{record['command']}` at commit {record['commit']}"
             + (" (with uncommitted changes)" if record.get("dirty") else "") + f" ({record['date']}); device "
             f"{doc['device']}; {record['machine']}, CPU flags {', '.join(record['cpu_flags']) or 'none'}; load "
             f"average {record['load_average']:.1f} at the start; {doc['threads']} CPU threads; whole run "
             f"{doc['seconds'] / 60:.1f} min."]
    if not on_gpu:
        lines += ["", "**No GPU rows yet**: no GPU was lent to this project's sessions so far; these are the "
                  "same script's CPU figures. On a device machine: `python bench/gpu.py --device cuda` "
                  "(with CVSD_DATA, see the script)."]
    lines += ["", "| stage | precision (ran) | step median [s] | samples / s | peak memory | teacher / image [s] |",
              "|---|---|---:|---:|---|---:|"]
    for r in parts.get("train") or []:
        memory = f"{r['peak_cuda_gib']:.2f} GiB GPU" if "peak_cuda_gib" in r else f"{r['peak_rss_gib']:.2f} GiB RSS"
        teacher = f"{r['teacher_s']:.2f}" if r["stage"] == "stage1" else "-"
        # One sample = one frame (Stage 1, both views) or one pair (Stage 2) per step at batch 1.
        lines.append(f"| {r['stage']} | {r['precision']} ({r['precision_run']}) | {r['step_median_s']:.2f} | "
                     f"{1.0 / r['step_median_s']:.3g} | {memory} | {teacher} |")
    wait = parts.get("data_wait")
    if wait:
        lines += ["", "Data wait (Stage 1, tiny student, ViT-S teacher; see Training data pipeline): "
                  + "; ".join(f"workers {r['workers']}, cache {'on' if r['cache'] else 'off'}: {r['data_share']:.1%}"
                              for r in wait["rows"]) + "."]
    describe = parts.get("describe")
    if describe:
        lines += ["", "Learned backend describe (paper network, random weights, KITTI 00/000000): "
                  + "; ".join(f"{r['precision']} (ran {r['ran']}): median {1000 * r['median_s']:.0f} ms over "
                              f"{len(r['seconds'])} ({r['points']:,} points, {r['superpoints']} superpoints)"
                              for r in describe["rows"])
                  + ". Target on an H100: under 50 ms."]
    reloc = parts.get("relocalize")
    if reloc:
        lines += ["", f"Relocalizer with `backend: cvsd` (register_node's defaults otherwise) against a simulated "
                  f"{reloc['town_m']:g} m town ({reloc['map_points']:,} points, prepared and described in "
                  f"{reloc['map_seconds']:.0f} s): "
                  f"{reloc['heading_note']}: median {reloc['median_s']:.2f} s, max {reloc['max_s']:.2f} s per query "
                  "(untrained network: the times count, the poses do not)."]
    for name, why in doc.get("failures", {}).items():
        lines.append(f"\n- {name}: not measured ({why.splitlines()[0] if why else 'failed'})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 16))
    parser.add_argument("--train-steps", type=int, default=3)
    parser.add_argument("--precisions", nargs="+", default=["float32", "bfloat16"],
                        help="train rows (a CPU without native bfloat16 emulates it: hours for Stage 1)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--queries-per-kind", type=int, default=2)
    parser.add_argument("--town-m", type=float, default=200.0, help="relocalize: the simulated town's size")
    parser.add_argument("--part-timeout", type=float, default=150.0, help="seconds per part")
    parser.add_argument("--budget", type=float, default=0.0,
                        help="seconds for the whole run (0: none); later parts get what is left")
    parser.add_argument("--no-data-wait", dest="data_wait", action="store_false")
    parser.add_argument("--out", type=Path, help="also copy the results JSON here (a device run's $OUT)")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--from-json", type=Path)
    parser.add_argument("--part", choices=("describe", "relocalize"), help=argparse.SUPPRESS)
    parser.add_argument("--prepare-town", action="store_true",
                        help="only simulate the relocalize part's town into $CVSD_DATA (bench/gpu.sh --prepare)")
    args = parser.parse_args(argv)
    args.argv = list(argv if argv is not None else sys.argv[1:])
    if args.prepare_town:
        import numpy as np

        path = town_file(args.town_m, args.queries_per_kind)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **town_arrays(args.town_m, args.queries_per_kind))
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
        return 0
    if args.part:
        print(json.dumps((describe_part if args.part == "describe" else relocalize_part)(args)))
        return 0
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    doc = json.loads(args.from_json.read_text()) if args.from_json else run_all(args)
    if not args.from_json:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(doc, indent=1) + "\n")
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "gpu.json").write_text(json.dumps(doc, indent=1) + "\n")
    body = render(doc)
    print(body)
    if not args.no_write:
        from cvsd_model.eval.report import write_markdown_section

        write_markdown_section(REPO / "docs" / "benchmarks.md", SECTION, TITLE, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
