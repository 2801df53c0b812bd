"""Relocalization confidence that says whether the pose is right, on live scans (issue 19).

The relocalizer runs register_node's defaults (the product recipe with pose verification, the
BEV place search, min_confidence 0.9, no prior). Expectations come from how the scenes were
made, not from the code under test: ray-cast scans at known poses of a simulated town mapped by
a 64-beam drive; a flat wall no scan can be placed along; a town next to an identical copy of
itself; real keyframes of ../shared/data/livox_avia_handheld with their SLAM poses.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from cvsd_model.datasets.pair_sources import make_sim_sensor
from cvsd_model.fine import fine_align
from cvsd_model.sim import Scene, SolidStateLidar, SpinningLidar, SurfaceMesh, box_mesh, make_map, rectangle_mesh, simulate_scan
from cvsd_model.sim.scenarios import TownScenario, with_copy, yaw_pose
from cvsd_ros.relocalizer import QueryJob

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from relocalization import node_relocalizer  # noqa: E402  (the node's defaults, read from its YAML)

from test_relocalizer import pose_errors  # noqa: E402

MIN_CONFIDENCE = 0.9


@pytest.fixture(scope="module")
def town() -> TownScenario:
    """A 120 m town mapped by a 64-beam drive (a pose every 10 m) over its western two thirds."""
    return TownScenario.build(21, 120.0, mapped_fraction=2 / 3)


@pytest.fixture(scope="module")
def relocalizer(town):
    reloc = node_relocalizer(None)
    reloc.load_map(town.map_points, "town 21")
    assert reloc.min_confidence == MIN_CONFIDENCE
    return reloc


def localize(reloc, points, T_base_sensor=None):
    reloc.set_hint(None)
    job = QueryJob(points=np.asarray(points, dtype=np.float32))
    if T_base_sensor is not None:
        job.T_base_sensor = T_base_sensor
    return reloc.localize(job)


def test_live_vlp16_scans_are_accepted_at_the_right_pose_in_a_64_beam_map(town, relocalizer):
    x0, x1 = town.mapped_x
    queries = town.live_queries("vlp16", 4, seed=5, x_range=(x0 + 15, x1 - 15))
    for q in queries:
        assert q.label == "positive"
        loc = localize(relocalizer, q.points)
        rte, rre = pose_errors(loc.transform, q.T_map_sensor)
        assert loc.accepted and loc.confidence >= MIN_CONFIDENCE, (loc.confidence, loc.reasons)
        assert rte < 0.3 and rre < 1.0, (rte, rre)
        # Well pinned in every direction: a tight published covariance (floors aside).
        assert math.sqrt(loc.covariance[0, 0]) < 0.5 and math.sqrt(loc.covariance[1, 1]) < 0.5
        # The search's bound is 3 s on an idle 2-core machine (docs/benchmarks.md); twice that
        # here, so that a busy CI machine does not fail it.
        assert loc.registration_seconds < 6.0


def test_a_query_is_answered_before_the_map_descriptors_exist(town, tmp_path):
    """The place search and the fine stage need no map descriptor: a map installed with its
    describe still to come answers a live scan at its pose; the workers then describe it and
    write the map cache, and the next start reads it from there."""
    from cvsd_ros.map_cache import MapCache

    reloc = node_relocalizer(None)
    reloc.map_cache = MapCache(tmp_path / "maps")
    prepared = reloc.load_map(town.map_points, "town 21", background=True)   # workers not started yet
    assert not prepared.described and all(s.descriptors is None for s in prepared.submaps)
    assert reloc.stats().map_descriptors == "pending"
    x0, x1 = town.mapped_x
    query, = town.live_queries("vlp16", 1, seed=5, x_range=(x0 + 15, x1 - 15))
    loc = localize(reloc, query.points)
    rte, rre = pose_errors(loc.transform, query.T_map_sensor)
    assert loc.accepted and rte < 0.3 and rre < 1.0, (loc.confidence, loc.reasons)
    reloc.start()
    try:
        assert reloc.wait_idle(300)
    finally:
        reloc.stop()
    assert prepared.described and reloc.stats().map_descriptors == "ready"
    assert prepared.description is not None          # FPFH: described once, tile by tile
    assert prepared.fine_surface is not None     # the fine target's surface variation goes with it
    again = node_relocalizer(None)
    again.map_cache = MapCache(tmp_path / "maps")
    from cvsd_model.fine import FineTarget

    original = FineTarget.surface_variation
    FineTarget.surface_variation = property(lambda self: (_ for _ in ()).throw(AssertionError("computed again")))
    try:
        restored = again.load_map(town.map_points, "town 21")
    finally:
        FineTarget.surface_variation = original
    assert again.last_map_from_cache and restored.described, again.map_cache.last_reason
    np.testing.assert_array_equal(again._target._surface_variation, reloc._target._surface_variation)


def test_a_scan_from_outside_the_map_is_rejected(town, relocalizer):
    from cvsd_model.sim import make_urban_scene
    from cvsd_model.sim.scenarios import unvisited_poses

    # Scans of another town: no pose in this map is right.
    elsewhere = make_urban_scene(seed=77, size_m=120.0)
    for k, T in enumerate(unvisited_poses(elsewhere, np.zeros((0, 4, 4)), 3, seed=3)):
        for sensor in ("vlp16", "solid_state"):
            loc = localize(relocalizer, simulate_scan(elsewhere, make_sim_sensor(sensor), T, seed=k))
            assert not loc.accepted and loc.confidence < MIN_CONFIDENCE, (sensor, loc.confidence)
    # A scan from the unmapped east of this town, seeing little of the map: if it is accepted at
    # all, only at its own pose.
    east = town.live_queries("vlp16", 2, seed=4, x_range=(town.mapped_x[1] + 15, town.mapped_x[1] + 20))
    for q in east:
        loc = localize(relocalizer, q.points)
        if loc.accepted:
            rte, rre = pose_errors(loc.transform, q.T_map_sensor)
            assert rte < 1.0 and rre < 2.0, (q.label, q.overlap, rte, rre)


def narrow_wall_scene() -> tuple[Scene, np.ndarray]:
    """A flat 300 m wall beside a road (nothing else), and its map from a drive along it."""
    scene = Scene.from_meshes([SurfaceMesh(*box_mesh((0.0, 10.0, 3.0), (300.0, 0.5, 6.0)), 0.5, "wall"),
                               SurfaceMesh(*rectangle_mesh((-150, -30, 0), (300, 0, 0), (0, 60, 0)), 0.3, "ground")])
    drive = np.array([yaw_pose(x, 0.0, 1.8, 0.0) for x in np.arange(-100.0, 101.0, 5.0)])
    return scene, make_map(scene, drive, SpinningLidar(beams=32, max_range=60.0), voxel_size=0.2)


def test_a_narrow_scan_facing_one_long_wall_is_not_accepted_slid_along_it():
    scene, wall_map = narrow_wall_scene()
    reloc = node_relocalizer(None)
    reloc.load_map(wall_map, "wall")
    T_true = yaw_pose(3.0, 2.0, 1.8, math.pi / 2)          # 8 m from the wall, facing it
    scan = simulate_scan(scene, SolidStateLidar(), T_true, seed=1)
    loc = localize(reloc, scan)
    assert not loc.accepted and loc.confidence < MIN_CONFIDENCE
    assert any("degenerate" in reason for reason in loc.reasons), loc.reasons
    # The fine stage started 6 m along the wall stays there (nothing pins it); the verification
    # of that slid pose says it is not determined, and its covariance is huge along the wall.
    registrator = reloc.registrator
    source = registrator.fine_source(scan).numpy().astype(np.float64)
    start = T_true.copy()
    start[0, 3] += 6.0
    slid = fine_align(source, reloc._target, start, registrator.config.fine)
    assert abs(slid.transform[0, 3] - T_true[0, 3]) > 3.0                   # slid, not pulled back
    verified = registrator.verify(source, reloc._target, slid.transform, rays=registrator.query_rays(scan))
    assert verified.evidence.agreement > 0.95 and verified.evidence.contradiction < 0.05  # it fits...
    assert verified.confidence < 0.5                                          # ... but is not determined
    from cvsd_model.verify import information_covariance

    covariance = information_covariance(verified.evidence)
    assert covariance[0, 0] > 100 * covariance[1, 1]                          # x: along the wall


def test_two_identical_places_give_no_confident_pose():
    scenario = TownScenario.build(22, 80.0)
    twin = with_copy(scenario.scene, (200.0, 0.0))
    shifted = scenario.drive.copy()
    shifted[:, 0, 3] += 200.0
    twin_map = make_map(twin, np.concatenate([scenario.drive, shifted]), make_sim_sensor("hdl64e"), voxel_size=0.2)
    reloc = node_relocalizer(None)
    reloc.load_map(twin_map, "twins")
    for q in scenario.live_queries("vlp16", 2, seed=9, x_range=(-20.0, 20.0)):
        loc = localize(reloc, q.points)
        assert not loc.accepted and loc.confidence < MIN_CONFIDENCE, loc.confidence
        # Both places were found and each fits: the ambiguity, not a poor fit, rejects them.
        right = [c for c in loc.candidates if c.verification is not None and c.verification.confidence > 0.9]
        xs = sorted({round(c.T_map_base[0, 3] - q.T_map_sensor[0, 3]) for c in right})
        assert len(xs) >= 2 and xs[0] == pytest.approx(0, abs=1) and xs[-1] == pytest.approx(200, abs=1), xs
        assert any("ambiguous" in reason for reason in loc.reasons)


# ----------------------------------------------------------------------------- real clouds


def kitti_reference(shared_data, target: int, source: int):
    from cvsd_model.io import load_kitti_pairs

    pairs = load_kitti_pairs(shared_data / "kitti_odometry_00" / "pairs_velodyne_frame.txt")
    return next(p for p in pairs if p.kind == "icp_refined" and (p.target_frame, p.source_frame) == (target, source))


def ouster_scans(shared_data):
    """The three consecutive OS-1-128 scans and their poses (vendor odometry, ~2 cm)."""
    from cvsd_model.io import read_points

    folder = shared_data / "ouster"
    rows = np.loadtxt(folder / "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt").reshape(-1, 3, 4)
    poses = [np.vstack([r, [0.0, 0.0, 0.0, 1.0]]) for r in rows]
    scans = [read_points(folder / f"OS-1-128_v2.3.0_1024x10_lb_n3_scan{k}.npy") for k in (1, 2, 3)]
    return scans, poses


def in_world(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    out = points.copy()
    out[:, :3] = points[:, :3] @ T[:3, :3].T + T[:3, 3]
    return out


def test_real_scans_are_accepted_at_their_reference_pose(shared_data):
    from cvsd_model.io import read_points

    # KITTI 00: the map is scan 0, the queries scans 3 and 5 (recorded 0.3 and 0.5 s later,
    # 2.6 and 4.3 m ahead); references: the ICP-refined relative poses (derived, ~cm).
    kitti = node_relocalizer(None)
    kitti.load_map(read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin"), "kitti 0")
    for frame in (3, 5):
        reference = kitti_reference(shared_data, 0, frame)
        loc = localize(kitti, read_points(reference.src))
        rte, rre = pose_errors(loc.transform, reference.T_tgt_src)
        assert loc.accepted and rte < 0.3 and rre < 1.0, (frame, rte, rre, loc.confidence)
    # Ouster OS-1-128: the map is scans 1 and 3 at their poses, the query scan 2 between them.
    scans, poses = ouster_scans(shared_data)
    ouster = node_relocalizer(None)
    ouster.load_map(np.concatenate([in_world(scans[0], poses[0]), in_world(scans[2], poses[2])]), "ouster 1+3")
    loc = localize(ouster, scans[1])
    rte, rre = pose_errors(loc.transform, poses[1])
    assert loc.accepted and rte < 0.2 and rre < 0.5, (rte, rre, loc.confidence)


def test_a_real_map_next_to_its_copy_gives_no_confident_pose(shared_data):
    from cvsd_model.io import read_points

    scan0 = read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin")
    copy = scan0.copy()
    copy[:, 0] += 150.0
    reloc = node_relocalizer(None)
    reloc.load_map(np.concatenate([scan0, copy]), "kitti 0 and its copy")
    reference = kitti_reference(shared_data, 0, 3)
    loc = localize(reloc, read_points(reference.src))
    assert not loc.accepted and loc.confidence < MIN_CONFIDENCE, loc.confidence
    # Each place alone would be accepted (the test above); together neither is.
    fits = [c for c in loc.candidates if c.verification is not None and c.verification.confidence > MIN_CONFIDENCE]
    xs = sorted({round(c.T_map_base[0, 3] - reference.T_tgt_src[0, 3]) for c in fits})
    assert len(xs) >= 2 and xs[0] == pytest.approx(0, abs=1) and xs[-1] == pytest.approx(150, abs=1), xs


@pytest.fixture(scope="module")
def avia(shared_data):
    from cvsd_model.datasets.keyframes import KeyframeSequence, relocalization_cases

    sequence = KeyframeSequence.load(shared_data / "livox_avia_handheld")
    map_points, cases, frames = relocalization_cases(sequence, split="interleave", stride=3)
    reloc = node_relocalizer(None)
    reloc.load_map(map_points, "livox_avia_handheld")
    return sequence, map_points, cases, reloc


def test_real_livox_avia_keyframes_are_never_accepted_away_from_their_slam_poses(avia):
    """70 deg handheld keyframes in a shack, any heading, tilt from an IMU-like prior: an accepted
    pose is at the keyframe's SLAM pose (good to ~5-10 cm). Many of these are rejected (the
    shack's keyframes see through surfaces other keyframes saw: docs/benchmarks.md, report
    split); none may be misplaced. (Acceptance itself: the KITTI and Ouster tests above.)"""
    from cvsd_model.datasets.keyframes import level_base

    sequence, _, cases, reloc = avia
    rng = np.random.default_rng(0)
    for case in [c for c in cases if c.label == "positive"][::16][:10]:
        loc = localize(reloc, sequence.points(case.query), level_base(case.T_map_sensor, rng))
        if loc.accepted:
            rte, rre = pose_errors(loc.transform, case.T_map_sensor)
            assert rte < 0.3 and rre < 2.0, (case.query, rte, rre)


def test_real_scans_from_elsewhere_are_rejected(avia, shared_data):
    from cvsd_model.datasets.keyframes import level_base
    from cvsd_model.io import read_points

    sequence, _, _, reloc = avia
    for path in [shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin",
                 shared_data / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3_scan1.npy"]:
        loc = localize(reloc, read_points(path))
        assert not loc.accepted and loc.confidence < MIN_CONFIDENCE, (path.name, loc.confidence)
    # ... and an Avia keyframe of the shack against the KITTI street.
    kitti = node_relocalizer(None)
    kitti.load_map(read_points(shared_data / "kitti_odometry_00" / "velodyne" / "000000.bin"), "kitti 0")
    loc = localize(kitti, sequence.points(40), level_base(sequence.poses[40]))
    assert not loc.accepted and loc.confidence < MIN_CONFIDENCE, loc.confidence
