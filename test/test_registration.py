"""End-to-end registration: real pairs from ../shared/data under large unknown offsets."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from cvsd_model.config import DEFAULTS_FILE, ConfigError, load_config
from cvsd_model.data.augment import random_yaw_offset
from cvsd_model.geometry import invert_transform, relative_errors, rotation_about_axis, transform_points
from cvsd_model.io import load_kitti_pairs, load_reference_pairs, read_points, write_points
from cvsd_model.registration import Registrator, register


def real_cases(shared_data):
    pairs = {p.name: p for p in load_reference_pairs(shared_data)}
    cases = [(n, pairs[n].src, pairs[n].tgt, pairs[n].T_tgt_src) for n in (
        "av2_7fab2350_sweep0_sweep1", "ouster_os1_128_lb_n3_scan1_scan3", "small_gicp_source_to_target")]
    # KITTI: the official poses disagree with the scans by 15-20 % in translation (data README),
    # so the ICP-refined relative poses are the reference here.
    kitti = {(p.target_frame, p.source_frame): p for p in load_kitti_pairs(
        shared_data / "kitti_odometry_00" / "pairs_velodyne_frame.txt") if p.kind == "icp_refined"}
    for key in ((0, 1), (0, 3)):
        p = kitti[key]
        cases.append((f"kitti00_{key[0]}_{key[1]}", p.src, p.tgt, p.T_tgt_src))
    return cases


@pytest.fixture(scope="module")
def registrator():
    return Registrator()


def test_real_pairs_register_under_large_offsets(shared_data, registrator):
    rng = np.random.default_rng(2026)
    failures = []
    for name, src_path, tgt_path, T_ref in real_cases(shared_data):
        offset = random_yaw_offset(rng)
        source = transform_points(offset, read_points(src_path))
        target = read_points(tgt_path)
        result = registrator.register(source, target)
        expected = T_ref @ invert_transform(offset)  # T_tgt_src' for the moved source
        rte, rre = relative_errors(result.transform, expected)
        if not (rte < 0.5 and rre < 1.0):
            failures.append(f"{name}: RTE {rte:.3f} m, RRE {rre:.3f} deg")
        assert result.confidence > 0.5, f"{name}: a correct registration must be confident"
    assert not failures, failures


def test_described_map_is_reused(shared_data, registrator):
    pair = next(p for p in load_reference_pairs(shared_data) if p.name == "ouster_os1_128_lb_n3_scan1_scan2")
    target = registrator.describe(read_points(pair.tgt))
    result = registrator.register(read_points(pair.src), target)
    assert result.timings["describe_target"] == 0.0
    rte, rre = relative_errors(result.transform, pair.T_tgt_src)
    assert rte < 0.5 and rre < 1.0


@pytest.mark.parametrize("implementation", ["open3d", "torch"])
def test_fine_source_is_the_dense_points_describe_keeps(shared_data, implementation):
    # A start pose from elsewhere (odometry, a place search) needs only the points the fine
    # stage aligns; fine_source makes them without FPFH and must be exactly describe's.
    points = read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin")
    reg = Registrator(load_config(DEFAULTS_FILE.parent / "relocalization.yaml"),
                      **{"fpfh.implementation": implementation, "fpfh.max_range": 40.0})
    dense = reg.describe(points).extras["dense_points"]
    source = reg.fine_source(points)
    assert source.shape == dense.shape and source.shape[0] > 5_000
    assert torch.equal(source, dense)
    assert float(torch.linalg.norm(source, dim=1).max()) <= 40.0 + 0.45


def test_unrelated_clouds_get_low_confidence(shared_data, registrator):
    # A KITTI street scan against an Ouster scan of a different place: nothing to align.
    source = read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin")
    target = read_points(shared_data / "ouster" / "OS-2-128-U1_v2.3.0_1024x10_scan1.npy")
    result = registrator.register(source, target)
    assert result.confidence < 0.5


def test_bad_inputs_raise_clear_errors(registrator):
    with pytest.raises(ValueError, match="at least"):
        registrator.describe(np.zeros((5, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="at least"):
        registrator.describe(np.full((1000, 4), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="N x 3"):
        registrator.describe(np.zeros((100, 2), dtype=np.float32))


def test_config_rejects_unknown_and_mistyped_keys():
    with pytest.raises(ConfigError, match="ransac.num_hypothesis"):
        load_config(**{"ransac.num_hypothesis": 10})
    with pytest.raises(ConfigError, match="expected an integer"):
        load_config(**{"matching.top_k": "many"})
    with pytest.raises(ConfigError, match="inlier_threshold must be > 0"):
        load_config(**{"lgr.inlier_threshold": -1.0})
    cfg = load_config(**{"ransac.num_hypotheses": 5000}, lgr={"iterations": 3})
    assert cfg.ransac.num_hypotheses == 5000 and cfg.lgr.iterations == 3
    # the paper's recipe is the default
    default = load_config()
    assert (default.matching.num_superpoints, default.matching.top_k) == (2048, 512)
    assert (default.ransac.num_hypotheses, default.ransac.inlier_threshold) == (20000, 1.5)
    assert (default.lgr.iterations, default.lgr.inlier_threshold) == (50, 0.6)
    assert default.verification.num_starts == 1  # the paper refines RANSAC's best hypothesis only
    with pytest.raises(ConfigError, match="verification.num_starts must be >= 1"):
        load_config(**{"verification.num_starts": 0})


def test_cli_prints_transform_and_fails_cleanly(shared_data, tmp_path):
    pair = next(p for p in load_reference_pairs(shared_data) if p.name == "small_gicp_source_to_target")
    out = subprocess.run([sys.executable, "-m", "cvsd_model.cli.register", str(pair.src), str(pair.tgt), "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    rte, rre = relative_errors(np.array(result["transform"]), pair.T_tgt_src)
    assert rte < 0.5 and rre < 1.0 and 0.0 <= result["confidence"] <= 1.0

    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros((0, 4), dtype=np.float32))
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(b"\x00" * 7)
    for bad in (tmp_path / "missing.pcd", empty, garbage):
        out = subprocess.run([sys.executable, "-m", "cvsd_model.cli.register", str(bad), str(pair.tgt)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("cvsd-register: error:") and bad.name in lines[0]


def test_one_off_register_on_simulated_scene():
    from cvsd_model.sim import SpinningLidar, make_urban_scene, simulate_scan

    scene = make_urban_scene(seed=3)
    sensor = SpinningLidar(beams=32)
    T_world_a = scene.random_sensor_poses(1, seed=4)[0]
    # The second scan: 2 m further along, turned by 120 degrees (no initial guess is given).
    T_world_b = T_world_a.copy()
    T_world_b[:3, :3] = T_world_a[:3, :3] @ rotation_about_axis([0, 0, 1], np.radians(120.0))
    T_world_b[:3, 3] = T_world_a[:3, 3] + T_world_a[:3, 0] * 2.0
    scan_a = simulate_scan(scene, sensor, T_world_a, seed=1)
    scan_b = simulate_scan(scene, sensor, T_world_b, seed=2)
    result = register(scan_b, scan_a, **{"ransac.num_hypotheses": 5000})
    rte, rre = relative_errors(result.transform, invert_transform(T_world_a) @ T_world_b)
    assert rte < 0.5 and rre < 1.0


def test_fpfh_recipe_changes_only_its_keys():
    """config/fpfh_recipe.yaml only adds multi-start verification; every value of the paper's recipe stays."""
    from cvsd_model.config import DEFAULTS_FILE, flatten
    paper = flatten(load_config())
    fpfh = flatten(load_config(DEFAULTS_FILE.parent / "fpfh_recipe.yaml"))
    changed = {k: (paper[k], fpfh[k]) for k in paper if paper[k] != fpfh[k]}
    assert changed == {"verification.num_starts": (1, 8)}
    assert (paper["matching.num_superpoints"], paper["matching.top_k"], paper["ransac.num_hypotheses"],
            paper["ransac.inlier_threshold"], paper["lgr.iterations"], paper["lgr.inlier_threshold"]) == (
        2048, 512, 20000, 1.5, 50, 0.6)


@pytest.mark.parametrize("source_frame", [3, 5])
def test_fpfh_recipe_registers_sparse_kitti(shared_data, source_frame):
    """16 of 64 KITTI beams (every 4th) in both scans, 2-3.6 m apart, under a 150 deg / 7 m offset:
    the FPFH recipe lands within 1 m / 2 deg of the ICP-refined reference. (Its confidence is not
    asserted: with 16 beams 4.3 m apart only ~25 LGR inliers remain, confidence ~0.3; how well
    confidence ranks successes is benchmarked as AUROC in docs/benchmarks.md.)"""
    from cvsd_model.config import DEFAULTS_FILE
    from cvsd_model.data.augment import keep_every_nth_beam
    pair = next(p for p in load_kitti_pairs(shared_data / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
                if p.kind == "icp_refined" and (p.target_frame, p.source_frame) == (0, source_frame))
    offset = np.eye(4)
    offset[:3, :3] = rotation_about_axis([0, 0, 1], np.radians(150.0))
    offset[:3, 3] = [5.0, -4.9, 0.0]
    source = transform_points(offset, keep_every_nth_beam(read_points(pair.src), 4, 64))
    target = keep_every_nth_beam(read_points(pair.tgt), 4, 64)
    result = Registrator(load_config(DEFAULTS_FILE.parent / "fpfh_recipe.yaml")).register(source, target)
    rte, rre = relative_errors(result.transform, pair.T_tgt_src @ invert_transform(offset))
    assert rte < 1.0 and rre < 2.0, f"RTE {rte:.2f} m, RRE {rre:.2f} deg"


def test_fpfh_recipe_registers_livox_mid100(shared_data):
    """One MID-100 unit (38 deg field of view) turned 16 deg in place, under four seeded offsets
    of up to 180 deg / 10 m: the recipe lands within 1 m / 2 deg of the reference every time.
    RANSAC's single best hypothesis (the paper's rule) lands ~5 deg off on some of these."""
    from cvsd_model.config import DEFAULTS_FILE
    pair = next(p for p in load_reference_pairs(shared_data) if p.name == "mlcc_mid100_L2_12_13")
    source, target = read_points(pair.src), read_points(pair.tgt)
    registrator = Registrator(load_config(DEFAULTS_FILE.parent / "fpfh_recipe.yaml"))
    target_desc = registrator.describe(target)
    rng = np.random.default_rng(16)
    for _ in range(4):
        offset = random_yaw_offset(rng)
        result = registrator.register(transform_points(offset, source), target_desc)
        rte, rre = relative_errors(result.transform, pair.T_tgt_src @ invert_transform(offset))
        assert rte < 1.0 and rre < 2.0, f"RTE {rte:.2f} m, RRE {rre:.2f} deg"
        assert result.confidence > 0.9
