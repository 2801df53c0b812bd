"""Learned backend: the camera-free distilled PTv3 student of CVSD-Reg.

describe(points):
  1. the network voxelises the cloud (0.1 m), normalises intensity, encodes it with PTv3 and
     projects every voxel to a 128-d L2-normalised descriptor (each input point takes its
     voxel's descriptor);
  2. M_inf = config.matching.num_superpoints superpoints are picked by farthest point sampling
     among the voxel centroids (the mean of each voxel's points). All points of a voxel share
     one descriptor, so sampling voxels rather than raw points picks the same descriptors up
     to sub-voxel shifts at half the cost (a 120k-point KITTI scan has ~60k voxels);
  3. extras["projected"] = W_c g for each superpoint, what the confidence head consumes, and
     extras["dense_points"/"dense_features"] = all voxel centroids and descriptors, for the
     patch-wise dense refinement of LGR.
correspondence_weights: w_k = c_eta([W_c g_q || W_c g_t]); the shared pipeline then scores
s_k = ReLU(C_k) * w_k and runs the same RANSAC + LGR recipe as every backend.

Configuration (config.cvsd): checkpoint (required), voxel_size (must equal the checkpoint's),
intensity_rule ("checkpoint" keeps the rule the network was trained with; "auto", "scale",
"zero" override it, see cvsd_model.backbone.voxelization), intensity_scale (for "scale") and
precision (see PRECISIONS; backend.precision_decision says what runs and why). The network
runs on config.device.
"""
from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

from cvsd_model.checkpoint import load_checkpoint
from cvsd_model.config import PRECISION_CHOICES
from cvsd_model.descriptors.base import DescriptorBackend, Descriptors, register_backend
from cvsd_model.precision import PrecisionDecision, fast_bfloat16, resolve_precision  # noqa: F401 (re-exported)

#: float32: exact reference arithmetic. bfloat16: torch.autocast (matmuls, convolutions and
#: attention in bfloat16, norms and reductions in float32); faster on CPUs with AMX-BF16 or
#: AVX512-BF16 and on recent GPUs, slower where bfloat16 is emulated (docs/benchmarks_history.md,
#: Backbone). auto: bfloat16 where the hardware runs it natively, else float32; the decision
#: and its reason: cvsd_model.precision.resolve_precision, kept as backend.precision_decision.
PRECISIONS = PRECISION_CHOICES

NO_CHECKPOINT_HELP = (
    "the cvsd backend needs a checkpoint: set cvsd.checkpoint (or `cvsd-register --checkpoint DIR`) "
    "to a checkpoint directory or .safetensors file. `cvsd-model init DIR` writes an UNTRAINED "
    "(random-weight) checkpoint for testing the pipeline; trained checkpoints come from Stage-1/2 "
    "training."
)


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _farthest_point_sampling(points: torch.Tensor, num_samples: int) -> torch.Tensor:
    from cvsd_model.sampling import farthest_point_sampling

    return farthest_point_sampling(points, num_samples)


@register_backend("cvsd")
class CvsdBackend(DescriptorBackend):
    # The checkpoint enters a map cache key by its contents (cvsd_ros.map_cache), not its path.
    describe_keys = ("backend", "device", "min_points", "cvsd.", "matching.num_superpoints")

    def __init__(self, config):
        cvsd = config.cvsd
        if not cvsd.checkpoint:
            raise ValueError(NO_CHECKPOINT_HELP)
        self.device = _resolve_device(config.device)
        self.num_superpoints = int(config.matching.num_superpoints)
        self.network, self.checkpoint = load_checkpoint(cvsd.checkpoint, device=self.device)
        backbone = self.network.backbone
        trained_voxel = backbone.config.voxel_size
        if not math.isclose(cvsd.voxel_size, trained_voxel, rel_tol=1e-9):
            raise ValueError(
                f"cvsd.voxel_size is {cvsd.voxel_size} m but the checkpoint {self.checkpoint.path} was built "
                f"for {trained_voxel} m voxels; set cvsd.voxel_size to {trained_voxel}"
            )
        self.precision_decision: PrecisionDecision = resolve_precision(cvsd.precision, self.device)
        self.precision = self.precision_decision.precision  # "float32" | "bfloat16": what encode runs
        rule = cvsd.intensity_rule  # one of config.INTENSITY_RULE_CHOICES (RegistrationConfig.validate)
        if rule != "checkpoint":
            # The input rule changes no weight: swap it on the loaded network's config.
            backbone.config = dataclasses.replace(backbone.config, intensity_rule=rule,
                                                  intensity_scale=cvsd.intensity_scale)

    @property
    def trained(self) -> bool:
        return self.checkpoint.trained

    def encode(self, points: torch.Tensor):
        """The network's NetworkOutput for one (N, 4) cloud, descriptors as float32 unit vectors."""
        pts = points[:, :4].to(self.device, torch.float32)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bfloat16"):
            out = self.network(pts)
        # Under bfloat16 the descriptors come out in bfloat16: back to float32 and renormalised,
        # so that everything downstream (matching, RANSAC, LGR) is float32 as with every backend.
        out.descriptors = F.normalize(out.descriptors.float(), dim=1)
        return out

    def describe(self, points: torch.Tensor, *, superpoints: bool = True, dense_features: bool = True) -> Descriptors:
        # The network yields every voxel's descriptor at once, and the confidence head reads the
        # superpoints' projections: both are always returned (the flags only permit skipping).
        with torch.inference_mode():
            out = self.encode(points)
            return superpoint_descriptors(self.network, out.descriptors, out.voxels.centroid,
                                          self.num_superpoints, int(points.shape[0]))

    def correspondence_weights(self, source: Descriptors, target: Descriptors, src_idx: torch.Tensor,
                               tgt_idx: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            weights = confidence_weights(self.network.confidence_head, source.to(self.device),
                                         target.to(self.device), src_idx.to(self.device), tgt_idx.to(self.device))
            return weights.to(source.features.device)


def superpoint_descriptors(network, descriptors: torch.Tensor, centroids: torch.Tensor, num_superpoints: int,
                           num_input_points: int) -> Descriptors:
    """One cloud's Descriptors from its voxel descriptors (V, d) and centroids (V, 3): FPS picks
    the superpoints among the centroids, and W_c g is precomputed for the confidence head.

    The cvsd backend (under inference_mode) and Stage-2 training (with gradients through the
    features and W_c) both build their superpoints here.
    """
    count = min(int(num_superpoints), int(centroids.shape[0]))
    index = _farthest_point_sampling(centroids.detach(), count)
    features = descriptors.index_select(0, index)
    projected = network.confidence_head.project(features)
    return Descriptors(
        points=centroids.index_select(0, index),
        features=features,
        num_input_points=int(num_input_points),
        extras={"projected": projected, "dense_points": centroids, "dense_features": descriptors},
    )


def confidence_weights(head, source: Descriptors, target: Descriptors, src_idx: torch.Tensor,
                       tgt_idx: torch.Tensor) -> torch.Tensor:
    """w_k = c_eta([W_c g_q || W_c g_t]) for candidate pairs (src_idx[k], tgt_idx[k])."""
    if "projected" not in source.extras or "projected" not in target.extras:
        raise ValueError("confidence weights need Descriptors made by the cvsd backend "
                         "(extras['projected'] is missing)")
    return head(source.extras["projected"].index_select(0, src_idx),
                target.extras["projected"].index_select(0, tgt_idx))
