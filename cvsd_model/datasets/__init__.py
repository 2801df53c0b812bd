"""Frame datasets for Stage-1 cross-modal distillation: "a LiDAR frame with its cameras".

A frame dataset is a class with ``names`` (list of frame names, one per item), ``__len__`` and
``__getitem__(i) -> LidarCameraFrame`` (see cvsd_model.datasets.frames for the frames and units
every reader returns). Readers are registered by name and built with ``build_dataset``:

    dataset = build_dataset("kitti_object", root="data/kitti_object", budget=PointBudget(120_000))

Built-in readers: ``kitti_odometry`` (KittiOdometryFrames), ``kitti_object`` (KittiObjectFrames),
``calib_pkl`` (CalibPklFrames: ``calib_from_pkl.json`` folders from mmdet3d info dumps) and
``nuscenes`` (NuScenesFrames: the official v1.0 JSON tables, no devkit needed).

Shared conventions of the readers: images are read with PIL as (H, W, 3) uint8 RGB, clouds with
``cvsd_model.io.read_points`` ((N, 4) float32, non-finite rows dropped); nothing is cached, so
one item holds one frame in memory, and an optional ``PointBudget`` is applied in
``__getitem__`` with a generator seeded by ``(seed, index)``: the same item gets the same
subsample in every epoch, worker and process. A missing file or folder raises
``FileNotFoundError`` naming the path.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from cvsd_model.datasets.frames import CameraView, LidarCameraFrame, PointBudget
from cvsd_model.io import read_points

__all__ = [
    "CameraView",
    "LidarCameraFrame",
    "PointBudget",
    "FrameDataset",
    "CameraSource",
    "register_dataset",
    "build_dataset",
    "dataset_names",
    "load_image",
    "read_cloud",
    "require_dir",
    "require_file",
    "KittiOdometryFrames",
    "KittiObjectFrames",
    "CalibPklFrames",
    "NuScenesFrames",
]


def require_file(path: Path, what: str = "file") -> Path:
    """`path` if it is a regular file, else FileNotFoundError naming it and what it should be."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such {what}")
    return path


def require_dir(path: Path, what: str = "folder") -> Path:
    """`path` if it is a directory, else FileNotFoundError naming it and what it should be."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such {what}")
    return path


def load_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image (grayscale and RGBA files are converted)."""
    # PIL is imported here so that importing the readers stays cheap for non-image users.
    from PIL import Image, UnidentifiedImageError

    path = require_file(path, "image file")
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: unreadable image ({exc})") from exc


def read_cloud(path: Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity via cvsd_model.io.read_points; a missing file raises
    FileNotFoundError (like a missing image), other read failures io.CloudReadError."""
    return read_points(require_file(path, "LiDAR file"))


@dataclass(frozen=True)
class CameraSource:
    """A camera of a frame before its image is read: what the readers keep per frame.

    intrinsics K (3x3) and T_cam_lidar (4x4, LiDAR -> camera optical frame) as in CameraView.
    """

    name: str
    image_path: Path
    intrinsics: np.ndarray
    T_cam_lidar: np.ndarray

    def view(self) -> CameraView:
        """The CameraView, with the image read from disk."""
        return CameraView(self.name, load_image(self.image_path), self.intrinsics,
                          self.T_cam_lidar, self.image_path)


class FrameDataset:
    """Base of the readers: indexing, the point budget and its per-item generator.

    Subclasses set ``names`` and implement ``cameras(index)`` (the calibrated cameras of a
    frame, no image read: cheap, for inspection and tests) and ``_load(index)`` (the frame
    with every point).
    """

    names: list[str]

    def __init__(self, budget: PointBudget | None = None, seed: int = 0) -> None:
        if budget is not None and not isinstance(budget, PointBudget):
            raise TypeError(f"budget must be a PointBudget or None, got {type(budget).__name__}")
        self.budget = budget
        self.seed = int(seed)
        self.names = []

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> LidarCameraFrame:
        index = self._check_index(index)
        frame = self._load(index)
        if self.budget is not None:
            frame = self.budget.apply(frame, self.item_rng(index))
        return frame

    def item_rng(self, index: int) -> np.random.Generator:
        """The generator of item `index`: depends only on (seed, index), never on call order."""
        return np.random.default_rng([self.seed, int(index)])

    def _check_index(self, index: int) -> int:
        size = len(self.names)
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"{type(self).__name__} indices must be integers, got "
                            f"{type(index).__name__}")
        if not -size <= index < size:
            raise IndexError(f"{type(self).__name__} index {index} out of range ({size} frames)")
        return int(index) % size

    def cameras(self, index: int) -> list[CameraSource]:
        """The calibrated cameras of frame `index`, without reading any image."""
        raise NotImplementedError

    def _load(self, index: int) -> LidarCameraFrame:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self)} frames, budget={self.budget})"


_DATASETS: dict[str, type] = {}

D = TypeVar("D", bound=type)


def register_dataset(name: str) -> Callable[[D], D]:
    """Class decorator: make a frame dataset constructible by `name` (see `build_dataset`)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"dataset name must be a non-empty string, got {name!r}")

    def wrap(cls: D) -> D:
        known = _DATASETS.get(name)
        # Re-registering the same class (module reload) is harmless; two classes under one
        # name would make build_dataset silently depend on import order.
        if known is not None and _qualified(known) != _qualified(cls):
            raise ValueError(f"dataset name {name!r} is already registered by {_qualified(known)}")
        cls.dataset_name = name
        _DATASETS[name] = cls
        return cls

    return wrap


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def dataset_names() -> list[str]:
    """Registered dataset names, sorted."""
    return sorted(_DATASETS)


def build_dataset(name: str, **kwargs) -> FrameDataset:
    """Construct the dataset registered as `name` with the reader's keyword arguments."""
    cls = _DATASETS.get(name)
    if cls is None:
        raise ValueError(f"unknown frame dataset {name!r}; known: {', '.join(dataset_names())}")
    return cls(**kwargs)


# The built-in readers register themselves on import. They import the helpers above from this
# (then partially initialised) package, so these imports must stay below the definitions.
from cvsd_model.datasets.kitti import KittiObjectFrames, KittiOdometryFrames  # noqa: E402
from cvsd_model.datasets.nuscenes import NuScenesFrames  # noqa: E402
from cvsd_model.datasets.pkl_calib import CalibPklFrames  # noqa: E402
