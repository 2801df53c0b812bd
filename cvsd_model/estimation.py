"""Pose estimation from scored correspondences: vectorised 3-point RANSAC, then LGR.

Both operate on matched coordinates src (K, 3) -> tgt (K, 3) with scores (K,).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cvsd_model.geometry import make_transform, weighted_kabsch


@dataclass
class RansacResult:
    transform: torch.Tensor  # (4, 4) best hypothesis T_target_source
    num_inliers: int         # its support within the threshold
    inlier_mask: torch.Tensor  # (K,) bool


def _residuals(T: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """||R s + t - t_k|| for (H, 4, 4) hypotheses against (K, 3) pairs -> (H, K)."""
    moved = src[None] @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
    return torch.linalg.norm(moved - tgt[None], dim=-1)


def ransac_3pt(
    src: torch.Tensor, tgt: torch.Tensor, *, num_hypotheses: int, inlier_threshold: float,
    scores: torch.Tensor | None = None, seed: int = 0, chunk_size: int = 4096,
) -> RansacResult:
    """Best of `num_hypotheses` rigid fits to random correspondence triplets.

    Every hypothesis is a Kabsch fit to 3 distinct correspondences drawn uniformly with a seeded
    generator (the same inputs and seed give the same answer on any device); hypotheses are
    scored in chunks, all at once within a chunk. Support = number of correspondences with
    residual < inlier_threshold; ties are broken by the larger summed score of the inliers.
    """
    K = src.shape[0]
    if K < 3:
        raise ValueError(f"RANSAC needs at least 3 correspondences, got {K}")
    device, dtype = src.device, src.dtype
    if scores is None:
        scores = torch.ones(K, dtype=dtype, device=device)
    generator = torch.Generator(device="cpu").manual_seed(int(seed))
    # Three distinct indices per hypothesis: the first uniform, then offsets that skip the
    # indices already taken (uniform over distinct triplets, no rejection loop).
    i0 = torch.randint(0, K, (num_hypotheses,), generator=generator)
    i1 = (i0 + 1 + torch.randint(0, K - 1, (num_hypotheses,), generator=generator)) % K
    r2 = torch.randint(0, K - 2, (num_hypotheses,), generator=generator)
    lo, hi = torch.minimum(i0, i1), torch.maximum(i0, i1)
    i2 = r2 + (r2 >= lo).long()
    i2 = i2 + (i2 >= hi).long()
    triplets = torch.stack([i0, i1, i2], dim=1).to(device)

    # A rigid motion preserves distances, so if all three samples of a hypothesis are inliers
    # (residual < delta) each of its edges changes length by < 2 delta. Triplets failing that are
    # dropped before the Kabsch fit: lossless for every hypothesis that could be supported by its
    # own samples, and it skips most of the work when outliers dominate.
    s_tri, t_tri = src[triplets], tgt[triplets]  # (H, 3, 3)
    edge = [(0, 1), (1, 2), (0, 2)]
    consistent = torch.ones(num_hypotheses, dtype=torch.bool, device=device)
    for a, b in edge:
        ls = torch.linalg.norm(s_tri[:, a] - s_tri[:, b], dim=-1)
        lt = torch.linalg.norm(t_tri[:, a] - t_tri[:, b], dim=-1)
        consistent &= (ls - lt).abs() < 2.0 * inlier_threshold
    if not bool(consistent.any()):
        consistent[:] = True  # nothing is consistent: score them all rather than none
    s_tri, t_tri = s_tri[consistent], t_tri[consistent]

    best_T, best_key = None, None
    for start in range(0, s_tri.shape[0], chunk_size):
        R, t = weighted_kabsch(s_tri[start:start + chunk_size], t_tri[start:start + chunk_size])
        T = make_transform(R, t)
        inliers = _residuals(T, src, tgt) < inlier_threshold  # (H, K)
        count = inliers.sum(dim=1)
        support = (inliers.to(dtype) * scores[None]).sum(dim=1)
        # Lexicographic (count, support): count dominates, support breaks ties.
        key = count.to(torch.float64) * (1.0 + float(scores.sum())) + support.to(torch.float64)
        j = int(torch.argmax(key))
        if best_key is None or key[j] > best_key:
            best_key, best_T = key[j], T[j]
    residual = _residuals(best_T[None], src, tgt)[0]
    mask = residual < inlier_threshold
    return RansacResult(best_T, int(mask.sum()), mask)


def local_geometric_refinement(
    src: torch.Tensor, tgt: torch.Tensor, scores: torch.Tensor, initial: torch.Tensor, *,
    iterations: int, inlier_threshold: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GeoTransformer's LGR: repeat {weights = scores * [residual < threshold]; weighted Kabsch}.

    Returns the refined (4, 4) transform and the final inlier mask (K,). Stops early when the
    inlier set no longer changes; keeps the current pose if a step would leave < 3 inliers.
    """
    T = initial
    mask = _residuals(T[None], src, tgt)[0] < inlier_threshold
    for _ in range(iterations):
        if int(mask.sum()) < 3:
            break
        R, t = weighted_kabsch(src, tgt, scores * mask.to(scores.dtype))
        T = make_transform(R, t)
        new_mask = _residuals(T[None], src, tgt)[0] < inlier_threshold
        if torch.equal(new_mask, mask):
            break
        mask = new_mask
    return T, mask
