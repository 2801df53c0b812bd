"""A prior map prepared for relocalization: downsampled, split into overlapping XY submaps, and
described (plain Python, no rclpy).

The map is voxel-downsampled (centroid per voxel) and laid out as square submaps on an XY grid
that overlap so that a scan near a tile border still lies wholly inside some tile. A backend that
can describe a cloud piece by piece (fpfh) describes the whole map once
(cvsd_ros.map_description): its dense points are made first (they are also the fine-stage
target, so the map answers before any feature exists), and the submaps are rows into them. A
backend that cannot (cvsd) describes each submap, holding its points, with
`Registrator.describe`. The result (`SubmapMap`) is identified by a fingerprint of the map's
points and settings (`map_fingerprint`), the key of the relocalizer's in-memory map and of
cvsd_ros.map_cache's entries: everything here decides what an entry holds, so the map cache
keys on this module's code too.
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
           "Cancelled", "build_map", "describe_submaps", "submap_footprints", "submap_rows", "submap_counts",
           "lay_out_described_once", "restore_described_once", "fine_target", "attach_fine_surface",
           "fine_surface_key"]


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
    keeps float32 descriptor and Kabsch arithmetic accurate on maps with large coordinates.

    A map described submap by submap holds each tile's points (`points`); a map described once
    holds none per tile (overlapping tiles would copy every point about six times): its tiles
    index into the map's description (`rows`)."""

    index: int
    origin: np.ndarray          # (3,) float64, map-frame position of the local frame's origin
    bounds: tuple[float, float, float, float]   # xmin, ymin, xmax, ymax of the tile, map frame
    points: Optional[np.ndarray] = None       # (M, 4) float32, local frame (described submap by submap)
    descriptors: Any = None     # cvsd_model Descriptors, local frame (described once: superpoints only)
    rows: Optional[np.ndarray] = None         # described once: int32 rows of the map description in the tile
    superpoints: Optional[np.ndarray] = None  # described once: indices into `rows` of the superpoints
    num_points: int = -1        # the downsampled map's points in the tile (len(points) where held)

    def __post_init__(self) -> None:
        if self.num_points < 0:
            self.num_points = 0 if self.points is None else int(self.points.shape[0])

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
    settings: Optional[MapSettings] = None    # how it was laid out (a map cache entry stores it)
    min_points: int = 1         # the recipe's min_points when it was described
    # Described once: the XY edge where the last footprints close (submap_rows' `far`), kept so
    # that a map cache entry finds the same rows again.
    far_edge: Optional[np.ndarray] = None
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

    def map_points(self) -> np.ndarray:
        """(M, 3) float64 map-frame points of the prepared map: the description's dense points
        (described once), else every submap's points (overlaps once)."""
        if self.description is not None:
            return self.description.map_points()
        points = np.concatenate([s.points[:, :3].astype(np.float64) + s.origin for s in self.submaps])
        return np.unique(np.round(points, 4), axis=0)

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


def fine_target(prepared: SubmapMap, registrator: Registrator, finite: np.ndarray) -> Any:
    """The whole map as one fine-stage target (cvsd_model.fine.FineTarget), or None for a recipe
    without a fine stage. A map described once has it in its description: its dense points are
    the backend's voxel means at fpfh.voxel_size, the fine stage's spacing, so a first start and
    a start from the map cache build the same target, and neither makes a voxel grid of the raw
    map for it. Otherwise the voxel means of the map's finite points (`finite`)."""
    if not registrator.config.fine.enabled:
        return None
    if prepared.description is not None:
        from cvsd_model.fine import FineTarget

        return FineTarget(prepared.description.map_points(), registrator.config.fine)
    return registrator.fine_map_target(finite)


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


def submap_footprints(points: np.ndarray, settings: MapSettings) -> tuple[list[tuple[float, float, float, float]], np.ndarray]:
    """The tiles' footprints (x0, y0, x1, y1) over the (N, 2+) points, and the map's far XY edge
    (where the last tiles close). Square XY tiles of edge `submap_size`, stepped by
    `submap_size - submap_overlap`; without splitting (size 0, or the map fits in one tile) one
    footprint, the points' XY extent."""
    lo = points[:, :2].min(axis=0).astype(np.float64)
    hi = points[:, :2].max(axis=0).astype(np.float64)
    size = settings.submap_size
    if size <= 0 or (hi - lo).max() <= size:
        return [(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))], hi
    stride = size - settings.submap_overlap
    return [(float(x0), float(y0), float(x0 + size), float(y0 + size)) for x0 in _tile_starts(lo[0], hi[0], size, stride)
            for y0 in _tile_starts(lo[1], hi[1], size, stride)], hi


def _footprint_centre(bounds: tuple[float, float, float, float]) -> np.ndarray:
    return np.array([(bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2, 0.0])


def split_into_submaps(points: np.ndarray, settings: MapSettings) -> list[Submap]:
    """Each tile of `submap_footprints` with a copy of its points (a map described submap by
    submap: cvsd).

    A point belongs to every tile whose half-open footprint [x0, x0 + size) x [y0, y0 + size)
    holds it (the map's far edge is closed), so overlapping tiles share points. Tiles with
    fewer than `min_submap_points` points are dropped. Without splitting the map is one submap.
    """
    points = np.asarray(points, dtype=np.float32)
    bounds, far = submap_footprints(points, settings)
    all_rows = [np.arange(len(points))] if len(bounds) == 1 else submap_rows(points[:, :2].astype(np.float64), bounds,
                                                                              far=far)
    submaps = []
    for footprint, rows in zip(bounds, all_rows):
        if rows.size >= settings.min_submap_points:
            submaps.append(_make_submap(len(submaps), points if len(bounds) == 1 else points[rows],
                                        _footprint_centre(footprint), footprint))
    return submaps


def lay_out_described_once(reduced: np.ndarray, settings: MapSettings, description: Any,
                           min_points: int) -> tuple[list[Submap], np.ndarray]:
    """The tiles of `submap_footprints` over the downsampled map as rows of its description
    (cvsd_ros.map_description: its dense points), no copies of points, and the far edge they
    close at. Tiles with fewer than `min_submap_points` downsampled points, fewer than the
    recipe's `min_points`, or no dense point are dropped."""
    reduced = np.asarray(reduced, dtype=np.float32)
    bounds, far = submap_footprints(reduced, settings)
    xy = description.xy()
    # The dense points are means of the downsampled ones, so they lie within its extent; their
    # float32 rounding may not: the far edge closes on both.
    far = np.maximum(far, xy.max(axis=0)) if len(xy) else far
    if len(bounds) == 1:
        counts, all_rows = [len(reduced)], [np.arange(len(xy))]
    else:
        counts = submap_counts(reduced[:, :2].astype(np.float64), bounds, far=far)
        all_rows = submap_rows(xy, bounds, far=far)
    submaps = []
    for footprint, count, rows in zip(bounds, counts, all_rows):
        if count >= max(settings.min_submap_points, min_points) and rows.size:
            submaps.append(Submap(index=len(submaps), origin=_footprint_centre(footprint), bounds=footprint,
                                  rows=rows.astype(np.int32), num_points=int(count)))
    return submaps, far


class _FootprintCells:
    """The points binned into the cells that the footprints' edges cut the XY plane into: each
    footprint is a rectangle of whole cells, so its points are a few contiguous runs of one
    ordering of the points (a sort by cell), and its count a sum over those cells. One sort for
    every footprint (625 footprints over 4.3 M points: ~1 s, against ~2.5 s for a y-sort per
    column of footprints and ~16 s for a mask per footprint)."""

    def __init__(self, xy: np.ndarray, bounds: list[tuple[float, float, float, float]], far: Optional[np.ndarray]):
        self.bounds = bounds
        self.edges = []
        cells = []
        for axis in (0, 1):
            edges = np.unique([b[axis] for b in bounds] + [b[axis + 2] for b in bounds])
            last = edges[-1]
            # Footprints reaching the largest edge are closed at the map's far edge (>= it).
            far_edge = last if far is None else max(float(far[axis]), last)
            index = np.searchsorted(edges, xy[:, axis], side="right") - 1
            index[(xy[:, axis] >= last) & (xy[:, axis] <= far_edge)] = len(edges) - 2
            index[(xy[:, axis] > far_edge) | (index < 0)] = -1
            self.edges.append(edges)
            cells.append(index)
        self.shape = (len(self.edges[0]) - 1, len(self.edges[1]) - 1)
        inside = (cells[0] >= 0) & (cells[1] >= 0)
        key = np.full(len(xy), -1, dtype=np.int64)
        key[inside] = cells[0][inside] * self.shape[1] + cells[1][inside]
        rows = np.flatnonzero(inside)
        self.order = rows[np.argsort(key[rows], kind="stable")]
        counts = np.bincount(key[rows], minlength=self.shape[0] * self.shape[1])
        self.starts = np.concatenate([[0], np.cumsum(counts)])
        self.counts = counts.reshape(self.shape)

    def _cells(self, k: int) -> tuple[slice, slice]:
        x0, y0, x1, y1 = self.bounds[k]
        ex, ey = self.edges
        return (slice(int(np.searchsorted(ex, x0)), int(np.searchsorted(ex, x1))),
                slice(int(np.searchsorted(ey, y0)), int(np.searchsorted(ey, y1))))

    def rows(self, k: int) -> np.ndarray:
        sx, sy = self._cells(k)
        runs = [self.order[self.starts[i * self.shape[1] + sy.start]:self.starts[i * self.shape[1] + sy.stop]]
                for i in range(sx.start, sx.stop)]   # the cells of one x-bin are consecutive keys
        return np.sort(np.concatenate(runs)) if runs else np.zeros(0, dtype=np.int64)

    def count(self, k: int) -> int:
        sx, sy = self._cells(k)
        return int(self.counts[sx, sy].sum())


def submap_rows(xy: np.ndarray, bounds: list[tuple[float, float, float, float]],
                far: Optional[np.ndarray] = None) -> list[np.ndarray]:
    """For each footprint (x0, y0, x1, y1), the rows of the (V, 2) points inside it, in their own
    order: half-open [x0, x1) x [y0, y1), except that footprints reaching the largest x1 / y1 are
    closed at the map's far edge `far` (default: that largest x1 / y1)."""
    cells = _FootprintCells(xy, bounds, far)
    return [cells.rows(k) for k in range(len(bounds))]


def submap_counts(xy: np.ndarray, bounds: list[tuple[float, float, float, float]],
                  far: Optional[np.ndarray] = None) -> list[int]:
    """How many of the points each footprint holds (the rows of `submap_rows`, not gathered)."""
    cells = _FootprintCells(xy, bounds, far)
    return [cells.count(k) for k in range(len(bounds))]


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
              describe: bool = True, workers: int = 1,
              progress: Callable[[int, int], None] | None = None) -> SubmapMap:
    """Downsample, lay out and describe a map (the slow step: run it once per map).

    A backend with a describe margin (fpfh) describes the whole map once
    (cvsd_ros.map_description): its dense points are made here, its features tile by tile
    (`workers` processes share the tiles), and each submap indexes into it. Other backends (cvsd)
    describe submap by submap, each submap holding its points. describe=False: the layout (and
    a map described once: its dense points) only, no features yet (see `describe_submaps`).

    Raises ValueError when the map has no finite points or no submap large enough to describe,
    Cancelled when `cancelled()` turns true between two submaps or tiles.
    """
    from cvsd_ros.map_description import can_describe_once, dense_points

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
    min_points = registrator.config.min_points
    description, far = None, None
    if settings.describe == "auto" and can_describe_once(registrator.backend):
        description = dense_points(reduced, registrator)
        submaps, far = lay_out_described_once(reduced, settings, description, min_points)
    else:
        submaps = split_into_submaps(reduced, settings)
    if not submaps:
        raise ValueError(
            f"the map has no submap with at least {max(settings.min_submap_points, min_points)} points "
            f"({reduced.shape[0]} points after {settings.voxel_size} m voxels)"
        )
    prepared = SubmapMap(
        fingerprint=fingerprint or map_fingerprint(points, settings),
        num_input_points=int(points.shape[0]),
        num_points=int(reduced.shape[0]),
        submaps=submaps,
        description=description,
        settings=settings,
        min_points=min_points,
        far_edge=far,
    )
    if describe:
        describe_submaps(prepared, registrator, cancelled=cancelled, workers=workers, progress=progress)
    prepared.describe_seconds = time.perf_counter() - start
    return prepared


def describe_submaps(prepared: SubmapMap, registrator: Registrator,
                     cancelled: Callable[[], bool] = lambda: False, workers: int = 1,
                     progress: Callable[[int, int], None] | None = None) -> SubmapMap:
    """Give a laid-out map its descriptors (in place). A map described once: the description's
    features (tile by tile), then each submap's superpoints (FPS over its rows); else each
    submap described alone (submaps that cannot be described go)."""
    from cvsd_ros.map_description import describe_features

    described, failures = [], []
    description = prepared.description
    if description is not None:
        if not description.has_features:
            describe_features(description, registrator, workers=workers, progress=progress, cancelled=cancelled)
        chosen = []
        for submap in prepared.submaps:
            if cancelled():
                raise Cancelled("map description abandoned")
            shift = torch.from_numpy(description.centre - submap.origin)
            local = description.points.index_select(0, torch.from_numpy(submap.rows.astype(np.int64))).to(
                torch.float64) + shift
            chosen.append(registrator.backend.superpoint_index(local).numpy())
        gathered = description.superpoint_descriptors([(s.rows, c, s.origin) for s, c in zip(prepared.submaps, chosen)])
        described = [replace(s, superpoints=c, descriptors=d) for s, c, d in zip(prepared.submaps, chosen, gathered)]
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


def restore_described_once(fingerprint: str, num_input_points: int, num_points: int, settings: MapSettings,
                           description: Any, tiles: list[dict], far: np.ndarray, superpoints: list[np.ndarray],
                           min_points: int, describe_seconds: float = 0.0) -> SubmapMap:
    """A map described once, from what a map cache entry holds: its description, each tile's
    footprint, downsampled point count and superpoints, and the map's far edge. The tiles' rows
    are found again (a sort of the description's XY; storing them would cost about half of the
    description's size). Raises ValueError when the pieces do not fit together."""
    bounds = [tuple(float(b) for b in tile["bounds"]) for tile in tiles]
    xy = description.xy()
    all_rows = [np.arange(len(xy))] if len(bounds) == 1 else submap_rows(xy, bounds, far=np.asarray(far))
    if len(superpoints) != len(tiles):
        raise ValueError(f"{len(superpoints)} superpoint sets for {len(tiles)} submaps")
    submaps = []
    for k, (tile, footprint, rows, chosen) in enumerate(zip(tiles, bounds, all_rows, superpoints)):
        if rows.size != int(tile["num_rows"]):
            raise ValueError(f"submap {k} holds {rows.size} rows of the description, the entry says {tile['num_rows']}")
        if chosen.size == 0 or int(chosen.max()) >= rows.size or int(chosen.min()) < 0:
            raise ValueError(f"submap {k}: superpoints outside its rows")
        submaps.append(Submap(index=k, origin=np.asarray(tile["origin"], dtype=np.float64), bounds=footprint,
                              rows=rows.astype(np.int32), superpoints=chosen.astype(np.int64),
                              num_points=int(tile["num_points"])))
    gathered = description.superpoint_descriptors([(s.rows, s.superpoints, s.origin) for s in submaps])
    for submap, descriptors in zip(submaps, gathered):
        submap.descriptors = descriptors
    return SubmapMap(fingerprint=fingerprint, num_input_points=num_input_points, num_points=num_points,
                     submaps=submaps, describe_seconds=describe_seconds, description=description,
                     settings=settings, min_points=min_points, far_edge=np.asarray(far, dtype=np.float64))
