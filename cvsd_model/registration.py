"""The registration pipeline, top-down:

    points --describe--> Descriptors --match--> top-K (s = ReLU(C) * w)
           --coarse (ransac_3pt | consistency_graph)--> T0
           --local_geometric_refinement--> T --fine (optional ICP)--> T, confidence

The paper's recipe (config/cvsd_reg.yaml) is RANSAC then LGR. Stages beyond it, each off there:
verification.num_starts > 1 refines the best distinct coarse hypotheses and keeps the refined
pose with the largest `overlap_fraction`; matching.target_points: dense matches the source
superpoints against every dense target point; coarse.estimator: consistency replaces RANSAC
by the consistency graph (cvsd_model.coarse); fine.enabled runs ICP of the source's dense
points against the target's (cvsd_model.fine), whose fitness multiplies the confidence.
config/relocalization.yaml (the product recipe) turns them on.

`Registrator` holds a configuration and a descriptor backend; `describe` a map once and pass
the Descriptors to `register` as often as needed. `register()` is the one-off form.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from cvsd_model.config import RegistrationConfig, load_config
from cvsd_model.descriptors.base import Descriptors, make_backend
from cvsd_model.coarse import consistency_graph
from cvsd_model.estimation import local_geometric_refinement, overlap_fraction, ransac_3pt
from cvsd_model.fine import FineTarget, fine_align, fitness_confidence
from cvsd_model.matching import Correspondences, expand_to_patches, match_descriptors
from cvsd_model import verify as pose_verification


@dataclass
class RegistrationResult:
    transform: np.ndarray            # (4, 4) float64 T_target_source
    confidence: float                # in [0, 1]
    num_correspondences: int         # top-K pairs that entered RANSAC
    num_inliers: int                 # pairs within delta_lgr after LGR
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    #: How the result was computed, as text: the cvsd backend's "precision" (what ran),
    #: "precision_requested" and "precision_reason" (Registrator.diagnostics); empty otherwise.
    diagnostics: dict[str, str] = field(default_factory=dict)
    inlier_source_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    inlier_target_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    #: The fine stage's outcome (fine.enabled): "fitness" (share of source points within
    #: fine.inlier_distance of the target under `transform`), "rmse" [m], "start_fitness"
    #: (under the LGR pose), "accepted" (1.0 if ICP's pose replaced LGR's); empty otherwise.
    fine: dict[str, float] = field(default_factory=dict)
    #: The pose before the fine stage (LGR's), (4, 4) T_target_source; None without a fine stage.
    coarse_transform: np.ndarray | None = None
    #: (6, 6) Hessian of the fine stage's ICP cost at `transform` (cvsd_model.fine.FineResult);
    #: None without a fine stage or when it kept LGR's pose. The inlier_* points above are LGR's.
    fine_hessian: np.ndarray | None = None
    #: With verify.enabled: the pose's verification (cvsd_model.verify); `confidence` is its P(right).
    verification: "pose_verification.Verification | None" = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "transform": self.transform.tolist(),
            "confidence": self.confidence,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "timings": self.timings,
            "diagnostics": self.diagnostics,
            "fine": self.fine,
            **({"verification": {"confidence": self.verification.confidence,
                                 "reasons": list(self.verification.reasons),
                                 **self.verification.evidence.as_dict()}} if self.verification else {}),
        }


#: What a cloud is described for (Registrator.describe).
DESCRIBE_ROLES = ("map", "source", "target")

#: Fine-stage targets a Registrator keeps prepared (cvsd_model.fine.FineTarget, by target tensor).
FINE_CACHE = 16


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def prepare_points(points, min_points: int, device: torch.device) -> torch.Tensor:
    """Any (N, 3) / (N, 4+) array or tensor -> finite (N, 4) float32 tensor on `device`."""
    if isinstance(points, torch.Tensor):
        pts = points.detach().to(torch.float32)
    else:
        pts = torch.as_tensor(np.asarray(points, dtype=np.float32))
    if pts.dim() != 2 or pts.shape[1] < 3:
        raise ValueError(f"a cloud must be N x 3 or N x 4 (x, y, z[, intensity]); got shape {tuple(pts.shape)}")
    if pts.shape[1] == 3:
        pts = torch.cat([pts, torch.zeros(pts.shape[0], 1)], dim=1)
    pts = pts[:, :4]
    pts = pts[torch.isfinite(pts).all(dim=1)]
    if pts.shape[0] < min_points:
        raise ValueError(f"a cloud needs at least {min_points} finite points, got {pts.shape[0]}")
    return pts.to(device)


def confidence_from_inliers(num_inliers: int, midpoint: float, scale: float) -> float:
    return 1.0 / (1.0 + math.exp(-(num_inliers - midpoint) / scale))


def backend_diagnostics(backend) -> dict[str, str]:
    """What a backend records about how it computes (the cvsd backend: its precision decision)."""
    decision = getattr(backend, "precision_decision", None)
    if decision is None:
        return {}
    return {"precision": decision.precision, "precision_requested": decision.requested,
            "precision_reason": decision.reason}


class Registrator:
    """Global registration with a fixed configuration and descriptor backend."""

    def __init__(self, config: RegistrationConfig | None = None, **overrides: Any):
        config = config if config is not None else load_config()
        self.config = config.replace(**overrides) if overrides else config
        self.device = resolve_device(self.config.device)
        self.backend = make_backend(self.config.backend, self.config)
        self.diagnostics = backend_diagnostics(self.backend)
        # Targets prepared for the fine stage, by tensor id (the tensor is held, so its id cannot be
        # reused): a map described once, or its submaps, are prepared once each.
        self._fine_targets: dict[int, tuple[torch.Tensor, FineTarget]] = {}

    def describe(self, points, role: str = "map") -> Descriptors:
        """Superpoint descriptors of one cloud; compute a map's once and reuse them. role "map"
        (the default) describes it for either side of `register`; "source" / "target" only for
        that side (DESCRIBE_ROLES: what this recipe's `register` reads there), which lets the
        backend skip the rest (fpfh: a source's dense histograms, a dense-matched target's FPS)."""
        if role not in DESCRIBE_ROLES:
            raise ValueError(f"describe role must be one of {DESCRIBE_ROLES}, got {role!r}")
        pts = prepare_points(points, self.config.min_points, self.device)
        with torch.inference_mode():
            return self.backend.describe(pts, **self._role_needs(role))

    def _role_needs(self, role: str) -> dict[str, bool]:
        cfg = self.config
        dense_target = cfg.matching.target_points == "dense"
        if role == "source":  # its superpoints are matched; LGR patches read its dense features
            return {"dense_features": cfg.lgr.patch_size > 0}
        if role == "target":  # matched by its superpoints, or by every dense point
            return {"superpoints": not dense_target, "dense_features": dense_target or cfg.lgr.patch_size > 0}
        return {}

    def register(self, source, target, *, rays: "pose_verification.QueryRays | None" = None,
                 verify_pose: bool = True) -> RegistrationResult:
        """T_target_source aligning `source` to `target` (clouds or Descriptors), no initial guess.
        `rays`: the raw source's `query_rays` for pose verification when `source` is Descriptors;
        verify_pose=False skips the recipe's verification (a caller that verifies against more than
        `target`, e.g. the relocalizer against the whole map)."""
        cfg = self.config
        timings: dict[str, float] = {}
        start = time.perf_counter()
        src = self._described(source, "describe_source", timings, "source")
        tgt = self._described(target, "describe_target", timings, "target")

        with torch.inference_mode():
            t0 = time.perf_counter()
            tgt = self.matching_target(tgt)
            corr = self.match(src, tgt)
            src_xyz = src.points[corr.source_index].to(torch.float64)
            tgt_xyz = tgt.points[corr.target_index].to(torch.float64)
            scores = corr.score.to(torch.float64)
            timings["match"] = time.perf_counter() - t0

            if len(corr) < 3:
                raise ValueError(f"only {len(corr)} correspondences: the clouds share no matchable structure")
            t0 = time.perf_counter()
            initial = self.coarse(src_xyz, tgt_xyz, scores)
            timings["ransac" if cfg.coarse.estimator == "ransac" else "coarse"] = time.perf_counter() - t0
            starts = cfg.verification

            t0 = time.perf_counter()
            dense = "dense_points" in src.extras and "dense_points" in tgt.extras
            if cfg.lgr.patch_size > 0 and dense:
                src_xyz, tgt_xyz, scores = expand_to_patches(
                    src.extras["dense_points"], src.extras["dense_features"],
                    tgt.extras["dense_points"], tgt.extras["dense_features"],
                    src.points[corr.source_index], tgt.points[corr.target_index], corr.score,
                    cfg.lgr.patch_size,
                )
                src_xyz, tgt_xyz, scores = src_xyz.double(), tgt_xyz.double(), scores.double()
            refined = [
                local_geometric_refinement(
                    src_xyz, tgt_xyz, scores, start,
                    iterations=cfg.lgr.iterations, inlier_threshold=cfg.lgr.inlier_threshold,
                )
                for start in initial.candidates
            ]
            timings["lgr"] = time.perf_counter() - t0
            if len(refined) > 1:
                t0 = time.perf_counter()
                clouds = (src.extras["dense_points"], tgt.extras["dense_points"]) if dense else (src.points, tgt.points)
                overlap = overlap_fraction(*clouds, torch.stack([T for T, _ in refined]), starts.overlap_cell)
                T, mask = refined[int(torch.argmax(overlap))]
                timings["overlap"] = time.perf_counter() - t0
            else:
                T, mask = refined[0]

        num_inliers = int(mask.sum())
        transform = T.cpu().numpy().astype(np.float64)
        confidence = confidence_from_inliers(num_inliers, cfg.confidence.inlier_midpoint, cfg.confidence.inlier_scale)
        fine: dict[str, float] = {}
        coarse_transform = fine_hessian = verified = None
        if cfg.fine.enabled:
            coarse_transform = transform
            t0 = time.perf_counter()
            outcome = self.fine(src, tgt, transform)
            transform, fine_hessian = outcome.transform, outcome.hessian
            confidence *= fitness_confidence(outcome.fitness, cfg.fine.fitness_midpoint, cfg.fine.fitness_scale)
            fine = {"fitness": outcome.fitness, "rmse": outcome.rmse, "start_fitness": outcome.start_fitness,
                    "accepted": float(outcome.accepted), "iterations": float(outcome.iterations)}
            timings["fine"] = time.perf_counter() - t0
            if cfg.verify.enabled and verify_pose:
                t0 = time.perf_counter()
                # The raw source's returns are the most rays; a described source has only its points.
                if rays is None and not isinstance(source, Descriptors):
                    rays = self.query_rays(source)
                verified = self.verify(src, tgt, transform, rays=rays)
                confidence = verified.confidence
                timings["verify"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - start
        return RegistrationResult(
            transform=transform,
            confidence=confidence,
            num_correspondences=len(corr),
            num_inliers=num_inliers,
            timings=timings,
            diagnostics=dict(self.diagnostics),
            inlier_source_points=src_xyz[mask].cpu().numpy(),
            inlier_target_points=tgt_xyz[mask].cpu().numpy(),
            fine=fine,
            coarse_transform=coarse_transform,
            fine_hessian=fine_hessian,
            verification=verified,
        )

    def matching_target(self, tgt: Descriptors) -> Descriptors:
        """The target rows the source superpoints are matched against: its superpoints, or with
        matching.target_points: dense (and a backend that keeps dense points) every dense point.
        Correspondence target indices (Registrator.match) index this Descriptors' points.
        A backend whose correspondence weights read per-superpoint extras (the cvsd confidence
        head reads `projected`) keeps its superpoints: those extras have no dense rows."""
        if self.config.matching.target_points != "dense" or "dense_features" not in tgt.extras \
                or "projected" in tgt.extras:
            return tgt
        return Descriptors(tgt.extras["dense_points"], tgt.extras["dense_features"], tgt.num_input_points,
                           dict(tgt.extras))

    def coarse(self, src_xyz: torch.Tensor, tgt_xyz: torch.Tensor, scores: torch.Tensor):
        """The coarse stage on matched coordinates: the paper's 3-point RANSAC or the consistency
        graph (coarse.estimator); both return a RansacResult whose `candidates` LGR refines."""
        cfg, verify = self.config, self.config.verification
        common = dict(scores=scores, inlier_threshold=cfg.ransac.inlier_threshold, num_best=verify.num_starts,
                      distinct_translation=verify.distinct_translation,
                      distinct_rotation_deg=verify.distinct_rotation_deg)
        if cfg.coarse.estimator == "consistency":
            return consistency_graph(src_xyz, tgt_xyz, compatibility_threshold=cfg.coarse.compatibility_threshold,
                                     num_seeds=cfg.coarse.num_seeds, neighbours=cfg.coarse.neighbours, **common)
        return ransac_3pt(src_xyz, tgt_xyz, num_hypotheses=cfg.ransac.num_hypotheses, seed=cfg.seed,
                          chunk_size=cfg.ransac.chunk_size, **common)

    def fine_source(self, points) -> torch.Tensor | None:
        """(P, 3) the points of a cloud that `fine` aligns, without describing it (for a start
        pose from elsewhere: odometry, a place search): the backend's `fine_points`; None where
        only describing makes them (then pass the Descriptors to `fine`)."""
        pts = prepare_points(points, self.config.min_points, self.device)
        with torch.inference_mode():
            return self.backend.fine_points(pts)

    def fine_target(self, tgt: Descriptors) -> FineTarget:
        """The prepared fine-stage target of `tgt`'s dense points (its superpoints without them),
        kept for later calls with the same tensor (a map or submap described once; the
        FINE_CACHE most recent targets)."""
        target = tgt.extras.get("dense_points", tgt.points)
        entry = self._fine_targets.pop(id(target), None)
        if entry is None or entry[0] is not target:
            entry = (target, FineTarget(target.detach().cpu().double().numpy(), self.config.fine))
        self._fine_targets[id(target)] = entry  # most recent last
        while len(self._fine_targets) > FINE_CACHE:
            self._fine_targets.pop(next(iter(self._fine_targets)))
        return entry[1]

    def fine(self, src: Descriptors | torch.Tensor, tgt: Descriptors, transform: np.ndarray):
        """The fine stage (cvsd_model.fine.fine_align): ICP of the source's dense points (its
        superpoints without them; or `fine_source` points) against the target's, from
        `transform`."""
        source = src.extras.get("dense_points", src.points) if isinstance(src, Descriptors) else src
        return fine_align(source.detach().cpu().double().numpy(), self.fine_target(tgt), transform,
                          self.config.fine)

    def query_rays(self, points) -> "pose_verification.QueryRays":
        """The returns of a raw query cloud as rays for `verify` (build once per query)."""
        pts = prepare_points(points, 1, torch.device("cpu"))
        return pose_verification.QueryRays(pts[:, :3].numpy(), self.config.verify.max_rays, self.config.seed)

    def fine_map_target(self, points) -> FineTarget:
        """A whole map as one fine-stage (and verification) target: its voxel means at
        fpfh.voxel_size (the fine stage's point spacing of the product recipe), prepared once."""
        pts = prepare_points(points, 1, torch.device("cpu"))
        from cvsd_model.sampling import voxel_downsample

        if self.config.fpfh.implementation == "open3d":
            from cvsd_model.descriptors.fpfh import open3d_voxel_means

            voxels = open3d_voxel_means(pts[:, :3].numpy(), self.config.fpfh.voxel_size)
        else:
            voxels = voxel_downsample(pts[:, :3].double(), self.config.fpfh.voxel_size)[0].numpy()
        return FineTarget(voxels, self.config.fine)

    def verify(self, src: Descriptors | torch.Tensor | np.ndarray, tgt: "Descriptors | FineTarget",
               transform: np.ndarray, *,
               rays: "pose_verification.QueryRays | None" = None, max_points: int | None = None,
               max_map_points: int | None = None) -> "pose_verification.Verification":
        """Verify T_target_source `transform` (cvsd_model.verify): the evidence from the source's
        fine points (its dense points, or `fine_source` points) against the fine-stage target of
        `tgt`, and the recipe's calibrated confidence. `rays`: `query_rays` of the raw source."""
        cfg = self.config.verify
        source = src.extras.get("dense_points", src.points) if isinstance(src, Descriptors) else src
        source = source.detach().cpu().double().numpy() if isinstance(source, torch.Tensor) else np.asarray(source)
        target = tgt if isinstance(tgt, FineTarget) else self.fine_target(tgt)
        evidence = pose_verification.verify_pose(source, target, transform, cfg, rays=rays, max_points=max_points,
                                                 max_map_points=max_map_points, seed=self.config.seed)
        return pose_verification.Verification(pose_verification.confidence(evidence, cfg), evidence,
                                         pose_verification.reasons(evidence, cfg))

    def match(self, src: Descriptors, tgt: Descriptors) -> Correspondences:
        """The top-K superpoint correspondences by s = ReLU(C) * w that RANSAC receives."""
        cfg = self.config.matching
        with torch.inference_mode():
            return match_descriptors(src, tgt, cfg.top_k, cfg.mutual, self.backend.correspondence_weights)

    def _described(self, cloud, label: str, timings: dict[str, float], role: str) -> Descriptors:
        if isinstance(cloud, Descriptors):
            timings[label] = 0.0
            return cloud.to(self.device)
        t0 = time.perf_counter()
        desc = self.describe(cloud, role=role)
        timings[label] = time.perf_counter() - t0
        return desc


def register(source, target, config: RegistrationConfig | None = None, **overrides: Any) -> RegistrationResult:
    """One-off registration: ``register(src_points, tgt_points, **{"ransac.num_hypotheses": 5000})``."""
    return Registrator(config, **overrides).register(source, target)
