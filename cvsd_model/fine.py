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

from dataclasses import dataclass, replace

import numpy as np


#: Below this share of source points within inlier_distance of the target at the start pose,
#: fine_align keeps the start without running ICP.
MIN_START_FITNESS = 0.02
#: ICP runs on the source points within this many max_correspondence_distance of the target at
#: the start pose (see fine_align).
NEAR_FACTOR = 3.0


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
    KD-tree of (M, 3) points. Build it for a map once and pass it to every `fine_align`.

    The points are stored sorted by XY cell of `CELL` metres (`near` finds the points around a
    position without a radius search); `points`, `normals` and the KD-tree's indices refer to
    that order."""

    CELL = 16.0  # [m] XY cells of `near`

    def __init__(self, points: np.ndarray, cfg):
        import small_gicp

        self.cfg = cfg
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        cells = np.floor(pts[:, :2] / self.CELL).astype(np.int64)
        self._cell_lo = cells.min(axis=0) if len(cells) else np.zeros(2, dtype=np.int64)
        cells -= self._cell_lo
        self._cells_x = int(cells[:, 0].max()) + 1 if len(cells) else 1
        keys = cells[:, 1] * self._cells_x + cells[:, 0]
        order = np.argsort(keys, kind="stable")
        self._keys = keys[order]
        pts = np.ascontiguousarray(pts[order])
        self.points = pts  # (M, 3): the rows the KD-tree's indices refer to
        self.cloud = small_gicp.PointCloud(pts)
        self.tree = small_gicp.KdTree(self.cloud, num_threads=cfg.num_threads)
        # Only GICP reads the target's covariances; point-to-plane ICP and verification read the
        # normals. A 4 x 4 float64 covariance per point is 550 MB for a 1 km town's 4.3 M points.
        estimate = small_gicp.estimate_normals_covariances if cfg.method == "GICP" else small_gicp.estimate_normals
        estimate(self.cloud, self.tree, num_neighbors=cfg.num_neighbors, num_threads=cfg.num_threads)
        self.normals = np.ascontiguousarray(np.asarray(self.cloud.normals())[:, :3])  # (M, 3) unit
        self.size = int(pts.shape[0])
        self._surface_variation: np.ndarray | None = None

    @property
    def surface_variation(self) -> np.ndarray:
        """(M,) lambda_min / (lambda_1 + lambda_2 + lambda_3) of each point's num_neighbors
        neighbourhood: ~0 on a surface (wall, ground, car body), up to 1/3 in foliage and clutter.
        Computed on first use (pose verification), then kept."""
        if self._surface_variation is None:
            out = np.empty(self.size)
            for start in range(0, self.size, 200_000):  # bounded memory: 200k x k x 3 x 3 at a time
                stop = min(start + 200_000, self.size)
                index, _ = self.tree.batch_knn_search(self.points[start:stop], self.cfg.num_neighbors,
                                                      num_threads=self.cfg.num_threads)
                neighbours = self.points[np.asarray(index, dtype=np.int64)]
                centred = neighbours - neighbours.mean(axis=1, keepdims=True)
                values = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", centred, centred))
                out[start:stop] = values[:, 0] / np.maximum(values.sum(axis=1), 1e-12)
            self._surface_variation = out
        return self._surface_variation

    def near(self, x: float, y: float, radius: float) -> np.ndarray:
        """Indices of the points within `radius` (XY) of (x, y)."""
        lo = np.floor((np.array([x, y]) - radius) / self.CELL).astype(np.int64) - self._cell_lo
        hi = np.floor((np.array([x, y]) + radius) / self.CELL).astype(np.int64) - self._cell_lo
        lo = np.maximum(lo, 0)
        hi[0] = min(hi[0], self._cells_x - 1)
        if hi[0] < lo[0] or hi[1] < lo[1] or self.size == 0:
            return np.zeros(0, dtype=np.int64)
        rows = np.arange(lo[1], hi[1] + 1) * self._cells_x
        begin = np.searchsorted(self._keys, rows + lo[0], side="left")
        end = np.searchsorted(self._keys, rows + hi[0], side="right")
        index = np.concatenate([np.arange(b, e) for b, e in zip(begin, end)]) if len(rows) else np.zeros(0, int)
        d2 = (self.points[index, 0] - x) ** 2 + (self.points[index, 1] - y) ** 2
        return index[d2 <= radius ** 2]


def fitness(source: np.ndarray, target: FineTarget, T: np.ndarray, inlier_distance: float,
            num_threads: int = 1) -> tuple[float, float]:
    """(fraction of source points within inlier_distance of the target under T, their RMS
    distance [m]); (0, inf) for an empty source."""
    if source.shape[0] == 0:
        return 0.0, float("inf")
    return _fitness_of(_distances(source, target, T, num_threads), inlier_distance)


def _fitness_of(distances: np.ndarray, inlier_distance: float) -> tuple[float, float]:
    inlier = distances < inlier_distance
    if not inlier.any():
        return 0.0, float("inf")
    return float(inlier.mean()), float(np.sqrt((distances[inlier] ** 2).mean()))


def fine_align(source_points: np.ndarray, target: FineTarget, T0: np.ndarray, cfg,
               reach: float | None = None) -> FineResult:
    """ICP (cfg.method) of `source_points` against `target` from T0; keeps T0 unless the result
    explains at least as many source points (fitness) as T0 does. `reach` [m] > the recipe's
    max_correspondence_distance: a first ICP pass with that correspondence distance (a start that
    may be metres off), then the recipe's."""
    src = np.ascontiguousarray(np.asarray(source_points, dtype=np.float64)[:, :3])
    T0 = np.asarray(T0, dtype=np.float64)
    distances = _distances(src, target, T0, cfg.num_threads)
    start_fit, start_rmse = _fitness_of(distances, cfg.inlier_distance)
    if start_fit < MIN_START_FITNESS:
        # Nothing to pull the cloud in by: ICP cannot converge from here, and its nearest-
        # neighbour searches for points far from every target point are the slowest there are
        # (3 s instead of 0.1 s for a 20k-point query measured on a wrong coarse pose).
        return FineResult(T0, start_fit, start_rmse, start_fit, False, 0)
    # ICP on the source points near the target at the start (within NEAR_FACTOR x the
    # correspondence distance): the others cannot be matched by the first iterations anyway, and
    # from a wrong start their neighbour searches, far from every target point, are the slowest
    # there are (2.5 s of a 2.8 s registration measured on a 25k-point VLP-16 scan at the edge of
    # a map). The fitness is still that of every source point.
    T, iterations = T0, 0
    if reach is not None and reach > cfg.max_correspondence_distance:
        wide = replace(cfg, max_correspondence_distance=reach)
        T, iterations, _ = _icp(src[distances < NEAR_FACTOR * reach], target, T, wide, cfg.max_iterations)
        distances = _distances(src, target, T, cfg.num_threads)
    near = distances < NEAR_FACTOR * cfg.max_correspondence_distance
    T, more, H = _icp(src[near], target, T, cfg, cfg.max_iterations)
    iterations += more
    fit, rmse = fitness(src, target, T, cfg.inlier_distance, cfg.num_threads)
    if np.isfinite(T).all() and fit >= start_fit:
        return FineResult(T, fit, rmse, start_fit, True, iterations, H)
    return FineResult(T0, start_fit, start_rmse, start_fit, False, iterations)


def _distances(src: np.ndarray, target: FineTarget, T: np.ndarray, num_threads: int) -> np.ndarray:
    moved = np.ascontiguousarray(src @ T[:3, :3].T + T[:3, 3])
    _, sq = target.tree.batch_nearest_neighbor_search(moved, num_threads=num_threads)
    return np.sqrt(np.asarray(sq, dtype=np.float64))


def _icp(src: np.ndarray, target: FineTarget, T0: np.ndarray, cfg, iterations: int):
    """(T, iterations run, Hessian) of small_gicp's ICP (cfg.method) of src from T0."""
    import small_gicp

    source = small_gicp.PointCloud(src)
    if cfg.method == "GICP":
        source_tree = small_gicp.KdTree(source, num_threads=cfg.num_threads)
        small_gicp.estimate_covariances(source, source_tree, num_neighbors=cfg.num_neighbors,
                                        num_threads=cfg.num_threads)
    result = small_gicp.align(
        target.cloud, source, target.tree, init_T_target_source=T0, registration_type=cfg.method,
        max_correspondence_distance=cfg.max_correspondence_distance, num_threads=cfg.num_threads,
        max_iterations=iterations,
    )
    return (np.asarray(result.T_target_source, dtype=np.float64), int(result.iterations),
            np.asarray(result.H, dtype=np.float64).copy())


def fitness_confidence(fit: float, midpoint: float, scale: float) -> float:
    """The fine stage's factor of the confidence: sigmoid((fitness - midpoint) / scale)."""
    return float(1.0 / (1.0 + np.exp(-(fit - midpoint) / scale)))
