"""cvsd_model.sim: ray-cast scans against geometry whose distances are known in closed form."""
import math
import time

import numpy as np
import pytest

pytest.importorskip("open3d")

from cvsd_model.sim import (LABELS, Scene, SolidStateLidar, SpinningLidar, SurfaceMesh, make_map,
                            make_urban_scene, rectangle_mesh, simulate_scan, sphere_mesh,
                            voxel_downsample_with_intensity)

# Tests share two cores with other work: one ray-casting thread keeps them polite.
THREADS = 1


def _pose(yaw_deg=0.0, xyz=(0.0, 0.0, 0.0)):
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = xyz
    return T


def _to_world(points, T):
    return points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def _upright(info):
    """Returns off buildings, cars, poles, trees: structure that pins down horizontal motion."""
    flat = [LABELS.index(name) for name in ("ground", "sidewalk", "marking")]
    return ~np.isin(info["label"], flat)


@pytest.fixture(scope="module")
def town():
    return make_urban_scene(seed=11)


@pytest.fixture(scope="module")
def wall_scene():
    """A single 400 m x 400 m wall in the plane x = 10, reflectivity 0.6."""
    wall = rectangle_mesh((10.0, -200.0, -200.0), (0.0, 400.0, 0.0), (0.0, 0.0, 400.0))
    return Scene.from_meshes([SurfaceMesh(*wall, reflectivity=0.6, label="wall")])


def test_wall_ranges_and_intensity_are_analytic(wall_scene):
    lidar = SpinningLidar(beams=16, range_noise_std=0.0, max_range=100.0, horizontal_resolution_deg=1.0)
    points, info = simulate_scan(wall_scene, lidar, np.eye(4), return_info=True, num_threads=THREADS)
    # a ray (elevation e, azimuth a) meets x = 10 at range 10 / (cos e cos a)
    elevation = np.radians(lidar.elevations_deg)[:, None]
    azimuth = np.radians(np.arange(360.0))[None, :]
    forward = (np.cos(elevation) * np.cos(azimuth)).ravel()
    reachable = forward > 10.0 / 100.0
    assert len(points) == reachable.sum()
    np.testing.assert_allclose(points[:, 0], 10.0, atol=2e-4)
    np.testing.assert_allclose(np.sort(info["true_range"]), np.sort(10.0 / forward[reachable]), rtol=1e-5)
    # Lambertian intensity: reflectivity times the cosine to the wall normal (+x)
    cos_incidence = points[:, 0] / np.linalg.norm(points[:, :3], axis=1)
    np.testing.assert_allclose(points[:, 3], 0.6 * cos_incidence, atol=1e-5)
    assert set(info["label"].tolist()) == {LABELS.index("wall")}


def test_ground_returns_sit_at_minus_sensor_height():
    ground = rectangle_mesh((-500.0, -500.0, 0.0), (1000.0, 0.0, 0.0), (0.0, 1000.0, 0.0))
    scene = Scene.from_meshes([SurfaceMesh(*ground, reflectivity=0.1, label="ground")])
    lidar = SpinningLidar(beams=32, range_noise_std=0.0, max_range=80.0)
    points, info = simulate_scan(scene, lidar, _pose(37.0, (3.0, -4.0, 2.0)), return_info=True,
                                 num_threads=THREADS)
    np.testing.assert_allclose(points[:, 2], -2.0, atol=1e-4)
    # beams below the horizon whose ground hit 2 / sin(-e) lies within max range
    down = -np.radians(lidar.elevations_deg)
    reaching = (down > 0) & (2.0 / np.sin(np.maximum(down, 1e-9)) <= 80.0)
    assert len(points) == reaching.sum() * lidar.columns
    assert sorted(np.unique(info["ring"])) == list(np.flatnonzero(reaching))


@pytest.mark.parametrize("beams", [16, 64])
def test_beam_count_gives_that_many_elevation_rings(town, beams):
    lidar = SpinningLidar(beams=beams)
    T = town.random_sensor_poses(1, seed=3)[0]
    points = simulate_scan(town, lidar, T, seed=1, num_threads=THREADS)
    elevation = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    ordered = np.sort(elevation)
    # Range noise moves a point along its ray, so each ring keeps one elevation; rings are
    # separated by the beam spacing (>= 0.4 deg), noise in elevation is float32 round-off.
    rings = 1 + int((np.diff(ordered) > 0.1).sum())
    assert rings == beams
    top, bottom = lidar.vertical_fov_deg
    assert abs(ordered[-1] - top) < 0.01 and abs(ordered[0] - bottom) < 0.01


def test_same_seed_same_scan_other_seed_other_noise(town):
    lidar = SpinningLidar(beams=32, range_noise_std=0.03)
    T = town.random_sensor_poses(1, seed=5)[0]
    a, info_a = simulate_scan(town, lidar, T, seed=42, return_info=True, num_threads=THREADS)
    b = simulate_scan(town, lidar, T, seed=42, num_threads=THREADS)
    c, info_c = simulate_scan(town, lidar, T, seed=43, return_info=True, num_threads=THREADS)
    np.testing.assert_array_equal(a, b)
    assert len(a) == len(c) and not np.array_equal(a, c)
    np.testing.assert_array_equal(info_a["true_range"], info_c["true_range"])
    residual = np.linalg.norm(a[:, :3], axis=1) - info_a["true_range"]
    assert abs(residual.mean()) < 0.002
    assert abs(residual.std() - 0.03) < 0.0015
    assert make_urban_scene(seed=11).triangles.shape == town.triangles.shape
    np.testing.assert_array_equal(make_urban_scene(seed=11).vertices, town.vertices)
    assert not np.array_equal(make_urban_scene(seed=12).vertices[:100], town.vertices[:100])


def test_sensor_frame_scan_lands_on_world_geometry(town):
    sigma = 0.02
    lidar = SpinningLidar(beams=32, range_noise_std=sigma)
    T = town.random_sensor_poses(1, seed=8)[0]
    scan, info = simulate_scan(town, lidar, T, seed=0, return_info=True, num_threads=THREADS)
    on_surface = town.distance_to_surface(_to_world(scan, T), num_threads=THREADS)
    # noise is along the ray, so the distance to the surface is |N(0, sigma)| * cos(incidence)
    assert np.median(on_surface) < 0.6745 * sigma * 1.05
    assert np.quantile(on_surface, 0.99) < 3 * sigma
    # a sensor-frame cloud read with the wrong pose does not fit (judged on upright structure:
    # a horizontal shift leaves ground points on the ground)
    upright = _upright(info)
    wrong = T @ _pose(3.0, (0.5, 0.0, 0.0))
    assert np.median(town.distance_to_surface(_to_world(scan[upright], wrong), num_threads=THREADS)) > 0.1


def test_scan_sits_on_a_map_built_from_other_poses(town):
    from scipy.spatial import cKDTree

    sigma = 0.02
    lidar = SpinningLidar(beams=64, range_noise_std=sigma)
    T = town.random_sensor_poses(1, seed=21)[0]
    # the map: three drives past the same spot, displaced along and across the street
    map_poses = [T @ _pose(d_yaw, (dx, dy, 0.0))
                 for d_yaw, dx, dy in [(4, -3, 0.5), (-6, 3, -0.5), (180, 1, 1)]]
    world_map = make_map(town, map_poses, lidar, voxel_size=0.05, seed=100, num_threads=THREADS)
    assert np.median(town.distance_to_surface(world_map, num_threads=THREADS)) < sigma
    scan, info = simulate_scan(town, lidar, T, seed=0, return_info=True, num_threads=THREADS)
    tree = cKDTree(world_map[:, :3])
    near = np.linalg.norm(scan[:, :3], axis=1) < 30.0  # where the map is dense
    gap = np.median(tree.query(_to_world(scan[near], T))[0])
    assert gap < 3 * sigma
    upright = near & _upright(info)
    assert upright.sum() > 1000
    fit = np.median(tree.query(_to_world(scan[upright], T))[0])
    shifted = np.median(tree.query(_to_world(scan[upright], T @ _pose(2.0, (0.4, 0.3, 0.0))))[0])
    assert fit < 3 * sigma and shifted > 3 * fit


def test_solid_state_rosette_covers_its_field_of_view():
    dome = Scene.from_meshes([SurfaceMesh(*sphere_mesh((0, 0, 0), 50.0, 16, 32), 0.5, "wall")])

    def coverage(lidar):
        points = simulate_scan(dome, lidar, np.eye(4), num_threads=THREADS)
        assert len(points) == lidar.num_rays  # the dome catches every ray
        d = points[:, :3] / np.linalg.norm(points[:, :3], axis=1, keepdims=True)
        off_axis = np.degrees(np.arccos(np.clip(d[:, 0], -1.0, 1.0)))
        assert off_axis.max() <= lidar.fov_deg / 2 + 1e-3
        # 1 deg cells on the (off-axis angle, direction) disc, counted inside fov/2 - 2 deg
        around = np.arctan2(d[:, 2], d[:, 1])
        u, v = off_axis * np.cos(around), off_axis * np.sin(around)
        half = lidar.fov_deg / 2
        cells = {(int(math.floor(a)), int(math.floor(b))) for a, b in zip(u, v)}
        grid = np.arange(-math.ceil(half), math.ceil(half))
        inner = [(a, b) for a in grid for b in grid if math.hypot(a + 0.5, b + 0.5) < half - 2.0]
        return sum(cell in cells for cell in inner) / len(inner), d

    short, frame0 = coverage(SolidStateLidar(integration_time_s=0.1, range_noise_std=0.0))
    long, _ = coverage(SolidStateLidar(integration_time_s=1.0, range_noise_std=0.0))
    assert long > 0.98  # accumulating the non-repetitive pattern fills the disc
    assert short < 0.6 < long
    # the next 0.1 s frame traces new directions, not the same petals again
    _, frame1 = coverage(SolidStateLidar(integration_time_s=0.1, start_time_s=0.1, range_noise_std=0.0))
    assert np.abs(frame1 - frame0).max() > 0.1


def test_random_poses_are_in_free_space_and_prior_map_is_on_surfaces(town):
    poses = town.random_sensor_poses(20, seed=2)
    clearance = town.distance_to_surface(poses[:, :3, 3], num_threads=THREADS)
    assert clearance.min() > 1.0  # nothing within a metre of the sensor (ground is 1.8 m below)
    dense = town.as_point_cloud(voxel_size=0.5)
    assert np.median(town.distance_to_surface(dense, num_threads=THREADS)) < 0.01
    # intensity is the surface reflectivity; only voxels straddling two surfaces mix values
    exact = np.isin(dense[:, 3], town.triangle_reflectivity)
    assert exact.mean() > 0.9
    assert town.triangle_reflectivity.min() <= dense[:, 3].min()
    assert dense[:, 3].max() <= town.triangle_reflectivity.max()


def test_a_64_beam_scan_takes_well_under_a_second(town):
    lidar = SpinningLidar.hdl64e()
    T = town.random_sensor_poses(1, seed=9)[0]
    simulate_scan(town, lidar, T, num_threads=THREADS)  # the first cast builds the BVH
    best = float("inf")
    for seed in range(3):
        start = time.perf_counter()
        points = simulate_scan(town, lidar, T, seed=seed, num_threads=THREADS)
        best = min(best, time.perf_counter() - start)
    assert len(points) > 50_000
    assert best < 0.5


def test_bad_sensor_settings_and_poses_are_rejected(wall_scene):
    with pytest.raises(ValueError, match="pass vertical_fov_deg"):
        SpinningLidar(beams=20)
    assert SpinningLidar(beams=20, vertical_fov_deg=(10.0, -10.0)).beams == 20
    with pytest.raises(ValueError, match="min_range"):
        SpinningLidar(beams=16, min_range=5.0, max_range=2.0)
    with pytest.raises(ValueError, match="fov_deg"):
        SolidStateLidar(fov_deg=200.0)
    with pytest.raises(ValueError, match="4x4"):
        simulate_scan(wall_scene, SpinningLidar(beams=16), np.eye(3))
    squashed = np.diag([1.0, 2.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="orthonormal"):
        simulate_scan(wall_scene, SpinningLidar(beams=16), squashed)


def test_voxel_downsample_averages_points_sharing_a_voxel():
    cloud = np.array([[0.1, 0.1, 0.1, 1.0], [0.2, 0.3, 0.4, 3.0], [1.5, 0.0, 0.0, 5.0]])
    merged = voxel_downsample_with_intensity(cloud, 1.0)
    np.testing.assert_allclose(merged, [[0.15, 0.2, 0.25, 2.0], [1.5, 0.0, 0.0, 5.0]], rtol=1e-6)


def test_dropout_and_intensity_scale(wall_scene):
    full = SpinningLidar(beams=16, range_noise_std=0.0)
    thinned = SpinningLidar(beams=16, range_noise_std=0.0, dropout_probability=0.5, intensity_scale=255.0)
    a = simulate_scan(wall_scene, full, np.eye(4), num_threads=THREADS)
    b = simulate_scan(wall_scene, thinned, np.eye(4), num_threads=THREADS)
    assert abs(len(b) / len(a) - 0.5) < 0.03
    assert 0.6 * 255.0 * 0.9 < b[:, 3].max() <= 0.6 * 255.0  # head-on return, Ouster-like scale
