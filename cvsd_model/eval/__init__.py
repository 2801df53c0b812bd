"""Evaluation helpers: registration success rates, error summaries and confidence AUROC."""
from cvsd_model.eval.metrics import (
    auroc,
    finite_median,
    registration_errors,
    success_flags,
    success_rates,
)

__all__ = ["auroc", "finite_median", "registration_errors", "success_flags", "success_rates"]
