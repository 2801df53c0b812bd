"""The picture of a relocalization run: where the scans were placed on the map, how sure the
node was, and how long each took (``cvsd-bag register --plot`` and ``cvsd-demo --plot``).

Left: the map from above (grey), the reference trajectory where there is one (thin line), every
accepted pose as a dot coloured by its confidence, every rejected scan as a red cross (at its
reference pose when there is one, else at the pose it was not given). Right, over the run's time:
the confidence of each registered scan against the acceptance threshold, and the latency of
each.

    outcomes = [ScanOutcome(stamp_ns, accepted, confidence, latency_s, xy, reference_xy), ...]
    plot_run(map_points, outcomes, "run.png", title="demo bag", min_confidence=0.9)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["ScanOutcome", "plot_run"]

MAX_MAP_POINTS = 200_000


@dataclass(frozen=True)
class ScanOutcome:
    """One registered scan. `xy`: the estimated position (None when registration failed);
    `reference_xy`: the reference position (ground truth) where known; `error_m`: distance of
    the estimate from the reference where both exist."""

    stamp_ns: int
    accepted: bool
    confidence: float
    latency_s: float
    xy: tuple[float, float] | None = None
    reference_xy: tuple[float, float] | None = None
    error_m: float | None = None


def _thin(points: np.ndarray, limit: int) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[np.random.default_rng(0).choice(len(points), limit, replace=False)]


def _zoom_on_the_scans(top, shown: np.ndarray, accepted, marks: np.ndarray, reference: np.ndarray) -> None:
    """An inset around the scans when they cover under a tenth of the map's extent (a short
    drive in a large map would otherwise be one blob)."""
    spots = [np.array([o.xy for o in accepted]).reshape(-1, 2), marks.reshape(-1, 2), reference.reshape(-1, 2)]
    spots = np.concatenate(spots)
    if len(spots) == 0 or len(shown) == 0:
        return
    span = float(np.max(np.ptp(spots, axis=0)))
    extent = float(np.max(np.ptp(shown, axis=0)))
    if span > 0.1 * extent:
        return
    centre, half = spots.mean(axis=0), max(span * 0.75, 2.0)
    inset = top.inset_axes([0.02, 0.02, 0.34, 0.34])
    near = shown[np.all(np.abs(shown - centre) < half, axis=1)]
    inset.scatter(near[:, 0], near[:, 1], s=0.5, c="0.65", linewidths=0, rasterized=True)
    if len(reference):
        inset.plot(reference[:, 0], reference[:, 1], "-", color="0.2", lw=0.8)
    if accepted:
        xy = np.array([o.xy for o in accepted])
        inset.scatter(xy[:, 0], xy[:, 1], c=[o.confidence for o in accepted], cmap="viridis", vmin=0.0, vmax=1.0,
                      s=22, edgecolors="k", linewidths=0.4, zorder=3)
    if len(marks):
        inset.scatter(marks[:, 0], marks[:, 1], marker="x", c="tab:red", s=34, linewidths=1.5, zorder=4)
    inset.set_xlim(centre[0] - half, centre[0] + half)
    inset.set_ylim(centre[1] - half, centre[1] + half)
    inset.set_aspect("equal")
    inset.tick_params(labelsize=7)
    inset.set_title(f"zoom: {2 * half:.0f} m across", fontsize=7)
    top.indicate_inset_zoom(inset, edgecolor="0.3")


def plot_run(map_points: np.ndarray, outcomes: Sequence[ScanOutcome], path: str | Path, *,
             title: str = "", min_confidence: float = float("nan"), skipped: int = 0) -> Path:
    """Write the run's figure (PNG) to `path` and return it. `skipped`: scans that were never
    registered (newest-wins drops), only counted in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    outcomes = sorted(outcomes, key=lambda o: o.stamp_ns)
    accepted = [o for o in outcomes if o.accepted and o.xy is not None]
    rejected = [o for o in outcomes if not o.accepted]
    t0 = outcomes[0].stamp_ns if outcomes else 0

    fig = plt.figure(figsize=(13, 6.5), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.25, 1))
    top = fig.add_subplot(grid[:, 0])
    conf_ax = fig.add_subplot(grid[0, 1])
    lat_ax = fig.add_subplot(grid[1, 1], sharex=conf_ax)

    shown = _thin(np.asarray(map_points, dtype=np.float64)[:, :2], MAX_MAP_POINTS)
    top.scatter(shown[:, 0], shown[:, 1], s=0.3, c="0.65", linewidths=0, rasterized=True, label="map")
    reference = np.array([o.reference_xy for o in outcomes if o.reference_xy is not None])
    if len(reference):
        top.plot(reference[:, 0], reference[:, 1], "-", color="0.2", lw=0.8, label="reference")
    if accepted:
        xy = np.array([o.xy for o in accepted])
        dots = top.scatter(xy[:, 0], xy[:, 1], c=[o.confidence for o in accepted], cmap="viridis",
                           vmin=0.0, vmax=1.0, s=28, edgecolors="k", linewidths=0.4, zorder=3,
                           label=f"accepted ({len(accepted)})")
        fig.colorbar(dots, ax=top, shrink=0.7, label="confidence")
    marks = [o.reference_xy or o.xy for o in rejected]
    marks = np.array([m for m in marks if m is not None])
    if len(marks):
        top.scatter(marks[:, 0], marks[:, 1], marker="x", c="tab:red", s=40, linewidths=1.5, zorder=4,
                    label=f"rejected ({len(rejected)})")
    top.set_aspect("equal", adjustable="datalim")
    _zoom_on_the_scans(top, shown, accepted, marks, reference)
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    legend = top.legend(loc="upper right", fontsize=8)
    legend.legend_handles[0].set_sizes([12])  # the map's dots are drawn tiny; its legend mark is not
    errors = [o.error_m for o in accepted if o.error_m is not None]
    summary = f"{len(accepted)} accepted, {len(rejected)} rejected" + (f", {skipped} skipped" if skipped else "")
    if errors:
        summary += f"; accepted error median {np.median(errors):.2f} m, max {max(errors):.2f} m"
    top.set_title(f"{title}\n{summary}" if title else summary, fontsize=10)

    seconds = lambda items: [(o.stamp_ns - t0) / 1e9 for o in items]  # noqa: E731
    if accepted:
        conf_ax.scatter(seconds(accepted), [o.confidence for o in accepted], c="tab:green", s=18, label="accepted")
    registered_rejected = [o for o in rejected if math.isfinite(o.confidence)]
    if registered_rejected:  # (failed registrations have no confidence to show)
        conf_ax.scatter(seconds(registered_rejected), [o.confidence for o in registered_rejected], marker="x",
                        c="tab:red", s=28, label="rejected")
    if math.isfinite(min_confidence):
        conf_ax.axhline(min_confidence, ls="--", c="0.3", lw=1, label=f"min_confidence {min_confidence:g}")
    conf_ax.set_ylim(-0.03, 1.03)
    conf_ax.set_ylabel("confidence")
    conf_ax.legend(loc="best", fontsize=8)
    conf_ax.grid(alpha=0.3)

    timed = [o for o in outcomes if math.isfinite(o.latency_s)]
    lat_ax.plot(seconds(timed), [o.latency_s * 1e3 for o in timed], "o-", ms=3, lw=0.8, c="tab:blue")
    lat_ax.set_xlabel("time since the first scan [s]")
    lat_ax.set_ylabel("latency [ms]")
    lat_ax.set_ylim(bottom=0)
    lat_ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
