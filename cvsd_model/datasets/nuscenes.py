"""nuScenes key frames read from the official v1.0 JSON tables (no nuscenes-devkit needed).

Layout: ``<dataroot>/<version>/{sample, sample_data, calibrated_sensor, ego_pose, sensor,
scene}.json`` and the blobs at ``<dataroot>/<sample_data.filename>`` (``samples/LIDAR_TOP/
*.pcd.bin``: float32 x, y, z, intensity, ring; ``samples/CAM_*/*.jpg``, 1600x900, undistorted).

One frame per sample (the 2 Hz annotated key frames): the LIDAR_TOP key-frame sample_data of
the sample and, for each requested camera channel, that channel's key-frame sample_data of the
same sample. Points stay in the LIDAR_TOP frame (x right, y forward, z up as mounted on the
roof; metres; intensity 0..255); the sweep is not motion-compensated.

Transforms: every calibrated_sensor and ego_pose record holds ``translation`` (metres) and
``rotation`` (unit quaternion, [w, x, y, z], nuScenes' order) of the child frame in its parent
(sensor in ego, ego in global), i.e. T_parent_child with ``p_parent = R p_child + t``. The
cameras fire up to ~50 ms apart from the LiDAR sweep's timestamp and the car moves meanwhile, so
each sensor's ego pose is taken at its own timestamp:

    T_cam_lidar = inv(T_ego_cam) @ inv(T_global_ego(t_cam)) @ T_global_ego(t_lidar) @ T_ego_lidar

K is the camera's ``camera_intrinsic``. Transforms are composed once at construction (a few
float matrices per frame), so the tables themselves are not kept in memory.

Splits: ``split`` takes an explicit list of scene names, or a split name looked up in
``split_file`` (JSON: ``{"train": ["scene-0001", ...], "val": [...]}``) or, when no file is
given, among the official splits (train, val, test, mini_train, mini_val, ...) that ship with
this package (cvsd_model.datasets.nuscenes_splits: the devkit's lists as data, so no devkit is
needed).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvsd_model.datasets import (
    CameraSource,
    FrameDataset,
    LidarCameraFrame,
    PointBudget,
    read_cloud,
    register_dataset,
    require_dir,
    require_file,
)
from cvsd_model.datasets.nuscenes_splits import official_split

__all__ = [
    "NuScenesFrames",
    "CAMERA_CHANNELS",
    "LIDAR_CHANNEL",
    "quaternion_to_matrix",
    "pose_matrix",
    "invert_rigid",
]

#: The six surround cameras, clockwise from the front.
CAMERA_CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
                   "CAM_FRONT_LEFT")
LIDAR_CHANNEL = "LIDAR_TOP"
#: The LidarCameraFrame.sensor of every nuScenes frame.
NUSCENES_SENSOR = "nuscenes/LIDAR_TOP"

_TABLES = ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "scene")


def quaternion_to_matrix(quaternion: Sequence[float]) -> np.ndarray:
    """3x3 rotation of a quaternion [w, x, y, z] (normalised first; scalar first)."""
    q = np.asarray(quaternion, dtype=np.float64)
    norm = np.linalg.norm(q) if q.shape == (4,) else 0.0
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"expected a non-zero quaternion [w, x, y, z], got {quaternion!r}")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def pose_matrix(record: dict[str, Any]) -> np.ndarray:
    """4x4 T_parent_child of a calibrated_sensor or ego_pose record (rotation, translation)."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(record["rotation"])
    T[:3, 3] = np.asarray(record["translation"], dtype=np.float64)
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform, [R^T | -R^T t] (exact, no general matrix inverse)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _read_table(folder: Path, name: str) -> list[dict[str, Any]]:
    path = require_file(folder / f"{name}.json", f"nuScenes table ({name}.json)")
    try:
        rows = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON ({exc})") from exc
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a JSON list of records")
    return rows


def _named_split(name: str, split_file: Path | None) -> list[str]:
    if split_file is not None:
        path = require_file(Path(split_file), "nuScenes split file")
        splits = json.loads(path.read_text())
        if not isinstance(splits, dict) or name not in splits:
            known = ", ".join(splits) if isinstance(splits, dict) else "none"
            raise ValueError(f"{path}: no split {name!r} (has {known})")
        return [str(scene) for scene in splits[name]]
    return list(official_split(name))


def _select_scenes(scene_names: set[str], split: str | Sequence[str] | None,
                   split_file: str | Path | None, where: Path) -> set[str]:
    if split is None:
        if split_file is not None:
            raise ValueError("split_file is given but split is None: name the split to use")
        return set(scene_names)
    if isinstance(split, str):
        # A named split covers the whole dataset; a version (mini, a partial download's own
        # tables) holds only some of its scenes, so keep those it has.
        chosen = set(_named_split(split, Path(split_file) if split_file else None)) & scene_names
        if not chosen:
            raise ValueError(f"split {split!r} has no scene of {where}/scene.json")
        return chosen
    chosen = {str(name) for name in split}
    missing = sorted(chosen - scene_names)
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise ValueError(f"{len(missing)} scene name(s) not in {where}/scene.json: {shown}")
    if not chosen:
        raise ValueError("split is an empty list of scene names")
    return chosen


@register_dataset("nuscenes")
class NuScenesFrames(FrameDataset):
    """nuScenes key frames (LIDAR_TOP + cameras) from the v1.0 tables; see the module docstring.

    Args:
        dataroot: folder holding ``<version>/`` and the ``samples/`` blobs.
        version: table folder name, e.g. ``v1.0-trainval``, ``v1.0-mini``, ``v1.0-test``.
        split: None (every scene of the version), a split name (``"train"``, ``"val"``, ...,
            looked up in `split_file` or the official splits shipped with the package) or a list
            of scene names.
        split_file: JSON ``{split name: [scene names]}`` for named splits.
        cameras: camera channels to attach, in this order (default: the six CAM_* channels).
        check_files: list only samples whose LiDAR file exists and attach only cameras whose
            image exists (samples left without a camera are skipped, see ``skipped``); False
            trusts the tables (faster on slow file systems; a missing file fails in __getitem__).
        budget, seed: the point budget and the seed of its per-item generator.

    Frames are ordered by scene name, then by timestamp; names are ``<scene name>/<sample token>``.
    """

    def __init__(self, dataroot: str | Path, version: str = "v1.0-trainval",
                 split: str | Sequence[str] | None = None, split_file: str | Path | None = None,
                 cameras: Sequence[str] = CAMERA_CHANNELS, check_files: bool = True,
                 budget: PointBudget | None = None, seed: int = 0) -> None:
        super().__init__(budget, seed)
        self.dataroot = require_dir(Path(dataroot), "nuScenes dataroot")
        tables_dir = require_dir(self.dataroot / version, f"nuScenes table folder ({version})")
        self.version = version
        cameras = [cameras] if isinstance(cameras, str) else list(cameras)
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must name at least one channel, each once: {cameras}")
        self.camera_channels = tuple(cameras)
        tables = {name: _read_table(tables_dir, name) for name in _TABLES}

        sensors = {row["token"]: row for row in tables["sensor"]}
        camera_known = sorted(row["channel"] for row in sensors.values()
                              if row.get("modality") == "camera")
        unknown = [c for c in cameras if c not in camera_known]
        if unknown:
            raise ValueError(f"camera channel(s) {', '.join(unknown)} not in "
                             f"{tables_dir}/sensor.json (cameras: {', '.join(camera_known)})")
        if not any(row["channel"] == LIDAR_CHANNEL for row in sensors.values()):
            raise ValueError(f"{tables_dir}/sensor.json has no {LIDAR_CHANNEL} sensor")
        calibrated = {row["token"]: row for row in tables["calibrated_sensor"]}
        channel_of = {token: sensors[row["sensor_token"]]["channel"]
                      for token, row in calibrated.items()}

        scenes = {row["name"]: row for row in tables["scene"]}
        chosen = _select_scenes(set(scenes), split, split_file, tables_dir)
        scene_name = {scenes[name]["token"]: name for name in chosen}
        samples = [row for row in tables["sample"] if row["scene_token"] in scene_name]
        samples.sort(key=lambda row: (scene_name[row["scene_token"]], row["timestamp"]))

        # Key-frame sample_data of the chosen samples, by sample and channel.
        wanted = {LIDAR_CHANNEL, *cameras}
        sample_tokens = {row["token"] for row in samples}
        key_frames: dict[str, dict[str, dict[str, Any]]] = {}
        for row in tables["sample_data"]:
            if not row.get("is_key_frame") or row["sample_token"] not in sample_tokens:
                continue
            channel = channel_of[row["calibrated_sensor_token"]]
            if channel not in wanted:
                continue
            per_sample = key_frames.setdefault(row["sample_token"], {})
            if channel in per_sample:
                raise ValueError(f"{tables_dir}/sample_data.json: sample {row['sample_token']} "
                                 f"has two {channel} key frames")
            per_sample[channel] = row
        # Only the poses of the chosen key frames: trainval has 2.6 M ego poses, mostly sweeps.
        needed = {data["ego_pose_token"] for frames in key_frames.values()
                  for data in frames.values()}
        ego_poses = {row["token"]: row for row in tables["ego_pose"] if row["token"] in needed}
        del tables  # the big tables go; only the per-frame results below stay

        def T_global_sensor(data: dict[str, Any]) -> np.ndarray:
            # sensor -> ego at this sample_data's own timestamp -> global
            return (pose_matrix(ego_poses[data["ego_pose_token"]])
                    @ pose_matrix(calibrated[data["calibrated_sensor_token"]]))

        self.skipped: list[str] = []
        self._items: list[tuple[Path, tuple[CameraSource, ...]]] = []
        for sample in samples:
            name = f"{scene_name[sample['scene_token']]}/{sample['token']}"
            frames = key_frames.get(sample["token"], {})
            lidar = frames.get(LIDAR_CHANNEL)
            cloud = self.dataroot / lidar["filename"] if lidar else None
            if cloud is None or (check_files and not cloud.is_file()):
                self.skipped.append(name)
                continue
            T_global_lidar = T_global_sensor(lidar)
            views = []
            for channel in cameras:
                data = frames.get(channel)
                if data is None:
                    continue
                image = self.dataroot / data["filename"]
                if check_files and not image.is_file():
                    continue
                intrinsics = np.asarray(calibrated[data["calibrated_sensor_token"]]
                                        ["camera_intrinsic"], dtype=np.float64)
                T_cam_lidar = invert_rigid(T_global_sensor(data)) @ T_global_lidar
                views.append(CameraSource(channel, image, intrinsics, T_cam_lidar))
            if not views:
                self.skipped.append(name)
                continue
            self._items.append((cloud, tuple(views)))
            self.names.append(name)
        if not self._items:
            raise FileNotFoundError(f"{self.dataroot}: none of the {len(samples)} selected "
                                    f"{version} samples has a LiDAR file and a camera image "
                                    f"({', '.join(cameras)}) on disk")

    def cameras(self, index: int) -> list[CameraSource]:
        """The attached cameras of frame `index` (calibration only, no image read)."""
        return list(self._items[self._check_index(index)][1])

    def _load(self, index: int) -> LidarCameraFrame:
        cloud, cameras = self._items[index]
        views = tuple(camera.view() for camera in cameras)
        return LidarCameraFrame(self.names[index], read_cloud(cloud), views, NUSCENES_SENSOR)
