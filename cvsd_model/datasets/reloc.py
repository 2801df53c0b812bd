"""Relocalization pair lists (beyond the paper; the node's own job) and wrong-place negatives.

Relocalization: a prior map is accumulated from a sequence's first pass over a place, and a
query scan from a later pass over the same place is registered against it, with an unknown
heading. From one sequence's poses alone (KITTI 00, 05 and 08 drive through places again):

- a frame ``j`` is a *revisit* when some frame ``i`` recorded at least `min_revisit_gap_s`
  earlier lies within `revisit_radius_m` of it; its *anchor* is the nearest such ``i``;
- the *submap* of the anchor is the run of consecutive frames around it (all at least
  `min_revisit_gap_s` before the query) whose positions lie within `submap_radius_m` of the
  anchor's, every `submap_stride`-th counted from the anchor; their scans, carried into the
  anchor's sensor frame by the poses, form the map the query is registered against;
- queries are revisits at least `query_spacing_m` from each other (greedy in time order);
- each query gets a random heading: its cloud is turned by a yaw uniform in [-180, 180) deg
  about the sensor's z axis, drawn from ``numpy.random.default_rng([seed, j])``.

A record's target is the anchor scan and its extra keys say how to build the map and move the
query (cvsd_model.eval.benchmark reads them):

- ``target_submap``: [{"scan": path, "T_target_scan": 4x4}, ...] (the anchor itself first,
  identity), ``submap_voxel_m``: the voxel the merged map is thinned with;
- ``source_offset``: 4x4 applied to the query as read (``p = offset p_file``); the listed
  ``T_target_source`` already includes it: ``inv(T_w_anchor) T_w_query inv(offset)``.

Wrong-place negatives (``negative: true``; no correct transform exists, ``T_target_source`` is
the identity and must not be scored as a pose): the same query against a submap of the same
sequence none of whose frames lies within `negative_min_distance_m` (50 m) of the query
(``reloc`` negatives), and scan pairs of one sequence at least 50 m apart
(``wrong_place_pairs``).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvsd_model.datasets.pairs import (KITTI_SCAN_PATH, PairList, PairRecord, _calibrations,
                                       _poses_files, read_kitti_poses)

__all__ = [
    "relocalization_pairs",
    "wrong_place_pairs",
    "kitti_world_velodyne_poses",
    "kitti_relocalization_pairs",
    "kitti_wrong_place_pairs",
    "KITTI_REVISIT_SEQUENCES",
]

#: KITTI odometry sequences with loops (a later pass over an earlier place).
KITTI_REVISIT_SEQUENCES = ("00", "05", "08")


def _yaw(angle_rad: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _times(count: int, times_s: Sequence[float] | None, frame_rate_hz: float) -> np.ndarray:
    if times_s is None:
        if frame_rate_hz <= 0:
            raise ValueError(f"frame_rate_hz must be > 0, got {frame_rate_hz}")
        return np.arange(count, dtype=np.float64) / frame_rate_hz
    times = np.asarray(times_s, dtype=np.float64)
    if times.shape != (count,):
        raise ValueError(f"times_s must hold one time per pose ({count}), got {times.shape}")
    if np.any(np.diff(times) < 0):
        raise ValueError("times_s must be non-decreasing")
    return times


def _check_inputs(poses: np.ndarray, scan_paths: Sequence[str]) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4) T_world_sensor, got {poses.shape}")
    if len(scan_paths) != len(poses):
        raise ValueError(f"{len(scan_paths)} scan paths for {len(poses)} poses")
    return poses


def _submap(positions: np.ndarray, anchor: int, last_allowed: int, radius: float,
            stride: int) -> list[int]:
    """Frames of the consecutive run around `anchor` (indices <= last_allowed) within
    `radius` of the anchor's position, every `stride`-th counted from the anchor."""
    frames = [anchor]
    for step in (-1, 1):
        k = anchor + step
        while 0 <= k <= last_allowed and \
                np.linalg.norm(positions[k] - positions[anchor]) <= radius:
            if (k - anchor) % stride == 0:
                frames.append(k)
            k += step
    return [anchor] + sorted(f for f in frames if f != anchor)


def relocalization_pairs(poses: np.ndarray, scan_paths: Sequence[str], sequence: str,
                         sensor: str, *, times_s: Sequence[float] | None = None,
                         frame_rate_hz: float = 10.0, min_revisit_gap_s: float = 30.0,
                         revisit_radius_m: float = 4.0, submap_radius_m: float = 20.0,
                         submap_stride: int = 5, query_spacing_m: float = 10.0,
                         max_queries: int | None = None, negatives_per_query: int = 0,
                         negative_min_distance_m: float = 50.0, submap_voxel_m: float = 0.2,
                         random_heading: bool = True, seed: int = 0) -> PairList:
    """Relocalization pairs (and optional wrong-place negatives) of one sequence; see the
    module doc for the rule. `poses` (N, 4, 4) are T_world_sensor of the scans in
    `scan_paths` (relative POSIX paths), in recording order; `times_s` their times (default
    frame index / `frame_rate_hz`). Positives come first, in query order; each query's
    `negatives_per_query` negatives follow all positives.
    """
    poses = _check_inputs(poses, scan_paths)
    if submap_stride < 1:
        raise ValueError(f"submap_stride must be >= 1, got {submap_stride}")
    times = _times(len(poses), times_s, frame_rate_hz)
    positions = poses[:, :3, 3]
    queries: list[tuple[int, int]] = []
    for j in range(len(poses)):
        earlier = np.flatnonzero(times <= times[j] - min_revisit_gap_s)
        if not len(earlier):
            continue
        distance = np.linalg.norm(positions[earlier] - positions[j], axis=1)
        best = int(np.argmin(distance))
        if distance[best] > revisit_radius_m:
            continue
        if any(np.linalg.norm(positions[j] - positions[q]) < query_spacing_m
               for q, _ in queries):
            continue
        queries.append((j, int(earlier[best])))
    revisits = len(queries)
    if max_queries is not None and len(queries) > max_queries:
        keep = np.sort(np.random.default_rng([seed, 1]).choice(len(queries), max_queries,
                                                               replace=False))
        queries = [queries[k] for k in keep]

    def record(j: int, anchor: int, last: int, negative: bool) -> PairRecord:
        frames = _submap(positions, anchor, last, submap_radius_m, submap_stride)
        T_anchor_inv = np.linalg.inv(poses[anchor])
        offset = _yaw(np.random.default_rng([seed, j, int(negative), anchor]).uniform(
            -math.pi, math.pi)) if random_heading else np.eye(4)
        T = np.eye(4) if negative else T_anchor_inv @ poses[j] @ np.linalg.inv(offset)
        extra: dict[str, Any] = {
            "kind": "reloc-wrong-place" if negative else "reloc",
            "source_frame": j, "target_frame": anchor,
            "target_submap": [{"scan": scan_paths[f],
                               "T_target_scan": (T_anchor_inv @ poses[f]).tolist()}
                              for f in frames],
            "submap_voxel_m": float(submap_voxel_m),
            "source_offset": offset.tolist(),
            "time_gap_s": float(f"{times[j] - times[anchor]:.6g}"),
            "distance_m": float(f"{np.linalg.norm(positions[j] - positions[anchor]):.6g}"),
            "reference": "official",
        }
        if negative:
            extra["negative"] = True
            nearest = min(np.linalg.norm(positions[f] - positions[j]) for f in frames)
            extra["min_map_distance_m"] = float(f"{nearest:.6g}")
        return PairRecord(scan_paths[j], scan_paths[anchor], T, sensor, sequence, extra,
                          where=f"reloc {sequence} query {j}")

    records = PairList()
    for j, anchor in queries:
        records.append(record(j, anchor, int(np.searchsorted(times, times[j] - min_revisit_gap_s,
                                                             side="right")) - 1, False))
    negatives = 0
    for j, _ in queries:
        if negatives_per_query <= 0:
            break
        last = int(np.searchsorted(times, times[j] - min_revisit_gap_s, side="right")) - 1
        far = np.flatnonzero(np.linalg.norm(positions[:last + 1] - positions[j], axis=1)
                             >= negative_min_distance_m + submap_radius_m)
        rng = np.random.default_rng([seed, j, 2])
        chosen = rng.permutation(far)[:negatives_per_query]
        for anchor in sorted(int(a) for a in chosen):
            records.append(record(j, anchor, last, True))
            negatives += 1
    records.meta = {
        "dataset": "relocalization", "sequence": sequence, "sensor": sensor,
        "rule": "revisit: a frame within revisit_radius_m of a frame >= min_revisit_gap_s "
                "earlier; map: the anchor's consecutive run within submap_radius_m (every "
                "submap_stride-th) merged in the anchor frame; random heading on the query",
        "min_revisit_gap_s": float(min_revisit_gap_s), "revisit_radius_m": float(revisit_radius_m),
        "submap_radius_m": float(submap_radius_m), "submap_stride": int(submap_stride),
        "query_spacing_m": float(query_spacing_m), "revisits": revisits,
        "queries": len(queries), "negatives": negatives,
        "negative_min_distance_m": float(negative_min_distance_m), "seed": int(seed),
        "random_heading": bool(random_heading),
    }
    return records


def wrong_place_pairs(poses: np.ndarray, scan_paths: Sequence[str], sequence: str,
                      sensor: str, count: int, *, min_distance_m: float = 50.0,
                      seed: int = 0) -> PairList:
    """`count` scan pairs of one sequence whose sensor positions are at least
    `min_distance_m` apart (``negative: true``, identity T), drawn by
    ``default_rng([seed, 3])``: the source uniformly, the target uniformly among the frames
    far enough from it; records in draw order."""
    poses = _check_inputs(poses, scan_paths)
    positions = poses[:, :3, 3]
    rng = np.random.default_rng([seed, 3])
    records = PairList()
    attempts = 0
    while len(records) < count:
        attempts += 1
        if attempts > 100 * max(count, 1):
            raise ValueError(f"sequence {sequence}: found only {len(records)} frame pairs at "
                             f"least {min_distance_m} m apart")
        i = int(rng.integers(len(poses)))
        far = np.flatnonzero(np.linalg.norm(positions - positions[i], axis=1) >= min_distance_m)
        if not len(far):
            continue
        j = int(rng.choice(far))
        records.append(PairRecord(
            scan_paths[i], scan_paths[j], np.eye(4), sensor, sequence,
            {"kind": "wrong-place", "negative": True, "source_frame": i, "target_frame": j,
             "distance_m": float(f"{np.linalg.norm(positions[i] - positions[j]):.6g}")},
            where=f"wrong-place {sequence} ({i}, {j})"))
    records.meta = {"dataset": "wrong-place negatives", "sequence": sequence,
                    "min_distance_m": float(min_distance_m), "count": int(count),
                    "seed": int(seed)}
    return records


# --------------------------------------------------------------------------------------------
# KITTI
# --------------------------------------------------------------------------------------------
def kitti_world_velodyne_poses(poses_file: str | Path, Tr: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_world_velodyne = P_cam0 Tr of a KITTI odometry poses file."""
    return read_kitti_poses(poses_file) @ np.asarray(Tr, dtype=np.float64)


def _kitti_sequences(poses: Any, sequences: Sequence[Any] | None, calib: Any):
    from cvsd_model.datasets.kitti import KITTI_SENSOR

    files = _poses_files(poses, sequences)
    calibrations = _calibrations(calib, list(files))
    for seq, file in files.items():
        T = kitti_world_velodyne_poses(file, calibrations[seq][0])
        paths = [KITTI_SCAN_PATH.format(sequence=seq, frame=k) for k in range(len(T))]
        yield seq, T, paths, KITTI_SENSOR


def kitti_relocalization_pairs(poses: Any, sequences: Sequence[Any] | None =
                               KITTI_REVISIT_SEQUENCES, calib: Any = None,
                               **kwargs: Any) -> PairList:
    """relocalization_pairs over KITTI odometry sequences (00, 05, 08 by default) from the
    official poses (and the built-in or given Tr, as kitti_pairs); keyword arguments go to
    relocalization_pairs. Records of all sequences, in sequence order."""
    out = PairList()
    metas = {}
    for seq, T, paths, sensor in _kitti_sequences(poses, sequences, calib):
        part = relocalization_pairs(T, paths, seq, sensor, **kwargs)
        out.extend(part)
        metas[seq] = part.meta
    out.meta = {"dataset": "kitti_odometry relocalization",
                "root": "the KITTI odometry 'dataset' folder (holds sequences/NN/velodyne)",
                "sequences": metas}
    return out


def kitti_wrong_place_pairs(poses: Any, sequences: Sequence[Any] | None, count: int,
                            calib: Any = None, *, min_distance_m: float = 50.0,
                            seed: int = 0) -> PairList:
    """`count` wrong-place negatives per KITTI sequence (wrong_place_pairs)."""
    out = PairList()
    for seq, T, paths, sensor in _kitti_sequences(poses, sequences, calib):
        out.extend(wrong_place_pairs(T, paths, seq, sensor, count,
                                     min_distance_m=min_distance_m, seed=seed))
    out.meta = {"dataset": "kitti_odometry wrong-place negatives", "count_per_sequence": count,
                "min_distance_m": float(min_distance_m), "seed": int(seed)}
    return out
