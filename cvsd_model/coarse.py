"""Coarse pose from scored correspondences when most of them are wrong: a pairwise-consistency
graph instead of random triplets (``coarse.estimator: consistency``; not in the paper, whose
recipe is the 3-point RANSAC of cvsd_model.estimation, ``coarse.estimator: ransac``).

A rigid motion keeps distances, so two correct correspondences i, j satisfy
``| ||s_i - s_j|| - ||t_i - t_j|| | < tau``; wrong ones rarely do, and almost never with many
others at once. With K correspondences of which only k are inliers, 3-point RANSAC needs an
all-inlier triplet, probability about (k / K)^3 per hypothesis: at 1 % inliers, 20,000
hypotheses find one with probability 1 - exp(-0.2) = 18 %. The graph does not sample:

1. compatibility C (K x K, 0/1, zero diagonal) from the length test above;
2. second-order compatibility SC2 = C * (C @ C): for a compatible pair, how many other
   correspondences are compatible with both (SC^2-PCR, Chen et al., CVPR 2022). Inliers form
   a clique, so each inlier pair scores about k - 2; an outlier pair scores by chance only;
3. seeds: the `num_seeds` correspondences with the largest summed SC2 (their clique support);
4. per seed, its `neighbours` partners with the largest SC2 form a consensus set; one weighted
   Kabsch fit per set (weights: SC2 to the seed, 0 for partners not compatible with it);
5. every fit is scored like a RANSAC hypothesis (inliers within `inlier_threshold`, ties by
   summed score), so the result plugs into LGR and verification exactly as RANSAC's does.

Cost: one K x K x K product (K = 1024: 2 GFLOP) and `num_seeds` tiny fits; deterministic.
"""
from __future__ import annotations

import torch

from cvsd_model.estimation import RansacResult, _residuals, distinct_best
from cvsd_model.geometry import make_transform, weighted_kabsch


def compatibility(src: torch.Tensor, tgt: torch.Tensor, threshold: float) -> torch.Tensor:
    """(K, 3), (K, 3) -> (K, K) float 0/1: pairs whose lengths agree within `threshold` [m]."""
    ds = torch.cdist(src, src)
    dt = torch.cdist(tgt, tgt)
    C = ((ds - dt).abs() < threshold).to(torch.float32)
    C.fill_diagonal_(0.0)
    return C


def consistency_graph(
    src: torch.Tensor, tgt: torch.Tensor, *, inlier_threshold: float, compatibility_threshold: float,
    num_seeds: int, neighbours: int, scores: torch.Tensor | None = None, num_best: int = 1,
    distinct_translation: float = 1.0, distinct_rotation_deg: float = 3.0,
) -> RansacResult:
    """Best consensus-set fit (see the module docstring); same result type as ransac_3pt.

    src, tgt (K, 3) matched coordinates, scores (K,) their match scores. Returns the best fit,
    its inliers within `inlier_threshold` and, with num_best > 1, the best mutually distinct
    fits (`candidates`, best first) for verification.
    """
    K = src.shape[0]
    if K < 3:
        raise ValueError(f"the consistency graph needs at least 3 correspondences, got {K}")
    dtype = src.dtype
    if scores is None:
        scores = torch.ones(K, dtype=dtype, device=src.device)
    C = compatibility(src.float(), tgt.float(), compatibility_threshold)
    SC2 = C * (C @ C)
    support = SC2.sum(dim=1)
    seeds = torch.topk(support, min(int(num_seeds), K)).indices
    n = min(int(neighbours), K - 1)
    partner_score, partners = torch.topk(SC2[seeds], n, dim=1)  # (S, n)
    index = torch.cat([seeds[:, None], partners], dim=1)  # (S, n + 1)
    weight = torch.cat([torch.ones_like(partner_score[:, :1]), (partner_score > 0).to(partner_score.dtype)
                        * partner_score / partner_score[:, :1].clamp_min(1.0)], dim=1).to(dtype)
    usable = (weight > 0).sum(dim=1) >= 3
    if not bool(usable.any()):
        usable[:] = True
        weight = torch.ones_like(weight)
    index, weight = index[usable], weight[usable]
    R, t = weighted_kabsch(src[index], tgt[index], weight)
    T = make_transform(R, t)
    inliers = _residuals(T, src, tgt) < inlier_threshold  # (S, K)
    count = inliers.sum(dim=1)
    key = count.to(torch.float64) * (1.0 + float(scores.sum())) + (inliers.to(dtype) * scores[None]).sum(dim=1)
    if num_best > 1:
        candidates = distinct_best(T, key, num_best, distinct_translation, distinct_rotation_deg)
    else:
        candidates = T[int(torch.argmax(key))][None]
    best = candidates[0]
    mask = _residuals(best[None], src, tgt)[0] < inlier_threshold
    return RansacResult(best, int(mask.sum()), mask, candidates)
