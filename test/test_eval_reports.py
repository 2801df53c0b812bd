"""cvsd-eval reports: radar plot, overlays, failure detection with calibration / report splits,
and `cvsd-eval report` over results files."""
import json
import math

import numpy as np
import pytest

from cvsd_model.eval.benchmark import RESULTS_FORMAT, THRESHOLD_NAMES, PairResult
from cvsd_model.eval.failure import (acceptance, choose_threshold, failure_detection,
                                     fit_inlier_logistic, split_results)
from cvsd_model.eval.metrics import auroc
from cvsd_model.eval.plots import overlay_png, radar_axes, radar_plot
from cvsd_model.eval.tables import summarize

STRICT = THRESHOLD_NAMES[0]


def _r(key, ok, score, *, sensor="kitti/velodyne", negative=False, sequence="08",
       inliers=50, method="fpfh"):
    rte, rre = (0.1, 0.1) if ok else (5.0, 30.0)
    success = {name: bool(ok and not negative) for name in THRESHOLD_NAMES}
    return PairResult(key, 0, key, key, sensor, sequence, method, negative, None,
                      np.eye(4).tolist(), None if negative else rte, None if negative else rre,
                      success, score, True, inliers, 100, 1.0)


def _summary(benchmark, label, per_sensor):
    results = [_r(f"{s}-{k}", k < round(sr * 10), 0.5, sensor=s)
               for s, sr in per_sensor.items() for k in range(10)]
    return summarize(results, method=label, label=label, benchmark=benchmark)


def test_radar_axes_and_plot(tmp_path):
    helipr = {"helipr/Ouster": 1.0, "helipr/Velodyne": 0.3, "helipr/Avia": 0.6,
              "helipr/Aeva": 0.9}
    summaries = [_summary("kitti", "A", {"kitti/velodyne": 0.9}),
                 _summary("nuscenes", "A", {"nuscenes/LIDAR_TOP": 0.8}),
                 _summary("helipr", "A", helipr),
                 _summary("kitti", "B", {"kitti/velodyne": 0.5})]
    axes, values = radar_axes(summaries)
    assert axes == ["KITTI", "nuScenes", "HeLiPR Ouster", "HeLiPR Velodyne", "HeLiPR Avia",
                    "HeLiPR Aeva"]
    assert values["A"] == pytest.approx({"KITTI": 90.0, "nuScenes": 80.0,
                                         "HeLiPR Ouster": 100.0, "HeLiPR Velodyne": 30.0,
                                         "HeLiPR Avia": 60.0, "HeLiPR Aeva": 90.0})
    assert values["B"] == {"KITTI": 50.0}  # B ran only KITTI: its other axes stay open
    path = radar_plot(summaries, tmp_path / "radar.png")
    from PIL import Image

    with Image.open(path) as image:
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.shape[0] > 400 and (pixels < 200).any()
    with pytest.raises(ValueError, match="at least 3"):
        radar_plot(summaries[:2], tmp_path / "no.png")


def test_overlay_shows_source_orange_over_target_blue(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    target = np.column_stack([rng.uniform(-50, -15, (4000, 2)), np.zeros((4000, 2))])
    source = np.column_stack([rng.uniform(15, 50, (4000, 2)), np.zeros((4000, 2))])
    path = overlay_png(source, target, np.eye(4), tmp_path / "o.png", "RTE 1.000 m")
    with Image.open(path) as image:
        rgb = np.asarray(image.convert("RGB")).astype(int)
    blue = (rgb[..., 2] > 150) & (rgb[..., 0] < 100)
    orange = (rgb[..., 0] > 200) & (rgb[..., 1] > 100) & (rgb[..., 1] < 180) & \
        (rgb[..., 2] < 80)
    half = rgb.shape[1] // 2
    # the target (x < -15) is drawn blue on the left, the source (x > 15) orange on the right
    assert blue[:, :half].sum() > 10 * blue[:, half:].sum()
    assert orange[:, half:].sum() > 10 * orange[:, :half].sum()


# --------------------------------------------------------------------------------------------
# failure detection
# --------------------------------------------------------------------------------------------
def test_split_is_disjoint_deterministic_and_by_sequence():
    results = [_r(f"k{i}", True, 0.5, sequence=f"s{i % 4}") for i in range(200)]
    cal, rep = split_results(results)
    assert len(cal) + len(rep) == 200 and not {r.key for r in cal} & {r.key for r in rep}
    assert 60 < len(cal) < 140
    assert [r.key for r in split_results(results)[0]] == [r.key for r in cal]
    cal_s, rep_s = split_results(results, by="sequence", seed=1)
    assert not {r.sequence for r in cal_s} & {r.sequence for r in rep_s}


def test_threshold_by_hand():
    # scores 0.9..0.1 with correctness  T T F T T F F T F: wrong share at and above each
    # threshold: .9 0/1, .8 0/2, .7 1/3, .6 1/4, .5 1/5, .4 2/6, .3 3/7, .2 3/8, .1 4/9
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1])
    correct = np.array([1, 1, 0, 1, 1, 0, 0, 1, 0], dtype=bool)
    assert choose_threshold(scores, correct, 0.0) == pytest.approx(0.8)
    assert choose_threshold(scores, correct, 0.25) == pytest.approx(0.5)
    assert choose_threshold(scores, correct, 0.34) == pytest.approx(0.4)
    assert choose_threshold(scores, correct, 0.5) == pytest.approx(0.1)
    assert math.isinf(choose_threshold(scores[2:3], correct[2:3], 0.0))


def test_failure_detection_uses_calibration_for_the_threshold_and_reports_on_the_rest():
    rng = np.random.default_rng(0)
    results = []
    for i in range(300):
        ok = i % 3 != 0
        negative = i % 10 == 0
        score = float(np.clip(rng.normal(0.8 if ok and not negative else 0.4, 0.15), 0, 1))
        results.append(_r(f"p{i}", ok, score, negative=negative,
                          inliers=int(30 + 60 * score)))
    header = {"method": "fpfh", "label": "FPFH", "score": "confidence"}
    out = failure_detection(header, results, max_wrong_share=0.05)
    cal, rep = split_results(results)
    cal_scores = np.array([r.score for r in cal])
    cal_ok = np.array([r.succeeded(STRICT) for r in cal])
    assert out["chosen"]["threshold"] == choose_threshold(cal_scores, cal_ok, 0.05)
    rep_scores = np.array([r.score for r in rep])
    rep_ok = np.array([r.succeeded(STRICT) for r in rep])
    assert out["report"]["auroc"] == pytest.approx(auroc(rep_scores, rep_ok))
    # by hand on the report split at the chosen threshold
    tau = out["chosen"]["threshold"]
    accepted = rep_scores >= tau
    assert out["chosen"]["report"]["accepted"] == accepted.sum()
    assert out["chosen"]["report"]["wrong_accepted"] == (accepted & ~rep_ok).sum()
    assert out["chosen"]["report"]["negatives_accepted"] == \
        sum(a and r.negative for a, r in zip(accepted, rep))
    assert out["node_min_confidence"]["report"] == acceptance(rep, 0.9, STRICT)
    # the report split never moves the threshold
    shuffled = [r if r in cal else _r(r.key, r.succeeded(STRICT), 1.0 - r.score,
                                      negative=r.negative) for r in results]
    assert failure_detection(header, shuffled, max_wrong_share=0.05)["chosen"]["threshold"] \
        == tau
    assert out["fitted_confidence"]["inlier_scale"] > 0


def test_logistic_fit_recovers_known_constants():
    rng = np.random.default_rng(1)
    inliers = rng.uniform(0, 100, 20000)
    correct = rng.random(20000) < 1 / (1 + np.exp(-(inliers - 40.0) / 6.0))
    midpoint, scale = fit_inlier_logistic(inliers, correct)
    assert midpoint == pytest.approx(40.0, abs=1.0) and scale == pytest.approx(6.0, rel=0.1)
    assert fit_inlier_logistic(inliers, np.ones_like(correct)) is None


# --------------------------------------------------------------------------------------------
# the report CLI
# --------------------------------------------------------------------------------------------
def _write_run(path, method, label, results, benchmark):
    header = {"type": "run", "format": RESULTS_FORMAT, "method": method, "label": label,
              "score": "confidence", "fingerprint": "x", "settings": {},
              "benchmark": benchmark}
    path.write_text("\n".join([json.dumps(header)] + [json.dumps(r.to_json())
                                                       for r in results]) + "\n")
    return path


def test_report_cli_writes_tables_radar_and_failure(tmp_path, capsys):
    from cvsd_model.cli.eval import main

    sensors = ("helipr/Ouster", "helipr/Velodyne", "helipr/Avia", "helipr/Aeva")
    results = [_r(f"{s}-{k}", k % 4 != 0, 0.9 if k % 4 else 0.2, sensor=s)
               for s in sensors for k in range(8)]
    results += [_r(f"neg-{k}", False, 0.3, negative=True) for k in range(6)]
    a = _write_run(tmp_path / "a.jsonl", "fpfh", "FPFH pipeline", results, "helipr")
    b = _write_run(tmp_path / "b.jsonl", "open3d", "Open3D", results[:16], "helipr")
    assert main(["report", str(a), str(b), "--out", str(tmp_path / "rep"), "--radar",
                 "--failure", "--max-wrong-share", "0.1"]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "strict Ouster (same)" in md and "| FPFH pipeline | 75.0 | 75.0 | 75.0 | 75.0 |" in md
    assert (tmp_path / "rep" / "report-radar.png").stat().st_size > 1000
    failure = json.loads((tmp_path / "rep" / "report-failure.json").read_text())
    assert [f["method"] for f in failure] == ["fpfh", "open3d"]
    assert failure[0]["report"]["auroc"] == pytest.approx(1.0)
    assert main(["report", str(a), "--out", str(tmp_path / "rep"), "--overlays", "1"]) == 2
