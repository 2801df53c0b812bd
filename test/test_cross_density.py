"""Issue 13: a sparse query against a dense map (the product recipe config/relocalization.yaml),
its coarse and fine stages, on real pairs of ../shared/data with known references."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from cvsd_model.config import DEFAULTS_FILE, flatten, load_config
from cvsd_model.data.augment import keep_every_nth_beam
from cvsd_model.fine import FineTarget, fine_align
from cvsd_model.geometry import invert_transform, relative_errors, rotation_about_axis, transform_points
from cvsd_model.io import load_kitti_pairs, load_reference_pairs, read_points
from cvsd_model.registration import Registrator

RECIPE = DEFAULTS_FILE.parent / "relocalization.yaml"


def voxels(points, size):
    import open3d as o3d
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)[:, :3]))
    return np.asarray(pcd.voxel_down_sample(size).points)


def yaw_offset(deg, x, y):
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis([0, 0, 1], np.radians(deg))
    T[:3, 3] = [x, y, 0.0]
    return T


def perturbation():
    """0.8 m and 3 deg (yaw plus a little roll) away from a pose."""
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis([0.2, 0.1, 1.0], np.radians(3.0))
    T[:3, 3] = [0.6, -0.5, 0.1]
    return T


@pytest.fixture(scope="module")
def product():
    return Registrator(load_config(RECIPE))


def kitti_pair(shared_data, target_frame, source_frame):
    return next(p for p in load_kitti_pairs(shared_data / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
                if p.kind == "icp_refined" and (p.target_frame, p.source_frame) == (target_frame, source_frame))


def test_paper_recipe_keeps_every_new_stage_off():
    cfg = load_config()
    assert (cfg.coarse.estimator, cfg.fine.enabled, cfg.matching.target_points, cfg.fpfh.implementation,
            cfg.lgr.patch_size) == ("ransac", False, "superpoints", "torch", 16)


def test_product_recipe_changes_only_its_keys_and_turns_the_stages_on():
    paper, product = flatten(load_config()), flatten(load_config(RECIPE))
    changed = {k for k in paper if paper[k] != product[k]}
    assert {"coarse.estimator", "fine.enabled", "matching.target_points", "fpfh.implementation"} <= changed
    # the learned backend's keys are the paper's: only the classical backend's recipe changes
    assert not any(k.startswith("cvsd.") for k in changed)
    assert (product["coarse.estimator"], product["fine.enabled"]) == ("consistency", True)


def test_open3d_fps_picks_the_same_points_as_torch_fps():
    from cvsd_model.descriptors.fpfh import open3d_voxels_and_fps
    from cvsd_model.sampling import farthest_point_sampling

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, size=(2000, 3))
    down, index = open3d_voxels_and_fps(xyz, 1e-6, 200)  # a tiny voxel keeps every point
    reference = farthest_point_sampling(torch.from_numpy(down).float(), 200)
    assert set(index.tolist()) == set(reference.tolist())


def test_fpfh_at_chosen_rows_equals_every_row_then_selected(shared_data):
    from cvsd_model.descriptors.fpfh import compute_fpfh

    cfg = load_config(RECIPE).fpfh
    down = voxels(read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin"), cfg.voxel_size)
    rows = np.random.default_rng(1).choice(len(down), 500, replace=False)   # unsorted, as FPS gives them
    rows = np.r_[rows, rows[:3]]                                            # and a repeat
    np.testing.assert_array_equal(compute_fpfh(down, cfg, rows), compute_fpfh(down, cfg)[rows])


@pytest.mark.parametrize("implementation", ["open3d", "torch"])
def test_describing_for_one_side_of_register_changes_no_result(shared_data, implementation):
    """register() describes its source without dense histograms and a dense-matched target without
    FPS; the pose, confidence and inliers are those of clouds described in full ("map")."""
    pair = kitti_pair(shared_data, 0, 3)
    reg = Registrator(load_config(RECIPE), **{"fpfh.implementation": implementation})
    offset = yaw_offset(150.0, 5.0, -4.9)
    source = transform_points(offset, keep_every_nth_beam(read_points(pair.src), 4, 64)).astype(np.float32)
    target = read_points(pair.tgt)
    src, tgt = reg.describe(source, role="source"), reg.describe(target, role="target")
    full_src, full_tgt = reg.describe(source), reg.describe(target)
    assert "dense_features" not in src.extras and torch.equal(src.features, full_src.features)
    assert torch.equal(tgt.points, full_tgt.extras["dense_points"])
    assert torch.equal(tgt.features, full_tgt.extras["dense_features"])
    a = reg.register(source, target)                 # describes by role
    # The pose verification reads the raw source's rays: give the described source the same ones.
    b = reg.register(full_src, full_tgt, rays=reg.query_rays(source))
    # (ICP's two-thread reductions may differ in the last bits between calls)
    np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-9)
    assert a.num_inliers == b.num_inliers and a.confidence == pytest.approx(b.confidence, abs=1e-9)
    rte, rre = relative_errors(a.transform, pair.T_tgt_src @ invert_transform(offset))
    assert rte < 0.5 and rre < 1.0
    with pytest.raises(ValueError, match="role"):
        reg.describe(source, role="query")


@pytest.mark.parametrize("name", ["kitti00_0_3", "ouster_os1_128_lb_n3_scan1_scan2"])
def test_product_recipe_registers_a_16_beam_query_in_a_dense_map(shared_data, product, name):
    """Every 4th beam of the query (KITTI 64 -> 16 beams, Ouster 128 -> 32) against the full
    target scan, under a 150 deg / 7 m offset: within 0.5 m / 1 deg of the reference (KITTI:
    ICP-refined; Ouster: the vendor's odometry, ~2 cm), and confident."""
    if name.startswith("kitti"):
        pair = kitti_pair(shared_data, 0, 3)
        beams, T_ref, src, tgt = 64, pair.T_tgt_src, pair.src, pair.tgt
    else:
        pair = next(p for p in load_reference_pairs(shared_data) if p.name == name)
        beams, T_ref, src, tgt = 128, pair.T_tgt_src, pair.src, pair.tgt
    offset = yaw_offset(150.0, 5.0, -4.9)
    source = transform_points(offset, keep_every_nth_beam(read_points(src), 4, beams))
    result = product.register(source.astype(np.float32), read_points(tgt))
    rte, rre = relative_errors(result.transform, T_ref @ invert_transform(offset))
    assert rte < 0.5 and rre < 1.0, f"RTE {rte:.3f} m, RRE {rre:.3f} deg"
    assert result.fine["fitness"] > 0.8 and result.confidence > 0.5


def test_product_recipe_gives_unrelated_scans_low_confidence(shared_data, product):
    """A thinned KITTI street scan against a nuScenes scan of another city: whatever pose comes
    out is wrong, and its confidence stays below the node's default gate (0.9)."""
    source = keep_every_nth_beam(read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin"), 4, 64)
    target = read_points(next((shared_data / "nuscenes_sample").glob("*LIDAR_TOP*.pcd.bin")))
    result = product.register(source.astype(np.float32), target)
    assert result.confidence < 0.5


def test_fine_stage_refines_a_perturbed_pose_and_keeps_a_correct_one(shared_data):
    """Self pair (exact reference: a 16-beam KITTI query against its own 64-beam scan) and a
    real pair (Ouster scan 2 -> scan 1, vendor odometry good to ~2 cm): from 0.8 m / 3 deg off
    the stage lands on the reference; started at the reference it stays there."""
    cfg = load_config(RECIPE)
    voxel = cfg.fpfh.voxel_size
    scan = read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin")
    ouster = next(p for p in load_reference_pairs(shared_data) if p.name == "ouster_os1_128_lb_n3_scan1_scan2")
    cases = [("self", keep_every_nth_beam(scan, 4, 64), scan, np.eye(4), 0.05, 0.1, 0.02, 0.05),
             ("ouster", read_points(ouster.src), read_points(ouster.tgt), ouster.T_tgt_src, 0.1, 0.3, 0.05, 0.15)]
    for name, src, tgt, T_ref, tol_m, tol_deg, keep_m, keep_deg in cases:
        source, target = voxels(src, voxel), FineTarget(voxels(tgt, voxel), cfg.fine)
        start = T_ref @ perturbation()
        assert relative_errors(start, T_ref)[0] > 0.7
        out = fine_align(source, target, start, cfg.fine)
        rte, rre = relative_errors(out.transform, T_ref)
        assert out.accepted and rte < tol_m and rre < tol_deg, f"{name}: RTE {rte:.3f} m, RRE {rre:.3f} deg"
        assert out.fitness > out.start_fitness
        assert out.hessian.shape == (6, 6) and np.linalg.eigvalsh(out.hessian).min() > 0  # for a covariance
        kept = fine_align(source, target, T_ref, cfg.fine)
        moved_m, moved_deg = relative_errors(kept.transform, T_ref)
        assert moved_m < keep_m and moved_deg < keep_deg, f"{name}: moved {moved_m:.3f} m, {moved_deg:.3f} deg"


def test_fine_stage_never_trades_a_pose_for_a_worse_fit(shared_data):
    """A start the ICP cannot repair (the query turned 90 deg): the stage keeps the start pose
    unless the fit explains more points, so fitness never drops."""
    cfg = load_config(RECIPE)
    scan = read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin")
    source, target = voxels(keep_every_nth_beam(scan, 4, 64), cfg.fpfh.voxel_size), FineTarget(
        voxels(scan, cfg.fpfh.voxel_size), cfg.fine)
    start = yaw_offset(90.0, 3.0, 0.0)
    out = fine_align(source, target, start, cfg.fine)
    assert out.fitness >= out.start_fitness
    if not out.accepted:
        assert np.array_equal(out.transform, start)


def test_cli_runs_the_product_recipe(shared_data):
    pair = next(p for p in load_reference_pairs(shared_data) if p.name == "small_gicp_source_to_target")
    out = subprocess.run([sys.executable, "-m", "cvsd_model.cli.register", str(pair.src), str(pair.tgt),
                          "--config", str(RECIPE), "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    rte, rre = relative_errors(np.array(result["transform"]), pair.T_tgt_src)
    assert rte < 0.5 and rre < 1.0
    assert "fine" in result["timings"] and 0.0 <= result["fine"]["fitness"] <= 1.0
