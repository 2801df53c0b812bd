"""Evaluation metrics and the benchmark report writer against hand-computed values."""
import math

import numpy as np

from cvsd_model.eval.metrics import auroc, finite_median, registration_errors, success_rates
from cvsd_model.eval.report import write_markdown_section


def test_success_rates_at_the_paper_thresholds():
    rte = [0.1, 0.7, 1.5, 3.0, math.inf]
    rre = [0.5, 1.5, 4.0, 0.1, math.inf]
    # pair 0 passes all three; pair 1 passes 1 m/2 deg and 2 m/5 deg; pair 2 only 2 m/5 deg;
    # pair 3 fails on translation everywhere; pair 4 is a failed run.
    assert success_rates(rte, rre) == [0.2, 0.4, 0.6]
    assert finite_median(rte) == 1.5


def test_failed_run_counts_as_infinite_error():
    assert registration_errors(None, np.eye(4)) == (math.inf, math.inf)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    assert registration_errors(bad, np.eye(4)) == (math.inf, math.inf)


def test_auroc_by_hand():
    # positives 0.9, 0.4; negatives 0.5, 0.1: of the 4 (pos, neg) pairs, 3 are ordered right.
    assert auroc([0.9, 0.4, 0.5, 0.1], [True, True, False, False]) == 0.75
    # a tie between a positive and a negative counts one half
    assert auroc([0.5, 0.5], [True, False]) == 0.5
    assert math.isnan(auroc([0.3, 0.2], [True, True]))


def test_report_rewrites_only_its_own_section(tmp_path):
    doc = tmp_path / "benchmarks.md"
    write_markdown_section(doc, "a", "Alpha", "first")
    write_markdown_section(doc, "b", "Beta", "other")
    write_markdown_section(doc, "a", "Alpha", "second")
    text = doc.read_text()
    assert text.count("## Alpha") == 1 and "second" in text and "first" not in text
    assert "<!-- b:start -->\nother\n<!-- b:end -->" in text
