"""Benchmark tables in the layout of the paper's: success rates at 0.5 m / 1 deg (strict),
1 m / 2 deg and 2 m / 5 deg, median RTE / RRE over all pairs (failures included, not
conditioned on success), per-sensor breakdowns and timings; as Markdown and as JSON.

Only positive pairs (a correct transform exists) enter these tables; negatives are for failure
detection (cvsd_model.eval.failure). A pair whose method raised or gave no pose is a failure
with infinite errors (cvsd_model.eval.metrics).

Layouts (``markdown_table(..., layout=...)``):

- ``single`` (KITTI, nuScenes, relocalization, user lists; the paper's KITTI / nuScenes
  tables): method | SR@2m/5deg | SR@1m/2deg | SR@0.5m/1deg | RTE | RRE, plus the pair count;
- ``sensors`` (HeLiPR; the paper's cross-sensor table): method | strict SR per query sensor |
  relaxed SR per query sensor | median RTE | RRE over all pairs.

``timing_table`` lists the median wall-clock seconds per pair and per stage.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvsd_model.eval.benchmark import THRESHOLD_NAMES, PairResult
from cvsd_model.eval.metrics import finite_median

__all__ = [
    "summarize",
    "summarize_runs",
    "markdown_table",
    "timing_table",
    "tables_json",
    "write_tables",
    "HELIPR_SENSOR_ORDER",
]

#: Column order of the HeLiPR table (the paper's), by sensor label.
HELIPR_SENSOR_ORDER = ("helipr/Ouster", "helipr/Velodyne", "helipr/Avia", "helipr/Aeva")
_SENSOR_TITLES = {"helipr/Ouster": "Ouster (same)", "helipr/Velodyne": "Velodyne 16-beam",
                  "helipr/Avia": "Avia (solid)", "helipr/Aeva": "Aeva (FMCW)"}


def _stats(results: Sequence[PairResult]) -> dict[str, Any]:
    rte = np.array([math.inf if r.rte_m is None else r.rte_m for r in results], dtype=float)
    rre = np.array([math.inf if r.rre_deg is None else r.rre_deg for r in results],
                   dtype=float)
    times = np.array([r.time_s for r in results], dtype=float)
    stages = sorted({k for r in results for k in r.timings})
    return {
        "pairs": len(results),
        "sr": {name: (float(np.mean([r.succeeded(name) for r in results])) if results
                      else math.nan) for name in THRESHOLD_NAMES},
        "median_rte_m": finite_median(rte),
        "median_rre_deg": finite_median(rre),
        "median_time_s": float(np.median(times)) if len(times) else math.nan,
        "mean_time_s": float(np.mean(times)) if len(times) else math.nan,
        "stage_median_s": {k: float(np.median([r.timings[k] for r in results
                                               if k in r.timings])) for k in stages},
        "errors": sum(1 for r in results if r.error),
        "no_pose": sum(1 for r in results if r.transform is None),
    }


def summarize(results: Sequence[PairResult], *, method: str = "", label: str = "",
              benchmark: str = "") -> dict[str, Any]:
    """Statistics of one method's positive pairs: over all, and per sensor (``sensor``)."""
    positives = [r for r in results if not r.negative]
    sensors: dict[str, list[PairResult]] = {}
    for r in positives:
        sensors.setdefault(r.sensor, []).append(r)
    return {"benchmark": benchmark, "method": method or (positives[0].method if positives
                                                         else ""),
            "label": label or method, "all": _stats(positives),
            "sensors": {s: _stats(rows) for s, rows in sorted(sensors.items())},
            "negatives": sum(1 for r in results if r.negative)}


def summarize_runs(runs: Sequence[tuple[dict[str, Any], Sequence[PairResult]]],
                   benchmark: str = "") -> list[dict[str, Any]]:
    """summarize() of several (run header, results) as read_results gives them."""
    return [summarize(rows, method=header.get("method", ""),
                      label=header.get("label", header.get("method", "")),
                      benchmark=benchmark or header.get("benchmark", ""))
            for header, rows in runs]


def _pct(value: float) -> str:
    return "-" if value is None or math.isnan(value) else f"{100 * value:.1f}"


def _num(value: float, digits: int = 3) -> str:
    if value is None or math.isnan(value):
        return "-"
    return "inf" if math.isinf(value) else f"{value:.{digits}f}"


def markdown_table(summaries: Sequence[dict[str, Any]], layout: str = "single",
                   sensors: Sequence[str] | None = None) -> str:
    """The Markdown table of `summaries` (summarize() dicts, one row each) in `layout`."""
    strict, relaxed, loose = THRESHOLD_NAMES
    lines = []
    if layout == "single":
        lines.append("| Method | pairs | SR@2m/5° | SR@1m/2° | SR@0.5m/1° | RTE (m) | RRE (°) |")
        lines.append("|---|---:|---:|---:|---:|---:|---:|")
        for s in summaries:
            a = s["all"]
            lines.append(f"| {s['label']} | {a['pairs']} | {_pct(a['sr'][loose])} | "
                         f"{_pct(a['sr'][relaxed])} | {_pct(a['sr'][strict])} | "
                         f"{_num(a['median_rte_m'])} | {_num(a['median_rre_deg'])} |")
    elif layout == "sensors":
        if sensors is None:
            present = {k for s in summaries for k in s["sensors"]}
            sensors = [k for k in HELIPR_SENSOR_ORDER if k in present] + \
                sorted(present - set(HELIPR_SENSOR_ORDER))
        titles = [_SENSOR_TITLES.get(k, k) for k in sensors]
        lines.append("| Method | " + " | ".join(f"strict {t}" for t in titles) + " | "
                     + " | ".join(f"relaxed {t}" for t in titles) + " | RTE (m) | RRE (°) |")
        lines.append("|---|" + "---:|" * (2 * len(sensors) + 2))
        for s in summaries:
            cells = []
            for name in (strict, relaxed):
                for k in sensors:
                    stats = s["sensors"].get(k)
                    cells.append(_pct(stats["sr"][name]) if stats else "-")
            a = s["all"]
            lines.append(f"| {s['label']} | " + " | ".join(cells)
                         + f" | {_num(a['median_rte_m'])} | {_num(a['median_rre_deg'])} |")
        counts = ", ".join(
            f"{_SENSOR_TITLES.get(k, k)} {summaries[0]['sensors'][k]['pairs']}"
            for k in sensors if summaries and k in summaries[0]["sensors"])
        if counts:
            lines.append("")
            lines.append(f"Pairs per sensor ({summaries[0]['label']}): {counts}.")
    else:
        raise ValueError(f"unknown layout {layout!r}; use 'single' or 'sensors'")
    return "\n".join(lines)


def timing_table(summaries: Sequence[dict[str, Any]]) -> str:
    """Median wall-clock seconds per pair (whole registration) and per reported stage."""
    stages = sorted({k for s in summaries for k in s["all"]["stage_median_s"]})
    lines = ["| Method | pairs | median s / pair | mean s / pair | "
             + " | ".join(f"{k} (median s)" for k in stages) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(stages)]
    for s in summaries:
        a = s["all"]
        cells = [_num(a["stage_median_s"].get(k, math.nan)) for k in stages]
        lines.append(f"| {s['label']} | {a['pairs']} | {_num(a['median_time_s'])} | "
                     f"{_num(a['mean_time_s'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars as Python ones, NaN as null, infinities as "inf"."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.integer, np.bool_, np.floating)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def tables_json(summaries: Sequence[dict[str, Any]]) -> str:
    """The summaries as JSON (NaN -> null, inf -> "inf"), sorted keys."""
    return json.dumps(jsonable(list(summaries)), sort_keys=True, indent=1) + "\n"


def write_tables(summaries: Sequence[dict[str, Any]], out_dir: str | Path, name: str,
                 layout: str = "single") -> tuple[Path, Path]:
    """Write ``<name>.md`` (table + timings) and ``<name>.json`` in `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = out / f"{name}.md"
    md.write_text(markdown_table(summaries, layout) + "\n\nTimings (wall clock per pair):\n\n"
                  + timing_table(summaries) + "\n")
    js = out / f"{name}.json"
    js.write_text(tables_json(summaries))
    return md, js
