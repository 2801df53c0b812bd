"""Descriptor matching: cosine similarity, mutual nearest neighbours, top-K by score.

The paper's score of a candidate pair k is s_k = ReLU(C_{i_k j_k}) * w_k with C the cosine
similarity of the superpoint descriptors and w_k the confidence-head weight (1 without one).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from cvsd_model.sampling import knn


@dataclass
class Correspondences:
    source_index: torch.Tensor  # (K,) rows of the source superpoints
    target_index: torch.Tensor  # (K,) rows of the target superpoints
    similarity: torch.Tensor    # (K,) cosine similarity C
    score: torch.Tensor         # (K,) s = ReLU(C) * w

    def __len__(self) -> int:
        return int(self.source_index.shape[0])


def cosine_similarity(source_features: torch.Tensor, target_features: torch.Tensor) -> torch.Tensor:
    """(M, D), (N, D) -> (M, N) cosine similarity (rows normalised here, so any scale works)."""
    a = torch.nn.functional.normalize(source_features, dim=-1)
    b = torch.nn.functional.normalize(target_features, dim=-1)
    return a @ b.transpose(-1, -2)


def mutual_nearest_neighbours(similarity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs (i, j) where j is i's best match and i is j's best match. Returns index tensors."""
    best_target = similarity.argmax(dim=1)  # (M,)
    # Only the columns some row picked can close a mutual pair: the column argmax runs on those
    # (the same first-maximum rule as similarity.argmax(dim=0), so the same pairs), which for a
    # dense target (N >> M) skips most of the strided column scan.
    columns, slot = torch.unique(best_target, return_inverse=True)
    best_source = similarity[:, columns].argmax(dim=0)  # (C,)
    source_index = torch.arange(similarity.shape[0], device=similarity.device)
    mutual = best_source[slot] == source_index
    return source_index[mutual], best_target[mutual]


def nearest_neighbours(similarity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each source row with its best target column (no mutual check)."""
    return torch.arange(similarity.shape[0], device=similarity.device), similarity.argmax(dim=1)


#: Similarity entries computed at once (16 MB of float32). A whole (M, N) matrix against a dense
#: target (2048 x 40k, 330 MB) is fresh memory on every call, and its page faults cost more than
#: the product itself; blocks this size are reused by the allocator (the match stage of
#: `bench/registration.py --profile`, 16-beam KITTI pair: 0.190 s whole, 0.100 s in blocks).
SIMILARITY_BLOCK = 4 * 2**20


def best_matches(source_features: torch.Tensor, target_features: torch.Tensor,
                 mutual: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(source rows, target rows, their cosine similarity) of the nearest-neighbour pairs in
    descriptor space: every source row's best target, kept where that target's best source is
    the row (mutual; when fewer than 3 such pairs exist, every row's best: no pose fits
    otherwise). The rule of mutual_nearest_neighbours(cosine_similarity(...)) without the whole
    matrix: source rows in blocks, then the product of the picked target rows only (the two
    products may round a near-tie differently from one whole matrix). The pairs' similarities
    are recomputed from the rows, so they carry gradients (Stage 2)."""
    a = torch.nn.functional.normalize(source_features, dim=-1)
    b = torch.nn.functional.normalize(target_features, dim=-1)
    if a.shape[0] == 0 or b.shape[0] == 0:  # no pairs; register() reports too few correspondences
        empty = torch.zeros(0, dtype=torch.long, device=a.device)
        return empty, empty, a.new_zeros(0)
    rows = max(1, SIMILARITY_BLOCK // max(1, b.shape[0]))
    with torch.no_grad():
        a_, b_ = a.detach(), b.detach()
        best_target = torch.cat([(a_[i:i + rows] @ b_.T).argmax(dim=1) for i in range(0, a_.shape[0], rows)])
        source_index = torch.arange(a_.shape[0], device=a_.device)
        if mutual:
            columns, slot = torch.unique(best_target, return_inverse=True)
            best_source = (b_[columns] @ a_.T).argmax(dim=1)
            keep = best_source[slot] == source_index
            if int(keep.sum()) >= 3:
                source_index, best_target = source_index[keep], best_target[keep]
    similarity = (a[source_index] * b[best_target]).sum(dim=-1)
    return source_index, best_target, similarity


def select_top_k(
    source_index: torch.Tensor, target_index: torch.Tensor, similarity: torch.Tensor,
    weights: torch.Tensor, k: int,
) -> Correspondences:
    """Keep the k candidate pairs with the largest s = ReLU(C) * w (all of them if fewer)."""
    score = torch.relu(similarity) * weights
    k = min(int(k), int(score.shape[0]))
    order = torch.topk(score, k, largest=True, sorted=True).indices
    return Correspondences(source_index[order], target_index[order], similarity[order], score[order])


def match_descriptors(source, target, top_k: int, mutual: bool, weight_fn) -> Correspondences:
    """The top-K superpoint correspondences by s = ReLU(C) * w between two Descriptors.

    Candidates are mutual nearest neighbours in descriptor space (every source row's best
    match when `mutual` is false, or when fewer than 3 mutual pairs exist: no pose fits
    otherwise); w comes from `weight_fn(source, target, src_idx, tgt_idx)` (a backend's
    correspondence_weights). Inference (Registrator.match) and Stage-2 training call this.
    """
    source_index, target_index, similarity = best_matches(source.features, target.features, mutual)
    weights = weight_fn(source, target, source_index, target_index)
    return select_top_k(source_index, target_index, similarity, weights, top_k)


def expand_to_patches(
    source_points: torch.Tensor, source_features: torch.Tensor,
    target_points: torch.Tensor, target_features: torch.Tensor,
    source_centres: torch.Tensor, target_centres: torch.Tensor, centre_scores: torch.Tensor,
    patch_size: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense correspondences inside matched superpoint patches (GeoTransformer's fine stage).

    Each matched superpoint pair (c_s, c_t) owns the `patch_size` dense points nearest to c_s in
    the source and to c_t in the target. Inside each patch pair, points are matched by mutual
    nearest neighbour in descriptor space and scored ReLU(C) * s_centre. The superpoints of the
    two clouds are sampled independently, so a superpoint pair is only as precise as the
    superpoint spacing; the dense pairs are as precise as the dense points.
    Returns (source_xyz (P, 3), target_xyz (P, 3), scores (P,)).
    """
    _, src_nn = knn(source_centres, source_points, patch_size)  # (K, k)
    _, tgt_nn = knn(target_centres, target_points, patch_size)
    fs = torch.nn.functional.normalize(source_features[src_nn], dim=-1)  # (K, k, D)
    ft = torch.nn.functional.normalize(target_features[tgt_nn], dim=-1)
    sim = fs @ ft.transpose(-1, -2)  # (K, k, k)
    best_t = sim.argmax(dim=2)  # (K, k)
    best_s = sim.argmax(dim=1)  # (K, k)
    rows = torch.arange(src_nn.shape[1], device=sim.device)[None].expand_as(best_t)
    mutual = torch.gather(best_s, 1, best_t) == rows
    patch, row = torch.nonzero(mutual, as_tuple=True)
    col = best_t[patch, row]
    scores = torch.relu(sim[patch, row, col]) * centre_scores[patch]
    return source_points[src_nn[patch, row]], target_points[tgt_nn[patch, col]], scores
