"""Voxel downsampling, farthest point sampling and KNN in pure torch (CPU or GPU, batched)."""
from __future__ import annotations

import torch


def voxel_downsample(
    points: torch.Tensor, voxel_size: float, batch_index: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of the points (all columns) in each occupied voxel.

    points: (N, C) with xyz in the first three columns. batch_index: optional (N,) int cloud id,
    so several clouds can be downsampled in one call without their voxels merging.
    Returns (M, C) voxel means and the (N,) inverse index point -> voxel row.
    """
    if points.shape[0] == 0:
        return points.clone(), torch.zeros(0, dtype=torch.long, device=points.device)
    cells = torch.floor(points[:, :3] / voxel_size).to(torch.int64)
    # One int64 key per voxel (21 bits per axis): 1-D unique is far faster than unique(dim=0)
    # on rows. Cells are offset by their minimum so any cloud within 2^21 voxels per axis packs
    # without collisions.
    cells = cells - cells.min(dim=0).values
    if int(cells.max()) >= (1 << 21):
        raise ValueError(f"cloud spans more than {1 << 21} voxels of {voxel_size} m along an axis")
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    if batch_index is None:
        _, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    else:  # no bits left for the cloud id: unique over (cloud, key) rows
        rows = torch.stack([batch_index.to(torch.int64), keys], dim=1)
        _, inverse, counts = torch.unique(rows, dim=0, return_inverse=True, return_counts=True)
    sums = torch.zeros(counts.shape[0], points.shape[1], dtype=points.dtype, device=points.device)
    sums.index_add_(0, inverse, points)
    return sums / counts[:, None].to(points.dtype), inverse


def farthest_point_sampling(
    points: torch.Tensor, num_samples: int, lengths: torch.Tensor | None = None, start: int = 0
) -> torch.Tensor:
    """Indices of `num_samples` points picked greedily, each farthest from those already picked.

    points: (N, 3) or (B, N, 3). lengths: optional (B,) valid counts for padded batches
    (padding is never picked while valid points remain). If a cloud has fewer points than
    `num_samples`, all of its points are returned first and the rest repeat the start index.
    Deterministic: the first pick is index `start`.
    """
    single = points.dim() == 2
    pts = points[None] if single else points
    B, N, _ = pts.shape
    m = int(num_samples)
    device = pts.device
    valid = torch.ones(B, N, dtype=torch.bool, device=device)
    if lengths is not None:
        valid = torch.arange(N, device=device)[None, :] < lengths.to(device)[:, None]
    chosen = torch.empty(B, m, dtype=torch.long, device=device)
    current = torch.full((B,), start, dtype=torch.long, device=device)
    batch = torch.arange(B, device=device)
    # Squared distance of every point to the chosen set. Padding starts (and stays) at -inf so
    # argmax never selects it while a valid point remains. The loop is latency-bound (one small
    # kernel after another), so it reuses its buffers.
    dist = torch.where(valid, float("inf"), float("-inf")).to(pts.dtype)
    # Coordinates as separate (B, N) planes: each step is a handful of small element-wise kernels
    # that stay below torch's intra-op parallel grain for typical clouds, so the loop never pays
    # a thread hand-off per step (which dominates, and explodes when cores are shared).
    x, y, z = (pts[..., c].contiguous() for c in range(3))
    d = torch.empty(B, N, dtype=pts.dtype, device=device)
    tmp = torch.empty(B, N, dtype=pts.dtype, device=device)
    for k in range(m):
        chosen[:, k] = current
        torch.sub(x, x[batch, current][:, None], out=d)
        d.square_()
        torch.sub(y, y[batch, current][:, None], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.sub(z, z[batch, current][:, None], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.minimum(dist, d, out=dist)
        # Points already chosen have distance 0; when everything is chosen argmax returns one of
        # them (duplicate), which only happens when N < num_samples.
        current = torch.argmax(dist, dim=1)
    return chosen[0] if single else chosen


def knn(
    query: torch.Tensor, reference: torch.Tensor, k: int, chunk_size: int = 4096
) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest reference points of each query point (Euclidean).

    query (M, 3) or (B, M, 3); reference (N, 3) or (B, N, 3). Returns (distances, indices), each
    (..., M, k), ascending by distance. Chunked over queries to bound memory.
    """
    single = query.dim() == 2
    q = query[None] if single else query
    r = reference[None] if single else reference
    k = min(int(k), r.shape[1])
    dists, idxs = [], []
    for start in range(0, q.shape[1], chunk_size):
        d = torch.cdist(q[:, start:start + chunk_size], r)
        dd, ii = torch.topk(d, k, dim=-1, largest=False, sorted=True)
        dists.append(dd)
        idxs.append(ii)
    dist = torch.cat(dists, dim=1) if dists else q.new_zeros(q.shape[0], 0, k)
    idx = torch.cat(idxs, dim=1) if idxs else torch.zeros(q.shape[0], 0, k, dtype=torch.long, device=q.device)
    return (dist[0], idx[0]) if single else (dist, idx)
