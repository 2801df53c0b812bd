"""Pair lists (cvsd_model.datasets.pairs) and pair sources (cvsd_model.datasets.pair_sources).

KITTI: the 555-pair count from the official poses, the FCGF rule on designed trajectories, the
excluded pair, the Velodyne-frame convention against the dataset's own relative poses.
nuScenes: the 1-5 m gap filter and the ground truth on tables written here. The JSON format:
round trip, determinism, validation. Simulated pairs: exact ground truth. Balancing: counts.
"""
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cvsd_model.datasets.pair_sources import (BalancedSampler, ConcatPairs, PairDataset,
                                              SimulatedPairs)
from cvsd_model.datasets.pairs import (FCGF_EXCLUDED_PAIRS, KITTI_ODOMETRY_TR, PairList,
                                       PairListError, PairRecord, fcgf_pair_indices,
                                       icp_cache_path, kitti_pairs, kitti_relative_pose,
                                       nuscenes_pairs, read_kitti_poses, read_pair_list,
                                       refine_pair_list, write_pair_list)
from cvsd_model.io import load_kitti_pairs, load_reference_pairs, read_points


def _line(n, step=1.0):
    """Positions of n frames on a straight line along z (cam0 forward), `step` m apart."""
    return np.column_stack([np.zeros(n), np.zeros(n), step * np.arange(n)])


def _write_poses(path, positions, with_time=True):
    """A KITTI poses file: identity rotations at `positions` (time column first if asked)."""
    lines = []
    for k, p in enumerate(positions):
        pose = np.hstack([np.eye(3), np.asarray(p, float)[:, None]]).ravel()
        values = ([0.1 * k] if with_time else []) + pose.tolist()
        lines.append(" ".join(f"{v:.9g}" for v in values))
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------
# KITTI
# --------------------------------------------------------------------------------------------
def test_kitti_test_sequences_give_555_pairs(shared_data, tmp_path):
    poses = shared_data / "kitti_odometry_poses"
    records = kitti_pairs(poses, [8, 9, 10])
    assert len(records) == 555
    counts = {s: sum(r.sequence == s for r in records) for s in ("08", "09", "10")}
    assert counts == {"08": 306, "09": 162, "10": 87}
    assert records.meta["excluded"] == [["08", 15, 58]]
    assert all(r.sensor == "kitti/velodyne" and r.extra["reference"] == "official"
               for r in records)
    # what the rule promises on the real trajectories: at most 10 m, the next frame beyond
    for seq in ("08", "09", "10"):
        P = read_kitti_poses(poses / f"{seq}.txt")
        for r in (r for r in records if r.sequence == seq):
            s, t = r.extra["source_frame"], r.extra["target_frame"]
            assert r.source == f"sequences/{seq}/velodyne/{s:06d}.bin"
            assert r.target == f"sequences/{seq}/velodyne/{t:06d}.bin"
            assert s < t < s + 100
            assert np.linalg.norm(P[t, :3, 3] - P[s, :3, 3]) <= 10.0
            assert np.linalg.norm(P[t + 1, :3, 3] - P[s, :3, 3]) > 10.0
    # deterministic bytes, and the file reads back to the same records
    a = write_pair_list(tmp_path / "a.json", records)
    b = write_pair_list(tmp_path / "b.json", kitti_pairs(poses, ["08", "09", "10"]))
    assert a.read_bytes() == b.read_bytes()
    again = read_pair_list(a)
    assert list(again) == list(records) and again.meta["count"] == 555


def test_kitti_convention_matches_official_velodyne_relative_poses(shared_data):
    """T = Tr^-1 P_target^-1 P_source Tr reproduces pairs_velodyne_frame.txt ('official')."""
    folder = shared_data / "kitti_odometry_00"
    P = read_kitti_poses(shared_data / "kitti_odometry_poses/00.txt")  # time + 12 columns
    P_file = read_kitti_poses(folder / "poses.txt")  # official 12 columns
    np.testing.assert_allclose(P[:len(P_file)], P_file, atol=1e-9)
    from cvsd_model.datasets.kitti import read_calib_file

    Tr_file = read_calib_file(folder / "calib.txt")["Tr"]
    np.testing.assert_allclose(KITTI_ODOMETRY_TR["00"], Tr_file, rtol=0, atol=1e-15)
    Tr = np.vstack([Tr_file.reshape(3, 4), [0, 0, 0, 1]])
    official = [p for p in load_kitti_pairs(folder / "pairs_velodyne_frame.txt")
                if p.kind == "official"]
    assert len(official) == 10
    for pair in official:  # line 'i j' is T_velo_i<-velo_j: target i, source j
        T = kitti_relative_pose(P[pair.target_frame], P[pair.source_frame], Tr)
        np.testing.assert_allclose(T[:3, :3], pair.T_tgt_src[:3, :3], atol=2e-6)
        np.testing.assert_allclose(T[:3, 3], pair.T_tgt_src[:3, 3], atol=2e-5)
    # and the reference list's KITTI entry (source 000001 into target 000000)
    ref = next(p for p in load_reference_pairs(shared_data) if p.name == "kitti00_0_1")
    np.testing.assert_allclose(kitti_relative_pose(P[0], P[1], Tr), ref.T_tgt_src, atol=2e-5)
    # a builder record carries the same matrix: with 4 m the rule pairs frames 0 and 4
    # (frame 5 is 4.29 m from frame 0), a pair that the file lists
    single = kitti_pairs({"00": shared_data / "kitti_odometry_poses/00.txt"},
                         calib=folder / "calib.txt", min_distance_m=4.0, window=6)
    first = single[0]
    assert (first.extra["source_frame"], first.extra["target_frame"]) == (0, 4)
    np.testing.assert_allclose(first.T_target_source, kitti_relative_pose(P[4], P[0], Tr),
                               atol=1e-10)
    listed = next(p for p in official if (p.target_frame, p.source_frame) == (0, 4))
    # the file's line '0 4' maps scan 4 into scan 0; the builder's source is the earlier scan
    np.testing.assert_allclose(np.linalg.inv(first.T_target_source), listed.T_tgt_src,
                               atol=2e-5)
    assert single.meta["calib"]["00"].endswith("kitti_odometry_00/calib.txt")


def test_fcgf_rule_on_a_straight_line_pins_the_off_by_one():
    # 1 m per frame: frame c + 11 is the first MORE than 10 m away; the pair is (c, c + 10)
    pairs = fcgf_pair_indices(_line(60))
    assert pairs == [(0, 10), (11, 21), (22, 32), (33, 43), (44, 54)]
    # frames 55-59 have nothing beyond 10 m: no pair, the walk runs off the end
    # 1.05 m per frame: 10.5 m at frame 10, so the pairs are (c, c + 9), every 10 frames
    assert fcgf_pair_indices(_line(45, 1.05)) == [(0, 9), (10, 19), (20, 29), (30, 39)]
    # the threshold is strict and configurable
    assert fcgf_pair_indices(_line(30), min_distance_m=4.5)[:3] == [(0, 4), (5, 9), (10, 14)]


def test_fcgf_rule_window_and_stops():
    # parked for frames 0-119, then 1 m per frame: a frame more than 10 m from c first falls
    # inside c .. c + 99 at c = 31 (frame 130, 11 m), so the first pair spans 98 frames
    positions = np.concatenate([np.zeros((120, 3)), _line(41)[1:]])
    pairs = fcgf_pair_indices(positions)
    assert pairs[0] == (31, 129)
    assert pairs[1:] == [(130, 140), (141, 151)]
    assert fcgf_pair_indices(positions, window=50)[0] == (81, 129)
    # frames without a scan: a pair's target must have one; the walk steps on
    frames = [f for f in range(60) if f != 10]
    assert fcgf_pair_indices(_line(60), frames)[:2] == [(1, 11), (12, 22)]


def test_kitti_excluded_pair(shared_data):
    assert FCGF_EXCLUDED_PAIRS == (("08", 15, 58),)
    poses = shared_data / "kitti_odometry_poses/08.txt"
    everything = kitti_pairs(poses, exclude=())
    frames = [(r.extra["source_frame"], r.extra["target_frame"]) for r in everything]
    assert len(everything) == 307 and (15, 58) in frames
    assert frames[:3] == [(0, 14), (15, 58), (59, 78)]
    default = kitti_pairs(poses)
    assert [(r.extra["source_frame"], r.extra["target_frame"]) for r in default] == \
        [f for f in frames if f != (15, 58)]


def test_kitti_builder_on_synthetic_poses_and_calib_options(tmp_path):
    poses = tmp_path / "poses"
    poses.mkdir()
    _write_poses(poses / "00.txt", _line(40), with_time=True)
    _write_poses(poses / "11.txt", _line(40), with_time=False)
    Tr = np.eye(4)
    Tr[:3, :3] = Rotation.from_euler("zyx", [90, 0, -90], degrees=True).as_matrix()
    Tr[:3, 3] = [0.1, -0.2, 0.3]
    root = tmp_path / "dataset"
    for seq in ("00", "11"):
        (root / "sequences" / seq).mkdir(parents=True)
        (root / "sequences" / seq / "calib.txt").write_text(
            "P0: " + " ".join(["1"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in
                                                         Tr[:3].ravel()) + "\n")
    records = kitti_pairs(poses, calib=root)
    assert [(r.sequence, r.extra["source_frame"], r.extra["target_frame"]) for r in records] \
        == [(s, a, b) for s in ("00", "11") for a, b in [(0, 10), (11, 21), (22, 32)]]
    # cam0 moves 10 m forward (+z); the Velodyne sees the target 10 m along Tr^-1's image
    shift = np.eye(4)
    shift[2, 3] = -10.0  # P_target^-1 P_source for identity rotations
    expected = np.linalg.inv(Tr) @ shift @ Tr
    np.testing.assert_allclose(records[0].T_target_source, expected, atol=1e-9)
    with pytest.raises(ValueError, match="no built-in Tr for sequence '11'"):
        kitti_pairs(poses)
    with pytest.raises(ValueError, match="Tr differs between sequences"):
        kitti_pairs(poses, calib=root / "sequences/00/calib.txt")
    with pytest.raises(ValueError, match="no entry for sequence"):
        kitti_pairs(poses, calib={"00": Tr})
    mapped = kitti_pairs(poses, ["11"], calib={11: Tr[:3]})
    np.testing.assert_allclose(mapped[0].T_target_source, expected, atol=1e-9)
    # only frames with scans on disk count when scans_root is given
    velodyne = root / "sequences/00/velodyne"
    velodyne.mkdir()
    for f in range(40):
        if f != 10:
            (velodyne / f"{f:06d}.bin").write_bytes(b"")
    on_disk = kitti_pairs(poses, ["00"], calib=root, scans_root=root)
    assert [(r.extra["source_frame"], r.extra["target_frame"]) for r in on_disk][:2] == \
        [(1, 11), (12, 22)]
    with pytest.raises(ValueError, match="13"):
        (poses / "05.txt").write_text("1 2 3\n")
        read_kitti_poses(poses / "05.txt")


# --------------------------------------------------------------------------------------------
# the JSON format
# --------------------------------------------------------------------------------------------
def _record(**changes):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    T[:3, 3] = [1.0, 2.0, 0.5]
    fields = dict(source="a/0001.bin", target="a/0000.bin", T_target_source=T,
                  sensor="kitti/velodyne", sequence="00")
    fields.update(changes)
    return PairRecord(**fields)


def test_pair_list_round_trip_and_both_layouts(tmp_path):
    records = PairList([_record(), _record(source="b/x.pcd", sequence="xy",
                                           extra={"source_sensor": "livox",
                                                  "target_sensor": "ouster128",
                                                  "reference": "icp_refined",
                                                  "score": np.float32(0.5)})],
                       meta={"dataset": "mine"})
    path = write_pair_list(tmp_path / "list.json", records)
    back = read_pair_list(path)
    assert list(back) == list(records)
    assert back.meta == {"dataset": "mine", "format": "cvsd-pair-list/1", "count": 2}
    assert back[1].source_sensor == "livox" and back[1].target_sensor == "ouster128"
    assert back[0].source_sensor == back[0].target_sensor == "kitti/velodyne"
    assert back[1].extra["score"] == 0.5
    assert path.read_text().count("\n  {") == 2  # one pair per line
    # sorted keys: the same content in any construction order writes the same bytes
    again = write_pair_list(tmp_path / "again.json", list(back), meta={"dataset": "mine"})
    assert again.read_bytes() == path.read_bytes()
    # a bare list of records is a pair list too
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps([r.to_json() for r in records]))
    assert list(read_pair_list(bare)) == list(records)
    # files are checked against a root on request
    with pytest.raises(PairListError, match="does not exist"):
        read_pair_list(path, root=tmp_path, check_files=True)
    for name in ("a/0001.bin", "a/0000.bin", "b/x.pcd"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    assert len(read_pair_list(path, root=tmp_path, check_files=True)) == 2


@pytest.mark.parametrize("mutate, message", [
    (lambda e: e.pop("sensor"), "missing key"),
    (lambda e: e.update(T_target_source=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "4 rows of 4"),
    (lambda e: e["T_target_source"][0].__setitem__(0, 2.0), "not orthonormal"),
    (lambda e: e["T_target_source"][0].__setitem__(3, float("nan")), "non-finite"),
    (lambda e: e["T_target_source"][3].__setitem__(0, 0.5), "last row"),
    (lambda e: e["T_target_source"][0].__setitem__(0, True), "non-number"),
    (lambda e: e.update(T_target_source=np.diag([1.0, 1, -1, 1]).tolist()), "det <= 0"),
    (lambda e: e.update(source="/data/kitti/0.bin"), "is absolute"),
    (lambda e: e.update(target="../elsewhere/0.bin"), r"climbs out"),
    (lambda e: e.update(sequence=8), "sequence must be a string"),
    (lambda e: e.update(source_sensor=""), "source_sensor must be a non-empty string"),
])
def test_pair_list_validation_errors_name_the_record(tmp_path, mutate, message):
    entries = [_record().to_json(), _record().to_json()]
    mutate(entries[1])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"pairs": entries}))
    with pytest.raises(PairListError, match=message) as info:
        read_pair_list(path)
    assert "bad.json pair 1" in str(info.value)


def test_pair_list_file_level_errors(tmp_path):
    path = tmp_path / "x.json"
    with pytest.raises(PairListError, match="no such pair-list file"):
        read_pair_list(path)
    path.write_text("{not json")
    with pytest.raises(PairListError, match="invalid JSON"):
        read_pair_list(path)
    path.write_text(json.dumps({"pairs": [], "extra": 1}))
    with pytest.raises(PairListError, match="keys 'pairs'"):
        read_pair_list(path)
    path.write_text(json.dumps({"pairs": [_record().to_json()], "meta": {"count": 2}}))
    with pytest.raises(PairListError, match="meta.count is 2"):
        read_pair_list(path)
    path.write_text(json.dumps({"pairs": [], "meta": {"format": "other/2"}}))
    with pytest.raises(PairListError, match="meta.format"):
        read_pair_list(path)
    path.write_text(json.dumps([_record(source="/abs/0.bin", allow_absolute=True).to_json()]))
    assert read_pair_list(path, allow_absolute=True)[0].source == "/abs/0.bin"
    with pytest.raises(PairListError, match="extra repeats"):
        _record(extra={"sensor": "x"})


# --------------------------------------------------------------------------------------------
# nuScenes
# --------------------------------------------------------------------------------------------
# ego x positions of scene-0001's six key frames: the 1-5 m pairs (inclusive) are listed below
EGO_X = [0.0, 1.0, 2.0, 4.5, 7.0, 12.0]
EXPECTED = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4), (4, 5)]
LIDAR_T = [0.94, 0.0, 1.84]
LIDAR_Q = Rotation.from_euler("z", -90.3, degrees=True).as_quat()  # [x, y, z, w]


def _wxyz(rotation):
    x, y, z, w = rotation.as_quat()
    return [w, x, y, z]


def _ego_rotation(k):
    return Rotation.from_euler("zyx", [20.0 * k, 1.5 * k, -0.7 * k], degrees=True)


def _nuscenes_tables(root):
    """v1.0-test tables: scene-0001 (6 LIDAR_TOP key frames + a sweep + a camera frame),
    scene-0002 (2 key frames 3 m apart)."""
    tables = root / "v1.0-test"
    tables.mkdir(parents=True)
    sensor = [{"token": "s-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
              {"token": "s-cam", "channel": "CAM_FRONT", "modality": "camera"}]
    calibrated = [{"token": "c-lidar", "sensor_token": "s-lidar", "translation": LIDAR_T,
                   "rotation": _wxyz(Rotation.from_quat(LIDAR_Q)), "camera_intrinsic": []},
                  {"token": "c-cam", "sensor_token": "s-cam", "translation": [1, 0, 1.5],
                   "rotation": [1, 0, 0, 0], "camera_intrinsic": np.eye(3).tolist()}]
    scene = [{"token": "sc1", "name": "scene-0001"}, {"token": "sc2", "name": "scene-0002"}]
    sample, sample_data, ego_pose = [], [], []
    frames = [("sc1", k, [EGO_X[k], 0.0, 0.0]) for k in range(6)] + \
        [("sc2", k, [100.0, 3.0 * k, 0.0]) for k in range(2)]
    for scene_token, k, position in frames:
        stamp = 1_000_000 * (k + 1) + (0 if scene_token == "sc1" else 50_000_000)
        token = f"{scene_token}-{k}"
        sample.append({"token": f"sa-{token}", "scene_token": scene_token, "timestamp": stamp})
        ego_pose.append({"token": f"e-{token}", "timestamp": stamp + 17,
                         "translation": position, "rotation": _wxyz(_ego_rotation(k))})
        sample_data.append({"token": f"sd-{token}", "sample_token": f"sa-{token}",
                            "ego_pose_token": f"e-{token}", "calibrated_sensor_token": "c-lidar",
                            "timestamp": stamp + 17, "is_key_frame": True,
                            "filename": f"samples/LIDAR_TOP/{token}.pcd.bin"})
        # a camera key frame and a LiDAR sweep of the same sample: both ignored
        ego_pose.append({"token": f"e-cam-{token}", "timestamp": stamp,
                         "translation": [50.0, 0, 0], "rotation": [1, 0, 0, 0]})
        sample_data.append({"token": f"sd-cam-{token}", "sample_token": f"sa-{token}",
                            "ego_pose_token": f"e-cam-{token}",
                            "calibrated_sensor_token": "c-cam", "timestamp": stamp,
                            "is_key_frame": True, "filename": f"samples/CAM_FRONT/{token}.jpg"})
        sample_data.append({"token": f"sd-sweep-{token}", "sample_token": f"sa-{token}",
                            "ego_pose_token": f"e-cam-{token}",
                            "calibrated_sensor_token": "c-lidar", "timestamp": stamp + 50_000,
                            "is_key_frame": False,
                            "filename": f"sweeps/LIDAR_TOP/{token}.pcd.bin"})
    sample_data.reverse()  # table order must not matter
    for name, rows in [("sensor", sensor), ("calibrated_sensor", calibrated), ("scene", scene),
                       ("sample", sample), ("sample_data", sample_data),
                       ("ego_pose", ego_pose)]:
        (tables / f"{name}.json").write_text(json.dumps(rows))
    return root


def _expected_T(k_target, k_source):
    """T_lidar_target<-lidar_source composed independently with scipy (x, y, z, w quats)."""
    def global_lidar(k):
        T_ego = np.eye(4)
        T_ego[:3, :3] = _ego_rotation(k).as_matrix()
        T_ego[:3, 3] = [EGO_X[k], 0.0, 0.0]
        T_lidar = np.eye(4)
        T_lidar[:3, :3] = Rotation.from_quat(LIDAR_Q).as_matrix()
        T_lidar[:3, 3] = LIDAR_T
        return T_ego @ T_lidar

    return np.linalg.inv(global_lidar(k_target)) @ global_lidar(k_source)


def test_nuscenes_gap_filter_and_ground_truth(tmp_path):
    root = _nuscenes_tables(tmp_path / "nuscenes")
    records = nuscenes_pairs(root, "v1.0-test", split=["scene-0001"])
    got = [(r.extra["source_token"], r.extra["target_token"]) for r in records]
    assert got == [(f"sd-sc1-{i}", f"sd-sc1-{j}") for i, j in EXPECTED]
    for record, (i, j) in zip(records, EXPECTED):
        assert record.source == f"samples/LIDAR_TOP/sc1-{i}.pcd.bin"
        assert record.target == f"samples/LIDAR_TOP/sc1-{j}.pcd.bin"
        assert record.sequence == "scene-0001" and record.sensor == "nuscenes/LIDAR_TOP"
        assert record.extra["gap_m"] == pytest.approx(EGO_X[j] - EGO_X[i])
        np.testing.assert_allclose(record.T_target_source, _expected_T(j, i), atol=1e-9)
    # all scenes: scene-0002's pair follows; gap bounds are parameters
    everything = nuscenes_pairs(root, "v1.0-test")
    assert len(everything) == len(EXPECTED) + 1 and everything[-1].sequence == "scene-0002"
    narrow = nuscenes_pairs(root, "v1.0-test", split=["scene-0001"], min_gap_m=2.2,
                            max_gap_m=4.6)
    assert [(r.extra["source_token"][-1], r.extra["target_token"][-1]) for r in narrow] == \
        [("0", "3"), ("1", "3"), ("2", "3"), ("3", "4")]
    # named splits through a split file, as NuScenesFrames takes them
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": ["scene-0001"], "val": ["scene-0002"]}))
    val = nuscenes_pairs(root, "v1.0-test", split="val", split_file=split_file)
    assert [r.sequence for r in val] == ["scene-0002"]
    with pytest.raises(ValueError, match="not in"):
        nuscenes_pairs(root, "v1.0-test", split=["scene-9999"])


def test_nuscenes_sampling_is_seeded_and_files_can_be_checked(tmp_path):
    root = _nuscenes_tables(tmp_path / "nuscenes")
    full = nuscenes_pairs(root, "v1.0-test")
    a = nuscenes_pairs(root, "v1.0-test", max_pairs=4, seed=3)
    b = nuscenes_pairs(root, "v1.0-test", max_pairs=4, seed=3)
    c = nuscenes_pairs(root, "v1.0-test", max_pairs=4, seed=4)
    assert list(a) == list(b) and len(a) == 4 and a.meta["candidates"] == len(full)
    keys = [r.key for r in full]
    assert [keys.index(r.key) for r in a] == sorted(keys.index(r.key) for r in a)
    assert [r.key for r in a] != [r.key for r in c]
    write_pair_list(tmp_path / "a.json", a)
    write_pair_list(tmp_path / "b.json", b)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    lidar = root / "samples/LIDAR_TOP"
    lidar.mkdir(parents=True)
    for k in (0, 1, 2):
        (lidar / f"sc1-{k}.pcd.bin").write_bytes(b"")
    on_disk = nuscenes_pairs(root, "v1.0-test", check_files=True)
    assert [(r.extra["source_token"][-1], r.extra["target_token"][-1]) for r in on_disk] == \
        [("0", "1"), ("0", "2"), ("1", "2")]


# --------------------------------------------------------------------------------------------
# sources: real scans, ICP, simulation, balancing
# --------------------------------------------------------------------------------------------
def _kitti00_records(shared_data):
    folder = shared_data / "kitti_odometry_00"
    return PairList(
        PairRecord(f"velodyne/{p.source_frame:06d}.bin", f"velodyne/{p.target_frame:06d}.bin",
                   p.T_tgt_src, "kitti/velodyne", "00", {"reference": p.kind})
        for p in load_kitti_pairs(folder / "pairs_velodyne_frame.txt") if p.kind == "official")


def test_pair_dataset_reads_real_scans(shared_data, tmp_path):
    folder = shared_data / "kitti_odometry_00"
    records = _kitti00_records(shared_data)
    path = write_pair_list(tmp_path / "k00.json", records)
    dataset = PairDataset(path, folder)
    pair = dataset[0]
    assert pair.name == "00/000001->000000"
    np.testing.assert_array_equal(pair.source, read_points(folder / "velodyne/000001.bin"))
    assert pair.source.dtype == np.float32 and pair.source.shape[1] == 4
    assert pair.T_target_source.dtype == np.float64
    np.testing.assert_allclose(pair.T_target_source, records[0].T_target_source)
    assert pair.source_sensor == pair.target_sensor == "kitti/velodyne"
    small = PairDataset(records, folder, max_points=1000, seed=2)
    first, again = small[1], small[1]
    assert first.source.shape == first.target.shape == (1000, 4)
    np.testing.assert_array_equal(first.source, again.source)
    with pytest.raises(IndexError):
        small[len(small)]


def test_icp_refinement_is_cached_beside_the_list(shared_data, tmp_path, monkeypatch):
    pytest.importorskip("open3d")
    folder = shared_data / "kitti_odometry_00"
    cropped = tmp_path / "velodyne"
    cropped.mkdir()
    for frame in (0, 1):  # 40 m around the sensor keeps the test quick
        points = read_points(folder / f"velodyne/{frame:06d}.bin")
        np.save(cropped / f"{frame:06d}.npy", points[np.linalg.norm(points[:, :2], axis=1) < 40])
    official = [r for r in _kitti00_records(shared_data) if r.source.endswith("000001.bin")
                and r.target.endswith("000000.bin")]
    records = [PairRecord("velodyne/000001.npy", "velodyne/000000.npy", r.T_target_source,
                          r.sensor, r.sequence) for r in official]
    cache = icp_cache_path(tmp_path / "k00.json")
    assert cache.name == "k00.icp.json"
    refined = refine_pair_list(records, tmp_path, cache)
    T = refined[0].T_target_source
    assert refined[0].extra["reference"] == "icp_refined"
    np.testing.assert_allclose(refined[0].extra["T_official"], records[0].T_target_source,
                               atol=1e-11)
    # the dataset's own ICP (point-to-plane, derived) moved the same way: 0.86 m -> 0.68 m
    icp_ref = next(p for p in load_kitti_pairs(folder / "pairs_velodyne_frame.txt")
                   if p.kind == "icp_refined" and (p.target_frame, p.source_frame) == (0, 1))
    assert np.linalg.norm(T[:3, 3] - icp_ref.T_tgt_src[:3, 3]) < 0.03
    assert np.linalg.norm(records[0].T_target_source[:3, 3] - icp_ref.T_tgt_src[:3, 3]) > 0.1
    # a second run reads the cache; a changed setting recomputes
    import cvsd_model.datasets.pairs as pairs_module

    def fail(*args, **kwargs):
        raise AssertionError("ICP ran although the cache holds the result")

    monkeypatch.setattr(pairs_module, "refine_with_icp", fail)
    again = refine_pair_list(records, tmp_path, cache)
    np.testing.assert_array_equal(again[0].T_target_source, refined[0].T_target_source)
    with pytest.raises(AssertionError, match="cache holds"):
        refine_pair_list(records, tmp_path, cache, max_iterations=10)


def _nn_median(pair, T):
    moved = pair.source[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return float(np.median(cKDTree(pair.target[:, :3]).query(moved)[0]))


def test_simulated_pairs_have_exact_ground_truth():
    pytest.importorskip("open3d")
    pairs = SimulatedPairs(3, ["vlp16", "hdl32e", "solid_state"], "os1_128", seed=5,
                           num_threads=1)
    seen = set()
    for index in range(len(pairs)):
        pair = pairs[index]
        plan = pairs.plan(index)
        seen.add(pair.source_sensor)
        assert pair.target_sensor == "sim/os1_128"
        np.testing.assert_allclose(pair.T_target_source, plan["T_target_source"], atol=1e-9)
        assert 1.0 <= np.linalg.norm(pair.T_target_source[:3, 3]) <= 5.0
        median = _nn_median(pair, pair.T_target_source)
        assert median < 0.2
        for shift in ((0.3, 0, 0), (0, 0.3, 0), (-0.3, 0, 0)):  # the GT is the best fit
            D = np.eye(4)
            D[:3, 3] = shift
            assert _nn_median(pair, D @ pair.T_target_source) > median + 0.03
    assert len(seen) >= 2
    # item i depends on (seed, i) only: a fresh source rebuilds it bit for bit
    again = SimulatedPairs(3, ["vlp16", "hdl32e", "solid_state"], "os1_128", seed=5,
                           num_threads=1)[2]
    np.testing.assert_array_equal(again.source, pair.source)
    np.testing.assert_array_equal(again.target, pair.target)


def test_balanced_sampler_draws_equally_from_every_source():
    sampler = BalancedSampler([5, 50, 1000], per_source=20, seed=7)
    assert len(sampler) == 60
    plans = [sampler.epoch_plan(e) for e in range(3)]
    for plan in plans:
        counts = np.bincount([k for k, _ in plan], minlength=3)
        assert counts.tolist() == [20, 20, 20]
        small = np.bincount([i for k, i in plan if k == 0], minlength=5)
        assert small.tolist() == [4] * 5  # a small source repeats evenly
        for k, size in ((1, 50), (2, 1000)):
            chosen = [i for j, i in plan if j == k]
            assert len(set(chosen)) == 20 and max(chosen) < size
    assert plans[0] != plans[1]
    fresh = BalancedSampler([5, 50, 1000], per_source=20, seed=7)
    fresh.set_epoch(2)
    assert list(fresh) == plans[2]
    assert [fresh.draw(n) for n in range(60, 120)] == plans[1]
    assert BalancedSampler([5, 50, 1000], per_source=20, seed=8).epoch_plan(0) != plans[0]
    assert len(BalancedSampler([3, 9])) == 6  # default: the smallest source's size
    with pytest.raises(ValueError):
        BalancedSampler([0, 4])


def test_concat_pairs_addresses_sources():
    a, b = list(range(3)), list(range(10, 15))
    concat = ConcatPairs([a, b], names=["a", "b"])
    assert len(concat) == 8
    assert concat.locate(0) == (0, 0) and concat.locate(3) == (1, 0) and concat[7] == 14
    assert concat[(1, 2)] == 12
    sampler = BalancedSampler(concat.sources, per_source=4, seed=0)
    drawn = [concat[entry] for entry in sampler if entry[0] == 0]
    assert len(drawn) == 4 and set(drawn) == {0, 1, 2}
    with pytest.raises(IndexError):
        concat.locate(8)
