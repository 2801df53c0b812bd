"""Keyframe sequences as LiDAR SLAM tools save them, and relocalization cases built from them.

Layout (FAST-LIO / SC-A-LOAM / SC-PGO "save" format, e.g. ``../shared/data/livox_avia_handheld``):

    ROOT/Scans/NNNNNN.pcd      one keyframe per file, sensor frame (x y z intensity)
    ROOT/optimized_poses.txt   one line per keyframe: row-major 3 x 4 T_world_sensor (KITTI style)
    ROOT/times.txt             one time [s] per keyframe (optional)

Keyframe k is line k of the pose file; a pose file longer than the scans present (some tools
save every pose but only some scans) is cut to the keyframes whose scan exists, and a times file
with more lines than poses is cut likewise. The poses are the SLAM run's estimates, not ground
truth: trust them to the few centimetres a loop-closed LiDAR SLAM run gives.

`relocalization_cases` turns one sequence into a relocalization benchmark without any crop: a
prior map from some keyframes (the ``map_frames``), queries from the others, each a real scan
at a pose none of the map's keyframes had. Each query is labelled by how much of what it sees
the map holds at its reference pose (`overlap`: the share of its points within
`overlap_radius` of a map point): ``positive`` (at least `positive_overlap`: inside the map),
``edge`` (between `edge_overlap` and `positive_overlap`: at the map's border, partly outside it)
and ``negative`` (below `edge_overlap`: outside the map; no pose in the map is right). The label
is the scan's own view, so it works alike for a 360 deg spinning sensor and a 70 deg solid-state
one (a handheld sensor turning in place sees new space without moving).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cvsd_model.io import read_points

__all__ = ["KeyframeSequence", "RelocalizationCase", "relocalization_cases", "map_from_keyframes",
           "level_base", "SPLITS"]

#: How the map's keyframes are chosen: "time" = the first `map_share` of the recording (queries
#: from later: revisits after a loop), "interleave" = every `stride`-th keyframe (queries are the
#: ones between: a map frame at most stride / 2 keyframes away).
SPLITS = ("time", "interleave")


def _read_poses(path: Path) -> np.ndarray:
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers per line (row-major 3 x 4 pose), got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


@dataclass
class KeyframeSequence:
    name: str
    root: Path
    scans: list[Path]
    poses: np.ndarray                       # (N, 4, 4) T_world_sensor
    times: np.ndarray                       # (N,) [s]; keyframe index / 2 Hz when no times file

    @classmethod
    def load(cls, root: str | Path, poses: str = "optimized_poses.txt", name: str | None = None
             ) -> "KeyframeSequence":
        root = Path(root)
        scan_dir = root / "Scans"
        if not scan_dir.is_dir():
            raise FileNotFoundError(f"{scan_dir}: no such folder (a keyframe sequence has Scans/NNNNNN.pcd)")
        pose_path = root / poses
        if not pose_path.is_file():
            raise FileNotFoundError(f"{pose_path}: no such pose file")
        all_poses = _read_poses(pose_path)
        scans = []
        for k in range(len(all_poses)):
            path = scan_dir / f"{k:06d}.pcd"
            if not path.is_file():
                break
            scans.append(path)
        if not scans:
            raise FileNotFoundError(f"{scan_dir}: no 000000.pcd (keyframes are numbered from 0)")
        count = len(scans)
        times_path = root / "times.txt"
        if times_path.is_file():
            times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
            if len(times) < count:
                raise ValueError(f"{times_path}: {len(times)} times for {count} keyframes")
            times = times[:count]
        else:
            times = np.arange(count) / 2.0
        return cls(name or root.name, root, scans, all_poses[:count], times)

    def __len__(self) -> int:
        return len(self.scans)

    def points(self, index: int) -> np.ndarray:
        """(M, 4) float32 keyframe `index` in its sensor frame."""
        return read_points(self.scans[index])

    def world_points(self, index: int) -> np.ndarray:
        pts = self.points(index)
        T = self.poses[index]
        out = pts.copy()
        out[:, :3] = (pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        return out


def map_from_keyframes(sequence: KeyframeSequence, frames, voxel_size: float) -> np.ndarray:
    """The keyframes `frames` in the world frame, merged and voxel-averaged (M, 4) float32."""
    from cvsd_model.sim.scenes import voxel_downsample_with_intensity

    clouds = [sequence.world_points(k) for k in frames]
    if not clouds:
        raise ValueError("a map needs at least one keyframe")
    return voxel_downsample_with_intensity(np.concatenate(clouds), voxel_size)


@dataclass
class RelocalizationCase:
    sequence: str
    query: int                      # keyframe index of the query
    label: str                      # positive | edge | negative
    overlap: float                  # share of the query's points within overlap_radius of the map
    T_map_sensor: np.ndarray        # reference pose of the query in the map (world) frame
    nearest_map_frame_m: float      # distance to the nearest map keyframe position
    extra: dict = field(default_factory=dict)


def _map_frames(sequence: KeyframeSequence, split: str, map_share: float, stride: int, gap_s: float):
    n = len(sequence)
    if split == "time":
        t0, t1 = sequence.times[0], sequence.times[-1]
        cut = t0 + map_share * (t1 - t0)
        frames = np.flatnonzero(sequence.times <= cut)
        queries = np.flatnonzero(sequence.times > cut + gap_s)
    elif split == "interleave":
        if stride < 2:
            raise ValueError(f"interleave stride must be >= 2, got {stride}")
        frames = np.arange(0, n, stride)
        queries = np.setdiff1d(np.arange(n), frames)
    else:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return frames, queries


def relocalization_cases(sequence: KeyframeSequence, *, split: str = "time", map_share: float = 0.6,
                         stride: int = 2, gap_s: float = 0.0, query_stride: int = 1, voxel_size: float = 0.2,
                         overlap_radius: float = 0.5, positive_overlap: float = 0.5,
                         edge_overlap: float = 0.1) -> tuple[np.ndarray, list[RelocalizationCase], np.ndarray]:
    """(map points (M, 4) world frame, the cases, the map's keyframe indices); see the module
    docstring. Queries are every `query_stride`-th candidate keyframe."""
    from scipy.spatial import cKDTree

    frames, queries = _map_frames(sequence, split, map_share, stride, gap_s)
    if len(frames) == 0 or len(queries) == 0:
        raise ValueError(f"{sequence.name}: split {split!r} leaves {len(frames)} map and {len(queries)} query keyframes")
    map_points = map_from_keyframes(sequence, frames, voxel_size)
    tree = cKDTree(map_points[:, :3])
    map_xyz = sequence.poses[frames, :3, 3]
    cases = []
    for k in queries[::query_stride]:
        world = sequence.world_points(int(k))[:, :3]
        dist, _ = tree.query(world, k=1, distance_upper_bound=overlap_radius)
        overlap = float(np.isfinite(dist).mean()) if len(world) else 0.0
        label = "positive" if overlap >= positive_overlap else ("edge" if overlap >= edge_overlap else "negative")
        nearest = float(np.min(np.linalg.norm(map_xyz - sequence.poses[k, :3, 3], axis=1)))
        cases.append(RelocalizationCase(sequence.name, int(k), label, overlap, sequence.poses[k].copy(), nearest))
    return map_points, cases, frames


def level_base(T_world_sensor: np.ndarray, rng: np.random.Generator | None = None,
               noise_deg: float = 0.5) -> np.ndarray:
    """T_base_sensor of a level base frame at the sensor with the sensor's heading: the sensor's
    roll and pitch in the world (plus `noise_deg` of Gaussian noise about x and y), no
    translation, no yaw. What an IMU tells a handheld or tilted sensor (gravity), and all the
    relocalization benchmark gives a query of its reference: never its position or heading."""
    R = np.asarray(T_world_sensor, dtype=np.float64)[:3, :3]
    yaw = math.atan2(R[1, 0], R[0, 0])
    c, s = math.cos(-yaw), math.sin(-yaw)
    level = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    ax, ay = np.radians(rng.normal(0.0, noise_deg, 2)) if rng is not None and noise_deg > 0 else (0.0, 0.0)
    Rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    Ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    T = np.eye(4)
    T[:3, :3] = Rx @ Ry @ level
    return T
