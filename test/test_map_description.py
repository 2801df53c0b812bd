"""cvsd_ros.map_description: a map described once, tile by tile, equals the map described
whole; submaps index into it, and away from their borders they hold what describing each submap
alone gives (at the borders a submap alone lacks the context beyond its edge)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from cvsd_model.registration import Registrator
from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene
from cvsd_ros.map_description import describe_map
from cvsd_ros.prior_map import MapSettings, build_map, submap_rows, voxel_downsample

FAST = {"matching.num_superpoints": 256, "matching.top_k": 128, "fpfh.voxel_size": 0.5,
        "fpfh.normal_radius": 1.0, "fpfh.feature_radius": 1.5, "ransac.num_hypotheses": 500,
        "lgr.iterations": 10}
SETTINGS = MapSettings(voxel_size=0.2, submap_size=40.0, submap_overlap=20.0, min_submap_points=200)


@pytest.fixture(scope="module")
def map_points() -> np.ndarray:
    scene = make_urban_scene(seed=4, size_m=80.0)
    lidar = SpinningLidar(beams=16, horizontal_resolution_deg=1.0, max_range=50.0)
    return make_map(scene, scene.random_sensor_poses(4, seed=3), lidar, voxel_size=0.2)


@pytest.mark.parametrize("implementation", ["open3d", "torch"])
def test_tiles_with_their_margin_equal_the_whole_map(map_points, implementation):
    registrator = Registrator(**FAST, **{"fpfh.implementation": implementation})
    backend = registrator.backend
    assert backend.describe_margin == pytest.approx(2 * 1.5 + 1.0)
    tiled = describe_map(map_points, registrator, tile_size=25.0)       # 4 x 4 tiles over the map
    whole = describe_map(map_points, registrator, tile_size=1000.0)     # one tile: no piece boundary
    assert len(tiled) == len(whole) > 5000
    torch.testing.assert_close(tiled.points, whole.points, rtol=0, atol=0)
    # Every row: the same histogram, including rows next to a tile edge (their context crossed it).
    assert tiled.codes.dtype == torch.uint8                 # normalised FPFH: in [0, 1]
    assert torch.equal(tiled.codes, whole.codes)
    # ... and the same as describing the cloud in one call (the backend's own describe).
    shifted = np.c_[map_points[:, :3].astype(np.float64) - tiled.centre, map_points[:, 3]]
    direct = backend.dense_features(backend.dense_voxels(torch.from_numpy(shifted)))
    # 8-bit codes: each element within half a step (0.5 / 255) before the rows are renormalised.
    torch.testing.assert_close(tiled.features(), direct, rtol=0, atol=4e-3)
    cosine = (tiled.features() * direct).sum(dim=1)
    assert float(cosine[direct.norm(dim=1) > 0].min()) > 0.9999


def test_tile_size_must_exceed_the_margin(map_points):
    with pytest.raises(ValueError, match="twice the describe margin"):
        describe_map(map_points, Registrator(**FAST), tile_size=6.0)


def test_a_backend_without_a_margin_describes_submap_by_submap(map_points):
    registrator = Registrator(**FAST, **{"fpfh.max_range": 500.0})
    assert registrator.backend.describe_margin is None
    with pytest.raises(ValueError, match="cannot describe a map piece by piece"):
        describe_map(map_points, registrator)
    built = build_map(map_points, SETTINGS, registrator)
    assert built.description is None and all(s.rows is None for s in built.submaps)
    assert built.descriptors_of(built.submaps[0]) is built.submaps[0].descriptors


def test_submaps_hold_what_describing_each_alone_gives_away_from_their_borders(map_points):
    # torch voxels: one grid (multiples of the voxel in the map frame) for the whole map and for
    # a submap alone, so both describe the same dense points.
    registrator = Registrator(**FAST, **{"fpfh.implementation": "torch"})
    backend, margin = registrator.backend, registrator.backend.describe_margin
    built = build_map(map_points, SETTINGS, registrator)
    assert built.description is not None and len(built.submaps) >= 4
    reduced = voxel_downsample(map_points, SETTINGS.voxel_size)
    # Each part of the map is described once: the description has one row per dense point of
    # the map, while the submaps together index about (40 / 20)^2 = 4 times as many.
    assert len(built.description) == len(backend.dense_voxels(torch.from_numpy(reduced)))
    assert sum(s.rows.size for s in built.submaps) > 2.5 * len(built.description)
    interior_rows, border_cosines = 0, []
    centre = built.description.centre
    # A submap alone: its points of the downsampled map, in the frame the description uses (the
    # same float64 arithmetic, so that only the missing context can differ).
    alone_rows = submap_rows(reduced[:, :2].astype(np.float64), [s.bounds for s in built.submaps])
    for submap, rows in zip(built.submaps, alone_rows):
        full = built.descriptors_of(submap)
        alone_points = np.c_[reduced[rows, :3].astype(np.float64) - centre, reduced[rows, 3]]
        # No copy of the tile's points: its count, and rows into the description.
        assert submap.points is None and len(rows) == submap.num_points
        alone = backend.dense_voxels(torch.from_numpy(alone_points)) + torch.from_numpy(centre)
        alone_features = backend.dense_features(alone - torch.from_numpy(centre))
        mine = full.extras["dense_points"].to(torch.float64) + torch.from_numpy(submap.origin)
        # Match the dense points of both (the same voxels: equal to float32 rounding).
        distance, index = torch.cdist(mine, alone).min(dim=1)
        x0, y0, x1, y1 = submap.bounds
        inside = ((mine[:, 0] > x0 + margin) & (mine[:, 0] < x1 - margin)
                  & (mine[:, 1] > y0 + margin) & (mine[:, 1] < y1 - margin))
        assert inside.any()
        assert float(distance[inside].max()) < 1e-3
        torch.testing.assert_close(full.extras["dense_features"][inside], alone_features[index[inside]],
                                   rtol=0, atol=4e-3)     # the description's 8-bit codes
        interior_rows += int(inside.sum())
        edge = ~inside & (distance < 1e-3)
        cosine = (full.extras["dense_features"][edge] * alone_features[index[edge]]).sum(dim=1)
        border_cosines.append(cosine)
        # Superpoints are rows of the dense points (FPS over the submap's own rows).
        assert full.points.shape[0] == min(256, full.extras["dense_points"].shape[0])
        torch.testing.assert_close(full.points, full.extras["dense_points"][torch.from_numpy(submap.superpoints)])
    assert interior_rows > 2000
    # At a submap's border its own describe misses the neighbours beyond the edge: the stated
    # tolerance there is a median cosine of at least 0.9 between the two (most border rows see
    # enough of their neighbourhood inside).
    cosines = torch.cat(border_cosines)
    assert float(cosines.median()) >= 0.9
    assert float(cosines.min()) < 0.99      # and they do differ: the map's context is used


def test_registration_against_a_submap_is_the_same_either_way(map_points):
    from dataclasses import replace

    from cvsd_ros.prior_map import map_fingerprint

    once = Registrator(**FAST)
    per_submap = replace(SETTINGS, describe="per_submap")          # the same recipe, submap by submap
    a, b = build_map(map_points, SETTINGS, once), build_map(map_points, per_submap, once)
    assert a.description is not None and b.description is None and b.described
    assert map_fingerprint(map_points, SETTINGS) != map_fingerprint(map_points, per_submap)  # other cache key
    centre = a.submaps[len(a.submaps) // 2]
    twin = next(s for s in b.submaps if s.bounds == centre.bounds)
    query = twin.points[np.linalg.norm(twin.points[:, :2], axis=1) < 15.0].copy()
    angle = np.deg2rad(30.0)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    query[:, :3] = query[:, :3] @ rotation.T + np.array([2.0, -1.0, 0.0])
    expected = np.eye(4)
    expected[:3, :3] = rotation.T
    expected[:3, 3] = -rotation.T @ np.array([2.0, -1.0, 0.0])
    for prepared, submap in ((a, centre), (b, twin)):
        result = once.register(query, prepared.descriptors_of(submap), verify_pose=False)
        assert np.linalg.norm(result.transform[:3, 3] - expected[:3, 3]) < 0.1
        cos = (np.trace(result.transform[:3, :3].T @ expected[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.5


def test_footprint_rows_and_counts_are_those_of_a_mask_per_footprint():
    """submap_rows / submap_counts (one sort over footprint cells) against the rule they state,
    written as one mask per footprint: half-open [x0, x1) x [y0, y1), closed at the far edge for
    footprints reaching the largest x1 / y1. Points lie exactly on inner edges, on the last edge,
    between it and `far`, and beyond `far`; the footprints overlap."""
    from cvsd_ros.prior_map import submap_counts

    bounds = [(0.0, 0.0, 12.0, 10.0), (8.0, 0.0, 20.0, 10.0), (0.0, 6.0, 12.0, 16.0), (8.0, 6.0, 20.0, 16.0)]
    grid = np.arange(-2.0, 24.0, 0.5)   # steps of 0.5 m: every edge and the far edge are on it
    xy = np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1).reshape(-1, 2)
    far = np.array([21.0, 16.5])

    def mask(x0, y0, x1, y1):
        def axis(v, lo, hi, last, far_edge):
            return (v >= lo) & ((v < hi) | ((hi == last) & (v <= far_edge)))
        return axis(xy[:, 0], x0, x1, 20.0, far[0]) & axis(xy[:, 1], y0, y1, 16.0, far[1])

    expected = [np.flatnonzero(mask(*b)) for b in bounds]
    rows = submap_rows(xy, bounds, far)
    assert all(np.array_equal(np.sort(r), e) for r, e in zip(rows, expected))
    assert submap_counts(xy, bounds, far) == [len(e) for e in expected]
    # By hand for the first footprint: x in 0..11.5 (24 values), y in 0..9.5 (20 values).
    assert len(expected[0]) == 24 * 20
    # The last one reaches both far edges: x in 8..21 (27 values), y in 6..16.5 (22 values).
    assert len(expected[3]) == 27 * 22
