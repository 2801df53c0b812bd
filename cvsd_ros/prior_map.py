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
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Optional

import numpy as np
import torch

from cvsd_model import sampling
from cvsd_model.registration import Registrator
from cvsd_ros.tracking import SearchRegion

__all__ = ["MapSettings", "Submap", "SubmapMap", "voxel_downsample", "split_into_submaps", "map_fingerprint",
           "Cancelled", "build_map"]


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
    """

    voxel_size: float
    submap_size: float
    submap_overlap: float
    min_submap_points: int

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


@dataclass
class Submap:
    """One tile of the map. `points` and `descriptors` are in the tile's local frame, which is
    the map frame shifted by `origin` (the tile centre at z = 0): keeping coordinates near zero
    keeps float32 descriptor and Kabsch arithmetic accurate on maps with large coordinates."""

    index: int
    origin: np.ndarray          # (3,) float64, map-frame position of the local frame's origin
    bounds: tuple[float, float, float, float]   # xmin, ymin, xmax, ymax of the tile, map frame
    points: np.ndarray          # (M, 4) float32, local frame
    descriptors: Any = None     # cvsd_model Descriptors, local frame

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
    submaps = []
    xy = points[:, :2].astype(np.float64)
    x_starts = _tile_starts(lo[0], hi[0], size, stride)
    y_starts = _tile_starts(lo[1], hi[1], size, stride)

    def inside(values: np.ndarray, start: float, far_edge: float | None) -> np.ndarray:
        # Half-open tiles; the last tile on an axis is closed at the map's far edge instead.
        return (values >= start) & ((values <= far_edge) if far_edge is not None else (values < start + size))

    for i, x0 in enumerate(x_starts):
        in_x = inside(xy[:, 0], x0, hi[0] if i == len(x_starts) - 1 else None)
        if not in_x.any():
            continue
        for j, y0 in enumerate(y_starts):
            mask = in_x & inside(xy[:, 1], y0, hi[1] if j == len(y_starts) - 1 else None)
            if mask.sum() < settings.min_submap_points:
                continue
            centre = np.array([x0 + size / 2, y0 + size / 2, 0.0])
            submaps.append(_make_submap(len(submaps), points[mask], centre, (x0, y0, x0 + size, y0 + size)))
    return submaps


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
              fingerprint: str | None = None, cancelled: Callable[[], bool] = lambda: False) -> SubmapMap:
    """Downsample, split and describe a map (the slow step: run it once per map).

    Raises ValueError when the map has no finite points or no submap large enough to describe,
    Cancelled when `cancelled()` turns true between two submaps.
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
    described, failures = [], []
    for submap in submaps:
        if cancelled():
            raise Cancelled("map description abandoned")
        try:
            submap.descriptors = registrator.describe(submap.points)
        except ValueError as exc:  # e.g. a sparse edge tile: too few points for the backend
            failures.append(f"submap {submap.index}: {exc}")
            continue
        described.append(replace(submap, index=len(described)))
    if not described:
        raise ValueError(f"no submap of the map could be described ({failures[0]})")
    return SubmapMap(
        fingerprint=fingerprint or map_fingerprint(points, settings),
        num_input_points=int(points.shape[0]),
        num_points=int(reduced.shape[0]),
        submaps=described,
        describe_seconds=time.perf_counter() - start,
    )
