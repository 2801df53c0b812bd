"""Failure detection, the number a relocalizer lives by: how well a method's own score tells
right poses from wrong ones, and how many wrong poses pass the node's ``min_confidence``.

Per method (one results file each; cvsd_model.eval.benchmark):

- every pair is labelled *correct* when its pose succeeds at `success_threshold` (default the
  strict 0.5 m / 1 deg) and *wrong* otherwise; negatives (``negative: true``: same-map
  wrong-place pairs, unrelated scans; no correct pose exists) are always wrong; a run that
  raised is wrong with score -inf;
- pairs are split into a *calibration* and a disjoint *report* split (``split_results``: by a
  seeded hash of the pair key, or of the sequence, so that whole sequences stay on one side);
- on the calibration split only: the score threshold (the method's ``min_confidence``) is the
  lowest one at which the share of wrong poses among those at or above it is at most
  `max_wrong_share` (the largest coverage under that bound); for methods whose confidence is
  the project's ``sigmoid((inliers - midpoint) / scale)``, the two constants are refitted by
  logistic regression of correctness on the inlier count;
- on the report split only: AUROC of the score for correct vs wrong (cvsd_model.eval.metrics
  .auroc), and at the chosen threshold (and at the node's configured `min_confidence`, for the
  methods whose score is that confidence) the number of accepted poses, the share of wrong ones
  among them, how many negatives were accepted, and the coverage (accepted correct / correct).
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvsd_model.eval.benchmark import THRESHOLD_NAMES, PairResult
from cvsd_model.eval.metrics import auroc
from cvsd_model.eval.tables import jsonable

__all__ = [
    "split_results",
    "choose_threshold",
    "acceptance",
    "fit_inlier_logistic",
    "failure_detection",
    "failure_report",
    "failure_markdown",
    "write_failure_report",
    "NODE_MIN_CONFIDENCE",
]

#: register_node's default min_confidence (config/register_node.yaml).
NODE_MIN_CONFIDENCE = 0.9
#: Methods whose score is the project's confidence (the node's min_confidence applies).
PIPELINE_METHODS = ("cvsd", "fpfh", "dinov2-projection")


def _unit_hash(text: str) -> float:
    return int(hashlib.sha256(text.encode()).hexdigest()[:15], 16) / float(16 ** 15)


def split_results(results: Sequence[PairResult], calibration_fraction: float = 0.5, *,
                  by: str = "key", seed: int = 0) -> tuple[list[PairResult], list[PairResult]]:
    """(calibration, report): a pair goes to calibration when the hash of
    ``f"{seed}:{key}"`` (by="key") or ``f"{seed}:{sequence}"`` (by="sequence") falls below
    `calibration_fraction`; the same pair lands on the same side in every method's run."""
    if by not in ("key", "sequence"):
        raise ValueError(f"split by 'key' or 'sequence', got {by!r}")
    calibration, report = [], []
    for r in results:
        value = r.key if by == "key" else r.sequence
        (calibration if _unit_hash(f"{seed}:{value}") < calibration_fraction
         else report).append(r)
    return calibration, report


def _labels(results: Sequence[PairResult], threshold: str) -> tuple[np.ndarray, np.ndarray]:
    scores = np.array([r.score for r in results], dtype=np.float64)
    correct = np.array([(not r.negative) and r.succeeded(threshold) for r in results],
                       dtype=bool)
    return scores, correct


def choose_threshold(scores: np.ndarray, correct: np.ndarray, max_wrong_share: float
                     ) -> float:
    """The lowest score threshold whose accepted set (score >= it) holds at most
    `max_wrong_share` wrong poses and at least one pose; +inf when there is none."""
    finite = np.unique(scores[np.isfinite(scores)])
    best = math.inf
    for threshold in finite[::-1]:  # from the highest score down
        accepted = scores >= threshold
        wrong = np.count_nonzero(accepted & ~correct)
        if wrong <= max_wrong_share * np.count_nonzero(accepted):
            best = float(threshold)
    return best


def acceptance(results: Sequence[PairResult], threshold: float, success: str
               ) -> dict[str, Any]:
    """Accepted poses at `threshold` (score >= it), the wrong ones among them, negatives
    accepted, and the coverage of the correct poses."""
    scores, correct = _labels(results, success)
    negative = np.array([r.negative for r in results], dtype=bool)
    accepted = scores >= threshold
    n_acc = int(accepted.sum())
    wrong = int((accepted & ~correct).sum())
    return {"threshold": threshold, "accepted": n_acc, "wrong_accepted": wrong,
            "wrong_share": wrong / n_acc if n_acc else math.nan,
            "negatives_accepted": int((accepted & negative).sum()),
            "negatives": int(negative.sum()),
            "coverage": float((accepted & correct).sum() / correct.sum()) if correct.any()
            else math.nan}


def fit_inlier_logistic(inliers: np.ndarray, correct: np.ndarray, iterations: int = 100,
                        l2: float = 1e-6) -> tuple[float, float] | None:
    """(midpoint, scale) of P(correct) = sigmoid((inliers - midpoint) / scale) by Newton's
    method on the (lightly L2-regularised) log-likelihood; None when one class is missing or
    the fit does not increase with the inliers."""
    x = np.asarray(inliers, dtype=np.float64)
    y = np.asarray(correct, dtype=np.float64)
    if y.min(initial=1) == y.max(initial=0) or len(x) < 2:
        return None
    mean, std = x.mean(), x.std() or 1.0
    z = (x - mean) / std
    w = np.zeros(2)
    X = np.column_stack([np.ones_like(z), z])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -50, 50)))
        grad = X.T @ (y - p) - l2 * w
        hess = -(X.T * (p * (1 - p))) @ X - l2 * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    if w[1] <= 0:
        return None
    scale = std / w[1]
    return float(mean - w[0] * scale), float(scale)


def failure_detection(header: dict[str, Any], results: Sequence[PairResult], *,
                      max_wrong_share: float = 0.01, success_threshold: str = THRESHOLD_NAMES[0],
                      calibration_fraction: float = 0.5, split_by: str = "key", seed: int = 0,
                      node_min_confidence: float = NODE_MIN_CONFIDENCE) -> dict[str, Any]:
    """One method's failure-detection numbers (see the module doc)."""
    calibration, report = split_results(results, calibration_fraction, by=split_by, seed=seed)
    cal_scores, cal_correct = _labels(calibration, success_threshold)
    rep_scores, rep_correct = _labels(report, success_threshold)
    threshold = choose_threshold(cal_scores, cal_correct, max_wrong_share)
    method = header.get("method", "")
    out: dict[str, Any] = {
        "method": method, "label": header.get("label", method),
        "score": header.get("score", ""), "success_threshold": success_threshold,
        "max_wrong_share": max_wrong_share, "split_by": split_by, "seed": seed,
        "calibration": {"pairs": len(calibration), "correct": int(cal_correct.sum()),
                        "negatives": sum(r.negative for r in calibration),
                        "auroc": auroc(cal_scores, cal_correct)},
        "report": {"pairs": len(report), "correct": int(rep_correct.sum()),
                   "negatives": sum(r.negative for r in report),
                   "auroc": auroc(rep_scores, rep_correct)},
        "chosen": {"threshold": threshold,
                   "calibration": acceptance(calibration, threshold, success_threshold),
                   "report": acceptance(report, threshold, success_threshold)},
    }
    if method in PIPELINE_METHODS:
        out["node_min_confidence"] = {
            "threshold": node_min_confidence,
            "report": acceptance(report, node_min_confidence, success_threshold)}
        inliers = np.array([-1 if r.num_inliers is None else r.num_inliers
                            for r in calibration], dtype=np.float64)
        fit = fit_inlier_logistic(inliers, cal_correct)
        out["fitted_confidence"] = None if fit is None else \
            {"inlier_midpoint": fit[0], "inlier_scale": fit[1]}
    return out


def failure_report(runs: Sequence[tuple[dict[str, Any], Sequence[PairResult]]],
                   **kwargs: Any) -> list[dict[str, Any]]:
    """failure_detection of every (header, results) run."""
    return [failure_detection(header, results, **kwargs) for header, results in runs]


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "none"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def failure_markdown(report: Sequence[dict[str, Any]]) -> str:
    """Markdown table: per method AUROC and wrong-pose shares on the report split."""
    lines = ["| Method | score | report pairs (correct / negatives) | AUROC (report) | "
             "threshold (from calibration) | accepted | wrong among accepted | negatives "
             "accepted | coverage | at node min_confidence 0.9: accepted / wrong |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for entry in report:
        rep, chosen = entry["report"], entry["chosen"]["report"]
        node = entry.get("node_min_confidence", {}).get("report")
        node_text = f"{node['accepted']} / {node['wrong_accepted']}" if node else "-"
        lines.append(
            f"| {entry['label']} | {entry['score']} | {rep['pairs']} ({rep['correct']} / "
            f"{rep['negatives']}) | {_fmt(rep['auroc'])} | {_fmt(entry['chosen']['threshold'])}"
            f" | {chosen['accepted']} | {chosen['wrong_accepted']} "
            f"({_fmt(100 * chosen['wrong_share'] if chosen['accepted'] else math.nan, 1)} %) | "
            f"{chosen['negatives_accepted']} / {chosen['negatives']} | "
            f"{_fmt(chosen['coverage'])} | {node_text} |")
    return "\n".join(lines)


def write_failure_report(report: Sequence[dict[str, Any]], out_dir: str | Path,
                         name: str) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / f"{name}.md", out / f"{name}.json"
    md.write_text(failure_markdown(report) + "\n")
    js.write_text(json.dumps(jsonable(list(report)), sort_keys=True, indent=1) + "\n")
    return [md, js]
