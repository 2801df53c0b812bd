#!/usr/bin/env python3
"""Held-out evaluation of CPU-trained Stage-2 checkpoints against the FPFH backend.

Every method runs the same pose pipeline (cvsd_model.registration.Registrator); only the
descriptors differ: `fpfh` (Open3D FPFH) or `cvsd` with a checkpoint. `--recipe product` (the
default) is config/relocalization.yaml, register_node's recipe (consistency graph, small_gicp fine
stage, pose verification); `--recipe paper` is config/cvsd_reg.yaml (2048 FPS superpoints,
top-512, 3-point RANSAC 20k / 1.5 m, LGR 50 / 0.6 m). "CVSD-Reg" is not what runs here: the
checkpoints are small students trained from scratch on this CPU without Stage-1 distillation
(the paper's control).

Pairs: the real pairs of ../shared/data/reference_pairs.json whose scans the checkpoints never
saw (config/train/stage2_cpu.yaml trains on the KITTI 00 and Ouster pairs): AV2 (2 x VLP-32C),
small_gicp, Hesai QT -> P64, two Livox MID-100 pairs. Each pair is registered as captured and
under `--offsets` seeded random offsets of the query (yaw uniform over the full circle, up to
10 m, as a relocalizer meets them), reported apart, so the heading recipe shows. Success at the paper's thresholds (cvsd_model.eval.metrics);
the references of Hesai and Livox are approximate, so read their strict column with care.

Relocalization (product recipe only, unless --no-relocalization): register_node's relocalizer, which runs the
product recipe, with each method's
descriptors on the real sequences of bench/relocalization.py's report split (livox_avia_handheld,
and with --sequences the fetched HKU_MB and Riverside02), none of them in any checkpoint's
training: positives, edges, negatives and scans from elsewhere, wrong accepted poses counted.
Also timed: describe of the 124k-point KITTI scan 00/000000 by each checkpoint.

The verdict (`ships`): a checkpoint ships only if it beats FPFH on both parts: no more wrong
accepted poses, at least as many right results on each part, and more on one. A run without
the relocalization part (--no-relocalization, --recipe paper) gives no ship verdict.

    .venv/bin/python bench/checkpoint_eval.py --checkpoint control=DIR --sequences /work/data/fastlio_sc
"""
from __future__ import annotations

import argparse
import json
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
#: --recipe -> where its rows go
RESULTS = {"product": REPO / "bench" / "results" / "checkpoint_eval.json",
           "paper": REPO / "bench" / "results" / "checkpoint_eval_paper.json"}
#: --recipe -> the recipe file over config/cvsd_reg.yaml (None: the paper's recipe itself)
RECIPES = {"product": REPO / "config" / "relocalization.yaml", "paper": None}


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
    parser.add_argument("--recipe", choices=tuple(RECIPES), default="product",
                        help="the pose pipeline every method runs (default: the product recipe)")
    parser.add_argument("--no-relocalization", action="store_true", help="pairs only")
    parser.add_argument("--sequences", type=Path, help="folder holding the fetched keyframe sequences "
                        "(bench/relocalization.py); without it only livox_avia_handheld is queried")
    parser.add_argument("--real-per-label", type=int, default=25, help="relocalization queries per label and sequence")
    parser.add_argument("--outside", type=int, default=5, help="scans from elsewhere per sequence")
    args = parser.parse_args(argv)

    import torch

    from cvsd_model.checkpoint import read_checkpoint_info
    from cvsd_model.config import load_config
    from cvsd_model.data.augment import random_yaw_offset
    from cvsd_model.eval.metrics import registration_errors, success_rates
    from cvsd_model.io import load_reference_pairs, read_points
    from cvsd_model.precision import read_cpu_facts
    from cvsd_model.registration import Registrator

    if args.from_json:
        document = json.loads(RESULTS[args.recipe].read_text())
    else:
        torch.set_num_threads(args.threads)
        recipe = RECIPES[args.recipe]
        backends = {"fpfh": {"backend": "fpfh"}}
        info = {}
        for item in args.checkpoint:
            label, path = item.split("=", 1)
            ckpt = read_checkpoint_info(path)
            backends[f"cvsd ({label})"] = {"backend": "cvsd", "cvsd.checkpoint": path,
                                           "cvsd.voxel_size": ckpt.network.backbone.voxel_size,
                                           "cvsd.precision": "float32"}
            info[f"cvsd ({label})"] = {"path": path, "steps": ckpt.metadata["steps"], "notes": ckpt.metadata["notes"],
                                       "parameters": ckpt.num_parameters, "size_mib": ckpt.size_bytes / 2**20}
        methods = {m: Registrator(load_config(recipe, **keys)) for m, keys in backends.items()}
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
        # register_node's relocalizer runs the product recipe: under --recipe paper the part would
        # measure another pipeline than the pairs do.
        relocalization = [] if args.no_relocalization or args.recipe != "product" else relocalization_rows(
            backends, args.sequences, args.real_per_label, args.outside)
        describe = describe_times(methods, read_points)
        facts = read_cpu_facts()
        document = {"rows": rows, "relocalization": relocalization, "recipe": args.recipe,
                    "describe_s": describe, "checkpoints": info, "offsets": args.offsets,
                    "seed": args.seed, "cpu": facts.model,
                    "flags": sorted(f for f in (facts.flags or ()) if f in ("avx512f", "avx512_bf16", "amx_bf16")),
                    "command": "python bench/checkpoint_eval.py " + " ".join(argv if argv is not None else sys.argv[1:])}
        RESULTS[args.recipe].write_text(json.dumps(document, indent=1, default=float) + "\n")

    body = render(document, success_rates)
    print(body)
    if not args.no_write:
        key = "checkpoint-eval" + ("" if args.recipe == "product" else f"-{args.recipe}")
        write_markdown_section(REPO / "docs" / "benchmarks.md", key,
                               f"Stage-2 CPU checkpoints against FPFH ({args.recipe} recipe, held-out real data)", body)
    return 0


def relocalization_rows(backends: dict[str, dict], sequences: Path | None, per_label: int,
                        outside: int) -> list[dict]:
    """register_node's relocalizer (bench/relocalization.py's, the product recipe) with each
    method's descriptors, on the real sequences of the report split; rows labelled by method."""
    sys.path.insert(0, str(REPO / "bench"))
    from relocalization import node_relocalizer, real_rows
    from tqdm import tqdm

    out, usable = [], None
    for method, keys in backends.items():   # fpfh first: its reference checks choose the queries of all
        reloc = node_relocalizer(None, recipe_overrides=keys)
        bar = tqdm(desc=f"relocalization ({method})", unit="query")

        def progress(row):
            bar.update(1)
            bar.set_postfix_str(f"{row['set']} {row['label']} acc={row['accepted']} right={row.get('right', '-')}")

        rows, skipped = real_rows(reloc, "report", sequences, per_label, outside, progress, usable)
        bar.close()
        if usable is None:
            usable = {(r["set"], r["query"]) for r in rows if r["label"] != "outside"}
        out += [{"method": method, "set": r["set"], "label": r["label"], "query": r["query"],
                 "accepted": r["accepted"], "right": r.get("right", False), "confidence": r["confidence"],
                 "seconds": r["seconds"], "rte": r.get("rte"), "rre": r.get("rre")} for r in rows]
        out += [{"method": method, "skipped": s} for s in skipped]
    return out


def right_pair(row: dict, max_rte_m: float = 1.0, max_rre_deg: float = 2.0) -> bool:
    """A pair result within 1 m / 2 deg (or the given limits), as the table's SR columns count it
    (strict)."""
    from cvsd_model.eval.metrics import success_flags

    return bool(success_flags(row["rte"], row["rre"], max_rte_m, max_rre_deg))


def confident_wrong(row: dict) -> bool:
    """A pair result beyond 2 m / 5 deg given with confidence >= 0.9."""
    return row["confidence"] >= 0.9 and not right_pair(row, 2.0, 5.0)


def tallies(document: dict) -> dict[str, dict[str, int]]:
    """Per method: right pair results (1 m / 2 deg), wrong ones at confidence >= 0.9 (beyond
    2 m / 5 deg), relocalization queries accepted right and accepted wrong (any accepted query
    of a negative / outside scan is wrong)."""
    out: dict[str, dict[str, int]] = {}
    for r in document["rows"]:
        t = out.setdefault(r["method"], dict.fromkeys(("pairs_right", "pairs_wrong", "reloc_right", "reloc_wrong"), 0))
        t["pairs_right"] += right_pair(r)
        t["pairs_wrong"] += confident_wrong(r)
    for r in document.get("relocalization", []):
        if "skipped" in r:
            continue
        t = out.setdefault(r["method"], dict.fromkeys(("pairs_right", "pairs_wrong", "reloc_right", "reloc_wrong"), 0))
        t["reloc_right"] += r["accepted"] and r["right"]
        t["reloc_wrong"] += r["accepted"] and not r["right"]
    return out


def ships(document: dict, method: str, peer: str = "fpfh") -> bool:
    """Whether `method` beats `peer` on this evaluation: no more wrong accepted poses in total, at
    least as many right results on the pairs and on the relocalization queries, more on one.
    False where the relocalization part did not run: half an evaluation ships nothing."""
    if not any("skipped" not in r for r in document.get("relocalization", [])):
        return False
    t = tallies(document)
    mine, theirs = t[method], t[peer]
    if mine["pairs_wrong"] + mine["reloc_wrong"] > theirs["pairs_wrong"] + theirs["reloc_wrong"]:
        return False
    ahead = [mine[k] - theirs[k] for k in ("pairs_right", "reloc_right")]
    return min(ahead) >= 0 and max(ahead) > 0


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
    from cvsd_model.eval.metrics import finite_median

    all_rows = document["rows"]
    methods = list(dict.fromkeys(r["method"] for r in all_rows))
    lines = [f"Command: `{document['command']}` ({document['offsets']} offsets per pair, seed {document['seed']}; "
             f"recipe {document.get('recipe', 'paper')}; "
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
        wrong = sum(map(confident_wrong, mine))
        lines.append(f"| {kind} | {method} | {len(mine)} | " + " | ".join(f"{100 * x:.1f} %" for x in rates) +
                     f" | {finite_median([e[0] for e in errors]):.2f} | {finite_median([e[1] for e in errors]):.2f} | {wrong} | "
                     f"{document['describe_s'][method]:.2f} |")
    lines += ["", "Per pair (successes at 2 m / 5 deg over all cases of the pair; wrong = beyond 2 m / 5 deg):", "",
              "| pair | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for pair in dict.fromkeys(r["pair"] for r in all_rows):
        cells = []
        for method in methods:
            mine = [r for r in all_rows if r["pair"] == pair and r["method"] == method]
            cells.append(f"{sum(right_pair(r, 2.0, 5.0) for r in mine)} / {len(mine)}")
        lines.append(f"| {pair} | " + " | ".join(cells) + " |")
    reloc = [r for r in document.get("relocalization", []) if "skipped" not in r]
    if reloc:
        lines += ["", "Relocalization (register_node's relocalizer, no prior, real report-split sequences; "
                  "accepted right / queries; wrong = accepted beyond 1 m / 2 deg, or accepted at all for "
                  "negative / outside scans):", "",
                  "| sequence | method | positive | edge | negative + outside accepted | wrong accepted "
                  "| median / max s |", "|---|---|---|---|---|---|---|"]
        for name in dict.fromkeys(r["set"] for r in reloc):
            for method in methods:
                mine = [r for r in reloc if r["set"] == name and r["method"] == method]
                if not mine:
                    continue
                cell = lambda label: (f"{sum(r['accepted'] and r['right'] for r in mine if r['label'] == label)} / "  # noqa: E731
                                      f"{sum(r['label'] == label for r in mine)}")
                away = [r for r in mine if r["label"] in ("negative", "outside")]
                times = [r["seconds"] for r in mine]
                lines.append(f"| {name} | {method} | {cell('positive')} | {cell('edge')} | "
                             f"{sum(r['accepted'] for r in away)} / {len(away)} | "
                             f"{sum(r['accepted'] and not r['right'] for r in mine)} | "
                             f"{statistics.median(times):.2f} / {max(times):.2f} |")
        # fpfh's reference checks chose every method's queries: its count is the one that says why
        skipped = [f"{r['skipped']['sequence']}: {r['skipped']['why']}"
                   for r in document["relocalization"] if "skipped" in r and r["method"] == "fpfh"]
        if skipped:
            lines += ["", "Left out (by fpfh's reference checks, for every method): " + "; ".join(skipped) + "."]
    t = tallies(document)
    lines += ["", "Verdict (a checkpoint ships only if it beats fpfh on both parts, `ships()`):", ""]
    for method in methods:
        if method == "fpfh":
            continue
        mine, theirs = t[method], t["fpfh"]
        relocalized = (f"relocalization accepted right {mine['reloc_right']} (fpfh {theirs['reloc_right']})"
                       if reloc else "relocalization not evaluated")
        verdict = "ships" if ships(document, method) else ("does not ship" if reloc else "no verdict (pairs only)")
        lines.append(f"- {method}: pairs right {mine['pairs_right']} (fpfh {theirs['pairs_right']}), {relocalized}, "
                     f"wrong {mine['pairs_wrong'] + mine['reloc_wrong']} "
                     f"(fpfh {theirs['pairs_wrong'] + theirs['reloc_wrong']}): **{verdict}**")
    for method, info in document["checkpoints"].items():
        lines.append("")
        lines.append(f"{method}: {info['path']}, {info['steps']} steps, {info['parameters']:,} parameters, "
                     f"{info['size_mib']:.1f} MiB; {info['notes']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
