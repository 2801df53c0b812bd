"""Ray-cast LiDAR models: spinning multi-beam sensors and a Livox-like solid-state sensor.

Sensor frame: x forward, y left, z up (the KITTI Velodyne convention). A pose
``T_world_sensor`` maps sensor-frame points into the world: ``p_world = R p_sensor + t``.

A return's intensity is ``reflectivity * |cos(incidence)| * intensity_scale`` (a Lambertian
surface, range already compensated as in calibrated sensors); range noise is Gaussian along the
ray. Everything random comes from the ``seed`` argument, so a scan is reproducible bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .scenes import Scene, voxel_downsample_with_intensity

__all__ = ["SpinningLidar", "SolidStateLidar", "SPINNING_PRESETS", "simulate_scan", "make_map"]

# beams -> (model, top elevation deg, bottom elevation deg, horizontal resolution deg)
SPINNING_PRESETS = {
    16: ("Velodyne VLP-16", 15.0, -15.0, 0.2),
    32: ("Velodyne HDL-32E", 10.67, -30.67, 0.16),
    64: ("Velodyne HDL-64E", 2.0, -24.8, 0.17),
    128: ("Ouster OS1-128", 22.5, -22.5, 360.0 / 1024),
}


@dataclass(frozen=True)
class SpinningLidar:
    """A rotating multi-beam LiDAR with evenly spaced beam elevations.

    ``vertical_fov_deg`` is (top, bottom) elevation; left as None it takes the preset of the
    beam count (16: VLP-16 +-15, 32: HDL-32E +10.67/-30.67, 64: HDL-64E +2/-24.8, 128: OS1-128
    +-22.5). Real HDL-64E beams are unevenly spaced; even spacing keeps the model simple.
    """

    beams: int = 64
    vertical_fov_deg: tuple[float, float] | None = None
    horizontal_resolution_deg: float | None = None
    max_range: float = 120.0
    min_range: float = 0.5
    range_noise_std: float = 0.02
    intensity_scale: float = 1.0
    dropout_probability: float = 0.0

    def __post_init__(self) -> None:
        preset = SPINNING_PRESETS.get(self.beams)
        if self.beams < 1:
            raise ValueError(f"beams must be >= 1, got {self.beams}")
        if self.vertical_fov_deg is None:
            if preset is None:
                raise ValueError(f"no preset field of view for {self.beams} beams; "
                                 f"pass vertical_fov_deg (presets: {sorted(SPINNING_PRESETS)})")
            object.__setattr__(self, "vertical_fov_deg", (preset[1], preset[2]))
        if self.horizontal_resolution_deg is None:
            object.__setattr__(self, "horizontal_resolution_deg", preset[3] if preset else 0.2)
        top, bottom = self.vertical_fov_deg
        if not -90.0 <= bottom <= top <= 90.0:
            raise ValueError("vertical_fov_deg must be (top, bottom) in [-90, 90], "
                             f"got {self.vertical_fov_deg}")
        _check_common(self)
        if not 0.0 < self.horizontal_resolution_deg <= 360.0:
            raise ValueError("horizontal_resolution_deg must be in (0, 360], "
                             f"got {self.horizontal_resolution_deg}")

    @classmethod
    def vlp16(cls, **kw) -> "SpinningLidar":
        return cls(beams=16, **kw)

    @classmethod
    def hdl32e(cls, **kw) -> "SpinningLidar":
        return cls(beams=32, **kw)

    @classmethod
    def hdl64e(cls, **kw) -> "SpinningLidar":
        return cls(beams=64, **kw)

    @classmethod
    def os1_128(cls, **kw) -> "SpinningLidar":
        return cls(beams=128, **kw)

    @property
    def elevations_deg(self) -> np.ndarray:
        top, bottom = self.vertical_fov_deg
        return np.linspace(top, bottom, self.beams) if self.beams > 1 else np.array([top])

    @property
    def columns(self) -> int:
        return int(round(360.0 / self.horizontal_resolution_deg))

    def ray_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit directions (beams * columns, 3) in the sensor frame and each ray's beam index."""
        elevation = np.radians(self.elevations_deg)[:, None]
        azimuth = np.linspace(0.0, 2 * math.pi, self.columns, endpoint=False)[None, :]
        directions = np.stack(np.broadcast_arrays(np.cos(elevation) * np.cos(azimuth),
                                                  np.cos(elevation) * np.sin(azimuth),
                                                  np.sin(elevation)), axis=-1)
        ring = np.broadcast_to(np.arange(self.beams)[:, None], (self.beams, self.columns))
        return directions.reshape(-1, 3).astype(np.float32), ring.reshape(-1).copy()


@dataclass(frozen=True)
class SolidStateLidar:
    """Livox-like solid-state LiDAR: a non-repetitive rosette from two counter-rotating prisms.

    The beam deflection is the sum of two equal vectors turning at ``prism_rates_hz`` (a Risley
    prism pair), so it sweeps petals through the centre of a circular field of view of
    ``fov_deg`` diameter around +x. The rate ratio is irrational, so the pattern never repeats
    and coverage grows with ``integration_time_s`` (about 0.1 s per frame on the real sensor).
    ``start_time_s`` picks where in the endless pattern this frame begins.
    """

    fov_deg: float = 70.4
    points_per_second: float = 100_000.0
    integration_time_s: float = 0.1
    prism_rates_hz: tuple[float, float] = (113.0, -113.0 * (math.sqrt(5) - 1) / 2)
    start_time_s: float = 0.0
    max_range: float = 200.0
    min_range: float = 1.0
    range_noise_std: float = 0.02
    intensity_scale: float = 1.0
    dropout_probability: float = 0.0
    beams: int = field(default=1, init=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg}")
        if self.points_per_second <= 0 or self.integration_time_s <= 0:
            raise ValueError("points_per_second and integration_time_s must be > 0")
        if self.prism_rates_hz[0] == self.prism_rates_hz[1]:
            raise ValueError("prism_rates_hz must differ, or the beam never leaves one circle")
        _check_common(self)

    @property
    def num_rays(self) -> int:
        return max(1, int(round(self.points_per_second * self.integration_time_s)))

    def ray_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit directions (num_rays, 3) in the sensor frame; the beam index is always 0."""
        t = self.start_time_s + np.arange(self.num_rays) / self.points_per_second
        w1, w2 = (2 * math.pi * f for f in self.prism_rates_hz)
        quarter = math.radians(self.fov_deg) / 4.0  # each prism deflects by half the half-FOV
        dy = quarter * (np.cos(w1 * t) + np.cos(w2 * t))
        dz = quarter * (np.sin(w1 * t) + np.sin(w2 * t))
        off_axis = np.hypot(dy, dz)  # angle from the optical axis, <= fov / 2
        around = np.arctan2(dz, dy)
        directions = np.stack([np.cos(off_axis), np.sin(off_axis) * np.cos(around),
                               np.sin(off_axis) * np.sin(around)], axis=1)
        return directions.astype(np.float32), np.zeros(len(t), dtype=np.int64)


def _check_common(sensor) -> None:
    if not 0.0 <= sensor.min_range < sensor.max_range:
        raise ValueError(f"need 0 <= min_range < max_range, got {sensor.min_range}, {sensor.max_range}")
    if sensor.range_noise_std < 0:
        raise ValueError(f"range_noise_std must be >= 0, got {sensor.range_noise_std}")
    if not 0.0 <= sensor.dropout_probability < 1.0:
        raise ValueError(f"dropout_probability must be in [0, 1), got {sensor.dropout_probability}")


def _check_pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_sensor must be 4x4, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError("T_world_sensor rotation is not orthonormal with det +1")
    return T


def simulate_scan(scene: Scene, sensor, T_world_sensor, seed: int = 0, *,
                  return_info: bool = False, num_threads: int = 0):
    """Ray-cast one scan; returns (N, 4) float32 x, y, z, intensity in the SENSOR frame.

    With ``return_info=True`` also returns a dict of per-point arrays: ``ring`` (beam index),
    ``label`` (index into ``scenes.LABELS``), ``true_range`` (noise-free range, m) and
    ``cos_incidence``.
    """
    T = _check_pose(T_world_sensor)
    directions, ring = sensor.ray_directions()
    hits = scene.raycast(T[:3, 3], directions @ T[:3, :3].T.astype(np.float32),
                         num_threads=num_threads)
    keep = hits.hit & (hits.range >= sensor.min_range) & (hits.range <= sensor.max_range)
    rng = np.random.default_rng(seed)
    if sensor.dropout_probability > 0:
        keep &= rng.random(len(keep)) >= sensor.dropout_probability
    index = np.flatnonzero(keep)
    true_range = hits.range[index].astype(np.float64)
    triangle = hits.triangle[index]
    world_directions = directions[index] @ T[:3, :3].T
    cos_incidence = np.abs(np.einsum("ij,ij->i", hits.normal[index], world_directions))
    noisy_range = true_range + rng.normal(0.0, sensor.range_noise_std, len(index)) \
        if sensor.range_noise_std > 0 else true_range
    noisy_range = np.maximum(noisy_range, 0.0)
    intensity = scene.triangle_reflectivity[triangle] * cos_incidence * sensor.intensity_scale
    points = np.column_stack([directions[index] * noisy_range[:, None], intensity]).astype(np.float32)
    if not return_info:
        return points
    info = {"ring": ring[index], "label": scene.triangle_label[triangle],
            "true_range": true_range.astype(np.float32), "cos_incidence": cos_incidence.astype(np.float32)}
    return points, info


def make_map(scene: Scene, poses, sensor, voxel_size: float = 0.2, seed: int = 0,
             num_threads: int = 0) -> np.ndarray:
    """Aggregate scans from ``poses`` (K, 4, 4) into one voxelised WORLD-frame map (M, 4).

    Scan k uses seed ``seed + k``; points sharing a voxel are averaged (x, y, z, intensity).
    This is the "prior map" a robot would have built on an earlier drive.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    clouds = []
    for k, T in enumerate(poses):
        scan = simulate_scan(scene, sensor, T, seed=seed + k, num_threads=num_threads)
        world = scan[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        clouds.append(np.column_stack([world, scan[:, 3]]))
    if not clouds or sum(len(c) for c in clouds) == 0:
        raise ValueError("no returns from any pose; nothing to build a map from")
    return voxel_downsample_with_intensity(np.concatenate(clouds), voxel_size)
