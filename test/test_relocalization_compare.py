"""bench/relocalization.py --compare: two runs of one split, query by query (issue 21's check that
describing a map once answers as describing it per submap did)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import relocalization  # noqa: E402  (bench/relocalization.py)


def _bench():
    return relocalization


def _run(verdicts, commit):
    rows = [{"set": "town", "kind": "vlp16", "label": "positive", "accepted": accepted, "right": right,
             "seconds": seconds} for accepted, right, seconds in verdicts]
    record = {"command": "bench/relocalization.py", "commit": commit, "dirty": False, "date": "2026-12-22",
              "machine": "x86_64", "cpu_flags": ["avx2"]}
    return {"split": "report", "record": record, "rows": rows}


def test_changed_verdicts_and_wrong_acceptances_are_counted():
    bench = _bench()
    a = _run([(True, True, 1.0), (True, True, 2.0), (False, False, 3.0)], "aaa")
    b = _run([(True, True, 1.0), (True, False, 1.0), (False, False, 1.0)], "bbb")
    text = bench.describe_comparison_markdown(a, b, ["a.json", "b.json"])
    assert "| town | vlp16 | 3 | 2 / 1 | 0 / 1 | 1 | 2.00 / 1.00 |" in text
    assert "Verdicts changed: 1 of 3 queries." in text and "commit aaa" in text and "commit bbb" in text


def test_runs_of_other_queries_are_refused():
    bench = _bench()
    a = _run([(True, True, 1.0)], "aaa")
    b = _run([(True, True, 1.0), (True, True, 1.0)], "bbb")
    with pytest.raises(ValueError, match="same queries"):
        bench.describe_comparison_markdown(a, b, ["a", "b"])
