"""Benchmark figures: the paper's radar plot of strict success rate across benchmarks and
sensors, and registration overlays (top view, source in orange over target in blue).

- ``radar_plot(summaries, path)``: one axis per (benchmark, sensor) of the summaries
  (cvsd_model.eval.tables.summarize; a HeLiPR summary gives one axis per query sensor, any other
  benchmark one axis), one polygon per method label, SR@0.5m/1deg in percent. An axis a method
  was not run on is left open (the polygon breaks there) and the legend says on how many axes
  it was measured.
- ``training_curves_png(run_dir, path)``: a training run's metrics.csv, one panel per logged
  term (losses, pose errors, inlier ratio), raw values faint and their moving average over
  `window` logged rows on top, against the step; what `cvsd-viz curves RUN` draws.
- ``overlay_png(source, target, T, path, title)``: the target cloud in blue and the source
  carried into the target frame by T in orange, seen from above (x right, y up, metres), within
  `extent_m` of the target's origin; the title carries the errors.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvsd_model.eval.benchmark import THRESHOLD_NAMES, PairLoader, PairResult, pair_keys

__all__ = ["radar_axes", "radar_plot", "read_metrics", "moving_average", "training_curves_png", "overlay_png",
           "overlays_for_runs"]


_BENCH_TITLES = {"kitti": "KITTI", "nuscenes": "nuScenes", "helipr": "HeLiPR",
                 "reloc": "Reloc"}


def _axis_name(benchmark: str, sensor: str | None) -> str:
    title = _BENCH_TITLES.get(benchmark, benchmark or "pairs")
    if sensor is None:
        return title
    return f"{title} {sensor.split('/')[-1]}"


def radar_axes(summaries: Sequence[dict[str, Any]]) -> tuple[list[str], dict[str, dict]]:
    """(axis names, {method label: {axis: strict SR in %}}) of the summaries."""
    from cvsd_model.eval.tables import HELIPR_SENSOR_ORDER

    axes: list[str] = []
    values: dict[str, dict[str, float]] = {}
    strict = THRESHOLD_NAMES[0]
    for s in summaries:
        bench = s.get("benchmark", "")
        sensors = s["sensors"]
        if any(k.startswith("helipr/") for k in sensors):
            order = [k for k in HELIPR_SENSOR_ORDER if k in sensors] + \
                sorted(set(sensors) - set(HELIPR_SENSOR_ORDER))
            entries = [(_axis_name(bench, k), sensors[k]) for k in order]
        else:
            entries = [(_axis_name(bench, None), s["all"])]
        for name, stats in entries:
            if name not in axes:
                axes.append(name)
            values.setdefault(s["label"], {})[name] = 100.0 * stats["sr"][strict]
    return axes, values


def radar_plot(summaries: Sequence[dict[str, Any]], path: str | Path,
               title: str = "Strict success rate (SR@0.5 m / 1°, %)") -> Path:
    """Write the radar plot PNG; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes, values = radar_axes(summaries)
    if len(axes) < 3:  # a polygon needs three axes
        raise ValueError(f"a radar plot needs at least 3 benchmark / sensor axes, got "
                         f"{len(axes)} ({', '.join(axes)})")
    angles = np.linspace(0.0, 2 * math.pi, len(axes), endpoint=False)
    fig = plt.figure(figsize=(6.4, 6.0))
    ax = fig.add_subplot(111, projection="polar")
    for label, per_axis in values.items():
        radii = np.array([per_axis.get(a, np.nan) for a in axes] + [per_axis.get(axes[0],
                                                                                   np.nan)])
        theta = np.append(angles, angles[0])
        measured = int(np.isfinite(radii[:-1]).sum())
        line, = ax.plot(theta, radii, marker="o", linewidth=1.6,
                        label=f"{label} ({measured}/{len(axes)} axes)")
        if measured == len(axes):
            ax.fill(theta, radii, alpha=0.12, color=line.get_color())
    ax.set_xticks(angles)
    ax.set_xticklabels(axes, fontsize=9)
    ax.set_ylim(0, 100)
    ax.set_yticks([25, 50, 75, 100])
    ax.set_yticklabels(["25", "50", "75", "100"], fontsize=7)
    ax.set_title(title, fontsize=11, pad=18)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.06), fontsize=8, frameon=False)
    return _save(fig, path, dpi=130)


def _save(fig, path: str | Path, dpi: float) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def read_metrics(run_dir: str | Path) -> dict[str, np.ndarray]:
    """{column: values} of a run directory's metrics.csv (cvsd_model.train.trainer); empty cells
    (a term a step did not log) are NaN."""
    import csv

    from cvsd_model.train.trainer import METRICS_FILE

    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no metrics.csv in {run_dir} (not a training run directory?)")
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path} holds no logged step yet")
    if "step" not in rows[0]:
        raise ValueError(f"{path} has no step column (columns: {', '.join(rows[0])})")
    return {key: np.array([float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows])
            for key in rows[0]}


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last `window` rows at each position, NaN cells left out (fewer rows
    at the start; NaN where a window holds no finite value)."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    finite = np.isfinite(values)
    total = np.cumsum(np.where(finite, values, 0.0))
    count = np.cumsum(finite)
    shifted_total = np.concatenate([np.zeros(window), total[:-window]])[:len(values)]
    shifted_count = np.concatenate([np.zeros(window, dtype=count.dtype), count[:-window]])[:len(values)]
    n = count - shifted_count
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (total - shifted_total) / n, np.nan)


def training_curves_png(run_dir: str | Path, path: str | Path, terms: Sequence[str] | None = None,
                        window: int = 20, title: str | None = None) -> dict[str, float]:
    """Write the training curves of `run_dir` as a PNG; returns {term: last moving average}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cvsd_model.train.trainer import is_bookkeeping

    metrics = read_metrics(run_dir)
    names = list(terms) if terms else [k for k in metrics if not is_bookkeeping(k)]
    if not names:
        raise ValueError(f"metrics.csv of {run_dir} logs no term to plot (columns: {', '.join(metrics)})")
    missing = [t for t in names if t not in metrics]
    if missing:
        raise ValueError(f"metrics.csv has no column {', '.join(missing)} (columns: {', '.join(metrics)})")
    step = metrics["step"]
    columns = min(3, len(names))
    rows = math.ceil(len(names) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 2.8 * rows), squeeze=False)
    last = {}
    for ax, name in zip(axes.flat, names):
        smooth = moving_average(metrics[name], window)
        ax.plot(step, metrics[name], color="tab:blue", alpha=0.25, linewidth=0.8)
        ax.plot(step, smooth, color="tab:blue", linewidth=1.6)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        last[name] = float(smooth[-1])
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.suptitle(title or f"{Path(run_dir).name}: {int(step[-1])} steps (line: mean of the last {window} logged rows)",
                 fontsize=11)
    _save(fig, path, dpi=120)
    return last


def _thin(points: np.ndarray, limit: int, seed: int) -> np.ndarray:
    if len(points) <= limit:
        return points
    index = np.random.default_rng(seed).choice(len(points), size=limit, replace=False)
    return points[np.sort(index)]


def overlay_png(source: np.ndarray, target: np.ndarray, T_target_source, path: str | Path,
                title: str, *, extent_m: float = 60.0, max_points: int = 40_000,
                dpi: float = 120.0) -> Path:
    """Top view of `target` (blue) and `source` carried by T_target_source (orange); points
    within `extent_m` of the target frame's origin (x, y), at most `max_points` each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = np.eye(4) if T_target_source is None else np.asarray(T_target_source, dtype=np.float64)
    moved = source[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    clouds = []
    for k, xyz in enumerate((target[:, :3].astype(np.float64), moved)):
        keep = (np.abs(xyz[:, 0]) <= extent_m) & (np.abs(xyz[:, 1]) <= extent_m)
        clouds.append(_thin(xyz[keep], max_points, k))
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    ax.scatter(clouds[0][:, 0], clouds[0][:, 1], s=0.4, c="tab:blue", linewidths=0,
               label="target")
    ax.scatter(clouds[1][:, 0], clouds[1][:, 1], s=0.4, c="tab:orange", linewidths=0,
               label="source (estimate)")
    ax.set_aspect("equal")
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.set_xlabel("x [m] (target frame)")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", markerscale=12, fontsize=8)
    return _save(fig, path, dpi=dpi)


def _title(header: dict[str, Any], result: PairResult) -> str:
    if result.negative:
        verdict = f"negative pair (no correct pose), confidence {result.score:.2f}"
    elif result.transform is None:
        verdict = f"no pose ({result.error or 'none'})"
    else:
        ok = "success" if result.succeeded() else "failure"
        verdict = (f"RTE {result.rte_m:.3f} m, RRE {result.rre_deg:.2f}°, {ok} at "
                   f"0.5 m / 1°")
    return f"{header.get('label', result.method)}\n{result.key}\n{verdict}"


def overlays_for_runs(runs: Sequence[tuple[dict[str, Any], Sequence[PairResult]]],
                      root: str | Path, out_dir: str | Path, count: int,
                      pairs: str | Path | None, loader: PairLoader | None = None) -> list[Path]:
    """Overlay PNGs of the first `count` pairs of each run (by list index), read through the
    runs' pair list `pairs` (it says how each cloud is built: offsets, submaps)."""
    from cvsd_model.datasets.pairs import read_pair_list

    if pairs is None:
        raise ValueError("overlays need the runs' pair list (--pairs), which says how the "
                         "clouds were built")
    records = read_pair_list(pairs, allow_absolute=True)
    by_key = dict(zip(pair_keys(records), records))
    loader = loader or PairLoader(root)
    written = []
    for header, results in runs:
        for result in sorted(results, key=lambda r: r.index)[:count]:
            record = by_key.get(result.key)
            if record is None:
                raise ValueError(f"pair {result.key} of {header.get('method')} is not in "
                                 f"{pairs}")
            source, target = loader(record)
            stem = f"{header.get('method', 'method')}-{result.index:05d}"
            written.append(overlay_png(source.points, target.points, result.transform,
                                       Path(out_dir) / f"{stem}.png", _title(header, result)))
    return written
