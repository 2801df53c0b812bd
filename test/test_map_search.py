"""cvsd_ros.map_search: screening ranks the submap a query came from first; validation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cvsd_model.descriptors.base import Descriptors
from cvsd_ros.map_search import ScreeningConfig, ScreeningIndex, rank_submaps, score_submaps
from cvsd_ros.relocalizer import MapSettings, Submap, split_into_submaps


def _rotation_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _submap(index: int, desc: Descriptors) -> Submap:
    return Submap(index=index, origin=np.zeros(3), bounds=(0.0, 0.0, 1.0, 1.0),
                  points=np.zeros((1, 4), np.float32), descriptors=desc)


def _synthetic(seed: int, n: int = 300, d: int = 33):
    """A query and 6 submaps: submap 4 holds the query's superpoints moved rigidly, half of
    them with their own features (noisy) and the rest replaced by other places' points; the
    others are unrelated places whose features are drawn from the same distribution."""
    g = torch.Generator().manual_seed(seed)
    feats = torch.nn.functional.normalize(torch.rand(n, d, generator=g) ** 4, dim=1)
    pts = torch.rand(n, 3, generator=g) * torch.tensor([60.0, 60.0, 6.0])
    query = Descriptors(pts, feats, n)
    submaps = []
    for k in range(6):
        other_f = torch.nn.functional.normalize(torch.rand(n, d, generator=g) ** 4, dim=1)
        other_p = torch.rand(n, 3, generator=g) * torch.tensor([100.0, 100.0, 8.0])
        if k == 4:
            R = torch.tensor(_rotation_z(2.0), dtype=torch.float32)
            moved = pts @ R.T + torch.tensor([20.0, -7.0, 0.5])
            half = n // 2
            other_p[:half] = moved[:half] + 0.05 * torch.randn(half, 3, generator=g)
            other_f[:half] = torch.nn.functional.normalize(feats[:half] + 0.02 * torch.randn(half, d, generator=g), dim=1)
            perm = torch.randperm(n, generator=g)   # row order must not matter
            other_p, other_f = other_p[perm], other_f[perm]
        submaps.append(_submap(k, Descriptors(other_p, other_f, n)))
    return query, submaps


@pytest.mark.parametrize("method", ["consistency", "mutual"])
def test_synthetic_true_submap_ranks_first(method):
    for seed in range(3):
        query, submaps = _synthetic(seed)
        ranked = rank_submaps(query, submaps, keep=3, config=ScreeningConfig(method=method, min_similarity=0.95))
        assert [s.index for s, _ in ranked][0] == 4, (method, seed, ranked)
        assert len(ranked) == 3
        assert ranked[0][1] > ranked[1][1] >= ranked[2][1]


def test_consistency_score_ignores_features_without_geometry():
    """The same matched features with shuffled positions lose their geometric support."""
    query, submaps = _synthetic(0)
    true = submaps[4].descriptors
    shuffled = Descriptors(true.points[torch.randperm(len(true), generator=torch.Generator().manual_seed(1))],
                           true.features, len(true))
    index = ScreeningIndex([_submap(0, true), _submap(1, shuffled)])
    scores = score_submaps(query, index, config=ScreeningConfig(method="consistency"))
    assert scores[0] > 4 * scores[1], scores
    mutual = score_submaps(query, index, config=ScreeningConfig(method="mutual", min_similarity=0.95))
    assert mutual[0] == mutual[1]  # descriptor agreement alone cannot tell them apart


def test_index_subset_matches_fresh_stack_and_ties_are_stable():
    query, submaps = _synthetic(2)
    index = ScreeningIndex(submaps)
    subset = [submaps[5], submaps[4], submaps[1]]
    with_index = rank_submaps(query, subset, keep=3, index=index)
    fresh = rank_submaps(query, subset, keep=3)
    assert [(s.index, v) for s, v in with_index] == [(s.index, v) for s, v in fresh]
    twins = [submaps[0], _submap(9, submaps[0].descriptors)]
    assert [s.index for s, _ in rank_submaps(query, twins, keep=2)] == [0, 9]
    assert rank_submaps(query, [], keep=2) == []
    with pytest.raises(KeyError, match="not in this screening index"):
        rank_submaps(query, [_submap(7, submaps[0].descriptors)], keep=1, index=index)


@pytest.mark.parametrize("keep", [0, -1, 1.5, None])
def test_keep_must_be_a_positive_integer(keep):
    query, submaps = _synthetic(0)
    with pytest.raises(ValueError, match="keep"):
        rank_submaps(query, submaps, keep=keep)


@pytest.mark.parametrize("field,value,match", [
    ("method", "bow", "method"), ("query_points", 0, "query_points"), ("top_matches", 2.5, "top_matches"),
    ("consistency_m", 0.0, "consistency_m"), ("min_pair_distance_m", float("nan"), "min_pair_distance_m"),
    ("min_similarity", 1.5, "min_similarity"), ("chunk_size", 0, "chunk_size")])
def test_config_validation(field, value, match):
    with pytest.raises(ValueError, match=match):
        ScreeningConfig(**{field: value})


def test_index_refuses_undescribed_or_mixed_submaps():
    query, submaps = _synthetic(0)
    with pytest.raises(ValueError, match="no descriptors"):
        ScreeningIndex([Submap(0, np.zeros(3), (0, 0, 1, 1), np.zeros((1, 4), np.float32))])
    narrow = Descriptors(torch.zeros(4, 3), torch.nn.functional.normalize(torch.ones(4, 8), dim=1), 4)
    with pytest.raises(ValueError, match="width"):
        ScreeningIndex([submaps[0], _submap(1, narrow)])
    with pytest.raises(ValueError, match="at least one"):
        ScreeningIndex([])


def test_real_kitti_scan_tiles_query_cut_from_a_tile_ranks_it_first(shared_data):
    """A real HDL-64E scan split into 30 m tiles (no overlap); each query is the inner part of
    one tile, moved by a rigid motion with 30 % of its points dropped, described afresh. The
    tile it was cut from must rank first among all tiles."""
    from cvsd_model.io import read_points
    from cvsd_model.registration import Registrator

    scan = read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin")
    scan = scan[np.linalg.norm(scan[:, :2], axis=1) < 45.0]
    reg = Registrator(**{"matching.num_superpoints": 512, "fpfh.voxel_size": 0.4})
    tiles = split_into_submaps(scan, MapSettings(voxel_size=0.0, submap_size=30.0, submap_overlap=0.0,
                                                 min_submap_points=3000))
    assert len(tiles) >= 6
    for tile in tiles:
        tile.descriptors = reg.describe(tile.points)
    index = ScreeningIndex(tiles)
    rng = np.random.default_rng(0)
    # The three densest tiles (enough structure in a 20 m crop to be recognised).
    chosen = sorted(tiles, key=lambda t: -len(t.points))[:3]
    for tile in chosen:
        local = tile.points
        inner = local[(np.abs(local[:, 0]) < 11.0) & (np.abs(local[:, 1]) < 11.0)]
        inner = inner[rng.random(len(inner)) >= 0.3]
        R = _rotation_z(rng.uniform(-math.pi, math.pi))
        moved = inner.copy()
        moved[:, :3] = inner[:, :3] @ R.T + rng.uniform(-5, 5, 3)
        query = reg.describe(moved)
        ranked = rank_submaps(query, tiles, keep=len(tiles), index=index)   # the default: consistency
        assert ranked[0][0] is tile, [(t.index, s) for t, s in ranked[:4]] + [("want", tile.index)]
