"""cvsd_model.verify: the evidence that a pose is right, on hand-built geometry whose answer is
known without the code under test (planes, a blob of clutter, poses moved by known amounts).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cvsd_model.config import load_config
from cvsd_model.eval.calibration import fit_weights, precision_at, predict, shift_for_precision
from cvsd_model.fine import FineTarget
from cvsd_model.verify import (FEATURES, QueryRays, confidence, determined, distinct, distinct_matrix, exclusive_confidence,
                               information_covariance, structure_mask, verify_pose)

CFG = load_config("config/relocalization.yaml")


def plane(origin, u, v, size_u, size_v, step) -> np.ndarray:
    """Grid points on the rectangle origin + a u + b v, a in [0, size_u], b in [0, size_v]."""
    a, b = np.meshgrid(np.arange(0, size_u + 1e-9, step), np.arange(0, size_v + 1e-9, step))
    return np.asarray(origin, float) + a.reshape(-1, 1) * np.asarray(u, float) + b.reshape(-1, 1) * np.asarray(v, float)


def box_room(step: float = 0.25) -> np.ndarray:
    """Floor, and walls at x = +-10 and y = +-10 (height 4 m): a scene that pins every direction."""
    return np.vstack([
        plane((-10, -10, 0), (1, 0, 0), (0, 1, 0), 20, 20, step),
        plane((10, -10, 0), (0, 1, 0), (0, 0, 1), 20, 4, step),
        plane((-10, -10, 0), (0, 1, 0), (0, 0, 1), 20, 4, step),
        plane((-10, 10, 0), (1, 0, 0), (0, 0, 1), 20, 4, step),
        plane((-10, -10, 0), (1, 0, 0), (0, 0, 1), 20, 4, step),
    ])


def translation(x: float, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def test_structure_mask_marks_columns_that_span_in_z():
    points = np.array([[0.1, 0.1, 0.0], [0.2, 0.3, 1.0],     # one 0.5 m cell spanning 1 m: structure
                       [2.1, 0.1, 0.0], [2.2, 0.2, 0.1],     # a cell spanning 0.1 m: ground
                       [5.0, 5.0, 3.0]])                     # alone in its cell: ground
    assert structure_mask(points, 0.5, 0.3).tolist() == [True, True, False, False, False]


def test_right_pose_agrees_and_a_moved_pose_does_not():
    room = box_room()
    target = FineTarget(room, CFG.fine)
    query = room[::3] - [1.0, 2.0, 1.5]          # the room seen from (1, 2, 1.5): sensor frame
    right = verify_pose(query, target, translation(1.0, 2.0, 1.5), CFG.verify)
    assert right.agreement == pytest.approx(1.0) and right.contradiction == 0.0
    # 1.2 m off in x: the two x walls are 1.2 m from the map (observed space, not inliers).
    moved = verify_pose(query, target, translation(2.2, 2.0, 1.5), CFG.verify)
    x_walls = np.isclose(np.abs(room[::3, 0]), 10.0)
    assert moved.agreement == pytest.approx(1.0 - x_walls.mean(), abs=0.02)
    assert moved.structure_agreement < right.structure_agreement


def test_points_the_map_never_observed_are_no_evidence():
    room = box_room()
    target = FineTarget(room[room[:, 2] <= 1.0], CFG.fine)   # the mapper saw the walls up to 1 m
    query = room[::3] - [0.0, 0.0, 1.5]                       # the query sees them up to 4 m
    evidence = verify_pose(query, target, translation(0.0, 0.0, 1.5), CFG.verify)
    # A wall point at height z is z - 1 m above the map's top edge: observed within 2 m of it,
    # an inlier within 0.5 m; the floor agrees everywhere.
    above = np.maximum(room[::3, 2] - 1.0, 0.0)
    observed = above < CFG.verify.observed_radius
    inlier = above < CFG.verify.inlier_distance
    assert evidence.observed_fraction == pytest.approx(observed.mean(), abs=0.01)
    assert evidence.agreement == pytest.approx(inlier.sum() / observed.sum(), abs=0.01)


def test_a_wall_in_front_of_the_returns_is_seen_through():
    wall = plane((10, -5, -3), (0, 1, 0), (0, 0, 1), 10, 6, 0.2)         # map: a wall at x = 10
    target = FineTarget(wall, CFG.fine)
    near = plane((10, -5, -3), (0, 1, 0), (0, 0, 1), 10, 6, 0.1)         # returns on it
    far = plane((20, -10, -6), (0, 1, 0), (0, 0, 1), 20, 12, 0.2)        # returns behind it
    nearer = plane((30, -15, -9), (0, 1, 0), (0, 0, 1), 30, 18, 0.3)
    seen = verify_pose(near, target, np.eye(4), CFG.verify)
    through = verify_pose(far, target, np.eye(4), CFG.verify)
    assert seen.contradicted == 0 and seen.supported > 100
    assert through.supported == 0 and through.contradicted > 100
    assert through.contradiction == 1.0 and through.contradicted_cell_share == 1.0
    # The same returns with the map wall behind them (x = 40): occluded, no evidence either way.
    behind = verify_pose(nearer[::4] * 0.1 + [5, 0, 0], FineTarget(wall + [30, 0, 0], CFG.fine), np.eye(4), CFG.verify)
    assert behind.contradicted == 0 and behind.supported == 0


def test_clutter_in_front_of_the_returns_is_no_contradiction():
    rng = np.random.default_rng(0)
    blob = rng.normal([8.0, 0.0, 0.0], 1.0, (4000, 3))                   # foliage: no surface
    target = FineTarget(blob, CFG.fine)
    returns = plane((20, -10, -6), (0, 1, 0), (0, 0, 1), 20, 12, 0.2)
    assert np.median(target.surface_variation) > CFG.verify.max_surface_variation
    evidence = verify_pose(returns, target, np.eye(4), CFG.verify)
    assert evidence.contradicted <= 0.01 * len(blob)


def test_a_single_wall_leaves_the_translation_along_it_unconstrained():
    wall = np.vstack([plane((-20, 5, 0), (1, 0, 0), (0, 0, 1), 40, 4, 0.2),
                      plane((-20, -5, 0), (1, 0, 0), (0, 1, 0), 40, 10, 0.25)])   # + the floor
    target = FineTarget(wall, CFG.fine)
    query = wall[::2] - [0.0, 0.0, 1.5]
    evidence = verify_pose(query, target, translation(0.0, 0.0, 1.5), CFG.verify)
    assert evidence.constraint < 1.0
    assert abs(evidence.constraint_direction[0]) == pytest.approx(1.0, abs=1e-3)   # along the wall: x
    assert determined(evidence.constraint, CFG.verify.degenerate_constraint) < 0.5
    room = verify_pose(box_room()[::3] - [0, 0, 1.5], FineTarget(box_room(), CFG.fine), translation(0, 0, 1.5),
                       CFG.verify)
    assert room.constraint > 100 and determined(room.constraint, CFG.verify.degenerate_constraint) > 0.999
    # The covariance grows along the wall: far larger variance in x than in y.
    covariance = information_covariance(evidence)
    assert covariance[0, 0] > 100 * covariance[1, 1]


def test_information_covariance_is_sigma_squared_over_the_count_per_axis():
    # Three planes, normals along x, y and z, at the sensor: H_tt = diag(n_x, n_y, n_z) counts.
    class Evidence:
        inliers, rmse = 300, 0.1
        information = np.zeros((6, 6))

    counts = np.array([100.0, 50.0, 150.0])
    Evidence.information[:3, :3] = np.diag(counts)
    Evidence.information[3:, 3:] = np.eye(3) * 1e6   # rotation pinned hard: no coupling
    covariance = information_covariance(Evidence)
    assert np.diag(covariance)[:3] == pytest.approx(0.01 / counts, rel=1e-6)


def test_query_rays_drop_the_sensor_housing():
    points = np.array([[0.1, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 3.0, 4.0]])
    rays = QueryRays(points, max_rays=10)
    assert len(rays) == 2 and sorted(rays.ranges.tolist()) == [5.0, 5.0] and rays.max_range == 5.0


def test_distinct_and_exclusive_confidence():
    a, b = np.eye(4), translation(2.5)
    assert distinct(a, b, 2.0, 5.0) and not distinct(a, translation(1.0), 2.0, 5.0)
    c, s = math.cos(math.radians(6)), math.sin(math.radians(6))
    turned = np.eye(4)
    turned[:2, :2] = [[c, -s], [s, c]]
    assert distinct(a, turned, 2.0, 5.0)
    poses = [a, b, translation(1.0), turned]
    matrix = distinct_matrix(poses, 2.0, 5.0)
    assert matrix.tolist() == [[i != j and distinct(p, q, 2.0, 5.0) for j, q in enumerate(poses)]
                               for i, p in enumerate(poses)]
    # At most one of the poses is right; each p is independent evidence. Written out for two:
    # P(A | both) = pA (1 - pB) / (pA (1 - pB) + pB (1 - pA) + (1 - pA)(1 - pB)).
    for pa, pb in [(0.99, 0.99), (0.99, 0.5), (0.9, 0.0), (0.3, 0.6)]:
        expected = pa * (1 - pb) / (pa * (1 - pb) + pb * (1 - pa) + (1 - pa) * (1 - pb))
        assert exclusive_confidence(pa, [pb]) == pytest.approx(expected)
    assert exclusive_confidence(0.99, [0.99]) == pytest.approx(0.4975, abs=1e-3)   # twins: a coin toss
    assert exclusive_confidence(0.8, []) == pytest.approx(0.8)
    # Three alternatives, by enumeration of the allowed worlds (none right, or exactly one).
    p, alts = 0.95, [0.2, 0.4, 0.1]
    worlds = {"none": (1 - p) * np.prod([1 - x for x in alts]), "p": p * np.prod([1 - x for x in alts])}
    for i, x in enumerate(alts):
        worlds[i] = (1 - p) * x * np.prod([1 - y for j, y in enumerate(alts) if j != i])
    assert exclusive_confidence(p, alts) == pytest.approx(worlds["p"] / sum(worlds.values()))


def test_confidence_is_the_logistic_of_the_weighted_features():
    weights = CFG.verify.weights
    room = box_room()
    evidence = verify_pose(room[::3] - [0, 0, 1.5], FineTarget(room, CFG.fine), translation(0, 0, 1.5), CFG.verify)
    x = np.array([evidence.agreement, evidence.structure_agreement, evidence.contradiction,
                  evidence.contradicted_cell_share, math.log1p(min(evidence.constraint, 50.0))])
    z = weights.bias + sum(getattr(weights, name) * v for name, v in zip(FEATURES, x))
    expected = 1 / (1 + math.exp(-z)) * (1 - math.exp(-evidence.constraint / CFG.verify.degenerate_constraint))
    assert confidence(evidence, CFG.verify) == pytest.approx(expected)


def test_calibration_recovers_known_logistic_weights_and_meets_the_precision_target():
    rng = np.random.default_rng(1)
    X = rng.uniform(0, 1, (20000, len(FEATURES)))
    true_w, true_b = np.array([4.0, 2.0, -6.0, -3.0, 1.0]), -1.0
    y = rng.random(len(X)) < predict(X, true_b, true_w)
    fitted = fit_weights(X, y, l2=0.0)
    assert [fitted.weights[k] for k in FEATURES] == pytest.approx(true_w, abs=0.3)
    assert fitted.bias == pytest.approx(true_b, abs=0.3)
    shifted = shift_for_precision(fitted, X, y, threshold=0.9, max_wrong_share=0.01)
    accepted, wrong = precision_at(predict(X, shifted.bias, [shifted.weights[k] for k in FEATURES]), y, 0.9)
    assert accepted > 0 and wrong <= 0.01 * accepted and shifted.bias_shift > 0
    with pytest.raises(ValueError, match="both right and wrong"):
        fit_weights(X[:10], np.ones(10, bool))


def test_a_plane_icp_target_has_the_normals_a_gicp_target_has():
    """FineTarget estimates normals only for point-to-plane ICP (GICP alone reads the target's
    covariances): the same normals as estimating both, so the fine stage and verification see
    the same target either way."""
    import dataclasses

    import small_gicp

    room = box_room()
    normals_only = FineTarget(room, CFG.fine)
    assert CFG.fine.method == "PLANE_ICP"
    both = small_gicp.PointCloud(normals_only.points)
    small_gicp.estimate_normals_covariances(both, small_gicp.KdTree(both, num_threads=1),
                                            num_neighbors=CFG.fine.num_neighbors, num_threads=1)
    np.testing.assert_array_equal(normals_only.normals, np.asarray(both.normals())[:, :3])
    gicp = FineTarget(room, dataclasses.replace(CFG.fine, method="GICP"))
    np.testing.assert_array_equal(gicp.normals, normals_only.normals)
    np.testing.assert_allclose(np.asarray(gicp.cloud.covs()), np.asarray(both.covs()))
