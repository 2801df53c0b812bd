"""A prior map prepared for relocalization: downsampled, split into overlapping XY submaps, each
described once (plain Python, no rclpy).

The map is voxel-downsampled (centroid per voxel), split into square submaps on an XY grid that
overlap so that a scan near a tile border still lies wholly inside some tile, and every submap
is described once with `Registrator.describe`. The result (`SubmapMap`) is identified by a
fingerprint of the map's points and settings (`map_fingerprint`), the key of the relocalizer's
in-memory map and of cvsd_ros.map_cache's entries: everything here decides what an entry holds,
so the map cache keys on this module's code too.
"""
from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Optional

import numpy as np
import torch

from cvsd_model import sampling
from cvsd_model.registration import Registrator
from cvsd_ros.tracking import SearchRegion

# Full descriptors of this many submaps stay gathered (a registration fallback registers the few
# best places' submaps, usually the same ones for consecutive scans).
MATERIALIZED_SUBMAPS = 8

__all__ = ["MapSettings", "Submap", "SubmapMap", "voxel_downsample", "split_into_submaps", "map_fingerprint",
           "Cancelled", "build_map", "describe_submaps", "submap_rows", "attach_fine_surface", "fine_surface_key"]


@dataclass(frozen=True)
class MapSettings:
    """How a prior map is prepared.

    voxel_size:  [m] map downsampling before splitting (0 keeps every point).
    submap_size: [m] edge of the square XY tiles; a map whose XY extent fits in one tile is one
                 submap (0 never splits).
    submap_overlap: [m] neighbouring tiles share a band this wide; a scan whose footprint is
                 narrower than the overlap always fits wholly inside some tile.
    min_submap_points: tiles with fewer points after downsampling are dropped (too little
                 structure to register against).
    describe:    "auto": the whole map described once where the backend can describe a cloud
                 piece by piece (cvsd_ros.map_description; fpfh), else submap by submap;
                 "per_submap": always submap by submap (the way before issue 21, kept to compare).
    """

    voxel_size: float
    submap_size: float
    submap_overlap: float
    min_submap_points: int
    describe: str = "auto"

    def __post_init__(self) -> None:
        if not (self.voxel_size >= 0 and math.isfinite(self.voxel_size)):
            raise ValueError(f"map voxel_size must be >= 0 m, got {self.voxel_size}")
        if not (self.submap_size >= 0 and math.isfinite(self.submap_size)):
            raise ValueError(f"submap_size must be >= 0 m, got {self.submap_size}")
        if self.submap_size > 0 and not (0 <= self.submap_overlap < self.submap_size):
            raise ValueError(
                f"submap_overlap must be in [0, submap_size) = [0, {self.submap_size}) m, "
                f"got {self.submap_overlap}"
            )
        if self.min_submap_points < 1:
            raise ValueError(f"min_submap_points must be >= 1, got {self.min_submap_points}")
        if self.describe not in ("auto", "per_submap"):
            raise ValueError(f"map describe must be 'auto' or 'per_submap', got {self.describe!r}")


@dataclass
class Submap:
    """One tile of the map. `points` and `descriptors` are in the tile's local frame, which is
    the map frame shifted by `origin` (the tile centre at z = 0): keeping coordinates near zero
    keeps float32 descriptor and Kabsch arithmetic accurate on maps with large coordinates."""

    index: int
    origin: np.ndarray          # (3,) float64, map-frame position of the local frame's origin
    bounds: tuple[float, float, float, float]   # xmin, ymin, xmax, ymax of the tile, map frame
    points: np.ndarray          # (M, 4) float32, local frame
    descriptors: Any = None     # cvsd_model Descriptors, local frame (described once: superpoints only)
    rows: Optional[np.ndarray] = None         # described once: the map description's rows in the tile
    superpoints: Optional[np.ndarray] = None  # described once: indices into `rows` of the superpoints

    def distance_xy(self, x: float, y: float) -> float:
        """XY distance from (x, y) to this tile's footprint (0 inside)."""
        xmin, ymin, xmax, ymax = self.bounds
        dx = max(xmin - x, 0.0, x - xmax)
        dy = max(ymin - y, 0.0, y - ymax)
        return math.hypot(dx, dy)


@dataclass
class SubmapMap:
    """A prepared map: downsampled, split, described."""

    fingerprint: str
    num_input_points: int
    num_points: int             # after downsampling
    submaps: list[Submap]
    describe_seconds: float = 0.0
    description: Any = None     # cvsd_ros.map_description.MapDescription when described once
    settings: Optional[MapSettings] = None    # how it was laid out (a map cache entry re-lays it out)
    min_points: int = 1         # the recipe's min_points when it was described
    reduced: Optional[np.ndarray] = field(default=None, repr=False)  # the downsampled map, until described
    # The fine-stage target's surface variation (float32, one per target point) with what made
    # it (the fine recipe and the point count): pose verification reads it, computing it is a
    # neighbour search over the whole map, so the map cache keeps it.
    fine_surface: Optional[tuple[dict, np.ndarray]] = field(default=None, repr=False)

    _materialized: "OrderedDict[int, Any]" = field(default_factory=OrderedDict, init=False, repr=False,
                                                   compare=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)

    @property
    def described(self) -> bool:
        """Whether every submap has its descriptors (a map answers before: see the relocalizer)."""
        return bool(self.submaps) and all(s.descriptors is not None for s in self.submaps)

    def descriptors_of(self, submap: Submap) -> Any:
        """A submap's full Descriptors (superpoints and dense points / features). A map
        described once holds them once for the whole map; a submap's are gathered on demand,
        and only the last few are kept (each copies its rows)."""
        if submap.rows is None or self.description is None:
            return submap.descriptors
        key = id(submap)
        with self._lock:
            if key in self._materialized:
                self._materialized.move_to_end(key)
                return self._materialized[key]
        described = self.description.descriptors(submap.rows, submap.superpoints, submap.origin)
        with self._lock:
            self._materialized[key] = described
            while len(self._materialized) > MATERIALIZED_SUBMAPS:
                self._materialized.popitem(last=False)
        return described

    def nearest(self, x: float, y: float) -> Submap:
        """The submap whose centre is nearest (x, y): the one that holds a scan taken there."""
        return min(self.submaps, key=lambda s: math.hypot(s.origin[0] - x, s.origin[1] - y))

    def select(self, region: Optional[SearchRegion]) -> list[Submap]:
        """Submaps to search: all for a global region (or None); else those whose footprint comes
        within the region's radius of its centre, or the nearest one when none does (a prediction
        slightly off the map still means "near here")."""
        if region is None or region.is_global or not self.submaps:
            return list(self.submaps)
        x, y = region.centre_xy
        near = [s for s in self.submaps if s.distance_xy(x, y) <= region.radius]
        if near:
            return near
        return [min(self.submaps, key=lambda s: s.distance_xy(x, y))]


def fine_surface_key(fine_config: Any, target_size: int) -> dict:
    """What a stored surface variation must match: the fine recipe and the target's size."""
    import json

    from cvsd_model.config import flatten

    # As JSON gives it back from a cache entry's metadata (lists, not tuples).
    return json.loads(json.dumps({**flatten(fine_config), "target_points": int(target_size)}))


def attach_fine_surface(prepared: SubmapMap, target: Any, fine_config: Any) -> None:
    """Give the fine-stage target of `prepared` its surface variation: the stored one when it
    was made for this recipe and target, else computed (and kept on `prepared` for the cache).
    float32 either way, so a map answers the same from its first start and from the cache."""
    key = fine_surface_key(fine_config, target.size)
    stored = prepared.fine_surface
    if stored is not None and stored[0] == key and len(stored[1]) == target.size:
        target._surface_variation = np.asarray(stored[1], dtype=np.float32).astype(np.float64)
        return
    values = np.asarray(target.surface_variation, dtype=np.float32)
    target._surface_variation = values.astype(np.float64)
    prepared.fine_surface = (key, values)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centroid (all columns) of the points in each occupied voxel; voxel_size <= 0: a copy."""
    points = np.asarray(points, dtype=np.float32)
    if voxel_size <= 0 or points.shape[0] == 0:
        return points.copy()
    # float64 for the averaging: map coordinates can be far from the origin.
    means, _ = sampling.voxel_downsample(torch.from_numpy(points.astype(np.float64)), voxel_size)
    return means.numpy().astype(np.float32)


def _tile_starts(low: float, high: float, size: float, stride: float) -> np.ndarray:
    """Tile origins along one axis: the first tile starts at `low`, the last ends at `high`, and
    tiles are spread evenly in between, so the actual step is at most `stride` (overlap at least
    the requested one) and no tile hangs mostly off the map."""
    extent = high - low
    if extent <= size:
        return np.array([low + extent / 2 - size / 2])  # one tile centred on the data
    count = int(math.ceil((extent - size) / stride - 1e-9)) + 1
    return np.linspace(low, high - size, count)


def split_into_submaps(points: np.ndarray, settings: MapSettings) -> list[Submap]:
    """Square XY tiles of edge `submap_size`, stepped by `submap_size - submap_overlap`.

    A point belongs to every tile whose half-open footprint [x0, x0 + size) x [y0, y0 + size)
    holds it (the map's far edge is closed), so overlapping tiles share points. Tiles with
    fewer than `min_submap_points` points are dropped. Without splitting (size 0, or the map
    fits in one tile) the map is one submap.
    """
    points = np.asarray(points, dtype=np.float32)
    lo = points[:, :2].min(axis=0).astype(np.float64)
    hi = points[:, :2].max(axis=0).astype(np.float64)
    size = settings.submap_size
    if size <= 0 or (hi - lo).max() <= size:
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        if points.shape[0] < settings.min_submap_points:
            return []
        return [_make_submap(0, points, centre, (lo[0], lo[1], hi[0], hi[1]))]
    stride = size - settings.submap_overlap
    bounds = [(x0, y0, x0 + size, y0 + size) for x0 in _tile_starts(lo[0], hi[0], size, stride)
              for y0 in _tile_starts(lo[1], hi[1], size, stride)]
    submaps = []
    for (x0, y0, x1, y1), rows in zip(bounds, submap_rows(points[:, :2].astype(np.float64), bounds, far=hi)):
        if rows.size >= settings.min_submap_points:
            centre = np.array([x0 + size / 2, y0 + size / 2, 0.0])
            submaps.append(_make_submap(len(submaps), points[rows], centre, (x0, y0, x1, y1)))
    return submaps


def submap_rows(xy: np.ndarray, bounds: list[tuple[float, float, float, float]],
                far: Optional[np.ndarray] = None) -> list[np.ndarray]:
    """For each footprint (x0, y0, x1, y1), the rows of the (V, 2) points inside it, in their own
    order: half-open [x0, x1) x [y0, y1), except that footprints reaching the largest x1 / y1 are
    closed at the map's far edge `far` (default: that largest x1 / y1).

    One sort by x; footprints of one column share their x-slice, sorted by y once, and each is a
    y-range of it (625 footprints over 5 M points: ~4 s, against ~16 s for a mask per footprint)."""
    order = np.argsort(xy[:, 0], kind="stable")
    xs = xy[order, 0]
    last_x, last_y = max(b[2] for b in bounds), max(b[3] for b in bounds)
    far_x, far_y = (last_x, last_y) if far is None else (float(far[0]), float(far[1]))
    rows: list = [None] * len(bounds)
    columns: dict = {}
    for k, (x0, _, x1, _) in enumerate(bounds):
        columns.setdefault((x0, x1), []).append(k)
    for (x0, x1), members in columns.items():
        first = np.searchsorted(xs, x0, side="left")
        last = np.searchsorted(xs, far_x, side="right") if x1 >= last_x else np.searchsorted(xs, x1, side="left")
        column = order[first:last]
        by_y = column[np.argsort(xy[column, 1], kind="stable")]
        ys = xy[by_y, 1]
        for k in members:
            _, y0, _, y1 = bounds[k]
            begin = np.searchsorted(ys, y0, side="left")
            end = np.searchsorted(ys, far_y, side="right") if y1 >= last_y else np.searchsorted(ys, y1, side="left")
            rows[k] = np.sort(by_y[begin:end])
    return rows


def _make_submap(index: int, points: np.ndarray, origin: np.ndarray, bounds) -> Submap:
    local = points.copy()
    local[:, :3] -= origin.astype(np.float32)
    return Submap(index=index, origin=origin, bounds=tuple(float(b) for b in bounds), points=local)


def map_fingerprint(points: np.ndarray, settings: MapSettings) -> str:
    """Identifies a map and the settings it was prepared with (same bytes -> same submaps)."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(np.ascontiguousarray(points, dtype=np.float32).tobytes())
    digest.update(repr(settings).encode())
    return digest.hexdigest()


class Cancelled(Exception):
    """The relocalizer is stopping; the work in progress was abandoned."""


def build_map(points: np.ndarray, settings: MapSettings, registrator: Registrator,
              fingerprint: str | None = None, cancelled: Callable[[], bool] = lambda: False,
              description: Any = None, superpoints: Optional[list] = None, describe: bool = True,
              workers: int = 1, progress: Callable[[int, int], None] | None = None,
              min_points: int | None = None) -> SubmapMap:
    """Downsample, split and describe a map (the slow step: run it once per map).

    A backend with a describe margin (fpfh) describes the whole map once
    (cvsd_ros.map_description) and each submap indexes into it; `description` passes one made
    before (the map cache's), `workers` processes share the tiles. Other backends (cvsd) describe
    submap by submap. describe=False: the layout only (no descriptors yet; see `describe_submaps`).

    Raises ValueError when the map has no finite points or no submap large enough to describe,
    Cancelled when `cancelled()` turns true between two submaps or tiles.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"a map must be an N x 3 or N x 4 array, got shape {points.shape}")
    if points.shape[1] == 3:
        points = np.c_[points, np.zeros(len(points), np.float32)]
    finite = points[np.isfinite(points[:, :3]).all(axis=1), :4]
    if finite.shape[0] == 0:
        raise ValueError("the map has no finite points")
    start = time.perf_counter()
    reduced = voxel_downsample(finite, settings.voxel_size)
    submaps = split_into_submaps(reduced, settings)
    if not submaps:
        raise ValueError(
            f"the map has no submap with at least {settings.min_submap_points} points "
            f"({reduced.shape[0]} points after {settings.voxel_size} m voxels)"
        )
    prepared = SubmapMap(
        fingerprint=fingerprint or map_fingerprint(points, settings),
        num_input_points=int(points.shape[0]),
        num_points=int(reduced.shape[0]),
        submaps=submaps,
        settings=settings,
        reduced=reduced,
    )
    if describe or description is not None:
        describe_submaps(prepared, reduced, registrator, cancelled=cancelled, description=description,
                         superpoints=superpoints, workers=workers, progress=progress, min_points=min_points)
        prepared.reduced = None
    prepared.describe_seconds = time.perf_counter() - start
    return prepared


def describe_submaps(prepared: SubmapMap, reduced: np.ndarray, registrator: Registrator,
                     cancelled: Callable[[], bool] = lambda: False, description: Any = None,
                     superpoints: Optional[list] = None, workers: int = 1,
                     progress: Callable[[int, int], None] | None = None, min_points: int | None = None) -> SubmapMap:
    """Give a laid-out map its descriptors (in place; submaps that cannot be described go).

    reduced: the map after its voxel downsampling (the points the submaps were split from).
    description / superpoints: made before (the map cache's), reused instead of describing; then
    `registrator` may be None (with the recipe's `min_points`) as long as they fit the layout."""
    from cvsd_ros.map_description import can_describe_once, describe_map

    min_points = registrator.config.min_points if registrator is not None else int(min_points or 1)
    prepared.min_points = min_points
    described, failures = [], []
    description_given = description is not None
    per_submap = prepared.settings is not None and prepared.settings.describe == "per_submap"
    if description is not None or (not per_submap and can_describe_once(registrator.backend)):
        if description is None:
            description = describe_map(reduced, registrator, workers=workers, progress=progress,
                                       cancelled=cancelled)
        all_rows = submap_rows(description.xy(), [s.bounds for s in prepared.submaps],
                               far=reduced[:, :2].astype(np.float64).max(axis=0))
        usable = [(s, r) for s, r in zip(prepared.submaps, all_rows) if s.points.shape[0] >= min_points and r.size]
        failures += [f"submap {s.index}: {s.points.shape[0]} points, the recipe needs at least {min_points}"
                     for s, r in zip(prepared.submaps, all_rows) if s.points.shape[0] < min_points or not r.size]
        # Superpoints stored with the description (the map cache's) are reused when they belong
        # to this layout: FPS over every submap is the slow part of restoring a map.
        reuse = superpoints is not None and len(superpoints) == len(usable) and all(
            len(sp) and int(np.max(sp)) < r.size for sp, (_, r) in zip(superpoints, usable))
        for k, (submap, rows) in enumerate(usable):
            if cancelled():
                raise Cancelled("map description abandoned")
            if reuse:
                chosen = np.asarray(superpoints[k], dtype=np.int64)
            elif registrator is None:
                raise ValueError("the stored superpoints do not fit this map's layout")
            else:
                shift = torch.from_numpy(description.centre - submap.origin)
                local = description.points.index_select(0, torch.from_numpy(rows)).to(torch.float64) + shift
                chosen = registrator.backend.superpoint_index(local).numpy()
            described.append(replace(submap, index=len(described), rows=rows, superpoints=chosen,
                                     descriptors=description.superpoint_descriptors(rows, chosen, submap.origin)))
            if progress and description_given:
                progress(k + 1, len(usable))
        prepared.description = description
    else:
        for done, submap in enumerate(prepared.submaps, 1):
            if cancelled():
                raise Cancelled("map description abandoned")
            try:
                submap.descriptors = registrator.describe(submap.points)
            except ValueError as exc:  # e.g. a sparse edge tile: too few points for the backend
                failures.append(f"submap {submap.index}: {exc}")
                continue
            described.append(replace(submap, index=len(described)))
            if progress:
                progress(done, len(prepared.submaps))
    if not described:
        raise ValueError(f"no submap of the map could be described ({failures[0] if failures else 'none'})")
    prepared.submaps = described
    prepared._materialized.clear()
    return prepared
