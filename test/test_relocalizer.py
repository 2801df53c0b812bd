"""cvsd_ros.relocalizer: map tiling, priors, covariance, gating and the latest-wins worker.

Scenes come from cvsd_model.sim (ray-cast town, exact ground truth). The map is a 32-beam
sensor's drive through the town; a query is a live scan of another sensor (a VLP-16) ray-cast at
a pose that drive never visited, at any heading, so the expected answer (the pose it was cast
from) is known independently of the registration code and the scan does not fit its map by
construction. `crop_query` (map points around a pose) stays as a labelled variant only.
Registration runs the node's default recipe (config/relocalization.yaml).
"""
from __future__ import annotations

import functools
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cvsd_model.config import load_config
from cvsd_model.geometry import weighted_kabsch
from cvsd_model.registration import Registrator
from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene, simulate_scan
from cvsd_model.sim.scenarios import unvisited_poses
from cvsd_ros.relocalizer import (
    MAX_VARIANCE,
    MapSettings,
    QueryJob,
    Relocalizer,
    SearchBudget,
    build_map,
    pose_covariance,
    split_into_submaps,
    voxel_downsample,
)
from cvsd_ros.tracking import Hint, SearchRegion

# A search budget no test of the search's outcome reaches, even on a loaded machine.
UNHURRIED = SearchBudget(max_seconds=120.0)

# A reduced paper recipe (no fine stage, no pose verification) for tests of map handling and
# worker mechanics that need a registration, not an accurate one.
FAST_RECIPE = {
    "ransac.num_hypotheses": 3000,
    "matching.num_superpoints": 1024,
    "matching.top_k": 384,
    "fpfh.voxel_size": 0.5,
}
#: The node's default recipe: what relocalizes live scans of another sensor.
PRODUCT_RECIPE = load_config(Path(__file__).resolve().parents[1] / "config" / "relocalization.yaml")
ONE_SUBMAP = MapSettings(voxel_size=0.3, submap_size=0.0, submap_overlap=0.0, min_submap_points=200)
TOWN_SEED = 3


def yaw_transform(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, z]
    return T


@functools.lru_cache(maxsize=8)
def town_scene(seed: int = TOWN_SEED):
    return make_urban_scene(seed=seed, size_m=40.0)


def town_drive(scene) -> np.ndarray:
    """The mapping drive: six street poses (the 32-beam mapper stood only here)."""
    return scene.random_sensor_poses(6, seed=11)


def make_town_map(seed: int = TOWN_SEED, offset=(0.0, 0.0)) -> np.ndarray:
    """A 40 m simulated town mapped by a 32-beam sensor from six drive poses, shifted by `offset` in XY."""
    scene = town_scene(seed)
    lidar = SpinningLidar(beams=32, horizontal_resolution_deg=0.5, max_range=40.0)
    cloud = make_map(scene, town_drive(scene), lidar, voxel_size=0.3)
    cloud[:, 0] += offset[0]
    cloud[:, 1] += offset[1]
    return cloud


def live_poses(count: int, seed: int, town_seed: int = TOWN_SEED) -> np.ndarray:
    """Street poses of the town the drive never visited (>= 3 m away), at any heading, in its
    middle (|x| <= 10 m of the 40 m town: the map holds most of what the scan sees)."""
    scene = town_scene(town_seed)
    return unvisited_poses(scene, town_drive(scene), count, seed, min_distance=3.0, x_range=(-10.0, 10.0))


def live_query(T_map_sensor: np.ndarray, seed: int = 0, town_seed: int = TOWN_SEED, offset=(0.0, 0.0),
               beams: int = 16) -> np.ndarray:
    """A live scan (sensor frame) of a `beams`-beam LiDAR (VLP-16 by default, not the 32-beam
    mapper) at T_map_sensor in the town shifted by `offset`."""
    T = np.asarray(T_map_sensor, dtype=np.float64).copy()
    T[:2, 3] -= offset
    return simulate_scan(town_scene(town_seed), SpinningLidar(beams=beams), T, seed=seed)


def crop_query(map_points: np.ndarray, T_map_query: np.ndarray, radius: float = 30.0, seed: int = 0) -> np.ndarray:
    """Labelled variant, not a relocalization query: map points within `radius` (XY) of the
    sensor, in the sensor frame, 2 cm noise (it fits its map by construction)."""
    rng = np.random.default_rng(seed)
    near = map_points[np.linalg.norm(map_points[:, :2] - T_map_query[:2, 3], axis=1) < radius]
    local = (near[:, :3].astype(np.float64) - T_map_query[:3, 3]) @ T_map_query[:3, :3]
    local += rng.normal(0.0, 0.02, local.shape)
    return np.c_[local, near[:, 3]].astype(np.float32)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    translation = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    cos = (np.trace(T_est[:3, :3].T @ T_true[:3, :3]) - 1) / 2
    return translation, math.degrees(math.acos(np.clip(cos, -1, 1)))


@pytest.fixture(scope="module")
def town() -> np.ndarray:
    return make_town_map()


@pytest.fixture(scope="module")
def registrator() -> Registrator:
    return Registrator(PRODUCT_RECIPE)


class CountingRegistrator(Registrator):
    """The real Registrator, counting describe calls and optionally holding `register` until
    `gate` is set (to make a registration as slow as a test needs)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.describe_calls = 0
        self.gate = threading.Event()
        self.gate.set()
        self.started = threading.Semaphore(0)

    def describe(self, points, **kwargs):
        self.describe_calls += 1
        return super().describe(points, **kwargs)

    def register(self, source, target, **kwargs):
        self.started.release()
        assert self.gate.wait(30), "test gate never opened"
        return super().register(source, target, **kwargs)


# ----------------------------------------------------------------------------- map handling


def test_voxel_downsample_averages_each_occupied_voxel():
    points = np.array([
        [0.1, 0.1, 0.1, 1.0], [0.3, 0.5, 0.7, 3.0],   # voxel (0, 0, 0)
        [1.5, 0.2, 0.2, 5.0],                          # voxel (1, 0, 0)
        [-0.5, 0.0, 0.0, 7.0],                         # voxel (-1, 0, 0)
    ], dtype=np.float32)
    out = voxel_downsample(points, 1.0)
    rows = sorted(map(tuple, np.round(out, 5)))
    assert rows == sorted([(0.2, 0.3, 0.4, 2.0), (1.5, 0.2, 0.2, 5.0), (-0.5, 0.0, 0.0, 7.0)])
    assert voxel_downsample(points, 0.0).shape == points.shape


def test_split_covers_the_map_with_overlapping_tiles_of_the_requested_size():
    rng = np.random.default_rng(0)
    # The intensity column carries each point's index, to check coverage exactly.
    points = np.c_[rng.uniform(0, 140, (20000, 1)), rng.uniform(0, 60, (20000, 1)),
                   rng.uniform(0, 5, (20000, 1)), np.arange(20000)].astype(np.float32)
    settings = MapSettings(voxel_size=0.0, submap_size=50.0, submap_overlap=20.0, min_submap_points=10)
    submaps = split_into_submaps(points, settings)
    # x: extent ~140 -> ceil((140 - 50) / 30) + 1 = 4 tiles; y: extent ~60 -> 2 tiles.
    assert len(submaps) == 8
    covered = np.zeros(len(points), bool)
    for s in submaps:
        xmin, ymin, xmax, ymax = s.bounds
        assert xmax - xmin == pytest.approx(50.0) and ymax - ymin == pytest.approx(50.0)
        world = s.points[:, :3] + s.origin.astype(np.float32)
        assert np.all((world[:, 0] >= xmin - 1e-3) & (world[:, 0] <= xmax + 1e-3))
        assert np.all((world[:, 1] >= ymin - 1e-3) & (world[:, 1] <= ymax + 1e-3))
        # Tiles are stored about their centre (small local coordinates).
        assert np.allclose(s.origin[:2], [(xmin + xmax) / 2, (ymin + ymax) / 2])
        covered[s.points[:, 3].astype(np.int64)] = True
    assert covered.all()
    # Neighbouring x tiles overlap by at least the requested 20 m.
    xs = sorted({s.bounds[0] for s in submaps})
    assert all(b - a <= 30.0 + 1e-6 for a, b in zip(xs, xs[1:]))


def test_small_map_is_one_submap_and_sparse_tiles_are_dropped():
    rng = np.random.default_rng(1)
    dense = rng.uniform(0, 30, (3000, 4)).astype(np.float32)
    one = split_into_submaps(dense, MapSettings(0.0, 50.0, 10.0, 10))
    assert len(one) == 1 and len(one[0].points) == 3000
    # A far-away straggler makes the map 200 m wide, but its tile is too sparse to keep.
    sparse = np.vstack([dense, [[199.0, 5.0, 1.0, 0.0]]]).astype(np.float32)
    tiles = split_into_submaps(sparse, MapSettings(0.0, 50.0, 0.0, 10))
    assert all(len(t.points) >= 10 for t in tiles)
    assert not any(t.bounds[2] > 190 for t in tiles)


def test_map_settings_reject_invalid_values():
    with pytest.raises(ValueError, match="submap_overlap"):
        MapSettings(0.3, 50.0, 50.0, 10)
    with pytest.raises(ValueError, match="voxel_size"):
        MapSettings(-1.0, 50.0, 0.0, 10)
    with pytest.raises(ValueError, match="min_submap_points"):
        MapSettings(0.3, 50.0, 0.0, 0)


def region_at(x: float, y: float, radius: float) -> SearchRegion:
    return SearchRegion(yaw_transform(x, y, 0.0, 0.0), radius, radius, 360.0, "hint")


def test_search_region_selects_nearby_tiles_and_falls_back_to_the_nearest():
    rng = np.random.default_rng(2)
    points = np.c_[rng.uniform(0, 200, (20000, 2)), rng.uniform(0, 5, (20000, 2))].astype(np.float32)
    submaps = split_into_submaps(points, MapSettings(0.0, 50.0, 0.0, 10))
    from cvsd_ros.relocalizer import SubmapMap

    prepared = SubmapMap("x", len(points), len(points), submaps)
    assert len(prepared.select(None)) == len(submaps) == 16
    near = prepared.select(region_at(10.0, 10.0, 5.0))
    assert len(near) == 1 and near[0].bounds[:2] == pytest.approx((0.0, 0.0), abs=0.1)
    # At a tile corner a 5 m radius reaches all four tiles around it.
    assert len(prepared.select(region_at(100.0, 100.0, 5.0))) == 4
    # Far off the map: the nearest tile, not nothing.
    off = prepared.select(region_at(1000.0, 1000.0, 5.0))
    assert len(off) == 1 and off[0].bounds[2:] == pytest.approx((200.0, 200.0), abs=0.1)


def test_hint_radius_grows_with_the_hint_covariance():
    from cvsd_ros.tracking import SearchPolicy

    policy = SearchPolicy()
    T = yaw_transform(1.0, 2.0, 0.0, 0.0)
    assert policy.set_hint(Hint(T, 0.0, math.pi), None, 20.0) == 20.0
    assert policy.set_hint(Hint(T, 20.0, math.pi), None, 20.0) == pytest.approx(60.0)  # 3 * 20 m
    assert policy.set_hint(Hint(T, 1.0, math.pi), None, 20.0) == 20.0
    region = policy.region(None)
    assert region.radius == 20.0 and region.centre_xy == (1.0, 2.0) and region.reason == "hint"


def test_build_map_rejects_maps_without_usable_points(registrator):
    with pytest.raises(ValueError, match="no finite points"):
        build_map(np.full((500, 4), np.nan, np.float32), ONE_SUBMAP, registrator)
    with pytest.raises(ValueError, match="at least 200 points"):
        build_map(np.random.default_rng(0).uniform(0, 1, (50, 4)).astype(np.float32), ONE_SUBMAP, registrator)


# ----------------------------------------------------------------------------- covariance


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    angle = math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
    return axis * angle


def test_covariance_matches_the_spread_of_least_squares_poses():
    """Monte-Carlo check: fit the pose to many noisy draws of the same inliers with Kabsch; the
    spread of the fitted poses (translation, rotation about the sensor in map axes) must match
    the predicted covariance."""
    rng = np.random.default_rng(7)
    count, sigma = 60, 0.1
    source = rng.uniform([-20, -20, -2], [20, 20, 6], (count, 3))
    T = yaw_transform(50.0, -20.0, 1.5, 0.8)
    clean = source @ T[:3, :3].T + T[:3, 3]
    draws = []
    predicted = []
    for _ in range(400):
        target = clean + rng.normal(0, sigma, clean.shape)
        R, t = weighted_kabsch(torch.as_tensor(source)[None], torch.as_tensor(target)[None],
                               torch.ones(1, count, dtype=torch.float64))
        R, t = R[0].numpy(), t[0].numpy()
        T_fit = np.eye(4)
        T_fit[:3, :3], T_fit[:3, 3] = R, t
        draws.append(np.r_[t - T[:3, 3], _rotation_vector(R @ T[:3, :3].T)])
        predicted.append(pose_covariance(source, target, T_fit))
    empirical = np.cov(np.array(draws).T)
    mean_predicted = np.mean(predicted, axis=0)
    assert np.allclose(np.diag(mean_predicted), np.diag(empirical), rtol=0.25)
    # Off-diagonal structure (translation / rotation coupling) agrees too.
    scale = np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    assert np.abs((mean_predicted - empirical) / scale).max() < 0.2
    assert np.all(np.linalg.eigvalsh(mean_predicted) > 0)


def test_covariance_caps_directions_the_inliers_do_not_constrain():
    line = np.c_[np.linspace(-10, 10, 30), np.zeros(30), np.zeros(30)]
    cov = pose_covariance(line, line, np.eye(4))
    # Rotation about the line (x axis) is unobservable from collinear points.
    assert cov[3, 3] == pytest.approx(MAX_VARIANCE, rel=1e-6)
    assert cov[0, 0] < 1e-3 and cov[5, 5] < 1e-3
    assert np.allclose(pose_covariance(line[:2], line[:2], np.eye(4)), np.diag([MAX_VARIANCE] * 6))


# ----------------------------------------------------------------------------- registration


def test_localize_recovers_a_known_pose_with_confidence(town, registrator):
    relocalizer = Relocalizer(registrator, ONE_SUBMAP, min_confidence=0.9)
    prepared = relocalizer.load_map(town)
    assert len(prepared.submaps) == 1 and prepared.num_points <= len(town)
    T_true = live_poses(1, seed=21)[0]
    loc = relocalizer.localize(live_query(T_true, seed=1))
    rte, rre = pose_errors(loc.transform, T_true)
    assert rte < 0.3 and rre < 1.0, (rte, rre)
    # Verified inliers: sampled query points on the map at the pose (of up to verify.max_points).
    assert loc.accepted and loc.confidence > 0.9 and loc.num_inliers >= 500
    assert np.all(np.linalg.eigvalsh(loc.covariance) > 0)
    assert math.sqrt(loc.covariance[0, 0]) < 0.2  # a good fit gives a tight position covariance
    stats = relocalizer.stats()
    assert stats.state == "localized" and stats.poses_accepted == 1 and stats.map_submaps == 1


def test_submaps_hint_and_gating(registrator):
    """Two different towns 100 m apart: a live scan in the second is found in its tile; a hint
    at the first town restricts the search there and the (wrong) result is not accepted."""
    town_a = make_town_map(seed=3)
    town_b = make_town_map(seed=4, offset=(100.0, 0.0))
    settings = MapSettings(voxel_size=0.3, submap_size=50.0, submap_overlap=0.0, min_submap_points=200)
    # The time budget is tested on its own (test_the_search_keeps_to_its_time_budget); here it must
    # not cut the search short on a loaded machine.
    relocalizer = Relocalizer(registrator, settings, min_confidence=0.9, budget=UNHURRIED)
    prepared = relocalizer.load_map(np.vstack([town_a, town_b]))
    assert len(prepared.submaps) >= 2
    T_true = live_poses(1, seed=23, town_seed=4)[0]  # a pose the registration places (15 of 20 are)
    T_true[0, 3] += 100.0
    query = live_query(T_true, seed=23, town_seed=4, offset=(100.0, 0.0))

    loc = relocalizer.localize(query)
    assert loc.submaps_searched == len(prepared.submaps)
    rte, rre = pose_errors(loc.transform, T_true)
    assert loc.accepted and rte < 0.3 and rre < 1.0, (rte, rre, loc.confidence)
    assert prepared.submaps[loc.submap_index].bounds[0] > 60  # the tile over town B

    near_robot = yaw_transform(T_true[0, 3] + 2.0, T_true[1, 3] - 1.0, 0.0, 0.0)   # 2.2 m off, no heading
    relocalizer.set_hint(Hint(near_robot, 0.0, math.pi), None, min_radius=5.0)
    loc = relocalizer.localize(query)
    assert loc.submaps_searched == 1 and loc.accepted and loc.search.reason == "hint"
    # An accepted pose anchors the next search on it (no odometry: the fix itself).
    region = relocalizer.policy.region(None)
    assert region.reason == "tracking" and region.centre_xy == pytest.approx(tuple(loc.T_map_base[:2, 3]))

    relocalizer.set_hint(Hint(yaw_transform(0.0, 0.0, 0.0, 0.0), 0.0, math.pi), None, min_radius=5.0)
    loc = relocalizer.localize(query)
    assert loc.submaps_searched == 1 and not loc.accepted
    assert relocalizer.stats().state == "low_confidence" and relocalizer.stats().poses_rejected == 1
    # A rejected pose leaves the hint where it was (one failure counted).
    assert relocalizer.policy.region(None).centre_xy == (0.0, 0.0)
    assert relocalizer.policy.snapshot()["consecutive_failures"] == 1


def test_map_descriptors_are_cached_per_map(monkeypatch):
    from cvsd_ros import map_description

    described = []
    original = map_description.describe_features
    monkeypatch.setattr(map_description, "describe_features",
                        lambda *args, **kwargs: described.append(1) or original(*args, **kwargs))
    registrator = CountingRegistrator(**FAST_RECIPE)
    rng = np.random.default_rng(3)
    map_one = rng.uniform(0, 20, (3000, 4)).astype(np.float32)
    relocalizer = Relocalizer(registrator, ONE_SUBMAP)
    first = relocalizer.load_map(map_one)
    assert first.described and len(described) == 1   # FPFH: the whole map described once
    assert relocalizer.load_map(map_one.copy()) is first  # same points: nothing recomputed
    assert len(described) == 1
    second = relocalizer.load_map(map_one + np.float32(1.0))
    assert second is not first and len(described) == 2
    assert relocalizer.map is second and relocalizer.stats().maps_loaded == 2


# ----------------------------------------------------------------------------- worker


def test_worker_newest_query_wins_and_submit_never_blocks(town):
    registrator = CountingRegistrator(PRODUCT_RECIPE)
    results, errors = [], []
    relocalizer = Relocalizer(registrator, ONE_SUBMAP, min_confidence=0.9,
                              on_localization=results.append, on_error=lambda *a: errors.append(a))
    relocalizer.load_map(town)
    relocalizer.start()
    try:
        poses = live_poses(5, seed=23)
        queries = [QueryJob(live_query(T, seed=i), stamp=i) for i, T in enumerate(poses)]
        registrator.gate.clear()
        assert relocalizer.submit_query(queries[0]) == "queued"
        assert registrator.started.acquire(timeout=30)  # the worker is inside register, held
        outcomes = []
        start = time.perf_counter()
        for job in queries[1:]:
            outcomes.append(relocalizer.submit_query(job))
        submit_seconds = time.perf_counter() - start
        assert outcomes == ["queued", "replaced", "replaced", "replaced"]
        assert submit_seconds < 0.05  # nothing waited for the held registration
        stats = relocalizer.stats()
        assert stats.pending_queries == 1 and stats.queries_dropped == 3 and stats.busy
        registrator.gate.set()
        assert relocalizer.wait_idle(60)
    finally:
        relocalizer.stop()
    assert not errors
    assert [r.job.stamp for r in results] == [0, 4]
    for r in results:
        rte, rre = pose_errors(r.transform, poses[r.job.stamp])
        assert r.accepted and rte < 0.3 and rre < 1.0
    stats = relocalizer.stats()
    assert stats.queries_received == 5 and stats.queries_registered == 2 and stats.queries_dropped == 3


def test_worker_waits_for_a_map_then_answers_the_newest_query(town, registrator):
    results, maps = [], []
    relocalizer = Relocalizer(registrator, ONE_SUBMAP, on_localization=results.append, on_map=maps.append)
    relocalizer.start()
    try:
        T = live_poses(1, seed=24)[0]
        relocalizer.submit_query(QueryJob(live_query(T, seed=1), stamp="old"))
        relocalizer.submit_query(QueryJob(live_query(T, seed=2), stamp="new"))
        assert relocalizer.wait_idle(1.0)  # nothing to do without a map
        assert relocalizer.stats().state == "waiting_for_map" and not results
        relocalizer.submit_map(town, "test")
        assert relocalizer.wait_idle(60)
    finally:
        relocalizer.stop()
    assert len(maps) == 1 and [r.job.stamp for r in results] == ["new"]
    assert relocalizer.stats().queries_dropped == 1


def test_worker_survives_bad_maps_and_bad_queries(town, registrator):
    results, errors = [], []
    relocalizer = Relocalizer(registrator, ONE_SUBMAP, on_localization=results.append,
                              on_error=lambda stage, message, job: errors.append((stage, message)))
    relocalizer.start()
    try:
        relocalizer.submit_map(town, "good")
        assert relocalizer.wait_idle(60)
        good_map = relocalizer.map
        relocalizer.submit_map(np.full((10, 4), np.nan, np.float32), "broken")
        assert relocalizer.wait_idle(60)
        assert relocalizer.map is good_map  # the previous map stays in use
        relocalizer.submit_query(QueryJob(np.zeros((5, 4), np.float32)))  # too few points
        assert relocalizer.wait_idle(60)
        relocalizer.submit_query(QueryJob(live_query(live_poses(1, seed=25)[0], seed=3)))
        assert relocalizer.wait_idle(60)
    finally:
        relocalizer.stop()
    assert [stage for stage, _ in errors] == ["map", "registration"]
    assert "no finite points" in errors[0][1] and "at least" in errors[1][1]
    assert len(results) == 1 and results[0].accepted
    stats = relocalizer.stats()
    assert stats.map_errors == 1 and stats.registration_errors == 1 and stats.poses_accepted == 1


def test_on_demand_mode_registers_only_requested_queries():
    rng = np.random.default_rng(4)
    relocalizer = Relocalizer(Registrator(**FAST_RECIPE), ONE_SUBMAP, mode="on_demand")
    job = QueryJob(rng.uniform(0, 10, (500, 4)).astype(np.float32))
    assert relocalizer.submit_query(job) == "ignored"
    relocalizer.request_relocalize()
    assert relocalizer.relocalize_requested
    assert relocalizer.submit_query(job) == "queued"
    assert relocalizer.submit_query(job) == "ignored"  # one request, one query
    stats = relocalizer.stats()
    assert stats.queries_ignored == 2 and stats.pending_queries == 1
    with pytest.raises(ValueError, match="mode must be one of"):
        relocalizer.mode = "sometimes"
    with pytest.raises(ValueError, match=r"min_confidence must be in \[0, 1\]"):
        relocalizer.min_confidence = 1.5


# ----------------------------------------------------------------------------- frames, search, staleness


def test_base_frame_pose_and_map_to_odom_follow_the_extrinsic_and_odometry(town, registrator):
    """The query is in the sensor frame; the sensor sits 1.2 m ahead of and 1.6 m above base_link,
    yawed 10 deg. Expected: T_map_base = T_map_sensor * T_base_sensor^-1 and
    T_map_odom = T_map_base * T_odom_base^-1, both computed here from the known poses."""
    T_base_sensor = yaw_transform(1.2, 0.0, 1.6, math.radians(10.0))
    T_odom_base = yaw_transform(7.0, -3.0, 0.0, 0.5)

    def resolve(job: QueryJob) -> QueryJob:
        job.T_base_sensor, job.T_odom_base = T_base_sensor, T_odom_base
        return job

    relocalizer = Relocalizer(registrator, ONE_SUBMAP, min_confidence=0.9, resolve_frames=resolve)
    relocalizer.load_map(town)
    T_map_sensor = live_poses(1, seed=21)[0]
    loc = relocalizer.localize(live_query(T_map_sensor, seed=4))
    T_map_base = T_map_sensor @ np.linalg.inv(T_base_sensor)
    assert loc.accepted
    rte, rre = pose_errors(loc.T_map_base, T_map_base)
    assert rte < 0.3 and rre < 1.0, (rte, rre)
    rte, rre = pose_errors(loc.T_map_odom, T_map_base @ np.linalg.inv(T_odom_base))
    assert rte < 0.5 and rre < 1.0, (rte, rre)
    assert np.allclose(loc.T_map_base, loc.transform @ np.linalg.inv(T_base_sensor))
    assert loc.candidates[0].T_map_base is loc.T_map_base and loc.candidates[0].agrees


def test_covariance_moves_rigidly_from_sensor_to_base():
    """Sampled check: draw sensor pose errors from the sensor covariance, move each to the base
    through the rigid lever arm, compare the spread with covariance_at_base."""
    from cvsd_ros.relocalizer import covariance_at_base
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6)) * 0.05
    cov_sensor = A @ A.T + np.diag([1e-3] * 3 + [1e-4] * 3)
    T_map_sensor = yaw_transform(10.0, 5.0, 2.0, 0.7)
    T_base_sensor = yaw_transform(1.5, -0.4, 1.8, 0.2)
    T_map_base = T_map_sensor @ np.linalg.inv(T_base_sensor)
    errors = []
    for sample in rng.multivariate_normal(np.zeros(6), cov_sensor, 20000):
        # Perturbation of the sensor pose: rotation about the sensor (map axes), then translation.
        R = Rotation.from_rotvec(sample[3:]).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R @ T_map_sensor[:3, :3]
        T[:3, 3] = T_map_sensor[:3, 3] + sample[:3]
        base = T @ np.linalg.inv(T_base_sensor)
        errors.append(np.r_[base[:3, 3] - T_map_base[:3, 3], sample[3:]])
    empirical = np.cov(np.array(errors).T)
    predicted = covariance_at_base(cov_sensor, T_map_sensor, T_map_base)
    scale = np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    assert np.abs((predicted - empirical) / scale).max() < 0.05


def test_covariance_floor_adds_its_variances():
    from cvsd_ros.relocalizer import CovarianceFloor

    rng = np.random.default_rng(6)
    source = rng.uniform(-20, 20, (80, 3))
    target = source + rng.normal(0, 0.05, source.shape)
    plain = pose_covariance(source, target, np.eye(4))
    floored = pose_covariance(source, target, np.eye(4), floor=CovarianceFloor(0.1, math.radians(1.0)))
    assert np.allclose(np.diag(floored - plain), [0.01] * 3 + [math.radians(1.0) ** 2] * 3)
    with pytest.raises(ValueError, match="floor"):
        CovarianceFloor(-0.1, 0.0)


def test_a_wrong_hint_widens_until_the_robot_is_found(registrator):
    """Town A at x 0, town B at x 100 (two 50 m tiles apart). The robot is in town B but the hint
    says town A: searches there fail, the radius widens (widen_after 1, factor 3) and the third
    query finds it in town B."""
    from cvsd_ros.tracking import SearchSettings

    town_a = make_town_map(seed=3)
    town_b = make_town_map(seed=4, offset=(100.0, 0.0))
    settings = MapSettings(voxel_size=0.3, submap_size=50.0, submap_overlap=0.0, min_submap_points=200)
    relocalizer = Relocalizer(registrator, settings, min_confidence=0.9, budget=UNHURRIED,
                              search=SearchSettings(widen_after=1, widen_factor=3.0))
    prepared = relocalizer.load_map(np.vstack([town_a, town_b]))
    T_true = live_poses(1, seed=23, town_seed=4)[0]  # a pose the registration places (15 of 20 are)
    T_true[0, 3] += 100.0
    query = live_query(T_true, seed=23, town_seed=4, offset=(100.0, 0.0))
    relocalizer.set_hint(Hint(yaw_transform(-5.0, 0.0, 0.0, 0.0), 0.0, math.pi), None, min_radius=10.0)
    outcomes = []
    for _ in range(4):
        loc = relocalizer.localize(query)
        outcomes.append((loc.search.reason, loc.search.radius, loc.submaps_searched, loc.verdict))
        if loc.accepted:
            break
    # 10 m around (-5, 0): town A's tiles only -> 30 m -> 90 m reaches town B's tile.
    assert [o[0] for o in outcomes] == ["hint", "widened", "widened"]
    assert [o[1] for o in outcomes] == [10.0, 30.0, 90.0]
    assert outcomes[0][2] < len(prepared.submaps) and outcomes[-1][3] == "accepted"
    rte, rre = pose_errors(loc.T_map_base, T_true)
    assert rte < 0.3 and rre < 1.0


def test_stale_queries_are_dropped_and_counted(town, registrator):
    now = {"ns": 100 * 1_000_000_000}
    results = []
    relocalizer = Relocalizer(registrator, ONE_SUBMAP, min_confidence=0.9, max_scan_age=1.0,
                              now_ns=lambda: now["ns"], on_localization=results.append)
    relocalizer.load_map(town)
    query = live_query(live_poses(1, seed=26)[0], seed=5)
    assert relocalizer.submit_query(QueryJob(query, stamp=95 * 1_000_000_000)) == "stale"
    assert relocalizer.submit_query(QueryJob(query, stamp=0)) == "queued"           # unstamped: age unknown
    relocalizer.start()
    try:
        assert relocalizer.wait_idle(60)
        # A fresh query that turns stale while it waits in the slot is dropped when its turn comes.
        relocalizer.submit_query(QueryJob(query, stamp=int(99.5 * 1_000_000_000)))
        assert relocalizer.wait_idle(60)
        relocalizer.registrator = CountingRegistrator(PRODUCT_RECIPE)
        relocalizer.registrator.gate.clear()
        relocalizer.submit_query(QueryJob(query, stamp=int(100.2 * 1e9)))
        assert relocalizer.registrator.started.acquire(timeout=30)  # held inside register
        relocalizer.submit_query(QueryJob(query, stamp=int(100.3 * 1e9)))  # waits in the slot
        now["ns"] = int(102 * 1e9)                                       # ... and ages past 1 s
        relocalizer.registrator.gate.set()
        assert relocalizer.wait_idle(60)
    finally:
        relocalizer.stop()
    stats = relocalizer.stats()
    assert stats.queries_stale == 2 and "max_scan_age" in stats.last_error
    assert [r.job.stamp for r in results] == [0, int(99.5 * 1e9), int(100.2 * 1e9)]


def test_a_new_map_is_described_in_the_background_while_the_old_one_serves(town, monkeypatch):
    """The map worker is held inside preparing map B (its fine-stage target, which B needs before
    it can answer); a query meanwhile is answered against A. B then replaces A and is described."""
    import cvsd_ros.relocalizer as relocalizer_module

    class SlowMapRegistrator(Registrator):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.hold = threading.Event()
            self.holding = threading.Event()

    build_target = relocalizer_module.fine_target

    def slow_fine_target(prepared, registrator, finite):
        if threading.current_thread().name == "relocalizer-map" and registrator.hold.is_set():
            registrator.holding.set()
            assert registrator.hold_release.wait(60)
        return build_target(prepared, registrator, finite)

    monkeypatch.setattr(relocalizer_module, "fine_target", slow_fine_target)
    registrator = SlowMapRegistrator(PRODUCT_RECIPE)
    registrator.hold_release = threading.Event()
    results, maps = [], []
    relocalizer = Relocalizer(registrator, ONE_SUBMAP, min_confidence=0.9,
                              on_localization=results.append, on_map=maps.append)
    relocalizer.load_map(town)
    map_a = relocalizer.map
    relocalizer.start()
    try:
        registrator.hold.set()
        relocalizer.submit_map(make_town_map(seed=8), "B")
        assert registrator.holding.wait(30)
        assert relocalizer.stats().map_describing
        T = live_poses(1, seed=27)[0]
        relocalizer.submit_query(QueryJob(live_query(T, seed=6), stamp=1))
        deadline = time.monotonic() + 60
        while not results and time.monotonic() < deadline:
            time.sleep(0.05)
        assert results and relocalizer.map is map_a          # answered while B was being described
        rte, rre = pose_errors(results[0].transform, T)
        assert results[0].accepted and rte < 0.3 and rre < 1.0
        registrator.hold_release.set()
        assert relocalizer.wait_idle(60)
    finally:
        relocalizer.stop()
    assert len(maps) == 1 and relocalizer.map is maps[0] and relocalizer.map is not map_a
    assert not relocalizer.stats().map_describing and relocalizer.map.described


def test_the_search_keeps_to_its_time_budget(town):
    """Registrations that take 0.6 s each against a map of many tiles, for a scan of another town
    (nothing settles it): with max_seconds 1.0 a registration starts only while its expected
    cost (this query's measured seconds per map point) still fits, so the answer comes within
    the budget and one registration, not after every tile."""
    from cvsd_ros.relocalizer import SearchBudget

    class SlowRegistrator(CountingRegistrator):
        calls = 0

        def register(self, source, target, **kwargs):
            SlowRegistrator.calls += 1
            time.sleep(0.6)
            return super().register(source, target, **kwargs)

    settings = MapSettings(voxel_size=0.3, submap_size=15.0, submap_overlap=5.0, min_submap_points=200)
    relocalizer = Relocalizer(SlowRegistrator(PRODUCT_RECIPE), settings, min_confidence=0.9,
                              budget=SearchBudget(max_seconds=1.0))
    prepared = relocalizer.load_map(town)
    assert len(prepared.submaps) >= 6
    query = live_query(live_poses(1, seed=22, town_seed=8)[0], town_seed=8)
    loc = relocalizer.localize(query)
    assert not loc.accepted
    assert 1 <= SlowRegistrator.calls <= 2 < len(prepared.submaps)
    assert loc.registration_seconds < 1.0 + 0.6 + 0.5
    with pytest.raises(ValueError, match="max_seconds"):
        SearchBudget(max_seconds=0.0)
