"""The registration pipeline, top-down:

    points --describe--> Descriptors --match--> top-K (s = ReLU(C) * w)
           --ransac_3pt--> T0 --local_geometric_refinement--> T, confidence

With verification.num_starts > 1 (not the paper's recipe) the best distinct RANSAC hypotheses
are each refined and the refined pose with the largest `overlap_fraction` is kept.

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
from cvsd_model.estimation import local_geometric_refinement, overlap_fraction, ransac_3pt
from cvsd_model.matching import Correspondences, expand_to_patches, match_descriptors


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

    def as_dict(self) -> dict[str, Any]:
        return {
            "transform": self.transform.tolist(),
            "confidence": self.confidence,
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "timings": self.timings,
            "diagnostics": self.diagnostics,
        }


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

    def describe(self, points) -> Descriptors:
        """Superpoint descriptors of one cloud; compute a map's once and reuse them."""
        pts = prepare_points(points, self.config.min_points, self.device)
        with torch.inference_mode():
            return self.backend.describe(pts)

    def register(self, source, target) -> RegistrationResult:
        """T_target_source aligning `source` to `target` (clouds or Descriptors), no initial guess."""
        cfg = self.config
        timings: dict[str, float] = {}
        start = time.perf_counter()
        src = self._described(source, "describe_source", timings)
        tgt = self._described(target, "describe_target", timings)

        with torch.inference_mode():
            t0 = time.perf_counter()
            corr = self.match(src, tgt)
            src_xyz = src.points[corr.source_index].to(torch.float64)
            tgt_xyz = tgt.points[corr.target_index].to(torch.float64)
            scores = corr.score.to(torch.float64)
            timings["match"] = time.perf_counter() - t0

            if len(corr) < 3:
                raise ValueError(f"only {len(corr)} correspondences: the clouds share no matchable structure")
            t0 = time.perf_counter()
            verify = cfg.verification
            initial = ransac_3pt(
                src_xyz, tgt_xyz, scores=scores, num_hypotheses=cfg.ransac.num_hypotheses,
                inlier_threshold=cfg.ransac.inlier_threshold, seed=cfg.seed, chunk_size=cfg.ransac.chunk_size,
                num_best=verify.num_starts, distinct_translation=verify.distinct_translation,
                distinct_rotation_deg=verify.distinct_rotation_deg,
            )
            timings["ransac"] = time.perf_counter() - t0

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
                overlap = overlap_fraction(*clouds, torch.stack([T for T, _ in refined]), verify.overlap_cell)
                T, mask = refined[int(torch.argmax(overlap))]
                timings["verify"] = time.perf_counter() - t0
            else:
                T, mask = refined[0]

        num_inliers = int(mask.sum())
        timings["total"] = time.perf_counter() - start
        return RegistrationResult(
            transform=T.cpu().numpy().astype(np.float64),
            confidence=confidence_from_inliers(num_inliers, cfg.confidence.inlier_midpoint, cfg.confidence.inlier_scale),
            num_correspondences=len(corr),
            num_inliers=num_inliers,
            timings=timings,
            diagnostics=dict(self.diagnostics),
            inlier_source_points=src_xyz[mask].cpu().numpy(),
            inlier_target_points=tgt_xyz[mask].cpu().numpy(),
        )

    def match(self, src: Descriptors, tgt: Descriptors) -> Correspondences:
        """The top-K superpoint correspondences by s = ReLU(C) * w that RANSAC receives."""
        cfg = self.config.matching
        with torch.inference_mode():
            return match_descriptors(src, tgt, cfg.top_k, cfg.mutual, self.backend.correspondence_weights)

    def _described(self, cloud, label: str, timings: dict[str, float]) -> Descriptors:
        if isinstance(cloud, Descriptors):
            timings[label] = 0.0
            return cloud.to(self.device)
        t0 = time.perf_counter()
        desc = self.describe(cloud)
        timings[label] = time.perf_counter() - t0
        return desc


def register(source, target, config: RegistrationConfig | None = None, **overrides: Any) -> RegistrationResult:
    """One-off registration: ``register(src_points, tgt_points, **{"ransac.num_hypotheses": 5000})``."""
    return Registrator(config, **overrides).register(source, target)
