#!/usr/bin/env python3
"""Held-out evaluation of CPU-trained Stage-2 checkpoints against the FPFH backend.

Every method runs the same pose pipeline (cvsd_model.registration.Registrator with the paper's
inference recipe, config/cvsd_reg.yaml: 2048 FPS superpoints, top-512 correspondences, 3-point
RANSAC 20k / 1.5 m, LGR 50 / 0.6 m); only the descriptors differ: `fpfh` (Open3D FPFH) or
`cvsd` with a checkpoint. "CVSD-Reg" is not what runs here: the checkpoints are small students
trained from scratch on this CPU without Stage-1 distillation (the paper's control).

Pairs: the real pairs of ../shared/data/reference_pairs.json whose scans the checkpoints never
saw (config/train/stage2_cpu.yaml trains on the KITTI 00 and Ouster pairs): AV2 (2 x VLP-32C),
small_gicp, Hesai QT -> P64, two Livox MID-100 pairs. Each pair is registered as captured and
under `--offsets` seeded random offsets of the query (yaw uniform over the full circle, up to
10 m, as a relocalizer meets them), reported apart, so the heading recipe shows. Success at the paper's thresholds (cvsd_model.eval.metrics);
the references of Hesai and Livox are approximate, so read their strict column with care.
Also timed: describe of the 124k-point KITTI scan 00/000000 by each checkpoint.

    .venv/bin/python bench/checkpoint_eval.py --checkpoint paper=DIR --checkpoint relocalization=DIR
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from cvsd_model.eval.report import write_markdown_section  # noqa: E402

DATA = REPO.parent / "shared" / "data"
HELD_OUT = ("av2_7fab2350_sweep0_sweep1", "small_gicp_source_to_target", "pjlab_qt_to_p64",
            "mlcc_mid100_L2_12_13", "mlcc_mid100_L1_10_vs_L2_12")
RESULTS = REPO / "bench" / "results" / "checkpoint_eval.json"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", action="append", default=[], metavar="LABEL=DIR")
    parser.add_argument("--offsets", type=int, default=4)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--from-json", action="store_true")
    parser.add_argument("--describe-only", action="store_true",
                        help="only time describe of KITTI 00/000000 per method (print, no files)")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)

    import torch

    from cvsd_model.checkpoint import read_checkpoint_info
    from cvsd_model.data.augment import random_yaw_offset
    from cvsd_model.eval.metrics import registration_errors, success_rates
    from cvsd_model.io import load_reference_pairs, read_points
    from cvsd_model.precision import read_cpu_facts
    from cvsd_model.registration import Registrator

    if args.from_json:
        document = json.loads(RESULTS.read_text())
    else:
        torch.set_num_threads(args.threads)
        methods = {"fpfh": Registrator(backend="fpfh")}
        info = {}
        for item in args.checkpoint:
            label, path = item.split("=", 1)
            ckpt = read_checkpoint_info(path)
            methods[f"cvsd ({label})"] = Registrator(backend="cvsd", **{
                "cvsd.checkpoint": path, "cvsd.voxel_size": ckpt.network.backbone.voxel_size,
                "cvsd.precision": "float32"})
            info[f"cvsd ({label})"] = {"path": path, "steps": ckpt.metadata["steps"], "notes": ckpt.metadata["notes"],
                                       "parameters": ckpt.num_parameters, "size_mib": ckpt.size_bytes / 2**20}
        if args.describe_only:
            for method, seconds in describe_times(methods, read_points).items():
                print(f"{method}: describe KITTI 00/000000 {seconds:.3f} s ({args.threads} threads)")
            return 0
        pairs = {p.name: p for p in load_reference_pairs(DATA)}
        rows = []
        for name in HELD_OUT:
            pair = pairs[name]
            source, target = read_points(pair.src), read_points(pair.tgt)
            rng = np.random.default_rng([args.seed, HELD_OUT.index(name)])
            for k in range(-1, args.offsets):
                # k = -1: the pair as captured (no offset); k >= 0: a random heading and shift.
                offset = np.eye(4) if k < 0 else random_yaw_offset(rng)
                moved = source.copy()
                moved[:, :3] = source[:, :3] @ offset[:3, :3].T + offset[:3, 3]
                T_gt = pair.T_tgt_src @ np.linalg.inv(offset)
                for method, reg in methods.items():
                    tic = time.perf_counter()
                    try:
                        result = reg.register(moved, target)
                        T, confidence = result.transform, result.confidence
                    except ValueError:
                        T, confidence = None, 0.0
                    rte, rre = registration_errors(T, T_gt)
                    rows.append({"pair": name, "offset": k, "kind": "as captured" if k < 0 else "random heading",
                                 "method": method, "rte": rte, "rre": rre,
                                 "confidence": confidence, "seconds": time.perf_counter() - tic})
                    print(f"{name} o{k} {method}: {rte:.2f} m {rre:.2f} deg conf {confidence:.2f}", flush=True)
        describe = describe_times(methods, read_points)
        facts = read_cpu_facts()
        document = {"rows": rows, "describe_s": describe, "checkpoints": info, "offsets": args.offsets,
                    "seed": args.seed, "cpu": facts.model,
                    "flags": sorted(f for f in (facts.flags or ()) if f in ("avx512f", "avx512_bf16", "amx_bf16")),
                    "command": "python bench/checkpoint_eval.py " + " ".join(argv if argv is not None else sys.argv[1:])}
        RESULTS.write_text(json.dumps(document, indent=1, default=float) + "\n")

    body = render(document, success_rates)
    print(body)
    if not args.no_write:
        write_markdown_section(REPO / "docs" / "benchmarks.md", "checkpoint-eval",
                               "Stage-2 CPU checkpoints (held-out real pairs)", body)
    return 0


def describe_times(methods: dict, read_points) -> dict[str, float]:
    """Median of 3 describes of KITTI 00/000000 (124,668 points) per method, after one warm-up."""
    scan = read_points(DATA / "kitti_odometry_00" / "velodyne" / "000000.bin")
    out = {}
    for method, reg in methods.items():
        reg.describe(scan)
        times = []
        for _ in range(3):
            tic = time.perf_counter()
            reg.describe(scan)
            times.append(time.perf_counter() - tic)
        out[method] = statistics.median(times)
    return out


def render(document: dict, success_rates) -> str:
    all_rows = document["rows"]
    methods = list(dict.fromkeys(r["method"] for r in all_rows))
    lines = [f"Command: `{document['command']}` ({document['offsets']} offsets per pair, seed {document['seed']}; "
             f"CPU {document['cpu']}, flags {', '.join(document['flags']) or 'none'} of avx512f / avx512_bf16 / "
             "amx_bf16).", "",
             "| cases | method | pairs | SR 0.5 m / 1 deg | SR 1 m / 2 deg | SR 2 m / 5 deg | median RTE [m] "
             "| median RRE [deg] | wrong at confidence >= 0.9 | describe KITTI 124k [s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for kind, method in ((k, m) for k in ("as captured", "random heading") for m in methods):
        mine = [r for r in all_rows if r["method"] == method and r.get("kind", "random heading") == kind]
        if not mine:
            continue
        errors = [(r["rte"], r["rre"]) for r in mine]
        rates = success_rates([e[0] for e in errors], [e[1] for e in errors])
        finite = lambda v: statistics.median(v) if v else math.inf  # noqa: E731
        wrong = sum(1 for r in mine if r["confidence"] >= 0.9 and not (r["rte"] < 2 and r["rre"] < 5))
        lines.append(f"| {kind} | {method} | {len(mine)} | " + " | ".join(f"{100 * x:.1f} %" for x in rates) +
                     f" | {finite([e[0] for e in errors]):.2f} | {finite([e[1] for e in errors]):.2f} | {wrong} | "
                     f"{document['describe_s'][method]:.2f} |")
    rows = all_rows
    lines += ["", "Per pair (successes at 2 m / 5 deg over all cases of the pair; wrong = beyond 2 m / 5 deg):", "",
              "| pair | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for pair in dict.fromkeys(r["pair"] for r in rows):
        cells = []
        for method in methods:
            mine = [r for r in rows if r["pair"] == pair and r["method"] == method]
            cells.append(f"{sum(r['rte'] < 2 and r['rre'] < 5 for r in mine)} / {len(mine)}")
        lines.append(f"| {pair} | " + " | ".join(cells) + " |")
    for method, info in document["checkpoints"].items():
        lines.append("")
        lines.append(f"{method}: {info['path']}, {info['steps']} steps, {info['parameters']:,} parameters, "
                     f"{info['size_mib']:.1f} MiB; {info['notes']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
