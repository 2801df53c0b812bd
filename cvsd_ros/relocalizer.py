"""Relocalization against a prior map, in plain Python (no rclpy): what `register_node` runs.

The node only converts messages and publishes; everything that decides something lives here so
that tests can drive it directly:

- **Map handling** (`build_map`): the map is voxel-downsampled (centroid per voxel), split into
  square submaps on an XY grid that overlap so that a scan near a tile border still lies wholly
  inside some tile, and every submap is described once with `Registrator.describe`. The result
  (`SubmapMap`) is cached under a fingerprint of the map's points: a map that arrives again
  unchanged (a transient_local re-delivery, a restarted map server) is not described again; a
  different map replaces it.
- **Prior** (`Prior`, `SubmapMap.select`): a pose hint (from ``/initialpose``) restricts the search
  to submaps whose XY footprint comes within the search radius of the hint. After each accepted
  pose the hint moves to that pose, because the sensor is next seen near where it was last found.
- **Registration** (`Relocalizer.localize`): the query is described once and registered against
  every selected submap; the result with the highest confidence (then most inliers) wins.
  Confidence below ``min_confidence`` is reported but not accepted.
- **Covariance** (`pose_covariance`): see its docstring.
- **Worker** (`Relocalizer.start`/`submit_query`/`submit_map`): one thread does all the slow work.
  Queries go into a slot of size one: a new query replaces the waiting one (counted as dropped),
  so the newest query always wins, memory stays bounded and the caller never blocks. Maps have
  their own slot of size one and go first, because no query can be answered against a stale map.
"""
from __future__ import annotations

import hashlib
import math
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Optional

import numpy as np
import torch

from cvsd_model import sampling

from cvsd_model.registration import Registrator, RegistrationResult

__all__ = [
    "MODES",
    "Cancelled",
    "MapSettings",
    "Submap",
    "SubmapMap",
    "Prior",
    "Localization",
    "QueryJob",
    "RelocalizerStats",
    "Relocalizer",
    "voxel_downsample",
    "split_into_submaps",
    "build_map",
    "map_fingerprint",
    "pose_covariance",
    "CovarianceFloor",
]

MODES = ("continuous", "on_demand")

# Residual standard deviation never taken below this [m]: on noise-free (simulated) data the
# LGR residuals can be ~0 and a zero covariance would claim impossible certainty.
RESIDUAL_SIGMA_FLOOR_M = 0.01
# Largest variance reported in any direction [m^2 or rad^2]: a direction the inliers do not
# constrain (e.g. rotation about a line of collinear inliers) gets this instead of infinity.
MAX_VARIANCE = 1.0e4


# ----------------------------------------------------------------------------- map handling


@dataclass(frozen=True)
class MapSettings:
    """How a prior map is prepared.

    voxel_size:  [m] map downsampling before splitting (0 keeps every point).
    submap_size: [m] edge of the square XY tiles; a map whose XY extent fits in one tile is one
                 submap (0 never splits).
    submap_overlap: [m] neighbouring tiles share a band this wide; a scan whose footprint is
                 narrower than the overlap always fits wholly inside some tile.
    min_submap_points: tiles with fewer points after downsampling are dropped (too little
                 structure to register against).
    """

    voxel_size: float
    submap_size: float
    submap_overlap: float
    min_submap_points: int

    def __post_init__(self) -> None:
        if not (self.voxel_size >= 0 and math.isfinite(self.voxel_size)):
            raise ValueError(f"map voxel_size must be >= 0 m, got {self.voxel_size}")
        if not (self.submap_size >= 0 and math.isfinite(self.submap_size)):
            raise ValueError(f"submap_size must be >= 0 m, got {self.submap_size}")
        if self.submap_size > 0 and not (0 <= self.submap_overlap < self.submap_size):
            raise ValueError(
                f"submap_overlap must be in [0, submap_size) = [0, {self.submap_size}) m, "
                f"got {self.submap_overlap}"
            )
        if self.min_submap_points < 1:
            raise ValueError(f"min_submap_points must be >= 1, got {self.min_submap_points}")


@dataclass
class Submap:
    """One tile of the map. `points` and `descriptors` are in the tile's local frame, which is
    the map frame shifted by `origin` (the tile centre at z = 0): keeping coordinates near zero
    keeps float32 descriptor and Kabsch arithmetic accurate on maps with large coordinates."""

    index: int
    origin: np.ndarray          # (3,) float64, map-frame position of the local frame's origin
    bounds: tuple[float, float, float, float]   # xmin, ymin, xmax, ymax of the tile, map frame
    points: np.ndarray          # (M, 4) float32, local frame
    descriptors: Any = None     # cvsd_model Descriptors, local frame

    def distance_xy(self, x: float, y: float) -> float:
        """XY distance from (x, y) to this tile's footprint (0 inside)."""
        xmin, ymin, xmax, ymax = self.bounds
        dx = max(xmin - x, 0.0, x - xmax)
        dy = max(ymin - y, 0.0, y - ymax)
        return math.hypot(dx, dy)


@dataclass
class SubmapMap:
    """A prepared map: downsampled, split, described."""

    fingerprint: str
    num_input_points: int
    num_points: int             # after downsampling
    submaps: list[Submap]
    describe_seconds: float = 0.0

    def select(self, prior: Optional["Prior"]) -> list[Submap]:
        """Submaps to search: all without a prior; else those within the prior's radius, or the
        nearest one when none is (a hint slightly off the map still means "near here")."""
        if prior is None or not self.submaps:
            return list(self.submaps)
        near = [s for s in self.submaps if s.distance_xy(prior.x, prior.y) <= prior.radius]
        if near:
            return near
        return [min(self.submaps, key=lambda s: s.distance_xy(prior.x, prior.y))]


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centroid (all columns) of the points in each occupied voxel; voxel_size <= 0: a copy."""
    points = np.asarray(points, dtype=np.float32)
    if voxel_size <= 0 or points.shape[0] == 0:
        return points.copy()
    # float64 for the averaging: map coordinates can be far from the origin.
    means, _ = sampling.voxel_downsample(torch.from_numpy(points.astype(np.float64)), voxel_size)
    return means.numpy().astype(np.float32)


def _tile_starts(low: float, high: float, size: float, stride: float) -> np.ndarray:
    """Tile origins along one axis: the first tile starts at `low`, the last ends at `high`, and
    tiles are spread evenly in between, so the actual step is at most `stride` (overlap at least
    the requested one) and no tile hangs mostly off the map."""
    extent = high - low
    if extent <= size:
        return np.array([low + extent / 2 - size / 2])  # one tile centred on the data
    count = int(math.ceil((extent - size) / stride - 1e-9)) + 1
    return np.linspace(low, high - size, count)


def split_into_submaps(points: np.ndarray, settings: MapSettings) -> list[Submap]:
    """Square XY tiles of edge `submap_size`, stepped by `submap_size - submap_overlap`.

    A point belongs to every tile whose half-open footprint [x0, x0 + size) x [y0, y0 + size)
    holds it (the map's far edge is closed), so overlapping tiles share points. Tiles with
    fewer than `min_submap_points` points are dropped. Without splitting (size 0, or the map
    fits in one tile) the map is one submap.
    """
    points = np.asarray(points, dtype=np.float32)
    lo = points[:, :2].min(axis=0).astype(np.float64)
    hi = points[:, :2].max(axis=0).astype(np.float64)
    size = settings.submap_size
    if size <= 0 or (hi - lo).max() <= size:
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        if points.shape[0] < settings.min_submap_points:
            return []
        return [_make_submap(0, points, centre, (lo[0], lo[1], hi[0], hi[1]))]
    stride = size - settings.submap_overlap
    submaps = []
    xy = points[:, :2].astype(np.float64)
    x_starts = _tile_starts(lo[0], hi[0], size, stride)
    y_starts = _tile_starts(lo[1], hi[1], size, stride)

    def inside(values: np.ndarray, start: float, far_edge: float | None) -> np.ndarray:
        # Half-open tiles; the last tile on an axis is closed at the map's far edge instead.
        return (values >= start) & ((values <= far_edge) if far_edge is not None else (values < start + size))

    for i, x0 in enumerate(x_starts):
        in_x = inside(xy[:, 0], x0, hi[0] if i == len(x_starts) - 1 else None)
        if not in_x.any():
            continue
        for j, y0 in enumerate(y_starts):
            mask = in_x & inside(xy[:, 1], y0, hi[1] if j == len(y_starts) - 1 else None)
            if mask.sum() < settings.min_submap_points:
                continue
            centre = np.array([x0 + size / 2, y0 + size / 2, 0.0])
            submaps.append(_make_submap(len(submaps), points[mask], centre, (x0, y0, x0 + size, y0 + size)))
    return submaps


def _make_submap(index: int, points: np.ndarray, origin: np.ndarray, bounds) -> Submap:
    local = points.copy()
    local[:, :3] -= origin.astype(np.float32)
    return Submap(index=index, origin=origin, bounds=tuple(float(b) for b in bounds), points=local)


def map_fingerprint(points: np.ndarray, settings: MapSettings) -> str:
    """Identifies a map and the settings it was prepared with (same bytes -> same submaps)."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(np.ascontiguousarray(points, dtype=np.float32).tobytes())
    digest.update(repr(settings).encode())
    return digest.hexdigest()


class Cancelled(Exception):
    """The relocalizer is stopping; the work in progress was abandoned."""


def build_map(points: np.ndarray, settings: MapSettings, registrator: Registrator,
              fingerprint: str | None = None, cancelled: Callable[[], bool] = lambda: False) -> SubmapMap:
    """Downsample, split and describe a map (the slow step: run it once per map).

    Raises ValueError when the map has no finite points or no submap large enough to describe,
    Cancelled when `cancelled()` turns true between two submaps.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"a map must be an N x 3 or N x 4 array, got shape {points.shape}")
    if points.shape[1] == 3:
        points = np.c_[points, np.zeros(len(points), np.float32)]
    finite = points[np.isfinite(points[:, :3]).all(axis=1), :4]
    if finite.shape[0] == 0:
        raise ValueError("the map has no finite points")
    start = time.perf_counter()
    reduced = voxel_downsample(finite, settings.voxel_size)
    submaps = split_into_submaps(reduced, settings)
    if not submaps:
        raise ValueError(
            f"the map has no submap with at least {settings.min_submap_points} points "
            f"({reduced.shape[0]} points after {settings.voxel_size} m voxels)"
        )
    described, failures = [], []
    for submap in submaps:
        if cancelled():
            raise Cancelled("map description abandoned")
        try:
            submap.descriptors = registrator.describe(submap.points)
        except ValueError as exc:  # e.g. a sparse edge tile: too few points for the backend
            failures.append(f"submap {submap.index}: {exc}")
            continue
        described.append(replace(submap, index=len(described)))
    if not described:
        raise ValueError(f"no submap of the map could be described ({failures[0]})")
    return SubmapMap(
        fingerprint=fingerprint or map_fingerprint(points, settings),
        num_input_points=int(points.shape[0]),
        num_points=int(reduced.shape[0]),
        submaps=described,
        describe_seconds=time.perf_counter() - start,
    )


# ----------------------------------------------------------------------------- covariance


def _skew(v: np.ndarray) -> np.ndarray:
    """(K, 3) -> (K, 3, 3) cross-product matrices [v]x."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


@dataclass(frozen=True)
class CovarianceFloor:
    """Standard deviations added (as variances) to every reported pose covariance.

    The inlier model of `pose_covariance` sees only the residuals of the correspondences it was
    given; it cannot see a map that is itself off by a few centimetres, superpoints that sit on
    different physical points in the two clouds, or the correlation between nearby residuals.
    Adding position_m^2 (x, y, z) and rotation_rad^2 (roll, pitch, yaw) keeps the reported
    uncertainty from falling below what such errors make possible (checked against real errors
    by bench/covariance.py, docs/benchmarks.md).
    """

    position_m: float = 0.0
    rotation_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position_m", "rotation_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"covariance floor {name} must be a finite value >= 0, got {value}")

    def variances(self) -> np.ndarray:
        return np.array([self.position_m**2] * 3 + [self.rotation_rad**2] * 3)


def pose_covariance(source_points: np.ndarray, target_points: np.ndarray, transform: np.ndarray,
                    floor: CovarianceFloor | None = None) -> np.ndarray:
    """6 x 6 covariance of the pose `transform` (T_map_query) from its inlier correspondences.

    Model (Gauss-Newton / Cramer-Rao under i.i.d. isotropic Gaussian residuals): inlier pair i
    is a query-frame point p_i and a map-frame point q_i with q_i = R p_i + t + e_i,
    e_i ~ N(0, sigma^2 I). Perturb the pose by a translation dt (map axes) and a rotation phi
    (map axes, about the sensor position t), the parameterisation of ROS
    PoseWithCovariance (x, y, z, rotation about X, Y, Z, all in the header frame):

        q_i ~ exp([phi]x) R p_i + t + dt   ->   J_i = [ I_3 | -[R p_i]x ]          (3 x 6)

    sigma^2 is estimated from the residuals r_i = q_i - (R p_i + t):
    sigma^2 = sum |r_i|^2 / (3K - 6), floored at RESIDUAL_SIGMA_FLOOR_M^2, and

        Cov = sigma^2 (sum_i J_i^T J_i)^-1.

    So translation uncertainty falls as 1/K and rotation uncertainty also with the inliers'
    spread around the sensor (lever arm). Directions the inliers do not constrain (fewer than
    three inliers, or collinear ones) get MAX_VARIANCE instead of infinity. The residuals of
    nearby superpoint pairs are not truly independent, so treat the result as optimistic: it
    ranks good and poor alignments, and is not a calibrated error bound on its own; `floor`
    (see CovarianceFloor) adds the error sources it cannot see.
    Returns row-major (6, 6) float64, order x, y, z, rx, ry, rz [m^2, rad^2].
    """
    p = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    if p.shape != q.shape:
        raise ValueError(f"inlier source/target shapes differ: {p.shape} vs {q.shape}")
    count = p.shape[0]
    floor_variances = floor.variances() if floor is not None else np.zeros(6)
    if count < 3:
        return np.diag(np.minimum([MAX_VARIANCE] * 6 + floor_variances, MAX_VARIANCE))
    R, t = np.asarray(transform, dtype=np.float64)[:3, :3], np.asarray(transform, dtype=np.float64)[:3, 3]
    lever = p @ R.T                       # R p_i: inlier positions relative to the sensor, map axes
    residuals = q - (lever + t)
    sigma2 = max(float((residuals**2).sum()) / max(3 * count - 6, 1), RESIDUAL_SIGMA_FLOOR_M**2)
    J = np.concatenate([np.broadcast_to(np.eye(3), (count, 3, 3)), -_skew(lever)], axis=2)  # (K, 3, 6)
    information = np.einsum("kai,kaj->ij", J, J)
    eigenvalues, eigenvectors = np.linalg.eigh(information)
    # Tiny eigenvalues are unconstrained directions: their variance is capped, not infinite.
    variances = np.minimum(sigma2 / np.maximum(eigenvalues, sigma2 / MAX_VARIANCE), MAX_VARIANCE)
    covariance = (eigenvectors * variances) @ eigenvectors.T + np.diag(floor_variances)
    return (covariance + covariance.T) / 2


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class Prior:
    """A position hint in the map frame: search submaps within `radius` metres of (x, y)."""

    x: float
    y: float
    radius: float

    @staticmethod
    def from_pose(x: float, y: float, covariance_xy: tuple[float, float] | None, min_radius: float) -> "Prior":
        """Radius = max(min_radius, 3 sigma of the hint's XY covariance): a vague hint searches wider."""
        radius = float(min_radius)
        if covariance_xy is not None:
            var = max(float(covariance_xy[0]), float(covariance_xy[1]), 0.0)
            if math.isfinite(var):
                radius = max(radius, 3.0 * math.sqrt(var))
        return Prior(float(x), float(y), radius)


@dataclass
class QueryJob:
    """One query to register. `stamp` and `frame_id` are passed through untouched (the node
    stamps the pose with them); `received_at` is time.monotonic() at receipt (for latency)."""

    points: np.ndarray
    stamp: Any = None
    frame_id: str = ""
    received_at: float = field(default_factory=time.monotonic)


@dataclass
class Localization:
    """The outcome of registering one query against the map."""

    job: QueryJob
    transform: np.ndarray        # (4, 4) T_map_query: the query sensor's pose in the map
    confidence: float
    accepted: bool               # confidence >= min_confidence
    num_inliers: int
    num_correspondences: int
    covariance: np.ndarray       # (6, 6), see pose_covariance
    submap_index: int
    submaps_searched: int
    registration_seconds: float  # describe query + register against every searched submap
    result: RegistrationResult | None = None


@dataclass
class RelocalizerStats:
    """Counters and last values, read as a consistent snapshot for diagnostics."""

    state: str = "waiting_for_map"
    queries_received: int = 0
    queries_dropped: int = 0          # replaced in the slot by a newer query before registration
    queries_ignored: int = 0          # on_demand mode with no pending request
    queries_registered: int = 0
    poses_accepted: int = 0
    poses_rejected: int = 0           # below min_confidence
    registration_errors: int = 0
    bad_messages: int = 0             # counted by the caller (malformed input)
    maps_loaded: int = 0
    map_errors: int = 0
    map_input_points: int = 0
    map_points: int = 0
    map_submaps: int = 0
    map_describe_seconds: float = 0.0
    last_confidence: float = float("nan")
    last_inliers: int = 0
    last_registration_seconds: float = float("nan")
    last_error: str = ""
    last_query_stamp: Any = None      # stamp of the query behind last_confidence
    pending_queries: int = 0          # 0 or 1: the slot
    busy: bool = False


class Relocalizer:
    """The relocalization logic with its single worker thread (see the module docstring).

    on_localization(Localization), on_map(SubmapMap) and on_error(stage, message, job) are
    called from the worker thread (or from the caller's thread for the synchronous `localize`
    and `load_map`). They must not block for long; exceptions they raise are logged to the
    error callback, never kill the worker.
    """

    def __init__(
        self,
        registrator: Registrator,
        map_settings: MapSettings,
        *,
        min_confidence: float = 0.5,
        mode: str = "continuous",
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
        self.on_localization = on_localization or (lambda loc: None)
        self.on_map = on_map or (lambda m: None)
        self.on_error = on_error or (lambda stage, message, job: None)

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._query_slot: QueryJob | None = None
        self._map_slot: tuple[np.ndarray, str] | None = None
        self._relocalize_requested = False
        self._busy = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self._map: SubmapMap | None = None
        self._prior: Prior | None = None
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

    @property
    def prior(self) -> Prior | None:
        return self._prior

    def set_prior(self, prior: Prior | None) -> None:
        with self._lock:
            self._prior = prior

    def stats(self) -> RelocalizerStats:
        with self._lock:
            return replace(self._stats, pending_queries=int(self._query_slot is not None), busy=self._busy)

    def count_bad_message(self, message: str) -> None:
        """Record malformed input the caller rejected before it reached the relocalizer."""
        with self._lock:
            self._stats.bad_messages += 1
            self._stats.last_error = message

    # -- synchronous work (worker thread, or tests) -----------------------------------------

    def load_map(self, points: np.ndarray, source: str = "") -> SubmapMap:
        """Prepare and install a map now; unchanged maps (same fingerprint) are not redone."""
        points = np.asarray(points, dtype=np.float32)
        fingerprint = map_fingerprint(points, self.map_settings)
        current = self._map
        if current is not None and current.fingerprint == fingerprint:
            return current
        with self._lock:
            self._stats.state = "describing_map"
        try:
            prepared = build_map(points, self.map_settings, self.registrator, fingerprint,
                                 cancelled=lambda: self._closed)
        except Cancelled:
            raise
        except Exception as exc:
            with self._lock:
                self._stats.map_errors += 1
                self._stats.last_error = f"map{(' ' + source) if source else ''}: {exc}"
                self._stats.state = "waiting_for_query" if self._map is not None else "waiting_for_map"
            raise
        with self._lock:
            self._map = prepared
            self._stats.maps_loaded += 1
            self._stats.map_input_points = prepared.num_input_points
            self._stats.map_points = prepared.num_points
            self._stats.map_submaps = len(prepared.submaps)
            self._stats.map_describe_seconds = prepared.describe_seconds
            self._stats.state = "waiting_for_query"
        return prepared

    def localize(self, job: QueryJob | np.ndarray) -> Localization:
        """Register one query against the current map (raises RuntimeError without a map,
        ValueError for a query too small to describe)."""
        if not isinstance(job, QueryJob):
            job = QueryJob(points=np.asarray(job, dtype=np.float32))
        current = self._map
        if current is None:
            raise RuntimeError("no map loaded yet")
        with self._lock:
            prior = self._prior
        candidates = current.select(prior)
        start = time.perf_counter()
        try:
            query = self.registrator.describe(job.points)
            best: tuple[RegistrationResult, Submap] | None = None
            failures = []
            for submap in candidates:
                if self._closed:
                    raise Cancelled("registration abandoned")
                try:
                    result = self.registrator.register(query, submap.descriptors)
                except ValueError as exc:  # e.g. no correspondences with this tile
                    failures.append(str(exc))
                    continue
                if best is None or (result.confidence, result.num_inliers) > (best[0].confidence, best[0].num_inliers):
                    best = (result, submap)
            if best is None:
                raise ValueError(f"registration failed against all {len(candidates)} submaps: {failures[0]}")
        except Cancelled:
            raise
        except Exception as exc:
            with self._lock:
                self._stats.queries_registered += 1
                self._stats.last_query_stamp = job.stamp
                self._stats.registration_errors += 1
                self._stats.last_error = f"registration: {exc}"
                self._stats.state = "registration_failed"
            raise
        seconds = time.perf_counter() - start
        result, submap = best
        T_local_query = np.asarray(result.transform, dtype=np.float64)
        T_map_local = np.eye(4)
        T_map_local[:3, 3] = submap.origin
        T_map_query = T_map_local @ T_local_query
        covariance = pose_covariance(
            result.inlier_source_points, np.asarray(result.inlier_target_points) + submap.origin, T_map_query
        )
        accepted = bool(result.confidence >= self._min_confidence)
        localization = Localization(
            job=job, transform=T_map_query, confidence=float(result.confidence), accepted=accepted,
            num_inliers=int(result.num_inliers), num_correspondences=int(result.num_correspondences),
            covariance=covariance, submap_index=submap.index, submaps_searched=len(candidates),
            registration_seconds=seconds, result=result,
        )
        with self._lock:
            self._stats.queries_registered += 1
            self._stats.last_query_stamp = job.stamp
            self._stats.last_confidence = localization.confidence
            self._stats.last_inliers = localization.num_inliers
            self._stats.last_registration_seconds = seconds
            if accepted:
                self._stats.poses_accepted += 1
                self._stats.state = "localized"
                if self._prior is not None:
                    self._prior = Prior(float(T_map_query[0, 3]), float(T_map_query[1, 3]), self._prior.radius)
            else:
                self._stats.poses_rejected += 1
                self._stats.state = "low_confidence"
        return localization

    # -- the worker -------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="relocalizer", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None = 30.0) -> None:
        """Stop the worker: waiting jobs are discarded and the job in progress is abandoned at
        its next submap (one describe/register call at most)."""
        with self._wake:
            self._closed = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    def submit_map(self, points: np.ndarray, source: str = "") -> None:
        """Queue a map for the worker (a newer map replaces one not yet started)."""
        with self._wake:
            self._map_slot = (np.asarray(points, dtype=np.float32), source)
            self._wake.notify_all()

    def request_relocalize(self) -> None:
        """on_demand mode: register the next query that arrives (in continuous mode every
        query is registered anyway)."""
        with self._lock:
            self._relocalize_requested = True

    @property
    def relocalize_requested(self) -> bool:
        return self._relocalize_requested

    def submit_query(self, job: QueryJob) -> str:
        """Offer a query to the worker without blocking. Returns what happened to it:
        'queued', 'replaced' (queued; an older waiting query was dropped) or 'ignored'
        (on_demand mode and no relocalization requested)."""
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
            while self._busy or self._map_slot is not None or (self._query_slot is not None and self._map is not None):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._wake.wait(min(remaining, 0.05))
            return True

    def _next_job(self):
        # Called with the lock held. Maps first: a query is only worth answering on the newest map.
        if self._map_slot is not None:
            job, self._map_slot = self._map_slot, None
            return "map", job
        if self._query_slot is not None and self._map is not None:
            job, self._query_slot = self._query_slot, None
            return "query", job
        return None

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._closed and (task := self._next_job()) is None:
                    self._wake.wait()
                if self._closed:
                    return
                self._busy = True
            kind, job = task
            try:
                if kind == "map":
                    points, source = job
                    try:
                        prepared = self.load_map(points, source)
                    except Cancelled:
                        return
                    except Exception as exc:  # bad map: report, keep the previous one
                        self._safe_call(self.on_error, "map", f"{exc}", source)
                    else:
                        self._safe_call(self.on_map, prepared)
                else:
                    try:
                        localization = self.localize(job)
                    except Cancelled:
                        return
                    except Exception as exc:
                        self._safe_call(self.on_error, "registration", f"{exc}", job)
                    else:
                        self._safe_call(self.on_localization, localization)
            finally:
                with self._wake:
                    self._busy = False
                    self._wake.notify_all()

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
