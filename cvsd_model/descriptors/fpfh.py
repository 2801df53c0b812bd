"""Classical backend: FPFH (Open3D) at farthest-point-sampled superpoints.

The cloud is voxel-downsampled, normals and 33-bin FPFH histograms are computed by Open3D on
the downsampled cloud (the histograms need their full neighbourhood), then M_inf superpoints
are picked by FPS among the downsampled points and keep their histograms as descriptors.
FPFH has no confidence head, so w_k = 1 and s_k = ReLU(C_k).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import torch

from cvsd_model.descriptors.base import DescriptorBackend, Descriptors, dense_descriptors, register_backend
from cvsd_model.sampling import farthest_point_sampling, voxel_downsample


def compute_fpfh(xyz: np.ndarray, cfg, indices: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float64 -> (N, 33) float32 FPFH histograms (Open3D, hybrid radius/KNN search); with
    `indices`, only those rows' (K, 33), in the order given: the same values as computing every
    row and selecting (each histogram still sums its neighbours' SPFH), at the cost of fewer."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, dtype=np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius, max_nn=cfg.normal_max_nn))
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.feature_radius, max_nn=cfg.feature_max_nn)
    if indices is None:
        return np.asarray(o3d.pipelines.registration.compute_fpfh_feature(pcd, search).data, dtype=np.float32).T
    # Open3D returns the rows of the distinct indices in ascending order.
    unique, inverse = np.unique(np.asarray(indices, dtype=np.int64), return_inverse=True)
    feature = o3d.pipelines.registration.compute_fpfh_feature(pcd, search, unique.tolist())
    return np.asarray(feature.data, dtype=np.float32).T[inverse]


def open3d_voxel_means(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) float64 -> (V, 3) float64 Open3D voxel-grid means."""
    # float64 first: Open3D copies a float64 array in one go, a float32 one element by element
    # (3.6 s against 0.2 s for 5 M points; the same values either way).
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, dtype=np.float64)))
    return np.asarray(pcd.voxel_down_sample(voxel_size).points)


def open3d_fps_index(down: np.ndarray, num_samples: int) -> np.ndarray:
    """(S,) int64 indices of min(num_samples, V) of the (V, 3) points picked by Open3D's farthest
    point sampling from index 0, the rule of cvsd_model.sampling.farthest_point_sampling.
    Open3D returns the picked points, not their indices; each is found back by an exact
    nearest-neighbour look-up."""
    from scipy.spatial import cKDTree

    num = min(int(num_samples), down.shape[0])
    picked = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(down, dtype=np.float64)))
                        .farthest_point_down_sample(num).points)
    _, index = cKDTree(down).query(picked)
    return np.asarray(index, dtype=np.int64)


def open3d_voxels_and_fps(xyz: np.ndarray, voxel_size: float, num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Open3D's voxel-grid means and farthest point sampling (C++; `fpfh.implementation: open3d`):
    (N, 3) float64 -> the voxel points (V, 3) float64 and the FPS indices (S,) int64."""
    down = open3d_voxel_means(xyz, voxel_size)
    return down, open3d_fps_index(down, num_samples)


@register_backend("fpfh")
class FpfhBackend(DescriptorBackend):
    describe_keys = ("backend", "min_points", "fpfh.", "matching.num_superpoints")

    def __init__(self, config):
        self.cfg = config.fpfh
        self.num_superpoints = config.matching.num_superpoints

    def _in_range(self, points: torch.Tensor) -> torch.Tensor:
        xyz = points[:, :3].detach().cpu().to(torch.float64)
        if self.cfg.max_range > 0:
            xyz = xyz[torch.linalg.norm(xyz, dim=1) <= self.cfg.max_range]
        return xyz

    @property
    def describe_margin(self) -> float | None:
        # A histogram sums its neighbours' SPFH (feature_radius), each of which reads its own
        # neighbours (feature_radius) and their normals (normal_radius). A range limit is about
        # the sensor, which a map piece has not: such a recipe describes whole clouds only.
        if self.cfg.max_range > 0:
            return None
        return 2.0 * self.cfg.feature_radius + self.cfg.normal_radius

    def dense_voxels(self, points: torch.Tensor) -> torch.Tensor:
        """The voxel means (float64, CPU) that describe() keeps as dense points."""
        xyz = self._in_range(points)
        if self.cfg.implementation == "open3d":
            return torch.from_numpy(open3d_voxel_means(xyz.numpy(), self.cfg.voxel_size))
        return voxel_downsample(xyz, self.cfg.voxel_size)[0]

    def dense_features(self, voxels: torch.Tensor) -> torch.Tensor:
        """L2-normalised FPFH of every dense point. Points whose neighbourhood was empty get an
        all-zero histogram: after normalisation they stay zero and match nothing (score 0)."""
        return torch.nn.functional.normalize(torch.from_numpy(compute_fpfh(voxels.numpy(), self.cfg)), dim=1)

    def superpoint_index(self, voxels: torch.Tensor) -> torch.Tensor:
        num = min(self.num_superpoints, voxels.shape[0])
        if self.cfg.implementation == "open3d":
            return torch.from_numpy(open3d_fps_index(voxels.numpy(), num))
        return farthest_point_sampling(voxels.to(torch.float32), num)

    def fine_points(self, points: torch.Tensor) -> torch.Tensor:
        """The voxel means describe() keeps as dense_points, without normals, FPFH or FPS."""
        return self.dense_voxels(points).to(torch.float32).to(points.device)

    def describe(self, points: torch.Tensor, *, superpoints: bool = True, dense_features: bool = True) -> Descriptors:
        down = self.dense_voxels(points)
        index = self.superpoint_index(down) if superpoints else None
        dense = self.dense_features(down) if dense_features or index is None else None
        if index is None:  # every voxel point is a superpoint
            return dense_descriptors(down, dense, torch.arange(down.shape[0]), points.shape[0], points.device)
        if dense is not None:
            return dense_descriptors(down, dense, index, points.shape[0], points.device)
        # The superpoints' histograms only: a registration's source reads no others.
        feats = torch.nn.functional.normalize(torch.from_numpy(compute_fpfh(down.numpy(), self.cfg, index.numpy())),
                                              dim=1)
        return Descriptors(
            points=down[index].to(torch.float32).to(points.device),
            features=feats.to(points.device),
            num_input_points=int(points.shape[0]),
            extras={"dense_points": down.to(torch.float32).to(points.device)},
        )
