"""SE(3) helpers, the weighted Kabsch solver, and registration error metrics.

Convention everywhere: a 4x4 ``T_target_source`` maps source points into the target frame,
``p_target = R p_source + t``.
"""
from __future__ import annotations

import math

import numpy as np
import torch


def make_transform(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3), (..., 3) -> (..., 4, 4) homogeneous transforms."""
    batch = rotation.shape[:-2]
    T = torch.zeros(*batch, 4, 4, dtype=rotation.dtype, device=rotation.device)
    T[..., :3, :3] = rotation
    T[..., :3, 3] = translation
    T[..., 3, 3] = 1.0
    return T


def transform_points(T, points):
    """Apply (4, 4) or (B, 4, 4) transforms to (N, 3+) or (B, N, 3+) points (extra columns kept)."""
    if isinstance(T, np.ndarray):
        out = np.array(points, copy=True)
        out[..., :3] = points[..., :3] @ T[..., :3, :3].swapaxes(-1, -2) + T[..., None, :3, 3]
        return out
    xyz = points[..., :3] @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    if points.shape[-1] == 3:
        return xyz
    return torch.cat([xyz, points[..., 3:]], dim=-1)


def invert_transform(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4, dtype=T.dtype)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rotation_about_axis(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues' formula: the rotation of `angle_rad` about the unit `axis`."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1 - math.cos(angle_rad)) * (K @ K)


class _KabschRotation(torch.autograd.Function):
    """R = V D U^T from the cross-covariance H = U S V^T (D flips the last axis when
    det(V U^T) < 0), with the gradient of the rotation itself rather than of the SVD factors.

    The SVD's own backward divides by s_i^2 - s_j^2 and is infinite for repeated singular
    values (symmetric point sets, degenerate weights), although R is smooth there: R is the
    special-orthogonal polar factor of H^T, whose derivative only divides by s_i d_i + s_j d_j
    (zero only for a rank-deficient H). From R^T H^T = U D S U^T symmetric:
        dL/dH = U Y^T V^T,  Y_ab = d_a (G_ab - G_ba) / (s_a d_a + s_b d_b),  G = D V^T (dL/dR) U,
    with the denominator kept at least KABSCH_EPS in magnitude so a rank-deficient H gives a
    large but finite gradient.
    """

    @staticmethod
    def forward(ctx, H: torch.Tensor) -> torch.Tensor:
        U, S, Vh = torch.linalg.svd(H)
        V = Vh.transpose(-1, -2)
        sign = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        d = torch.cat([torch.ones_like(S[..., :2]), sign[..., None]], dim=-1)
        R = (V * d[..., None, :]) @ U.transpose(-1, -2)
        ctx.save_for_backward(U, S, V, d)
        return R

    @staticmethod
    def backward(ctx, grad_R: torch.Tensor) -> torch.Tensor:
        U, S, V, d = ctx.saved_tensors
        G = d[..., :, None] * (V.transpose(-1, -2) @ grad_R @ U)
        signed = S * d
        denom = signed[..., :, None] + signed[..., None, :]
        denom = torch.where(denom.abs() < KABSCH_EPS, torch.full_like(denom, KABSCH_EPS) * torch.where(
            denom < 0, -1.0, 1.0), denom)
        Y = d[..., :, None] * (G - G.transpose(-1, -2)) / denom
        return U @ Y.transpose(-1, -2) @ V.transpose(-1, -2)


#: Smallest magnitude of s_a d_a + s_b d_b in the Kabsch rotation's gradient.
KABSCH_EPS = 1e-9


def weighted_kabsch(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None, eps: float = 1e-9
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid (R, t) minimising sum_k w_k ||R s_k + t - t_k||^2, batched and differentiable.

    source, target: (..., K, 3); weights: (..., K), non-negative (negatives are clamped to 0).
    Returns R (..., 3, 3) with det(R) = +1 (a reflection is never returned: the smallest
    singular direction is flipped instead) and t (..., 3).
    Degenerate weights (all ~0) fall back to uniform weights so that the result stays finite
    and gradients stay defined; callers that need to know check ``weights.sum()`` themselves.
    The gradient is that of the rotation (see _KabschRotation): finite for repeated singular
    values. LGR at inference and Stage-2's pose loss call this same function.
    """
    if weights is None:
        weights = torch.ones(source.shape[:-1], dtype=source.dtype, device=source.device)
    w = weights.clamp_min(0.0)
    total = w.sum(dim=-1, keepdim=True)
    degenerate = total <= eps
    w = torch.where(degenerate, torch.ones_like(w), w)
    w = w / w.sum(dim=-1, keepdim=True)

    src_centroid = (w[..., None] * source).sum(dim=-2)
    tgt_centroid = (w[..., None] * target).sum(dim=-2)
    src_c = source - src_centroid[..., None, :]
    tgt_c = target - tgt_centroid[..., None, :]
    H = (src_c * w[..., None]).transpose(-1, -2) @ tgt_c  # (..., 3, 3) cross-covariance
    R = _KabschRotation.apply(H)
    t = tgt_centroid - (R @ src_centroid[..., None])[..., 0]
    return R, t


def rotation_error_deg(R_est, R_gt):
    """Geodesic angle between rotations in degrees (numpy or torch, batched)."""
    if isinstance(R_est, torch.Tensor):
        trace = (R_est.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1)
        return torch.rad2deg(torch.arccos(((trace - 1) / 2).clamp(-1.0, 1.0)))
    R_est, R_gt = np.asarray(R_est, dtype=np.float64), np.asarray(R_gt, dtype=np.float64)
    trace = np.trace(np.swapaxes(R_est, -1, -2) @ R_gt, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0)))


def relative_errors(T_est, T_gt) -> tuple[float, float]:
    """RTE [m] = ||t_est - t_gt||, RRE [deg] = geodesic angle between R_est and R_gt."""
    T_est, T_gt = np.asarray(T_est, dtype=np.float64), np.asarray(T_gt, dtype=np.float64)
    rte = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    rre = float(rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]))
    return rte, rre


def is_success(T_est, T_gt, max_rte_m: float = 0.5, max_rre_deg: float = 1.0) -> bool:
    rte, rre = relative_errors(T_est, T_gt)
    return rte < max_rte_m and rre < max_rre_deg


# The paper's three success thresholds: strict, relaxed, loose.
SUCCESS_THRESHOLDS = ((0.5, 1.0), (1.0, 2.0), (2.0, 5.0))
