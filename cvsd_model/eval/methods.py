"""Registration methods of the evaluation harness: this project's pipeline and its peers, each
behind one interface so that every method runs on the same pair lists, clouds and clock.

A method takes two ``LidarCameraFrame``s (cvsd_model.datasets.frames: (N, 4) float32 points in
each scan's own frame, and the cameras where a method needs them) and returns one
``MethodOutput``. Registered methods (``make_method(name, ...)``):

- ``cvsd``: CVSD-Reg, the learned PTv3 student (``backend: cvsd``, a checkpoint) through the
  project's matching, RANSAC and LGR (cvsd_model.registration.Registrator);
- ``fpfh``: FPFH descriptors through the same CVSD-Reg pose pipeline (``backend: fpfh``); this
  is NOT CVSD-Reg (no learned descriptor), and its label says so;
- ``open3d``: Open3D's own FPFH + RANSAC global registration (mutual filter, edge-length 0.9
  and distance checkers, RANSACConvergenceCriteria(100000, 0.999)) at the config's FPFH voxel
  and radii, distance threshold 1.5 voxel;
- ``kiss-matcher``: KISS-Matcher (``kiss_matcher`` package) with its default config at the
  config's FPFH voxel;
- ``kiss-matcher-fine``: KISS-Matcher, then this project's fine stage (the config's ``fine``
  keys; ICP through small_gicp), the fair peer of a recipe with a fine stage;
- ``dinov2-projection``: the paper's test-time DINOv2 projection ablation (Table "Test-time
  DINOv2 projection vs distilled descriptors"): DINOv2 features of the frame's cameras lifted
  onto its points (cvsd_model.teacher: Eq. 1-2, pixel-centre convention), superpoints by FPS
  among the points some camera sees, then the same matching, RANSAC and LGR as ``cvsd``. Needs
  cameras on both frames (not camera-free).

Scores: ``MethodOutput.confidence`` is each method's own quality score, higher = more trusted:
the pipeline's confidence in [0, 1] for cvsd / fpfh / dinov2-projection, Open3D's fitness
(inlier share) for open3d, the final inlier count for kiss-matcher. Failure detection
(cvsd_model.eval.failure) picks thresholds per method on its own score.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = [
    "MethodOutput",
    "Method",
    "METHODS",
    "register_method",
    "make_method",
    "method_names",
    "PipelineMethod",
    "CvsdMethod",
    "FpfhPipelineMethod",
    "Open3DRansacMethod",
    "KissMatcherMethod",
    "KissMatcherFineMethod",
    "Dinov2ProjectionMethod",
    "lifted_descriptors",
]


@dataclass
class MethodOutput:
    """What one registration gave.

    transform: (4, 4) float64 T_target_source, or None when the method gave no pose.
    confidence: the method's own score (higher = more trusted; NaN: none).
    valid: the method's own verdict on its pose (KISS-Matcher's ``valid``; True otherwise).
    num_inliers / num_correspondences: as the method counts them (None: not reported).
    timings: seconds per stage as the method reports them (the harness adds the wall clock).
    info: anything else worth keeping (JSON values).
    """

    transform: np.ndarray | None
    confidence: float = math.nan
    valid: bool = True
    num_inliers: int | None = None
    num_correspondences: int | None = None
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


class Method:
    """Base class: ``name`` (registry key), ``label`` (what reports print: names what ran),
    ``score_name`` (what ``confidence`` is), ``needs_cameras``; ``register(source, target)``
    and ``settings()`` (JSON: everything that changes its results, for the run fingerprint)."""

    name = ""
    label = ""
    score_name = ""
    needs_cameras = False

    def register(self, source, target) -> MethodOutput:
        raise NotImplementedError

    def settings(self) -> dict[str, Any]:
        return {}

    def fingerprint(self) -> str:
        """Hash of name and settings: a results file holds one fingerprint's rows only."""
        text = json.dumps({"name": self.name, "settings": self.settings()}, sort_keys=True,
                          default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


METHODS: dict[str, Callable[..., Method]] = {}


def register_method(name: str):
    """Class decorator: make a method constructible by `make_method(name)`."""

    def wrap(cls):
        cls.name = name
        METHODS[name] = cls
        return cls

    return wrap


def method_names() -> list[str]:
    return list(METHODS)


def make_method(name: str, *, config: str | Path | None = None,
                checkpoint: str | Path | None = None,
                overrides: dict[str, Any] | None = None, **options: Any) -> Method:
    """The method `name` built from a partial config YAML (`config`, laid over the defaults
    as everywhere), a checkpoint (cvsd) and dotted-key `overrides`; `options` go to the
    method's constructor (e.g. ``teacher=TeacherConfig(...)`` for dinov2-projection)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(METHODS)}")
    from cvsd_model.config import load_config

    overrides = dict(overrides or {})
    if checkpoint is not None:
        overrides["cvsd.checkpoint"] = str(checkpoint)
    cfg = load_config(config, **overrides)
    return METHODS[name](cfg, config_path=None if config is None else str(config), **options)


def _as_points(frame) -> np.ndarray:
    return np.asarray(getattr(frame, "points", frame), dtype=np.float32)


# --------------------------------------------------------------------------------------------
# the project's pipeline
# --------------------------------------------------------------------------------------------
class PipelineMethod(Method):
    """Descriptors of a backend through Registrator's matching, RANSAC, LGR and confidence."""

    backend = ""
    score_name = "confidence"

    def __init__(self, config, config_path: str | None = None):
        from cvsd_model.config import to_dict
        from cvsd_model.registration import Registrator

        if self.backend:
            config = config.replace(backend=self.backend)
        self.config = config
        self.config_path = config_path
        self.registrator = Registrator(config)
        self._settings = to_dict(config)

    def settings(self) -> dict[str, Any]:
        return {"config": self._settings}

    def describe(self, frame, role: str = "map"):
        """Descriptors of one frame for `role` (Registrator.describe; override for other
        descriptor sources)."""
        return self.registrator.describe(_as_points(frame), role=role)

    def register(self, source, target) -> MethodOutput:
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        src = self.describe(source, "source")
        timings["describe_source"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        tgt = self.describe(target, "target")
        timings["describe_target"] = time.perf_counter() - t0
        result = self.registrator.register(src, tgt)
        for key, value in result.timings.items():
            if key not in ("describe_source", "describe_target", "total"):
                timings[key] = value
        info: dict[str, Any] = dict(result.diagnostics)
        info.update({f"fine_{k}": v for k, v in result.fine.items()})
        if result.coarse_transform is not None:  # the pose before the fine stage
            info["coarse_transform"] = np.round(result.coarse_transform, 6).tolist()
        return MethodOutput(result.transform, float(result.confidence), True,
                            int(result.num_inliers), int(result.num_correspondences), timings,
                            info)


@register_method("cvsd")
class CvsdMethod(PipelineMethod):
    backend = "cvsd"

    def __init__(self, config, config_path: str | None = None):
        super().__init__(config, config_path)
        ckpt = Path(self.config.cvsd.checkpoint)
        self.label = f"CVSD-Reg (checkpoint {ckpt.name})"
        info = getattr(self.registrator.backend, "checkpoint", None)
        self._settings["checkpoint_sha"] = _file_digest(getattr(info, "path", ckpt))


def _file_digest(path) -> str:
    """Short content hash of a checkpoint file or directory (its safetensors files)."""
    path = Path(path)
    files = sorted(path.rglob("*.safetensors")) if path.is_dir() else [path]
    digest = hashlib.sha256()
    for file in files:
        if file.is_file():
            digest.update(file.name.encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()[:16]


@register_method("fpfh")
class FpfhPipelineMethod(PipelineMethod):
    backend = "fpfh"
    label = "FPFH descriptors + CVSD-Reg pose pipeline (not CVSD-Reg)"


# --------------------------------------------------------------------------------------------
# peers
# --------------------------------------------------------------------------------------------
@register_method("open3d")
class Open3DRansacMethod(Method):
    label = "Open3D FPFH + RANSAC"
    score_name = "fitness"

    def __init__(self, config, config_path: str | None = None, seed: int = 0):
        import open3d as o3d

        self.o3d = o3d
        fp = config.fpfh
        self.voxel = float(fp.voxel_size)
        self.normal = (float(fp.normal_radius), int(fp.normal_max_nn))
        self.feature = (float(fp.feature_radius), int(fp.feature_max_nn))
        self.distance = 1.5 * self.voxel  # Open3D's global-registration recipe
        self.seed = int(seed)

    def settings(self) -> dict[str, Any]:
        return {"voxel": self.voxel, "normal": self.normal, "feature": self.feature,
                "distance": self.distance, "seed": self.seed,
                "open3d": self.o3d.__version__}

    def _prepare(self, points):
        o3d = self.o3d
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            np.ascontiguousarray(points[:, :3], dtype=np.float64)))
        down = pcd.voxel_down_sample(self.voxel)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(*self.normal))
        feature = o3d.pipelines.registration.compute_fpfh_feature(
            down, o3d.geometry.KDTreeSearchParamHybrid(*self.feature))
        return down, feature

    def register(self, source, target) -> MethodOutput:
        reg = self.o3d.pipelines.registration
        self.o3d.utility.random.seed(self.seed)
        t0 = time.perf_counter()
        src, src_f = self._prepare(_as_points(source))
        tgt, tgt_f = self._prepare(_as_points(target))
        t1 = time.perf_counter()
        result = reg.registration_ransac_based_on_feature_matching(
            src, tgt, src_f, tgt_f, True, self.distance,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             reg.CorrespondenceCheckerBasedOnDistance(self.distance)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
        t2 = time.perf_counter()
        inliers = len(result.correspondence_set)
        return MethodOutput(np.asarray(result.transformation, dtype=np.float64),
                            float(result.fitness), inliers > 0, inliers, None,
                            {"features": t1 - t0, "ransac": t2 - t1},
                            {"inlier_rmse": float(result.inlier_rmse)})


@register_method("kiss-matcher")
class KissMatcherMethod(Method):
    score_name = "final inliers"

    def __init__(self, config, config_path: str | None = None):
        import kiss_matcher

        self.km = kiss_matcher
        self.voxel = float(config.fpfh.voxel_size)
        version = getattr(kiss_matcher, "__version__", "?")
        self.label = f"KISS-Matcher {version}"

    def settings(self) -> dict[str, Any]:
        return {"voxel": self.voxel, "kiss_matcher": getattr(self.km, "__version__", "?")}

    def register(self, source, target) -> MethodOutput:
        matcher = self.km.KISSMatcher(self.km.KISSMatcherConfig(self.voxel))
        solution = matcher.estimate(
            np.ascontiguousarray(_as_points(source)[:, :3], dtype=np.float32),
            np.ascontiguousarray(_as_points(target)[:, :3], dtype=np.float32))
        T = np.eye(4)
        T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
        T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).ravel()
        inliers = int(matcher.get_num_final_inliers())
        return MethodOutput(T, float(inliers), bool(solution.valid), inliers, None,
                            {"extraction": float(matcher.get_extraction_time()),
                             "matching": float(matcher.get_matching_time())},
                            {"rotation_inliers": int(matcher.get_num_rotation_inliers())})


@register_method("kiss-matcher-fine")
class KissMatcherFineMethod(KissMatcherMethod):
    """KISS-Matcher followed by this project's fine stage (cvsd_model.fine, the config's
    ``fine`` keys, whether or not ``fine.enabled``): both clouds thinned to Open3D voxel means
    at ``fpfh.voxel_size`` (the dense points the pipeline's own fine stage aligns), then ICP
    from KISS-Matcher's pose. Refinement is not part of KISS-Matcher; this is the fair peer of
    a recipe with a fine stage. KISS-Matcher itself runs at `kiss_voxel` (default: the
    config's voxel). Score: KISS-Matcher's final inliers, as for kiss-matcher."""

    def __init__(self, config, config_path: str | None = None, kiss_voxel: float | None = None):
        super().__init__(config, config_path)
        self.fine_config = config.fine
        self.fine_voxel = float(config.fpfh.voxel_size)
        if kiss_voxel is not None:
            self.voxel = float(kiss_voxel)
        self.label = f"KISS-Matcher {getattr(self.km, '__version__', '?')} + fine stage ({self.fine_config.method})"

    def settings(self) -> dict[str, Any]:
        from dataclasses import asdict

        return {**super().settings(), "fine": asdict(self.fine_config), "fine_voxel": self.fine_voxel}

    def _voxels(self, points) -> np.ndarray:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            np.ascontiguousarray(_as_points(points)[:, :3], dtype=np.float64)))
        return np.asarray(pcd.voxel_down_sample(self.fine_voxel).points)

    def register(self, source, target) -> MethodOutput:
        from cvsd_model.fine import FineTarget, fine_align

        out = super().register(source, target)
        out.info["coarse_transform"] = np.round(out.transform, 6).tolist()  # KISS-Matcher's own pose
        t0 = time.perf_counter()
        fine = fine_align(self._voxels(source), FineTarget(self._voxels(target), self.fine_config),
                          out.transform, self.fine_config)
        out.timings["fine"] = time.perf_counter() - t0
        out.transform = fine.transform
        out.info.update({"fine_fitness": fine.fitness, "fine_start_fitness": fine.start_fitness,
                         "fine_accepted": float(fine.accepted), "fine_rmse": fine.rmse})
        return out


# --------------------------------------------------------------------------------------------
# the test-time DINOv2 projection ablation
# --------------------------------------------------------------------------------------------
def lifted_descriptors(frame, teacher, num_superpoints: int, dense_voxel: float,
                       z_min: float | None = None, z_max: float | None = None):
    """Descriptors of a LidarCameraFrame from its cameras: the teacher's feature maps lifted
    onto the points (mean over the views that see a point), L2-normalised; superpoints by FPS
    among the seen points; extras ``dense_points`` / ``dense_features``: the seen points
    thinned to one per `dense_voxel` cell (the first point of each cell, its own feature), for
    LGR's patch refinement. Points no camera sees have no feature and are not used."""
    import torch

    from cvsd_model.descriptors.base import Descriptors
    from cvsd_model.sampling import farthest_point_sampling
    from cvsd_model.teacher.lifting import Z_MAX, Z_MIN, ViewFeatures, lift_features

    cameras = tuple(getattr(frame, "cameras", ()) or ())
    if not cameras:
        raise ValueError(f"frame {getattr(frame, 'name', '?')}: the DINOv2 projection needs "
                         "camera images (this method is not camera-free)")
    maps = teacher([camera.image for camera in cameras])
    views = [ViewFeatures(maps[k], camera.intrinsics, camera.T_cam_lidar, camera.image_size)
             for k, camera in enumerate(cameras)]
    points = torch.from_numpy(np.ascontiguousarray(frame.points[:, :3], dtype=np.float32))
    lifted = lift_features(points, views, Z_MIN if z_min is None else z_min,
                           Z_MAX if z_max is None else z_max)
    if lifted.index.numel() < 3:
        raise ValueError(f"frame {getattr(frame, 'name', '?')}: fewer than 3 points seen by "
                         "a camera")
    seen = points[lifted.index]
    features = torch.nn.functional.normalize(lifted.features.float(), dim=1)
    cells = torch.floor(seen / dense_voxel).to(torch.int64)
    _, inverse = torch.unique(cells, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), seen.shape[0], dtype=torch.int64)
    first.scatter_reduce_(0, inverse, torch.arange(seen.shape[0]), reduce="amin")
    dense_points, dense_features = seen[first], features[first]
    index = farthest_point_sampling(dense_points, min(num_superpoints, dense_points.shape[0]))
    return Descriptors(dense_points[index], dense_features[index], int(points.shape[0]),
                       {"dense_points": dense_points, "dense_features": dense_features})


@register_method("dinov2-projection")
class Dinov2ProjectionMethod(PipelineMethod):
    """Lifted DINOv2 camera features instead of the student, same pose pipeline."""

    backend = "fpfh"  # only for Registrator's correspondence weights: ones (no confidence head)
    needs_cameras = True

    def __init__(self, config, config_path: str | None = None, teacher=None,
                 dense_voxel: float | None = None):
        from cvsd_model.teacher.dinov2 import DinoV2Teacher, TeacherConfig

        super().__init__(config, config_path)
        teacher_config = teacher if isinstance(teacher, TeacherConfig) else TeacherConfig()
        self.teacher = teacher if teacher is not None and not isinstance(
            teacher, TeacherConfig) else DinoV2Teacher(teacher_config)
        self.dense_voxel = float(dense_voxel if dense_voxel is not None
                                 else self.config.fpfh.voxel_size)
        self.label = f"DINOv2 projection (test-time, cameras; {self.teacher.label})"

    def settings(self) -> dict[str, Any]:
        return {"config": self._settings, "teacher": self.teacher.fingerprint,
                "dense_voxel": self.dense_voxel}

    def describe(self, frame, role: str = "map"):
        return lifted_descriptors(frame, self.teacher, self.config.matching.num_superpoints,
                                  self.dense_voxel)
