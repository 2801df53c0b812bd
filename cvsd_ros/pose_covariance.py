"""The covariance a relocalized pose is published with (plain Python, no rclpy).

`pose_covariance`: the 6x6 covariance of a registration from its inlier residuals (point-to-
point Gauss-Newton information), so a direction the inliers do not constrain gets a large
variance; `covariance_at_base`: the same moved from the sensor to the base frame; and
`CovarianceFloor`: standard deviations added to every reported covariance (the accuracy of the
reference the floors were measured against, bench/covariance.py). Verified poses use
cvsd_model.verify.information_covariance instead (point-to-plane, the degenerate directions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CovarianceFloor", "pose_covariance", "covariance_at_base", "RESIDUAL_SIGMA_FLOOR_M", "MAX_VARIANCE"]

# Residual standard deviation never taken below this [m]: on noise-free (simulated) data the
# LGR residuals can be ~0 and a zero covariance would claim impossible certainty.
RESIDUAL_SIGMA_FLOOR_M = 0.01
# Largest variance reported in any direction [m^2 or rad^2]: a direction the inliers do not
# constrain (e.g. rotation about a line of collinear inliers) gets this instead of infinity.
MAX_VARIANCE = 1.0e4


# ----------------------------------------------------------------------------- covariance


def _skew(v: np.ndarray) -> np.ndarray:
    """(K, 3) -> (K, 3, 3) cross-product matrices [v]x."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


@dataclass(frozen=True)
class CovarianceFloor:
    """Standard deviations added (as variances) to every reported pose covariance.

    The inlier model of `pose_covariance` sees only the residuals of the correspondences it was
    given; it cannot see a map that is itself off by a few centimetres, superpoints that sit on
    different physical points in the two clouds, or the correlation between nearby residuals.
    Adding position_m^2 (x, y, z) and rotation_rad^2 (roll, pitch, yaw) keeps the reported
    uncertainty from falling below what such errors make possible (checked against real errors
    by bench/covariance.py, docs/benchmarks_history.md, Covariance).
    """

    position_m: float = 0.0
    rotation_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position_m", "rotation_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"covariance floor {name} must be a finite value >= 0, got {value}")

    def variances(self) -> np.ndarray:
        return np.array([self.position_m**2] * 3 + [self.rotation_rad**2] * 3)


def pose_covariance(source_points: np.ndarray, target_points: np.ndarray, transform: np.ndarray,
                    floor: CovarianceFloor | None = None) -> np.ndarray:
    """6 x 6 covariance of the pose `transform` (T_map_query) from its inlier correspondences.

    Model (Gauss-Newton / Cramer-Rao under i.i.d. isotropic Gaussian residuals): inlier pair i
    is a query-frame point p_i and a map-frame point q_i with q_i = R p_i + t + e_i,
    e_i ~ N(0, sigma^2 I). Perturb the pose by a translation dt (map axes) and a rotation phi
    (map axes, about the sensor position t), the parameterisation of ROS
    PoseWithCovariance (x, y, z, rotation about X, Y, Z, all in the header frame):

        q_i ~ exp([phi]x) R p_i + t + dt   ->   J_i = [ I_3 | -[R p_i]x ]          (3 x 6)

    sigma^2 is estimated from the residuals r_i = q_i - (R p_i + t):
    sigma^2 = sum |r_i|^2 / (3K - 6), floored at RESIDUAL_SIGMA_FLOOR_M^2, and

        Cov = sigma^2 (sum_i J_i^T J_i)^-1.

    So translation uncertainty falls as 1/K and rotation uncertainty also with the inliers'
    spread around the sensor (lever arm). Directions the inliers do not constrain (fewer than
    three inliers, or collinear ones) get MAX_VARIANCE instead of infinity. The residuals of
    nearby superpoint pairs are not truly independent, so treat the result as optimistic: it
    ranks good and poor alignments, and is not a calibrated error bound on its own; `floor`
    (see CovarianceFloor) adds the error sources it cannot see.
    Returns row-major (6, 6) float64, order x, y, z, rx, ry, rz [m^2, rad^2].
    """
    p = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    if p.shape != q.shape:
        raise ValueError(f"inlier source/target shapes differ: {p.shape} vs {q.shape}")
    count = p.shape[0]
    floor_variances = floor.variances() if floor is not None else np.zeros(6)
    if count < 3:
        return np.diag(np.minimum([MAX_VARIANCE] * 6 + floor_variances, MAX_VARIANCE))
    R, t = np.asarray(transform, dtype=np.float64)[:3, :3], np.asarray(transform, dtype=np.float64)[:3, 3]
    lever = p @ R.T                       # R p_i: inlier positions relative to the sensor, map axes
    residuals = q - (lever + t)
    sigma2 = max(float((residuals**2).sum()) / max(3 * count - 6, 1), RESIDUAL_SIGMA_FLOOR_M**2)
    J = np.concatenate([np.broadcast_to(np.eye(3), (count, 3, 3)), -_skew(lever)], axis=2)  # (K, 3, 6)
    information = np.einsum("kai,kaj->ij", J, J)
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    # Tiny eigenvalues are unconstrained directions: their variance is capped, not infinite.
    variances = np.minimum(sigma2 / np.maximum(eigenvalues, sigma2 / MAX_VARIANCE), MAX_VARIANCE)
    covariance = (eigenvectors * variances) @ eigenvectors.T + np.diag(floor_variances)
    return (covariance + covariance.T) / 2


def covariance_at_base(covariance: np.ndarray, T_map_sensor: np.ndarray, T_map_base: np.ndarray) -> np.ndarray:
    """Move a pose covariance (pose_covariance's parameterisation: map-axis translation, rotation
    about the pose's own origin) from the sensor to the base frame rigidly attached to it.

    Rotating the rigid pair by phi about the sensor moves the base by phi x r, r = t_base - t_sensor
    (map axes); so d(t_base) = dt - [r]x phi, the rotation is the same, and Cov_base = J Cov J^T
    with J = [[I, -[r]x], [0, I]].
    """
    r = np.asarray(T_map_base, dtype=np.float64)[:3, 3] - np.asarray(T_map_sensor, dtype=np.float64)[:3, 3]
    J = np.eye(6)
    J[:3, 3:] = -_skew(r[None])[0]
    out = J @ np.asarray(covariance, dtype=np.float64) @ J.T
    return (out + out.T) / 2


# ----------------------------------------------------------------------------- results
