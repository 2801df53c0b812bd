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

from cvsd_model.descriptors.base import DescriptorBackend, Descriptors, register_backend
from cvsd_model.sampling import farthest_point_sampling, voxel_downsample


def compute_fpfh(xyz: np.ndarray, cfg) -> np.ndarray:
    """(N, 3) float64 -> (N, 33) float32 FPFH histograms (Open3D, hybrid radius/KNN search)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius, max_nn=cfg.normal_max_nn))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.feature_radius, max_nn=cfg.feature_max_nn)
    )
    return np.asarray(feature.data, dtype=np.float32).T


def open3d_voxels_and_fps(xyz: np.ndarray, voxel_size: float, num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Open3D's voxel-grid means and farthest point sampling (C++; `fpfh.implementation: open3d`).

    (N, 3) float64 -> the voxel points (V, 3) float64 and the indices (S,) int64 of
    min(num_samples, V) of them picked by FPS from index 0, the rule of
    cvsd_model.sampling.farthest_point_sampling. Open3D returns the picked points, not their
    indices; each is found back in the voxel points by an exact nearest-neighbour look-up.
    """
    from scipy.spatial import cKDTree

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz)))
    down = np.asarray(pcd.voxel_down_sample(voxel_size).points)
    num = min(int(num_samples), down.shape[0])
    picked = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(down))
                        .farthest_point_down_sample(num).points)
    _, index = cKDTree(down).query(picked)
    return down, np.asarray(index, dtype=np.int64)


@register_backend("fpfh")
class FpfhBackend(DescriptorBackend):
    def __init__(self, config):
        self.cfg = config.fpfh
        self.num_superpoints = config.matching.num_superpoints

    def describe(self, points: torch.Tensor) -> Descriptors:
        xyz = points[:, :3].detach().cpu().to(torch.float64)
        if self.cfg.max_range > 0:
            xyz = xyz[torch.linalg.norm(xyz, dim=1) <= self.cfg.max_range]
        num = min(self.num_superpoints, xyz.shape[0])
        if self.cfg.implementation == "open3d":
            down, index = open3d_voxels_and_fps(xyz.numpy(), self.cfg.voxel_size, num)
            down, index = torch.from_numpy(down), torch.from_numpy(index)
        else:
            down, _ = voxel_downsample(xyz, self.cfg.voxel_size)
        features = torch.from_numpy(compute_fpfh(down.numpy(), self.cfg))
        if self.cfg.implementation != "open3d":
            index = farthest_point_sampling(down.to(torch.float32), min(self.num_superpoints, down.shape[0]))
        feats = torch.nn.functional.normalize(features[index], dim=1)
        # Points whose neighbourhood was empty get an all-zero histogram: after normalisation
        # they stay zero and match nothing (cosine 0 -> score 0).
        return Descriptors(
            points=down[index].to(torch.float32).to(points.device),
            features=feats.to(points.device),
            num_input_points=int(points.shape[0]),
            extras={
                "dense_points": down.to(torch.float32).to(points.device),
                "dense_features": torch.nn.functional.normalize(features, dim=1).to(points.device),
            },
        )
