"""Registration metrics as in the paper's "Evaluation Metrics": success rates at the strict /
relaxed / loose thresholds (`cvsd_model.geometry.SUCCESS_THRESHOLDS`), median RTE / RRE over all
pairs (failures included, not conditioned on success), and the AUROC of a confidence score
for separating successes from failures.

A failed run (no transform) is scored with infinite errors: it counts as a failure at every
threshold and pulls the median up, never down.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

from cvsd_model.geometry import SUCCESS_THRESHOLDS, relative_errors

__all__ = ["registration_errors", "success_flags", "success_rates", "finite_median", "auroc"]


def registration_errors(T_est, T_gt) -> tuple[float, float]:
    """(RTE m, RRE deg) of an estimate; (inf, inf) when there is none or it is not finite."""
    if T_est is None:
        return math.inf, math.inf
    T_est = np.asarray(T_est, dtype=np.float64)
    if T_est.shape != (4, 4) or not np.isfinite(T_est).all():
        return math.inf, math.inf
    return relative_errors(T_est, T_gt)


def success_flags(rte, rre, max_rte_m: float, max_rre_deg: float) -> np.ndarray:
    """Boolean per pair: RTE < max_rte_m and RRE < max_rre_deg (strict inequalities, as
    `cvsd_model.geometry.is_success`); NaN errors are failures."""
    rte = np.asarray(rte, dtype=np.float64)
    rre = np.asarray(rre, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return (rte < max_rte_m) & (rre < max_rre_deg)


def success_rates(rte, rre, thresholds: Iterable[tuple[float, float]] = SUCCESS_THRESHOLDS
                  ) -> list[float]:
    """Fraction of pairs that succeed at each (max_rte_m, max_rre_deg); NaN for no pairs."""
    rte = np.asarray(rte, dtype=np.float64)
    if rte.size == 0:
        return [math.nan for _ in thresholds]
    return [float(success_flags(rte, rre, t, r).mean()) for t, r in thresholds]


def finite_median(values) -> float:
    """Median over all values, infinities included (so failures count); NaN for none."""
    values = np.asarray(values, dtype=np.float64)
    values = values[~np.isnan(values)]
    return float(np.median(values)) if values.size else math.nan


def auroc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Area under the ROC curve of `scores` for the positive `labels` (Mann-Whitney U, ties
    counted half). NaN when only one class is present. Equals sklearn's roc_auc_score."""
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels, dtype=bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(scores.size, dtype=np.float64)
    # average ranks over ties (1-based)
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    tie_rank = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(tie_rank, counts)
    u = ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))
