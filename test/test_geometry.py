"""Weighted Kabsch, SE(3) helpers and error metrics against independent expectations."""
import math

import numpy as np
import pytest
import torch

from cvsd_model.geometry import (
    invert_transform,
    is_success,
    relative_errors,
    rotation_about_axis,
    transform_points,
    weighted_kabsch,
)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_kabsch_recovers_known_transform_batched():
    rng = np.random.default_rng(0)
    B, K = 8, 50
    R = np.stack([random_rotation(rng) for _ in range(B)])
    t = rng.uniform(-10, 10, size=(B, 3))
    src = rng.uniform(-20, 20, size=(B, K, 3))
    tgt = src @ R.transpose(0, 2, 1) + t[:, None]
    R_est, t_est = weighted_kabsch(torch.tensor(src), torch.tensor(tgt), torch.rand(B, K, dtype=torch.float64) + 0.1)
    np.testing.assert_allclose(R_est.numpy(), R, atol=1e-9)
    np.testing.assert_allclose(t_est.numpy(), t, atol=1e-8)


def test_zero_weighted_outliers_are_ignored():
    rng = np.random.default_rng(1)
    R, t = random_rotation(rng), rng.normal(size=3) * 5
    src = rng.uniform(-10, 10, size=(40, 3))
    tgt = src @ R.T + t
    tgt[:15] = rng.uniform(-50, 50, size=(15, 3))  # gross outliers
    w = np.ones(40)
    w[:15] = 0.0
    R_est, t_est = weighted_kabsch(torch.tensor(src), torch.tensor(tgt), torch.tensor(w))
    np.testing.assert_allclose(R_est.numpy(), R, atol=1e-9)
    np.testing.assert_allclose(t_est.numpy(), t, atol=1e-8)
    # Without the zero weights the same data gives a visibly wrong answer.
    R_bad, _ = weighted_kabsch(torch.tensor(src), torch.tensor(tgt))
    assert np.abs(R_bad.numpy() - R).max() > 1e-2


def test_reflection_is_never_returned():
    # A mirrored target: the best orthogonal map is a reflection; Kabsch must return det = +1.
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 3))
    tgt = src * np.array([1.0, 1.0, -1.0])
    R, _ = weighted_kabsch(torch.tensor(src), torch.tensor(tgt))
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-9)


def test_degenerate_weights_stay_finite():
    rng = np.random.default_rng(3)
    src = torch.tensor(rng.normal(size=(10, 3)))
    tgt = src + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    R, t = weighted_kabsch(src, tgt, torch.zeros(10, dtype=torch.float64))
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    # uniform fallback: the pure translation is recovered
    np.testing.assert_allclose(t.numpy(), [1.0, 2.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(R.numpy(), np.eye(3), atol=1e-9)


def test_kabsch_passes_gradcheck_float64():
    rng = np.random.default_rng(4)
    R, t = random_rotation(rng), rng.normal(size=3)
    src = rng.normal(size=(12, 3)) * 3
    tgt = src @ R.T + t + rng.normal(size=(12, 3)) * 0.05
    src_t = torch.tensor(src, requires_grad=True)
    tgt_t = torch.tensor(tgt, requires_grad=True)
    w = torch.tensor(rng.uniform(0.2, 1.0, size=12), requires_grad=True)

    def fn(a, b, c):
        Rr, tt = weighted_kabsch(a, b, c)
        return torch.cat([Rr.reshape(-1), tt])

    assert torch.autograd.gradcheck(fn, (src_t, tgt_t, w), eps=1e-6, atol=1e-5)


def test_relative_errors_match_hand_computation():
    T_gt = np.eye(4)
    T_est = np.eye(4)
    T_est[:3, :3] = rotation_about_axis([0, 0, 1], math.radians(3.0))
    T_est[:3, 3] = [0.3, 0.4, 0.0]  # 3-4-5 triangle: 0.5 m
    rte, rre = relative_errors(T_est, T_gt)
    assert rte == pytest.approx(0.5, abs=1e-12)
    assert rre == pytest.approx(3.0, abs=1e-9)
    assert not is_success(T_est, T_gt, 0.5, 1.0)       # RTE equals the threshold: not below it
    assert is_success(T_est, T_gt, 0.51, 3.01)
    assert not is_success(T_est, T_gt, 2.0, 2.0)       # rotation fails


def test_transform_and_inverse_round_trip():
    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.normal(size=3)
    pts = rng.normal(size=(20, 4))
    back = transform_points(invert_transform(T), transform_points(T, pts))
    np.testing.assert_allclose(back, pts, atol=1e-12)
    # intensity column untouched, torch path agrees with numpy path
    np.testing.assert_allclose(transform_points(torch.tensor(T), torch.tensor(pts)).numpy(), transform_points(T, pts))
