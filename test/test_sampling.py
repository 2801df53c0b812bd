"""Voxel downsampling, FPS and KNN against brute-force references."""
import numpy as np
import torch

from cvsd_model.sampling import farthest_point_sampling, knn, voxel_downsample


def brute_force_fps(points: np.ndarray, m: int, start: int = 0) -> list[int]:
    chosen = [start]
    for _ in range(m - 1):
        d = np.min(((points[:, None, :] - points[None, chosen, :]) ** 2).sum(-1), axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen


def test_fps_matches_brute_force_single_and_batched():
    rng = np.random.default_rng(0)
    clouds = rng.uniform(-5, 5, size=(3, 200, 3))
    batched = farthest_point_sampling(torch.tensor(clouds), 32)
    for b in range(3):
        expected = brute_force_fps(clouds[b], 32)
        assert batched[b].tolist() == expected
        assert farthest_point_sampling(torch.tensor(clouds[b]), 32).tolist() == expected


def test_fps_respects_lengths_of_padded_batches():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, size=(2, 50, 3))
    pts[1, 30:] = 100.0  # padding far away would be picked first if it were not masked
    idx = farthest_point_sampling(torch.tensor(pts), 20, lengths=torch.tensor([50, 30]))
    assert idx[1].max().item() < 30
    assert idx[1].tolist() == brute_force_fps(pts[1, :30], 20)


def test_voxel_downsample_means_per_voxel():
    pts = torch.tensor([[0.01, 0.02, 0.03, 1.0], [0.05, 0.07, 0.09, 3.0], [1.01, 0.0, 0.0, 5.0]])
    down, inverse = voxel_downsample(pts, 0.1)
    assert down.shape == (2, 4)
    assert inverse[0] == inverse[1] != inverse[2]
    torch.testing.assert_close(down[inverse[0]], torch.tensor([0.03, 0.045, 0.06, 2.0]))
    # batch index keeps clouds apart even when their voxels coincide
    down_b, _ = voxel_downsample(torch.cat([pts, pts]), 0.1, torch.tensor([0, 0, 0, 1, 1, 1]))
    assert down_b.shape == (4, 4)


def test_knn_matches_brute_force():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(2, 37, 3))
    r = rng.normal(size=(2, 80, 3))
    d, i = knn(torch.tensor(q), torch.tensor(r), 5, chunk_size=10)
    full = np.linalg.norm(q[:, :, None] - r[:, None], axis=-1)
    expected = np.argsort(full, axis=-1)[..., :5]
    assert (i.numpy() == expected).all()
    np.testing.assert_allclose(d.numpy(), np.take_along_axis(full, expected, -1), atol=1e-12)
