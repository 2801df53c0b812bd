"""Cheap screening of every submap against a query, so that RANSAC + LGR run only on the best few.

Registering a query against a submap (`Registrator.register`: mutual-NN top-K, 3-point RANSAC,
LGR) costs a fraction of a second; a 1 km x 1 km map has hundreds of overlapping submaps. The
screen scores every submap from the descriptors both sides already have (the query is
described once, the submaps when the map was prepared) and keeps the `keep` best.

Two scores, batched over submaps in torch. Both start the same way: a spread subset of the
query's superpoints (`query_points` rows, evenly strided; FPS order makes any stride well spread)
is matched to each submap's superpoints by cosine similarity: each query row's nearest submap
feature, and whether the pair is mutual (the submap row's nearest query row is that one).

- `method="consistency"` (the default): the `top_matches` most similar mutual pairs are checked
  for geometric agreement, which needs no pose: a rigid motion keeps distances, so two true
  pairs (p_i, q_i), (p_j, q_j) have |p_i - p_j| = |q_i - q_j| up to the superpoints' placement
  noise. The score is the largest number of pairs agreeing within `consistency_m` with one
  anchor pair (plus the anchor); pairs closer than `min_pair_distance_m` on the query side are
  not counted (neighbours agree with any anchor near them and say nothing about the pose).
- `method="mutual"`: the number of mutual pairs with similarity >= `min_similarity`: descriptor
  agreement alone.

On a real KITTI scan cut into tiles (test/test_map_search.py), queries cut from a tile rank it
first with `consistency`; `mutual` does not (FPFH's mutual counts are nearly equal across tiles).
Where most superpoint matches are wrong, as for FPFH against the aggregated map of the simulated
town in docs/benchmarks_history.md (Large maps), the length check counts noise and neither ranks the true
submap reliably; there registration fails too. Both are rotation invariant, so the query's
heading does not matter.

Cost: one (m x n) similarity per submap, i.e. submaps x m x n x D multiply-adds (156 submaps x
256 x 1024 x 33 FPFH bins ~ 1.3 GFLOP), in chunks of `chunk_size` submaps to bound memory, and
a (top_matches x top_matches) distance check per submap. `ScreeningIndex` stacks the submaps'
features and superpoints once per map, so a query pays only the products.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from cvsd_model.descriptors.base import Descriptors

__all__ = ["METHODS", "ScreeningConfig", "ScreeningIndex", "score_submaps", "rank_submaps"]

METHODS = ("consistency", "mutual")


@dataclass(frozen=True)
class ScreeningConfig:
    """How submaps are screened (see the module docstring).

    method:          consistency (mutual pairs that agree in length with one anchor pair; the default) |
                     mutual (count of mutual pairs with similarity >= min_similarity)
    query_points:    query superpoints matched against every submap (an evenly strided subset;
                     all of them when the query has fewer)
    top_matches:     mutual pairs kept per submap for the length check, by similarity
    consistency_m:   [m] two pairs agree when their lengths differ by less than this
    min_pair_distance_m: [m] pairs whose query points are closer than this are not counted
    min_similarity:  cosine similarity a mutual pair needs to count (method mutual)
    chunk_size:      submaps scored per batch (bounds memory: chunk x query_points x superpoints floats)
    """

    method: str = "consistency"
    query_points: int = 256
    top_matches: int = 128
    consistency_m: float = 1.0
    min_pair_distance_m: float = 3.0
    min_similarity: float = 0.9
    chunk_size: int = 32

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"screening method must be one of {', '.join(METHODS)}; got {self.method!r}")
        for name in ("query_points", "top_matches", "chunk_size"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"screening {name} must be an integer >= 1, got {value!r}")
        for name in ("consistency_m", "min_pair_distance_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"screening {name} must be a finite value >= 0 m, got {value}")
        if self.consistency_m <= 0:
            raise ValueError(f"screening consistency_m must be > 0 m, got {self.consistency_m}")
        if not -1.0 <= self.min_similarity <= 1.0:
            raise ValueError(f"screening min_similarity must be in [-1, 1], got {self.min_similarity}")


class ScreeningIndex:
    """The submaps' superpoint features and positions stacked into padded tensors, built once
    per map: features (S, N, D), points (S, N, 3), valid (S, N) with N the largest superpoint
    count (padding has zero features and is never matched)."""

    def __init__(self, submaps: Sequence, device: torch.device | str = "cpu"):
        submaps = list(submaps)
        if not submaps:
            raise ValueError("a screening index needs at least one submap")
        missing = [s.index for s in submaps if s.descriptors is None]
        if missing:
            raise ValueError(f"submaps {missing[:5]} have no descriptors; describe the map first")
        dims = {int(s.descriptors.features.shape[1]) for s in submaps}
        if len(dims) != 1:
            raise ValueError(f"submap descriptors differ in width {sorted(dims)}: one backend per map")
        self.submaps = submaps
        self.device = torch.device(device)
        n = max(len(s.descriptors) for s in submaps)
        d = dims.pop()
        self.features = torch.zeros(len(submaps), n, d, dtype=torch.float32, device=self.device)
        self.points = torch.zeros(len(submaps), n, 3, dtype=torch.float32, device=self.device)
        self.valid = torch.zeros(len(submaps), n, dtype=torch.bool, device=self.device)
        for row, submap in enumerate(submaps):
            desc = submap.descriptors
            k = len(desc)
            self.features[row, :k] = desc.features.to(self.device, torch.float32)
            self.points[row, :k] = desc.points.to(self.device, torch.float32)
            self.valid[row, :k] = True
        self._row = {id(s): row for row, s in enumerate(submaps)}

    def __len__(self) -> int:
        return len(self.submaps)

    def rows(self, submaps: Sequence) -> torch.Tensor:
        """Rows of `submaps` in this index (KeyError for a submap it was not built from)."""
        try:
            return torch.tensor([self._row[id(s)] for s in submaps], dtype=torch.long)
        except KeyError:
            raise KeyError("a submap is not in this screening index (built for another map?)") from None


def _query_subset(query: Descriptors, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    m = len(query)
    if m == 0:
        raise ValueError("the query has no superpoints to screen with")
    index = torch.arange(m) if m <= count else torch.linspace(0, m - 1, count).round().long()
    return (query.features[index].to(torch.float32), query.points[index].to(torch.float32))


def score_submaps(query: Descriptors, index: ScreeningIndex, rows: torch.Tensor | None = None,
                  config: ScreeningConfig = ScreeningConfig()) -> torch.Tensor:
    """(len(rows),) float32 scores of the index's submaps `rows` (all when None); higher = more
    likely the query's place. See the module docstring for the score."""
    rows = torch.arange(len(index)) if rows is None else rows
    q_feat, q_pts = _query_subset(query, config.query_points)
    q_feat, q_pts = q_feat.to(index.device), q_pts.to(index.device)
    m = q_feat.shape[0]
    scores = torch.empty(len(rows), dtype=torch.float32)
    with torch.inference_mode():
        for start in range(0, len(rows), config.chunk_size):
            chunk = rows[start:start + config.chunk_size].to(index.device)
            feats, pts, valid = index.features[chunk], index.points[chunk], index.valid[chunk]
            sim = torch.matmul(feats, q_feat.T).transpose(1, 2)          # (B, m, n), one batched GEMM
            sim = sim.masked_fill(~valid[:, None, :], -2.0)
            best_sim, best_col = sim.max(dim=2)                          # (B, m) query -> submap
            best_row = sim.argmax(dim=1)                                 # (B, n) submap -> query
            mutual = torch.gather(best_row, 1, best_col) == torch.arange(m, device=index.device)[None]
            if config.method == "mutual":
                scores[start:start + len(chunk)] = (mutual & (best_sim >= config.min_similarity)).sum(1).float().cpu()
                continue
            k = min(config.top_matches, m)
            ranked = torch.where(mutual, best_sim, torch.full_like(best_sim, -3.0))
            top_sim, top_q = ranked.topk(k, dim=1)                       # (B, k) query rows
            used = top_sim > -3.0                                        # a real mutual pair
            top_s = torch.gather(best_col, 1, top_q)                     # (B, k) submap rows
            p = q_pts[top_q]                                             # (B, k, 3)
            s = torch.gather(pts, 1, top_s[..., None].expand(-1, -1, 3))  # (B, k, 3)
            dp = torch.cdist(p, p)
            ds = torch.cdist(s, s)
            agree = ((dp - ds).abs() < config.consistency_m) & (dp >= config.min_pair_distance_m)
            agree &= used[:, :, None] & used[:, None, :]
            support = agree.sum(dim=2).max(dim=1).values + used.any(dim=1).long()
            scores[start:start + len(chunk)] = support.float().cpu()
    return scores


def rank_submaps(query: Descriptors, submaps: Sequence, *, keep: int,
                 config: ScreeningConfig = ScreeningConfig(),
                 index: ScreeningIndex | None = None) -> list[tuple[object, float]]:
    """The `keep` best-scoring of `submaps` as (submap, score), best first (ties: lower list
    position first, so the result is deterministic). `index` (built once per map from a
    superset of `submaps`) avoids restacking the submaps' descriptors on every query."""
    if not (isinstance(keep, int) and keep >= 1):
        raise ValueError(f"keep must be an integer >= 1, got {keep!r}")
    submaps = list(submaps)
    if not submaps:
        return []
    if index is None:
        index = ScreeningIndex(submaps, device=query.features.device)
    scores = score_submaps(query, index, index.rows(submaps), config)
    # Stable order: highest score first, earlier position on ties.
    order = sorted(range(len(submaps)), key=lambda k: (-float(scores[k]), k))
    return [(submaps[k], float(scores[k])) for k in order[:keep]]
