"""Relocalization scenarios with live scans: a prior map from one sensor's drive, queries ray-cast
from other sensors at poses that drive never visited (tests and benchmarks).

A query cut out of the map fits its map by construction (same sensor, same points); a live scan
does not: another sensor sees what the mapper did not (a wider vertical field of view, a longer
range), from where the mapper never stood, at any heading. `TownScenario` builds the map of
`make_urban_scene` from a drive along its streets (`street_drive`), optionally of part of the
town only (`mapped_fraction` of its extent in x: queries beyond it are outside the map), and
`live_queries` ray-casts queries of any `cvsd_model.datasets.pair_sources.make_sim_sensor`
kind. Each query is labelled by how much of what it sees the map holds at its true pose
(`overlap_label`), as the real-sequence benchmark labels them
(cvsd_model.datasets.keyframes): positive, edge (at the map's border) or negative.

Poses are T_world_sensor = T_map_sensor (the map is in the world frame).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scenes import Scene, make_urban_scene, voxel_downsample_with_intensity
from .sensors import make_map, simulate_scan

__all__ = ["street_drive", "unvisited_poses", "overlap_label", "LiveQuery", "TownScenario", "yaw_pose",
           "with_copy"]


def yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, z]
    return T


def with_copy(scene: Scene, offset: tuple[float, float]) -> Scene:
    """The scene and an identical copy of it moved by `offset` (x, y): two places no scan can
    tell apart (the copy's streets are added too)."""
    shift = np.array([offset[0], offset[1], 0.0], dtype=np.float32)
    streets = np.asarray(scene.street_segments, dtype=np.float64)
    moved = streets + np.array([offset[0], offset[1], offset[0], offset[1]])
    return Scene(np.concatenate([scene.vertices, scene.vertices + shift]),
                 np.concatenate([scene.triangles, scene.triangles + len(scene.vertices)]),
                 np.concatenate([scene.triangle_reflectivity, scene.triangle_reflectivity]),
                 np.concatenate([scene.triangle_label, scene.triangle_label]),
                 np.concatenate([streets, moved]).reshape(-1, 4), scene.lane_half_width_m)


def street_drive(scene: Scene, spacing_m: float, lateral_m: float = 1.5, height_m: float = 1.8) -> np.ndarray:
    """Map-drive poses (K, 4, 4) along every street of the scene, one every `spacing_m`,
    alternately `lateral_m` left and right of the centre line, heading along the street."""
    poses = []
    for x0, y0, x1, y1 in scene.street_segments:
        length = math.hypot(x1 - x0, y1 - y0)
        d = np.array([x1 - x0, y1 - y0]) / length
        n = np.array([-d[1], d[0]])
        for k, along in enumerate(np.arange(spacing_m / 2, length - spacing_m / 2, spacing_m)):
            x, y = np.array([x0, y0]) + along * d + (lateral_m if k % 2 else -lateral_m) * n
            poses.append(yaw_pose(x, y, height_m, math.atan2(d[1], d[0])))
    return np.array(poses).reshape(-1, 4, 4)


def unvisited_poses(scene: Scene, drive: np.ndarray, count: int, seed: int, *, min_distance: float = 3.0,
                    x_range: tuple[float, float] | None = None, height_m: float = 1.8) -> np.ndarray:
    """`count` street poses (count, 4, 4) at least `min_distance` from every drive pose, at a
    uniformly random heading (not along the street), x within `x_range` when given."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(200 * count):
        if len(out) == count:
            break
        T = scene.random_sensor_poses(1, seed=int(rng.integers(1 << 30)), yaw_std_deg=0.0, height_m=height_m)[0]
        if x_range is not None and not x_range[0] <= T[0, 3] <= x_range[1]:
            continue
        if len(drive) and np.linalg.norm(drive[:, :2, 3] - T[:2, 3], axis=1).min() < min_distance:
            continue
        out.append(yaw_pose(T[0, 3], T[1, 3], T[2, 3], rng.uniform(-math.pi, math.pi)))
    if len(out) < count:
        raise ValueError(f"found only {len(out)} of {count} street poses away from the drive")
    return np.array(out)


def overlap_label(points: np.ndarray, T_map_sensor: np.ndarray, map_tree, *, radius: float = 0.5,
                  positive: float = 0.5, edge: float = 0.1) -> tuple[str, float]:
    """(positive | edge | negative, overlap): overlap = share of the scan's points within
    `radius` of a map point at the true pose (`map_tree`: a scipy cKDTree of the map's xyz)."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    if len(xyz) == 0:
        return "negative", 0.0
    world = xyz @ T_map_sensor[:3, :3].T + T_map_sensor[:3, 3]
    dist, _ = map_tree.query(world, k=1, distance_upper_bound=radius)
    overlap = float(np.isfinite(dist).mean())
    label = "positive" if overlap >= positive else ("edge" if overlap >= edge else "negative")
    return label, overlap


@dataclass
class LiveQuery:
    points: np.ndarray          # (N, 4) float32, sensor frame
    T_map_sensor: np.ndarray    # the true pose
    sensor: str
    label: str
    overlap: float


class TownScenario:
    """A simulated town, its prior map from one sensor's street drive and live queries."""

    def __init__(self, scene: Scene, map_points: np.ndarray, drive: np.ndarray, map_sensor: str,
                 mapped_x: tuple[float, float]):
        from scipy.spatial import cKDTree

        self.scene = scene
        self.map_points = map_points
        self.drive = drive
        self.map_sensor = map_sensor
        self.mapped_x = mapped_x
        self.tree = cKDTree(map_points[:, :3])

    @classmethod
    def build(cls, seed: int, size_m: float, *, map_sensor: str = "hdl64e", drive_spacing_m: float = 10.0,
              mapped_fraction: float = 1.0, voxel_size: float = 0.2, batch: int = 50) -> "TownScenario":
        """The town of `make_urban_scene(seed, size_m)` mapped by `map_sensor` from a drive with a
        pose every `drive_spacing_m` over the western `mapped_fraction` of the town."""
        from cvsd_model.datasets.pair_sources import make_sim_sensor

        if not 0 < mapped_fraction <= 1:
            raise ValueError(f"mapped_fraction must be in (0, 1], got {mapped_fraction}")
        scene = make_urban_scene(seed=seed, size_m=size_m)
        drive = street_drive(scene, spacing_m=drive_spacing_m)
        lo, hi = scene.bounds
        mapped_x = (float(lo[0]), float(lo[0] + mapped_fraction * (hi[0] - lo[0])))
        drive = drive[(drive[:, 0, 3] >= mapped_x[0]) & (drive[:, 0, 3] <= mapped_x[1])]
        lidar = make_sim_sensor(map_sensor)
        clouds = [make_map(scene, drive[k:k + batch], lidar, voxel_size=voxel_size, seed=k)
                  for k in range(0, len(drive), batch)]
        map_points = voxel_downsample_with_intensity(np.concatenate(clouds), voxel_size)
        return cls(scene, map_points, drive, map_sensor, mapped_x)

    def live_queries(self, sensor: str, count: int, seed: int, *, x_range: tuple[float, float] | None = None,
                     min_distance: float = 3.0) -> list[LiveQuery]:
        """`count` live scans of `sensor` at unvisited street poses (any heading), labelled."""
        from cvsd_model.datasets.pair_sources import make_sim_sensor

        lidar = make_sim_sensor(sensor)
        poses = unvisited_poses(self.scene, self.drive, count, seed, min_distance=min_distance, x_range=x_range)
        out = []
        for k, T in enumerate(poses):
            points = simulate_scan(self.scene, lidar, T, seed=seed * 1000 + k)
            label, overlap = overlap_label(points, T, self.tree)
            out.append(LiveQuery(points, T, sensor, label, overlap))
        return out
