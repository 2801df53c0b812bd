"""cvsd-eval harness: per-pair JSONL, resume, metric tables against hand computation, the
methods on real pairs through the same harness, the CLI."""
import json
import math

import numpy as np
import pytest

from cvsd_model.datasets.pairs import PairRecord, write_pair_list
from cvsd_model.eval.benchmark import (THRESHOLD_NAMES, BenchmarkError, PairLoader, PairResult,
                                       read_results, run_benchmark)
from cvsd_model.eval.methods import Method, MethodOutput, make_method
from cvsd_model.eval.tables import markdown_table, summarize, tables_json, timing_table

STRICT, RELAXED, LOOSE = THRESHOLD_NAMES


def _yaw(deg, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T


# --------------------------------------------------------------------------------------------
# tables against a hand computation
# --------------------------------------------------------------------------------------------
def _result(k, sensor, rte, rre, time_s=1.0, negative=False, error="", conf=0.5):
    ok = {name: (not negative and rte < t and rre < r)
          for name, (t, r) in zip(THRESHOLD_NAMES, ((0.5, 1), (1, 2), (2, 5)))}
    return PairResult(f"s{k}|t{k}", k, f"s{k}", f"t{k}", sensor, "seq", "m", negative,
                      None, None if error else np.eye(4).tolist(), None if negative else rte,
                      None if negative else rre, ok, conf, True, 10, 20, time_s,
                      {"ransac": time_s / 2}, error)


FIXED = [
    _result(0, "helipr/Ouster", 0.10, 0.20, 1.0),     # success at all three
    _result(1, "helipr/Ouster", 0.70, 0.50, 2.0),     # relaxed and loose
    _result(2, "helipr/Ouster", 0.30, 3.00, 3.0),     # loose only (rotation)
    _result(3, "helipr/Velodyne", 1.50, 4.90, 4.0),   # loose only
    _result(4, "helipr/Velodyne", math.inf, math.inf, 5.0, error="ValueError: x"),
    _result(5, "helipr/Velodyne", 0.49, 0.99, 6.0),   # success at all three (just)
    _result(6, "helipr/Velodyne", 0.0, 0.0, 7.0, negative=True),  # not in the tables
]


def test_tables_match_a_hand_computation():
    summary = summarize(FIXED, method="m", label="Method M")
    a = summary["all"]
    assert a["pairs"] == 6 and summary["negatives"] == 1 and a["errors"] == 1
    # strict: pairs 0, 5; relaxed: 0, 1, 5; loose: 0, 1, 2, 3, 5
    assert a["sr"][STRICT] == pytest.approx(2 / 6)
    assert a["sr"][RELAXED] == pytest.approx(3 / 6)
    assert a["sr"][LOOSE] == pytest.approx(5 / 6)
    # medians over all six, the failure's inf included: RTE sorted .1 .3 .49 .7 1.5 inf
    assert a["median_rte_m"] == pytest.approx((0.49 + 0.70) / 2)
    assert a["median_rre_deg"] == pytest.approx((0.99 + 3.00) / 2)   # .2 .5 .99 3 4.9 inf
    assert a["median_time_s"] == pytest.approx(3.5) and a["mean_time_s"] == pytest.approx(3.5)
    assert a["stage_median_s"]["ransac"] == pytest.approx(1.75)
    ouster, velodyne = summary["sensors"]["helipr/Ouster"], summary["sensors"]["helipr/Velodyne"]
    assert ouster["pairs"] == 3 and velodyne["pairs"] == 3
    assert ouster["sr"][STRICT] == pytest.approx(1 / 3)
    assert ouster["sr"][RELAXED] == pytest.approx(2 / 3)
    assert velodyne["sr"][STRICT] == pytest.approx(1 / 3)
    assert velodyne["sr"][LOOSE] == pytest.approx(2 / 3)
    assert velodyne["median_rte_m"] == pytest.approx(1.5)

    single = markdown_table([summary], "single").splitlines()
    assert single[0].startswith("| Method | pairs | SR@2m/5° | SR@1m/2° | SR@0.5m/1°")
    assert single[2] == "| Method M | 6 | 83.3 | 50.0 | 33.3 | 0.595 | 1.995 |"
    sensors = markdown_table([summary], "sensors").splitlines()
    assert "strict Ouster (same) | strict Velodyne 16-beam" in sensors[0]
    assert sensors[2] == "| Method M | 33.3 | 33.3 | 66.7 | 33.3 | 0.595 | 1.995 |"
    assert "| Method M | 6 | 3.500 | 3.500 | 1.750 |" in timing_table([summary])
    data = json.loads(tables_json([summary]))
    assert data[0]["sensors"]["helipr/Velodyne"]["sr"][STRICT] == pytest.approx(1 / 3)


# --------------------------------------------------------------------------------------------
# resume
# --------------------------------------------------------------------------------------------
class Scripted(Method):
    """Returns the ground truth moved by `shift` metres; raises on listed calls."""

    name = "scripted"
    label = "scripted test method"
    score_name = "confidence"

    def __init__(self, shift=0.0, interrupt_at=None, setting=1):
        self.calls, self.shift, self.interrupt_at, self.setting = [], shift, interrupt_at, setting

    def settings(self):
        return {"setting": self.setting}

    def register(self, source, target):
        self.calls.append(source.name)
        if self.interrupt_at is not None and len(self.calls) == self.interrupt_at:
            raise KeyboardInterrupt  # not an Exception: the run stops, as with Ctrl-C
        if source.name.endswith("3.npy"):
            raise RuntimeError("no pose for this one")
        T = np.array(source.extra_T, copy=True)
        T[0, 3] += self.shift
        return MethodOutput(T, 0.9, True, 50, 100, {"stage": 0.01})


class GtLoader:
    """Frames carrying the record's ground truth, so that Scripted can return it."""

    def __call__(self, record):
        class Frame:
            name = record.source
            points = np.zeros((10, 4), np.float32)
            extra_T = record.T_target_source
        return Frame(), Frame()


def _records(n=5):
    return [PairRecord(f"a/{k}.npy", f"b/{k}.npy", _yaw(10 * k, (k, 0, 0)), "x", "s")
            for k in range(n)]


def test_resume_skips_finished_pairs_and_drops_a_half_written_line(tmp_path):
    out = tmp_path / "run.jsonl"
    first = Scripted(shift=0.2, interrupt_at=3)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(_records(), first, out, loader=GtLoader(), progress=False,
                      warm_up=False)
    header, done = read_results(out)
    assert header["method"] == "scripted" and header["settings"] == {"setting": 1}
    assert [r.source for r in done] == ["a/0.npy", "a/1.npy"]
    with out.open("a") as handle:  # a write cut off mid-line
        handle.write('{"type": "pair", "key": "a/2.np')

    second = Scripted(shift=0.2)
    results = run_benchmark(_records(), second, out, loader=GtLoader(), progress=False,
                            warm_up=False)
    assert second.calls == ["a/2.npy", "a/3.npy", "a/4.npy"]  # finished pairs skipped
    assert [r.source for r in results] == [f"a/{k}.npy" for k in range(5)]
    lines = out.read_text().splitlines()
    assert len(lines) == 6 and all(json.loads(line) for line in lines)
    r = results[0]
    assert r.rte_m == pytest.approx(0.2) and r.rre_deg == pytest.approx(0.0, abs=1e-6)
    assert r.success == {STRICT: True, RELAXED: True, LOOSE: True}
    failed = results[3]
    assert failed.error.startswith("RuntimeError: no pose") and failed.transform is None
    assert math.isinf(failed.rte_m) and not any(failed.success.values())
    # a third run has nothing left to do
    third = Scripted(shift=0.2)
    assert len(run_benchmark(_records(), third, out, loader=GtLoader(), progress=False)) == 5
    assert third.calls == []
    # another setting never appends to this file
    with pytest.raises(BenchmarkError, match="never mixes"):
        run_benchmark(_records(), Scripted(setting=2), out, loader=GtLoader(), progress=False)
    # infinite errors survive the JSON round trip
    _, again = read_results(out)
    assert math.isinf(again[3].rte_m)


def test_negatives_are_never_successes(tmp_path):
    records = _records(2)
    records[1] = PairRecord("a/1.npy", "b/1.npy", np.eye(4), "x", "s", {"negative": True})
    results = run_benchmark(records, Scripted(), tmp_path / "n.jsonl", loader=GtLoader(),
                            progress=False, warm_up=False)
    assert results[1].negative and results[1].rte_m is None
    assert not any(results[1].success.values()) and results[1].confidence == 0.9
    assert summarize(results)["all"]["pairs"] == 1


# --------------------------------------------------------------------------------------------
# the methods on a real pair, through the harness and the CLI
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_list(shared_data, tmp_path_factory):
    """The small_gicp outdoor pair, its source turned by 60 deg (a user list, source_offset)."""
    import cvsd_model.io as io

    pairs = {p.name: p for p in io.load_reference_pairs(shared_data)}
    pair = pairs["small_gicp_source_to_target"]
    offset = _yaw(60.0, (2.0, -1.0, 0.0))
    record = PairRecord(pair.src.relative_to(shared_data), pair.tgt.relative_to(shared_data),
                        pair.T_tgt_src @ np.linalg.inv(offset), "gicp/hdl32e", "gicp",
                        {"source_offset": offset.tolist()})
    path = tmp_path_factory.mktemp("lists") / "gicp.json"
    write_pair_list(path, [record])
    return path, record


@pytest.mark.parametrize("name", ["fpfh", "open3d", "kiss-matcher"])
def test_methods_register_a_real_pair_in_the_harness(shared_data, real_list, tmp_path, name):
    if name == "kiss-matcher":
        pytest.importorskip("kiss_matcher")
    _, record = real_list
    method = make_method(name)
    assert "CVSD-Reg" not in method.label or "not CVSD-Reg" in method.label
    results = run_benchmark([record], method, tmp_path / f"{name}.jsonl",
                            loader=PairLoader(shared_data), progress=False, warm_up=False)
    r = results[0]
    assert r.error == "" and r.success[RELAXED], (r.rte_m, r.rre_deg, r.error)
    assert r.time_s > 0 and r.timings


def test_cli_runs_a_user_list_and_writes_tables(shared_data, real_list, tmp_path, capsys):
    from cvsd_model.cli.eval import main

    path, _ = real_list
    argv = ["--benchmark", str(path), "--method", "fpfh", "--root", str(shared_data),
            "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "FPFH descriptors + CVSD-Reg pose pipeline (not CVSD-Reg)" in printed
    assert "| 1 | 100.0 | 100.0 |" in printed
    table = json.loads((tmp_path / "gicp-fpfh.json").read_text())
    assert table[0]["all"]["pairs"] == 1
    assert main(argv) == 0  # resumed: nothing to redo, the same table
    assert len((tmp_path / "gicp-fpfh.jsonl").read_text().splitlines()) == 2
    assert main(["report", str(tmp_path / "gicp-fpfh.jsonl"), "--out", str(tmp_path / "r"),
                 "--overlays", "1", "--root", str(shared_data), "--pairs", str(path)]) == 0
    overlay = tmp_path / "r" / "overlays" / "fpfh-00000.png"
    assert overlay.stat().st_size > 10_000
    assert main(["--benchmark", str(path), "--method", "cvsd", "--root", str(shared_data),
                 "--out", str(tmp_path)]) == 2
    assert "checkpoint" in capsys.readouterr().err


def test_cvsd_method_names_its_checkpoint_and_runs_in_the_harness(tmp_path):
    """An untrained tiny checkpoint: the wiring (label, fingerprint, results), not accuracy."""
    import torch

    from cvsd_model.checkpoint import save_checkpoint
    from test_checkpoint import tiny_network_config, trained_looking_network
    from test_ptv3 import synthetic_cloud

    ckpt = save_checkpoint(trained_looking_network(tiny_network_config()), tmp_path / "tiny",
                           stage="stage2", steps=1)
    overrides = {"device": "cpu", "min_points": 10, "matching.num_superpoints": 64,
                 "ransac.num_hypotheses": 200}
    method = make_method("cvsd", checkpoint=ckpt, overrides=overrides)
    assert method.label == "CVSD-Reg (checkpoint tiny)"
    cloud = synthetic_cloud(num_cells=400, seed=8, dtype=torch.float32).numpy()
    np.save(tmp_path / "a.npy", cloud)
    record = PairRecord("a.npy", "a.npy", np.eye(4), "synthetic", "s")
    results = run_benchmark([record], method, tmp_path / "cvsd.jsonl",
                            loader=PairLoader(tmp_path), progress=False, warm_up=False)
    assert results[0].error == "" and 0.0 <= results[0].confidence <= 1.0
    other = save_checkpoint(trained_looking_network(tiny_network_config()), tmp_path / "o",
                            stage="stage2", steps=2)
    assert make_method("cvsd", checkpoint=other, overrides=overrides).fingerprint() != \
        method.fingerprint()
