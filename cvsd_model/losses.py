"""Training objectives, each a small function returning a scalar tensor.

Stage 1 (paper, "Stage-1: Cross-Modal Distillation Pretraining", Eq. 3-8, Appendix A):

    L_distill = mean_{i in I} (1 - <phi~_i, z~_i>) + lambda_mse * MSE(Phi_I, Z_I)      (Eq. 4)
    L_sph     = mean_{i in I} [theta_i + max(0, theta_i - m)^2],  theta_i = arccos <phi~_i, z~_i>
    L_InfoNCE = 1/2 [CE(Phi~A Phi~B^T / tau, y) + CE(Phi~B Phi~A^T / tau, y)]   over M_rv anchors
    L_eq      = mean_{i = 1..N} (1 - <phi~A_i, phi~B_i>)
    L_stage1  = w_d L_distill + w_s L_sph + w_n L_InfoNCE + w_e L_eq

with z_i = W_proj f_i the projected teacher feature and ~ the L2 normalisation. Paper values:
lambda_mse 0.1, m 0.2 rad, tau 0.07, M_rv 2048, weights 1.0 / 0.3 / 0.5 / 0.3.

Where the paper is silent:
- MSE is torch's mean over all |I| x d elements, between the student's descriptors before
  L2 normalisation (Phi, the descriptor head's linear output) and Z: the paper writes Phi, and
  writes normalisation explicitly (~) wherever it applies;
- arccos has an infinite derivative at +-1, which a perfectly aligned (or opposite) pair
  reaches: `safe_arccos` keeps the value exact and caps the derivative's magnitude at
  1 / sqrt(ARCCOS_EPS), so theta's gradient stays finite and points the right way;
- InfoNCE anchors are M_rv index-aligned points in distinct voxels of both views (all such
  points when fewer): the student gives every point of a voxel the same descriptor, so two
  anchors in one voxel could not be told apart (cvsd_model.train.voxels);
- what a mean weighs equally (`average`): "voxel" (default) gives every voxel of view A the
  same weight, shared among its points (its visible points, for the cross-modal terms);
  "point" is the plain mean over points. Per voxel is the expectation of PTv3's usual input
  (Pointcept's GridSample keeps one random point per voxel in training, so its "points" are
  voxels) and stops near-range voxels, which hold most of a scan's points, from dominating.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: 1 - x^2 is floored at this in arccos' derivative: |d theta / dx| <= 1000.
ARCCOS_EPS = 1e-6


class _SafeArccos(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        x = x.clamp(-1.0, 1.0)
        ctx.save_for_backward(x)
        return torch.arccos(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return -grad / torch.sqrt((1.0 - x * x).clamp(min=ARCCOS_EPS))


def safe_arccos(x: torch.Tensor) -> torch.Tensor:
    """arccos(clamp(x, -1, 1)) with a finite derivative everywhere (see ARCCOS_EPS)."""
    return _SafeArccos.apply(x)


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise cosine similarity of (P, d) tensors -> (P,)."""
    return (F.normalize(a, dim=-1) * F.normalize(b, dim=-1)).sum(-1)


#: What a Stage-1 mean weighs equally (Stage1LossConfig.average).
AVERAGES = ("voxel", "point")


def voxel_weights(voxel: torch.Tensor) -> torch.Tensor:
    """(P,) weights summing to 1 that give every distinct id of `voxel` (P,) the same total."""
    _, inverse, counts = torch.unique(voxel, return_inverse=True, return_counts=True)
    return 1.0 / (counts.index_select(0, inverse).to(torch.float32) * counts.numel())


def _mean(values: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Plain mean (weights None) or the weighted sum with weights that sum to 1."""
    return values.mean() if weights is None else (values * weights.to(values.dtype)).sum()


def distill_loss(student: torch.Tensor, teacher: torch.Tensor, lambda_mse: float = 0.1,
                 weights: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (4): student (|I|, d) raw descriptors Phi_I, teacher (|I|, d) projected Z_I.

    weights (|I|,) summing to 1 replace the mean over rows (None: the plain mean; MSE is then
    torch's mean over all |I| x d elements, the same as the mean of the per-row means).
    """
    squared = ((student - teacher) ** 2).mean(dim=-1)
    return _mean(1.0 - cosine(student, teacher), weights) + lambda_mse * _mean(squared, weights)


def spherical_loss(student: torch.Tensor, teacher: torch.Tensor, margin: float = 0.2,
                   weights: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (6): geodesic angle plus a squared hinge beyond `margin` radians (weights as above)."""
    theta = safe_arccos(cosine(student, teacher))
    return _mean(theta + F.relu(theta - margin) ** 2, weights)


def info_nce(a: torch.Tensor, b: torch.Tensor, temperature: float = 0.07) -> torch.Tensor:
    """Eq. (7): symmetric InfoNCE of row-aligned (M, d) descriptors (row k of a matches row k of b)."""
    a = F.normalize(a, dim=-1)
    b = F.normalize(b, dim=-1)
    logits = a @ b.T / temperature
    labels = torch.arange(a.shape[0], device=a.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


def equivariance_loss(a: torch.Tensor, b: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (8): mean (1 - cos) over all N index-aligned pairs (weights (N,) as in distill_loss)."""
    return _mean(1.0 - cosine(a, b), weights)


@dataclass(frozen=True)
class Stage1LossConfig:
    """The paper's Stage-1 objective constants (Appendix A)."""

    w_distill: float = 1.0
    w_sph: float = 0.3
    w_infonce: float = 0.5
    w_eq: float = 0.3
    lambda_mse: float = 0.1
    margin: float = 0.2
    temperature: float = 0.07
    num_anchors: int = 2048
    average: str = "voxel"  # the paper is silent; see the module docstring

    def __post_init__(self) -> None:
        if min(self.w_distill, self.w_sph, self.w_infonce, self.w_eq, self.lambda_mse, self.margin) < 0:
            raise ValueError("Stage-1 loss weights, lambda_mse and margin must be >= 0")
        if self.temperature <= 0 or self.num_anchors < 2:
            raise ValueError("temperature must be > 0 and num_anchors >= 2")
        if self.average not in AVERAGES:
            raise ValueError(f"loss.average must be one of {', '.join(AVERAGES)}, got {self.average!r}")


def stage1_losses(phi_a: torch.Tensor, phi_b: torch.Tensor, z: torch.Tensor, visible: torch.Tensor,
                  anchors: torch.Tensor, config: Stage1LossConfig,
                  voxel: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Every Stage-1 term and their weighted sum ("total").

    phi_a, phi_b (N, d): raw point descriptors of views A and B (index-aligned);
    z (|I|, d): projected teacher features of the visible points `visible` (|I|,) of view A;
    anchors (M,): point indices for InfoNCE;
    voxel (N,): each point's voxel id in view A, needed when config.average is "voxel".
    """
    weights_all = weights_visible = None
    if config.average == "voxel":
        if voxel is None or voxel.shape[0] != phi_a.shape[0]:
            raise ValueError("loss.average voxel needs the (N,) voxel id of every point of view A")
        weights_all = voxel_weights(voxel)
        weights_visible = voxel_weights(voxel.index_select(0, visible)) if visible.numel() else None
    student_visible = phi_a.index_select(0, visible)
    if visible.numel():
        distill = distill_loss(student_visible, z, config.lambda_mse, weights_visible)
        sph = spherical_loss(student_visible, z, config.margin, weights_visible)
    else:  # no point seen by a camera: the cross-modal terms have nothing to say (zero, no NaN)
        distill = sph = phi_a.sum() * 0.0
    terms = {
        "distill": distill,
        "sph": sph,
        "infonce": info_nce(phi_a.index_select(0, anchors), phi_b.index_select(0, anchors), config.temperature),
        "eq": equivariance_loss(phi_a, phi_b, weights_all),
    }
    weights = {"distill": config.w_distill, "sph": config.w_sph, "infonce": config.w_infonce, "eq": config.w_eq}
    terms["total"] = sum(weights[k] * terms[k] for k in weights)
    return terms


# --------------------------------------------------------------------------------------------
# Stage 2 (paper, "End-to-End Registration Objective", Appendix A):
#
#     L_corr = symmetric InfoNCE (tau 0.07) over superpoint pairs positive by spatial proximity
#              after the ground-truth transform
#     L_pose = angle(R^T R_gt) + lambda_t ||t - t_gt||,  lambda_t 0.1, (R, t) the weighted Kabsch
#              of the top-128 correspondences by score s_k = ReLU(C) w_k
#     L      = L_corr + lambda_p L_pose,  lambda_p 0.5
#
# Where the paper is silent:
# - positives: query superpoint i and target superpoint j are a positive pair when each is the
#   other's nearest superpoint after T_gt (mutual spatial nearest neighbours) and they lie within
#   `positive_radius` (default 1.0 m: about half the spacing of 1024 FPS superpoints on a KITTI
#   scan, so a positive pair sees the same structure). Superpoints without such a partner (no
#   overlap, or in between) get no row of their own: they only serve as negatives, in the
#   columns of every row (all M superpoints of the other scan are candidates, as in inference);
# - a pair with fewer than 2 positives has no L_corr (zero);
# - the geodesic angle uses safe_arccos, radians.


def spatial_positives(source_points: torch.Tensor, target_points: torch.Tensor, T_target_source: torch.Tensor,
                      radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(i, j) index pairs of mutual nearest superpoints within `radius` after T_target_source."""
    moved = source_points @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    distance = torch.cdist(moved, target_points)
    nearest_target = distance.argmin(dim=1)
    nearest_source = distance.argmin(dim=0)
    rows = torch.arange(source_points.shape[0], device=source_points.device)
    keep = (nearest_source[nearest_target] == rows) & (distance[rows, nearest_target] <= radius)
    return rows[keep], nearest_target[keep]


def correspondence_loss(source_features: torch.Tensor, target_features: torch.Tensor, positives_source: torch.Tensor,
                        positives_target: torch.Tensor, temperature: float = 0.07) -> torch.Tensor:
    """Symmetric InfoNCE: each positive source row against every target superpoint, and back."""
    if positives_source.numel() < 2:
        return (source_features.sum() + target_features.sum()) * 0.0
    a = F.normalize(source_features, dim=-1)
    b = F.normalize(target_features, dim=-1)
    logits = a.index_select(0, positives_source) @ b.T / temperature            # (P, M_t)
    back = b.index_select(0, positives_target) @ a.T / temperature              # (P, M_s)
    return 0.5 * (F.cross_entropy(logits, positives_target) + F.cross_entropy(back, positives_source))


def rotation_angle(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle in radians between rotations (finite gradient at 0)."""
    trace = (R.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1)
    return safe_arccos((trace - 1.0) / 2.0)


def pose_loss(R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
              translation_weight: float = 0.1) -> torch.Tensor:
    return rotation_angle(R, R_gt) + translation_weight * torch.linalg.norm(t - t_gt, dim=-1)


@dataclass(frozen=True)
class Stage2LossConfig:
    """The paper's Stage-2 objective constants (Appendix A) and the positive radius (ours)."""

    temperature: float = 0.07
    positive_radius: float = 1.0
    pose_weight: float = 0.5
    translation_weight: float = 0.1
    pose_top_k: int = 128

    def __post_init__(self) -> None:
        if self.temperature <= 0 or self.positive_radius <= 0 or self.pose_top_k < 3:
            raise ValueError("temperature and positive_radius must be > 0, pose_top_k >= 3")
        if self.pose_weight < 0 or self.translation_weight < 0:
            raise ValueError("pose_weight and translation_weight must be >= 0")
