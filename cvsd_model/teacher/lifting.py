"""Visual feature lifting (paper, Stage 1, Eq. 1-2): DINOv2 feature maps onto LiDAR points.

For camera v with LiDAR-to-camera rotation R_v, translation t_v and intrinsics K_v:

    q = R_v p + t_v,     u = pi(K_v q)   (perspective division by the third coordinate)

A point is visible in v when its depth q_z lies in [z_min, z_max] (paper: 0.5 m and 120 m) and
u falls inside the image. Its teacher feature is the bilinear sample of v's feature map at u,
averaged over every view that sees it; I is the set of points seen at least once.

Pixel-centre convention (OpenCV's, which the KITTI and nuScenes calibrations use): integer
pixel coordinates are pixel centres, so an image of width W and height H covers the
continuous range u in [-0.5, W - 0.5), v in [-0.5, H - 0.5), and that is what "inside the
image" means here. A feature map of w x h cells (DINOv2: one per 14 x 14 patch of the resized
image) divides the same extent evenly: cell j covers u in [j W/w - 0.5, (j + 1) W/w - 0.5) and
its feature sits at the cell centre, u = (j + 0.5) W/w - 0.5. In feature-grid units

    g_x = (u + 0.5) w / W - 0.5,     g_y = (v + 0.5) h / H - 0.5,

which is `grid_sample(..., align_corners=False)` at normalised x = 2 (u + 0.5) / W - 1. The
same holds through the resize to the teacher's input size (448 x 896): a resize that maps
pixel areas (antialiased bilinear, align_corners=False) keeps normalised coordinates, so the
lifting needs only the stored image's K_v, W, H. Within half a cell of the border the sample is
the border feature (padding_mode="border": no feature is extrapolated).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

#: The paper's visibility depth range in metres (Appendix A): the defaults of the functions
#: below; Stage 1 passes its config's teacher.min_depth / max_depth (config/train/stage1.yaml).
Z_MIN = 0.5
Z_MAX = 120.0


def _as_tensor(x, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def project_points(xyz: torch.Tensor, T_cam_lidar, intrinsics) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) LiDAR points -> (N, 2) pixel coordinates u = pi(K (R p + t)) and (N,) depth q_z.

    Points at or behind the camera plane get finite but meaningless pixels (division by a
    clamped depth); `visible` rejects them by depth.
    """
    T = _as_tensor(T_cam_lidar, xyz)
    K = _as_tensor(intrinsics, xyz)
    q = xyz[:, :3] @ T[:3, :3].T + T[:3, 3]
    depth = q[:, 2]
    homogeneous = q @ K.T
    w = homogeneous[:, 2:3]
    w = torch.where(w.abs() < 1e-9, torch.full_like(w, 1e-9), w)
    return homogeneous[:, :2] / w, depth


def visible(uv: torch.Tensor, depth: torch.Tensor, image_size: tuple[int, int], z_min: float = Z_MIN,
            z_max: float = Z_MAX) -> torch.Tensor:
    """(N,) bool: depth in [z_min, z_max] and u inside the image (pixel-centre convention)."""
    height, width = image_size
    u, v = uv[:, 0], uv[:, 1]
    return ((depth >= z_min) & (depth <= z_max) & (u >= -0.5) & (u < width - 0.5)
            & (v >= -0.5) & (v < height - 0.5))


def sample_feature_map(feature_map: torch.Tensor, uv: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Bilinear samples (P, C) of a (C, h, w) feature map at pixels uv (P, 2) of an H x W image."""
    height, width = image_size
    grid = torch.stack([2.0 * (uv[:, 0] + 0.5) / width - 1.0, 2.0 * (uv[:, 1] + 0.5) / height - 1.0], dim=1)
    grid = grid.to(feature_map.dtype)[None, None]  # (1, 1, P, 2)
    out = F.grid_sample(feature_map[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T  # (P, C)


@dataclass(frozen=True)
class ViewFeatures:
    """One camera's teacher output for lifting: its (C, h, w) map and the stored image's geometry."""

    feature_map: torch.Tensor
    intrinsics: object
    T_cam_lidar: object
    image_size: tuple[int, int]


@dataclass
class LiftedFeatures:
    """Teacher features of the visible points.

    index (|I|,) int64: I, the points seen by at least one view, ascending;
    features (|I|, C) float32: f_i, the mean over the views that see point i;
    view_count (N,) int64: |V_i| for every point (0 outside I).
    """

    index: torch.Tensor
    features: torch.Tensor
    view_count: torch.Tensor


def lift_features(xyz: torch.Tensor, views: Sequence[ViewFeatures], z_min: float = Z_MIN,
                  z_max: float = Z_MAX) -> LiftedFeatures:
    """Eq. (2): f_i = mean over visible views v of F_v(u_i^v), for the points in I.

    Only visible points are sampled and stored (|I| x C, not N x C: 1024-d features of a full
    scan would take 0.5 GB).
    """
    if not views:
        raise ValueError("feature lifting needs at least one camera view")
    xyz = xyz[:, :3].float()
    num = xyz.shape[0]
    channels = int(views[0].feature_map.shape[0])
    view_count = torch.zeros(num, dtype=torch.int64, device=xyz.device)
    seen = []
    for view in views:
        if view.feature_map.dim() != 3 or view.feature_map.shape[0] != channels:
            raise ValueError(f"every view needs a (C={channels}, h, w) feature map, got "
                             f"{tuple(view.feature_map.shape)}")
        uv, depth = project_points(xyz, view.T_cam_lidar, view.intrinsics)
        mask = visible(uv, depth, view.image_size, z_min, z_max)
        rows = torch.nonzero(mask).squeeze(1)
        view_count += mask.to(torch.int64)
        seen.append((rows, uv.index_select(0, rows)))
    index = torch.nonzero(view_count > 0).squeeze(1)
    # Position of every point of I in the output (row lookup), then accumulate each view's samples.
    slot = torch.full((num,), -1, dtype=torch.int64, device=xyz.device)
    slot[index] = torch.arange(index.shape[0], device=xyz.device)
    total = torch.zeros(index.shape[0], channels, dtype=torch.float32, device=xyz.device)
    for view, (rows, uv) in zip(views, seen):
        if rows.numel():
            samples = sample_feature_map(view.feature_map.float().to(xyz.device), uv, view.image_size)
            total.index_add_(0, slot[rows], samples)
    features = total / view_count[index].unsqueeze(1).to(total.dtype)
    return LiftedFeatures(index, features, view_count)
