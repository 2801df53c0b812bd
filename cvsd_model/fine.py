"""Fine stage after LGR (``fine.enabled``; not in the paper, whose recipe ends at LGR): ICP of
the query's points against the dense target through small_gicp, and the fit's fitness.

Why: LGR fits superpoint (or patch) correspondences. Between a 16-beam query and a 64-beam map
the two clouds' superpoints do not sit on the same physical points, so LGR's fit keeps an
error of about a degree. ICP matches every query point to its nearest map point instead and
removes it. Point-to-plane ICP (``method: PLANE_ICP``) needs normals on the target only, which
suits a sparse query whose own neighbourhoods are lines along its rings; GICP
(``method: GICP``) also estimates query covariances.

Fitness = fraction of query points within ``inlier_distance`` of a target point under a pose:
a correct pose of an overlapping pair scores high, a wrong one low whatever its descriptor
support, so it enters the confidence (cvsd_model.registration). The refined pose replaces the
start only when its fitness is not lower (``accepted``): the stage never trades a pose that
explains the clouds for one that explains them less.

Frames: ``T`` is always T_target_source; points are (N, 3) float64 in their own frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FineResult:
    transform: np.ndarray    # (4, 4) T_target_source after the stage (the start if not accepted)
    fitness: float           # fraction of source points within inlier_distance under `transform`
    rmse: float              # RMS distance [m] of those inliers to their nearest target point
    start_fitness: float     # the same fraction under the start pose
    accepted: bool           # whether the ICP pose replaced the start
    iterations: int          # ICP iterations run
    #: (6, 6) Hessian of the ICP cost at `transform` (small_gicp's H, rotation then translation,
    #: in small_gicp's convention), for a pose covariance; None when the start was kept.
    hessian: np.ndarray | None = None


class FineTarget:
    """The target prepared once for the fine stage: small_gicp cloud, normals / covariances and
    KD-tree of (M, 3) points. Build it for a map once and pass it to every `fine_align`."""

    def __init__(self, points: np.ndarray, cfg):
        import small_gicp

        self.cfg = cfg
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64)[:, :3])
        self.points = pts  # (M, 3): the rows the KD-tree's indices refer to
        self.cloud = small_gicp.PointCloud(pts)
        self.tree = small_gicp.KdTree(self.cloud, num_threads=cfg.num_threads)
        small_gicp.estimate_normals_covariances(self.cloud, self.tree, num_neighbors=cfg.num_neighbors,
                                                num_threads=cfg.num_threads)
        self.size = int(pts.shape[0])


def fitness(source: np.ndarray, target: FineTarget, T: np.ndarray, inlier_distance: float,
            num_threads: int = 1) -> tuple[float, float]:
    """(fraction of source points within inlier_distance of the target under T, their RMS
    distance [m]); (0, inf) for an empty source."""
    if source.shape[0] == 0:
        return 0.0, float("inf")
    moved = source @ T[:3, :3].T + T[:3, 3]
    _, sq = target.tree.batch_nearest_neighbor_search(np.ascontiguousarray(moved), num_threads=num_threads)
    sq = np.asarray(sq, dtype=np.float64)
    inlier = sq < inlier_distance ** 2
    if not inlier.any():
        return 0.0, float("inf")
    return float(inlier.mean()), float(np.sqrt(sq[inlier].mean()))


def fine_align(source_points: np.ndarray, target: FineTarget, T0: np.ndarray, cfg) -> FineResult:
    """ICP (cfg.method) of `source_points` against `target` from T0; keeps T0 unless the result
    explains at least as many source points (fitness) as T0 does."""
    import small_gicp

    src = np.ascontiguousarray(np.asarray(source_points, dtype=np.float64)[:, :3])
    T0 = np.asarray(T0, dtype=np.float64)
    start_fit, start_rmse = fitness(src, target, T0, cfg.inlier_distance, cfg.num_threads)
    source = small_gicp.PointCloud(src)
    if cfg.method == "GICP":
        source_tree = small_gicp.KdTree(source, num_threads=cfg.num_threads)
        small_gicp.estimate_covariances(source, source_tree, num_neighbors=cfg.num_neighbors,
                                        num_threads=cfg.num_threads)
    result = small_gicp.align(
        target.cloud, source, target.tree, init_T_target_source=T0, registration_type=cfg.method,
        max_correspondence_distance=cfg.max_correspondence_distance, num_threads=cfg.num_threads,
        max_iterations=cfg.max_iterations,
    )
    T = np.asarray(result.T_target_source, dtype=np.float64)
    fit, rmse = fitness(src, target, T, cfg.inlier_distance, cfg.num_threads)
    if np.isfinite(T).all() and fit >= start_fit:
        return FineResult(T, fit, rmse, start_fit, True, int(result.iterations),
                          np.asarray(result.H, dtype=np.float64).copy())
    return FineResult(T0, start_fit, start_rmse, start_fit, False, int(result.iterations))


def fitness_confidence(fit: float, midpoint: float, scale: float) -> float:
    """The fine stage's factor of the confidence: sigmoid((fitness - midpoint) / scale)."""
    return float(1.0 / (1.0 + np.exp(-(fit - midpoint) / scale)))
