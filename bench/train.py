#!/usr/bin/env python3
"""Training benchmark: step time and peak memory of Stage 1 and Stage 2, the paper's configuration.

Stage 2: one real KITTI pair (kitti_odometry_00 000005 -> 000000, official reference), the
paper's Stage-2 configuration (config/train/stage2.yaml: the same network, 1024 superpoints,
top-1024 correspondences, point dropout), both full scans in one stacked Siamese pass.

Stage 1: one real KITTI frame with its camera (kitti_object/training 000000: HDL-64E scan, image_2),
the paper's Stage-1 configuration (config/train/stage1.yaml: PTv3 (32, 64, 128, 256, 512) x
(2, 2, 2, 6, 2), 0.1 m voxels, both views of the full scan in one stacked pass, M_rv 2048) and
a teacher of DINOv2 ViT-L/14's architecture at 448 x 896 (random weights: facebook/dinov2-large
cannot be downloaded here, and time and memory depend on the architecture, not the weights).
Each precision runs in a fresh subprocess, so its peak resident memory (ru_maxrss; on CUDA
torch.cuda.max_memory_allocated) is its own: `--warmup` steps, then `--steps` timed
optimizer steps through the real Trainer (teacher, lifting, augmentation, forward, backward,
AdamW), without the teacher cache; the teacher's share is timed on its own afterwards.
Every row records the CPU it ran on and its bfloat16-relevant flags (cvsd_model.precision).

    .venv/bin/python bench/train.py                       # float32 + bfloat16, rewrites the Training section
    .venv/bin/python bench/train.py --precisions float32 --steps 1 --no-write
    .venv/bin/python bench/train.py --from-json           # re-render from bench/results/train.json

Data wait (`--data-wait`, issue 22): the share of each Stage-1 step spent waiting for its batch
(`data_seconds`: blocked on the DataLoader, plus the main process's teacher forwards for cache
misses and the copy to the device) with and without DataLoader workers and the teacher cache
(filled first by cvsd_model.train.teacher_cache, as `cvsd-train cache-teacher` does, and timed).
Frames: the 3 KITTI object frames (PNG) and the nuScenes key frame (6 JPEG cameras) of
../shared/data, read from disk every step; config/train/tiny.yaml's student at data.max_points
(a step of a few tenths of a second on this CPU: the harshest case for the data path) and a
teacher of DINOv2 ViT-S/14's architecture at the paper's 448 x 896 (random weights; ViT-L costs
~27 s per image here at load average 4, too slow for a bench of a few minutes; its maps are 2.7x
larger to read).
Writes bench/results/train_data.json and the "Training data pipeline" section.

    .venv/bin/python bench/train.py --data-wait
"""
from __future__ import annotations

import argparse
import json
import os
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

# $CVSD_DATA: where a machine without ../shared keeps the few files read here (bench/gpu.py).
DATA = Path(os.environ.get("CVSD_DATA", REPO.parent / "shared" / "data"))
RESULTS = REPO / "bench" / "results" / "train.json"
DOCS = REPO / "docs" / "benchmarks.md"
DATA_RESULTS = REPO / "bench" / "results" / "train_data.json"
DATA_SECTION = "train-data"
#: facebook/dinov2-small's architecture (its config.json), random weights.
VIT_S = {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6, "mlp_ratio": 4,
         "patch_size": 14, "image_size": 518, "layerscale_value": 1.0, "qkv_bias": True}
#: (DataLoader workers, teacher cache) of the data-wait rows.
DATA_VARIANTS = ((0, False), (2, False), (0, True), (1, True), (2, True))
#: facebook/dinov2-large's architecture (its config.json), random weights.
VIT_L = {"hidden_size": 1024, "num_hidden_layers": 24, "num_attention_heads": 16, "mlp_ratio": 4,
         "patch_size": 14, "image_size": 518, "layerscale_value": 1.0, "qkv_bias": True}


def machine() -> dict:
    from cvsd_model.precision import read_cpu_facts

    facts = read_cpu_facts()
    flags = sorted(f for f in (facts.flags or ()) if f in ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16"))
    return {"cpu": facts.model, "flags": flags, "cores": os.cpu_count()}


def worker(spec: dict) -> dict:
    if spec["stage"] in ("data-wait", "cache-fill"):
        return data_wait_worker(spec)
    return stage2_worker(spec) if spec["stage"] == "stage2" else stage1_worker(spec)


def timed_run(spec: dict, config_file: str, task_factory, **extra) -> tuple:
    """`warmup` + `steps` optimizer steps of a task through the real Trainer: (task, trainer, row)."""
    import torch

    from cvsd_model.train.config import load_train_config
    from cvsd_model.train.trainer import Trainer

    torch.set_num_threads(spec["threads"])
    overrides = {"precision": spec["precision"], "device": spec["device"], "steps": 10**6,
                 "checkpoint_every": 10**6, "log_every": 10**6, **extra}
    config = load_train_config(REPO / "config" / "train" / config_file, **overrides)
    task = task_factory(config)
    with tempfile.TemporaryDirectory() as run:
        trainer = Trainer(config, task, run, progress=False)
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
        history = trainer.fit(until=spec["warmup"] + spec["steps"])
    steps = [row["seconds"] for row in history[spec["warmup"]:]]
    row = {
        **spec, "step_s": steps, "step_median_s": statistics.median(steps),
        "precision_run": trainer.precision.precision, "precision_reason": trainer.precision.reason,
        "parameters": sum(p.numel() for p in trainer.model.parameters()),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "loss": history[-1]["total"], "machine": machine(),
    }
    if torch.cuda.is_available():
        row["peak_cuda_gib"] = torch.cuda.max_memory_allocated() / 2**30
        row["gpu"] = torch.cuda.get_device_name()
    return task, trainer, row


def stage2_worker(spec: dict) -> dict:
    from cvsd_model.io import load_kitti_pairs, read_points
    from cvsd_model.train.stage2 import PairSample, Stage2Task

    pair = next(p for p in load_kitti_pairs(DATA / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
                if p.kind == "official" and (p.target_frame, p.source_frame) == (0, 5))
    sample = PairSample(read_points(pair.src), read_points(pair.tgt), pair.T_tgt_src, "kitti00 5->0")
    # Random weights (init scratch): time and memory do not depend on them.
    _, _, row = timed_run(spec, "stage2.yaml", lambda c: Stage2Task(c, pairs=[sample], data_labels=["kitti00"]),
                          init="scratch")
    return {**row, "points": int(len(sample.source) + len(sample.target)), "visible": 0, "teacher_s": 0.0}


def stage1_worker(spec: dict) -> dict:
    from cvsd_model.datasets import KittiObjectFrames
    from cvsd_model.train.stage1 import Stage1Task

    frame = KittiObjectFrames(DATA / "kitti_object")[spec["frame"]]
    task, _, row = timed_run(spec, "stage1.yaml", lambda c: Stage1Task(c, frames=[frame], data_labels=["kitti"]),
                             **{"teacher.random_init": VIT_L, "teacher.device": spec["device"]})
    tic = time.perf_counter()
    task.teacher([frame.cameras[0].image])
    teacher_s = time.perf_counter() - tic
    return {**row, "points": int(frame.points.shape[0]), "visible": int(task.lift(frame).index.numel()),
            "teacher_s": teacher_s}


def data_wait_worker(spec: dict) -> dict:
    """One data-wait row (or, stage cache-fill, the cache filled and timed) in this process."""
    import torch

    from cvsd_model.datasets import CalibPklFrames, KittiObjectFrames
    from cvsd_model.datasets.pair_sources import ConcatPairs
    from cvsd_model.train.config import load_train_config
    from cvsd_model.train.stage1 import Stage1Task
    from cvsd_model.train.teacher_cache import fill_teacher_cache
    from cvsd_model.train.trainer import Trainer

    load = os.getloadavg()[0]
    torch.set_num_threads(spec["threads"])
    frames = ConcatPairs([KittiObjectFrames(DATA / "kitti_object"), CalibPklFrames([DATA / "nuscenes_sample"])])
    config = load_train_config(
        REPO / "config" / "train" / "stage1.yaml", REPO / "config" / "train" / "tiny.yaml",
        **{"steps": 10**6, "checkpoint_every": 10**6, "log_every": 10**6, "device": spec["device"],
           "teacher.random_init": VIT_S, "teacher.image_size": [448, 896], "teacher.device": spec["device"],
           "teacher.cache_dir": spec["cache_dir"], "data.max_points": spec["max_points"],
           "data.num_workers": spec["workers"]})
    task = Stage1Task(config, frames=frames, data_labels=["kitti_object", "nuscenes_sample"])
    if spec["stage"] == "cache-fill":
        report = fill_teacher_cache(task.teacher, frames, num_workers=spec["workers"], progress=False)
        return {**spec, "frames": len(report.frames), "images": report.images, "computed": report.computed,
                "seconds": report.seconds, "load_average": load}
    with tempfile.TemporaryDirectory() as run:
        history = Trainer(config, task, run, progress=False).fit(until=spec["warmup"] + spec["steps"])
    rows = history[spec["warmup"]:]
    data, step = [r["data_seconds"] for r in rows], [r["seconds"] for r in rows]
    return {**spec, "cache": bool(spec["cache_dir"]), "data_s": data, "step_s": step,
            "data_share": sum(data) / sum(step), "step_median_s": statistics.median(step),
            "data_median_s": statistics.median(data), "teacher_forwards": task.teacher.forwards,
            "load_average": load, "loss": rows[-1]["total"]}


def run_data_wait(args) -> dict:
    from cvsd_model.eval.report import run_record

    def child(spec: dict) -> dict:
        proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], capture_output=True,
                              text=True)
        if proc.returncode:
            raise RuntimeError(proc.stderr[-3000:])
        return json.loads(proc.stdout.strip().splitlines()[-1])

    command = ".venv/bin/python bench/train.py " + " ".join(args.argv)
    base = {"threads": args.threads, "device": args.device, "max_points": args.max_points, "warmup": args.warmup}
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        fill = child({**base, "stage": "cache-fill", "workers": 2, "cache_dir": cache, "steps": 0})
        print(f"cache-fill: {fill['images']} images in {fill['seconds']:.1f} s", flush=True)
        for workers, cached in DATA_VARIANTS:
            spec = {**base, "stage": "data-wait", "workers": workers, "cache_dir": cache if cached else "",
                    "steps": args.data_steps if cached else args.data_steps_uncached}
            row = child(spec)
            row["cache_dir"] = "(filled)" if cached else ""
            print(f"workers {workers}, cache {'on' if cached else 'off'}: data {row['data_share']:.1%} of the step "
                  f"(step median {row['step_median_s']:.2f} s, load {row['load_average']:.1f})", flush=True)
            rows.append(row)
    fill["cache_dir"] = "(temporary)"
    return {"record": run_record(command, REPO), "fill": fill, "rows": rows}


def render_data_wait(document: dict) -> str:
    record, fill = document["record"], document["fill"]
    lines = [f"Command: `{record['command']}` at commit {record['commit']}"
             + (" (with uncommitted changes)" if record.get("dirty") else "") + f" ({record['date']}); "
             f"{record['machine']}, CPU flags {', '.join(record['cpu_flags']) or 'none'}; 1-minute load average "
             f"{record['load_average']:.1f} at the start (2 cores shared with other jobs: timings compete).", "",
             "Stage 1, config/train/tiny.yaml's student, data.max_points "
             f"{document['rows'][0]['max_points']:,}, batch of 1 frame; frames: 3 KITTI object frames (PNG) and the "
             "nuScenes key frame (6 JPEG cameras), read from disk each step; teacher: DINOv2 ViT-S/14's architecture "
             f"(random weights) at 448 x 896, run on the CPU. {document['rows'][0]['threads']} torch threads in the "
             "main process, 1 per worker. `data` is the time a step waited for its batch (blocked on the loader, "
             "plus teacher forwards of cache misses in the main process); the share is summed data over summed "
             f"step time of the timed steps (after {document['rows'][0]['warmup']} warm-up step).", "",
             "| workers | teacher cache | steps timed | data share of the step | data median [s] | step median [s] | "
             "teacher forwards (main process) | load average |",
             "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in document["rows"]:
        lines.append(f"| {r['workers']} | {'filled ahead' if r['cache'] else 'none'} | {len(r['step_s'])} | "
                     f"{r['data_share']:.1%} | {r['data_median_s']:.3f} | {r['step_median_s']:.2f} | "
                     f"{r['teacher_forwards']} | {r['load_average']:.1f} |")
    lines += ["", f"Filling the cache (`fill_teacher_cache`, as `cvsd-train cache-teacher` does, 2 workers): "
              f"{fill['images']} images of {fill['frames']} frames in {fill['seconds']:.1f} s "
              f"({fill['seconds'] / max(fill['images'], 1):.2f} s per image, the teacher forward nearly all of it)."]
    return "\n".join(lines)


def render(rows: list[dict], command: str) -> str:
    lines = []
    machines = {json.dumps(r["machine"], sort_keys=True) for r in rows}
    for m in machines:
        m = json.loads(m)
        lines.append(f"Machine: {m['cpu']}, {m['cores']} cores; bf16-relevant flags present: "
                     f"{', '.join(m['flags']) or 'none'} (absent: "
                     f"{', '.join(f for f in ('avx512_bf16', 'amx_tile', 'amx_bf16') if f not in m['flags']) or 'none'}).")
    lines += ["", f"Command: `{command}`", "",
              "| stage | device | precision | threads | points (visible) | step median [s] | steps timed | "
              "teacher / image [s] | peak memory | parameters |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        memory = f"{r['peak_cuda_gib']:.2f} GiB CUDA" if "peak_cuda_gib" in r else f"{r['peak_rss_gib']:.2f} GiB RSS"
        visible = f" ({r['visible']:,})" if r["stage"] == "stage1" else " (both scans)"
        teacher = f"{r['teacher_s']:.1f}" if r["stage"] == "stage1" else "-"
        lines.append(f"| {r['stage']} | {r.get('gpu', r['device'])} | {r['precision_run']} | {r['threads']} | "
                     f"{r['points']:,}{visible} | {r['step_median_s']:.1f} | "
                     f"{', '.join(f'{s:.1f}' for s in r['step_s'])} | {teacher} | {memory} | "
                     f"{r['parameters']:,} |")
    lines += ["", "A Stage-1 step is one optimizer step on the frame's two views (2 x points, one stacked "
              "forward), teacher included (no feature cache); the teacher column is its share, timed alone "
              "afterwards. A Stage-2 step is one optimizer step on the pair (both scans in one Siamese pass, "
              "superpoints, matching, L_corr + 0.5 L_pose). Weights are random (timing does not depend on them)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stages", nargs="+", default=["stage1", "stage2"], choices=["stage1", "stage2"])
    parser.add_argument("--precisions", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--merge", action="store_true", help="keep the stored rows of stages not run now")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--frame", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--from-json", action="store_true")
    parser.add_argument("--data-wait", action="store_true",
                        help="measure the data-wait share of the step instead (train_data.json, its own section)")
    parser.add_argument("--data-steps", type=int, default=10, help="--data-wait: timed steps with the cache")
    parser.add_argument("--data-steps-uncached", type=int, default=4,
                        help="--data-wait: timed steps without it (each runs the teacher)")
    parser.add_argument("--max-points", type=int, default=6000, help="--data-wait: data.max_points")
    parser.add_argument("--data-json", type=Path, default=DATA_RESULTS, help="--data-wait: where the rows go")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    args.argv = list(argv if argv is not None else sys.argv[1:])
    if args.data_wait:
        if args.from_json:
            document = json.loads(args.data_json.read_text())
        else:
            if not (DATA / "kitti_object").is_dir():
                print(f"bench/train.py: real data not found at {DATA}", file=sys.stderr)
                return 2
            document = run_data_wait(args)
            args.data_json.parent.mkdir(parents=True, exist_ok=True)
            args.data_json.write_text(json.dumps(document, indent=1) + "\n")
        body = render_data_wait(document)
        print(body)
        if not args.no_write:
            write_markdown_section(DOCS, DATA_SECTION, "Training data pipeline (issue 22)", body)
        return 0
    command = "python bench/train.py " + " ".join(a for a in (argv if argv is not None else sys.argv[1:]))
    if args.from_json:
        document = json.loads(RESULTS.read_text())
        rows, command = document["rows"], document["command"]
    else:
        if not (DATA / "kitti_object").is_dir():
            print(f"bench/train.py: real data not found at {DATA}", file=sys.stderr)
            return 2
        rows = []
        if args.merge and RESULTS.is_file():
            stored = json.loads(RESULTS.read_text())
            rows = [r for r in stored["rows"] if r["stage"] not in args.stages]
            command = stored["command"] + "; " + command
        for stage, precision in ((s, p) for s in args.stages for p in args.precisions):
            spec = {"stage": stage, "precision": precision, "threads": args.threads, "steps": args.steps,
                    "warmup": args.warmup, "frame": args.frame, "device": args.device}
            print(f"{stage} {precision} ...", flush=True)
            proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], capture_output=True,
                                  text=True)
            if proc.returncode:
                print(proc.stderr[-3000:], file=sys.stderr)
                return 1
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            print(f"  step {row['step_median_s']:.1f} s, teacher {row['teacher_s']:.1f} s, "
                  f"peak {row['peak_rss_gib']:.2f} GiB", flush=True)
            rows.append(row)
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps({"command": command, "rows": rows}, indent=1) + "\n")
    body = render(rows, command)
    print(body)
    if not args.no_write:
        write_markdown_section(DOCS, "train", "Training", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
