"""Calibrating the pose verification's confidence (cvsd_model.verify) on labelled poses.

`fit_weights` fits the logistic model P(right | evidence) = sigmoid(bias + w . features) by
maximum likelihood (scipy's L-BFGS on the mean log loss, a small L2 penalty so that separable
data keeps finite weights). `shift_for_precision` then lowers the bias until, on the same
calibration poses, at most `max_wrong_share` of those at or above `threshold` are wrong:
"min_confidence 0.9 accepts at most 1 wrong pose in 100" is a property the weights are made to
have on calibration data, and reported on other data.

Poses are rows of `features` (cvsd_model.verify.FEATURES order) with a boolean label (right =
within the benchmark's 1 m / 2 deg of the reference).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cvsd_model.verify import FEATURES

__all__ = ["CalibratedWeights", "fit_weights", "shift_for_precision", "predict", "precision_at"]


@dataclass
class CalibratedWeights:
    bias: float
    weights: dict[str, float]
    positives: int
    negatives: int
    log_loss: float
    bias_shift: float = 0.0

    def as_config(self) -> dict[str, float]:
        """The verify.weights section of a recipe."""
        return {"bias": round(self.bias, 4), **{k: round(v, 4) for k, v in self.weights.items()}}


def predict(features: np.ndarray, bias: float, weights: np.ndarray, factor: np.ndarray | None = None) -> np.ndarray:
    """sigmoid(bias + features . weights), times `factor` (cvsd_model.verify.determined) if given."""
    z = np.clip(bias + np.asarray(features, dtype=np.float64) @ np.asarray(weights, dtype=np.float64), -60, 60)
    p = 1.0 / (1.0 + np.exp(-z))
    return p if factor is None else p * np.asarray(factor, dtype=np.float64)


def fit_weights(features: np.ndarray, right: np.ndarray, l2: float = 1e-3) -> CalibratedWeights:
    """Maximum-likelihood logistic weights (features standardised for the fit, reported raw)."""
    from scipy.optimize import minimize

    X = np.asarray(features, dtype=np.float64)
    y = np.asarray(right, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != len(FEATURES) or len(X) != len(y):
        raise ValueError(f"features must be (N, {len(FEATURES)}) with one label each, got {X.shape} / {y.shape}")
    if y.min() == y.max():
        raise ValueError("calibration needs both right and wrong poses")
    mean, scale = X.mean(axis=0), X.std(axis=0)
    scale[scale == 0] = 1.0
    Z = (X - mean) / scale

    def loss(theta):
        z = theta[0] + Z @ theta[1:]
        # log(1 + exp(-z)) for right, log(1 + exp(z)) for wrong, stably
        value = np.mean(np.logaddexp(0.0, -z) * y + np.logaddexp(0.0, z) * (1 - y)) + l2 * np.sum(theta[1:] ** 2)
        p = 1.0 / (1.0 + np.exp(-np.clip(z, -60, 60)))
        grad_z = (p - y) / len(y)
        grad = np.concatenate([[grad_z.sum()], Z.T @ grad_z + 2 * l2 * theta[1:]])
        return value, grad

    result = minimize(loss, np.zeros(len(FEATURES) + 1), jac=True, method="L-BFGS-B")
    w = result.x[1:] / scale
    b = result.x[0] - float(w @ mean)
    return CalibratedWeights(bias=float(b), weights=dict(zip(FEATURES, map(float, w))),
                             positives=int(y.sum()), negatives=int(len(y) - y.sum()), log_loss=float(result.fun))


def precision_at(confidence: np.ndarray, right: np.ndarray, threshold: float) -> tuple[int, int]:
    """(poses at or above `threshold`, of them wrong)."""
    accepted = np.asarray(confidence) >= threshold
    return int(accepted.sum()), int((accepted & ~np.asarray(right, dtype=bool)).sum())


def shift_for_precision(calibrated: CalibratedWeights, features: np.ndarray, right: np.ndarray, *,
                        threshold: float = 0.9, max_wrong_share: float = 0.01, step: float = 0.25,
                        max_shift: float = 40.0, factor: np.ndarray | None = None) -> CalibratedWeights:
    """Lower the bias in `step`s until the wrong poses at or above `threshold` are at most
    floor(max_wrong_share x accepted) on these poses (so with fewer than 100 accepted, none).
    `factor`: each pose's degeneracy factor, applied as the confidence applies it."""
    w = np.array([calibrated.weights[k] for k in FEATURES])
    right = np.asarray(right, dtype=bool)
    shift = 0.0
    while shift < max_shift:
        accepted, wrong = precision_at(predict(features, calibrated.bias - shift, w, factor), right, threshold)
        if wrong <= int(max_wrong_share * accepted):
            break
        shift += step
    return CalibratedWeights(calibrated.bias - shift, dict(calibrated.weights), calibrated.positives,
                             calibrated.negatives, calibrated.log_loss, bias_shift=shift)
