"""The network's own input stage: intensity normalisation and voxelisation.

Kept inside the backbone (and stored with a checkpoint's config) so that training and
inference cannot drift apart: whatever calls the network hands it raw x, y, z, intensity.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cvsd_model.backbone.sparse_conv import MAX_GRID_COORDINATE

#: How raw intensity becomes a [0, 1] input channel.
#: - "auto": per cloud, from the largest value: <= 1 is taken as already in [0, 1] (KITTI
#:   reflectance), <= 255 as 8-bit (Velodyne / Ouster / nuScenes), <= 65535 as 16-bit, beyond
#:   that divided by the maximum. An all-zero channel (the Livox sample) stays zero. Caveat: an
#:   8-bit sensor whose every value happens to be 0 or 1 would be read as [0, 1]; name the rule
#:   when the sensor is known.
#: - "scale": divide by a fixed `intensity_scale` (e.g. 255 for a known 8-bit sensor).
#: - "zero": drop intensity (all zeros), for sensors whose intensity means nothing comparable.
#: Every rule clamps the result to [0, 1].
INTENSITY_RULES = ("auto", "scale", "zero")

#: What the three coordinate input channels hold (`PTv3Config.coord_feature`).
#: - "absolute" (default): raw x, y, z in metres, in the frame the cloud arrives in (the
#:   sensor's, for a scan), as Pointcept's outdoor PTv3 configs feed "coord": with intensity,
#:   the paper's 4 input channels. Keeps absolute position, height above the sensor in
#:   particular; not translation-invariant.
#: - "voxel_offset": the point's offset from its voxel centre in voxel units, in [-0.5, 0.5].
#:   Translation-invariant (a shift by whole voxels changes nothing), but drops absolute
#:   position and height, which only the voxel layout then carries. Kept for checkpoints
#:   trained with it (their config records the choice).
COORD_FEATURES = ("absolute", "voxel_offset")


def normalize_intensity(intensity: torch.Tensor, batch: torch.Tensor | None = None, rule: str = "auto",
                        scale: float = 255.0) -> torch.Tensor:
    """(N,) raw intensity -> (N,) in [0, 1] by `rule` (see INTENSITY_RULES); per cloud for "auto"."""
    if rule == "zero":
        return torch.zeros_like(intensity)
    if rule == "scale":
        if not scale > 0:
            raise ValueError(f"intensity_scale must be > 0, got {scale}")
        return (intensity / scale).clamp(0.0, 1.0)
    if rule != "auto":
        raise ValueError(f"unknown intensity rule {rule!r}; known: {', '.join(INTENSITY_RULES)}")
    if intensity.numel() == 0:
        return intensity.clone()
    if batch is None:
        peak = intensity.max().reshape(1)
        batch = torch.zeros(intensity.shape[0], dtype=torch.int64, device=intensity.device)
    else:
        count = int(batch.max()) + 1
        peak = torch.full((count,), float("-inf"), dtype=intensity.dtype, device=intensity.device)
        peak = peak.scatter_reduce(0, batch, intensity, reduce="amax", include_self=True)
    divisor = torch.where(peak <= 1.0, torch.ones_like(peak),
                          torch.where(peak <= 255.0, torch.full_like(peak, 255.0),
                                      torch.where(peak <= 65535.0, torch.full_like(peak, 65535.0), peak)))
    return (intensity / divisor[batch]).clamp(0.0, 1.0)


@dataclass
class VoxelGrid:
    """Occupied voxels of a batch of clouds, in ascending (cloud, x, y, z) order.

    grid:           (V, 3) int64 voxel coordinates, shifted per cloud so its minimum is 0
                    (PTv3/Pointcept do the same; the serialization curves need coordinates >= 0).
    origin:         (B, 3) int64 absolute voxel index of each cloud's grid origin
                    (absolute voxel = grid + origin[batch]; absolute voxel = floor(xyz / size)).
    batch:          (V,) int64 cloud id.
    point_to_voxel: (N,) int64 voxel row of each input point.
    centroid:       (V, 3) mean position of the voxel's points, in metres.
    features:       (V, C) mean of the points' input features.
    voxel_size:     edge length in metres.
    """

    grid: torch.Tensor
    origin: torch.Tensor
    batch: torch.Tensor
    point_to_voxel: torch.Tensor
    centroid: torch.Tensor
    features: torch.Tensor
    voxel_size: float

    @property
    def num_voxels(self) -> int:
        return int(self.grid.shape[0])

    @property
    def num_clouds(self) -> int:
        return int(self.origin.shape[0])


def voxelize(xyz: torch.Tensor, features: torch.Tensor, voxel_size: float,
             batch: torch.Tensor | None = None) -> VoxelGrid:
    """Group points into voxels of `voxel_size` and average their features.

    xyz (N, 3) metres, features (N, C), batch (N,) cloud ids in [0, B) (None: one cloud).
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    device = xyz.device
    num = xyz.shape[0]
    if batch is None:
        batch = torch.zeros(num, dtype=torch.int64, device=device)
    batch = batch.to(torch.int64)
    num_clouds = int(batch.max()) + 1 if num else 0
    absolute = torch.floor(xyz / voxel_size).to(torch.int64)
    origin = torch.zeros(num_clouds, 3, dtype=torch.int64, device=device)
    if num:
        origin = torch.full((num_clouds, 3), torch.iinfo(torch.int64).max, dtype=torch.int64, device=device)
        origin = origin.scatter_reduce(0, batch[:, None].expand(-1, 3), absolute, reduce="amin")
    grid = absolute - origin[batch]
    # One int64 key per point, ascending in (cloud, x, y, z): torch.unique sorts the keys, so the
    # voxels come out in that order (the hash table and serialization do not rely on it, but
    # a canonical order makes outputs independent of the input point order).
    extent = int(grid.max()) + 1 if num else 1
    if extent > MAX_GRID_COORDINATE + 1:
        raise ValueError(
            f"the cloud spans {extent} voxels of {voxel_size} m along one axis; at most "
            f"{MAX_GRID_COORDINATE + 1} are supported (crop far points or use a larger voxel size)"
        )
    key = ((batch * (1 << 16) + grid[:, 0]) * (1 << 16) + grid[:, 1]) * (1 << 16) + grid[:, 2]
    unique_keys, point_to_voxel, counts = torch.unique(key, sorted=True, return_inverse=True,
                                                       return_counts=True)
    num_voxels = unique_keys.shape[0]
    voxel_grid = torch.stack([(unique_keys >> 32) & 0xFFFF, (unique_keys >> 16) & 0xFFFF,
                              unique_keys & 0xFFFF], dim=1)
    voxel_batch = unique_keys >> 48
    weight = (1.0 / counts.to(xyz.dtype))[:, None]
    centroid = torch.zeros(num_voxels, 3, dtype=xyz.dtype, device=device).index_add_(0, point_to_voxel, xyz)
    mean_features = torch.zeros(num_voxels, features.shape[1], dtype=features.dtype, device=device)
    mean_features.index_add_(0, point_to_voxel, features)
    return VoxelGrid(voxel_grid, origin, voxel_batch, point_to_voxel, centroid * weight,
                     mean_features * weight.to(features.dtype), float(voxel_size))
