#!/usr/bin/env python3
"""Prior maps at campus scale (issue 21): how soon the node can answer, how long describing
takes, how big the cache is, peak memory, and place-search answers before and after the
descriptors exist.

The map is the --large-map town of bench/node.py (a simulated town mapped by a 32-beam drive
every 20 m, 0.5 m voxels), the relocalizer is register_node's defaults (config/register_node.yaml:
product recipe, BEV place search, min_confidence 0.9, the node's map layout), the queries are
live scans of a VLP-16, an HDL-32, an OS1-128 and a solid-state sensor at street poses the drive
never visited, at any heading. One process, in this order:

1. first start, empty cache: load_map(background=True) returns when the map can answer
   (points, BEV index, fine-stage target); the queries are answered then, before any descriptor
   exists; the workers describe the map (tiles, once) and write the cache entry;
2. the same queries with the descriptors in place;
3. a second start reads the entry (ready and described).
Peak memory is the process's maximum resident set (data included: an upper bound of the node's).

    .venv/bin/python bench/map_prepare.py --size-m 1000
    .venv/bin/python bench/map_prepare.py --size-m 2000 --queries 8
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from cvsd_model.eval.report import CPU_FLAGS_CHECKED, run_record, write_markdown_section  # noqa: E402

SECTION = "map-prepare"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def answer(reloc, queries, poses) -> list[dict]:
    """Each query through the node's relocalizer (bench/relocalization.py's run_query)."""
    from relocalization import run_query

    rows = []
    for points, T in zip(queries, poses):
        row = run_query(reloc, points, T, np.eye(4))
        rows.append({key: row[key] for key in ("accepted", "right", "seconds", "points", "rte", "rre", "reasons")})
    return rows


def summary(rows: list[dict]) -> dict:
    seconds = [r["seconds"] for r in rows]
    return {"queries": len(rows), "accepted_right": sum(r["accepted"] and r["right"] for r in rows),
            "accepted_wrong": sum(r["accepted"] and not r["right"] for r in rows),
            "seconds_median": float(np.median(seconds)) if seconds else None,
            "seconds_max": float(np.max(seconds)) if seconds else None}


def run(args) -> dict:
    import torch
    from relocalization import node_relocalizer


    torch.set_num_threads(args.threads)
    import node   # bench/node.py: the --large-map town and its live queries
    data_args = argparse.Namespace(size_m=args.size_m, town_seed=args.town_seed, queries=args.queries,
                                   query_kind="scan", query_sensors="vlp16,hdl32e,os1_128,solid_state",
                                   tracks=1, track_steps=1, cache_dir=args.cache_dir)
    t0 = time.perf_counter()
    data = node.large_map_data(data_args)
    map_points = data["map_points"]
    queries = node._split(data["query_points"], data["query_sizes"])
    poses = data["query_poses"]
    report: dict = {"size_m": args.size_m, "town_seed": args.town_seed, "map_points": int(len(map_points)),
                    "data_seconds": time.perf_counter() - t0, "threads": args.threads}
    print(f"map: {len(map_points)} points, {len(queries)} live queries", flush=True)
    cache_dir = Path(tempfile.mkdtemp(prefix="cvsd-map-prepare-"))
    try:
        reloc = node_relocalizer(cache_dir)
        t0 = time.perf_counter()
        prepared = reloc.load_map(map_points, "town", background=True)
        report["ready_seconds"] = time.perf_counter() - t0
        report["submaps"] = len(prepared.submaps)
        report["map_points_after_voxel"] = prepared.num_points
        print(f"ready to answer in {report['ready_seconds']:.1f} s ({len(prepared.submaps)} submaps); "
              f"answering before the descriptors exist ...", flush=True)
        t1 = time.perf_counter()
        report["before_descriptors"] = summary(answer(reloc, queries, poses))
        answered = time.perf_counter() - t1
        reloc.start()
        try:
            assert reloc.wait_idle(3600), "describing did not finish within an hour"
            report["described_seconds"] = time.perf_counter() - t0
            described_at = time.perf_counter()
            report["after_descriptors"] = summary(answer(reloc, queries, poses))
            after_seconds = time.perf_counter() - described_at
        finally:
            reloc.stop()
        report["describing_seconds_alone"] = report["described_seconds"] - report["ready_seconds"] - answered
        stats = reloc.stats()
        report["map_descriptors"] = stats.map_descriptors
        report["description_points"] = len(prepared.description) if prepared.description is not None else None
        entry = next(p for p in cache_dir.iterdir() if p.is_dir() and not p.name.startswith(".tmp-"))
        report["cache_entry_mb"] = sum(f.stat().st_size for f in entry.iterdir()) / 1e6
        report["cache_mb_per_km2"] = report["cache_entry_mb"] / (args.size_m / 1000.0) ** 2
        print(f"described in {report['described_seconds']:.1f} s; cache entry {report['cache_entry_mb']:.0f} MB; "
              f"queries after: {after_seconds:.0f} s", flush=True)
        del reloc, prepared
        gc.collect()   # the first relocalizer's threads and callbacks hold reference cycles
        again = node_relocalizer(cache_dir)
        t0 = time.perf_counter()
        restored = again.load_map(map_points, "town")
        report["from_cache_seconds"] = time.perf_counter() - t0
        report["from_cache_hit"] = bool(again.last_map_from_cache and restored.described)
        report["peak_rss_mb"] = peak_rss_mb()
    finally:
        shutil.rmtree(cache_dir, ignore_errors=True)
    report["record"] = run_record(".venv/bin/python bench/map_prepare.py " + " ".join(sys.argv[1:]), REPO)
    return report


def markdown(runs: dict) -> str:
    first = next(iter(runs.values()))["record"]
    lines = ["What a first start of register_node's defaults costs on a simulated town of each size, and what "
             "the map cache saves. Commands: "
             + "; ".join(f"`{r['record']['command']}` at commit {r['record']['commit']}"
                         + (" (with uncommitted changes)" if r["record"].get("dirty") else "")
                         + f" ({r['record']['date']})" for r in runs.values())
             + f". {first['machine']}, CPU flags {', '.join(first['cpu_flags']) or 'none'} of {CPU_FLAGS_CHECKED}."
             " Queries: live scans of a VLP-16, an HDL-32, an OS1-128 and a solid-state sensor (cycled) at street"
             " poses the mapping drive never visited, any heading, no prior; right = within 1 m / 2 deg.",
             "",
             "| town | map points | submaps | ready to answer [s] | fully described [s] | from the cache [s] |"
             " cache entry [MB] (per km^2) | peak RSS [MiB] | before descriptors: accepted right / wrong of queries,"
             " median / max [s] | after: same |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in runs.values():
        b, a = r["before_descriptors"], r["after_descriptors"]
        lines.append(
            f"| {r['size_m'] / 1000:g} km x {r['size_m'] / 1000:g} km (seed {r['town_seed']}) | {r['map_points']:,}"
            f" | {r['submaps']} | {r['ready_seconds']:.1f} | {r['described_seconds']:.0f} |"
            f" {r['from_cache_seconds']:.1f} | {r['cache_entry_mb']:.0f} ({r['cache_mb_per_km2']:.0f}) |"
            f" {r['peak_rss_mb']:.0f} | {b['accepted_right']} / {b['accepted_wrong']} of {b['queries']},"
            f" {b['seconds_median']:.2f} / {b['seconds_max']:.2f} | {a['accepted_right']} / {a['accepted_wrong']}"
            f" of {a['queries']}, {a['seconds_median']:.2f} / {a['seconds_max']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size-m", type=float, default=1000.0)
    parser.add_argument("--town-seed", type=int, default=3)
    parser.add_argument("--queries", type=int, default=12)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path.home() / ".cache" / "cvsd_ros",
                        help="where the simulated town's arrays are kept between runs")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "map_prepare.json")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--render", action="store_true", help="only write the section again from --json")
    args = parser.parse_args(argv)
    if args.render:
        write_markdown_section(REPO / "docs" / "benchmarks.md", SECTION, "Prior maps at campus scale (issue 21)",
                               markdown(json.loads(args.json.read_text())))
        return 0
    report = run(args)
    print(json.dumps({k: v for k, v in report.items() if k != "record"}, indent=1))
    if args.no_write:
        return 0
    runs = json.loads(args.json.read_text()) if args.json.is_file() else {}
    runs[f"{args.size_m:g}"] = report
    runs = dict(sorted(runs.items(), key=lambda kv: float(kv[0])))
    args.json.write_text(json.dumps(runs, indent=1) + "\n")
    write_markdown_section(REPO / "docs" / "benchmarks.md", SECTION, "Prior maps at campus scale (issue 21)",
                           markdown(runs))
    print(f"wrote {args.json} and docs/benchmarks.md ({SECTION})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
