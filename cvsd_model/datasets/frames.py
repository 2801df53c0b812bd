"""The "LiDAR frame with cameras" that Stage-1 distillation consumes, and its point budget.

Every dataset reader (KITTI odometry, KITTI object, nuScenes tables, the `calib_from_pkl.json`
samples) returns `LidarCameraFrame`s, so the teacher, the lifting and the trainer never see a
dataset's own layout.

Frames and units:
- `points` (N, 4) float32: x, y, z in metres in the LiDAR frame, raw intensity (as the sensor
  or file gives it; the network normalises it, see cvsd_model.backbone.voxelization);
- `CameraView.T_cam_lidar` (4, 4): maps LiDAR points into the camera frame (OpenCV axes:
  x right, y down, z forward), `q = R_v p + t_v` of the paper's Eq. (1);
- `CameraView.intrinsics` K_v (3, 3) for the image as stored (its own width and height);
  pixel coordinates follow OpenCV: integer values are pixel centres, the image spans
  [-0.5, W - 0.5) x [-0.5, H - 0.5) (see cvsd_model.teacher.lifting).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class CameraView:
    """One synchronized camera of a frame. `image` (H, W, 3) uint8 RGB."""

    name: str
    image: np.ndarray
    intrinsics: np.ndarray
    T_cam_lidar: np.ndarray
    image_path: Path | None = None

    def __post_init__(self) -> None:
        image = np.asarray(self.image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"camera {self.name}: image must be (H, W, 3) uint8 RGB, got "
                             f"{image.shape} {image.dtype}")
        K = np.asarray(self.intrinsics, dtype=np.float64)
        T = np.asarray(self.T_cam_lidar, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[2, 2] == 0:
            raise ValueError(f"camera {self.name}: intrinsics must be a finite 3x3 matrix, got {K.shape}")
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"camera {self.name}: T_cam_lidar must be a finite 4x4 matrix, got {T.shape}")
        object.__setattr__(self, "intrinsics", K)
        object.__setattr__(self, "T_cam_lidar", T)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return int(self.image.shape[0]), int(self.image.shape[1])


@dataclass(frozen=True)
class LidarCameraFrame:
    """A LiDAR scan and the cameras that saw it at (about) the same time."""

    name: str
    points: np.ndarray
    cameras: tuple[CameraView, ...] = field(default_factory=tuple)
    sensor: str = ""

    def __post_init__(self) -> None:
        points = np.asarray(self.points)
        if points.ndim != 2 or points.shape[1] != 4:
            raise ValueError(f"frame {self.name}: points must be (N, 4) x, y, z, intensity, got {points.shape}")
        object.__setattr__(self, "points", np.ascontiguousarray(points, dtype=np.float32))
        object.__setattr__(self, "cameras", tuple(self.cameras))


@dataclass(frozen=True)
class PointBudget:
    """Bounds the memory of one sample: drop points beyond `max_range` m (0: keep all) and
    non-finite rows, then keep at most `max_points` (0: no limit) by uniform random subsampling."""

    max_points: int = 0
    max_range: float = 0.0

    def __post_init__(self) -> None:
        if self.max_points < 0 or self.max_range < 0:
            raise ValueError("max_points and max_range must be >= 0 (0 disables)")

    def apply(self, frame: LidarCameraFrame, rng: np.random.Generator) -> LidarCameraFrame:
        return replace(frame, points=self.apply_points(frame.points, rng, frame.name))

    def apply_points(self, points: np.ndarray, rng: np.random.Generator, name: str = "cloud") -> np.ndarray:
        """The budget on an (N, C) array (rows kept in their order)."""
        points = points[np.isfinite(points).all(axis=1)]
        if self.max_range > 0:
            points = points[np.linalg.norm(points[:, :3], axis=1) <= self.max_range]
        if self.max_points and points.shape[0] > self.max_points:
            index = np.sort(rng.choice(points.shape[0], size=self.max_points, replace=False))
            points = points[index]
        if points.shape[0] == 0:
            raise ValueError(f"{name}: no finite point left within the point budget")
        return points
