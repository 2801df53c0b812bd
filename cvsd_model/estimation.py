"""Pose estimation from scored correspondences: vectorised 3-point RANSAC, then LGR.

Both operate on matched coordinates src (K, 3) -> tgt (K, 3) with scores (K,).
`overlap_fraction` scores a pose by the clouds themselves, for choosing among several refined
RANSAC hypotheses (not part of the paper's recipe, which refines only the best one).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cvsd_model.geometry import make_transform, rotation_error_deg, weighted_kabsch


@dataclass
class RansacResult:
    transform: torch.Tensor  # (4, 4) best hypothesis T_target_source
    num_inliers: int         # its support within the threshold
    inlier_mask: torch.Tensor  # (K,) bool
    # (B, 4, 4) the best `num_best` mutually distinct hypotheses, best first ([0] = transform)
    candidates: torch.Tensor | None = None


def _residuals(T: torch.Tensor, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
    """||R s + t - t_k|| for (H, 4, 4) hypotheses against (K, 3) pairs -> (H, K)."""
    moved = src[None] @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
    return torch.linalg.norm(moved - tgt[None], dim=-1)


def ransac_3pt(
    src: torch.Tensor, tgt: torch.Tensor, *, num_hypotheses: int, inlier_threshold: float,
    scores: torch.Tensor | None = None, seed: int = 0, chunk_size: int = 4096,
    num_best: int = 1, distinct_translation: float = 1.0, distinct_rotation_deg: float = 3.0,
) -> RansacResult:
    """Best of `num_hypotheses` rigid fits to random correspondence triplets.

    Every hypothesis is a Kabsch fit to 3 distinct correspondences drawn uniformly with a seeded
    generator (the same inputs and seed give the same answer on any device); hypotheses are
    scored in chunks, all at once within a chunk. Support = number of correspondences with
    residual < inlier_threshold; ties are broken by the larger summed score of the inliers.
    With num_best > 1, `candidates` also holds the best hypotheses that differ from every better
    one by more than distinct_translation [m] or distinct_rotation_deg (see `distinct_best`).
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

    transforms, keys = [], []
    for start in range(0, s_tri.shape[0], chunk_size):
        R, t = weighted_kabsch(s_tri[start:start + chunk_size], t_tri[start:start + chunk_size])
        T = make_transform(R, t)
        inliers = _residuals(T, src, tgt) < inlier_threshold  # (H, K)
        count = inliers.sum(dim=1)
        support = (inliers.to(dtype) * scores[None]).sum(dim=1)
        # Lexicographic (count, support): count dominates, support breaks ties.
        key = count.to(torch.float64) * (1.0 + float(scores.sum())) + support.to(torch.float64)
        if num_best > 1:  # every hypothesis is a candidate: keep them all (H x 16 numbers)
            transforms.append(T)
            keys.append(key)
        else:  # only the best of each chunk can win
            j = int(torch.argmax(key))
            transforms.append(T[j:j + 1])
            keys.append(key[j:j + 1])
    transforms, keys = torch.cat(transforms), torch.cat(keys)
    if num_best > 1:
        candidates = distinct_best(transforms, keys, num_best, distinct_translation, distinct_rotation_deg)
    else:
        candidates = transforms[int(torch.argmax(keys))][None]
    best_T = candidates[0]
    residual = _residuals(best_T[None], src, tgt)[0]
    mask = residual < inlier_threshold
    return RansacResult(best_T, int(mask.sum()), mask, candidates)


def distinct_best(
    transforms: torch.Tensor, keys: torch.Tensor, num_best: int, min_translation: float, min_rotation_deg: float,
) -> torch.Tensor:
    """Greedy non-maximum suppression over poses: the best-keyed transform, then the best one
    that differs from it by more than min_translation [m] or min_rotation_deg, and so on.
    (H, 4, 4), (H,) -> (B, 4, 4) with B <= num_best, best first."""
    alive = torch.ones(keys.shape[0], dtype=torch.bool, device=keys.device)
    chosen = []
    for _ in range(num_best):
        if not bool(alive.any()):
            break
        j = int(torch.argmax(torch.where(alive, keys, torch.full_like(keys, -torch.inf))))
        chosen.append(transforms[j])
        near = (torch.linalg.norm(transforms[:, :3, 3] - transforms[j, :3, 3], dim=-1) <= min_translation) & (
            rotation_error_deg(transforms[:, :3, :3], transforms[j, :3, :3].expand_as(transforms[:, :3, :3]))
            <= min_rotation_deg
        )
        alive &= ~near
    return torch.stack(chosen)


def _cell_keys(points: torch.Tensor, cell_size: float) -> torch.Tensor:
    """One int64 key per point's cell of edge cell_size; cells beyond +-2^20 of the origin
    (314 km at 0.3 m) are clamped to the border, so they collide rather than wrap."""
    cells = torch.floor(points / cell_size).to(torch.int64).clamp(-(1 << 20), (1 << 20) - 1) + (1 << 20)
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


def overlap_fraction(
    source: torch.Tensor, target: torch.Tensor, transforms: torch.Tensor, cell_size: float,
) -> torch.Tensor:
    """Fraction of source points that land in a cell (edge cell_size) occupied by the target.

    source (N, 3), target (M, 3), transforms (B, 4, 4) T_target_source -> (B,) in [0, 1].
    Unlike an inlier count over descriptor matches, it looks at every point, so a pose that
    aligns a few well-matched structures but leaves the rest of the overlap apart scores low.
    """
    occupied = torch.unique(_cell_keys(target, cell_size))  # sorted
    out = []
    for T in transforms:
        keys = _cell_keys(source @ T[:3, :3].T.to(source.dtype) + T[:3, 3].to(source.dtype), cell_size)
        pos = torch.searchsorted(occupied, keys).clamp_max(occupied.shape[0] - 1)
        out.append((occupied[pos] == keys).to(torch.float64).mean())
    return torch.stack(out)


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
