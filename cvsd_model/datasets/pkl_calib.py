"""Frames stored as ``calib_from_pkl.json`` folders: calibration extracted from mmdet3d info dumps.

One folder = one frame: the JSON, the LiDAR file and the camera images side by side. Layout
read here (mmdet3d v1.x info field names):

- ``images.<CAM>.img_path``: the image file (only its name is needed: it is looked up relative
  to the folder, then by file name in the folder);
- ``images.<CAM>.lidar2cam`` (4x4): LiDAR -> that camera's reference frame;
- ``images.<CAM>.cam2img`` (3x3 or 4x4): the projection from that reference frame to pixels.
  A 4x4 cam2img may carry a translation column: mmdet3d's KITTI infos store the rectified
  P_i there with ``lidar2cam`` mapping to rectified cam0 (R0_rect @ Tr_velo_to_cam), so the
  translation is camera i's offset from cam0 and is folded into T_cam_lidar exactly as for the
  KITTI readers (cvsd_model.datasets.kitti.split_projection);
- ``images.<CAM>.lidar2img`` (optional, 4x4): when present it must equal cam2img @ lidar2cam
  (checked, so a file whose lidar2cam means something else is caught at construction);
- ``lidar_points.lidar_path``: the cloud (``.bin``, nuScenes ``.pcd.bin``, ...); KITTI dumps
  without it use the cloud file named like the image (000008.png -> 000008.bin).

Entries of ``images`` that are not cameras (KITTI dumps keep ``R0_rect`` there) or lack an
``img_path``/``lidar2cam``, and cameras whose image file is absent, are skipped. nuScenes
dumps ignore the ego motion between the LiDAR and camera timestamps (their lidar2cam is
computed through one ego pose); NuScenesFrames reads the tables and does not.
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
    require_file,
)
from cvsd_model.datasets.kitti import split_projection
from cvsd_model.io import SUPPORTED_SUFFIXES

__all__ = ["CalibPklFrames", "read_calib_pkl"]

#: File name of the calibration JSON inside a frame folder.
CALIB_JSON = "calib_from_pkl.json"

_CLOUD_SUFFIXES = sorted(SUPPORTED_SUFFIXES, key=len, reverse=True)  # ".pcd.bin" before ".bin"


def _array(entry: dict[str, Any], key: str, shapes: Sequence[tuple[int, int]], where: str
           ) -> np.ndarray:
    try:
        value = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}.{key}: not a numeric matrix ({exc})") from exc
    if value.shape not in shapes or not np.isfinite(value).all():
        wanted = " or ".join("x".join(map(str, shape)) for shape in shapes)
        raise ValueError(f"{where}.{key}: expected a finite {wanted} matrix, got {value.shape}")
    return value


def _resolve(folder: Path, relative: str) -> Path:
    # mmdet3d infos store paths relative to various data roots (or bare names); the frame
    # folder keeps every file side by side, so fall back to the bare file name.
    path = folder / relative
    return path if path.is_file() else folder / Path(relative).name


def _camera(folder: Path, name: str, entry: dict[str, Any], where: str) -> CameraSource | None:
    if "img_path" not in entry or "lidar2cam" not in entry or "cam2img" not in entry:
        return None
    image_path = _resolve(folder, str(entry["img_path"]))
    if not image_path.is_file():
        return None
    lidar2cam = _array(entry, "lidar2cam", [(4, 4)], where)
    cam2img = _array(entry, "cam2img", [(3, 3), (3, 4), (4, 4)], where)
    projection = np.zeros((3, 4))
    projection[:, : cam2img.shape[1]] = cam2img[:3, :4]
    if "lidar2img" in entry:
        lidar2img = _array(entry, "lidar2img", [(3, 4), (4, 4)], where)
        expected = projection @ lidar2cam
        if not np.allclose(lidar2img[:3], expected, rtol=1e-5, atol=1e-4 * np.abs(expected).max()):
            raise ValueError(f"{where}: lidar2img differs from cam2img @ lidar2cam "
                             f"(max {np.abs(lidar2img[:3] - expected).max():.3g}); "
                             "lidar2cam and cam2img do not describe the same camera")
    K, T_cam_ref = split_projection(projection)
    return CameraSource(name, image_path, K, T_cam_ref @ lidar2cam)


def _lidar_path(folder: Path, info: dict[str, Any], cameras: list[CameraSource], json_path: Path
                ) -> Path:
    relative = (info.get("lidar_points") or {}).get("lidar_path")
    if relative:
        return require_file(_resolve(folder, str(relative)), "LiDAR file")
    for camera in cameras:
        for suffix in _CLOUD_SUFFIXES:
            candidate = folder / f"{camera.image_path.stem}{suffix}"
            if candidate.is_file():
                return candidate
    raise FileNotFoundError(f"{json_path}: no lidar_points.lidar_path and no cloud file named "
                            f"like an image ({', '.join(c.image_path.stem for c in cameras)}) "
                            f"in {folder}")


def read_calib_pkl(path: str | Path) -> tuple[Path, list[CameraSource]]:
    """(LiDAR file, usable cameras) of a frame folder or of its calib_from_pkl.json."""
    path = Path(path)
    json_path = path / CALIB_JSON if path.is_dir() else path
    require_file(json_path, f"calibration file ({CALIB_JSON})")
    try:
        info = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{json_path}: invalid JSON ({exc})") from exc
    images = info.get("images")
    if not isinstance(images, dict):
        raise ValueError(f"{json_path}: no 'images' mapping of cameras")
    folder = json_path.parent
    cameras = []
    for name, entry in images.items():
        if isinstance(entry, dict):
            camera = _camera(folder, name, entry, f"{json_path}: images.{name}")
            if camera is not None:
                cameras.append(camera)
    if not cameras:
        raise FileNotFoundError(f"{json_path}: no camera with img_path, lidar2cam and cam2img "
                                f"whose image file exists in {folder}")
    return _lidar_path(folder, info, cameras, json_path), cameras


def _frame_name(cloud: Path) -> str:
    name = cloud.name
    for suffix in _CLOUD_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return cloud.stem


@register_dataset("calib_pkl")
class CalibPklFrames(FrameDataset):
    """Frames of ``calib_from_pkl.json`` folders (see the module docstring for the layout).

    Args:
        folders: one frame folder (or its JSON file), or a sequence of them; a folder that
            holds no calib_from_pkl.json but subfolders that do stands for those subfolders.
        sensor: the LidarCameraFrame.sensor string of these frames (the JSON does not say).
        budget, seed: the point budget and the seed of its per-item generator.

    Frame names are the cloud file names without their suffix (``000008``,
    ``n015-...__LIDAR_TOP__1532402927647951``). Calibration is read at construction.
    """

    def __init__(self, folders: str | Path | Sequence[str | Path], sensor: str = "",
                 budget: PointBudget | None = None, seed: int = 0) -> None:
        super().__init__(budget, seed)
        paths = [folders] if isinstance(folders, (str, Path)) else list(folders)
        if not paths:
            raise ValueError("CalibPklFrames needs at least one frame folder")
        self.sensor = sensor
        self._items: list[tuple[Path, list[CameraSource]]] = []
        for path in map(Path, paths):
            if path.is_dir() and not (path / CALIB_JSON).is_file():
                found = sorted(path.glob(f"*/{CALIB_JSON}"))
                if not found:
                    raise FileNotFoundError(f"{path}: no {CALIB_JSON} in it or its subfolders")
                frame_paths = [p.parent for p in found]
            else:
                frame_paths = [path]
            for frame_path in frame_paths:
                cloud, cameras = read_calib_pkl(frame_path)
                self._items.append((cloud, cameras))
                self.names.append(_frame_name(cloud))

    def cameras(self, index: int) -> list[CameraSource]:
        """The usable cameras of frame `index` (calibration only, no image read)."""
        return list(self._items[self._check_index(index)][1])

    def _load(self, index: int) -> LidarCameraFrame:
        cloud, cameras = self._items[index]
        views = tuple(camera.view() for camera in cameras)
        return LidarCameraFrame(self.names[index], read_cloud(cloud), views, self.sensor)
