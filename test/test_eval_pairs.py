"""cvsd-eval pair lists: the KITTI CLI (555 pairs), HeLiPR record layouts and time matching,
the relocalization builder on a simulated revisit, wrong-place negatives."""
import json
import math
import struct

import numpy as np
import pytest

from cvsd_model.cli.eval import main
from cvsd_model.datasets.helipr import (AEVA_SHORT_RECORD_LAST_STAMP, helipr_pairs,
                                        read_helipr_gt, read_helipr_records, read_helipr_scan)
from cvsd_model.datasets.pairs import kitti_pairs, read_pair_list
from cvsd_model.datasets.reloc import relocalization_pairs, wrong_place_pairs


# --------------------------------------------------------------------------------------------
# KITTI through the CLI
# --------------------------------------------------------------------------------------------
def test_cli_builds_the_555_kitti_pairs_from_the_poses_alone(shared_data, tmp_path, capsys):
    out = tmp_path / "kitti.json"
    assert main(["pairs", "kitti", "--poses", str(shared_data / "kitti_odometry_poses"),
                 "--out", str(out)]) == 0
    assert "555 pairs" in capsys.readouterr().out
    records = read_pair_list(out)
    assert len(records) == 555
    assert records.sequences() == ["08", "09", "10"]
    assert records == kitti_pairs(shared_data / "kitti_odometry_poses", ["08", "09", "10"])
    # The convention by hand from the file's own numbers: Tr^-1 P_t^-1 P_s Tr, Tr of 08-10
    # (2011_09_30) typed from the official calib.txt.
    first = records[0]
    rows = (shared_data / "kitti_odometry_poses" / "08.txt").read_text().splitlines()

    def pose(frame):
        values = [float(v) for v in rows[frame].split()][-12:]
        return np.vstack([np.array(values).reshape(3, 4), [0, 0, 0, 1]])

    Tr = np.vstack([np.array([
        -1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03,
        -6.481465826011e-03, 8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02,
        9.999773098287e-01, -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01,
    ]).reshape(3, 4), [0, 0, 0, 1]])
    s, t = first.extra["source_frame"], first.extra["target_frame"]
    expected = np.linalg.inv(Tr) @ np.linalg.inv(pose(t)) @ pose(s) @ Tr
    np.testing.assert_allclose(first.T_target_source, expected, atol=1e-9)
    # FCGF pairs are at most 10 m apart (cam0 positions); the next starts after the target,
    # and FCGF's one dropped pair (08: 15 -> 58) is the second
    assert all(r.extra["distance_m"] <= 10.0 for r in records)
    assert (s, t) == (0, 14) and records[1].extra["source_frame"] == 59
    assert records.meta["excluded"] == [["08", 15, 58]]


def test_cli_errors_exit_2_with_one_line(tmp_path, capsys):
    assert main(["pairs", "kitti", "--poses", str(tmp_path / "none"),
                 "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cvsd-eval: error:")


# --------------------------------------------------------------------------------------------
# HeLiPR records
# --------------------------------------------------------------------------------------------
def _write(path, fmt, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"".join(struct.pack(fmt, *row) for row in rows))
    return path


def test_helipr_four_record_layouts_on_packed_records(tmp_path):
    assert struct.calcsize("<ffffIHHH") == 26 and struct.calcsize("<ffffHf") == 22
    assert struct.calcsize("<fffBBBI") == 19 and struct.calcsize("<fffffiBf") == 29
    assert struct.calcsize("<fffffiB") == 25
    ouster = _write(tmp_path / "Ouster" / "1700000000000000000.bin", "<ffffIHHH",
                    [(1.5, -2.0, 0.25, 37.0, 123456, 900, 127, 65535),
                     (10.0, 20.0, -1.0, 2.0, 1, 2, 3, 4)])
    rec = read_helipr_records(ouster, "Ouster")
    assert rec.dtype.itemsize == 26 and len(rec) == 2
    assert (rec["t"][0], rec["reflectivity"][0], rec["ring"][0], rec["ambient"][0]) == \
        (123456, 900, 127, 65535)
    np.testing.assert_array_equal(read_helipr_scan(ouster, "helipr/Ouster"),
                                  np.float32([[1.5, -2.0, 0.25, 37.0], [10, 20, -1, 2]]))

    velodyne = _write(tmp_path / "Velodyne" / "1700000000000000001.bin", "<ffffHf",
                      [(3.0, 4.0, 5.0, 99.0, 15, -0.05)])
    rec = read_helipr_records(velodyne, "Velodyne")
    assert rec.dtype.itemsize == 22 and rec["ring"][0] == 15
    assert rec["time"][0] == np.float32(-0.05)
    np.testing.assert_array_equal(read_helipr_scan(velodyne, "Velodyne"),
                                  np.float32([[3, 4, 5, 99]]))

    avia = _write(tmp_path / "Avia" / "1700000000000000002.bin", "<fffBBBI",
                  [(7.0, -1.0, 0.5, 200, 16, 5, 4000000000)])
    rec = read_helipr_records(avia, "Avia")
    assert rec.dtype.itemsize == 19
    assert (rec["tag"][0], rec["line"][0], rec["offset_time"][0]) == (16, 5, 4000000000)
    np.testing.assert_array_equal(read_helipr_scan(avia, "Avia"),
                                  np.float32([[7, -1, 0.5, 200]]))

    # Aeva: 29-byte records after the stamp, 25-byte ones (no intensity) at or before it
    new = _write(tmp_path / "Aeva" / f"{AEVA_SHORT_RECORD_LAST_STAMP + 1}.bin", "<fffffiBf",
                 [(1.0, 2.0, 3.0, 0.75, -12.5, -7, 42, 0.33)])
    rec = read_helipr_records(new, "Aeva")
    assert rec.dtype.itemsize == 29
    assert (rec["velocity"][0], rec["time_offset"][0], rec["line_index"][0]) == \
        (np.float32(-12.5), -7, 42)
    np.testing.assert_array_equal(read_helipr_scan(new, "Aeva"),
                                  np.float32([[1, 2, 3, 0.33]]))
    old = _write(tmp_path / "Aeva" / f"{AEVA_SHORT_RECORD_LAST_STAMP}.bin", "<fffffiB",
                 [(1.0, 2.0, 3.0, 0.75, -12.5, -7, 42)] * 3)
    rec = read_helipr_records(old, "Aeva")
    assert rec.dtype.itemsize == 25 and len(rec) == 3 and "intensity" not in rec.dtype.names
    np.testing.assert_array_equal(read_helipr_scan(old, "Aeva"),
                                  np.float32([[1, 2, 3, 0.75]] * 3))
    # 29-byte records in a file stamped before the change do not divide into 25-byte ones
    bad = _write(tmp_path / "Aeva" / "1600000000000000000.bin", "<fffffiBf",
                 [(1.0, 2.0, 3.0, 0.75, -12.5, -7, 42, 0.33)] * 2)
    with pytest.raises(ValueError, match="25-byte"):
        read_helipr_records(bad, "Aeva")


# --------------------------------------------------------------------------------------------
# HeLiPR time matching on synthetic poses
# --------------------------------------------------------------------------------------------
T0 = 1_700_000_000_000_000_000
SPEED = 10.0          # m/s along x
YAW_RATE = 0.2        # rad/s


def _vehicle(t_ns):
    """Straight line at constant speed and yaw rate (slerp-exact yaw)."""
    s = (t_ns - T0) / 1e9
    T = np.eye(4)
    c, n = math.cos(YAW_RATE * s), math.sin(YAW_RATE * s)
    T[:2, :2] = [[c, -n], [n, c]]
    T[:3, 3] = (SPEED * s, 0.5 * s, 0.0)
    return T


def _extrinsic(yaw, xyz):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = xyz
    return T


EXTRINSIC = {"Ouster": _extrinsic(0.0, (0.0, 0.0, 1.9)),
             "Velodyne": _extrinsic(0.1, (0.3, 0.4, 1.7))}


def _quaternion(R):
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return ((R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w), w)


def _synthetic_sequence(root, name="SEQ01"):
    """Ouster at 10 Hz with a 2 s hole, Velodyne at 10 Hz offset by 37 ms; GT of the Ouster at
    its scan stamps, GT of the Velodyne every 50 ms (its scans fall between samples)."""
    base = root / name
    ouster = [T0 + k * 100_000_000 for k in range(60) if not 20 <= k < 40]
    velodyne = [T0 + 37_000_000 + k * 100_000_000 for k in range(59)]
    gt_velodyne = [T0 + k * 50_000_000 for k in range(121)]
    for sensor, stamps, gt in (("Ouster", ouster, ouster), ("Velodyne", velodyne, gt_velodyne)):
        for t in stamps:
            _write(base / "LiDAR" / sensor / f"{t}.bin", "<ffffIHHH", [])
        lines = []
        for t in gt:
            T = _vehicle(t) @ EXTRINSIC[sensor]
            q = _quaternion(T[:3, :3])
            lines.append(f"{t} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} "
                         + " ".join(f"{v:.12f}" for v in q))
        (base / "LiDAR_GT").mkdir(parents=True, exist_ok=True)
        (base / "LiDAR_GT" / f"{sensor}_gt.txt").write_text("\n".join(lines) + "\n")
    return ouster, velodyne


def test_helipr_time_matching_on_synthetic_poses(tmp_path):
    ouster, velodyne = _synthetic_sequence(tmp_path)
    trajectory = read_helipr_gt(tmp_path / "SEQ01" / "LiDAR_GT" / "Velodyne_gt.txt")
    between = T0 + 37_000_000  # no GT sample here: slerp + linear interpolation
    # exact for the rotation; the lever arm (0.5 m) turning 0.01 rad between samples bends
    # the sensor's path by at most r theta^2 / 8 = 6e-6 m off the chord
    np.testing.assert_allclose(trajectory.pose_at(between),
                               _vehicle(between) @ EXTRINSIC["Velodyne"], atol=1e-5)
    assert trajectory.pose_at(T0 - 1) is None

    records = helipr_pairs(tmp_path, ["SEQ01"], ["Velodyne", "Ouster"],
                           pairs_per_sequence=8, strict_count=True)
    by_sensor = {s: [r for r in records if r.sensor == f"helipr/{s}"]
                 for s in ("Velodyne", "Ouster")}
    assert len(by_sensor["Velodyne"]) == len(by_sensor["Ouster"]) == 8
    ref = np.array(ouster)
    # Velodyne queries in the middle of the Ouster hole are > 5 m from any reference in time
    kept = records.meta["matches"]["SEQ01"]["Velodyne"]
    far = [t for t in velodyne if np.min(np.abs(ref - t)) * 1e-9 * SPEED >= 5.0]
    assert far and kept == len(velodyne) - len(far)
    for r in records:
        t_q, t_r = r.extra["source_stamp_ns"], r.extra["target_stamp_ns"]
        assert t_q != t_r and t_r in ouster
        others = ref[ref != t_q]
        assert abs(t_r - t_q) == np.min(np.abs(others - t_q))  # nearest in time
        sensor = r.sensor.split("/")[1]
        expected = np.linalg.inv(_vehicle(t_r) @ EXTRINSIC["Ouster"]) @ \
            (_vehicle(t_q) @ EXTRINSIC[sensor])
        np.testing.assert_allclose(r.T_target_source, expected, atol=1e-5)
        assert r.extra["distance_m"] < 5.0
        assert r.source == f"SEQ01/LiDAR/{sensor}/{t_q}.bin"
        assert r.source_sensor == r.sensor and r.target_sensor == "helipr/Ouster"
    # evenly spaced in time: first and last kept match included
    stamps = [r.extra["source_stamp_ns"] for r in by_sensor["Velodyne"]]
    assert stamps == sorted(stamps) and stamps[0] == velodyne[0] and stamps[-1] == velodyne[-1]
    with pytest.raises(ValueError, match="only"):
        helipr_pairs(tmp_path, ["SEQ01"], ["Velodyne"], pairs_per_sequence=100)


def test_helipr_cli_writes_the_list(tmp_path, capsys):
    _synthetic_sequence(tmp_path)
    out = tmp_path / "helipr.json"
    assert main(["pairs", "helipr", "--root", str(tmp_path), "--sequences", "SEQ01",
                 "--sensors", "Velodyne", "--pairs-per-sequence", "5", "--out", str(out)]) == 0
    assert len(read_pair_list(out)) == 5
    assert json.loads(out.read_text())["meta"]["matches"]["SEQ01"]["Velodyne"] > 5


# --------------------------------------------------------------------------------------------
# relocalization on a simulated revisit
# --------------------------------------------------------------------------------------------
def _revisit_poses(scene):
    """Out along a street at 1 m per frame and back in the other lane (10 Hz)."""
    x0, y0, x1, y1 = scene.street_segments[4]
    direction = np.array([x1 - x0, y1 - y0]) / math.hypot(x1 - x0, y1 - y0)
    normal = np.array([-direction[1], direction[0]])
    start = np.array([x0, y0]) + 20 * direction
    heading = math.atan2(direction[1], direction[0])
    poses = []
    for k in range(81):
        poses.append((start + k * direction + 1.0 * normal, heading))
    for k in range(81):
        poses.append((start + (80 - k) * direction - 1.0 * normal, heading + math.pi))
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    for T, (xy, yaw) in zip(out, poses):
        T[:3, :3] = _extrinsic(yaw, (0, 0, 0))[:3, :3]
        T[:3, 3] = (xy[0], xy[1], 1.8)
    return out


def test_relocalization_builder_on_a_simulated_revisit(tmp_path):
    from scipy.spatial import cKDTree

    from cvsd_model.eval.benchmark import PairLoader
    from cvsd_model.sim import SpinningLidar, make_urban_scene, simulate_scan

    scene = make_urban_scene(seed=0)
    poses = _revisit_poses(scene)
    paths = [f"sim/{k:06d}.npy" for k in range(len(poses))]
    records = relocalization_pairs(poses, paths, "sim", "sim/vlp16", min_revisit_gap_s=8.0,
                                   revisit_radius_m=4.0, submap_radius_m=10.0,
                                   submap_stride=10, query_spacing_m=10.0,
                                   negatives_per_query=1, seed=3)
    positives = [r for r in records if not r.extra.get("negative")]
    negatives = [r for r in records if r.extra.get("negative")]
    # Revisits only on the way back: back-pass frame j sits at along-street index 161 - j,
    # 2 m across from first-pass frame i = 161 - j; within 4 m of a frame i <= j - 80 (8 s
    # earlier) needs 161 - j - sqrt(12) <= j - 80, i.e. j >= 119.
    assert 4 <= len(positives) <= 6 and negatives
    for r in positives:
        j, anchor = r.extra["source_frame"], r.extra["target_frame"]
        assert j >= 119 and anchor <= j - 80 and r.extra["distance_m"] <= 4.0
        assert [e["scan"] for e in r.extra["target_submap"]][0] == paths[anchor]
        assert all(abs(int(e["scan"][4:10]) - anchor) in (0, 10)
                   for e in r.extra["target_submap"])
    for r in negatives:
        j = r.extra["source_frame"]
        assert all(np.linalg.norm(poses[int(e["scan"][4:10]), :3, 3] - poses[j, :3, 3]) >= 50
                   for e in r.extra["target_submap"])
        np.testing.assert_array_equal(r.T_target_source, np.eye(4))

    # Simulate the scans of one query and its submap; the listed T must align them.
    record = positives[len(positives) // 2]
    frames = [record.extra["source_frame"]] + [int(e["scan"][4:10])
                                               for e in record.extra["target_submap"]]
    sensor = SpinningLidar(beams=16, range_noise_std=0.0)
    (tmp_path / "sim").mkdir()
    for f in frames:
        np.save(tmp_path / paths[f], simulate_scan(scene, sensor, poses[f], seed=f,
                                                   num_threads=1))
    source, target = PairLoader(tmp_path)(record)
    tree = cKDTree(target.points[:, :3])
    moved = source.points[:, :3] @ record.T_target_source[:3, :3].T + \
        record.T_target_source[:3, 3]
    aligned = np.median(tree.query(moved)[0])
    unaligned = np.median(tree.query(source.points[:, :3])[0])
    assert aligned < 0.15, aligned
    assert unaligned > 4 * aligned, (unaligned, aligned)  # the ground alone keeps it low
    # the loaded map is the merge of the submap scans (voxel-thinned), larger than one scan
    assert len(target.points) > len(np.load(tmp_path / paths[frames[1]])) * 0.8


def test_wrong_place_pairs_are_far_apart():
    poses = np.tile(np.eye(4), (200, 1, 1))
    poses[:, 0, 3] = np.arange(200) * 1.0
    paths = [f"s/{k}.bin" for k in range(200)]
    records = wrong_place_pairs(poses, paths, "s", "x", 30, seed=1)
    assert len(records) == 30
    assert wrong_place_pairs(poses, paths, "s", "x", 30, seed=1) == records
    for r in records:
        i, j = r.extra["source_frame"], r.extra["target_frame"]
        assert abs(i - j) >= 50 and r.extra["negative"] is True
    with pytest.raises(ValueError, match="apart"):
        wrong_place_pairs(poses[:40], paths[:40], "s", "x", 3)


def test_nuscenes_cli_keeps_the_gap_filter(tmp_path):
    from test_pairs import EXPECTED, _nuscenes_tables

    root = _nuscenes_tables(tmp_path / "nuscenes")
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"val": ["scene-0001"]}))
    out = tmp_path / "nus.json"
    assert main(["pairs", "nuscenes", "--dataroot", str(root), "--version", "v1.0-test",
                 "--split", "val", "--split-file", str(split_file), "--max-pairs", "500",
                 "--out", str(out)]) == 0
    records = read_pair_list(out)
    assert [(r.extra["source_token"][-1], r.extra["target_token"][-1]) for r in records] == \
        [(str(i), str(j)) for i, j in EXPECTED]
    assert all(1.0 <= r.extra["gap_m"] <= 5.0 for r in records)


def test_reloc_cli_on_kitti_revisits(shared_data, tmp_path):
    out = tmp_path / "reloc.json"
    assert main(["pairs", "reloc", "--poses", str(shared_data / "kitti_odometry_poses"),
                 "--out", str(out)]) == 0
    records = read_pair_list(out)
    kinds = {(r.sequence, r.extra["kind"]) for r in records}
    assert {(s, k) for s in ("00", "05", "08") for k in ("reloc", "reloc-wrong-place")} == kinds
    for r in records:
        assert r.extra["time_gap_s"] >= 30.0
        if r.extra.get("negative"):
            assert r.extra["min_map_distance_m"] >= 50.0
        else:
            assert r.extra["distance_m"] <= 4.0
