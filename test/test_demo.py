"""cvsd-demo, the README's main job (issue 20): it runs end to end and its exit status says
whether its poses were right; the picture of the run is drawn."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cvsd_ros import demo

REPO = Path(__file__).resolve().parents[1]


class FakeListener:
    """What DemoListener records, filled by hand: poses with known errors."""

    def __init__(self, poses: dict, truth: dict, results: dict, final: dict):
        import threading

        self.lock = threading.Lock()
        self.poses, self.ground_truth, self.results, self.latest = poses, truth, results, final


def shifted(dx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = dx
    return T


def listener_with(errors_m: list[float | None]) -> FakeListener:
    """One scan per entry: a published pose `error` m off its ground truth, or None: rejected."""
    poses, truth, results = {}, {}, {}
    for i, error in enumerate(errors_m):
        stamp = (i + 1) * 100_000_000
        truth[stamp] = np.eye(4)
        results[stamp] = {"state": "localized" if error is not None else "low_confidence", "confidence": "0.95",
                          "latency_ms": "300"}
        if error is not None:
            poses[stamp] = shifted(error)
    final = {"queries_registered": str(len(errors_m)), "queries_dropped": "0"}
    return FakeListener(poses, truth, results, final)


@pytest.mark.parametrize("errors, expected", [
    ([0.01] * 10, 0),                          # all right
    ([0.01] * 9 + [None], 0),                  # 9 of 10 right, one rejected: 90 % passes
    ([0.01] * 8 + [None, None], 1),            # 8 of 10: fewer than 90 %
    ([0.01] * 19 + [1.5], 1),                  # 95 % right, but one accepted pose 1.5 m off
    ([0.01] * 9 + [0.8], 0),                   # 0.8 m off is not right, not wrong either: 90 %
    ([None] * 5, 1),                           # a node that publishes nothing is not right
])
def test_the_demo_fails_when_its_poses_are_wrong(errors, expected, tmp_path, capsys):
    status, outcomes, _ = demo._report(listener_with(errors), died=False, returncode=0, failure="",
                                       node_log=tmp_path / "log")
    assert status == expected, capsys.readouterr()
    assert len(outcomes) == len(errors)
    assert [o.accepted for o in outcomes] == [e is not None for e in errors]
    for outcome, error in zip(outcomes, errors):
        if error is not None:
            assert outcome.error_m == pytest.approx(error)


def test_cvsd_demo_end_to_end_passes_and_draws_the_run(tmp_path):
    """The README's command on a shorter bag: the node in its own process, the bag played into
    it, every registered scan right, exit 0, and the picture written."""
    plot = tmp_path / "run.png"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
               ROS_DOMAIN_ID=str(30 + os.getpid() % 60), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    result = subprocess.run([sys.executable, "-m", "cvsd_ros.demo", "--frames", "4", "--plot", str(plot)],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-4000:]
    assert "right poses (within 0.5 m & 1.0 deg): 4 of 4 registered scans (100%" in output, output[-3000:]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 20_000
