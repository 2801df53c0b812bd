"""Point-cloud augmentations: beam thinning, random point dropout, density-aware dropout, and
the random planar offset of the registration protocol.

All functions take ``(N, C)`` numpy arrays with x, y, z in the first three columns (extra
columns such as intensity are carried along) and return a subset of the rows **in their
original order**; the input is never modified.

Beam thinning needs each point's beam (ring) id. KITTI / Ouster / AV2 ``.bin`` / ``.npy`` files
carry none and ``cvsd_model.io`` drops nuScenes' ring column, so :func:`beam_ids_from_elevation`
recovers it from the elevation angle ``atan2(z, r)``: the elevations are clustered into the
sensor's beam count by exact (globally optimal) 1-D k-means. This is exact for sensors whose
beams sit at fixed elevations seen from one origin (Ouster, Velodyne HDL-32E, Hesai); for a
multi-block sensor like the HDL-64E, whose lasers sit at slightly different heights, near-range
points of neighbouring beams overlap in elevation and a few of them land in the wrong ring.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "elevation_deg",
    "beam_ids_from_elevation",
    "keep_every_nth_beam",
    "random_point_dropout",
    "point_dropout",
    "random_yaw_offset",
    "random_rigid_view",
]

# Histogram resolution of the clustering: bins per average beam spacing. Fine enough to
# separate Hesai Pandar64's 0.167 deg centre beams, coarse enough to keep the DP small.
_BINS_PER_BEAM = 16
# A beam may span at most this many non-empty bins (6 average beam spacings): bounds the DP.
_MAX_BINS_PER_CLUSTER = 6 * _BINS_PER_BEAM
# Fraction of points on each end of the elevation range treated as outliers (clamped onto the
# range, not dropped): returns from the vehicle body or a mirror must not claim a beam.
_OUTLIER_QUANTILE = 5e-4


def _xyz(points) -> np.ndarray:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3:
        raise ValueError(f"points must be N x 3 or N x 4+, got shape {array.shape}")
    return array


def elevation_deg(points, origin=None) -> np.ndarray:
    """Elevation angle ``atan2(z, sqrt(x^2 + y^2))`` in degrees, seen from ``origin`` (default 0)."""
    xyz = _xyz(points)[:, :3].astype(np.float64)
    if origin is not None:
        xyz = xyz - np.asarray(origin, dtype=np.float64).reshape(1, 3)
    return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


def _kmeans_1d_bins(sums: np.ndarray, sq_sums: np.ndarray, counts: np.ndarray, k: int,
                    max_span: int) -> np.ndarray:
    """Optimal partition of B sorted bins into k contiguous groups minimising the within-group
    sum of squares (exact SSE from per-bin sums), groups at most ``max_span`` bins wide.

    Returns (B,) group index per bin, 0 for the lowest group. Dynamic programming over the bins:
    D[c, j] = min_i D[c-1, i-1] + cost(i..j), vectorised over j and the span length.
    """
    B = counts.shape[0]
    if B <= k:
        return np.arange(B, dtype=np.int64)
    S0 = np.concatenate([[0.0], np.cumsum(counts)])
    S1 = np.concatenate([[0.0], np.cumsum(sums)])
    S2 = np.concatenate([[0.0], np.cumsum(sq_sums)])
    W = min(max_span, B)
    j = np.arange(B)
    d = np.arange(W)[:, None]
    i = j[None, :] - d                           # (W, B) first bin of the group ending at j
    valid = i >= 0
    ic = np.where(valid, i, 0)
    n = S0[j + 1][None, :] - S0[ic]
    s = S1[j + 1][None, :] - S1[ic]
    cost = S2[j + 1][None, :] - S2[ic] - np.where(n > 0, s * s / np.maximum(n, 1e-300), 0.0)
    cost = np.where(valid, np.maximum(cost, 0.0), np.inf)   # (W, B), fixed for every layer

    D = np.where(j < W, cost[np.minimum(j, W - 1), j], np.inf)   # one group: bins 0..j
    back = np.zeros((k, B), dtype=np.int32)
    back[0] = 0
    for c in range(1, k):
        prev = np.where(ic >= 1, D[np.maximum(ic - 1, 0)], np.inf)
        prev = np.where(valid & (ic >= 1), prev, np.inf)
        total = prev + cost
        best = np.argmin(total, axis=0)
        D = total[best, j]
        back[c] = j - best                      # first bin of the last group
    # Backtrack from the last bin.
    labels = np.empty(B, dtype=np.int64)
    end = B - 1
    for c in range(k - 1, -1, -1):
        start = int(back[c, end]) if c > 0 else 0
        labels[start: end + 1] = c
        end = start - 1
    return labels


def beam_ids_from_elevation(points, num_beams: int, origin=None) -> np.ndarray:
    """Beam (ring) id of every point, 0 = lowest beam, recovered from the elevation angle.

    The elevations are clustered into ``num_beams`` groups by exact 1-D k-means on a fine
    histogram (each group a contiguous elevation interval). ``origin``: the sensor origin in the
    cloud's frame when the cloud is not in the sensor frame (e.g. an ego/vehicle frame).
    A cloud with fewer distinct elevations than ``num_beams`` gets one id per distinct value.
    Returns ``(N,)`` int64 in ``[0, num_beams)``.
    """
    num_beams = int(num_beams)
    if num_beams < 1:
        raise ValueError(f"num_beams must be >= 1, got {num_beams}")
    elev = elevation_deg(points, origin)
    if elev.size == 0:
        return np.zeros(0, dtype=np.int64)
    if num_beams == 1:
        return np.zeros(elev.size, dtype=np.int64)
    unique, inverse = np.unique(elev, return_inverse=True)
    if unique.size <= num_beams:
        return inverse.astype(np.int64)
    # Clamp rare outliers onto the bulk's range so they join the extreme beams.
    if elev.size * _OUTLIER_QUANTILE >= 1:
        lo, hi = np.quantile(elev, [_OUTLIER_QUANTILE, 1.0 - _OUTLIER_QUANTILE])
        elev = np.clip(elev, lo, hi)
    lo, hi = float(elev.min()), float(elev.max())
    if hi <= lo:
        return np.zeros(elev.size, dtype=np.int64)
    nbins = num_beams * _BINS_PER_BEAM
    bins = np.minimum(((elev - lo) / (hi - lo) * nbins).astype(np.int64), nbins - 1)
    occupied, bin_of_point = np.unique(bins, return_inverse=True)
    counts = np.bincount(bin_of_point).astype(np.float64)
    sums = np.bincount(bin_of_point, weights=elev)
    sq_sums = np.bincount(bin_of_point, weights=elev * elev)
    if occupied.size <= num_beams:
        return bin_of_point.astype(np.int64)
    labels = _kmeans_1d_bins(sums, sq_sums, counts, num_beams, _MAX_BINS_PER_CLUSTER)
    return labels[bin_of_point]


def keep_every_nth_beam(points, n: int, num_beams: int, *, offset: int = 0, origin=None,
                        beam_ids=None) -> np.ndarray:
    """Keep the points of every ``n``-th beam (beam ids ``offset, offset + n, ...`` from the
    lowest), e.g. ``n=4`` turns a 64-beam scan into a 16-beam one.

    Beam ids come from ``beam_ids`` when given (a ring channel), else from
    :func:`beam_ids_from_elevation` with ``num_beams`` and ``origin``.
    """
    array = _xyz(points)
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 <= offset < n:
        raise ValueError(f"offset must be in [0, n), got {offset} for n={n}")
    if beam_ids is None:
        beam_ids = beam_ids_from_elevation(array, num_beams, origin)
    beam_ids = np.asarray(beam_ids)
    if beam_ids.shape != (array.shape[0],):
        raise ValueError(f"beam_ids must have shape ({array.shape[0]},), got {beam_ids.shape}")
    return array[(beam_ids.astype(np.int64) % n) == offset]


def _random_subset(array: np.ndarray, keep: int, rng: np.random.Generator) -> np.ndarray:
    keep = int(min(max(keep, 0), array.shape[0]))
    index = np.sort(rng.choice(array.shape[0], size=keep, replace=False))
    return array[index]


def random_point_dropout(points, drop_ratio: float, seed=None) -> np.ndarray:
    """Drop ``round(drop_ratio * N)`` points uniformly at random (order of the rest kept).

    ``seed``: an int, None or a ``numpy.random.Generator``.
    """
    array = _xyz(points)
    if not 0.0 <= drop_ratio <= 1.0:
        raise ValueError(f"drop_ratio must be in [0, 1], got {drop_ratio}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    drop = int(round(drop_ratio * array.shape[0]))
    return _random_subset(array, array.shape[0] - drop, rng)


def point_dropout(points, p_apply: float = 0.5, rho_min: float = 0.25, n_min: int = 500,
                  rng=None) -> np.ndarray:
    """The paper's density-aware point dropout (Stage-2 fine-tuning, Appendix A).

    With probability ``p_apply`` draw a keep ratio ``rho ~ U[rho_min, 1]`` and keep a random
    subset of ``N_keep = max(n_min, floor(rho * N))`` points (all of them when ``N <= n_min``);
    otherwise return the cloud unchanged (a copy). Paper values: p_apply 0.5, rho_min 0.25,
    n_min 500. ``rng``: a ``numpy.random.Generator``, an int seed or None.
    """
    array = _xyz(points)
    if not 0.0 <= p_apply <= 1.0:
        raise ValueError(f"p_apply must be in [0, 1], got {p_apply}")
    if not 0.0 <= rho_min <= 1.0:
        raise ValueError(f"rho_min must be in [0, 1], got {rho_min}")
    if n_min < 0:
        raise ValueError(f"n_min must be >= 0, got {n_min}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if rng.random() >= p_apply:
        return array.copy()
    rho = rng.uniform(rho_min, 1.0)
    keep = max(int(n_min), math.floor(rho * array.shape[0]))
    return _random_subset(array, keep, rng)


def random_yaw_offset(rng: np.random.Generator, max_translation_m: float = 10.0) -> np.ndarray:
    """The unknown initial offset of the registration protocol (tests, bench/registration.py):
    yaw uniform in +-180 deg and a horizontal translation of uniform length in [0, max] along a
    uniform direction. Returns a 4x4 float64 transform."""
    from cvsd_model.geometry import rotation_about_axis

    T = np.eye(4)
    T[:3, :3] = rotation_about_axis([0, 0, 1], rng.uniform(-np.pi, np.pi))
    direction = rng.uniform(-np.pi, np.pi)
    T[:3, 3] = rng.uniform(0, max_translation_m) * np.array([math.cos(direction), math.sin(direction), 0.0])
    return T


def random_rigid_view(rng: np.random.Generator, max_rotation_deg: float = 15.0,
                      max_translation_m: float = 2.0) -> np.ndarray:
    """Stage 1's rigid-view augmentation T_aug (Appendix A): a rotation about a uniformly random
    axis by an angle ~ U[-max, max] deg and a translation ~ U[-t, t]^3 m. 4x4 float64.

    Applied to a scan without resampling (same points, same order), so view A's point i and
    view B's point i correspond."""
    from cvsd_model.geometry import rotation_about_axis

    axis = rng.normal(size=3)
    while np.linalg.norm(axis) < 1e-9:  # a zero draw has no direction (probability ~0)
        axis = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis(axis, math.radians(rng.uniform(-max_rotation_deg, max_rotation_deg)))
    T[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, size=3)
    return T
