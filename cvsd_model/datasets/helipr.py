"""HeLiPR: the four LiDAR record layouts, the per-sensor ground truth, and the paper's
cross-sensor pair lists (Appendix D).

Layout of one sequence folder (HeLiPR's public tooling)::

    <root>/<Sequence>/LiDAR/<Sensor>/<timestamp_ns>.bin     one scan per file
    <root>/<Sequence>/LiDAR_GT/<Sensor>_gt.txt              one line per scan: t x y z qx qy qz qw

with Sensor one of ``Ouster`` (OS2-128), ``Velodyne`` (VLP-16), ``Avia`` (Livox Avia) and
``Aeva`` (Aeva Aeries II, FMCW). Scans are packed little-endian records without padding
(numpy structured dtypes below, ``itemsize`` = the record size):

- Ouster: float32 x, y, z, intensity; uint32 t; uint16 reflectivity, ring, ambient (26 bytes);
- Velodyne: float32 x, y, z, intensity; uint16 ring; float32 time (22 bytes);
- Livox Avia: float32 x, y, z; uint8 reflectivity, tag, line; uint32 offset_time (19 bytes);
- Aeva: float32 x, y, z, reflectivity, velocity; int32 time_offset; uint8 line_index; float32
  intensity (29 bytes); files stamped at or before ``AEVA_SHORT_RECORD_LAST_STAMP`` lack the last
  field (25 bytes).

``read_helipr_scan`` returns the project's (N, 4) float32 x, y, z, intensity in the sensor frame;
the intensity column is the sensor's ``intensity`` field, Livox's ``reflectivity`` (0-255), and
for Aeva files without an intensity field, the ``reflectivity`` field.

Ground truth: ``t`` is the scan's stamp in nanoseconds, ``x y z`` metres and ``qx qy qz qw`` the
unit quaternion of the sensor's orientation in one global frame per sequence (the GNSS/INS
solution carried to that sensor): ``p_global = R(q) p_sensor + t``. Between two GT stamps the pose
is interpolated (translation linearly, rotation by slerp); no pose is extrapolated.

``helipr_pairs`` builds the paper's cross-sensor list: per sequence (held out: KAIST05, DCC05,
RIVER05) and query sensor, each query scan is matched in GNSS/INS time to the Ouster reference
scan nearest in time (never the query scan itself), kept when the two sensor positions are less
than 5 m apart, and 50 queries per sequence and sensor are taken evenly spaced in time:
3 x 50 x 4 = 600 pairs.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Sequence

import numpy as np

from cvsd_model.datasets.pairs import PairList, PairRecord

__all__ = [
    "HELIPR_SENSORS",
    "HELIPR_DTYPES",
    "AEVA_SHORT_DTYPE",
    "AEVA_SHORT_RECORD_LAST_STAMP",
    "HELIPR_TEST_SEQUENCES",
    "helipr_dtype",
    "read_helipr_records",
    "read_helipr_scan",
    "HeliprTrajectory",
    "read_helipr_gt",
    "helipr_pairs",
    "helipr_sensor_of",
    "helipr_scan_path",
]

#: Sensor folder names, and the project's sensor labels of their scans.
HELIPR_SENSORS = {"Ouster": "helipr/Ouster", "Velodyne": "helipr/Velodyne",
                  "Avia": "helipr/Avia", "Aeva": "helipr/Aeva"}
#: The held-out sequences of the paper's HeLiPR protocol.
HELIPR_TEST_SEQUENCES = ("KAIST05", "DCC05", "RIVER05")

HELIPR_DTYPES: dict[str, np.dtype] = {
    "Ouster": np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                        ("t", "<u4"), ("reflectivity", "<u2"), ("ring", "<u2"),
                        ("ambient", "<u2")]),
    "Velodyne": np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                          ("ring", "<u2"), ("time", "<f4")]),
    "Avia": np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectivity", "u1"),
                      ("tag", "u1"), ("line", "u1"), ("offset_time", "<u4")]),
    "Aeva": np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectivity", "<f4"),
                      ("velocity", "<f4"), ("time_offset", "<i4"), ("line_index", "u1"),
                      ("intensity", "<f4")]),
}
#: Aeva records of files stamped at or before AEVA_SHORT_RECORD_LAST_STAMP (no intensity).
AEVA_SHORT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectivity", "<f4"),
                             ("velocity", "<f4"), ("time_offset", "<i4"),
                             ("line_index", "u1")])
AEVA_SHORT_RECORD_LAST_STAMP = 1691936557946849179


def _sensor_name(sensor: str) -> str:
    """'Ouster' from 'Ouster', 'ouster' or 'helipr/Ouster'."""
    name = str(sensor).split("/")[-1]
    for known in HELIPR_SENSORS:
        if name.lower() == known.lower():
            return known
    raise ValueError(f"unknown HeLiPR sensor {sensor!r}; known: {', '.join(HELIPR_SENSORS)}")


def helipr_sensor_of(label: str) -> str | None:
    """The HeLiPR sensor folder name of a pair-list sensor label (``helipr/Avia`` -> ``Avia``),
    or None when the label is not a HeLiPR one."""
    if not str(label).startswith("helipr/"):
        return None
    return _sensor_name(label)


def _file_stamp(path: Path) -> int:
    if not re.fullmatch(r"\d+", path.stem):
        raise ValueError(f"{path}: a HeLiPR scan is named <timestamp_ns>.bin")
    return int(path.stem)


def helipr_dtype(sensor: str, stamp_ns: int | None = None) -> np.dtype:
    """The record dtype of `sensor`'s scans; for Aeva it depends on the file stamp (the
    25-byte records without intensity at or before AEVA_SHORT_RECORD_LAST_STAMP)."""
    name = _sensor_name(sensor)
    if name == "Aeva":
        if stamp_ns is None:
            raise ValueError("the Aeva record layout depends on the file's stamp: pass stamp_ns")
        if int(stamp_ns) <= AEVA_SHORT_RECORD_LAST_STAMP:
            return AEVA_SHORT_DTYPE
    return HELIPR_DTYPES[name]


def read_helipr_records(path: str | Path, sensor: str) -> np.ndarray:
    """The structured records of one scan file (the layout of `sensor`, Aeva by the stamp)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such HeLiPR scan")
    stamp = _file_stamp(path) if _sensor_name(sensor) == "Aeva" else None
    dtype = helipr_dtype(sensor, stamp)
    size = path.stat().st_size
    if size % dtype.itemsize:
        raise ValueError(f"{path}: {size} bytes is not a whole number of {dtype.itemsize}-byte "
                         f"{_sensor_name(sensor)} records")
    return np.fromfile(path, dtype=dtype)


def read_helipr_scan(path: str | Path, sensor: str) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of one scan (see the module doc for the intensity
    column); rows with a non-finite coordinate are dropped."""
    records = read_helipr_records(path, sensor)
    names = records.dtype.names
    value = "intensity" if "intensity" in names else "reflectivity"
    cloud = np.empty((len(records), 4), dtype=np.float32)
    for k, key in enumerate(("x", "y", "z", value)):
        cloud[:, k] = records[key]
    return cloud[np.isfinite(cloud).all(axis=1)]


def helipr_scan_path(sequence: str, sensor: str, stamp_ns: int) -> str:
    """``<Sequence>/LiDAR/<Sensor>/<stamp>.bin`` (relative to the HeLiPR root)."""
    return f"{sequence}/LiDAR/{_sensor_name(sensor)}/{int(stamp_ns)}.bin"


# --------------------------------------------------------------------------------------------
# ground truth
# --------------------------------------------------------------------------------------------
def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) x, y, z, w unit quaternions -> (N, 3, 3) rotations."""
    x, y, z, w = (q[:, k] for k in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def _slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # the shorter arc
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(dot, 1.0))
    return (math.sin((1 - u) * theta) * q0 + math.sin(u * theta) * q1) / math.sin(theta)


def _stamp(text: str, where: str) -> int:
    try:
        return int(text) if text.isdigit() else int(Decimal(text))
    except (InvalidOperation, ValueError):
        raise ValueError(f"{where}: stamp {text!r} is not a number") from None


@dataclass(frozen=True)
class HeliprTrajectory:
    """One sensor's ground truth: ``stamps_ns`` (N,) int64 ascending, ``positions`` (N, 3)
    metres and ``quaternions`` (N, 4) x, y, z, w of T_global_sensor."""

    stamps_ns: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def poses(self) -> np.ndarray:
        """(N, 4, 4) T_global_sensor at the GT stamps."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, :3, :3] = _quaternion_matrix(self.quaternions)
        T[:, :3, 3] = self.positions
        return T

    def pose_at(self, stamp_ns: int, max_gap_ns: int = 200_000_000) -> np.ndarray | None:
        """T_global_sensor (4, 4) at `stamp_ns`: a GT sample's pose at its own stamp, else the
        interpolation between the two samples around it when they are at most `max_gap_ns`
        apart (0.2 s); None outside the trajectory or across a larger gap."""
        stamps = self.stamps_ns
        k = int(np.searchsorted(stamps, stamp_ns))
        if k < len(stamps) and stamps[k] == stamp_ns:
            i = j = k
            u = 0.0
        else:
            if k == 0 or k == len(stamps):
                return None
            i, j = k - 1, k
            if stamps[j] - stamps[i] > max_gap_ns:
                return None
            u = float(stamp_ns - stamps[i]) / float(stamps[j] - stamps[i])
        T = np.eye(4)
        q = self.quaternions[i] if i == j else _slerp(self.quaternions[i], self.quaternions[j], u)
        T[:3, :3] = _quaternion_matrix(q[None])[0]
        T[:3, 3] = (1 - u) * self.positions[i] + u * self.positions[j]
        return T


def read_helipr_gt(path: str | Path) -> HeliprTrajectory:
    """``<Sensor>_gt.txt``: lines ``t x y z qx qy qz qw`` (t in ns; blank and ``#`` lines
    skipped; commas accepted as separators). Quaternions are normalised; rows are sorted by
    stamp; a repeated stamp, a zero quaternion or a line of another length is an error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such HeLiPR ground-truth file")
    stamps, values = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        parts = line.split()
        where = f"{path}:{number}"
        if len(parts) != 8:
            raise ValueError(f"{where}: {len(parts)} fields; a HeLiPR GT line is "
                             "t x y z qx qy qz qw")
        stamps.append(_stamp(parts[0], where))
        try:
            values.append([float(v) for v in parts[1:]])
        except ValueError as exc:
            raise ValueError(f"{where}: non-numeric pose ({exc})") from None
    if not stamps:
        raise ValueError(f"{path}: no pose")
    stamps_arr = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(stamps_arr, kind="stable")
    stamps_arr = stamps_arr[order]
    if np.any(np.diff(stamps_arr) == 0):
        raise ValueError(f"{path}: repeated stamp {int(stamps_arr[np.diff(stamps_arr) == 0][0])}")
    data = np.asarray(values, dtype=np.float64)[order]
    if not np.isfinite(data).all():
        raise ValueError(f"{path}: non-finite pose entries")
    norms = np.linalg.norm(data[:, 3:], axis=1)
    if np.any(norms < 1e-9):
        raise ValueError(f"{path}: zero quaternion")
    return HeliprTrajectory(stamps_arr, data[:, :3], data[:, 3:] / norms[:, None])


# --------------------------------------------------------------------------------------------
# pairs
# --------------------------------------------------------------------------------------------
def _scan_stamps(folder: Path) -> np.ndarray:
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such HeLiPR scan folder")
    stamps = sorted(int(p.stem) for p in folder.glob("*.bin") if re.fullmatch(r"\d+", p.stem))
    if not stamps:
        raise FileNotFoundError(f"{folder}: no <timestamp_ns>.bin scan")
    return np.asarray(stamps, dtype=np.int64)


def _evenly(count: int, keep: int) -> np.ndarray:
    """`keep` indices of range(count) evenly spaced (first and last included), ascending."""
    if keep >= count:
        return np.arange(count)
    if keep == 1:
        return np.array([count // 2])
    return np.unique(np.round(np.linspace(0, count - 1, keep)).astype(np.int64))


def helipr_pairs(root: str | Path, sequences: Sequence[str] = HELIPR_TEST_SEQUENCES,
                 query_sensors: Sequence[str] = ("Ouster", "Velodyne", "Avia", "Aeva"),
                 reference_sensor: str = "Ouster", *, pairs_per_sequence: int = 50,
                 max_distance_m: float = 5.0, max_time_gap_ns: int = 200_000_000,
                 strict_count: bool = True) -> PairList:
    """The paper's HeLiPR cross-sensor pairs (Appendix D) from the scans' stamps and the GT.

    For each sequence and query sensor: every query scan ``<Sensor>/<t_q>.bin`` whose GT pose
    exists at t_q (HeliprTrajectory.pose_at, interpolated over gaps up to `max_time_gap_ns`) is
    matched to the reference scan (``Ouster``) nearest in time among those with a GT pose, the
    query file itself excluded (Ouster queries get a neighbouring Ouster scan); the match is kept
    when the two sensor positions are less than `max_distance_m` (5 m) apart. Of the kept
    matches, `pairs_per_sequence` (50) evenly spaced in time are listed (first and last
    included). With `strict_count` a sequence / sensor with fewer matches is an error.

    Records: source = the query scan, target = the reference scan (paths relative to `root`),
    ``T_target_source = inv(T_global_ref(t_r)) T_global_query(t_q)``, sensor = the query's label
    (``helipr/Velodyne``...), ``source_sensor`` / ``target_sensor`` the two labels, sequence =
    the sequence name; extra ``source_stamp_ns``, ``target_stamp_ns``, ``distance_m``,
    ``time_gap_ms``, ``reference: official``.
    """
    root = Path(root)
    if max_distance_m <= 0:
        raise ValueError(f"max_distance_m must be > 0, got {max_distance_m}")
    reference_sensor = _sensor_name(reference_sensor)
    records = PairList()
    counts: dict[str, dict[str, int]] = {}
    for sequence in sequences:
        base = root / sequence
        ref_traj = read_helipr_gt(base / "LiDAR_GT" / f"{reference_sensor}_gt.txt")
        ref_stamps_all = _scan_stamps(base / "LiDAR" / reference_sensor)
        ref_poses = {int(s): ref_traj.pose_at(int(s), max_time_gap_ns) for s in ref_stamps_all}
        ref_stamps = np.asarray([s for s, T in ref_poses.items() if T is not None], np.int64)
        if len(ref_stamps) == 0:
            raise ValueError(f"{base}: no {reference_sensor} scan has a ground-truth pose")
        counts[sequence] = {}
        for sensor in (_sensor_name(s) for s in query_sensors):
            traj = read_helipr_gt(base / "LiDAR_GT" / f"{sensor}_gt.txt")
            matches = []
            for t_q in _scan_stamps(base / "LiDAR" / sensor):
                T_q = traj.pose_at(int(t_q), max_time_gap_ns)
                if T_q is None:
                    continue
                k = int(np.searchsorted(ref_stamps, t_q))
                options = [i for i in (k - 1, k, k + 1) if 0 <= i < len(ref_stamps)]
                if sensor == reference_sensor:
                    options = [i for i in options if ref_stamps[i] != t_q]
                if not options:
                    continue
                best = min(options, key=lambda i: (abs(int(ref_stamps[i]) - int(t_q)), i))
                t_r = int(ref_stamps[best])
                T_r = ref_poses[t_r]
                distance = float(np.linalg.norm(T_q[:3, 3] - T_r[:3, 3]))
                if distance < max_distance_m:
                    matches.append((int(t_q), t_r, distance, np.linalg.inv(T_r) @ T_q))
            counts[sequence][sensor] = len(matches)
            if strict_count and len(matches) < pairs_per_sequence:
                raise ValueError(f"{base}: only {len(matches)} {sensor} queries have a "
                                 f"{reference_sensor} reference within {max_distance_m} m "
                                 f"(need {pairs_per_sequence})")
            for index in _evenly(len(matches), pairs_per_sequence):
                t_q, t_r, distance, T = matches[int(index)]
                records.append(PairRecord(
                    helipr_scan_path(sequence, sensor, t_q),
                    helipr_scan_path(sequence, reference_sensor, t_r), T,
                    HELIPR_SENSORS[sensor], sequence,
                    {"source_sensor": HELIPR_SENSORS[sensor],
                     "target_sensor": HELIPR_SENSORS[reference_sensor],
                     "source_stamp_ns": t_q, "target_stamp_ns": t_r,
                     "distance_m": float(f"{distance:.6g}"),
                     "time_gap_ms": float(f"{abs(t_q - t_r) / 1e6:.6g}"),
                     "reference": "official"},
                    where=f"HeLiPR {sequence} {sensor} query {t_q}"))
    records.meta = {
        "dataset": "helipr", "root": "the HeLiPR root (holds <Sequence>/LiDAR/<Sensor>)",
        "sequences": list(sequences), "query_sensors": [_sensor_name(s) for s in query_sensors],
        "reference_sensor": reference_sensor, "pairs_per_sequence": int(pairs_per_sequence),
        "max_distance_m": float(max_distance_m), "max_time_gap_ns": int(max_time_gap_ns),
        "matches": counts,
        "rule": "query scan -> reference scan nearest in GNSS/INS time (not itself), kept when "
                "the positions are < max_distance_m apart; pairs_per_sequence evenly spaced",
        "convention": "T_target_source = inv(T_global_ref(t_ref)) T_global_query(t_query)",
    }
    return records
