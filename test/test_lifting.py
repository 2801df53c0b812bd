"""Feature lifting: projection, visibility, the pixel-centre convention of bilinear sampling,
and multi-view averaging, against analytic values."""
import numpy as np
import pytest
import torch

from cvsd_model.teacher.lifting import (
    ViewFeatures,
    lift_features,
    project_points,
    sample_feature_map,
    visible,
)

H, W = 128, 256          # image
h, w = 32, 64            # feature map: 4 x 4 pixels per cell
K = np.array([[200.0, 0.0, 127.5], [0.0, 200.0, 63.5], [0.0, 0.0, 1.0]])


def points_at(pixels, depth, T=np.eye(4)):
    """LiDAR points that project to `pixels` (P, 2) at `depth`, for camera pose T (cam <- lidar)."""
    uv1 = np.c_[pixels, np.ones(len(pixels))]
    cam = (np.linalg.solve(K, uv1.T).T) * np.asarray(depth).reshape(-1, 1)
    lidar = (cam - T[:3, 3]) @ T[:3, :3]  # inverse of q = R p + t
    return torch.tensor(lidar, dtype=torch.float32)


def test_projection_matches_pinhole_model_with_extrinsics():
    angle = 0.3
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    T[:3, 3] = [0.2, -0.1, 1.5]
    pixels = np.array([[10.0, 20.0], [200.25, 100.5], [0.0, 0.0]])
    pts = points_at(pixels, [5.0, 30.0, 2.0], T)
    uv, depth = project_points(pts, T, K)
    assert torch.allclose(uv, torch.tensor(pixels, dtype=torch.float32), atol=1e-3)
    assert torch.allclose(depth, torch.tensor([5.0, 30.0, 2.0]), atol=1e-4)


def test_visibility_depth_range_and_image_bounds():
    uv = torch.tensor([[100.0, 50.0]] * 5 + [[-0.5, 0.0], [-0.51, 0.0], [W - 0.5, 0.0], [W - 0.51, H - 0.51]])
    depth = torch.tensor([0.49, 0.5, 120.0, 120.1, -3.0, 1.0, 1.0, 1.0, 1.0])
    assert visible(uv, depth, (H, W)).tolist() == [False, True, True, False, False, True, False, False, True]


def test_cell_centres_return_their_own_feature():
    """Pixel-centre convention: the centre of cell (i, j) is pixel ((j + .5) W/w - .5, (i + .5) H/h - .5)."""
    torch.manual_seed(0)
    fmap = torch.randn(5, h, w)
    cells = [(0, 0), (3, 17), (31, 63), (12, 40)]
    uv = torch.tensor([[(j + 0.5) * W / w - 0.5, (i + 0.5) * H / h - 0.5] for i, j in cells])
    out = sample_feature_map(fmap, uv, (H, W))
    for row, (i, j) in enumerate(cells):
        assert torch.allclose(out[row], fmap[:, i, j], atol=1e-5)


def test_bilinear_sample_of_an_affine_map_is_analytic():
    gy, gx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    fmap = torch.stack([3.0 + 0.5 * gx - 2.0 * gy, gx * 0.0 + 1.0])
    rng = np.random.default_rng(1)
    # Inside the hull of the cell centres: g in [0, w - 1] x [0, h - 1].
    u = rng.uniform(W / w / 2 - 0.5, W - W / w / 2 - 0.5, 50)
    v = rng.uniform(H / h / 2 - 0.5, H - H / h / 2 - 0.5, 50)
    out = sample_feature_map(fmap, torch.tensor(np.c_[u, v], dtype=torch.float32), (H, W))
    expect_gx = (u + 0.5) * w / W - 0.5
    expect_gy = (v + 0.5) * h / H - 0.5
    assert np.allclose(out[:, 0].numpy(), 3.0 + 0.5 * expect_gx - 2.0 * expect_gy, atol=1e-4)
    assert np.allclose(out[:, 1].numpy(), 1.0)
    # Outside the centres' hull the border feature is kept (no extrapolation).
    edge = sample_feature_map(fmap, torch.tensor([[-0.5, -0.5]]), (H, W))
    assert edge[0, 0].item() == pytest.approx(3.0)


def test_multi_view_average_and_visible_set():
    fmap_a = torch.full((2, h, w), 1.0)
    fmap_b = torch.full((2, h, w), 3.0)
    T_b = np.eye(4)
    T_b[:3, 3] = [-1.0, 0.0, 0.0]  # camera B sits 1 m to the right of camera A
    pts = torch.cat([
        points_at(np.array([[128.0, 64.0]]), [10.0]),         # seen by both
        points_at(np.array([[5.0, 64.0]]), [10.0]),           # A sees it at u=5; B sees it at u=-15: only A
        torch.tensor([[0.0, 0.0, -5.0]]),                     # behind both
    ])
    views = [ViewFeatures(fmap_a, K, np.eye(4), (H, W)), ViewFeatures(fmap_b, K, T_b, (H, W))]
    lifted = lift_features(pts, views)
    assert lifted.index.tolist() == [0, 1]
    assert lifted.view_count.tolist() == [2, 1, 0]
    assert torch.allclose(lifted.features, torch.tensor([[2.0, 2.0], [1.0, 1.0]]))
    with pytest.raises(ValueError):
        lift_features(pts, [])
