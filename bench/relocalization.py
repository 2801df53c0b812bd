#!/usr/bin/env python3
"""Relocalization with live scans: the node's relocalizer, no prior, any heading, on simulated
towns and real sequences; calibration of the pose verification's confidence.

Every query is a live scan, never a crop of the map:
- simulated: a 300 m town (cvsd_model.sim.scenarios.TownScenario) mapped by a 64-beam drive
  every 10 m over its western two thirds; queries ray-cast from a VLP-16, an HDL-32, an
  OS1-128 and a 70 deg solid-state sensor at street poses the drive never visited (>= 3 m
  from every drive pose), at a uniformly random heading, anywhere in the town (so some are at
  the map's edge or outside it); plus scans of another town (outside the map by construction).
- real: keyframe sequences (cvsd_model.datasets.keyframes): a map from some keyframes, queries
  from the others; each labelled positive / edge / negative by its overlap with the map at its
  reference pose; plus scans of sequences recorded elsewhere (negatives). A query whose
  reference disagrees with the map (the fine stage from the reference moves it more than
  0.25 m or 1 deg) is left out and counted: such a reference cannot say whether a pose is
  right. Real queries get the roll and pitch of their reference plus 0.5 deg noise (what an
  IMU gives; base_frame is level): never their position or heading.

Splits (settings and the confidence weights are chosen on "calibration", reported on "report";
no scan is in both):
  calibration: town seed 7 (+ town 107 as outside scans); HKU_1, HKU_2 (Livox Avia), KAIST03 (Ouster)
  report:      town seed 11 (+ town 111); livox_avia_handheld (../shared/data), HKU_MB (Avia),
               Riverside02 (Ouster OS1-64, MulRan)
The HKU / KAIST / Riverside keyframes are public (github.com/daxuanzi515/Fast-LIO2_SC-SLAM,
`output/` and `ros_ws/src/aloam_velodyne/utils/sample_data/`, FAST-LIO2 + SC-PGO poses, no
licence file: benchmark use only, nothing is copied into this repository); give their folders
with --sequences DIR (DIR/<name>/Scans, DIR/<name>/optimized_poses.txt), see docs/benchmarks.md.

    .venv/bin/python bench/relocalization.py --split calibration --calibrate --sequences /work/data/fastlio_sc
    .venv/bin/python bench/relocalization.py --split report --sequences /work/data/fastlio_sc
    .venv/bin/python bench/relocalization.py --from-json bench/results/relocalization_report.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cvsd_model.eval.report import CPU_FLAGS_CHECKED, run_record, write_markdown_section  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
SIM_KINDS = ("vlp16", "hdl32e", "os1_128", "solid_state")
SIM = {"calibration": (7, 107), "report": (11, 111)}
#: name -> (folder under --sequences, or an absolute path; relocalization_cases keywords)
SEQUENCES = {
    "HKU_1": ("HKU_1_bag", {"split": "time", "map_share": 0.6}),
    "HKU_2": ("HKU_2_bag", {"split": "time", "map_share": 0.6}),
    "KAIST03": ("KAIST03", {"split": "interleave", "stride": 2}),
    "livox_avia_handheld": (str(SHARED / "livox_avia_handheld"), {"split": "interleave", "stride": 3}),
    "HKU_MB": ("HKU_MB_2020-09-20-13-34-51_bag", {"split": "time", "map_share": 0.6}),
    "Riverside02": ("new_Riverside02_bag_331", {"split": "interleave", "stride": 3}),
}
REAL = {"calibration": ("HKU_1", "HKU_2", "KAIST03"), "report": ("livox_avia_handheld", "HKU_MB", "Riverside02")}
#: negatives for a map: scans of sequences recorded elsewhere (same split)
ELSEWHERE = {"HKU_1": "KAIST03", "HKU_2": "KAIST03", "KAIST03": "HKU_2",
             "livox_avia_handheld": "Riverside02", "HKU_MB": "Riverside02", "Riverside02": "HKU_MB"}
RIGHT = (1.0, 2.0)            # [m], [deg]: a pose within this is right
REFERENCE_CHECK = (0.25, 1.0)  # the fine stage from a usable reference moves it less than this


# ----------------------------------------------------------------------------- the relocalizer


def node_relocalizer(cache_dir: Path | None, describe: str = "auto", recipe_overrides: dict | None = None):
    """The relocalizer with register_node's defaults (config/register_node.yaml, the product recipe);
    describe "per_submap" describes maps submap by submap (as before issue 21) to compare;
    recipe_overrides: flat recipe keys on top (bench/gpu.py: backend cvsd)."""
    from dataclasses import replace

    import yaml

    from cvsd_model.config import load_config
    from cvsd_model.registration import Registrator
    from cvsd_ros.bev_search import BevSettings
    from cvsd_ros.map_cache import MapCache
    from cvsd_ros.node_params import node_recipe_and_map_settings
    from cvsd_ros.relocalizer import CovarianceFloor, Relocalizer
    from cvsd_ros.tracking import SearchSettings

    node = yaml.safe_load((REPO / "config" / "register_node.yaml").read_text())["register_node"]["ros__parameters"]
    recipe, settings = node_recipe_and_map_settings()   # the node's recipe and map layout, as it reads them
    registrator = Registrator(load_config(**{**recipe, **(recipe_overrides or {})}))
    settings = replace(settings, describe=describe)
    cache = MapCache(cache_dir) if cache_dir else None
    floor = CovarianceFloor(node["covariance_floor_position"], math.radians(node["covariance_floor_rotation_deg"]))
    return Relocalizer(registrator, settings, min_confidence=node["min_confidence"], screen_keep=node["screen_keep"],
                       search=SearchSettings(), covariance_floor=floor, map_cache=cache,
                       place_search=BevSettings() if node["place_search"] == "bev" else None)


def run_query(reloc, points: np.ndarray, T_true: np.ndarray | None, T_base_sensor: np.ndarray) -> dict:
    """One global relocalization (no prior): the outcome and every candidate's evidence."""
    from cvsd_model.eval.metrics import registration_errors
    from cvsd_model.verify import features
    from cvsd_ros.relocalizer import QueryJob

    reloc.set_hint(None)
    t0 = time.perf_counter()
    loc = reloc.localize(QueryJob(points=np.asarray(points, dtype=np.float32), T_base_sensor=T_base_sensor))
    seconds = time.perf_counter() - t0
    T_true_base = None if T_true is None else T_true @ np.linalg.inv(T_base_sensor)
    row = {"accepted": bool(loc.accepted), "confidence": float(loc.confidence), "seconds": seconds,
           "timings": {k: round(v, 4) for k, v in loc.timings.items()}, "points": int(len(points)),
           "reasons": list(loc.reasons), "ambiguity": float(loc.candidates[0].ambiguity),
           "origin": loc.candidates[0].origin}
    if T_true_base is not None:
        rte, rre = registration_errors(loc.T_map_base, T_true_base)
        row.update(rte=rte, rre=rre, right=bool(rte <= RIGHT[0] and rre <= RIGHT[1]))
    row["candidates"] = []
    for c in loc.candidates:
        if c.verification is None:
            continue
        entry = {"features": [round(float(v), 4) for v in features(c.verification.evidence)], "refined": c.refined,
                 "p": round(float(c.verification.confidence), 5)}
        if T_true_base is not None:
            rte, rre = registration_errors(c.T_map_base, T_true_base)
            entry["right"] = bool(rte <= RIGHT[0] and rre <= RIGHT[1])
        else:
            entry["right"] = False
        row["candidates"].append(entry)
    return row


def describe_comparison_markdown(per_submap: dict, once: dict, paths: list[str]) -> str:
    """The same split's queries with maps described per submap and once: per set, what was
    accepted and right, wrong acceptances, how many verdicts changed, and the times."""
    a_rows, b_rows = per_submap["rows"], once["rows"]
    if len(a_rows) != len(b_rows) or any((a["set"], a["kind"], a["label"]) != (b["set"], b["kind"], b["label"])
                                         for a, b in zip(a_rows, b_rows)):
        raise ValueError("the two runs did not answer the same queries in the same order")
    lines = [f"The {once['split']} split's queries through register_node's defaults twice, with maps described "
             f"submap by submap (`{per_submap['record']['command']}` at commit {per_submap['record']['commit']}"
             f"{' (with uncommitted changes)' if per_submap['record'].get('dirty') else ''}) and described once, "
             f"tile by tile (`{once['record']['command']}` at commit {once['record']['commit']}"
             f"{' (with uncommitted changes)' if once['record'].get('dirty') else ''}), "
             f"{once['record']['date']}; {once['record']['machine']}, CPU flags "
             f"{', '.join(once['record']['cpu_flags']) or 'none'} of {CPU_FLAGS_CHECKED}. Rows: {', '.join(paths)}. "
             "A verdict changed when a query was accepted in one run and not in the other, or accepted right in one "
             "and wrong in the other.",
             "",
             "| set | sensor | queries | accepted right: per submap / once | accepted wrong: per submap / once |"
             " verdicts changed | time median per submap / once [s] |",
             "|---|---|---:|---:|---:|---:|---:|"]
    groups: dict = {}
    for a, b in zip(a_rows, b_rows):
        groups.setdefault((a["set"], a["kind"]), []).append((a, b))
    for (name, kind), pairs in groups.items():
        def right(r):
            return r["accepted"] and r.get("right", False)

        def wrong(r):
            return r["accepted"] and not r.get("right", False)

        changed = sum((a["accepted"], right(a)) != (b["accepted"], right(b)) for a, b in pairs)
        lines.append(f"| {name} | {kind} | {len(pairs)} | {sum(right(a) for a, _ in pairs)} / "
                     f"{sum(right(b) for _, b in pairs)} | {sum(wrong(a) for a, _ in pairs)} / "
                     f"{sum(wrong(b) for _, b in pairs)} | {changed} | "
                     f"{np.median([a['seconds'] for a, _ in pairs]):.2f} / {np.median([b['seconds'] for _, b in pairs]):.2f} |")
    total_changed = sum((a["accepted"], a["accepted"] and a.get("right", False))
                        != (b["accepted"], b["accepted"] and b.get("right", False)) for a, b in zip(a_rows, b_rows))
    lines += ["", f"Verdicts changed: {total_changed} of {len(a_rows)} queries."]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the cases


def sim_rows(reloc, split: str, per_kind: int, outside: int, cache_dir: Path, progress) -> list[dict]:

    seed, other_seed = SIM[split]
    town = _cached_town(seed, cache_dir)
    t0 = time.perf_counter()
    reloc.load_map(town.map_points, f"town{seed}")
    prepare = time.perf_counter() - t0
    rows = []
    for kind in SIM_KINDS:
        for k, q in enumerate(town.live_queries(kind, per_kind, seed=seed * 100 + SIM_KINDS.index(kind))):
            row = run_query(reloc, q.points, q.T_map_sensor, np.eye(4))
            rows.append({"set": f"sim town {seed}", "kind": kind, "label": q.label, "overlap": q.overlap, **row})
            progress(rows[-1])
        for points in _outside_scans(other_seed, kind, outside):
            row = run_query(reloc, points, None, np.eye(4))
            rows.append({"set": f"sim town {seed}", "kind": kind, "label": "outside", "overlap": 0.0, **row})
            progress(rows[-1])
    for r in rows:
        r["map_prepare_seconds"] = prepare
    return rows


def _outside_scans(seed: int, kind: str, count: int) -> list[np.ndarray]:
    """Live scans of `kind` in another town (seed): outside the map by construction."""
    from cvsd_model.datasets.pair_sources import make_sim_sensor
    from cvsd_model.sim import make_urban_scene, simulate_scan
    from cvsd_model.sim.scenarios import unvisited_poses

    scene = make_urban_scene(seed=seed, size_m=300.0)
    poses = unvisited_poses(scene, np.zeros((0, 4, 4)), count, seed=seed + SIM_KINDS.index(kind))
    return [simulate_scan(scene, make_sim_sensor(kind), T, seed=k) for k, T in enumerate(poses)]


def _cached_town(seed: int, cache_dir: Path, mapped_fraction: float = 2 / 3):
    """TownScenario.build(seed, 300 m, 64-beam drive every 10 m), its map cached as .npz."""
    from cvsd_model.sim import make_urban_scene
    from cvsd_model.sim.scenarios import TownScenario

    path = cache_dir / "bench" / f"reloc_town{seed}_300m_hdl64e_{mapped_fraction:.3f}.npz"
    if path.is_file():
        data = np.load(path)
        scene = make_urban_scene(seed=seed, size_m=300.0)
        return TownScenario(scene, data["map_points"], data["drive"], "hdl64e", tuple(data["mapped_x"]))
    print(f"building town {seed} (300 m, 64-beam drive every 10 m over {mapped_fraction:.0%} of it) ...", flush=True)
    town = TownScenario.build(seed, 300.0, mapped_fraction=mapped_fraction)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, map_points=town.map_points, drive=town.drive, mapped_x=np.array(town.mapped_x))
    return town


def real_rows(reloc, split: str, sequences: Path | None, max_queries: int, outside: int, progress,
              usable: set | None = None) -> tuple[list, list]:
    """(rows, skipped sequences with the reason). `usable`: the (sequence, query) pairs to run
    without the reference check (those another relocalizer's run kept), so that relocalizers
    whose fine stages differ answer the same queries."""
    from cvsd_model.datasets.keyframes import level_base, relocalization_cases
    from cvsd_model.eval.metrics import registration_errors
    from cvsd_model.fine import fine_align

    rows, skipped = [], []
    for name in REAL[split]:
        seq = _sequence(name, sequences)
        if isinstance(seq, str):
            skipped.append({"sequence": name, "why": seq})
            continue
        folder, kwargs = SEQUENCES[name]
        map_points, cases, frames = relocalization_cases(seq, **kwargs)
        t0 = time.perf_counter()
        reloc.load_map(map_points, name)
        prepare = time.perf_counter() - t0
        rng = np.random.default_rng(len(name))
        by_label = {}
        for c in cases:
            by_label.setdefault(c.label, []).append(c)
        chosen = []
        for label, group in sorted(by_label.items()):
            step = max(1, math.ceil(len(group) / max_queries))
            chosen += group[::step]
        cfg = reloc.registrator.config.fine
        unusable = 0
        for case in chosen:
            points = seq.points(case.query)
            if usable is not None:
                if (name, case.query) not in usable:
                    unusable += 1
                    continue
                dt = math.nan
            else:
                source = reloc.registrator.fine_source(points).numpy().astype(np.float64)
                moved = fine_align(source, reloc._target, case.T_map_sensor, cfg)
                dt, dr = registration_errors(moved.transform, case.T_map_sensor)
                if case.label != "negative" and (dt > REFERENCE_CHECK[0] or dr > REFERENCE_CHECK[1]):
                    unusable += 1
                    continue
            T_base_sensor = level_base(case.T_map_sensor, rng)
            T_true = case.T_map_sensor if case.label != "negative" else None
            row = run_query(reloc, points, T_true, T_base_sensor)
            rows.append({"set": name, "kind": _sensor_kind(name), "label": case.label, "overlap": case.overlap,
                         "query": case.query, "reference_moved_m": dt, "map_prepare_seconds": prepare,
                         "map_keyframes": int(len(frames)), **row})
            progress(rows[-1])
        other = _sequence(ELSEWHERE[name], sequences)
        if not isinstance(other, str):
            for k in np.linspace(0, len(other) - 1, outside).astype(int):
                T_base_sensor = level_base(other.poses[k], rng)
                row = run_query(reloc, other.points(int(k)), None, T_base_sensor)
                rows.append({"set": name, "kind": _sensor_kind(name), "label": "outside", "overlap": 0.0,
                             "query": f"{ELSEWHERE[name]}:{k}", "map_prepare_seconds": prepare, **row})
                progress(rows[-1])
        skipped.append({"sequence": name, "why": f"{unusable} queries left out: reference disagrees with the map"})
    return rows, skipped


def _sequence(name: str, sequences: Path | None):
    from cvsd_model.datasets.keyframes import KeyframeSequence

    folder = SEQUENCES[name][0]
    root = Path(folder) if os.path.isabs(folder) else (sequences / folder if sequences else None)
    if root is None:
        return "not given (--sequences)"
    if not root.is_dir():
        return f"{root} not found"
    return KeyframeSequence.load(root)


def _sensor_kind(name: str) -> str:
    return "ouster" if name in ("KAIST03", "Riverside02") else "livox_avia"


# ----------------------------------------------------------------------------- place search settings


#: BEV settings compared by --bev-ranks (each replaces BevSettings() defaults).
BEV_VARIANTS = {
    "before issue 19 (40 m radius, 6 deg, no free term, min_span 1, 30 m apart)":
        dict(radius=40.0, narrow_yaw_step_deg=6.0, free_weight=0.0, min_span=1.0, narrow_peak_separation=30.0,
             headings_per_place=1),
    "80 m radius": dict(narrow_yaw_step_deg=6.0, free_weight=0.0, min_span=1.0, narrow_peak_separation=30.0),
    "+ free term 0.5": dict(narrow_yaw_step_deg=6.0, min_span=1.0, narrow_peak_separation=30.0),
    "+ narrow scans every 3 deg": dict(min_span=1.0, narrow_peak_separation=30.0),
    "+ min_span 0.5, narrow places 10 m apart (the defaults)": dict(),
    "free term 1.0": dict(free_weight=1.0),
}


def bev_ranks(cache_dir: Path, per_kind: int) -> list[dict]:
    """Where the BEV search ranks the right (place, heading) (within 4 m and 10 deg) for live
    queries of each kind on the calibration town, for each of BEV_VARIANTS."""
    from cvsd_ros.bev_search import BevIndex, BevSettings

    town = _cached_town(SIM["calibration"][0], cache_dir)
    queries = {kind: [q for q in town.live_queries(kind, per_kind, seed=SIM["calibration"][0] * 100 + 3)
                      if q.label != "negative"] for kind in SIM_KINDS}
    out = []
    for name, changes in BEV_VARIANTS.items():
        index = BevIndex(town.map_points, BevSettings(**changes))
        for kind, group in queries.items():
            ranks = []
            for q in group:
                T = q.T_map_sensor
                heading = math.atan2(T[1, 0], T[0, 0])
                ranks.append(next((k + 1 for k, p in enumerate(index.locate(q.points))
                                   if math.hypot(p.x - T[0, 3], p.y - T[1, 3]) < 4.0
                                   and abs(math.remainder(p.yaw - heading, 2 * math.pi)) < math.radians(10.0)), 0))
            r = np.array(ranks)
            out.append({"variant": name, "kind": kind, "queries": len(r), "first": int((r == 1).sum()),
                        "found": int((r > 0).sum())})
            print(out[-1], flush=True)
    return out


def bev_markdown(rows: list[dict], record: dict) -> str:
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    lines = [f"Command: `{record['command']}` at commit {record['commit']}{' (with uncommitted changes)' if record.get('dirty') else ''},"
             f" {record['date']}. The calibration town (seed 7), live queries that see the map (overlap >= 0.1); a"
             " query counts as found when one of the 16 (place, heading) pairs is within 4 m and 10 deg of its pose"
             " (first / found of queries).", "",
             "| BEV settings | " + " | ".join(kinds) + " |", "|---|" + "---:|" * len(kinds)]
    for variant in dict.fromkeys(r["variant"] for r in rows):
        cells = [next(f"{r['first']} / {r['found']} of {r['queries']}" for r in rows
                      if r["variant"] == variant and r["kind"] == k) for k in kinds]
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- calibration


def calibrate(rows: list[dict], threshold: float, degenerate_constraint: float) -> dict:
    from cvsd_model.eval.calibration import fit_weights, shift_for_precision
    from cvsd_model.verify import FEATURES, determined

    X = np.array([c["features"] for r in rows for c in r["candidates"]])
    y = np.array([c["right"] for r in rows for c in r["candidates"]])
    # (the saturated log_constraint feature still holds the constraint where the factor acts)
    factor = np.array([determined(math.expm1(x[FEATURES.index("log_constraint")]), degenerate_constraint) for x in X])
    fitted = fit_weights(X, y)
    shifted = shift_for_precision(fitted, X, y, threshold=threshold, factor=factor)
    return {"weights": shifted.as_config(), "fitted_bias": fitted.bias, "bias_shift": shifted.bias_shift,
            "candidates": int(len(y)), "right": int(y.sum()), "log_loss": fitted.log_loss}


# ----------------------------------------------------------------------------- report


def summary(rows: list[dict]) -> list[dict]:
    out = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["set"], r["kind"]), []).append(r)
    for (name, kind), group in groups.items():
        entry = {"set": name, "kind": kind, "queries": len(group)}
        for label in ("positive", "edge", "negative", "outside"):
            g = [r for r in group if r["label"] == label]
            entry[label] = {"count": len(g), "accepted_right": sum(r["accepted"] and r.get("right", False) for r in g),
                            "accepted_wrong": sum(r["accepted"] and not r.get("right", False) for r in g),
                            "right_rejected": sum((not r["accepted"]) and r.get("right", False) for r in g)}
        times = [r["seconds"] for r in group]
        entry["seconds_median"], entry["seconds_max"] = float(np.median(times)), float(np.max(times))
        out.append(entry)
    return out


def targets(rows: list[dict]) -> list[tuple[str, str, bool]]:
    """(target, measured, met) of issue 19 over these rows."""
    def share(group):
        hits = sum(r["accepted"] and r.get("right", False) for r in group)
        return hits, len(group), (hits / len(group) if group else float("nan"))

    out = []
    for kind in SIM_KINDS:
        hits, n, frac = share([r for r in rows if r["set"].startswith("sim") and r["kind"] == kind
                               and r["label"] == "positive"])
        if n:
            out.append((f"simulated {kind}: accepted within 1 m / 2 deg >= 90 %", f"{hits} / {n} = {frac:.0%}", frac >= 0.9))
    real = [r for r in rows if not r["set"].startswith("sim") and r["label"] == "positive"]
    if real:
        hits, n, frac = share(real)
        out.append(("real revisits placed >= 90 %", f"{hits} / {n} = {frac:.0%}", frac >= 0.9))
    narrow = [r for r in rows if r["kind"] in ("solid_state", "livox_avia") and r["label"] == "positive"]
    if narrow:
        hits, n, frac = share(narrow)
        out.append(("narrow field of view (solid-state, real and simulated) >= 80 %", f"{hits} / {n} = {frac:.0%}",
                    frac >= 0.8))
    wrong = sum(r["accepted"] and not r.get("right", False) for r in rows)
    out.append(("no wrong pose accepted (positives, edges, negatives, outside)", f"{wrong} of {len(rows)} queries",
                wrong == 0))
    times = np.array([r["seconds"] for r in rows])
    medians = {k: float(np.median([r["seconds"] for r in rows if r["kind"] == k])) for k in {r["kind"] for r in rows}}
    out.append(("every query <= 3 s, median <= 1 s per sensor kind (no prior, 2 cores)",
                f"max {times.max():.2f} s; medians " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(medians.items())),
                bool(times.max() <= 3.0 and max(medians.values()) <= 1.0)))
    return out


def markdown(report: dict) -> str:
    rows = report["rows"]
    lines = [f"Command: `{report['record']['command']}` at commit {report['record']['commit']}"
             f"{' (with uncommitted changes)' if report['record'].get('dirty') else ''}, {report['record']['date']};"
             f" {report['record']['machine']}, CPU flags {', '.join(report['record']['cpu_flags']) or 'none'} of"
             f" {CPU_FLAGS_CHECKED}, load average {report['record']['load_average']:.1f} at start.",
             f"Split: **{report['split']}**. Relocalizer with register_node's defaults (product recipe"
             " config/relocalization.yaml with its pose verification, BEV place search, min_confidence"
             f" {report['min_confidence']}), no prior, any heading. A pose is right within {RIGHT[0]:g} m /"
             f" {RIGHT[1]:g} deg; 'outside' are scans recorded elsewhere (no right pose exists).", "",
             "| set | sensor | positive: accepted right | edge: accepted right / wrong | negative + outside: accepted (wrong) | right but rejected | time median / max [s] |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for e in summary(rows):
        p, edge, n, o = e["positive"], e["edge"], e["negative"], e["outside"]
        rejected = p["right_rejected"] + edge["right_rejected"]
        lines.append(f"| {e['set']} | {e['kind']} | {p['accepted_right']} / {p['count']} |"
                     f" {edge['accepted_right']} / {edge['accepted_wrong']} of {edge['count']} |"
                     f" {n['accepted_right'] + n['accepted_wrong'] + o['accepted_wrong']} of {n['count'] + o['count']} |"
                     f" {rejected} | {e['seconds_median']:.2f} / {e['seconds_max']:.2f} |")
    wrong = [r for r in rows if r["accepted"] and not r.get("right", False)]
    accepted = [r for r in rows if r["accepted"]]
    lines += ["", f"Accepted poses: {len(accepted)}, of them wrong (or outside the map): {len(wrong)}."]
    lines += ["", "Targets (issue 19), positives = queries whose scan the map holds (overlap >= 0.5):", ""]
    lines += [f"- {text}: {value} -> {'met' if ok else 'NOT met'}" for text, value, ok in targets(rows)]
    lines += ["", "Evidence of the candidate poses (every pose the search verified; p5 / median / p95):", "",
              "| feature | right poses | wrong poses |", "|---|---|---|"]
    from cvsd_model.verify import FEATURES

    cands = [c for r in rows for c in r["candidates"]]
    for k, name in enumerate(list(FEATURES) + ["p (verified P(right))"]):
        values = {flag: [c["features"][k] if k < len(FEATURES) else c["p"] for c in cands if c["right"] == flag]
                  for flag in (True, False)}
        cells = [" / ".join(f"{v:.2f}" for v in np.percentile(values[f], [5, 50, 95])) if values[f] else "-"
                 for f in (True, False)]
        lines.append(f"| {name} | {cells[0]} ({len(values[True])}) | {cells[1]} ({len(values[False])}) |")
    if report.get("skipped"):
        lines.append("Sequences: " + "; ".join(f"{s['sequence']}: {s['why']}" for s in report["skipped"]) + ".")
    if report.get("calibration"):
        c = report["calibration"]
        lines.append(f"Calibrated on {c['candidates']} candidate poses ({c['right']} right): weights {c['weights']}"
                     f" (bias lowered by {c['bias_shift']:.2f} for at most 1 wrong in 100 at {report['min_confidence']}).")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--split", choices=("calibration", "report"), default="report")
    parser.add_argument("--sequences", type=Path, help="folder holding the fetched keyframe sequences")
    parser.add_argument("--sim-per-kind", type=int, default=25, help="simulated queries per sensor kind")
    parser.add_argument("--outside", type=int, default=5, help="scans from elsewhere per sensor kind / sequence")
    parser.add_argument("--real-per-label", type=int, default=25, help="real queries per label and sequence")
    parser.add_argument("--no-sim", action="store_true")
    parser.add_argument("--no-real", action="store_true")
    parser.add_argument("--calibrate", action="store_true", help="fit the confidence weights on this split's poses")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path.home() / ".cache" / "cvsd_ros")
    parser.add_argument("--describe", choices=("auto", "per_submap"), default="auto",
                        help="how maps are described: auto (the node's: FPFH maps once, tile by tile) or "
                             "per_submap (as before issue 21), to compare the two")
    parser.add_argument("--json", type=Path, help="where the rows go (default bench/results/relocalization_SPLIT.json;"
                        " written even with --no-write when given)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--from-json", type=Path)
    parser.add_argument("--compare", type=Path, nargs=2, metavar=("PER_SUBMAP_JSON", "ONCE_JSON"),
                        help="compare two runs of one split query by query (per-submap describe, then "
                             "described once) and write the relocalization-describe section")
    parser.add_argument("--bev-ranks", action="store_true",
                        help="compare the BEV place-search settings (BEV_VARIANTS) on the calibration town")
    args = parser.parse_args(argv)
    if args.compare:
        runs = [json.loads(path.read_text()) for path in args.compare]
        text = describe_comparison_markdown(*runs, [str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)
                                                    for p in args.compare])
        print(text)
        if not args.no_write:
            write_markdown_section(args.out, "relocalization-describe",
                                   "Relocalization: maps described once against per submap (issue 21)", text)
        return 0
    if args.bev_ranks:
        import torch

        torch.set_num_threads(args.threads)
        record = run_record(".venv/bin/python bench/relocalization.py " + " ".join(sys.argv[1:] if argv is None else argv), REPO)
        text = bev_markdown(bev_ranks(args.cache_dir, args.sim_per_kind), record)
        print(text)
        if not args.no_write:
            write_markdown_section(args.out, "relocalization-bev", "Relocalization: place search settings", text)
        return 0
    if args.from_json:
        report = json.loads(args.from_json.read_text())
    else:
        import torch
        from tqdm import tqdm

        torch.set_num_threads(args.threads)
        record = run_record(".venv/bin/python bench/relocalization.py " + " ".join(sys.argv[1:] if argv is None else argv), REPO)
        reloc = node_relocalizer(args.cache_dir / "maps", args.describe)
        bar = tqdm(desc=f"relocalization ({args.split})", unit="query")

        def progress(row):
            bar.update(1)
            bar.set_postfix_str(f"{row['set']} {row['kind']} {row['label']} acc={row['accepted']} "
                                f"right={row.get('right', '-')} {row['seconds']:.1f}s")

        rows, skipped = [], []
        if not args.no_sim:
            rows += sim_rows(reloc, args.split, args.sim_per_kind, args.outside, args.cache_dir, progress)
        if not args.no_real:
            real, skipped = real_rows(reloc, args.split, args.sequences, args.real_per_label, args.outside, progress)
            rows += real
        bar.close()
        report = {"split": args.split, "record": record, "min_confidence": reloc.min_confidence,
                  "weights": dict(vars(reloc.registrator.config.verify.weights)), "rows": rows, "skipped": skipped}
        if args.calibrate:
            report["calibration"] = calibrate(rows, reloc.min_confidence,
                                              reloc.registrator.config.verify.degenerate_constraint)
            print("verify.weights for config/relocalization.yaml:", json.dumps(report["calibration"]["weights"]))
        path = args.json or REPO / "bench" / "results" / f"relocalization_{args.split}.json"
        if args.json or not args.no_write:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(report, separators=(",", ":")) + "\n")   # compact: ~3k candidate rows
    text = markdown(report)
    print(text)
    if not args.no_write:
        write_markdown_section(args.out, f"relocalization-{report['split']}",
                               f"Relocalization with live scans ({report['split']} split)", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
