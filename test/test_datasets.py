"""Frame dataset readers (cvsd_model.datasets): registry, KITTI, calib_from_pkl.json, nuScenes.

Projections are checked against pixels computed here from the raw calibration text/JSON with
plain numpy (P2 @ R0 @ Tr @ p, cam2img @ lidar2cam @ p, nuScenes poses composed with scipy),
never against the readers' own helpers.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

import cvsd_model.datasets as datasets
from cvsd_model.datasets import (
    CalibPklFrames,
    KittiObjectFrames,
    KittiOdometryFrames,
    NuScenesFrames,
    PointBudget,
    build_dataset,
    dataset_names,
    load_image,
    register_dataset,
)
from cvsd_model.teacher.lifting import ViewFeatures, lift_features, project_points, visible

PIXEL_TOL = 1e-3


# ------------------------------------------------------------------------------------------
# independent expectations
# ------------------------------------------------------------------------------------------

def _calib_text(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            out[key.strip()] = np.array(values.split(), dtype=np.float64)
    return out


def _pad(matrix: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: matrix.shape[0], : matrix.shape[1]] = matrix
    return out


def _hand_pixels(points: np.ndarray, lidar2img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels and (N,) third homogeneous coordinate of lidar2img (3x4) @ [p; 1]."""
    xyz1 = np.c_[points[:, :3].astype(np.float64), np.ones(len(points))]
    h = xyz1 @ lidar2img[:3].T
    return h[:, :2] / h[:, 2:3], h[:, 2]


def _reader_pixels(points: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels, depth and the visible mask through the lifting code on the reader's CameraView."""
    xyz = torch.from_numpy(points[:, :3].astype(np.float64))
    uv, depth = project_points(xyz, camera.T_cam_lidar, camera.intrinsics)
    mask = visible(uv, depth, camera.image_size)
    return uv.numpy(), depth.numpy(), mask.numpy()


def _assert_same_pixels(points: np.ndarray, camera, lidar2img: np.ndarray,
                        min_depth: float = 1.0) -> np.ndarray:
    expected, w = _hand_pixels(points, lidar2img)
    uv, depth, mask = _reader_pixels(points, camera)
    front = w > min_depth
    assert front.sum() > 100
    np.testing.assert_allclose(uv[front], expected[front], atol=PIXEL_TOL, rtol=0)
    # The depth is the third row of the same projection (KITTI's P2 has a 2.7-5 mm z offset).
    np.testing.assert_allclose(depth[front], w[front], atol=1e-6, rtol=0)
    return mask


def _raw_bin(path: Path, columns: int) -> np.ndarray:
    rows = np.fromfile(path, dtype=np.float32).reshape(-1, columns)[:, :4]
    return rows[np.isfinite(rows).all(axis=1)]


# ------------------------------------------------------------------------------------------
# registry and errors
# ------------------------------------------------------------------------------------------

def test_registry_lists_builds_and_rejects(tmp_path, monkeypatch):
    assert {"kitti_odometry", "kitti_object", "calib_pkl", "nuscenes"} <= set(dataset_names())
    with pytest.raises(ValueError, match="unknown frame dataset 'nope'.*kitti_object"):
        build_dataset("nope")
    # Isolate the registry so the classes below do not leak into other tests.
    monkeypatch.setattr(datasets, "_DATASETS", dict(datasets._DATASETS))

    @register_dataset("toy")
    class Toy(datasets.FrameDataset):
        def __init__(self, size: int = 2) -> None:
            super().__init__()
            self.names = [f"f{i}" for i in range(size)]

    toy = build_dataset("toy", size=3)
    assert isinstance(toy, Toy) and len(toy) == 3 and "toy" in dataset_names()
    with pytest.raises(IndexError):
        toy[3]
    with pytest.raises(ValueError, match="already registered"):
        register_dataset("toy")(type("Other", (datasets.FrameDataset,), {}))


def test_missing_paths_are_named(tmp_path):
    missing = tmp_path / "nowhere"
    for make in (lambda: KittiObjectFrames(missing), lambda: KittiOdometryFrames(missing),
                 lambda: CalibPklFrames(missing), lambda: NuScenesFrames(missing)):
        with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
            make()
    with pytest.raises(FileNotFoundError, match="v1.0-mini"):
        NuScenesFrames(tmp_path, version="v1.0-mini")
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing / "a.png"))):
        load_image(missing / "a.png")
    (tmp_path / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "training" / "image_2"))):
        KittiObjectFrames(tmp_path)


# ------------------------------------------------------------------------------------------
# KITTI object (real)
# ------------------------------------------------------------------------------------------

def test_kitti_object_projection_matches_hand_computation(shared_data):
    root = shared_data / "kitti_object"
    dataset = KittiObjectFrames(root)
    assert dataset.names == ["000000", "000001", "000002"]
    for index, name in enumerate(dataset.names):
        frame = dataset[index]
        calib = _calib_text(root / "training" / "calib" / f"{name}.txt")
        P2 = calib["P2"].reshape(3, 4)
        R0 = _pad(calib["R0_rect"].reshape(3, 3))
        Tr = _pad(calib["Tr_velo_to_cam"].reshape(3, 4))
        np.testing.assert_array_equal(frame.points, _raw_bin(root / "training" / "velodyne"
                                                             / f"{name}.bin", 4))
        (camera,) = frame.cameras
        with Image.open(root / "training" / "image_2" / f"{name}.png") as image:
            assert camera.image_size == (image.height, image.width)
        mask = _assert_same_pixels(frame.points, camera, P2 @ R0 @ Tr)
        # A 360-degree HDL-64E scan: the front camera sees roughly a sixth of it.
        assert mask.sum() > 10_000, (name, int(mask.sum()))


def test_kitti_object_fov_sample_folds_p2_translation(shared_data):
    folder = shared_data / "kitti_object_000008_fov"
    info = json.loads((folder / "calib_from_pkl.json").read_text())
    cam2 = info["images"]["CAM2"]
    hand = np.array(cam2["cam2img"]) @ np.array(cam2["lidar2cam"])
    # The dump's own lidar2img agrees with cam2img(=P2) @ lidar2cam(rectified cam0).
    np.testing.assert_allclose(hand, np.array(cam2["lidar2img"]), atol=1e-6)

    dataset = CalibPklFrames(folder)
    assert dataset.names == ["000008"]
    frame = dataset[0]
    (camera,) = frame.cameras
    assert camera.name == "CAM2" and camera.image_size == (375, 1242)
    np.testing.assert_array_equal(frame.points, _raw_bin(folder / "000008.bin", 4))
    mask = _assert_same_pixels(frame.points, camera, hand)
    # The cloud was cropped to the image_2 frustum: nearly every point must land in the image.
    assert mask.mean() > 0.99, mask.mean()
    # Sensitivity: dropping P2's translation column (44.86 px m) moves near points by > 1 px,
    # so the comparison above would catch a reader that ignored it.
    K_only = np.array(cam2["cam2img"])[:3, :3] @ np.array(cam2["lidar2cam"])[:3]
    wrong, _ = _hand_pixels(frame.points, K_only)
    right, w = _hand_pixels(frame.points, hand)
    assert np.abs(wrong - right)[w > 1].max() > 1.0


def test_calib_pkl_rejects_inconsistent_lidar2img(shared_data, tmp_path):
    folder = shared_data / "kitti_object_000008_fov"
    info = json.loads((folder / "calib_from_pkl.json").read_text())
    for name in ("000008.bin", "000008.png"):
        os.symlink(folder / name, tmp_path / name)
    # lidar2cam already in the cam2 frame while cam2img still carries P2's translation.
    lidar2cam = np.array(info["images"]["CAM2"]["lidar2cam"])
    lidar2cam[0, 3] += 0.06
    info["images"]["CAM2"]["lidar2cam"] = lidar2cam.tolist()
    (tmp_path / "calib_from_pkl.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="lidar2img differs"):
        CalibPklFrames(tmp_path)


# ------------------------------------------------------------------------------------------
# nuScenes calib_from_pkl.json sample (real)
# ------------------------------------------------------------------------------------------

def test_nuscenes_sample_six_cameras_match_hand_projection(shared_data):
    folder = shared_data / "nuscenes_sample"
    info = json.loads((folder / "calib_from_pkl.json").read_text())
    frame = CalibPklFrames(folder, sensor="nuscenes/LIDAR_TOP")[0]
    np.testing.assert_array_equal(frame.points,
                                  _raw_bin(folder / info["lidar_points"]["lidar_path"], 5))
    channels = {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                "CAM_BACK_RIGHT"}
    assert {c.name for c in frame.cameras} == channels and len(frame.cameras) == 6
    seen = {}
    for camera in frame.cameras:
        entry = info["images"][camera.name]
        assert camera.image_size == (900, 1600)
        hand = np.array(entry["cam2img"]) @ np.array(entry["lidar2cam"])[:3]
        mask = _assert_same_pixels(frame.points, camera, hand)
        assert mask.sum() > 1000, (camera.name, int(mask.sum()))
        seen[camera.name] = frame.points[mask]

    # LIDAR_TOP axes, read from the dump's lidar2ego rather than assumed: its y axis points
    # along ego +x (forward) and its x axis along ego -y (right).
    R = np.array(info["lidar_points"]["lidar2ego"])[:3, :3]
    assert R[0, 1] > 0.99 and R[1, 0] < -0.99
    front, back = seen["CAM_FRONT"], seen["CAM_BACK"]
    assert (front[:, 1] > 0).mean() > 0.99 and abs(front[:, 0].mean()) < 0.3 * front[:, 1].mean()
    assert (back[:, 1] < 0).mean() > 0.99
    assert (seen["CAM_FRONT_RIGHT"][:, 0] > 0).mean() > 0.9
    assert (seen["CAM_FRONT_LEFT"][:, 0] < 0).mean() > 0.9


# ------------------------------------------------------------------------------------------
# nuScenes tables (synthetic, written here)
# ------------------------------------------------------------------------------------------

def _quat_wxyz(rotation: Rotation) -> list[float]:
    x, y, z, w = rotation.as_quat()
    return [float(w), float(x), float(y), float(z)]


def _scipy_pose(record: dict) -> np.ndarray:
    w, x, y, z = record["rotation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = record["translation"]
    return T


def _write_image(path: Path, width: int, height: int, value: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((height, width, 3), value, np.uint8)).save(path)


def _write_nuscenes(root: Path) -> dict:
    """v1.0-test tables for 1 scene, 2 samples, LIDAR_TOP + CAM_FRONT + CAM_BACK (+ a radar and
    a non-key camera frame that must be ignored). Returns the records the test needs."""
    rng = np.random.default_rng(7)
    tables: dict[str, list] = {name: [] for name in
                               ("sensor", "calibrated_sensor", "ego_pose", "sample",
                                "sample_data", "scene", "log")}
    tables["log"].append({"token": "log0", "logfile": "synthetic", "vehicle": "v",
                          "date_captured": "2020-01-01", "location": "nowhere"})
    tables["scene"].append({"token": "scene0", "name": "scene-0001", "description": "synthetic",
                            "log_token": "log0", "nbr_samples": 2, "first_sample_token": "s0",
                            "last_sample_token": "s1"})
    # Mounting rotations as on the nuScenes car (LiDAR x right; cameras z forward / backward),
    # each perturbed by a small random rotation so no axis is exactly aligned.
    mounts = {
        "LIDAR_TOP": ("lidar", Rotation.from_euler("z", -90, degrees=True), [0.94, 0.0, 1.84], []),
        "CAM_FRONT": ("camera", Rotation.from_matrix([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]),
                      [1.70, 0.02, 1.51], [[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]]),
        "CAM_BACK": ("camera", Rotation.from_matrix([[0, 0, -1], [1, 0, 0], [0, -1, 0]]),
                     [0.03, 0.0, 1.57], [[809.0, 0, 829.0], [0, 809.0, 481.0], [0, 0, 1]]),
        "RADAR_FRONT": ("radar", Rotation.identity(), [3.4, 0.0, 0.5], []),
    }
    for channel, (modality, rotation, translation, K) in mounts.items():
        tables["sensor"].append({"token": f"sensor-{channel}", "channel": channel,
                                 "modality": modality})
        jitter = Rotation.from_rotvec(rng.normal(0, 0.02, 3))
        tables["calibrated_sensor"].append({
            "token": f"cs-{channel}", "sensor_token": f"sensor-{channel}",
            "translation": translation, "rotation": _quat_wxyz(jitter * rotation),
            "camera_intrinsic": K})
    # Camera exposures 30-45 ms before the sweep timestamp; the car drives ~10 m/s and turns.
    offsets = {"LIDAR_TOP": 0, "CAM_FRONT": -40_000, "CAM_BACK": -30_000, "RADAR_FRONT": -5_000}
    start = 1_533_000_000_000_000  # microseconds
    lidar_points = {}
    for k, (sample, t0) in enumerate([("s0", start), ("s1", start + 500_000)]):
        tables["sample"].append({"token": sample, "timestamp": t0, "scene_token": "scene0",
                                 "prev": "s0" if k else "", "next": "" if k else "s1"})
        for channel, offset in offsets.items():
            t = t0 + offset
            seconds = (t - start) * 1e-6
            yaw = 0.3 + 0.4 * seconds  # turning at 0.4 rad/s
            pose = {"token": f"ego-{sample}-{channel}", "timestamp": t,
                    "rotation": _quat_wxyz(Rotation.from_euler("zyx", [yaw, 0.01, -0.02])),
                    "translation": [600.0 + 10.0 * seconds, 1700.0 + k, 0.1]}
            tables["ego_pose"].append(pose)
            ext = {"LIDAR_TOP": "pcd.bin", "CAM_FRONT": "jpg", "CAM_BACK": "png",
                   "RADAR_FRONT": "pcd"}[channel]
            filename = f"samples/{channel}/syn__{channel}__{t}.{ext}"
            tables["sample_data"].append({
                "token": f"sd-{sample}-{channel}", "sample_token": sample,
                "ego_pose_token": pose["token"], "calibrated_sensor_token": f"cs-{channel}",
                "timestamp": t, "fileformat": ext.split(".")[0], "is_key_frame": True,
                "height": 0, "width": 0, "filename": filename, "prev": "", "next": ""})
            if channel == "LIDAR_TOP":
                # Points ahead of and behind the car, within 30 m, 5 float columns (ring last).
                xyz = np.c_[rng.uniform(-8, 8, 400), rng.uniform(-30, 30, 400),
                            rng.uniform(-1.5, 1.0, 400)]
                cloud = np.c_[xyz, rng.uniform(0, 255, 400), rng.integers(0, 32, 400)]
                (root / filename).parent.mkdir(parents=True, exist_ok=True)
                cloud.astype(np.float32).tofile(root / filename)
                lidar_points[sample] = cloud[:, :4].astype(np.float32)
            elif channel.startswith("CAM"):
                _write_image(root / filename, 64 + k, 36, 10 * k + len(channel))
    # A non-key CAM_FRONT frame of s0 with its own ego pose: must not be picked.
    tables["ego_pose"].append({"token": "ego-sweep", "timestamp": 1_533_000_000_020_000,
                               "rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]})
    tables["sample_data"].append({
        "token": "sd-sweep", "sample_token": "s0", "ego_pose_token": "ego-sweep",
        "calibrated_sensor_token": "cs-CAM_FRONT", "timestamp": 1_533_000_000_020_000,
        "fileformat": "jpg", "is_key_frame": False, "height": 0, "width": 0,
        "filename": "sweeps/CAM_FRONT/sweep.jpg", "prev": "", "next": ""})
    _write_image(root / "sweeps" / "CAM_FRONT" / "sweep.jpg", 8, 8, 0)
    # Reverse the sample table: the reader must order frames by timestamp, not file order.
    tables["sample"].reverse()
    (root / "v1.0-test").mkdir()
    for name, rows in tables.items():
        (root / "v1.0-test" / f"{name}.json").write_text(json.dumps(rows))
    return {"tables": tables, "points": lidar_points}


def _records(tables: dict, name: str) -> dict:
    return {row["token"]: row for row in tables[name]}


def test_nuscenes_tables_compose_each_ego_pose_at_its_timestamp(tmp_path):
    written = _write_nuscenes(tmp_path)
    tables = written["tables"]
    cs, ego, sd = (_records(tables, n) for n in ("calibrated_sensor", "ego_pose", "sample_data"))
    dataset = NuScenesFrames(tmp_path, version="v1.0-test", cameras=("CAM_FRONT", "CAM_BACK"))
    assert dataset.names == ["scene-0001/s0", "scene-0001/s1"] and dataset.skipped == []
    for index, sample in enumerate(["s0", "s1"]):
        frame = dataset[index]
        np.testing.assert_array_equal(frame.points, written["points"][sample])
        assert [c.name for c in frame.cameras] == ["CAM_FRONT", "CAM_BACK"]
        lidar = sd[f"sd-{sample}-LIDAR_TOP"]
        T_ego_lidar = _scipy_pose(cs["cs-LIDAR_TOP"])
        T_global_lidar = _scipy_pose(ego[lidar["ego_pose_token"]]) @ T_ego_lidar
        for camera in frame.cameras:
            data = sd[f"sd-{sample}-{camera.name}"]
            T_ego_cam = _scipy_pose(cs[f"cs-{camera.name}"])
            T_global_cam = _scipy_pose(ego[data["ego_pose_token"]]) @ T_ego_cam
            expected = np.linalg.inv(T_global_cam) @ T_global_lidar
            np.testing.assert_allclose(camera.T_cam_lidar, expected, atol=1e-9)
            K = np.array(cs[f"cs-{camera.name}"]["camera_intrinsic"])
            np.testing.assert_array_equal(camera.intrinsics, K)
            assert camera.image_size == (36, 64 + index)
            # Using the LiDAR's ego pose for the camera (no ego motion) gives another transform:
            # 0.3-0.4 m of travel and ~0.015 rad of turn between the two timestamps.
            T_static = np.linalg.inv(T_ego_cam) @ T_ego_lidar
            assert np.abs(camera.T_cam_lidar[:3, 3] - T_static[:3, 3]).max() > 0.2
            # And the pixels follow: K (T p) by hand against the lifting projection.
            uv, _, _ = _reader_pixels(frame.points, camera)
            expected_uv, w = _hand_pixels(frame.points, K @ expected[:3])
            front = w > 1
            np.testing.assert_allclose(uv[front], expected_uv[front], atol=PIXEL_TOL, rtol=0)


def test_nuscenes_tables_splits_and_missing_files(tmp_path):
    _write_nuscenes(tmp_path)
    kwargs = {"version": "v1.0-test", "cameras": ("CAM_FRONT", "CAM_BACK")}
    assert len(NuScenesFrames(tmp_path, split=["scene-0001"], **kwargs)) == 2
    with pytest.raises(ValueError, match="scene-0002"):
        NuScenesFrames(tmp_path, split=["scene-0002"], **kwargs)
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": ["scene-0001"], "val": ["scene-0999"]}))
    assert len(NuScenesFrames(tmp_path, split="train", split_file=split_file, **kwargs)) == 2
    with pytest.raises(ValueError, match="'val' has no scene"):
        NuScenesFrames(tmp_path, split="val", split_file=split_file, **kwargs)
    with pytest.raises(ValueError, match="CAM_SIDE.*CAM_BACK, CAM_FRONT"):
        NuScenesFrames(tmp_path, version="v1.0-test", cameras=("CAM_SIDE",))

    # Only the cameras whose image exists; samples without their LiDAR file are skipped.
    next(tmp_path.glob("samples/CAM_BACK/*1533000000470000.png")).unlink()
    next(tmp_path.glob("samples/LIDAR_TOP/*1533000000000000.pcd.bin")).unlink()
    dataset = NuScenesFrames(tmp_path, **kwargs)
    assert dataset.names == ["scene-0001/s1"] and dataset.skipped == ["scene-0001/s0"]
    assert [c.name for c in dataset[0].cameras] == ["CAM_FRONT"]
    with pytest.raises(FileNotFoundError, match="LIDAR_TOP"):
        NuScenesFrames(tmp_path, check_files=False, **kwargs)[0]


# ------------------------------------------------------------------------------------------
# KITTI odometry (real scans and calib.txt, images written here)
# ------------------------------------------------------------------------------------------

def _odometry_sequence(shared_data: Path, root: Path) -> Path:
    source = shared_data / "kitti_odometry_00"
    sequence = root / "sequences" / "00"
    (sequence / "velodyne").mkdir(parents=True)
    os.symlink(source / "calib.txt", sequence / "calib.txt")
    for stem in ("000000", "000001", "000002"):
        os.symlink(source / "velodyne" / f"{stem}.bin", sequence / "velodyne" / f"{stem}.bin")
    # Images for 000000, 000001 and 000009 (no scan): only 000000 and 000001 are frames.
    for stem in ("000000", "000001", "000009"):
        _write_image(sequence / "image_2" / f"{stem}.png", 1241, 376, 0)
    _write_image(sequence / "image_3" / "000001.png", 1241, 376, 0)
    return sequence


def test_kitti_odometry_matches_calib_txt(shared_data, tmp_path):
    sequence = _odometry_sequence(shared_data, tmp_path)
    calib = _calib_text(shared_data / "kitti_odometry_00" / "calib.txt")
    Tr = _pad(calib["Tr"].reshape(3, 4))
    for root, kwargs in ((tmp_path, {"sequences": ["00"]}), (tmp_path, {}), (sequence, {})):
        dataset = KittiOdometryFrames(root, **kwargs)
        assert dataset.names == ["00/000000", "00/000001"]
    # Both colour cameras where image_3 exists (000001), image_2 alone where it does not.
    for index, (stem, names) in enumerate([("000000", ["image_2"]), ("000001", ["image_2", "image_3"])]):
        frame = dataset[index]
        scan = shared_data / "kitti_odometry_00" / "velodyne" / f"{stem}.bin"
        np.testing.assert_array_equal(frame.points, _raw_bin(scan, 4))
        assert [c.name for c in frame.cameras] == names
        for camera in frame.cameras:
            assert camera.image_size == (376, 1241)
            assert camera.image_path == sequence / camera.name / f"{stem}.png"
            P = calib[f"P{camera.name[-1]}"].reshape(3, 4)
            mask = _assert_same_pixels(frame.points, camera, P @ Tr)
            assert mask.sum() > 10_000
    right = KittiOdometryFrames(tmp_path, cameras="image_3")
    assert right.names == ["00/000001"]
    _assert_same_pixels(right[0].points, right[0].cameras[0], calib["P3"].reshape(3, 4) @ Tr)
    assert [c.name for c in KittiOdometryFrames(tmp_path, cameras=["image_2"])[1].cameras] == ["image_2"]
    with pytest.raises(ValueError, match="image_0 .. image_3"):
        KittiOdometryFrames(tmp_path, cameras="image_5")
    with pytest.raises(ValueError, match="each once"):
        KittiOdometryFrames(tmp_path, cameras=["image_2", "image_2"])
    # The shared sequence has scans but no images.
    with pytest.raises(FileNotFoundError, match=re.escape(str(shared_data / "kitti_odometry_00"
                                                              / "image_2"))):
        KittiOdometryFrames(shared_data / "kitti_odometry_00")
    lonely = tmp_path / "lonely"
    (lonely / "velodyne").mkdir(parents=True)
    os.symlink(sequence / "calib.txt", lonely / "calib.txt")
    os.symlink(sequence / "velodyne" / "000002.bin", lonely / "velodyne" / "000002.bin")
    _write_image(lonely / "image_2" / "000009.png", 8, 4, 0)
    with pytest.raises(FileNotFoundError, match="no frame has both"):
        KittiOdometryFrames(lonely)


def test_kitti_stereo_frame_lifts_from_both_cameras_and_averages_where_both_see(shared_data, tmp_path):
    """A point seen by image_2 and image_3 gets the mean of the two cameras' features, each
    sampled at that camera's own P_i pixel (computed here by hand from calib.txt)."""
    sequence = _odometry_sequence(shared_data, tmp_path)
    _write_image(sequence / "image_3" / "000001.png", 1241, 376, 30)  # left 0, right 30
    calib = _calib_text(shared_data / "kitti_odometry_00" / "calib.txt")
    Tr = _pad(calib["Tr"].reshape(3, 4))
    frame = KittiOdometryFrames(tmp_path)[1]
    assert [c.name for c in frame.cameras] == ["image_2", "image_3"]
    h, w = 8, 32

    def feature_map(image: np.ndarray) -> torch.Tensor:
        # channels: cell column, cell row, the image's value (which camera's map it is)
        rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                                    indexing="ij")
        return torch.stack([cols, rows, torch.full((h, w), float(image[0, 0, 0]))])

    views = [ViewFeatures(feature_map(c.image), c.intrinsics, c.T_cam_lidar, c.image_size) for c in frame.cameras]
    lifted = lift_features(torch.from_numpy(frame.points[:, :3]), views)

    total = np.zeros((len(frame.points), 3))
    count = np.zeros(len(frame.points))
    for key, value in (("P2", 0.0), ("P3", 30.0)):
        uv, depth = _hand_pixels(frame.points, calib[key].reshape(3, 4) @ Tr)
        seen = ((depth >= 0.5) & (depth <= 120) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 1241 - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < 376 - 0.5))
        # A map linear in the cell index samples to the cell coordinate (border cells clamp).
        gx = np.clip((uv[:, 0] + 0.5) * w / 1241 - 0.5, 0, w - 1)
        gy = np.clip((uv[:, 1] + 0.5) * h / 376 - 0.5, 0, h - 1)
        total[seen] += np.c_[gx, gy, np.full(len(gx), value)][seen]
        count += seen
    both, one = np.flatnonzero(count == 2), np.flatnonzero(count >= 1)
    assert len(both) > 10_000 and len(one) > len(both)  # each camera also sees points the other does not
    np.testing.assert_array_equal(lifted.index.numpy(), one)
    np.testing.assert_array_equal(lifted.view_count.numpy(), count)
    expected = total[one] / count[one, None]
    np.testing.assert_allclose(lifted.features.numpy(), expected, atol=2e-3)
    # Where both cameras see a point: the mean of the two cameras' values, and their pixels differ.
    rows = np.searchsorted(one, both)
    assert np.allclose(lifted.features[rows, 2].numpy(), 15.0)
    uv2, _ = _hand_pixels(frame.points[both], calib["P2"].reshape(3, 4) @ Tr)
    uv3, _ = _hand_pixels(frame.points[both], calib["P3"].reshape(3, 4) @ Tr)
    assert np.median(np.abs(uv2[:, 0] - uv3[:, 0])) > 5  # stereo disparity: its own P_i


def test_nuscenes_named_splits_work_without_the_devkit(tmp_path, monkeypatch):
    import sys

    from cvsd_model.datasets.nuscenes_splits import official_split, official_splits

    monkeypatch.setitem(sys.modules, "nuscenes", None)  # importing the devkit now fails
    # The official lists (nuscenes-devkit splits.py): sizes, disjointness, known members.
    splits = official_splits()
    assert {k: len(v) for k, v in splits.items() if k in ("train", "val", "test", "mini_train", "mini_val")} == \
        {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}
    assert len(set(splits["train"]) | set(splits["val"]) | set(splits["test"])) == 1000
    assert splits["mini_val"] == ("scene-0103", "scene-0916")
    assert "scene-0001" in splits["train"] and "scene-0003" in splits["val"]
    # Tables of one version with two scenes: scene-0001 (train) holds s0, scene-0003 (val) s1.
    _write_nuscenes(tmp_path)
    tables = tmp_path / "v1.0-test"
    scenes = json.loads((tables / "scene.json").read_text())
    scenes.append({**scenes[0], "token": "scene1", "name": "scene-0003", "nbr_samples": 1,
                   "first_sample_token": "s1", "last_sample_token": "s1"})
    (tables / "scene.json").write_text(json.dumps(scenes))
    samples = json.loads((tables / "sample.json").read_text())
    for row in samples:
        if row["token"] == "s1":
            row.update(scene_token="scene1", prev="")
    (tables / "sample.json").write_text(json.dumps(samples))
    kwargs = {"version": "v1.0-test", "cameras": ("CAM_FRONT",)}
    assert NuScenesFrames(tmp_path, split="train", **kwargs).names == ["scene-0001/s0"]
    assert NuScenesFrames(tmp_path, split="val", **kwargs).names == ["scene-0003/s1"]
    with pytest.raises(ValueError, match="'test' has no scene"):
        NuScenesFrames(tmp_path, split="test", **kwargs)
    with pytest.raises(ValueError, match="not an official nuScenes split.*mini_train"):
        NuScenesFrames(tmp_path, split="trian", **kwargs)
    # The pair builder takes the same names.
    from cvsd_model.datasets.pairs import nuscenes_pairs

    assert nuscenes_pairs(tmp_path, "v1.0-test", split="train", min_gap_m=0.0) == []  # one frame
    assert official_split("val")[0] == "scene-0003"


# ------------------------------------------------------------------------------------------
# point budget (synthetic)
# ------------------------------------------------------------------------------------------

def _synthetic_sequence(root: Path, points: np.ndarray, frames: int) -> Path:
    (root / "velodyne").mkdir(parents=True)
    eye = "1 0 0 0 0 1 0 0 0 0 1 0"
    projection = "100 0 4 0 0 100 2 0 0 0 1 0"
    (root / "calib.txt").write_text(
        "".join(f"P{i}: {projection}\n" for i in range(4)) + f"Tr: {eye}\n")
    for i in range(frames):
        points.astype(np.float32).tofile(root / "velodyne" / f"{i:06d}.bin")
        _write_image(root / "image_2" / f"{i:06d}.png", 8, 4, 0)
    return root


def test_point_budget_limits_and_is_deterministic_per_index(tmp_path):
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(5000, 3))
    radius = rng.uniform(1, 50, 5000)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = np.c_[directions * radius[:, None], rng.uniform(0, 1, 5000)].astype(np.float32)
    within = points[np.linalg.norm(points[:, :3], axis=1) <= 30]
    # Two frames with identical content: only their index tells their subsamples apart.
    folder = _synthetic_sequence(tmp_path / "seq", points, 2)
    assert len(KittiOdometryFrames(folder)[0].points) == 5000

    budget = PointBudget(max_points=1000, max_range=30.0)
    dataset = KittiOdometryFrames(folder, budget=budget, seed=5)
    first = dataset[0].points
    assert first.shape == (1000, 4)
    assert np.linalg.norm(first[:, :3], axis=1).max() <= 30.0
    # Every kept row is a row of the file within range (subsampling, not resampling).
    kept = {tuple(row) for row in within.tolist()}
    assert all(tuple(row) in kept for row in first.tolist())
    np.testing.assert_array_equal(dataset[0].points, first)  # same call again
    np.testing.assert_array_equal(
        KittiOdometryFrames(folder, budget=budget, seed=5)[0].points, first)  # a new instance
    assert not np.array_equal(dataset[1].points, first)  # same content, other index
    assert not np.array_equal(KittiOdometryFrames(folder, budget=budget, seed=6)[0].points, first)
    np.testing.assert_array_equal(dataset[-1].points, dataset[1].points)

    # Range only: exactly the in-range rows, in file order.
    ranged = KittiOdometryFrames(folder, budget=PointBudget(max_range=30.0))[0].points
    np.testing.assert_array_equal(ranged, within)
    with pytest.raises(TypeError, match="PointBudget"):
        KittiOdometryFrames(folder, budget={"max_points": 10})
