"""KITTI readers: the odometry benchmark (sequences) and the object benchmark (training/testing).

Frames: points are in the Velodyne frame (x forward, y left, z up, metres; reflectance 0..1).
KITTI's camera calibration is given as rectified 3x4 projection matrices P_i = K [I | b_i]
that map points of the *rectified cam0* frame to pixels of camera i (b_i is camera i's offset
from cam0 after rectification, in cam0 axes, metres; for the colour cameras its z component is
a few millimetres, not zero). A CameraView wants intrinsics and a rigid LiDAR-to-camera
transform, so ``split_projection`` factors P_i into K = P_i[:, :3] and the translation
[I | K^-1 P_i[:, 3]], which is composed with the LiDAR-to-rectified-cam0 transform. The product
reproduces the official projection ``uv ~ P_i @ T_rect0_velo @ p`` exactly.

Cameras: by default a frame carries both colour cameras, ``image_2`` (left) and, where its
image exists, ``image_3`` (right), each with its own P_i; without image_3 (a download of
image_2 only) frames carry image_2 alone. Stage 1 averages the teacher's features over every
camera that sees a point (paper, Eq. 2), and the right camera sees points the left one does
not (and the same points from 0.54 m to the side).
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Sequence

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

__all__ = [
    "COLOUR_CAMERAS",
    "KittiOdometryFrames",
    "KittiObjectFrames",
    "read_calib_file",
    "split_projection",
    "to_homogeneous",
]

#: The LidarCameraFrame.sensor of every KITTI frame.
KITTI_SENSOR = "kitti/velodyne"

_CAMERA_FOLDER = re.compile(r"image_([0-3])")
#: The cameras a frame attaches by default: the first is required, the others where present.
COLOUR_CAMERAS = ("image_2", "image_3")


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """KITTI calibration text (``KEY: v1 v2 ...`` rows) as flat float64 arrays by key."""
    path = require_file(path, "KITTI calibration file")
    rows: dict[str, np.ndarray] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        try:
            if not sep:
                raise ValueError("no 'KEY:' prefix")
            rows[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: malformed calibration row ({exc})") from exc
    return rows


def _matrix(rows: dict[str, np.ndarray], key: str, shape: tuple[int, int], path: Path
            ) -> np.ndarray:
    if key not in rows:
        raise ValueError(f"{path}: no {key!r} row (has {', '.join(rows) or 'none'})")
    values = rows[key]
    if values.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: {key} has {values.size} values, expected {shape[0]}x{shape[1]}")
    return values.reshape(shape)


def to_homogeneous(matrix: np.ndarray) -> np.ndarray:
    """A 3x3 rotation or 3x4 [R | t] as a 4x4 transform (bottom row 0 0 0 1)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape not in ((3, 3), (3, 4), (4, 4)):
        raise ValueError(f"expected a 3x3, 3x4 or 4x4 matrix, got {matrix.shape}")
    out = np.eye(4)
    out[: matrix.shape[0], : matrix.shape[1]] = matrix
    return out


def split_projection(projection: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Factor a 3x4 projection P = K [I | b] into K (3x3) and T_cam_ref = [I | b] (4x4).

    ``K @ (T_cam_ref @ q)[:3] == P @ [q; 1]`` for every point q of the reference frame, so a
    camera with intrinsics K and LiDAR-to-camera transform ``T_cam_ref @ T_ref_lidar``
    projects exactly like ``P @ T_ref_lidar``.
    """
    projection = np.asarray(projection, dtype=np.float64)
    if projection.shape != (3, 4):
        raise ValueError(f"expected a 3x4 projection matrix, got {projection.shape}")
    K = projection[:, :3].copy()
    if abs(np.linalg.det(K)) < 1e-12:
        raise ValueError("projection matrix has a singular left 3x3 block (not K [I | b])")
    T_cam_ref = np.eye(4)
    T_cam_ref[:3, 3] = np.linalg.solve(K, projection[:, 3])
    return K, T_cam_ref


def _camera_index(camera: str) -> int:
    match = _CAMERA_FOLDER.fullmatch(camera)
    if match is None:
        raise ValueError(f"camera must be one of image_0 .. image_3 (KITTI folders), "
                         f"got {camera!r}")
    return int(match.group(1))


def _stems(folder: Path, suffix: str) -> set[str]:
    return {p.name[: -len(suffix)] for p in folder.iterdir() if p.name.endswith(suffix)}


def _camera_folders(cameras: str | Sequence[str]) -> tuple[str, ...]:
    """The requested image folders, validated: at least one, each once, image_0 .. image_3."""
    folders = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    if not folders or len(set(folders)) != len(folders):
        raise ValueError(f"cameras must name at least one image folder, each once: {list(folders)}")
    for folder in folders:
        _camera_index(folder)
    return folders


def _optional_images(folder: Path, cameras: Sequence[str]) -> dict[str, set[str]]:
    """Frame stems with a .png in each camera folder that exists (absent folders: no entry)."""
    return {camera: _stems(folder / camera, ".png") for camera in cameras if (folder / camera).is_dir()}


@register_dataset("kitti_odometry")
class KittiOdometryFrames(FrameDataset):
    """KITTI odometry frames: ``root/sequences/<seq>/{velodyne/NNNNNN.bin, <camera>/NNNNNN.png,
    calib.txt}``, or ``root`` itself a sequence folder (one that holds calib.txt).

    calib.txt rows ``P0:`` .. ``P3:`` (3x4, rectified) and ``Tr:`` (3x4, Velodyne -> rectified
    cam0): pixels are ``uv ~ P_i @ [Tr; 0 0 0 1] @ p`` for camera folder ``image_i``.
    Only frames with both the .bin and the image are listed; frame names are ``<seq>/NNNNNN``.

    Args:
        root: the odometry ``dataset`` folder (holding ``sequences/``) or one sequence folder.
        sequences: sequence names under ``root/sequences``; None: every folder there.
        cameras: image folders to attach, in this order: the first is required (frames
            without its image are not listed), the others are attached to the frames that have
            their image. Default ``("image_2", "image_3")``: both colour cameras, image_3 where
            present. ``image_0`` and ``image_1`` are grayscale and are returned as RGB with
            equal channels.
        budget, seed: the point budget and the seed of its per-item generator.
    """

    def __init__(self, root: str | Path, sequences: str | Sequence[str] | None = None,
                 cameras: str | Sequence[str] = COLOUR_CAMERAS, budget: PointBudget | None = None,
                 seed: int = 0) -> None:
        super().__init__(budget, seed)
        root = require_dir(Path(root), "KITTI odometry folder")
        self.root = root
        self.camera_folders = _camera_folders(cameras)
        primary, optional = self.camera_folders[0], self.camera_folders[1:]
        if (root / "calib.txt").is_file():
            if sequences is not None:
                raise ValueError(f"{root} is a single sequence folder (has calib.txt): "
                                 f"sequences={sequences!r} cannot select from it")
            folders = {root.name: root}
        else:
            base = require_dir(root / "sequences", "KITTI odometry sequences folder")
            if sequences is None:
                names = sorted(p.name for p in base.iterdir() if p.is_dir())
            else:
                names = [sequences] if isinstance(sequences, str) else list(sequences)
            if not names:
                raise FileNotFoundError(f"{base}: no sequence folder")
            folders = {name: base / name for name in names}

        # One calibration per sequence and camera: every frame of a sequence shares it.
        self._calib: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._items: list[tuple[str, Path, tuple[str, ...]]] = []
        for seq, folder in folders.items():
            require_dir(folder, "KITTI odometry sequence folder")
            velodyne = require_dir(folder / "velodyne", "KITTI velodyne folder")
            images = require_dir(folder / primary, f"KITTI {primary} folder")
            present = {primary: _stems(images, ".png"), **_optional_images(folder, optional)}
            calib_path = folder / "calib.txt"
            rows = read_calib_file(calib_path)
            T_rect0_velo = to_homogeneous(_matrix(rows, "Tr", (3, 4), calib_path))
            for camera in present:
                P = _matrix(rows, f"P{_camera_index(camera)}", (3, 4), calib_path)
                K, T_cam_rect0 = split_projection(P)
                self._calib[seq, camera] = (K, T_cam_rect0 @ T_rect0_velo)
            for stem in sorted(_stems(velodyne, ".bin") & present[primary]):
                attached = tuple(c for c in self.camera_folders if stem in present.get(c, ()))
                self._items.append((seq, velodyne / f"{stem}.bin", attached))
                self.names.append(f"{seq}/{stem}")
        if not self._items:
            raise FileNotFoundError(f"{root}: no frame has both velodyne/NNNNNN.bin and "
                                    f"{primary}/NNNNNN.png (sequences: {', '.join(folders)})")

    def cameras(self, index: int) -> list[CameraSource]:
        """The cameras of frame `index` (its sequence's calibration, no image read)."""
        seq, scan, attached = self._items[self._check_index(index)]
        folder = scan.parent.parent
        return [CameraSource(camera, folder / camera / f"{scan.stem}.png", *self._calib[seq, camera])
                for camera in attached]

    def _load(self, index: int) -> LidarCameraFrame:
        views = tuple(camera.view() for camera in self.cameras(index))
        points = read_cloud(self._items[index][1])
        return LidarCameraFrame(self.names[index], points, views, KITTI_SENSOR)


@register_dataset("kitti_object")
class KittiObjectFrames(FrameDataset):
    """KITTI object frames: ``root/<split>/{velodyne, <camera>, calib}/NNNNNN.{bin, png, txt}``
    (``root`` may also be the split folder itself).

    calib/NNNNNN.txt rows ``P2`` (3x4), ``R0_rect`` (3x3) and ``Tr_velo_to_cam`` (3x4): pixels
    are ``uv ~ P_i @ R0 @ Tr_velo_to_cam @ p`` with R0 and Tr padded to 4x4. Only frames with the
    .bin, the image and the calibration are listed; frame names are ``NNNNNN``.

    Args:
        root: the object benchmark folder (holding ``training/``, ``testing/``) or a split folder.
        split: ``training`` or ``testing`` (any folder name under root).
        cameras: image folders as for KittiOdometryFrames: the first required, the others where
            present; default ``("image_2", "image_3")`` (image_3 needs that download).
        budget, seed: the point budget and the seed of its per-item generator.
    """

    def __init__(self, root: str | Path, split: str = "training",
                 cameras: str | Sequence[str] = COLOUR_CAMERAS, budget: PointBudget | None = None,
                 seed: int = 0) -> None:
        super().__init__(budget, seed)
        root = require_dir(Path(root), "KITTI object folder")
        folder = root / split
        if not folder.is_dir() and (root / "velodyne").is_dir() and (root / "calib").is_dir():
            folder = root
        self.folder = require_dir(folder, f"KITTI object {split} folder")
        self.camera_folders = _camera_folders(cameras)
        primary = self.camera_folders[0]
        velodyne = require_dir(folder / "velodyne", "KITTI velodyne folder")
        images = require_dir(folder / primary, f"KITTI {primary} folder")
        calib = require_dir(folder / "calib", "KITTI calib folder")
        self._present = {primary: _stems(images, ".png"),
                         **_optional_images(folder, self.camera_folders[1:])}
        stems = _stems(velodyne, ".bin") & self._present[primary] & _stems(calib, ".txt")
        self.names = sorted(stems)
        if not self.names:
            raise FileNotFoundError(f"{folder}: no frame has velodyne/NNNNNN.bin, "
                                    f"{primary}/NNNNNN.png and calib/NNNNNN.txt")

    def cameras(self, index: int) -> list[CameraSource]:
        """The cameras of frame `index`, calibrated from its calib file (no image read)."""
        name = self.names[self._check_index(index)]
        path = self.folder / "calib" / f"{name}.txt"
        rows = read_calib_file(path)
        R0 = to_homogeneous(_matrix(rows, "R0_rect", (3, 3), path))
        T_cam0_velo = to_homogeneous(_matrix(rows, "Tr_velo_to_cam", (3, 4), path))
        sources = []
        for camera in self.camera_folders:
            if name not in self._present.get(camera, ()):
                continue
            K, T_cam_rect0 = split_projection(_matrix(rows, f"P{_camera_index(camera)}", (3, 4), path))
            sources.append(CameraSource(camera, self.folder / camera / f"{name}.png", K,
                                        T_cam_rect0 @ R0 @ T_cam0_velo))
        return sources

    def _load(self, index: int) -> LidarCameraFrame:
        name = self.names[index]
        views = tuple(camera.view() for camera in self.cameras(index))
        points = read_cloud(self.folder / "velodyne" / f"{name}.bin")
        return LidarCameraFrame(name, points, views, KITTI_SENSOR)
