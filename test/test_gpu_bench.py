"""bench/gpu.py, the prepared GPU run of issue 22: what it reports from its rows, that a part
that fails or runs out is named instead of sinking the run, and that the learned backend loads
without Open3D (the device image has none)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import gpu as gpu_bench  # noqa: E402  (bench/gpu.py)


def _document(device: str) -> dict:
    train = [{"stage": "stage1", "precision": "bfloat16", "precision_run": "bfloat16", "step_median_s": 0.25,
              "peak_cuda_gib": 21.5, "teacher_s": 0.04},
             {"stage": "stage2", "precision": "float32", "precision_run": "float32", "step_median_s": 2.0,
              "peak_rss_gib": 13.6, "teacher_s": 0.0}]
    return {"record": {"command": "python bench/gpu.py", "commit": "abc1234", "date": "2026-12-23",
                       "machine": "x86_64", "cpu_flags": ["avx2"], "load_average": 0.5},
            "device": device, "threads": 16, "seconds": 300.0, "failures": {"relocalize": "did not finish within 170 s"},
            "parts": {"train": train, "data_wait": None,
                      "describe": {"rows": [{"precision": "bfloat16", "ran": "bfloat16", "median_s": 0.042,
                                             "seconds": [0.041, 0.042, 0.043], "points": 124668,
                                             "superpoints": 2048}]},
                      "relocalize": None}}


def test_render_reports_rates_memory_and_the_parts_that_did_not_run():
    text = gpu_bench.render(_document("NVIDIA H100 80GB HBM3"))
    # samples / s is one sample per step at batch 1: 1 / 0.25 s and 1 / 2 s.
    assert "| stage1 | bfloat16 (bfloat16) | 0.25 | 4 | 21.50 GiB GPU | 0.04 |" in text
    assert "| stage2 | float32 (float32) | 2.00 | 0.5 | 13.60 GiB RSS | - |" in text
    assert "median 42 ms over 3" in text
    assert "relocalize: not measured (did not finish within 170 s)" in text
    assert "No GPU rows yet" not in text


def test_a_cpu_run_says_the_gpu_rows_are_missing():
    assert "No GPU rows yet" in gpu_bench.render(_document("cpu"))


def test_a_failing_child_is_reported_not_raised(tmp_path):
    script = tmp_path / "fails.py"
    script.write_text("import sys\nprint('partial output')\nsys.exit('no CUDA here')\n")
    result, why = gpu_bench.run_json([str(script)], timeout=60)
    assert result is None and "exit 1" in why and "no CUDA here" in why
    script.write_text("import time\ntime.sleep(30)\n")
    result, why = gpu_bench.run_json([str(script)], timeout=1)
    assert result is None and "within 1 s" in why
    script.write_text("print('log line')\nprint('{\"ok\": 1}')\n")
    assert gpu_bench.run_json([str(script)], timeout=60) == ({"ok": 1}, "")


def test_the_cvsd_backend_loads_without_importing_open3d():
    code = ("import sys, json\n"
            "from cvsd_model.descriptors.base import make_backend\n"
            "from cvsd_model.config import load_config\n"
            "try:\n    make_backend('cvsd', load_config(backend='cvsd'))\nexcept ValueError as exc:\n"
            "    err = str(exc)\n"
            "print(json.dumps({'open3d': 'open3d' in sys.modules, 'err': err}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    reply = json.loads(out.stdout.strip().splitlines()[-1])
    assert "needs a checkpoint" in reply["err"]       # the cvsd backend itself ran
    assert reply["open3d"] is False


def test_the_relocalize_part_reads_a_prepared_town_instead_of_simulating(tmp_path, monkeypatch):
    """A device image has no Open3D, which the simulator ray-casts with: the town made by
    `--prepare-town` here is what the part reads there."""
    import numpy as np

    from cvsd_model.sim import scenarios

    monkeypatch.setenv("CVSD_DATA", str(tmp_path))
    rng = np.random.default_rng(0)
    town = {"map_points": rng.normal(size=(50, 4)).astype(np.float32),
            "query_points": rng.normal(size=(7, 4)).astype(np.float32), "query_sizes": np.array([3, 4]),
            "query_poses": np.stack([np.eye(4)] * 2), "query_sensors": np.array(["vlp16", "hdl32e"])}
    np.savez_compressed(gpu_bench.town_file(120.0, 1), **town)

    def no_simulation(*args, **kwargs):
        raise AssertionError("simulated although a prepared town was there")

    monkeypatch.setattr(scenarios.TownScenario, "build", no_simulation)
    read = gpu_bench.town_arrays(120.0, 1)
    assert sorted(read) == sorted(town)
    for name, value in town.items():
        np.testing.assert_array_equal(read[name], value)
    with pytest.raises(AssertionError, match="simulated"):
        gpu_bench.town_arrays(80.0, 1)          # no file for this size: it would simulate


def test_the_whole_run_keeps_to_its_budget_and_writes_what_it_has_after_each_part(tmp_path, monkeypatch):
    """A device command is killed at its limit: later parts get only what is left of --budget, and
    gpu.json in --out holds every part finished so far (here each child 'takes' 40 s)."""
    import argparse

    clock = {"now": 1000.0}
    asked, written = [], []

    def fake_run_json(argv, timeout):
        asked.append(timeout)
        clock["now"] += 40.0
        written.append(json.loads((tmp_path / "gpu.json").read_text())["failures"] if asked[1:] else None)
        return None, "stand-in child"

    monkeypatch.setattr(gpu_bench, "run_json", fake_run_json)
    monkeypatch.setattr(gpu_bench.time, "perf_counter", lambda: clock["now"])
    args = argparse.Namespace(device="cpu", threads=1, train_steps=1, precisions=["float32"], repeats=1,
                              queries_per_kind=1, town_m=50.0, part_timeout=50.0, budget=100.0, data_wait=True,
                              out=tmp_path, argv=["--budget", "100"])
    doc = gpu_bench.run_all(args)
    # stage1, stage2, data-wait, describe, relocalize: 50 s each, cut to the 100 s budget's rest.
    assert asked == [50.0, 50.0, 20.0, 1.0, 1.0]
    assert list(written[1]) == ["train stage1 float32"]               # on disk before the second part ran
    assert set(doc["failures"]) == {"train stage1 float32", "train stage2 float32", "data-wait", "describe",
                                    "relocalize"}
    assert json.loads((tmp_path / "gpu.json").read_text())["failures"] == doc["failures"]
