"""Relocalization against a prior map, in plain Python (no rclpy): what `register_node` runs.

The node only converts messages and publishes; everything that decides something lives here so
that tests can drive it directly:

- **Map handling** (cvsd_ros.prior_map: layout, description, fingerprint): a map that arrives
  again unchanged (a transient_local re-delivery, a restarted map server) is not described again;
  a different map replaces it.
- **Search** (`cvsd_ros.tracking`, `SubmapMap.select`): where the next query is searched: the
  whole map, or after a fix / an ``initialpose`` hint the submaps near the pose odometry
  predicts, widening after failures (the rule is in cvsd_ros.tracking's docstring).
- **Registration** (`Relocalizer.localize`): start poses first (odometry's prediction, or the
  BEV place search's (place, heading) pairs, levelled by T_base_sensor): with the recipe's pose
  verification (cvsd_model.verify) every start gets a quick fine stage and check on
  `SearchBudget.quick_points` of the query's points against the whole map, the `refine` best
  distinct ones a full one; each candidate's confidence is its P(right) given the distinct
  others (cvsd_model.verify.exclusive_confidence: twin places leave neither confident). Only
  when no start is confident is the query described and registered against the places'
  submaps (or, with more submaps in the region than ``screen_keep``, those the descriptor
  screen of cvsd_ros.map_search picks), each registration verified against the whole map, and
  only while it is expected to end within `SearchBudget.max_seconds`. The confident result
  that agrees with the prediction wins, then the most confident; every pose tried is kept as a
  ranked candidate. Poses are reported for the base frame (``T_map_sensor * T_base_sensor^-1``)
  and, with odometry, as ``map -> odom``.
- **Covariance** (cvsd_ros.pose_covariance; verified poses: the point-to-plane information of
  cvsd_model.verify.information_covariance, so an unconstrained direction gets a large
  variance): see their docstrings.
- **Workers** (`Relocalizer.start`/`submit_query`/`submit_map`): one thread registers queries,
  another prepares maps, so a new map is described in the background while the current one
  keeps serving. Queries go into a slot of size one: a new query replaces the waiting one
  (counted as dropped), so the newest query always wins, memory stays bounded and the caller
  never blocks. A query older than ``max_scan_age`` when it arrives or when its turn comes is
  dropped (counted). With a ``map_cache`` a map described once is read from disk next time.
"""
from __future__ import annotations

import math
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Optional

import numpy as np
import torch

from cvsd_model.registration import Registrator, RegistrationResult
from cvsd_ros.prior_map import (Cancelled, MapSettings, Submap, SubmapMap, attach_fine_surface, build_map,
                                describe_submaps, fine_target, map_fingerprint,
                                split_into_submaps, voxel_downsample)
from cvsd_model.verify import distinct, distinct_matrix, exclusive_confidence, information_covariance
from cvsd_ros.pose_covariance import MAX_VARIANCE, CovarianceFloor, covariance_at_base, pose_covariance
from cvsd_ros.tracking import Hint, SearchPolicy, SearchRegion, SearchSettings, se3_inverse

__all__ = [
    "MODES",
    "Cancelled",
    "MapSettings",
    "Submap",
    "SubmapMap",
    "Candidate",
    "FrameError",
    "Localization",
    "RelocalizeTicket",
    "covariance_at_base",
    "QueryJob",
    "RelocalizerStats",
    "Relocalizer",
    "voxel_downsample",
    "split_into_submaps",
    "build_map",
    "map_fingerprint",
    "pose_covariance",
    "CovarianceFloor",
    "SearchBudget",
]

MODES = ("continuous", "on_demand")

@dataclass(frozen=True)
class SearchBudget:
    """How much the search of one query may spend (with the recipe's pose verification).

    quick_points: query points of the quick fine stage and check at every start (all places of
                  the BEV search are compared, not the first confident one: ambiguity).
    quick_reach:  [m] the quick fine stage first runs with this correspondence distance, then with
                  the recipe's (a start from the place search is off by up to a 2 m cell).
    refine:       the best quick starts, distinct poses, refined (up to fine_points of the query's
                  fine points: more add time, not accuracy) and verified fully.
    max_seconds:  [s] a registration (the fallback after the starts) begins only when it is
                  expected (the running mean of the last ones) to end within this much of the
                  query's search; the answer is then the best verified pose so far.
    """

    quick_points: int = 1000
    quick_reach: float = 3.0
    refine: int = 2
    fine_points: int = 8000
    max_seconds: float = 2.0

    def __post_init__(self) -> None:
        if self.quick_points < 10 or self.refine < 1 or self.fine_points < self.quick_points:
            raise ValueError(f"search budget needs quick_points >= 10, refine >= 1 and fine_points >= quick_points, "
                             f"got {self}")
        if not (math.isfinite(self.max_seconds) and self.max_seconds > 0):
            raise ValueError(f"search budget max_seconds must be > 0, got {self.max_seconds}")


class FrameError(RuntimeError):
    """A transform a query needs (base <- sensor at its stamp) is not available."""


@dataclass
class QueryJob:
    """One query to register. `stamp` and `frame_id` are the cloud's header, passed through
    untouched (every result is reported with them); `received_at` is time.monotonic() at receipt
    (for latency). `T_base_sensor` (the cloud's frame in base_frame) and `T_odom_base` (odometry
    at the stamp, None when unknown) are filled in by `Relocalizer.resolve_frames` in the worker,
    just before registration, when TF at the stamp has had time to arrive."""

    points: np.ndarray
    stamp: Any = None
    frame_id: str = ""
    received_at: float = field(default_factory=time.monotonic)
    T_base_sensor: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_odom_base: Optional[np.ndarray] = None

    @property
    def stamp_ns(self) -> int:
        """The stamp in nanoseconds; 0 for none (an unstamped cloud: its age is unknown)."""
        if self.stamp is None:
            return 0
        if isinstance(self.stamp, (int, np.integer)):
            return int(self.stamp)
        return int(self.stamp.sec) * 1_000_000_000 + int(self.stamp.nanosec)


@dataclass
class Candidate:
    """One pose the search tried (a start's fine stage, or a submap's registration), as a base
    pose in the map. With pose verification `confidence` is the verified P(right), times the
    ambiguity factor for the best candidate (see Relocalizer._ranked)."""

    T_map_base: np.ndarray
    confidence: float
    num_inliers: int
    submap_index: int
    agrees: bool                 # within the search region's gate of the prediction
    verification: Any = None     # cvsd_model.verify.Verification with verify.enabled
    #: The most likely distinct alternative's P(right) (0: none); `confidence` accounts for all.
    ambiguity: float = 0.0
    refined: bool = True         # False: only the quick fine stage of a start ran
    origin: str = "start"        # start (a place or the prediction, fine stage) | registration

    @property
    def reasons(self) -> tuple[str, ...]:
        out = tuple(self.verification.reasons) if self.verification is not None else ()
        if self.ambiguity > 0.05:
            out += (f"ambiguous: a distinct pose fits with probability {self.ambiguity:.2f}",)
        return out


@dataclass
class Localization:
    """The outcome of registering one query against the map.

    `accepted` means: publish it. It needs confidence >= min_confidence and a result that agrees
    with the search's prediction (see cvsd_ros.tracking); `verdict` says which test failed.
    """

    job: QueryJob
    transform: np.ndarray        # (4, 4) T_map_sensor: the query cloud's frame in the map
    T_map_base: np.ndarray       # (4, 4) the base frame in the map (= transform * T_base_sensor^-1)
    T_map_odom: Optional[np.ndarray]   # T_map_base * T_odom_base^-1, None without odometry
    confidence: float
    accepted: bool
    verdict: str                 # accepted | rejected (low confidence) | inconsistent (see tracking)
    num_inliers: int
    num_correspondences: int
    covariance: np.ndarray       # (6, 6) of T_map_base, see pose_covariance and covariance_at_base
    submap_index: int
    submaps_searched: int        # aligned against: registered (RANSAC + LGR) or fine stage from a start
    submaps_screened: int        # in the search region (the descriptor screen compares them when it runs)
    search: SearchRegion
    candidates: list[Candidate]  # every pose tried (fine-stage starts, registrations), best first
    registration_seconds: float  # the whole search: starts, fine stage, describe, screen, register
    result: RegistrationResult | None = None
    #: Seconds per step of the search: "starts" (place search or prediction), "fine_starts" (the
    #: fine stage from them), and when no start settled it "describe", "screen", "register".
    timings: dict[str, float] = field(default_factory=dict)
    #: What speaks against the pose (pose verification's reasons, ambiguity), for diagnostics.
    reasons: tuple[str, ...] = ()


@dataclass
class RelocalizerStats:
    """Counters and last values, read as a consistent snapshot for diagnostics."""

    state: str = "waiting_for_map"
    queries_received: int = 0
    queries_dropped: int = 0          # replaced in the slot by a newer query before registration
    queries_ignored: int = 0          # on_demand mode with no pending request
    queries_stale: int = 0            # older than max_scan_age when their turn came
    queries_registered: int = 0
    poses_accepted: int = 0
    poses_rejected: int = 0           # below min_confidence
    poses_inconsistent: int = 0       # confident, but against the search's prediction
    registration_errors: int = 0
    frame_errors: int = 0             # no base <- sensor transform at the query's stamp
    bad_messages: int = 0             # counted by the caller (malformed input)
    maps_loaded: int = 0
    map_errors: int = 0
    map_cache_hits: int = 0
    map_input_points: int = 0
    map_points: int = 0
    map_submaps: int = 0
    map_describe_seconds: float = 0.0
    map_describing: bool = False      # a map is being prepared (the current one keeps serving)
    map_descriptors: str = "none"     # the current map's descriptors: pending | describing | ready | failed
    last_confidence: float = float("nan")
    last_inliers: int = 0
    last_registration_seconds: float = float("nan")
    last_submaps_searched: int = 0
    last_submaps_screened: int = 0
    last_search: str = ""
    last_candidates: tuple[float, ...] = ()
    last_reasons: str = ""            # what spoke against the last pose (pose verification, ambiguity)
    last_error: str = ""
    last_query_stamp: Any = None      # stamp of the query behind last_confidence
    pending_queries: int = 0          # 0 or 1: the slot
    busy: bool = False


class RelocalizeTicket:
    """The outcome of the first registration of a query received after a ~/relocalize request."""

    def __init__(self, requested_at: float):
        self.requested_at = requested_at
        self._done = threading.Event()
        self.localization: Localization | None = None
        self.error: str = ""

    def _finish(self, localization: Localization | None, error: str = "") -> None:
        self.localization, self.error = localization, error
        self._done.set()

    def wait(self, timeout: float) -> bool:
        return self._done.wait(timeout)


class Relocalizer:
    """The relocalization logic with its worker threads (see the module docstring).

    on_localization(Localization), on_map(SubmapMap) and on_error(stage, message, job) are
    called from the worker threads (or from the caller's thread for the synchronous `localize`
    and `load_map`). They must not block for long; exceptions they raise are logged to the
    error callback, never kill a worker.

    resolve_frames(job) -> job fills QueryJob.T_base_sensor / T_odom_base (the node's TF and
    odometry lookups; raise FrameError when the base <- sensor transform is missing).
    now_ns() -> the clock query stamps are compared with (ROS time in the node, so sim time
    works); with max_scan_age > 0 [s] a query older than that when its turn comes is dropped.
    screen_keep > 0: when more submaps than that are in the search region, all are screened
    by descriptor agreement (cvsd_ros.map_search) and only the best screen_keep are registered.
    map_cache: a cvsd_ros.map_cache.MapCache, so a map described once is not described again.
    """

    def __init__(
        self,
        registrator: Registrator,
        map_settings: MapSettings,
        *,
        min_confidence: float = 0.5,
        mode: str = "continuous",
        search: SearchSettings | None = None,
        covariance_floor: CovarianceFloor | None = None,
        screen_keep: int = 0,
        max_scan_age: float = 0.0,
        now_ns: Callable[[], int] | None = None,
        resolve_frames: Callable[[QueryJob], QueryJob] | None = None,
        map_cache: Any = None,
        place_search: Any = None,
        budget: SearchBudget | None = None,
        on_localization: Callable[[Localization], None] | None = None,
        on_map: Callable[[SubmapMap], None] | None = None,
        on_error: Callable[[str, str, Any], None] | None = None,
    ):
        self.registrator = registrator
        self.map_settings = map_settings
        self._min_confidence = 0.0
        self._mode = "continuous"
        self.min_confidence = min_confidence
        self.mode = mode
        self.policy = SearchPolicy(search)
        self.covariance_floor = covariance_floor
        if screen_keep < 0:
            raise ValueError(f"screen_keep must be >= 0, got {screen_keep}")
        self.screen_keep = int(screen_keep)
        if not (max_scan_age >= 0 and math.isfinite(max_scan_age)):
            raise ValueError(f"max_scan_age must be >= 0 s, got {max_scan_age}")
        self.max_scan_age = float(max_scan_age)
        self.now_ns = now_ns or time.time_ns
        self.resolve_frames = resolve_frames or (lambda job: job)
        self.map_cache = map_cache
        self.place_search = place_search      # cvsd_ros.bev_search.BevSettings, or None
        self.budget = budget or SearchBudget()
        self._bev: Any = None
        self.on_localization = on_localization or (lambda loc: None)
        self.on_map = on_map or (lambda m: None)
        self.on_error = on_error or (lambda stage, message, job: None)

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._query_slot: QueryJob | None = None
        self._map_slot: tuple[np.ndarray, str] | None = None
        self._describe_slot: tuple | None = None  # (map, cache key, source): describe after installing
        self._relocalize_requested = False
        self._tickets: list[RelocalizeTicket] = []
        self._busy = False
        self._map_busy = False
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._map: SubmapMap | None = None
        self._target: Any = None              # cvsd_model.fine.FineTarget of the whole map
        self._register_rate = 1.5e-5          # running seconds per submap point of a fallback registration
        self._screen_index: tuple[str, Any] | None = None
        self.last_map_from_cache = False
        self._stats = RelocalizerStats()

    # -- settings ---------------------------------------------------------------------------

    @property
    def min_confidence(self) -> float:
        return self._min_confidence

    @min_confidence.setter
    def min_confidence(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {value}")
        self._min_confidence = value

    @property
    def mode(self) -> str:
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}; got {value!r}")
        self._mode = value

    @property
    def map(self) -> SubmapMap | None:
        return self._map

    def map_points(self) -> np.ndarray:
        """(M, 3) the current map as the search sees it, map frame: the whole-map fine-stage target's
        points (recipes with a fine stage), else every submap's points (overlaps once); empty
        without a map. What ~/map_cloud shows."""
        with self._lock:
            current, target = self._map, self._target
        if current is None:
            return np.zeros((0, 3))
        if target is not None:
            return target.points
        return current.map_points()

    def set_hint(self, hint: Hint | None, T_odom_base: Optional[np.ndarray] = None, min_radius: float = 0.0) -> float:
        """Anchor the search on a pose hint (None: forget every anchor, search the whole map).
        Returns the radius searched around it."""
        if hint is None:
            self.policy.clear()
            return math.inf
        return self.policy.set_hint(hint, T_odom_base, min_radius)

    def stats(self) -> RelocalizerStats:
        with self._lock:
            return replace(self._stats, pending_queries=int(self._query_slot is not None), busy=self._busy,
                           map_describing=self._map_busy or self._map_slot is not None)

    def count_bad_message(self, message: str) -> None:
        """Record malformed input the caller rejected before it reached the relocalizer."""
        with self._lock:
            self._stats.bad_messages += 1
            self._stats.last_error = message

    def is_stale(self, job: QueryJob) -> bool:
        """Older than max_scan_age (never for max_scan_age 0 or an unstamped query)."""
        if self.max_scan_age <= 0 or job.stamp_ns <= 0:
            return False
        return (self.now_ns() - job.stamp_ns) > self.max_scan_age * 1e9

    def count_stale(self, job: QueryJob) -> None:
        with self._lock:
            self._stats.queries_stale += 1
            age = (self.now_ns() - job.stamp_ns) / 1e9
            self._stats.last_error = f"query of {age:.2f} s dropped: older than max_scan_age {self.max_scan_age} s"

    # -- synchronous work (worker threads, or tests) ----------------------------------------

    def load_map(self, points: np.ndarray, source: str = "", background: bool = False) -> SubmapMap:
        """Prepare and install a map now; unchanged maps (same fingerprint) are not redone, and
        with a map_cache a map described before (same points, settings, recipe, checkpoint) is
        read from disk instead of being described again. The current map keeps serving queries
        until the new one is ready.

        The map answers queries as soon as its points, BEV index and fine-stage target are
        ready: the place search and the fine stage need no map descriptor. Describing (for the
        registration fallback) follows, here (background=False) or in the map worker
        (background=True: this returns first), and the result goes to the map cache."""
        points = np.asarray(points, dtype=np.float32)
        fingerprint = map_fingerprint(points, self.map_settings)
        current = self._map
        if current is not None and current.fingerprint == fingerprint:
            return current
        with self._lock:
            if self._map is None:
                self._stats.state = "describing_map"
        finite = points[np.isfinite(points[:, :3]).all(axis=1)]
        bev_job = None
        if self.place_search is not None:
            from concurrent.futures import ThreadPoolExecutor

            from cvsd_ros.bev_search import BevIndex

            # The BEV index needs only the points: it is built while the map is prepared or read
            # from the cache (torch and numpy release the GIL, so on 2 cores the two overlap).
            pool = ThreadPoolExecutor(1, thread_name_prefix="bev-index")
            bev_job = pool.submit(BevIndex, finite, self.place_search)
            pool.shutdown(wait=False)
        try:
            prepared, cached = None, False
            if self.map_cache is not None:
                from cvsd_ros.map_cache import cache_key

                key = cache_key(fingerprint, self.registrator)
                prepared = self.map_cache.load(key)
                cached = prepared is not None
            if prepared is None:
                prepared = build_map(points, self.map_settings, self.registrator, fingerprint, describe=False)
        except Cancelled:
            raise
        except Exception as exc:
            with self._lock:
                self._stats.map_errors += 1
                self._stats.last_error = f"map{(' ' + source) if source else ''}: {exc}"
                self._stats.state = self._stats.state if self._map is not None else "waiting_for_map"
            raise
        # Starts are aligned and verified against the whole map (one target, not one per
        # submap: a scan near a tile's edge is judged by all the map around it).
        target = fine_target(prepared, self.registrator, finite)
        if target is not None and self.registrator.config.verify.enabled:
            # Computed here, in the map worker, not in a query; kept with the map (and its
            # cache entry): a neighbour search over every map point, ~20 s for 5 M points.
            attach_fine_surface(prepared, target, self.registrator.config.fine)
        bev = bev_job.result() if bev_job is not None else None
        lo = np.min([s.bounds[:2] for s in prepared.submaps], axis=0)
        hi = np.max([s.bounds[2:] for s in prepared.submaps], axis=0)
        with self._lock:
            self._map = prepared
            self._bev = bev
            self._target = target
            self.last_map_from_cache = cached
            # Anchors belong to the old map; a new map is searched from scratch.
            self.policy.clear()
            self.policy.map_extent = float(np.hypot(*(hi - lo)))
            self._stats.maps_loaded += 1
            self._stats.map_cache_hits += int(cached)
            self._stats.map_input_points = prepared.num_input_points
            self._stats.map_points = prepared.num_points
            self._stats.map_submaps = len(prepared.submaps)
            self._stats.map_describe_seconds = prepared.describe_seconds
            self._stats.map_descriptors = "ready" if prepared.described else "pending"
            if self._stats.state in ("waiting_for_map", "describing_map"):
                self._stats.state = "waiting_for_query"
        if not prepared.described:
            job = (prepared, key if self.map_cache is not None else None, source)
            if background:
                with self._wake:
                    self._describe_slot = job
                    self._wake.notify_all()
            else:
                self._describe(*job)
        return prepared

    def _describe(self, prepared: SubmapMap, key: Any, source: str) -> None:
        """Describe an installed map (the registration fallback's descriptors) and cache it.
        Abandoned when the relocalizer stops or another map replaced this one."""
        began = time.perf_counter()
        with self._lock:
            self._stats.map_descriptors = "describing"
        try:
            describe_submaps(prepared, self.registrator,
                             cancelled=lambda: self._closed or self._map is not prepared)
        except Cancelled:
            return
        except Exception as exc:  # the map still answers through the place search and the fine stage
            with self._lock:
                self._stats.map_errors += 1
                self._stats.map_descriptors = "failed"
                self._stats.last_error = f"map{(' ' + source) if source else ''}: describing: {exc}"
            return
        prepared.describe_seconds += time.perf_counter() - began
        if key is not None:
            try:
                self.map_cache.save(key, prepared)
            except OSError as exc:  # a full or read-only disk costs a describe next time, nothing more
                with self._lock:
                    self._stats.last_error = f"map cache: cannot write: {exc}"
        with self._lock:
            if self._map is prepared:
                self._screen_index = None
                self._stats.map_submaps = len(prepared.submaps)
                self._stats.map_describe_seconds = prepared.describe_seconds
                self._stats.map_descriptors = "ready"

    def _search_submaps(self, current: SubmapMap, region: SearchRegion, query) -> list[Submap]:
        """The submaps to register: those in the region; with a prediction (tracking) the one
        whose centre is nearest to it; else screened down to screen_keep by descriptor agreement."""
        in_region = current.select(region)
        if region.reason == "tracking" and not region.is_global and self.screen_keep:
            x, y = region.centre_xy
            # A tile whose centre is nearest the prediction holds the scan's footprint (the overlap
            # is about a scan's diameter); registering more tiles only costs time.
            return sorted(in_region, key=lambda s: math.hypot(s.origin[0] - x, s.origin[1] - y))[:1]
        if self.screen_keep and len(in_region) > self.screen_keep:
            from cvsd_ros.map_search import ScreeningIndex, rank_submaps

            # The submaps' descriptors are stacked once per map, not per query.
            if self._screen_index is None or self._screen_index[0] != current.fingerprint:
                self._screen_index = (current.fingerprint,
                                      ScreeningIndex(current.submaps, device=query.features.device))
            ranked = rank_submaps(query, in_region, keep=self.screen_keep, index=self._screen_index[1])
            return [submap for submap, _ in ranked]
        return in_region

    def _start_poses(self, current: SubmapMap, region: SearchRegion, job: QueryJob,
                     bev, target) -> list[tuple[Submap, np.ndarray, str]]:
        """Poses to start the fine stage from, with the submap to align against: the prediction
        (tracking), else the places the BEV search finds (cvsd_ros.bev_search) in the region.
        A place is a level base pose (base_frame's z is up, REP 103), so a sensor tilted in
        its mount starts tilted (T_map_sensor = T_map_base T_base_sensor)."""
        if not self.registrator.config.fine.enabled:
            return []  # the confidence of a fine-stage start is its fitness: only with a recipe that has one
        if region.reason == "tracking" and region.predicted is not None and not region.is_global:
            if not math.isfinite(region.gate_translation):
                return []  # without odometry the last fix is no start: the robot has moved since
            T_map_sensor = region.predicted @ job.T_base_sensor
            x, y = T_map_sensor[0, 3], T_map_sensor[1, 3]
            submap = min(current.submaps, key=lambda s: math.hypot(s.origin[0] - x, s.origin[1] - y))
            return [(submap, T_map_sensor, "prediction")]
        if bev is None:
            return []
        # The BEV search and the heights work on the scan in the (level) base frame.
        xyz = job.points[:, :3].astype(np.float64)
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        level = xyz @ job.T_base_sensor[:3, :3].T + job.T_base_sensor[:3, 3]
        query_near = np.hypot(level[:, 0], level[:, 1]) < 20.0
        query_ground = float(np.percentile(level[query_near, 2], 5)) if query_near.any() else 0.0
        starts = []
        for place in bev.locate(level):
            if not region.is_global and math.hypot(place.x - region.centre_xy[0],
                                                    place.y - region.centre_xy[1]) > region.radius:
                continue
            submap = min(current.submaps, key=lambda s: math.hypot(s.origin[0] - place.x, s.origin[1] - place.y))
            # Height: the ground under the place in the map (the fine-stage target, the whole map
            # at the fine stage's spacing), less the ground under the base in the query (a
            # LiDAR's own height is unknown here).
            near = target.points[target.near(place.x, place.y, 20.0), 2]
            z = (float(np.percentile(near, 5)) if near.size else 0.0) - query_ground
            T = np.eye(4)
            T[:2, :2] = [[math.cos(place.yaw), -math.sin(place.yaw)], [math.sin(place.yaw), math.cos(place.yaw)]]
            T[:3, 3] = [place.x, place.y, z]
            starts.append((submap, T @ job.T_base_sensor, "place"))
        return starts

    def _fine_candidate(self, prepared: tuple, source: torch.Tensor, T_map_sensor0: np.ndarray,
                        T_sensor_base: np.ndarray, region: SearchRegion, *, rays=None,
                        max_points: int | None = None, max_map_points: int | None = None, refined: bool = True):
        """The recipe's fine stage from a start pose against the whole map, and (with
        verify.enabled) the verification of its pose. `prepared` = (SubmapMap, its FineTarget),
        `source` = Registrator.fine_source of the query: (Candidate, result-like, nearest
        submap, T_map_sensor)."""
        from cvsd_model.fine import fine_align, fitness_confidence

        cfg = self.registrator.config.fine
        current, target = prepared
        src = source.detach().cpu().double().numpy()
        # A place of the BEV search is off by up to a cell (2 m) and half a heading step, metres
        # at the scan's far end: the quick stage's first pass reaches further.
        fine = fine_align(src, target, T_map_sensor0, cfg, reach=None if refined else self.budget.quick_reach)
        fine_info = {"fitness": fine.fitness, "rmse": fine.rmse, "start_fitness": fine.start_fitness,
                     "accepted": float(fine.accepted)}
        T_map_sensor = np.asarray(fine.transform, dtype=np.float64)
        if self.registrator.config.verify.enabled:
            verified = self.registrator.verify(src, target, T_map_sensor, rays=rays, max_points=max_points,
                                               max_map_points=max_map_points)
            result = RegistrationResult(
                transform=T_map_sensor, confidence=verified.confidence, num_correspondences=int(src.shape[0]),
                num_inliers=verified.evidence.inliers, fine=fine_info, fine_hessian=fine.hessian,
                verification=verified)
        else:
            verified = None
            confidence = fitness_confidence(fine.fitness, cfg.fitness_midpoint, cfg.fitness_scale)
            moved = np.ascontiguousarray(src @ T_map_sensor[:3, :3].T + T_map_sensor[:3, 3])
            index, sq = target.tree.batch_nearest_neighbor_search(moved, num_threads=cfg.num_threads)
            inlier = np.asarray(sq) < cfg.inlier_distance ** 2
            tgt = target.points[np.asarray(index, dtype=np.int64)[inlier]]
            result = RegistrationResult(
                transform=T_map_sensor, confidence=confidence, num_correspondences=int(src.shape[0]),
                num_inliers=int(inlier.sum()), inlier_source_points=src[inlier], inlier_target_points=tgt,
                fine=fine_info)
        submap = current.nearest(T_map_sensor[0, 3], T_map_sensor[1, 3])
        T_map_base = T_map_sensor @ T_sensor_base
        candidate = Candidate(T_map_base, float(result.confidence), result.num_inliers, submap.index,
                              region.agrees(T_map_base), verification=verified, refined=refined)
        return candidate, result, submap, T_map_sensor

    def _verified_starts(self, prepared: tuple, source: torch.Tensor, starts, rays, T_sensor_base: np.ndarray,
                         region: SearchRegion, deadline: float) -> list:
        """Every start through a quick fine stage and check (budget.quick_points of the query's
        fine points), then the `budget.refine` best distinct ones again with every point from
        their quick pose. All are candidates: the refined ones with their full verification, the
        rest with their quick one (they enter the comparison for ambiguity)."""
        verify_cfg = self.registrator.config.verify
        order = torch.randperm(int(source.shape[0]), generator=torch.Generator().manual_seed(self.registrator.config.seed))
        quick_source = source[order[:self.budget.quick_points]]
        source = source[order[:self.budget.fine_points]]
        # The quick check samples the map in proportion to the query points it reads.
        quick_map = max(10, verify_cfg.max_map_points * self.budget.quick_points // verify_cfg.max_points)
        quick = [self._fine_candidate(prepared, quick_source, T0, T_sensor_base, region, rays=rays,
                                      max_points=self.budget.quick_points, max_map_points=quick_map, refined=False)
                 for _, T0, _ in starts]
        quick.sort(key=lambda c: c[0].confidence, reverse=True)
        refined, out = [], []
        for candidate, _, submap, T_map_sensor in quick:
            if len(refined) < self.budget.refine and (not refined or time.perf_counter() < deadline) and all(
                    distinct(T_map_sensor, r[3], verify_cfg.distinct_translation, verify_cfg.distinct_rotation_deg)
                    for r in refined):
                refined.append(self._fine_candidate(prepared, source, T_map_sensor, T_sensor_base, region, rays=rays))
            else:
                out.append((candidate, _, submap, T_map_sensor))
        return refined + out

    def _ranked(self, candidates: list, threshold: float) -> list:
        """Best first (a confident result that agrees with the prediction, then confidence,
        inliers; a refined start before its quick twin). With pose verification each
        candidate's confidence is cvsd_model.verify.exclusive_confidence of its verified
        P(right) against the distinct poses among the others (the most likely candidate of each
        distinct pose): two places that fit alike leave the scan's place open."""
        cfg = self.registrator.config.verify
        if cfg.enabled:
            verified = sorted((c for c in candidates if c[0].verification is not None),
                              key=lambda c: c[0].verification.confidence, reverse=True)
            apart = distinct_matrix([c[3] for c in verified], cfg.distinct_translation, cfg.distinct_rotation_deg)
            for i, c in enumerate(verified):
                # One alternative per distinct pose: the most likely candidate of each cluster.
                alternatives: list[int] = []
                for j in np.flatnonzero(apart[i]):
                    if all(apart[j, a] for a in alternatives):
                        alternatives.append(int(j))
                p_alt = [verified[a][0].verification.confidence for a in alternatives]
                c[0].ambiguity = max(p_alt, default=0.0)
                c[0].confidence = exclusive_confidence(c[0].verification.confidence, p_alt)
        return sorted(candidates, key=lambda c: (c[0].confidence >= threshold and c[0].agrees, c[0].confidence,
                                                 c[0].refined, c[0].num_inliers), reverse=True)

    def _settles(self, candidates: list, threshold: float) -> bool:
        """Whether the best verified start (after the ambiguity factor) is confident and agrees."""
        if not candidates:
            return False
        best = self._ranked(candidates, threshold)[0][0]
        return bool(best.confidence >= threshold and best.agrees)

    def _covariance(self, result: RegistrationResult, submap: Submap, T_map_sensor: np.ndarray) -> np.ndarray:
        """Covariance of T_map_sensor: from the verified pose's point-to-plane information (a
        degenerate direction gets a large variance), else from the registration's inlier pairs
        (pose_covariance); the floor is added either way."""
        if result.verification is not None:
            covariance = information_covariance(result.verification.evidence)
            if self.covariance_floor is not None:
                covariance = np.minimum(covariance + np.diag(self.covariance_floor.variances()), MAX_VARIANCE)
            return covariance
        return pose_covariance(result.inlier_source_points, np.asarray(result.inlier_target_points) + submap.origin,
                               T_map_sensor, floor=self.covariance_floor)

    def localize(self, job: QueryJob | np.ndarray) -> Localization:
        """Register one query against the current map (raises RuntimeError without a map,
        FrameError without its base <- sensor transform, ValueError for a query too small to
        describe)."""
        if not isinstance(job, QueryJob):
            job = QueryJob(points=np.asarray(job, dtype=np.float32))
        with self._lock:
            current, prepared = self._map, (self._map, self._target)
        if current is None:
            raise RuntimeError("no map loaded yet")
        try:
            job = self.resolve_frames(job)
        except FrameError as exc:
            with self._lock:
                self._stats.frame_errors += 1
                self._stats.last_error = f"frames: {exc}"
            raise
        region = self.policy.region(job.T_odom_base)
        start = time.perf_counter()
        threshold = self._min_confidence
        try:
            candidates: list[tuple[Candidate, RegistrationResult, Submap, np.ndarray]] = []
            failures = []
            T_sensor_base = se3_inverse(job.T_base_sensor)
            verifying = self.registrator.config.verify.enabled
            deadline = start + self.budget.max_seconds
            # A start pose (odometry's prediction, or a place from the BEV search) and the fine
            # stage answer most queries at a fraction of a registration's cost: they need only
            # the query's voxel points, not its descriptors. The query is described, and
            # registered, only when no start is confident and agrees with the prediction.
            bev = self._bev
            timings: dict[str, float] = {}
            mark = time.perf_counter()

            def lap(name: str) -> None:
                nonlocal mark
                now = time.perf_counter()
                timings[name] = timings.get(name, 0.0) + now - mark
                mark = now

            starts = self._start_poses(current, region, job, bev, prepared[1])
            lap("starts")
            settled, query, rays = False, None, None
            if verifying:
                rays = self.registrator.query_rays(job.points)
            if starts:
                source = self.registrator.fine_source(job.points)
                if source is None:  # (cvsd) the fine points come with the descriptors: describe once
                    query = self.registrator.describe(job.points, role="source")
                    source = query.extras.get("dense_points", query.points)
                if source.shape[0] == 0:  # nothing left to align (e.g. all beyond fpfh.max_range)
                    starts = []
                if verifying:
                    candidates += self._verified_starts(prepared, source, starts, rays, T_sensor_base, region, deadline)
                    lap("fine_starts")
                    settled = self._settles(candidates, threshold)
                else:
                    # Without verification the fine stage's fitness is the confidence: best place
                    # first, the first confident start that agrees settles the query.
                    for _, T0, _ in starts:
                        candidates.append(self._fine_candidate(prepared, source, T0, T_sensor_base, region))
                        if candidates[-1][0].confidence >= threshold and candidates[-1][0].agrees:
                            settled = True
                            break
                    lap("fine_starts")
            screened = len(current.select(region))
            submaps: list[Submap] = []
            # With verification the registrations must fit the budget: a registration is expected
            # to take the running seconds-per-map-point of the last ones times its submap's points
            # (matching every dense map point dominates; describing the query comes first).
            query_rate = 0.0  # this query's own seconds per submap point, once one registration ran

            def fits(submap: Submap | None = None) -> bool:
                size = submap.num_points if submap is not None else min(s.num_points for s in current.submaps)
                rate = max(self._register_rate, query_rate)
                return not verifying or time.perf_counter() + rate * size < deadline

            # After verified places of a wide scan (>= BevSettings.narrow_azimuth_deg of azimuth)
            # a registration adds nothing: in the calibration split's 50 such fallbacks (VLP-16,
            # HDL-32, OS1-128, Ouster) none gave an accepted pose, and each cost ~1 s; for narrow
            # scans (Livox Avia) 6 of 19 did (docs/benchmarks.md, Relocalization with live scans).
            wide_after_places = (verifying and bev is not None and region.reason != "tracking"
                                 and any(kind == "place" for _, _, kind in starts)
                                 and not bev.is_narrow(job.points[:, :3] @ job.T_base_sensor[:3, :3].T))
            if not settled and not current.described:
                failures.append("the map's descriptors are not ready yet (describing); no registration fallback")
            if not settled and fits() and not wide_after_places and current.described:
                if query is None:
                    query = self.registrator.describe(job.points, role="source")
                lap("describe")
                # No start settled it: register the places' submaps, best first (a registration
                # can find the pose in a place's submap where ICP from the BEV pose could not),
                # then the descriptor screen's up to screen_keep. A place the BEV search did not
                # return is not searched here; the next scan searches again.
                keep = max(self.screen_keep, 1)
                places = [] if region.reason == "tracking" else list({c[2].index: c[2] for c in candidates}.values())
                if len(places) >= keep:
                    submaps = places[:keep]
                else:
                    screen = self._search_submaps(current, region, query)
                    taken = {p.index for p in places}
                    submaps = (places + [s for s in screen if s.index not in taken])[:keep] if places else screen
                lap("screen")
            for submap in submaps:
                if self._closed:
                    raise Cancelled("registration abandoned")
                if candidates and not fits(submap):
                    continue  # not within the time budget: answer with what was verified
                began = time.perf_counter()
                try:
                    result = self.registrator.register(query, current.descriptors_of(submap), verify_pose=False)
                except ValueError as exc:  # e.g. no correspondences with this tile
                    failures.append(str(exc))
                    continue
                finally:
                    query_rate = max(query_rate, (time.perf_counter() - began) / max(submap.num_points, 1))
                    self._register_rate = 0.5 * self._register_rate + 0.5 * query_rate
                T_map_sensor = np.asarray(result.transform, dtype=np.float64).copy()
                T_map_sensor[:3, 3] += submap.origin
                if verifying:  # against the whole map, as the starts are (a submap's edge is not the map's)
                    source_points = query.extras.get("dense_points", query.points)
                    result.verification = self.registrator.verify(source_points, prepared[1], T_map_sensor, rays=rays)
                    result.confidence = result.verification.confidence
                T_map_base = T_map_sensor @ T_sensor_base
                inliers = result.verification.evidence.inliers if result.verification else result.num_inliers
                candidate = Candidate(T_map_base, float(result.confidence), int(inliers),
                                      submap.index, region.agrees(T_map_base), verification=result.verification,
                                      origin="registration")
                candidates.append((candidate, result, submap, T_map_sensor))
            if submaps:
                lap("register")
            if not candidates:
                detail = failures[0] if failures else "no submap within the search region"
                raise ValueError(f"registration failed against all {len(submaps)} searched submaps: {detail}")
        except Cancelled:
            raise
        except Exception as exc:
            verdict = self.policy.record(region, False, None, job.T_odom_base)
            with self._lock:
                self._stats.queries_registered += 1
                self._stats.last_query_stamp = job.stamp
                self._stats.registration_errors += 1
                self._stats.last_error = f"registration: {exc}"
                self._stats.last_search = region.reason
                self._stats.state = "registration_failed"
            raise
        seconds = time.perf_counter() - start
        candidates = self._ranked(candidates, threshold)
        best, result, submap, T_map_sensor = candidates[0]
        confident = bool(best.confidence >= threshold)
        verdict = self.policy.record(region, confident, best.T_map_base, job.T_odom_base)
        accepted = verdict == "accepted"
        covariance = covariance_at_base(self._covariance(result, submap, T_map_sensor), T_map_sensor, best.T_map_base)
        T_map_odom = None if job.T_odom_base is None else best.T_map_base @ se3_inverse(job.T_odom_base)
        aligned = len({c[2].index for c in candidates})
        localization = Localization(
            job=job, transform=T_map_sensor, T_map_base=best.T_map_base, T_map_odom=T_map_odom,
            confidence=best.confidence, accepted=accepted, verdict=verdict,
            num_inliers=best.num_inliers, num_correspondences=int(result.num_correspondences),
            covariance=covariance, submap_index=submap.index, submaps_searched=aligned,
            submaps_screened=screened, search=region, candidates=[c[0] for c in candidates],
            registration_seconds=seconds, result=result, timings=timings, reasons=best.reasons,
        )
        with self._lock:
            self._stats.queries_registered += 1
            self._stats.last_query_stamp = job.stamp
            self._stats.last_confidence = localization.confidence
            self._stats.last_inliers = localization.num_inliers
            self._stats.last_registration_seconds = seconds
            self._stats.last_submaps_searched = aligned
            self._stats.last_submaps_screened = screened
            self._stats.last_search = region.reason
            self._stats.last_candidates = tuple(c.confidence for c in localization.candidates)
            self._stats.last_reasons = "; ".join(localization.reasons)
            if accepted:
                self._stats.poses_accepted += 1
                self._stats.state = "localized"
            elif verdict == "inconsistent":
                self._stats.poses_inconsistent += 1
                self._stats.state = "inconsistent"
            else:
                self._stats.poses_rejected += 1
                self._stats.state = "low_confidence"
        return localization

    # -- the workers ------------------------------------------------------------------------

    def start(self) -> None:
        if self._threads:
            return
        self._closed = False
        with self._wake:
            # A map installed but not described (stopped while describing, or loaded with
            # background=True before the workers ran) is described by the map worker now.
            current = self._map
            if current is not None and not current.described and self._describe_slot is None:
                key = None
                if self.map_cache is not None:
                    from cvsd_ros.map_cache import cache_key

                    key = cache_key(current.fingerprint, self.registrator)
                self._describe_slot = (current, key, "")
        self._threads = [threading.Thread(target=self._run_queries, name="relocalizer", daemon=True),
                         threading.Thread(target=self._run_maps, name="relocalizer-map", daemon=True)]
        for thread in self._threads:
            thread.start()

    def stop(self, timeout: float | None = 30.0) -> None:
        """Stop the workers: waiting jobs are discarded and the jobs in progress are abandoned at
        their next submap (one describe/register call at most). Open tickets are answered."""
        with self._wake:
            self._closed = True
            self._query_slot = None
            self._map_slot = None
            self._describe_slot = None
            tickets, self._tickets = self._tickets, []
            self._wake.notify_all()
        for ticket in tickets:
            ticket._finish(None, "the relocalizer stopped")
        for thread in self._threads:
            thread.join(timeout)
        self._threads = []

    def submit_map(self, points: np.ndarray, source: str = "") -> None:
        """Queue a map for the map worker (a newer map replaces one not yet started)."""
        with self._wake:
            self._map_slot = (np.asarray(points, dtype=np.float32), source)
            self._wake.notify_all()

    def request_relocalize(self) -> RelocalizeTicket:
        """Forget every anchor and search the whole map; in on_demand mode, register the next
        query that arrives. The ticket is answered by the first registration of a query received
        after this call (or its failure)."""
        self.policy.clear()
        ticket = RelocalizeTicket(time.monotonic())
        with self._lock:
            self._relocalize_requested = True
            self._tickets.append(ticket)
        return ticket

    def withdraw(self, ticket: RelocalizeTicket) -> None:
        """Forget a ticket nobody waits for any more (its caller gave up); the search stays widened."""
        with self._lock:
            self._tickets = [t for t in self._tickets if t is not ticket]

    def pending_tickets(self) -> int:
        with self._lock:
            return len(self._tickets)

    @property
    def relocalize_requested(self) -> bool:
        return self._relocalize_requested

    def submit_query(self, job: QueryJob) -> str:
        """Offer a query to the worker without blocking. Returns what happened to it:
        'queued', 'replaced' (queued; an older waiting query was dropped), 'ignored'
        (on_demand mode and no relocalization requested) or 'stale' (older than max_scan_age)."""
        if self.is_stale(job):
            with self._wake:
                self._stats.queries_received += 1
            self.count_stale(job)
            return "stale"
        with self._wake:
            self._stats.queries_received += 1
            if self._mode == "on_demand":
                if not self._relocalize_requested:
                    self._stats.queries_ignored += 1
                    return "ignored"
                self._relocalize_requested = False
            outcome = "queued"
            if self._query_slot is not None:
                self._stats.queries_dropped += 1
                outcome = "replaced"
            self._query_slot = job
            self._wake.notify_all()
            return outcome

    def wait_idle(self, timeout: float) -> bool:
        """Block until no job is waiting or running (tests and benchmarks). A query waiting
        for a map that has not arrived does not count as work. True if idle in time."""
        deadline = time.monotonic() + timeout
        with self._wake:
            while (self._busy or self._map_busy or self._map_slot is not None or self._describe_slot is not None
                   or (self._query_slot is not None and self._map is not None)):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._wake.wait(min(remaining, 0.05))
            return True

    def _run_maps(self) -> None:
        while True:
            with self._wake:
                while not self._closed and self._map_slot is None and self._describe_slot is None:
                    self._wake.wait()
                if self._closed:
                    return
                self._map_busy = True
                if self._map_slot is None:  # describe a map installed before (load_map(background=True))
                    describe, self._describe_slot = self._describe_slot, None
                else:
                    describe = None
                    (points, source), self._map_slot = self._map_slot, None
            if describe is not None:
                try:
                    self._describe(*describe)
                finally:
                    with self._wake:
                        self._map_busy = False
                        self._wake.notify_all()
                continue
            try:
                try:
                    prepared = self.load_map(points, source)
                except Cancelled:
                    return
                except Exception as exc:  # bad map: report, keep the previous one
                    self._safe_call(self.on_error, "map", f"{exc}", source)
                else:
                    self._safe_call(self.on_map, prepared)
            finally:
                with self._wake:
                    self._map_busy = False
                    self._wake.notify_all()

    def _run_queries(self) -> None:
        while True:
            with self._wake:
                while not self._closed and (self._query_slot is None or self._map is None):
                    self._wake.wait()
                if self._closed:
                    return
                job, self._query_slot = self._query_slot, None
                self._busy = True
            try:
                if self.is_stale(job):  # it waited too long in the slot (a slow registration before it)
                    self.count_stale(job)
                    continue
                try:
                    localization = self.localize(job)
                except Cancelled:
                    return
                except Exception as exc:
                    self._answer_tickets(job, None, f"{exc}")
                    self._safe_call(self.on_error, "registration", f"{exc}", job)
                else:
                    self._answer_tickets(job, localization)
                    self._safe_call(self.on_localization, localization)
            finally:
                with self._wake:
                    self._busy = False
                    self._wake.notify_all()

    def _answer_tickets(self, job: QueryJob, localization: Localization | None, error: str = "") -> None:
        with self._lock:
            due = [t for t in self._tickets if job.received_at >= t.requested_at]
            self._tickets = [t for t in self._tickets if t not in due]
        for ticket in due:
            ticket._finish(localization, error)

    def _safe_call(self, callback, *args) -> None:
        try:
            callback(*args)
        except Exception:  # a failing publisher must not kill the worker
            message = traceback.format_exc(limit=3)
            with self._lock:
                self._stats.last_error = f"callback: {message.strip().splitlines()[-1]}"
            if callback is not self.on_error:
                try:
                    self.on_error("callback", message, None)
                except Exception:
                    pass
