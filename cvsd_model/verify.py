"""Is this pose right? Pose verification as method code (the CLI, cvsd-eval and the node call it).

A registration's own scores (inlier counts, the fine stage's fitness) measure how much of what
the scan sees the map holds, not whether the pose is right: a sensor that sees what the mapper
did not (a wider vertical field of view, a longer range) scores low at the right pose, and a
narrow scan of a wall fits many places along it. `verify_pose` measures evidence that does not
depend on how alike the two sensors are (`PoseEvidence`):

- **agreement where the map could have observed the scan** (`agreement`): of the query points
  that land within `observed_radius` of some map point (space the map observed: beyond ICP's
  1 m reach, so a wrong pose cannot pull them all in), the share within `inlier_distance` of
  one. Query points far from every map point (above the mapper's field of view, beyond the map)
  are no evidence either way. `structure_agreement` is the same share over the query's
  structure points (an XY cell of `structure_cell` whose points span more than `structure_span`
  in z: walls, poles, trunks), since ground agrees at any pose of the right height.
- **visibility contradictions** (`contradiction`, `contradicted_cell_share`): a map point on a
  query ray (within `ray_tolerance_deg` and `ray_tolerance_m` of it) well in front of where the
  ray ended (by `free_margin`, or `free_margin_fraction` of the range) is a surface the sensor
  saw through: impossible at the right pose, whatever the sensors (map points within `max_range`
  of the sensor, XY). A map point near the return
  was seen (support); one behind it is occluded (no evidence). Only map points on a surface
  (surface variation <= `max_surface_variation`: not foliage, which rays pass through) that
  faces the ray (|n . u| >= `min_incidence`: along a grazing ray over the ground a map point
  can lie in front of the return without being seen through) count. `contradiction` is the
  seen-through share of all evidence; `contradicted_cell_share` the share of direction cells
  (`cell_deg` of azimuth x elevation, at least `cell_min_points` of evidence) where seen-through
  points are the majority: a dynamic object in the map (a bus that has left) contradicts a right
  pose in the few cells it covers, a wrong pose in most.
- **degeneracy** (`constraint`): the weakest direction of the point-to-plane ICP information
  at the pose. Inlier i with map normal n_i and lever p_i - c (c the sensor) contributes
  J_i = [n_i, (p_i - c) x n_i]; with the rotation left free, the translation information is
  the Schur complement S = H_tt - H_tr H_rr^-1 H_rt, in units of "sampled inliers whose normal
  lies along the direction". A scan of one wall or of a corridor has almost none along it.

`confidence` maps `features(evidence)` to P(pose right) with a logistic model whose weights are
calibrated on labelled poses, times a degeneracy factor (`determined`) (`bench/relocalization.py --calibrate`; values and the data they
came from: config/relocalization.yaml). `exclusive_confidence` turns the P(right) of several
*distinct* poses (`distinct`: more than `distinct_translation` or `distinct_rotation_deg` apart),
of which at most one can be right, into each one's probability given all of them: a second
place that fits as well means the scan does not say which. `information_covariance` is the pose covariance from the same information matrix, so
a degenerate direction gets a large variance (nav2 and robot_localization weigh fixes by it).

Frames: query points are in the sensor frame, whose origin is the sensor; ``T`` is T_map_sensor
(T_target_source); a target is a cvsd_model.fine.FineTarget (points, normals, KD-tree).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FEATURES", "PoseEvidence", "Verification", "QueryRays", "verify_pose", "features",
           "confidence", "determined", "exclusive_confidence", "distinct", "distinct_matrix", "information_covariance",
           "structure_mask"]

#: The confidence model's inputs, in the order of `features` (and of config verify.weights).
FEATURES = ("agreement", "structure_agreement", "contradiction", "contradicted_cell_share", "log_constraint")

#: Returns nearer than this [m] are no rays (the sensor's own housing, or the platform).
MIN_RAY_RANGE = 0.3
#: The log_constraint feature stops growing here [sampled inliers]: past it more constraint says
#: more about the scan's size than about the pose (a 70 deg solid-state scan's right poses have
#: 25-55, a 360 deg one's 400-700; uncapped, the calibration fitted right narrow scans 0.85).
CONSTRAINT_SATURATION = 50.0


@dataclass
class PoseEvidence:
    """What `verify_pose` measured (see the module docstring); counts are of sampled points."""

    observed_fraction: float        # share of sampled query points within observed_radius of the map
    agreement: float                # of those, the share within inlier_distance
    structure_agreement: float      # the same over query structure points
    structure_points: int           # sampled query structure points in observed space
    contradiction: float            # seen through / (seen through + seen), map points on query rays
    contradicted: int
    supported: int
    contradiction_cells: int        # direction cells with enough evidence
    contradicted_cell_share: float  # of those, the share where seen-through points are the majority
    constraint: float               # weakest translation information [sampled inliers]
    constraint_direction: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inliers: int = 0
    sampled: int = 0
    rmse: float = float("nan")      # point-to-plane RMS of the inliers [m]
    information: np.ndarray | None = None   # (6, 6) H at T: translation then rotation, map axes

    def as_dict(self) -> dict:
        return {"observed_fraction": self.observed_fraction, "agreement": self.agreement,
                "structure_agreement": self.structure_agreement, "structure_points": self.structure_points,
                "contradiction": self.contradiction, "contradicted": self.contradicted,
                "supported": self.supported, "contradiction_cells": self.contradiction_cells,
                "contradicted_cell_share": self.contradicted_cell_share, "constraint": self.constraint,
                "constraint_direction": [float(v) for v in self.constraint_direction],
                "inliers": self.inliers, "sampled": self.sampled, "rmse": self.rmse}


@dataclass
class Verification:
    """A verified pose: `confidence` = P(right) from `evidence` (before any ambiguity factor,
    which the caller that compares poses applies); `reasons` say what speaks against it."""

    confidence: float
    evidence: PoseEvidence
    reasons: tuple[str, ...] = ()


def structure_mask(points: np.ndarray, cell: float, span: float) -> np.ndarray:
    """(N,) bool: points in an XY cell of edge `cell` whose points span more than `span` in z."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    xy = np.floor(points[:, :2] / cell).astype(np.int64)
    _, inverse = np.unique(xy, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    count = int(inverse.max()) + 1
    zmax = np.full(count, -np.inf)
    zmin = np.full(count, np.inf)
    np.maximum.at(zmax, inverse, points[:, 2])
    np.minimum.at(zmin, inverse, points[:, 2])
    return (zmax - zmin)[inverse] > span


def _sample(count: int, limit: int, seed: int) -> np.ndarray:
    if count <= limit:
        return np.arange(count)
    return np.sort(np.random.default_rng(seed).choice(count, size=limit, replace=False))


class QueryRays:
    """The query's returns as rays from the sensor: unit directions in a KD-tree and ranges.
    Build once per query and pass to every `verify_pose` of it (the tree is the costly part)."""

    def __init__(self, points: np.ndarray, max_rays: int, seed: int = 0):
        from scipy.spatial import cKDTree

        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        ranges = np.linalg.norm(xyz, axis=1)
        keep = ranges > MIN_RAY_RANGE
        xyz, ranges = xyz[keep], ranges[keep]
        pick = _sample(len(xyz), max_rays, seed)
        self.ranges = ranges[pick]
        self.directions = xyz[pick] / self.ranges[:, None] if len(pick) else np.zeros((0, 3))
        self.max_range = float(self.ranges.max()) if len(pick) else 0.0
        self.tree = cKDTree(self.directions) if len(pick) else None

    def __len__(self) -> int:
        return len(self.ranges)


def verify_pose(points: np.ndarray, target, T: np.ndarray, cfg, *, rays: QueryRays | None = None,
                max_points: int | None = None, max_map_points: int | None = None, seed: int = 0) -> PoseEvidence:
    """Evidence for T_map_sensor `T` (see the module docstring).

    points: (N, 3+) query points for agreement and the ICP information (the fine stage's voxel
            points), sensor frame.
    target: cvsd_model.fine.FineTarget of the map.
    rays:   QueryRays of the query's returns for the visibility test (default: from `points`;
            the raw scan gives more rays).
    cfg:    the recipe's verify section; max_points / max_map_points override cfg's (a quick check).
    """
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    q = np.asarray(points, dtype=np.float64)[:, :3]
    q = q[np.isfinite(q).all(axis=1)]
    structure = structure_mask(q, cfg.structure_cell, cfg.structure_span)
    pick = _sample(len(q), max_points or cfg.max_points, seed)
    q, structure = q[pick], structure[pick]
    if rays is None:
        rays = QueryRays(points, cfg.max_rays, seed)
    if len(q) == 0:
        return PoseEvidence(0.0, 0.0, 0.0, 0, 0.0, 0, 0, 0, 0.0, 0.0)
    moved = np.ascontiguousarray(q @ R.T + t)
    index, sq = target.tree.batch_nearest_neighbor_search(moved, num_threads=cfg.num_threads)
    index = np.asarray(index, dtype=np.int64)
    dist = np.sqrt(np.asarray(sq, dtype=np.float64))
    observed = dist < cfg.observed_radius
    inlier = dist < cfg.inlier_distance
    agreement = float(inlier[observed].mean()) if observed.any() else 0.0
    seen_structure = observed & structure
    structure_agreement = float(inlier[seen_structure].mean()) if seen_structure.any() else 0.0

    normals = target.normals[index[inlier]]
    J = np.concatenate([normals, np.cross(moved[inlier] - t, normals)], axis=1)      # (K, 6)
    H = J.T @ J
    residual = np.einsum("ij,ij->i", moved[inlier] - target.points[index[inlier]], normals)
    rmse = float(np.sqrt(np.mean(residual ** 2))) if len(residual) else float("nan")
    constraint, direction = _weakest_translation(H)

    through, seen, cells, cell_share = _visibility(rays, target, T, cfg, max_map_points or cfg.max_map_points, seed)
    evidence = through + seen
    return PoseEvidence(
        observed_fraction=float(observed.mean()), agreement=agreement,
        structure_agreement=structure_agreement, structure_points=int(seen_structure.sum()),
        contradiction=through / evidence if evidence else 0.0, contradicted=through, supported=seen,
        contradiction_cells=cells, contradicted_cell_share=cell_share, constraint=constraint,
        constraint_direction=direction, inliers=int(inlier.sum()), sampled=len(q), rmse=rmse, information=H)


def _weakest_translation(H: np.ndarray) -> tuple[float, np.ndarray]:
    """(smallest eigenvalue of the translation information with the rotation free, its direction)."""
    Htt, Htr, Hrr = H[:3, :3], H[:3, 3:], H[3:, 3:]
    if not np.isfinite(H).all() or np.trace(Htt) <= 0:
        return 0.0, np.zeros(3)
    S = Htt - Htr @ np.linalg.pinv(Hrr) @ Htr.T
    values, vectors = np.linalg.eigh((S + S.T) / 2)
    return max(float(values[0]), 0.0), vectors[:, 0]


def _visibility(rays: QueryRays, target, T: np.ndarray, cfg, max_map_points: int,
                seed: int) -> tuple[int, int, int, float]:
    """(map points seen through, map points seen, direction cells counted, their contradicted share)."""
    if rays.tree is None:
        return 0, 0, 0, 0.0
    R, t = T[:3, :3], T[:3, 3]
    near = target.near(t[0], t[1], min(rays.max_range, cfg.max_range))
    near = near[_sample(len(near), max_map_points, seed + 2)]
    local = (target.points[near] - t) @ R                 # map points in the sensor frame
    ranges = np.linalg.norm(local, axis=1)
    ok = ranges > MIN_RAY_RANGE
    near, local, ranges = near[ok], local[ok], ranges[ok]
    if len(near) == 0:
        return 0, 0, 0, 0.0
    directions = local / ranges[:, None]
    facing = np.abs(np.einsum("ij,ij->i", target.normals[near] @ R, directions)) >= cfg.min_incidence
    surface = target.surface_variation[near] <= cfg.max_surface_variation
    # The bound makes a map point far from every ray (outside a narrow field of view) cheap to reject.
    bound = 2.0 * math.sin(math.radians(cfg.ray_tolerance_deg) / 2.0) * (1.0 + 1e-9)
    chord, ray = rays.tree.query(directions, k=1, distance_upper_bound=bound)
    found = np.isfinite(chord)
    ray = np.where(found, ray, 0)
    angle = np.where(found, 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0)), np.inf)
    on_ray = angle <= np.minimum(math.radians(cfg.ray_tolerance_deg), cfg.ray_tolerance_m / ranges)
    use = on_ray & facing & surface
    ray_range = rays.ranges[ray[use]]
    margin = np.maximum(cfg.free_margin, cfg.free_margin_fraction * ray_range)
    ahead = ranges[use] - ray_range
    through, seen = ahead < -margin, np.abs(ahead) <= margin
    evidence = through | seen
    if not evidence.any():
        return 0, 0, 0, 0.0
    u = directions[use][evidence]
    cell = math.radians(cfg.cell_deg)
    azimuth = np.floor(np.arctan2(u[:, 1], u[:, 0]) / cell).astype(np.int64)
    elevation = np.floor(np.arcsin(np.clip(u[:, 2], -1.0, 1.0)) / cell).astype(np.int64)
    _, inverse = np.unique(azimuth * 4096 + elevation, return_inverse=True)
    inverse = inverse.reshape(-1)
    total = np.bincount(inverse)
    contradicted = np.bincount(inverse, weights=through[evidence].astype(np.float64))
    counted = total >= cfg.cell_min_points
    share = float((contradicted[counted] > 0.5 * total[counted]).mean()) if counted.any() else 0.0
    return int(through.sum()), int(seen.sum()), int(counted.sum()), share


def features(evidence: PoseEvidence) -> np.ndarray:
    """The confidence model's inputs (FEATURES order)."""
    return np.array([evidence.agreement, evidence.structure_agreement, evidence.contradiction,
                     evidence.contradicted_cell_share,
                     math.log1p(min(max(evidence.constraint, 0.0), CONSTRAINT_SATURATION))])


def confidence(evidence: PoseEvidence, cfg) -> float:
    """P(pose right | evidence) = sigmoid(bias + w . features) (cfg.weights, calibrated) times
    `determined(evidence.constraint, cfg.degenerate_constraint)`."""
    weights = cfg.weights
    w = np.array([getattr(weights, name) for name in FEATURES])
    z = float(weights.bias + w @ features(evidence))
    return float(1.0 / (1.0 + math.exp(-min(max(z, -60.0), 60.0)))) * determined(evidence.constraint,
                                                                                cfg.degenerate_constraint)


def determined(constraint: float, scale: float) -> float:
    """1 - exp(-constraint / scale): whether the pose is pinned along its weakest direction.
    Scans of one wall or of a corridor slide along it with every other piece of evidence intact
    (agreement 1, no contradiction); labelled data holds few of them, so the factor is explicit
    (its scale and the constraints it was set from: config/cvsd_reg.yaml, verify)."""
    return float(1.0 - math.exp(-max(constraint, 0.0) / scale)) if scale > 0 else 1.0


def reasons(evidence: PoseEvidence, cfg) -> tuple[str, ...]:
    """What speaks against a pose, in words (diagnostics)."""
    out = []
    if evidence.contradicted_cell_share > 0.25:
        out.append(f"the scan sees through map surfaces in {evidence.contradicted_cell_share:.0%} of "
                   f"{evidence.contradiction_cells} directions")
    if evidence.agreement < 0.6:
        out.append(f"only {evidence.agreement:.0%} of the scan's points in mapped space lie on the map")
    if evidence.constraint < 10:
        d = evidence.constraint_direction
        out.append(f"degenerate: translation along ({d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}) is barely "
                   f"constrained ({evidence.constraint:.1f} points; a single wall or a corridor)")
    return tuple(out)


def distinct(T_a: np.ndarray, T_b: np.ndarray, translation: float, rotation_deg: float) -> bool:
    """Whether two poses differ by more than `translation` [m] or `rotation_deg` [deg]."""
    T_a, T_b = np.asarray(T_a, dtype=np.float64), np.asarray(T_b, dtype=np.float64)
    dt = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    cos = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
    return dt > translation or math.degrees(math.acos(min(1.0, max(-1.0, cos)))) > rotation_deg


def distinct_matrix(poses, translation: float, rotation_deg: float) -> np.ndarray:
    """(n, n) bool: `distinct` for every pair of the poses (False on the diagonal)."""
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(T) == 0:
        return np.zeros((0, 0), dtype=bool)
    dt = np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=2)
    cos = (np.einsum("aji,bji->ab", T[:, :3, :3], T[:, :3, :3]) - 1.0) / 2.0
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    out = (dt > translation) | (angle > rotation_deg)
    np.fill_diagonal(out, False)
    return out


def exclusive_confidence(probability: float, alternatives) -> float:
    """P(this pose right | every pose's evidence) when at most one of it and the distinct
    `alternatives` can be right: each pose's own P(right) taken as independent evidence,

        p (1 - a_1) ... (1 - a_n) / [(1 - p) prod (1 - a_j) + p prod (1 - a_j) + sum_i a_i (1 - p) prod_{j != i} (1 - a_j)]

    Two places that fit alike (0.99 each) leave 0.5 each; a right pose (0.99) next to a poor
    alternative (0.5) keeps 0.98."""
    a = np.clip(np.asarray(list(alternatives), dtype=np.float64), 0.0, 1.0 - 1e-12)
    p = min(max(float(probability), 0.0), 1.0 - 1e-12)
    none = float(np.prod(1.0 - a))
    others = float(sum(a_i * np.prod(np.delete(1.0 - a, i)) for i, a_i in enumerate(a)))
    numerator = p * none
    denominator = (1.0 - p) * none + numerator + (1.0 - p) * others
    return float(numerator / denominator) if denominator > 0 else 0.0


def information_covariance(evidence: PoseEvidence, sigma_floor: float = 0.02,
                           max_variance: float = 1.0e4) -> np.ndarray:
    """6 x 6 covariance (x, y, z, rx, ry, rz; map axes, rotation about the sensor) = sigma^2 H^-1
    with sigma the inliers' point-to-plane RMS (at least `sigma_floor`); directions the inliers
    barely constrain (a wall, a corridor) get up to `max_variance`. Like every ICP covariance it
    treats nearby residuals as independent (optimistic); callers add a floor."""
    H = evidence.information
    if H is None or not np.isfinite(H).all() or evidence.inliers < 6:
        return np.diag([max_variance] * 6)
    rmse = evidence.rmse if math.isfinite(evidence.rmse) else sigma_floor
    sigma2 = max(rmse, sigma_floor) ** 2
    values, vectors = np.linalg.eigh((H + H.T) / 2)
    variances = np.minimum(sigma2 / np.maximum(values, sigma2 / max_variance), max_variance)
    covariance = (vectors * variances) @ vectors.T
    return (covariance + covariance.T) / 2
