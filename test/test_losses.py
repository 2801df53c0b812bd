"""Stage-1 losses against hand computations on small tensors (paper Eq. 4-8)."""
import math

import pytest
import torch

from cvsd_model.losses import (
    Stage1LossConfig,
    distill_loss,
    equivariance_loss,
    info_nce,
    safe_arccos,
    spherical_loss,
    stage1_losses,
)

STUDENT = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
TEACHER = torch.tensor([[1.0, 1.0], [0.0, -1.0]])


def test_distill_loss_by_hand():
    # cos: 1/sqrt(2) and -1 -> mean(1 - cos) = (1 - 0.70711 + 2) / 2; MSE = (0 + 1 + 0 + 9) / 4.
    expected = (1 - 1 / math.sqrt(2) + 2) / 2 + 0.1 * 2.5
    assert distill_loss(STUDENT, TEACHER, 0.1).item() == pytest.approx(expected, rel=1e-6)
    assert distill_loss(STUDENT, TEACHER, 0.0).item() == pytest.approx((1 - 1 / math.sqrt(2) + 2) / 2, rel=1e-6)


def test_spherical_loss_margin_branch_by_hand():
    # theta = pi/4 and pi, both beyond m = 0.2: theta + (theta - m)^2.
    expected = ((math.pi / 4 + (math.pi / 4 - 0.2) ** 2) + (math.pi + (math.pi - 0.2) ** 2)) / 2
    assert spherical_loss(STUDENT, TEACHER, 0.2).item() == pytest.approx(expected, rel=1e-6)
    # Below the margin only theta counts: an angle of 0.1 rad.
    a = torch.tensor([[1.0, 0.0]])
    b = torch.tensor([[math.cos(0.1), math.sin(0.1)]])
    assert spherical_loss(a, b, 0.2).item() == pytest.approx(0.1, abs=1e-5)
    # Just past it: 0.3 rad -> 0.3 + 0.1^2.
    b = torch.tensor([[math.cos(0.3), math.sin(0.3)]])
    assert spherical_loss(a, b, 0.2).item() == pytest.approx(0.31, abs=1e-5)


def test_arccos_gradient_is_finite_at_plus_minus_one():
    x = torch.tensor([1.0, -1.0, 0.0, 0.5], requires_grad=True)
    y = safe_arccos(x)
    assert torch.allclose(y.detach(), torch.tensor([0.0, math.pi, math.pi / 2, math.acos(0.5)]))
    y.sum().backward()
    assert torch.isfinite(x.grad).all()
    assert (x.grad < 0).all()  # arccos falls everywhere: the capped derivative keeps its sign
    assert x.grad[2].item() == pytest.approx(-1.0)
    assert x.grad[3].item() == pytest.approx(-1 / math.sqrt(0.75), rel=1e-5)
    # Identical student and teacher rows: the spherical loss is 0 and its gradient finite.
    s = torch.tensor([[0.3, -0.4, 1.2]], requires_grad=True)
    loss = spherical_loss(s, s.detach().clone(), 0.2)
    loss.backward()
    assert loss.item() == pytest.approx(0.0, abs=1e-3)
    assert torch.isfinite(s.grad).all()


def test_info_nce_by_hand_and_symmetric():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    # Aligned views: each row's CE is log(1 + exp(-1/tau)).
    assert info_nce(a, a, 0.5).item() == pytest.approx(math.log(1 + math.exp(-2)), rel=1e-6)
    # b = both rows (1, 0): logits a b^T / tau = [[2, 2], [0, 0]].
    b = torch.tensor([[1.0, 0.0], [3.0, 0.0]])
    forward = math.log(2)                                                  # rows of [[2,2],[0,0]]
    backward = (math.log(1 + math.exp(-2)) + math.log(1 + math.exp(2))) / 2  # rows of [[2,0],[2,0]]
    assert info_nce(a, b, 0.5).item() == pytest.approx(0.5 * (forward + backward), rel=1e-6)
    assert info_nce(b, a, 0.5).item() == pytest.approx(info_nce(a, b, 0.5).item(), rel=1e-6)


def test_equivariance_loss_by_hand():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    b = torch.tensor([[0.0, 1.0], [0.0, 5.0], [-1.0, 0.0]])
    assert equivariance_loss(a, b).item() == pytest.approx((1 + 0 + 2) / 3, rel=1e-6)


def test_stage1_total_is_the_paper_weighting_of_each_term():
    torch.manual_seed(0)
    phi_a, phi_b = torch.randn(40, 8), torch.randn(40, 8)
    visible = torch.tensor([1, 5, 7, 30])
    z = torch.randn(4, 8)
    anchors = torch.arange(0, 40, 4)
    config = Stage1LossConfig(num_anchors=10, average="point")
    terms = stage1_losses(phi_a, phi_b, z, visible, anchors, config)
    assert terms["distill"].item() == pytest.approx(distill_loss(phi_a[visible], z, 0.1).item())
    assert terms["sph"].item() == pytest.approx(spherical_loss(phi_a[visible], z, 0.2).item())
    assert terms["infonce"].item() == pytest.approx(info_nce(phi_a[anchors], phi_b[anchors], 0.07).item())
    assert terms["eq"].item() == pytest.approx(equivariance_loss(phi_a, phi_b).item())
    expected = (1.0 * terms["distill"] + 0.3 * terms["sph"] + 0.5 * terms["infonce"] + 0.3 * terms["eq"]).item()
    assert terms["total"].item() == pytest.approx(expected, rel=1e-6)
    # No visible point: the cross-modal terms are zero (not NaN) and the rest still trains.
    empty = stage1_losses(phi_a.requires_grad_(), phi_b, z[:0], visible[:0], anchors, config)
    assert empty["distill"].item() == 0.0 and empty["sph"].item() == 0.0
    empty["total"].backward()
    assert torch.isfinite(phi_a.grad).all() and phi_a.grad.abs().sum() > 0


def test_stage1_average_per_voxel_and_per_point_by_hand():
    # Points 0-2 share voxel 0 (one descriptor, as the student gives them), point 3 is voxel 1.
    phi_a = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    phi_b = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    voxel = torch.tensor([0, 0, 0, 1])
    visible = torch.tensor([0, 1, 3])
    z = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])  # cos to phi_a: 1, 0, 0
    anchors = torch.tensor([0, 3])
    point = stage1_losses(phi_a, phi_b, z, visible, anchors, Stage1LossConfig(average="point"))
    per_voxel = stage1_losses(phi_a, phi_b, z, visible, anchors, Stage1LossConfig(average="voxel"), voxel)
    # L_eq per point (1 - cos): 0, 0, 0, 1. Point mean 1/4; voxel mean (0 + 1) / 2.
    assert point["eq"].item() == pytest.approx(1 / 4)
    assert per_voxel["eq"].item() == pytest.approx(1 / 2)
    # L_distill per visible point: 1 - cos = 0, 1, 1 and row MSE 0, 1, 1. Point mean 2/3 each;
    # voxel: voxel 0 holds visible points 0, 1 (mean 1/2), voxel 1 point 3 (1): (1/2 + 1) / 2.
    assert point["distill"].item() == pytest.approx(2 / 3 + 0.1 * 2 / 3)
    assert per_voxel["distill"].item() == pytest.approx(0.75 + 0.1 * 0.75)
    # L_sph: theta 0, pi/2, pi/2; t = pi/2 + (pi/2 - 0.2)^2 per orthogonal pair.
    t = math.pi / 2 + (math.pi / 2 - 0.2) ** 2
    assert point["sph"].item() == pytest.approx(2 * t / 3, rel=1e-5)
    assert per_voxel["sph"].item() == pytest.approx(0.75 * t, rel=1e-5)
    # InfoNCE runs over the anchors either way.
    assert point["infonce"].item() == pytest.approx(per_voxel["infonce"].item())
    # One point per voxel: both averages agree.
    distinct = stage1_losses(phi_a, phi_b, z, visible, anchors, Stage1LossConfig(average="voxel"),
                             torch.arange(4))
    assert distinct["total"].item() == pytest.approx(point["total"].item(), rel=1e-6)
    with pytest.raises(ValueError, match="voxel id"):
        stage1_losses(phi_a, phi_b, z, visible, anchors, Stage1LossConfig(average="voxel"))


def test_loss_config_rejects_bad_values():
    with pytest.raises(ValueError):
        Stage1LossConfig(temperature=0.0)
    with pytest.raises(ValueError):
        Stage1LossConfig(w_sph=-1.0)
    with pytest.raises(ValueError, match="voxel, point"):
        Stage1LossConfig(average="points")
