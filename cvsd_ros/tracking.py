"""Where to search for the next fix: odometry between fixes, and the widening rule (plain Python).

A global relocalizer that registers every scan against the whole map pays for the whole map on
every scan. Between fixes the robot's odometry (nav_msgs/Odometry or TF odom -> base_link) says
where it has gone, so the next search can be centred on the pose it predicts and restricted to
the submaps near it. The rule, which `SearchPolicy` implements and the tests pin down:

1. **No anchor** (start-up, after ``~/relocalize``, after an ambiguity): search the whole map.
2. **Anchor** (the last accepted fix, or an ``initialpose`` hint): search the submaps within
   `radius` of the position the anchor predicts now: ``T_map_base(anchor) * T_odom_base(anchor)^-1
   * T_odom_base(now)``; without odometry the anchor's own position. The radius starts at
   ``tracking_radius`` for a fix and at the hint's 3-sigma radius for a hint.
3. **Failures widen**: a query whose best result is below ``min_confidence``, or is confident but
   farther from the prediction than the gate (``gate_translation`` / ``gate_rotation_deg`` with
   odometry; for a hint its 3-sigma radius and yaw sigma; without odometry after a fix no gate,
   only the region), is a failure. After every ``widen_after`` consecutive
   failures the radius is multiplied by ``widen_factor`` and the gate is lifted (the point of
   widening is to leave a wrong anchor); once it covers the map the anchor is dropped
   (rule 1).
4. **A wrong-but-confident fix cannot trap it**: every ``global_check_every`` accepted fixes of a
   track, the next query is searched over the whole map instead. If that search's confident result
   disagrees with the prediction beyond the gate, the fix is withheld (not published) and the
   anchor dropped, so the search is global again from the next query on. A wrong track therefore
   outlives at most ``global_check_every`` fixes unless the whole-map search itself prefers it
   (then no rule on this map can tell). A global check that finds nothing confident changes
   nothing: the track stays.
"""
from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "se3_inverse",
    "yaw_of",
    "pose_difference",
    "OdometryBuffer",
    "SearchSettings",
    "Hint",
    "SearchRegion",
    "SearchPolicy",
]


def se3_inverse(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def yaw_of(T: np.ndarray) -> float:
    """Heading [rad] of a pose: the angle of its x axis in the XY plane."""
    return math.atan2(float(T[1, 0]), float(T[0, 0]))


def pose_difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation [m], rotation [deg]) between two poses."""
    delta = se3_inverse(A) @ np.asarray(B, dtype=np.float64)
    angle = Rotation.from_matrix(delta[:3, :3]).magnitude()
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), math.degrees(float(angle))


class OdometryBuffer:
    """Recent T_odom_base by stamp (from nav_msgs/Odometry), interpolated at a query's stamp.

    Poses are kept for `horizon_s` behind the newest one. `at(stamp)` interpolates between the
    two neighbouring poses (linear position, slerp rotation); a stamp before the oldest or more
    than `max_extrapolation_s` after the newest gives None, because a guess there could centre
    the search on the wrong place.
    """

    def __init__(self, horizon_s: float = 30.0, max_extrapolation_s: float = 0.5):
        self.horizon_ns = int(horizon_s * 1e9)
        self.max_extrapolation_ns = int(max_extrapolation_s * 1e9)
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, T_odom_base: np.ndarray) -> None:
        T = np.asarray(T_odom_base, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("odometry pose must be a finite 4 x 4 matrix")
        with self._lock:
            if self._stamps and stamp_ns < self._stamps[-1] - self.horizon_ns:
                return  # far older than what we hold: a replayed or reset source; ignore
            index = bisect.bisect_left(self._stamps, stamp_ns)
            if index < len(self._stamps) and self._stamps[index] == stamp_ns:
                self._poses[index] = T
            else:
                self._stamps.insert(index, stamp_ns)
                self._poses.insert(index, T)
            cutoff = self._stamps[-1] - self.horizon_ns
            drop = bisect.bisect_left(self._stamps, cutoff)
            del self._stamps[:drop], self._poses[:drop]

    def clear(self) -> None:
        with self._lock:
            self._stamps.clear()
            self._poses.clear()

    def at(self, stamp_ns: int) -> Optional[np.ndarray]:
        with self._lock:
            if not self._stamps or stamp_ns < self._stamps[0]:
                return None
            if stamp_ns >= self._stamps[-1]:
                return self._poses[-1].copy() if stamp_ns - self._stamps[-1] <= self.max_extrapolation_ns else None
            hi = bisect.bisect_right(self._stamps, stamp_ns)
            lo = hi - 1
            t0, t1 = self._stamps[lo], self._stamps[hi]
            A, B = self._poses[lo], self._poses[hi]
        alpha = (stamp_ns - t0) / (t1 - t0)
        out = np.eye(4)
        out[:3, 3] = (1 - alpha) * A[:3, 3] + alpha * B[:3, 3]
        out[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))(alpha).as_matrix()
        return out


@dataclass(frozen=True)
class SearchSettings:
    """The parameters of the rule in the module docstring (node parameters of the same names)."""

    tracking_radius: float = 30.0       # [m] around the predicted position after a fix
    widen_after: int = 3                # consecutive failures before each widening step
    widen_factor: float = 2.0           # radius multiplier per step
    gate_translation: float = 2.0       # [m] a tracked fix farther than this from the prediction fails
    gate_rotation_deg: float = 10.0     # [deg] ... or rotated more than this
    global_check_every: int = 10        # accepted fixes of a track between two whole-map checks (0: never)

    def __post_init__(self) -> None:
        if not (self.tracking_radius > 0 and math.isfinite(self.tracking_radius)):
            raise ValueError(f"tracking_radius must be > 0 m, got {self.tracking_radius}")
        if self.widen_after < 1:
            raise ValueError(f"widen_after must be >= 1, got {self.widen_after}")
        if not self.widen_factor > 1:
            raise ValueError(f"widen_factor must be > 1, got {self.widen_factor}")
        if not (self.gate_translation > 0 and self.gate_rotation_deg > 0):
            raise ValueError("gate_translation and gate_rotation_deg must be > 0")
        if self.global_check_every < 0:
            raise ValueError(f"global_check_every must be >= 0, got {self.global_check_every}")


@dataclass(frozen=True)
class Hint:
    """A pose hint (initialpose): T_map_base with its XY and yaw standard deviations."""

    T_map_base: np.ndarray
    sigma_xy: float       # [m]
    sigma_yaw: float      # [rad]; >= pi means "any heading"


@dataclass(frozen=True)
class SearchRegion:
    """Where one query is searched: the submaps within `radius` of the predicted position
    (radius inf: the whole map). `predicted` is also what a result must agree with (within the
    gate) to be accepted; None: nothing to agree with."""

    predicted: Optional[np.ndarray]     # T_map_base predicted for the query, or None
    radius: float
    gate_translation: float
    gate_rotation_deg: float            # >= 180: heading not gated
    reason: str                         # global | tracking | hint | widened | global_check

    @property
    def is_global(self) -> bool:
        return self.predicted is None or math.isinf(self.radius)

    @property
    def centre_xy(self) -> Optional[tuple[float, float]]:
        return None if self.is_global else (float(self.predicted[0, 3]), float(self.predicted[1, 3]))

    def agrees(self, T_map_base: np.ndarray) -> bool:
        """Is a result within the gate of the prediction (always true for a global search)?"""
        if self.predicted is None:
            return True
        translation, rotation = pose_difference(self.predicted, T_map_base)
        return translation <= self.gate_translation and rotation <= self.gate_rotation_deg


class SearchPolicy:
    """The rule of the module docstring. `map_extent` is the map's XY diagonal [m]: a radius
    that reaches it is the whole map. Thread-safe (the node's executor sets hints, the worker
    asks for regions and records outcomes)."""

    def __init__(self, settings: SearchSettings | None = None, map_extent: float = math.inf):
        self.settings = settings or SearchSettings()
        self.map_extent = float(map_extent)
        self._lock = threading.Lock()
        self._anchor: Optional[np.ndarray] = None        # T_map_base at the anchor
        self._anchor_odom: Optional[np.ndarray] = None   # T_odom_base at the anchor
        self._radius = math.inf
        self._gate = (math.inf, 360.0)
        self._kind = "global"
        self._failures = 0
        self._fixes_since_check = 0

    # -- anchors ----------------------------------------------------------------------------

    def clear(self) -> None:
        """Forget everything: the next search is global."""
        with self._lock:
            self._drop()

    def _drop(self) -> None:
        self._anchor = self._anchor_odom = None
        self._radius, self._gate, self._kind = math.inf, (math.inf, 360.0), "global"
        self._failures = self._fixes_since_check = 0

    def set_hint(self, hint: Hint, T_odom_base: Optional[np.ndarray], min_radius: float) -> float:
        """Anchor on a pose hint; returns the search radius used (>= min_radius, >= 3 sigma)."""
        radius = max(float(min_radius), 3.0 * float(hint.sigma_xy))
        yaw_gate = 360.0 if hint.sigma_yaw >= math.pi else max(math.degrees(3.0 * hint.sigma_yaw),
                                                                 self.settings.gate_rotation_deg)
        with self._lock:
            self._anchor = np.asarray(hint.T_map_base, dtype=np.float64).copy()
            self._anchor_odom = None if T_odom_base is None else np.asarray(T_odom_base, dtype=np.float64).copy()
            self._radius, self._gate, self._kind = radius, (radius, yaw_gate), "hint"
            self._failures = self._fixes_since_check = 0
        return radius

    @property
    def anchored(self) -> bool:
        return self._anchor is not None

    # -- per query --------------------------------------------------------------------------

    def region(self, T_odom_base: Optional[np.ndarray]) -> SearchRegion:
        """Where to search a query whose odometry pose is T_odom_base (None: unknown)."""
        s = self.settings
        with self._lock:
            if self._anchor is None:
                return SearchRegion(None, math.inf, math.inf, 360.0, "global")
            no_odometry = self._anchor_odom is None or T_odom_base is None
            if s.global_check_every and self._fixes_since_check >= s.global_check_every:
                # Without odometry the robot may be anywhere within the region it would have searched.
                gate = (self._radius, 360.0) if no_odometry else self._gate
                return SearchRegion(self._predict(T_odom_base), math.inf, gate[0], gate[1], "global_check")
            predicted = self._predict(T_odom_base)
            kind = "widened" if self._failures >= s.widen_after else self._kind
            gate = self._gate
            if self._kind == "tracking" and no_odometry:
                # Without odometry the prediction is only "near the last fix": the region bounds
                # the search, but there is no motion to check a result against.
                gate = (math.inf, 360.0)
            elif kind == "widened":
                # Widening exists to leave a wrong anchor: whatever the wider region finds counts.
                gate = (math.inf, 360.0)
            return SearchRegion(predicted, self._radius, gate[0], gate[1], kind)

    def _predict(self, T_odom_base: Optional[np.ndarray]) -> np.ndarray:
        if self._anchor_odom is None or T_odom_base is None:
            return self._anchor.copy()
        return self._anchor @ se3_inverse(self._anchor_odom) @ np.asarray(T_odom_base, dtype=np.float64)

    def record(self, region: SearchRegion, accepted: bool, T_map_base: Optional[np.ndarray],
               T_odom_base: Optional[np.ndarray]) -> str:
        """Record a query's outcome; returns the verdict on its result:
        'accepted' (publish it), 'rejected' (low confidence) or 'inconsistent' (confident but
        against the prediction: withheld)."""
        s = self.settings
        with self._lock:
            if region.reason == "global_check":
                if not accepted:
                    self._fixes_since_check = 0   # nothing confident elsewhere: the track stays
                    return "rejected"
                if not region.agrees(T_map_base):
                    self._drop()                  # two confident answers disagree: start over
                    return "inconsistent"
                self._anchor_at(T_map_base, T_odom_base)
                self._fixes_since_check = 0
                return "accepted"
            if accepted and region.agrees(T_map_base):
                self._anchor_at(T_map_base, T_odom_base)
                # A whole-map search is itself the check; fixes from a restricted search count.
                self._fixes_since_check = 0 if region.is_global else self._fixes_since_check + 1
                return "accepted"
            verdict = "inconsistent" if accepted else "rejected"
            if self._anchor is not None:
                self._failures += 1
                if self._failures % s.widen_after == 0:
                    self._radius *= s.widen_factor
                    if self._radius >= self.map_extent:
                        self._drop()
            return verdict

    def _anchor_at(self, T_map_base: np.ndarray, T_odom_base: Optional[np.ndarray]) -> None:
        self._anchor = np.asarray(T_map_base, dtype=np.float64).copy()
        self._anchor_odom = None if T_odom_base is None else np.asarray(T_odom_base, dtype=np.float64).copy()
        self._radius = self.settings.tracking_radius
        self._gate = (self.settings.gate_translation, self.settings.gate_rotation_deg)
        self._kind, self._failures = "tracking", 0

    def snapshot(self) -> dict:
        with self._lock:
            return {"search": self._kind if self._anchor is not None else "global",
                    "search_radius_m": self._radius, "consecutive_failures": self._failures,
                    "fixes_since_global_check": self._fixes_since_check}
