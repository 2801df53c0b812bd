"""Matching, RANSAC and LGR on synthetic correspondences with known ground truth."""
import numpy as np
import pytest
import torch

from cvsd_model.estimation import distinct_best, local_geometric_refinement, overlap_fraction, ransac_3pt
from cvsd_model.geometry import make_transform, relative_errors, rotation_about_axis
from cvsd_model.matching import cosine_similarity, mutual_nearest_neighbours, select_top_k


def known_pose():
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis([0.2, -0.1, 1.0], np.radians(137.0))
    T[:3, 3] = [8.0, -3.0, 0.5]
    return T


def correspondences(num, outlier_ratio, noise, seed):
    rng = np.random.default_rng(seed)
    T = known_pose()
    src = rng.uniform(-40, 40, size=(num, 3))
    tgt = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=noise, size=(num, 3))
    n_out = int(round(outlier_ratio * num))
    tgt[:n_out] = rng.uniform(-40, 40, size=(n_out, 3))
    return torch.tensor(src), torch.tensor(tgt), T


def test_ransac_recovers_pose_with_80_percent_outliers():
    src, tgt, T = correspondences(500, 0.8, 0.05, seed=0)
    result = ransac_3pt(src, tgt, num_hypotheses=20000, inlier_threshold=1.5, seed=0)
    rte, rre = relative_errors(result.transform.numpy(), T)
    assert rte < 0.3 and rre < 1.0
    assert 90 <= result.num_inliers <= 110  # the 100 true pairs (plus a rare chance outlier)
    assert result.inlier_mask[400:].float().mean() > 0.95  # the true pairs are the last 100


def test_ransac_is_seeded():
    src, tgt, _ = correspondences(200, 0.7, 0.05, seed=1)
    a = ransac_3pt(src, tgt, num_hypotheses=500, inlier_threshold=1.0, seed=7)
    b = ransac_3pt(src, tgt, num_hypotheses=500, inlier_threshold=1.0, seed=7, chunk_size=64)
    assert torch.equal(a.transform, b.transform)


def test_lgr_reduces_error_of_a_perturbed_pose():
    src, tgt, T = correspondences(400, 0.5, 0.05, seed=2)
    perturbed = T.copy()
    perturbed[:3, :3] = rotation_about_axis([0, 0, 1], np.radians(0.8)) @ T[:3, :3]
    perturbed[:3, 3] += [0.25, -0.2, 0.05]
    before = relative_errors(perturbed, T)
    refined, mask = local_geometric_refinement(
        src, tgt, torch.ones(400, dtype=torch.float64), torch.tensor(perturbed), iterations=50, inlier_threshold=0.6
    )
    after = relative_errors(refined.numpy(), T)
    assert after[0] < before[0] / 5 and after[1] < before[1] / 5
    assert mask[200:].all()  # every true pair (the last 200) ends up an inlier


def test_mutual_nearest_neighbours_and_top_k_by_score():
    feats_a = torch.eye(4)
    feats_b = torch.tensor([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.6, 0.8], [0.0, 0.0, 0.8, 0.6]])
    C = cosine_similarity(feats_a, feats_b)
    src, tgt = mutual_nearest_neighbours(C)
    # a0<->b1 and a1<->b0 are mutual; a2's best is b3 (0.8) and b3's best is a2 (0.8); a3's best is b2,
    # whose best is a3 (0.8): all four are mutual.
    assert sorted(zip(src.tolist(), tgt.tolist())) == [(0, 1), (1, 0), (2, 3), (3, 2)]
    weights = torch.tensor([0.1, 1.0, 1.0, 0.5])
    corr = select_top_k(src, tgt, C[src, tgt], weights, k=2)
    # scores: 0.1, 1.0, 0.8, 0.4 -> top 2 are rows 1 and 2
    assert corr.source_index.tolist() == [1, 2]
    torch.testing.assert_close(corr.score, torch.tensor([1.0, 0.8]))
    # negative similarity never scores above zero (ReLU)
    corr = select_top_k(torch.tensor([0]), torch.tensor([0]), torch.tensor([-0.7]), torch.tensor([1.0]), k=1)
    assert corr.score.item() == 0.0


def test_ransac_candidates_hold_both_motions_best_first():
    # 150 pairs follow motion A, 100 follow motion B (40 deg of yaw and 6 m away from A), 250 are
    # outliers: the best hypothesis is A, the best one distinct from it is B.
    rng = np.random.default_rng(3)
    T_a = known_pose()
    T_b = T_a.copy()
    T_b[:3, :3] = rotation_about_axis([0, 0, 1], np.radians(40.0)) @ T_a[:3, :3]
    T_b[:3, 3] += [6.0, 0.0, 0.0]
    src = rng.uniform(-40, 40, size=(500, 3))
    tgt = rng.uniform(-40, 40, size=(500, 3))
    tgt[:150] = src[:150] @ T_a[:3, :3].T + T_a[:3, 3]
    tgt[150:250] = src[150:250] @ T_b[:3, :3].T + T_b[:3, 3]
    result = ransac_3pt(torch.tensor(src), torch.tensor(tgt), num_hypotheses=20000, inlier_threshold=1.0,
                        seed=0, num_best=4)
    assert 2 <= result.candidates.shape[0] <= 4
    assert torch.equal(result.candidates[0], result.transform)
    rte_a, rre_a = relative_errors(result.candidates[0].numpy(), T_a)
    rte_b, rre_b = relative_errors(result.candidates[1].numpy(), T_b)
    assert rte_a < 0.1 and rre_a < 0.1 and rte_b < 0.1 and rre_b < 0.1
    single = ransac_3pt(torch.tensor(src), torch.tensor(tgt), num_hypotheses=20000, inlier_threshold=1.0, seed=0)
    assert torch.equal(single.transform, result.transform)  # num_best does not change the winner
    assert single.candidates.shape[0] == 1


def test_distinct_best_suppresses_near_duplicates():
    def pose(yaw_deg, x):
        T = np.eye(4)
        T[:3, :3] = rotation_about_axis([0, 0, 1], np.radians(yaw_deg))
        T[0, 3] = x
        return T

    # keys rank: 0 best; 1 is 0.5 m / 1 deg from 0 (suppressed); 2 is 2 m away (kept);
    # 3 is 0.2 m but 10 deg from 0 (kept); 4 duplicates 2 (suppressed).
    poses = torch.tensor(np.stack([pose(0, 0), pose(1, 0.5), pose(0, 2.0), pose(10, 0.2), pose(0.5, 2.3)]))
    keys = torch.tensor([5.0, 4.0, 3.0, 2.0, 1.0], dtype=torch.float64)
    chosen = distinct_best(poses, keys, 10, min_translation=1.0, min_rotation_deg=3.0)
    assert [int(torch.nonzero((poses == c).all(dim=(1, 2)))[0]) for c in chosen] == [0, 2, 3]
    assert distinct_best(poses, keys, 2, 1.0, 3.0).shape[0] == 2


def test_overlap_fraction_counts_source_points_in_target_cells():
    # Target: one point at the centre of each 1 m cell of a 10 x 10 x 1 slab; source = the same
    # points. Identity: all 100 land in occupied cells. Shifted 3 cells along x: 70 of 100 do.
    # Shifted 0.4 m: still within the same cells (centres move 0.4 of 0.5 to the border).
    centres = torch.tensor([[x + 0.5, y + 0.5, 0.5] for x in range(10) for y in range(10)], dtype=torch.float64)
    shifts = [0.0, 3.0, 0.4, 20.0]
    transforms = torch.eye(4, dtype=torch.float64).repeat(len(shifts), 1, 1)
    transforms[:, 0, 3] = torch.tensor(shifts, dtype=torch.float64)
    got = overlap_fraction(centres, centres, transforms, cell_size=1.0)
    torch.testing.assert_close(got, torch.tensor([1.0, 0.7, 1.0, 0.0], dtype=torch.float64))
    # a rotation by 90 deg about the slab's centre maps the slab onto itself
    R = torch.tensor(rotation_about_axis([0, 0, 1], np.pi / 2))
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    pivot = torch.tensor([5.0, 5.0, 0.0], dtype=torch.float64)
    T[:3, 3] = pivot - R @ pivot
    assert overlap_fraction(centres, centres, T[None], 1.0).item() == 1.0


def test_consistency_graph_recovers_pose_where_ransac_at_the_same_budget_does_not():
    """1000 correspondences, 98 % outliers (20 inliers): an all-inlier triplet has probability
    (0.02)^3 = 8e-6 per RANSAC hypothesis, so 1000 hypotheses find one with probability 0.8 %;
    the consistency graph scores the same 1000 hypotheses (num_seeds) and finds the clique."""
    from cvsd_model.coarse import consistency_graph

    src, tgt, T = correspondences(1000, 0.98, 0.05, seed=3)
    graph = consistency_graph(src, tgt, inlier_threshold=0.6, compatibility_threshold=0.6,
                              num_seeds=1000, neighbours=15)
    rte, rre = relative_errors(graph.transform.numpy(), T)
    assert rte < 0.1 and rre < 0.5, (rte, rre)
    assert graph.num_inliers >= 18
    for seed in range(3):
        ransac = ransac_3pt(src, tgt, num_hypotheses=1000, inlier_threshold=0.6, seed=seed)
        rte, rre = relative_errors(ransac.transform.numpy(), T)
        assert rte > 1.0 or rre > 2.0, f"seed {seed}: RANSAC found the pose ({rte:.2f} m, {rre:.2f} deg)"


def test_consistency_graph_candidates_are_distinct_and_best_first():
    from cvsd_model.coarse import consistency_graph

    src, tgt, T = correspondences(400, 0.7, 0.05, seed=5)
    out = consistency_graph(src, tgt, inlier_threshold=0.6, compatibility_threshold=0.6, num_seeds=100,
                            neighbours=15, num_best=4)
    assert torch.equal(out.candidates[0], out.transform)
    rte, rre = relative_errors(out.transform.numpy(), T)
    assert rte < 0.1 and rre < 0.5
    for a in range(out.candidates.shape[0]):
        for b in range(a):
            d_t, d_r = relative_errors(out.candidates[a].numpy(), out.candidates[b].numpy())
            assert d_t > 1.0 or d_r > 3.0


@pytest.mark.parametrize("block", [None, 1000])
def test_best_matches_are_the_full_matrix_rule_in_blocks(monkeypatch, block):
    from cvsd_model import matching
    from cvsd_model.matching import best_matches

    if block:
        monkeypatch.setattr(matching, "SIMILARITY_BLOCK", block)   # 1000 entries: 1 source row per block
    gen = torch.Generator().manual_seed(3)
    a, b = torch.randn(200, 33, generator=gen), torch.randn(3000, 33, generator=gen)
    C = cosine_similarity(a, b)
    i, j, sim = best_matches(a, b, mutual=True)
    ri, rj = mutual_nearest_neighbours(C)
    assert torch.equal(i, ri) and torch.equal(j, rj) and len(i) >= 3
    torch.testing.assert_close(sim, C[ri, rj])
    i, j, _ = best_matches(a, b, mutual=False)
    assert torch.equal(i, torch.arange(200)) and torch.equal(j, C.argmax(dim=1))
    # Fewer than 3 mutual pairs: every row's best (two source rows, both preferring column 0).
    i, j, _ = best_matches(torch.tensor([[1.0, 0.0], [1.0, 0.1]]), torch.tensor([[1.0, 0.05], [0.0, 1.0]]), True)
    assert i.tolist() == [0, 1] and j.tolist() == [0, 0]
    # No rows on one side: no pairs (register() then reports too few correspondences).
    i, j, sim = best_matches(torch.zeros(0, 33), b, True)
    assert len(i) == len(j) == len(sim) == 0
    # Gradients reach the features through the pairs' similarities (Stage 2 trains through them).
    a.requires_grad_(True)
    _, _, sim = best_matches(a, b, mutual=True)
    sim.sum().backward()
    assert a.grad is not None and float(a.grad.abs().sum()) > 0


def test_mutual_nearest_neighbours_matches_the_full_column_argmax():
    """The column argmax runs only on picked columns; the pairs are those of the full rule."""
    gen = torch.Generator().manual_seed(0)
    sim = torch.rand(300, 5000, generator=gen)
    sim[:, 17] = sim[:, 17] * 0.1 + 0.95  # a column many rows pick, one row wins it
    i, j = mutual_nearest_neighbours(sim)
    best_t, best_s = sim.argmax(dim=1), sim.argmax(dim=0)
    rows = torch.arange(300)
    keep = best_s[best_t] == rows
    assert torch.equal(i, rows[keep]) and torch.equal(j, best_t[keep])
