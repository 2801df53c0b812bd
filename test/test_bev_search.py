"""cvsd_ros.bev_search: where in a map a scan's vertical structure fits.

Expectations are known poses: a simulated town's sensor poses, and KITTI's official relative pose
between two real scans (the map is scan 0 moved by a known rigid motion, the query is scan 1 in
its own frame), so the position to find is computed here, not by the code under test.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cvsd_ros.bev_search import BevIndex, BevSettings, fft_size, structure_grid
from test_relocalizer import live_poses, live_query, yaw_transform


def test_structure_grid_marks_structure_ground_and_unknown():
    xyz = torch.tensor([[0.5, 0.5, 0.0], [0.5, 0.5, 2.0],     # cell (0, 0): spans 2 m -> structure
                        [1.5, 0.5, 0.0], [1.6, 0.4, 0.3],     # cell (0, 1): spans 0.3 m -> ground
                        [5.0, 5.0, 9.0]], dtype=torch.float64)  # outside the 2 x 3 grid
    image = structure_grid(xyz, (0.0, 0.0), (2, 3), 1.0, min_span=1.0)
    assert image.tolist() == [[1.0, -1.0, 0.0], [0.0, 0.0, 0.0]]


def test_fft_size_is_the_next_size_with_factors_two_three_five():
    # 97 and 582 = 2 x 3 x 97 are slow FFT sizes; 100 = 2^2 5^2 and 600 = 2^3 3 5^2 are not.
    assert [fft_size(n) for n in (1, 7, 97, 582, 600, 1025)] == [1, 8, 100, 600, 600, 1080]


def test_score_image_counts_structure_hits_minus_ground_hits_at_every_heading():
    # The FFT correlation against the score written out: for the sensor in cell q at heading
    # yaw, the query's structure cells rotated by yaw and moved to q, each scoring the map
    # image's value there (+1 structure, -1 ground, 0 unknown), less free_weight for each of the
    # query's ground cells that lands on map structure; best over headings.
    rng = np.random.default_rng(4)
    settings = BevSettings(cell=2.0, radius=12.0, yaw_step_deg=30.0, free_weight=0.5)
    ground = np.c_[rng.uniform(0, 60, (4000, 2)), rng.normal(0, 0.05, 4000)]
    posts = np.concatenate([np.c_[np.full((20, 2), xy) + rng.normal(0, 0.2, (20, 2)), np.linspace(0, 3, 20)]
                            for xy in rng.uniform(5, 55, (25, 2))])
    index = BevIndex(np.concatenate([ground, posts]), settings)
    query = np.concatenate([ground[:800] - [30, 30, 0], posts[:200] - [30, 30, 0]])
    # On the centres of the 0.5 m columns the kernels are built from, so that summarising each
    # column by its lowest and highest point moves nothing.
    query[:, :2] = (np.floor(query[:, :2] / 0.5) + 0.5) * 0.5
    best, _, _ = index.score_image(query)
    image = index.image.numpy()
    half = index.kernel_cells // 2
    near = query[np.hypot(query[:, 0], query[:, 1]) <= settings.radius]
    for row, col in [(30, 30), (21, 40), (35, 18), (half, half)]:
        expected = -np.inf
        for yaw in np.arange(0.0, 2 * np.pi, np.radians(settings.yaw_step_deg)):
            c, s = np.cos(yaw), np.sin(yaw)
            x, y = c * near[:, 0] - s * near[:, 1], s * near[:, 0] + c * near[:, 1]
            cells: dict[tuple[int, int], list[float]] = {}
            for i, j, z in zip(np.floor(y / 2.0 + half + 0.5).astype(int), np.floor(x / 2.0 + half + 0.5).astype(int),
                               near[:, 2]):
                cells.setdefault((i, j), []).append(z)
            total = 0.0
            for (i, j), zs in cells.items():
                r, k = row - half + i, col - half + j
                if not (0 <= r < image.shape[0] and 0 <= k < image.shape[1]):
                    continue
                if max(zs) - min(zs) > settings.min_span:
                    total += image[r, k]
                elif image[r, k] > 0:
                    total -= settings.free_weight
            expected = max(expected, total)
        assert float(best[row, col]) == pytest.approx(expected, abs=1e-3), (row, col)


def test_narrow_scans_are_searched_at_the_finer_heading_step():
    settings = BevSettings(yaw_step_deg=6.0, narrow_yaw_step_deg=3.0, narrow_azimuth_deg=180.0)
    index = BevIndex(np.random.default_rng(0).uniform(0, 100, (2000, 3)), settings)
    azimuth = np.radians(np.r_[np.linspace(-35, 35, 500), np.linspace(-180, 180, 500)])
    cone = np.c_[10 * np.cos(azimuth[:500]), 10 * np.sin(azimuth[:500]), np.zeros(500)]
    ring = np.c_[10 * np.cos(azimuth[500:]), 10 * np.sin(azimuth[500:]), np.zeros(500)]
    assert len(index.headings(cone)) == 120 and len(index.headings(ring)) == 60


def test_heading_scores_are_the_fft_scores_of_that_cell():
    rng = np.random.default_rng(5)
    posts = np.concatenate([np.c_[np.full((20, 2), xy) + rng.normal(0, 0.2, (20, 2)), np.linspace(0, 3, 20)]
                            for xy in rng.uniform(5, 55, (25, 2))])
    ground = np.c_[rng.uniform(0, 60, (4000, 2)), rng.normal(0, 0.05, 4000)]
    index = BevIndex(np.concatenate([ground, posts]), BevSettings(cell=2.0, radius=12.0, yaw_step_deg=30.0))
    query = np.concatenate([ground[:800] - [30, 30, 0], posts[:200] - [30, 30, 0]])
    structure, free, yaws = index._kernels(query)
    best, best_yaw, _ = index.score_image(query)
    for row, col in [(30, 30), (21, 40)]:
        per_heading = index.heading_scores(row, col, structure, free)
        assert float(per_heading.max()) == pytest.approx(float(best[row, col]), abs=1e-3)
        assert int(per_heading.argmax()) == int(best_yaw[row, col])


def test_a_simulated_scan_is_placed_in_a_larger_town():
    from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene, simulate_scan

    scene = make_urban_scene(seed=5, size_m=160.0)
    lidar = SpinningLidar(beams=32, horizontal_resolution_deg=0.5, max_range=50.0)
    poses = scene.random_sensor_poses(14, seed=3)
    town = make_map(scene, poses[:10], lidar, voxel_size=0.4)
    index = BevIndex(town, BevSettings(radius=40.0))
    errors = []
    for k, T in enumerate(poses[10:]):
        scan = simulate_scan(scene, lidar, T, seed=k)       # a live scan, not a crop of the map
        best = index.locate(scan[np.linalg.norm(scan[:, :2], axis=1) < 40.0])[0]
        errors.append(math.hypot(best.x - T[0, 3], best.y - T[1, 3]))
    # Cells are 2 m: the right place is found to a few metres; a wrong one is tens of metres off.
    assert sum(e < 4.0 for e in errors) >= 3, errors


def test_a_real_kitti_scan_is_placed_against_another_real_scan(shared_data):
    from cvsd_model.io import load_kitti_pairs, read_points

    pair = next(p for p in load_kitti_pairs(shared_data / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
                if p.kind == "official" and (p.target_frame, p.source_frame) == (0, 1))
    scan0, scan1 = read_points(pair.tgt), read_points(pair.src)
    # The map: scan 0 moved by a known motion; the query's truth is that motion times T_0_1.
    motion = yaw_transform(120.0, -35.0, 3.0, 2.1)
    world = scan0.copy()
    world[:, :3] = scan0[:, :3] @ motion[:3, :3].T + motion[:3, 3]
    truth = motion @ pair.T_tgt_src
    rng = np.random.default_rng(0)
    index = BevIndex(world, BevSettings(radius=40.0))
    found = index.locate(scan1[rng.random(len(scan1)) < 0.5])   # half the query points
    assert math.hypot(found[0].x - truth[0, 3], found[0].y - truth[1, 3]) < 3.0
    heading = math.atan2(truth[1, 0], truth[0, 0])
    assert abs(math.remainder(found[0].yaw - heading, 2 * math.pi)) < math.radians(10.0)
    # The other places are at least peak_separation away from the first (extra headings of a
    # place share its position).
    others = [c for c in found[1:] if (c.x, c.y) != (found[0].x, found[0].y)]
    assert others and all(math.hypot(c.x - found[0].x, c.y - found[0].y) >= index.peak_separation for c in others)
    assert index.peak_separation == 30.0


def test_settings_are_validated():
    with pytest.raises(ValueError, match="cell"):
        BevSettings(cell=0.0)
    with pytest.raises(ValueError, match="radius"):
        BevSettings(radius=1.0, cell=2.0)
    with pytest.raises(ValueError, match="finite points"):
        BevIndex(np.full((10, 3), np.nan))


def test_relocalizer_starts_the_fine_stage_at_places_and_at_the_odometry_prediction():
    """Product recipe (fine stage on): two towns 100 m apart in 50 m tiles. The global query is
    answered from a BEV place; the next one, with odometry, from the prediction, registering
    nothing (both confident and right)."""
    from cvsd_model.config import load_config
    from cvsd_model.registration import Registrator
    from cvsd_ros.relocalizer import MapSettings, QueryJob, Relocalizer
    from test_relocalizer import make_town_map, pose_errors

    recipe = load_config(Path(__file__).resolve().parents[1] / "config" / "relocalization.yaml",
                         **{"matching.num_superpoints": 1024, "fpfh.voxel_size": 0.5})
    assert recipe.fine.enabled
    town_a = make_town_map(seed=3)
    town_b = make_town_map(seed=4, offset=(100.0, 0.0))
    class CountingRegistrator(Registrator):
        roles: list = []

        def describe(self, points, role="map"):
            self.roles.append(role)
            return super().describe(points, role=role)

    registrator = CountingRegistrator(recipe)
    relocalizer = Relocalizer(registrator, MapSettings(0.3, 50.0, 0.0, 200), min_confidence=0.9,
                              screen_keep=3, place_search=BevSettings(radius=30.0, peak_separation=15.0))
    relocalizer.load_map(np.vstack([town_a, town_b]))
    # A robot in town B (live VLP-16 scans, not the 32-beam mapper's), moving 1 m between scans.
    T_map_odom = live_poses(1, seed=23, town_seed=4)[0]
    T_map_odom[0, 3] += 100.0
    odometry = [np.eye(4), yaw_transform(1.0, 0.0, 0.0, 0.05)]
    results = []
    for T_odom_base in odometry:
        T_true = T_map_odom @ T_odom_base
        query = live_query(T_true, seed=len(results), town_seed=4, offset=(100.0, 0.0))
        results.append(relocalizer.localize(QueryJob(query, T_odom_base=T_odom_base)))
        rte, rre = pose_errors(results[-1].T_map_base, T_true)
        assert results[-1].accepted and rte < 0.3 and rre < 1.0, (rte, rre, results[-1].confidence)
    assert [r.search.reason for r in results] == ["global", "tracking"]
    assert results[1].submaps_searched == 1 and results[1].result.verification.evidence.agreement > 0.8
    # A confident start settles the query: it is never described (FPFH) nor registered.
    for r in results:
        assert set(r.timings) == {"starts", "fine_starts"}, r.timings
        assert sum(r.timings.values()) <= r.registration_seconds + 1e-6
    assert "source" not in registrator.roles
    # A backend whose fine points come only with its descriptors (cvsd) is described once.
    CountingRegistrator.fine_source = lambda self, points: None
    T_odom_base = yaw_transform(2.0, 0.0, 0.0, 0.1)
    query = live_query(T_map_odom @ T_odom_base, seed=7, town_seed=4, offset=(100.0, 0.0))
    loc = relocalizer.localize(QueryJob(query, T_odom_base=T_odom_base))
    assert loc.accepted and pose_errors(loc.T_map_base, T_map_odom @ T_odom_base)[0] < 0.3
    assert registrator.roles.count("source") == 1
