"""cvsd_ros.tracking: odometry interpolation and the search rule (centre, widen, gate, global check).

Poses are built by hand (yaw + translation), so every expected region centre, radius and verdict
below is computed here independently of the code under test.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cvsd_ros.tracking import Hint, OdometryBuffer, SearchPolicy, SearchSettings, pose_difference, se3_inverse


def pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = [x, y]
    return T


S = 1_000_000_000  # ns per s


def test_odometry_buffer_interpolates_and_refuses_to_guess():
    odom = OdometryBuffer(horizon_s=10.0, max_extrapolation_s=0.5)
    odom.add(10 * S, pose(0.0, 0.0, 0.0))
    odom.add(12 * S, pose(2.0, 4.0, 90.0))
    mid = odom.at(11 * S)
    assert mid[:2, 3] == pytest.approx([1.0, 2.0])
    assert math.degrees(math.atan2(mid[1, 0], mid[0, 0])) == pytest.approx(45.0)
    assert odom.at(12 * S + S // 4)[:2, 3] == pytest.approx([2.0, 4.0])  # within 0.5 s: the newest
    assert odom.at(13 * S) is None       # too far past the newest
    assert odom.at(9 * S) is None        # before the oldest
    odom.add(30 * S, pose(5.0, 5.0))     # the horizon drops what is more than 10 s older
    assert len(odom) == 1 and odom.at(12 * S) is None
    with pytest.raises(ValueError, match="finite"):
        odom.add(31 * S, np.full((4, 4), np.nan))


def test_without_an_anchor_the_whole_map_is_searched():
    region = SearchPolicy().region(None)
    assert region.is_global and region.reason == "global" and region.agrees(pose(1e4, -1e4, 170.0))


def test_after_a_fix_the_search_follows_odometry():
    policy = SearchPolicy(SearchSettings(tracking_radius=25.0))
    fix = pose(100.0, 50.0, 90.0)           # the robot faces +y in the map
    odom_at_fix = pose(3.0, 0.0, 0.0)       # ... and +x in odom
    verdict = policy.record(policy.region(None), True, fix, odom_at_fix)
    assert verdict == "accepted"
    # It drives 10 m forward in odom (its own +x): in the map that is 10 m along +y.
    region = policy.region(pose(13.0, 0.0, 0.0))
    assert region.reason == "tracking" and region.radius == 25.0
    assert region.centre_xy == pytest.approx((100.0, 60.0))
    assert pose_difference(region.predicted, pose(100.0, 60.0, 90.0)) == pytest.approx((0.0, 0.0), abs=1e-9)
    # A result 1 m from the prediction agrees; one 5 m away or 20 deg off does not.
    assert region.agrees(pose(100.5, 60.8, 92.0))
    assert not region.agrees(pose(100.0, 65.0, 90.0)) and not region.agrees(pose(100.0, 60.0, 110.0))


def test_failures_widen_the_search_step_by_step_to_the_whole_map():
    policy = SearchPolicy(SearchSettings(tracking_radius=10.0, widen_after=2, widen_factor=2.0), map_extent=70.0)
    policy.record(policy.region(None), True, pose(0.0, 0.0), None)
    radii = []
    for _ in range(8):
        region = policy.region(None)
        radii.append(region.radius)
        policy.record(region, False, None, None)
    # 10, 10 (2 failures) -> 20, 20 -> 40, 40 -> 80 >= 70 m: the whole map, anchor dropped.
    assert radii[:6] == [10.0, 10.0, 20.0, 20.0, 40.0, 40.0]
    assert math.isinf(radii[6]) and not policy.anchored
    # Widened regions say so.
    policy.record(policy.region(None), True, pose(0.0, 0.0), None)
    policy.record(policy.region(None), False, None, None)
    policy.record(policy.region(None), False, None, None)
    assert policy.region(None).reason == "widened"


def test_a_confident_fix_against_odometry_is_withheld_and_counts_as_a_failure():
    policy = SearchPolicy(SearchSettings(tracking_radius=30.0, widen_after=1, gate_translation=2.0))
    policy.record(policy.region(None), True, pose(0.0, 0.0), pose(0.0, 0.0))
    region = policy.region(pose(1.0, 0.0))                    # odometry: 1 m forward
    assert policy.record(region, True, pose(8.0, 0.0), pose(1.0, 0.0)) == "inconsistent"
    assert policy.snapshot()["consecutive_failures"] == 1 and policy.region(pose(1.0, 0.0)).radius == 60.0
    # The anchor did not move to the withheld pose: the next prediction is still from the old fix.
    assert policy.region(pose(2.0, 0.0)).centre_xy == pytest.approx((2.0, 0.0))
    assert policy.record(policy.region(pose(2.0, 0.0)), True, pose(2.3, 0.1), pose(2.0, 0.0)) == "accepted"


def test_a_hint_bounds_position_and_heading_by_its_covariance():
    policy = SearchPolicy(SearchSettings(gate_rotation_deg=10.0))
    radius = policy.set_hint(Hint(pose(50.0, 0.0, 30.0), sigma_xy=10.0, sigma_yaw=math.radians(15.0)), None, 20.0)
    assert radius == 30.0                                          # 3 sigma > 20 m minimum
    region = policy.region(None)
    assert region.reason == "hint" and region.centre_xy == (50.0, 0.0)
    assert region.agrees(pose(70.0, 10.0, 70.0))                  # 22 m, 40 deg: inside 30 m / 45 deg
    assert not region.agrees(pose(50.0, 0.0, 80.0))               # 50 deg off the hinted heading
    assert not region.agrees(pose(85.0, 0.0, 30.0))               # 35 m away
    # sigma_yaw >= pi: any heading.
    policy.set_hint(Hint(pose(50.0, 0.0, 30.0), 10.0, math.pi), None, 20.0)
    assert policy.region(None).agrees(pose(50.0, 0.0, -150.0))


def test_a_wrong_but_confident_track_is_broken_by_the_global_check():
    """A wrong fix at A, then odometry-consistent (wrong) tracking around A: after
    global_check_every fixes one query searches the whole map; it finds the robot at B, far from
    the prediction: that fix is withheld, the anchor dropped, and the next global search anchors
    the track at B."""
    policy = SearchPolicy(SearchSettings(global_check_every=3))
    wrong, true = pose(0.0, 0.0), pose(500.0, 0.0)
    policy.record(policy.region(None), True, wrong, pose(0.0, 0.0))       # the wrong start
    for k in range(1, 4):                                                 # three tracked fixes at A
        odom = pose(float(k), 0.0)
        region = policy.region(odom)
        assert region.reason == "tracking"
        assert policy.record(region, True, wrong @ odom, odom) == "accepted"
    odom = pose(4.0, 0.0)
    check = policy.region(odom)
    assert check.reason == "global_check" and check.is_global
    assert check.centre_xy is None and check.predicted[:2, 3] == pytest.approx([4.0, 0.0])
    assert policy.record(check, True, true, odom) == "inconsistent"
    assert not policy.anchored
    region = policy.region(pose(5.0, 0.0))
    assert region.is_global and region.reason == "global"
    assert policy.record(region, True, true, pose(5.0, 0.0)) == "accepted"
    assert policy.region(pose(6.0, 0.0)).centre_xy == pytest.approx((501.0, 0.0))


def test_a_global_check_that_agrees_or_finds_nothing_keeps_the_track():
    policy = SearchPolicy(SearchSettings(global_check_every=1))
    policy.record(policy.region(None), True, pose(0.0, 0.0), pose(0.0, 0.0))   # global: itself a check
    first = policy.region(pose(0.5, 0.0))
    assert first.reason == "tracking"
    policy.record(first, True, pose(0.5, 0.0), pose(0.5, 0.0))
    check = policy.region(pose(1.0, 0.0))
    assert check.reason == "global_check"
    assert policy.record(check, False, None, pose(1.0, 0.0)) == "rejected"    # nothing confident elsewhere
    assert policy.anchored and policy.region(pose(1.0, 0.0)).reason == "tracking"
    policy.record(policy.region(pose(1.0, 0.0)), True, pose(1.0, 0.0), pose(1.0, 0.0))
    check = policy.region(pose(2.0, 0.0))
    assert policy.record(check, True, pose(2.1, 0.0), pose(2.0, 0.0)) == "accepted"
    assert policy.region(pose(3.0, 0.0)).reason == "tracking"


def test_settings_are_validated():
    with pytest.raises(ValueError, match="tracking_radius"):
        SearchSettings(tracking_radius=0.0)
    with pytest.raises(ValueError, match="widen_factor"):
        SearchSettings(widen_factor=1.0)
    with pytest.raises(ValueError, match="widen_after"):
        SearchSettings(widen_after=0)


def test_se3_inverse():
    T = pose(3.0, -2.0, 40.0)
    T[2, 3] = 1.5
    assert np.allclose(se3_inverse(T) @ T, np.eye(4))
