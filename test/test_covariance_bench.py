"""bench/covariance.py: the error parameterisation, the coverage shares and the floor choice,
against hand-computed and Monte-Carlo expectations (fast, no registration)."""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from cvsd_ros.relocalizer import CovarianceFloor, pose_covariance

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_covariance", REPO / "bench" / "covariance.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_covariance"] = module
    spec.loader.exec_module(module)
    return module


def _rot(axis, angle):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle).as_matrix()


def test_pose_error_is_the_left_perturbation_of_pose_covariance(bench):
    T_ref = np.eye(4)
    T_ref[:3, :3] = _rot([0.2, -0.3, 1.0], 1.1)
    T_ref[:3, 3] = [10.0, -4.0, 1.5]
    dt, phi = np.array([0.05, -0.02, 0.01]), np.array([0.003, -0.001, 0.004])
    T_est = np.eye(4)
    T_est[:3, :3] = _rot(phi, np.linalg.norm(phi)) @ T_ref[:3, :3]  # exp([phi]x) R
    T_est[:3, 3] = T_ref[:3, 3] + dt
    np.testing.assert_allclose(bench.pose_error(T_est, T_ref), np.r_[dt, phi], atol=1e-12)


def test_coverage_hand_computed(bench):
    cov = np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4])       # sigma 0.1 m, 0.01 rad
    errors = np.array([
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],          # inside everything
        [0.25, 0.0, 0.0, 0.0, 0.0, 0.0],         # 2.5 sigma in x: d2 6.25 < 7.81, outside 2 sigma per axis
        [0.3, 0.0, 0.0, 0.0, 0.0, 0.0],          # d2 9 > 7.81 (position), < 12.59 (6-dof)
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.04],         # rotation 4 sigma: d2 16, outside everywhere
    ])
    s = bench.coverage(errors, np.repeat(cov[None], 4, axis=0))
    assert s["n"] == 4
    assert s["share_position_3dof"] == pytest.approx(3 / 4)   # rows 0, 1, 3
    assert s["share_rotation_3dof"] == pytest.approx(3 / 4)   # rows 0, 1, 2
    assert s["share_6dof"] == pytest.approx(3 / 4)            # rows 0, 1, 2
    assert s["share_per_axis_2sigma"]["x"] == pytest.approx(2 / 4)
    assert s["share_per_axis_2sigma"]["rz"] == pytest.approx(3 / 4)
    assert s["share_per_axis_2sigma"]["y"] == 1.0


def test_calibrated_gaussian_errors_give_95_percent(bench):
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-3 + np.eye(6) * 1e-4
    errors = rng.multivariate_normal(np.zeros(6), cov, size=20000)
    s = bench.coverage(errors, np.repeat(cov[None], len(errors), axis=0))
    for key in ("share_6dof", "share_position_3dof", "share_rotation_3dof"):
        assert s[key] == pytest.approx(0.95, abs=0.01), key
    for axis, share in s["share_per_axis_2sigma"].items():
        assert share == pytest.approx(0.954, abs=0.01), axis


def test_choose_floors_recovers_the_missing_noise(bench):
    """Errors with sigma 0.1 m / 0.5 deg against a raw covariance 100x too small: the chosen
    floors are near the noise that reaches the 95 % shares (chi2_3: sqrt(7.81) sigma per 3-D)."""
    rng = np.random.default_rng(1)
    n = 4000
    errors = np.c_[rng.normal(0, 0.1, (n, 3)), rng.normal(0, math.radians(0.5), (n, 3))]
    raw = np.repeat(np.diag([1e-4] * 3 + [1e-8] * 3)[None], n, axis=0)
    position, rotation = bench.choose_floors(errors, raw)
    assert position == pytest.approx(0.1, abs=0.01)
    assert math.degrees(rotation) == pytest.approx(0.5, abs=0.03)
    covs = raw + np.diag(bench.floor_variances(position, rotation))[None]
    s = bench.coverage(errors, covs)
    assert s["share_position_3dof"] >= 0.95 and s["share_rotation_3dof"] >= 0.95
    # The grid's step below the choice misses the target (it is the smallest).
    smaller = raw + np.diag(bench.floor_variances(position - 0.005, rotation))[None]
    assert bench.coverage(errors, smaller)["share_position_3dof"] < 0.95


def test_floor_shortcut_equals_pose_covariance_with_floor(bench):
    rng = np.random.default_rng(2)
    p = rng.uniform(-20, 20, (300, 3))
    T = np.eye(4)
    T[:3, :3] = _rot([0, 0, 1], 0.7)
    T[:3, 3] = [3.0, 1.0, 0.2]
    q = p @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.05, p.shape)
    floor = CovarianceFloor(0.1, 0.01)
    direct = pose_covariance(p, q, T, floor=floor)
    shortcut = pose_covariance(p, q, T) + np.diag(bench.floor_variances(0.1, 0.01))
    np.testing.assert_allclose(direct, shortcut, atol=1e-15)
