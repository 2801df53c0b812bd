"""The student's voxels in a Stage-1 frame: which voxel each point falls in, and anchors one per voxel.

The student describes voxels, not points: every point of a voxel gets its voxel's embedding
(CvsdNetwork's point_embeddings). Two consequences for the Stage-1 objective:
- InfoNCE anchors must lie in distinct voxels, in view A and in view B. Two anchors sharing a
  voxel have identical descriptors, yet each is labelled the other's negative: an unsatisfiable
  target that only adds noise. `unique_voxel_anchors` draws at most one anchor per voxel of
  either view.
- A mean over points weighs a voxel by how many points it holds, i.e. near-range structure
  (LiDAR density falls with range squared) dominates; `point_voxels` gives the voxel ids with
  which the loss weighs every voxel equally instead (cvsd_model.losses, `loss.average`).

Voxel ids come from the network's own voxelizer (cvsd_model.backbone.voxelization.voxelize,
absolute cells floor(xyz / voxel_size)), so they are exactly the voxels the student sees.
"""
from __future__ import annotations

import numpy as np
import torch

from cvsd_model.backbone.voxelization import voxelize


def point_voxels(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) int64 id in [0, V) of the network voxel that holds each of the (N, 3) points."""
    xyz = torch.from_numpy(np.ascontiguousarray(xyz[:, :3], dtype=np.float32))
    return voxelize(xyz, xyz.new_zeros((xyz.shape[0], 0)), voxel_size).point_to_voxel.numpy()


def unique_voxel_anchors(voxel_a: np.ndarray, voxel_b: np.ndarray, count: int,
                         rng: np.random.Generator) -> np.ndarray:
    """Up to `count` point indices, ascending, no two in one voxel of view A or of view B.

    voxel_a, voxel_b (N,): each point's voxel id in the two views (index-aligned points).
    Each voxel of A contributes one random point; where several of those share a voxel of B,
    one of them is kept at random; then `count` of the rest are taken at random (all of them
    when fewer remain).
    """
    voxel_a, voxel_b = np.asarray(voxel_a), np.asarray(voxel_b)
    if voxel_a.shape != voxel_b.shape or voxel_a.ndim != 1:
        raise ValueError(f"voxel_a and voxel_b must be (N,) arrays of one length, got "
                         f"{voxel_a.shape} and {voxel_b.shape}")
    order = rng.permutation(voxel_a.shape[0])
    # np.unique's return_index is the first occurrence: in a random order, a random point.
    _, first = np.unique(voxel_a[order], return_index=True)
    candidates = order[np.sort(first)]
    _, first = np.unique(voxel_b[candidates], return_index=True)
    candidates = candidates[np.sort(first)]  # still in random order
    return np.sort(candidates[:count])
