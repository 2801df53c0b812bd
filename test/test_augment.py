"""Augmentations: beam-id recovery and thinning, random and density-aware point dropout."""
import numpy as np
import pytest

from cvsd_model.data import (
    beam_ids_from_elevation,
    elevation_deg,
    keep_every_nth_beam,
    point_dropout,
    random_point_dropout,
)


def spinning_scan(elevations_deg, points_per_beam, seed=0, noise_deg=0.0, origin=(0.0, 0.0, 0.0)):
    """A hand-built spinning-LiDAR cloud: beam k at elevation elevations_deg[k], random azimuth
    and range. Returns (N, 4) points (intensity column = the true beam id) and the (N,) ids."""
    rng = np.random.default_rng(seed)
    rows, ids = [], []
    for beam, (elev, count) in enumerate(zip(elevations_deg, points_per_beam)):
        azimuth = rng.uniform(-np.pi, np.pi, count)
        rng_m = rng.uniform(2.0, 60.0, count)
        e = np.radians(elev + rng.normal(0.0, noise_deg, count))
        xyz = np.stack([rng_m * np.cos(e) * np.cos(azimuth), rng_m * np.cos(e) * np.sin(azimuth),
                        rng_m * np.sin(e)], axis=1) + np.asarray(origin)
        rows.append(np.concatenate([xyz, np.full((count, 1), float(beam))], axis=1))
        ids.append(np.full(count, beam))
    order = rng.permutation(sum(points_per_beam))  # real files are not ordered by beam
    return np.concatenate(rows).astype(np.float32)[order], np.concatenate(ids)[order]


HDL32_ELEVATIONS = -30.67 + 1.333 * np.arange(32)
# Pandar64-like: coarse beams at both ends, 0.167 deg beams in the middle.
P64_ELEVATIONS = np.concatenate([[-24.9, -18.9, -13.9, -13.0, -12.0, -11.0, -9.9, -9.1, -8.1, -7.1],
                                 -6.06 + 0.167 * np.arange(49),
                                 [3.04, 5.06, 8.06, 11.03, 14.88]])


@pytest.mark.parametrize("elevations, noise", [(HDL32_ELEVATIONS, 0.05), (P64_ELEVATIONS, 0.01)])
def test_beam_ids_recover_hand_built_beams(elevations, noise):
    rng = np.random.default_rng(5)
    counts = rng.integers(40, 1500, len(elevations))  # beams hitting sky get few returns
    counts[-1] = 25
    points, truth = spinning_scan(elevations, counts, seed=1, noise_deg=noise)
    ids = beam_ids_from_elevation(points, len(elevations))
    assert ids.dtype == np.int64 and ids.shape == truth.shape
    np.testing.assert_array_equal(ids, truth)


def test_beam_ids_from_a_sensor_away_from_the_frame_origin():
    origin = (1.4, 0.0, 1.6)
    points, truth = spinning_scan(HDL32_ELEVATIONS, [300] * 32, seed=2, origin=origin)
    np.testing.assert_array_equal(beam_ids_from_elevation(points, 32, origin=origin), truth)
    np.testing.assert_allclose(elevation_deg(points[truth == 7], origin), HDL32_ELEVATIONS[7], atol=1e-3)


def test_rare_outliers_do_not_claim_a_beam():
    points, truth = spinning_scan(HDL32_ELEVATIONS, [500] * 32, seed=3)
    outliers = np.array([[0.3, 0.1, -0.6, 0.0], [0.2, -0.2, -0.5, 0.0], [0.5, 0.0, 0.9, 0.0]], np.float32)
    ids = beam_ids_from_elevation(np.concatenate([points, outliers]), 32)
    np.testing.assert_array_equal(ids[: len(points)], truth)
    assert ids[-3] == 0 and ids[-2] == 0 and ids[-1] == 31  # clamped onto the extreme beams


def test_fewer_distinct_elevations_than_beams():
    points, truth = spinning_scan([-10.0, 0.0, 5.0], [50, 60, 70], seed=4)
    ids = beam_ids_from_elevation(points, 16)
    np.testing.assert_array_equal(ids, truth)
    assert beam_ids_from_elevation(points, 1).max() == 0
    with pytest.raises(ValueError, match="num_beams"):
        beam_ids_from_elevation(points, 0)


def test_keep_every_nth_beam_keeps_exactly_those_beams():
    points, truth = spinning_scan(HDL32_ELEVATIONS, [200] * 32, seed=6)
    kept = keep_every_nth_beam(points, 4, 32)
    assert set(np.unique(kept[:, 3]).astype(int)) == {0, 4, 8, 12, 16, 20, 24, 28}
    assert len(kept) == 8 * 200 and kept.shape[1] == 4
    # rows keep their original order and values
    np.testing.assert_array_equal(kept, points[truth % 4 == 0])
    shifted = keep_every_nth_beam(points, 4, 32, offset=1)
    assert set(np.unique(shifted[:, 3]).astype(int)) == {1, 5, 9, 13, 17, 21, 25, 29}
    np.testing.assert_array_equal(keep_every_nth_beam(points, 2, 32, beam_ids=truth), points[truth % 2 == 0])
    np.testing.assert_array_equal(keep_every_nth_beam(points, 1, 32), points)
    with pytest.raises(ValueError, match="offset"):
        keep_every_nth_beam(points, 4, 32, offset=4)
    with pytest.raises(ValueError, match="beam_ids"):
        keep_every_nth_beam(points, 4, 32, beam_ids=truth[:-1])


def test_random_point_dropout_is_a_seeded_ordered_subset():
    points = np.random.default_rng(0).normal(size=(1000, 4)).astype(np.float32)
    points[:, 3] = np.arange(1000)  # row ids
    kept = random_point_dropout(points, 0.25, seed=7)
    assert kept.shape == (750, 4)
    assert np.all(np.diff(kept[:, 3]) > 0)  # ordered subset, no duplicates
    np.testing.assert_array_equal(kept, points[kept[:, 3].astype(int)])
    np.testing.assert_array_equal(kept, random_point_dropout(points, 0.25, seed=7))
    assert not np.array_equal(kept, random_point_dropout(points, 0.25, seed=8))
    assert len(random_point_dropout(points, 0.0, seed=1)) == 1000
    assert len(random_point_dropout(points, 1.0, seed=1)) == 0
    with pytest.raises(ValueError, match="drop_ratio"):
        random_point_dropout(points, 1.5)


def test_point_dropout_follows_the_paper_rule():
    points = np.zeros((4000, 4), dtype=np.float32)
    points[:, 3] = np.arange(4000)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(point_dropout(points, 0.0, 0.25, 500, rng), points)
    assert len(point_dropout(points, 1.0, 1.0, 500, rng)) == 4000     # rho = 1 keeps all
    sizes = np.array([len(point_dropout(points, 0.5, 0.25, 500, rng)) for _ in range(2000)])
    applied = sizes < 4000
    assert 0.45 < applied.mean() < 0.55                                 # p_apply
    assert sizes.min() >= 1000                                          # floor(rho_min * N)
    kept_ratio = sizes[applied] / 4000
    assert abs(kept_ratio.mean() - 0.625) < 0.02                        # E[rho], rho ~ U[0.25, 1]
    # N_keep = max(N_min, floor(rho N)): a small cloud is never thinned below N_min
    small = points[:600]
    assert all(len(point_dropout(small, 1.0, 0.25, 500, rng)) >= 500 for _ in range(50))
    assert len(point_dropout(points[:300], 1.0, 0.25, 500, rng)) == 300
    kept = point_dropout(points, 1.0, 0.25, 500, np.random.default_rng(3))
    assert np.all(np.diff(kept[:, 3]) > 0)
    np.testing.assert_array_equal(kept, point_dropout(points, 1.0, 0.25, 500, np.random.default_rng(3)))
    with pytest.raises(ValueError, match="p_apply"):
        point_dropout(points, 1.5, 0.25, 500, rng)


def test_beam_ids_agree_with_the_nuscenes_ring_channel(shared_data):
    """Real check: nuScenes .pcd.bin carries the ring id that cvsd_model.io drops."""
    path = next((shared_data / "nuscenes_sample").glob("*LIDAR_TOP*.pcd.bin"))
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 5)
    raw = raw[np.linalg.norm(raw[:, :3], axis=1) >= 1.0]  # no returns from the ego body
    ring = raw[:, 4].astype(int)
    ids = beam_ids_from_elevation(raw[:, :3], 32)
    # Ego-motion compensation bends near-range elevations of the low beams; the upper beams
    # (far returns) are recovered exactly.
    assert (ids == ring).mean() > 0.8
    assert (ids[ring >= 13] == ring[ring >= 13]).mean() > 0.99


def test_random_yaw_offset_is_a_planar_motion_within_bounds():
    from cvsd_model.data.augment import random_yaw_offset
    rng = np.random.default_rng(5)
    yaws, lengths = [], []
    for _ in range(400):
        T = random_yaw_offset(rng, max_translation_m=10.0)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[2, :3], [0.0, 0.0, 1.0], atol=1e-12)  # rotation about z only
        assert T[2, 3] == 0.0 and np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
        yaws.append(np.arctan2(T[1, 0], T[0, 0]))
        lengths.append(np.hypot(T[0, 3], T[1, 3]))
    # the whole +-180 deg and 0-10 m ranges are used, nothing beyond
    assert max(lengths) <= 10.0 and min(lengths) < 0.5 and max(lengths) > 9.5
    assert min(yaws) < -3.0 and max(yaws) > 3.0
