"""Registration pair lists: the JSON format, and builders from the datasets' own poses.

A pair list names two scans and the ground-truth rigid transform between them. Convention (the
project's, see cvsd_model.geometry): ``T_target_source`` is a 4x4 float64 matrix that maps
points of the SOURCE scan, in the source sensor's frame, into the TARGET sensor's frame,
``p_target = R p_source + t`` (metres). Scan paths are POSIX paths relative to a dataset root
that the reader is given (the list does not hold the root, so it travels between machines).

JSON format (``write_pair_list`` / ``read_pair_list``)::

    {"meta": {"format": "cvsd-pair-list/1", "count": 2, ...},
     "pairs": [{"source": "sequences/08/velodyne/000000.bin",
                "target": "sequences/08/velodyne/000014.bin",
                "T_target_source": [[r00, r01, r02, tx], [..], [..], [0, 0, 0, 1]],
                "sensor": "kitti/velodyne", "sequence": "08",
                ...optional keys...}, ...]}

or a bare list of such records. Required keys per record: ``source``, ``target``,
``T_target_source``, ``sensor``, ``sequence``. Optional keys are kept as they are (JSON values);
the ones this module gives a meaning to: ``source_sensor`` / ``target_sensor`` (when the two
scans come from different sensors; ``sensor`` names the pair's sensor or sensor combination),
``reference`` (what the ground truth is: ``official`` poses, ``icp_refined``, ``simulated``...).
Files are written with sorted keys, one record per line in the order given, T at 12
significant digits (records hold T rounded the same way, so what is written is what they
hold), and a list built twice from the same inputs is byte-identical.

Builders:

- ``kitti_pairs``: KITTI odometry pairs by the FCGF rule (see ``fcgf_pair_indices``), from the
  official cam0 poses alone; sequences 08-10 give the standard 555 test pairs. Ground truth
  ``T_velo_target<-velo_source = Tr^-1 P_target^-1 P_source Tr`` with Tr the sequence's
  Velodyne -> cam0 calibration (a 4x4 padding of calib.txt's ``Tr:`` row).
- ``nuscenes_pairs``: nuScenes LIDAR_TOP key-frame pairs within a scene whose ego positions are
  1-5 m apart, from the v1.0 tables (the table reading of cvsd_model.datasets.nuscenes).
- ``refine_with_icp`` / ``refine_pair_list``: the optional ICP-refined ground truth (Open3D
  point-to-point ICP started at the listed transform), cached in a JSON beside the list.
"""
from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path, PurePath, PurePosixPath
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "PAIR_LIST_FORMAT",
    "PairListError",
    "PairRecord",
    "PairList",
    "read_pair_list",
    "write_pair_list",
    "read_kitti_poses",
    "kitti_relative_pose",
    "fcgf_pair_indices",
    "kitti_pairs",
    "KITTI_TEST_SEQUENCES",
    "NUSCENES_TEST_SPLIT",
    "KITTI_ODOMETRY_TR",
    "FCGF_EXCLUDED_PAIRS",
    "nuscenes_pairs",
    "refine_with_icp",
    "refine_pair_list",
    "icp_cache_path",
]

PAIR_LIST_FORMAT = "cvsd-pair-list/1"
ICP_CACHE_FORMAT = "cvsd-icp-cache/1"
_REQUIRED = ("source", "target", "T_target_source", "sensor", "sequence")
_SIGNIFICANT_DIGITS = 12


class PairListError(ValueError):
    """A pair list (file or records) does not follow the format; the message says where."""


# --------------------------------------------------------------------------------------------
# records and the JSON format
# --------------------------------------------------------------------------------------------
def _check_rigid(T: Any, where: str, tol: float) -> np.ndarray:
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PairListError(f"{where}: T_target_source is not a 4x4 array of numbers "
                            f"({exc})") from None
    if M.shape != (4, 4):
        raise PairListError(f"{where}: T_target_source must be 4x4 (nested lists of 4 rows of "
                            f"4 numbers), got shape {M.shape}")
    if not np.isfinite(M).all():
        raise PairListError(f"{where}: T_target_source has non-finite entries")
    if np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise PairListError(f"{where}: T_target_source last row {M[3].tolist()} is not 0 0 0 1")
    R = M[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tol:
        raise PairListError(f"{where}: T_target_source rotation is not orthonormal "
                            f"(max |R R^T - I| = {err:.2e} > {tol:g})")
    if np.linalg.det(R) <= 0:
        raise PairListError(f"{where}: T_target_source rotation has det <= 0 (a reflection)")
    return M


def _check_relative(path: Any, key: str, where: str, allow_absolute: bool) -> str:
    if not isinstance(path, str) or not path.strip():
        raise PairListError(f"{where}: {key} must be a non-empty string path, got {path!r}")
    if "\\" in path:
        raise PairListError(f"{where}: {key} {path!r} uses backslashes; write POSIX paths")
    posix = PurePosixPath(path)
    if posix.is_absolute():
        if not allow_absolute:
            raise PairListError(f"{where}: {key} {path!r} is absolute; paths are relative to "
                                "the dataset root given to the reader")
        return path
    if ".." in posix.parts:
        raise PairListError(f"{where}: {key} {path!r} climbs out of the root ('..')")
    return path


def _json_value(value: Any, where: str) -> Any:
    """`value` as plain JSON types (numpy scalars and arrays converted), or PairListError."""
    def convert(obj: Any) -> Any:
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, Path):
            return obj.as_posix()
        raise TypeError(f"{type(obj).__name__} is not JSON serializable")

    try:
        return json.loads(json.dumps(value, default=convert, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise PairListError(f"{where}: value is not plain JSON ({exc})") from None


@dataclass(frozen=True)
class PairRecord:
    """One registration pair: scan paths relative to a dataset root, the ground truth, labels.

    Attributes:
        source, target: POSIX paths of the two scans relative to the dataset root (a Path is
            stored as its POSIX string).
        T_target_source: (4, 4) float64, maps source-frame points into the target frame
            (``p_target = R p_source + t``, metres).
        sensor: the pair's sensor label (e.g. ``kitti/velodyne``, ``nuscenes/LIDAR_TOP``).
        sequence: the sequence / scene / log the pair belongs to (``08``, ``scene-0103``).
        extra: optional JSON keys (``source_sensor``, ``target_sensor``, ``reference``, ...).

    Construction validates everything (rigid, finite, relative paths) and raises
    PairListError; ``rigid_tol`` bounds max |R R^T - I|. T is kept rounded to 12 significant
    digits, exactly what the JSON holds, so a written and re-read record compares equal.
    """

    source: str
    target: str
    T_target_source: np.ndarray
    sensor: str
    sequence: str
    extra: dict = field(default_factory=dict)
    where: str = field(default="pair record", compare=False, repr=False)
    rigid_tol: float = field(default=1e-4, compare=False, repr=False)
    allow_absolute: bool = field(default=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        where = self.where
        for key in ("source", "target"):
            value = getattr(self, key)
            if isinstance(value, PurePath):
                object.__setattr__(self, key, value.as_posix())
            _check_relative(getattr(self, key), key, where, self.allow_absolute)
        T = np.array(_rounded(_check_rigid(self.T_target_source, where, self.rigid_tol)))
        T.setflags(write=False)
        object.__setattr__(self, "T_target_source", T)
        for key in ("sensor", "sequence"):
            if not isinstance(getattr(self, key), str):
                raise PairListError(f"{where}: {key} must be a string, got "
                                    f"{getattr(self, key)!r}")
        if not self.sensor:
            raise PairListError(f"{where}: sensor must be a non-empty string")
        if not isinstance(self.extra, Mapping):
            raise PairListError(f"{where}: extra must be a mapping of optional keys")
        clash = sorted(set(self.extra) & set(_REQUIRED))
        if clash:
            raise PairListError(f"{where}: extra repeats required key(s) {', '.join(clash)}")
        extra = {str(k): _json_value(v, f"{where} key {k!r}") for k, v in self.extra.items()}
        for key in ("source_sensor", "target_sensor", "reference"):
            if key in extra and (not isinstance(extra[key], str) or not extra[key]):
                raise PairListError(f"{where}: {key} must be a non-empty string, got "
                                    f"{extra[key]!r}")
        object.__setattr__(self, "extra", extra)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PairRecord):
            return NotImplemented
        return (self.source, self.target, self.sensor, self.sequence, self.extra) == \
            (other.source, other.target, other.sensor, other.sequence, other.extra) and \
            np.array_equal(self.T_target_source, other.T_target_source)

    __hash__ = None  # mutable-by-content numpy field: records are not hashable

    @property
    def source_sensor(self) -> str:
        """The source scan's sensor (``extra['source_sensor']``, else ``sensor``)."""
        return self.extra.get("source_sensor", self.sensor)

    @property
    def target_sensor(self) -> str:
        """The target scan's sensor (``extra['target_sensor']``, else ``sensor``)."""
        return self.extra.get("target_sensor", self.sensor)

    @property
    def key(self) -> str:
        """``source|target``: identifies the pair in caches and per-pair results."""
        return f"{self.source}|{self.target}"

    def with_transform(self, T_target_source: np.ndarray, **extra: Any) -> "PairRecord":
        """A copy with another ground truth and extra keys updated (None removes a key)."""
        merged = dict(self.extra)
        for key, value in extra.items():
            if value is None:
                merged.pop(key, None)
            else:
                merged[key] = value
        return PairRecord(self.source, self.target, np.asarray(T_target_source), self.sensor,
                          self.sequence, merged, self.where, self.rigid_tol, self.allow_absolute)

    def to_json(self) -> dict[str, Any]:
        """The record as a JSON object (T rounded to 12 significant digits, -0.0 -> 0.0)."""
        out = dict(self.extra)
        out.update(source=self.source, target=self.target, sensor=self.sensor,
                   sequence=self.sequence, T_target_source=_rounded(self.T_target_source))
        return out

    @classmethod
    def from_json(cls, entry: Any, where: str = "pair record", *, rigid_tol: float = 1e-4,
                  allow_absolute: bool = False) -> "PairRecord":
        """Validate a JSON object and build the record (PairListError naming `where`)."""
        if not isinstance(entry, Mapping):
            raise PairListError(f"{where}: expected a JSON object, got {type(entry).__name__}")
        missing = [key for key in _REQUIRED if key not in entry]
        if missing:
            raise PairListError(f"{where}: missing key(s) {', '.join(missing)} (required: "
                                f"{', '.join(_REQUIRED)})")
        T = entry["T_target_source"]
        if not (isinstance(T, list) and len(T) == 4
                and all(isinstance(row, list) and len(row) == 4 for row in T)):
            raise PairListError(f"{where}: T_target_source must be a nested list of 4 rows of "
                                "4 numbers")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                   for row in T for v in row):
            raise PairListError(f"{where}: T_target_source holds a non-number")
        extra = {k: v for k, v in entry.items() if k not in _REQUIRED}
        return cls(entry["source"], entry["target"], np.array(T, dtype=np.float64),
                   entry["sensor"], entry["sequence"], extra, where, rigid_tol, allow_absolute)


def _round(value: float) -> float:
    value = float(f"{float(value):.{_SIGNIFICANT_DIGITS}g}")
    return 0.0 if value == 0.0 else value


def _rounded(T: np.ndarray) -> list[list[float]]:
    return [[_round(v) for v in row] for row in np.asarray(T, dtype=np.float64)]


class PairList(list):
    """A list of PairRecord with the list's ``meta`` dict (what built it, which root)."""

    def __init__(self, records: Iterable[PairRecord] = (), meta: Mapping | None = None):
        super().__init__(records)
        self.meta: dict[str, Any] = dict(meta or {})

    def sequences(self) -> list[str]:
        """The distinct sequences, in first-seen order."""
        return list(dict.fromkeys(record.sequence for record in self))


def write_pair_list(path: str | Path, records: Sequence[PairRecord],
                    meta: Mapping[str, Any] | None = None) -> Path:
    """Write `records` (in their order) and `meta` as a pair-list JSON; returns the path.

    `meta` defaults to ``records.meta`` for a PairList; ``format`` and ``count`` are set here.
    Output is deterministic: sorted keys, meta indented, one pair per line, 12 significant
    digits for T; written through a temporary file and renamed (no half-written list).
    """
    path = Path(path)
    if meta is None:
        meta = getattr(records, "meta", {})
    meta = _json_value(dict(meta), f"{path}: meta")
    for k, record in enumerate(records):
        if not isinstance(record, PairRecord):
            raise PairListError(f"{path}: record {k} is a {type(record).__name__}, "
                                "not a PairRecord")
    meta.update(format=PAIR_LIST_FORMAT, count=len(records))
    meta_text = json.dumps(meta, sort_keys=True, indent=1, allow_nan=False)
    lines = [json.dumps(record.to_json(), sort_keys=True, allow_nan=False) for record in records]
    body = ",\n".join(f"  {line}" for line in lines)
    text = ("{\n \"meta\": " + meta_text.replace("\n", "\n ") + ",\n \"pairs\": ["
            + (f"\n{body}\n ]" if lines else "]") + "\n}\n")
    _atomic_write(path, text)
    return path


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; a list is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_pair_list(path: str | Path, *, root: str | Path | None = None,
                   check_files: bool = False, rigid_tol: float = 1e-4,
                   allow_absolute: bool = False) -> PairList:
    """Read and validate a pair-list JSON (a list of records, or {"pairs": [...], "meta": {}}).

    Args:
        path: the JSON file.
        root: the dataset root the scan paths are relative to (only used by `check_files`).
        check_files: require every source / target to exist under `root`.
        rigid_tol: max |R R^T - I| accepted for T_target_source.
        allow_absolute: accept absolute scan paths (user lists); off for the standard lists.

    Raises PairListError naming the file and the record index for any violation: invalid
    JSON, unknown top-level keys, a missing key, a non-4x4 / non-finite / non-rigid T, an
    absolute or ``..`` path, a ``meta.count`` that disagrees, a missing file.
    """
    path = Path(path)
    if not path.is_file():
        raise PairListError(f"{path}: no such pair-list file")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PairListError(f"{path}: invalid JSON ({exc})") from None
    meta: dict[str, Any] = {}
    if isinstance(document, dict):
        unknown = sorted(set(document) - {"pairs", "meta"})
        if unknown or "pairs" not in document:
            raise PairListError(f"{path}: a pair-list object has keys 'pairs' (required) and "
                                f"'meta'; got {sorted(document)}")
        meta = document.get("meta") or {}
        if not isinstance(meta, dict):
            raise PairListError(f"{path}: 'meta' must be a JSON object")
        entries = document["pairs"]
    else:
        entries = document
    if not isinstance(entries, list):
        raise PairListError(f"{path}: expected a JSON list of pair records")
    if "format" in meta and meta["format"] != PAIR_LIST_FORMAT:
        raise PairListError(f"{path}: meta.format {meta['format']!r} is not "
                            f"{PAIR_LIST_FORMAT!r}")
    if "count" in meta and meta["count"] != len(entries):
        raise PairListError(f"{path}: meta.count is {meta['count']} but the list holds "
                            f"{len(entries)} pairs")
    records = PairList(meta=meta)
    for k, entry in enumerate(entries):
        records.append(PairRecord.from_json(entry, f"{path} pair {k}", rigid_tol=rigid_tol,
                                            allow_absolute=allow_absolute))
    if check_files:
        if root is None:
            raise PairListError(f"{path}: check_files needs the dataset root")
        for k, record in enumerate(records):
            for key in ("source", "target"):
                file = Path(root) / getattr(record, key)
                if not file.is_file():
                    raise PairListError(f"{path} pair {k}: {key} {file} does not exist")
    return records


# --------------------------------------------------------------------------------------------
# KITTI odometry
# --------------------------------------------------------------------------------------------
#: The Velodyne -> rectified cam0 calibration ``Tr`` (3x4, row-major) of the KITTI odometry
#: sequences 00-10, as in each sequence's calib.txt: three recording days share three values
#: (00-02: 2011_10_03, 03: 2011_09_26, 04-10: 2011_09_30). Used when no calib.txt is given,
#: so that pair lists can be built from the poses alone; 00 is checked against the dataset's
#: own calib.txt in the tests.
_TR_2011_10_03 = (4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03,
                  -1.198459927713e-02, -7.210626507497e-03, 8.081198471645e-03,
                  -9.999413164504e-01, -5.403984729748e-02, 9.999738645903e-01,
                  4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01)
_TR_2011_09_26 = (2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02,
                  -2.796816941295e-03, 1.044940741659e-02, 1.056535364138e-02,
                  -9.998895741176e-01, -7.510879138296e-02, 9.999453885620e-01,
                  1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01)
_TR_2011_09_30 = (-1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03,
                  -4.784029760483e-03, -6.481465826011e-03, 8.051860151134e-03,
                  -9.999466081774e-01, -7.337429464231e-02, 9.999773098287e-01,
                  -1.805528627661e-03, -6.496203536139e-03, -3.339968064433e-01)
KITTI_ODOMETRY_TR: dict[str, tuple[float, ...]] = {
    **{f"{s:02d}": _TR_2011_10_03 for s in (0, 1, 2)},
    "03": _TR_2011_09_26,
    **{f"{s:02d}": _TR_2011_09_30 for s in range(4, 11)},
}

#: The paper's evaluation data (Appendix A, "Evaluation protocols"): KITTI odometry 08-10 (the
#: 555 FCGF-rule pairs) and nuScenes val. No training stage may hold any of it.
KITTI_TEST_SEQUENCES: tuple[str, ...] = ("08", "09", "10")
NUSCENES_TEST_SPLIT = "val"

#: (sequence, source frame, target frame) pairs the FCGF test protocol drops after the rule.
FCGF_EXCLUDED_PAIRS: tuple[tuple[str, int, int], ...] = (("08", 15, 58),)

KITTI_SCAN_PATH = "sequences/{sequence}/velodyne/{frame:06d}.bin"


def _sequence_name(sequence: Any) -> str:
    if isinstance(sequence, (int, np.integer)) and not isinstance(sequence, bool):
        return f"{int(sequence):02d}"
    if isinstance(sequence, str) and sequence.strip():
        text = sequence.strip()
        return f"{int(text):02d}" if text.isdigit() else text
    raise ValueError(f"a KITTI sequence is a number or a name like '08', got {sequence!r}")


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI odometry poses as (N, 4, 4) float64 T_world_cam0 (``p_world = P p_cam0``).

    Accepts the official layout (12 numbers per line: the row-major 3x4 pose of the left
    camera cam0 in the frame of the first cam0) and the layout with a leading time column
    (13 numbers: time in seconds, then the 12; as in ``../shared/data/kitti_odometry_poses``).
    Blank lines and ``#`` comments are skipped; any other line length is an error.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such KITTI poses file")
    rows = []
    width = None
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: non-numeric pose entry ({exc})") from None
        if len(values) not in (12, 13):
            raise ValueError(f"{path}:{number}: {len(values)} numbers; a KITTI pose line has "
                             "12 (3x4 row-major) or 13 (time + 12)")
        if width is not None and len(values) != width:
            raise ValueError(f"{path}:{number}: {len(values)} numbers after lines of {width}")
        width = len(values)
        rows.append(values[-12:])
    if not rows:
        raise ValueError(f"{path}: no pose")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    if not np.isfinite(poses).all():
        raise ValueError(f"{path}: non-finite pose entries")
    return poses


def _as_calibration(value: Any, where: str) -> np.ndarray:
    """A Tr given as calib.txt path, 12 numbers, 3x4 or 4x4 -> 4x4 float64 Velodyne -> cam0."""
    if isinstance(value, (str, Path)):
        from cvsd_model.datasets.kitti import read_calib_file

        path = Path(value)
        rows = read_calib_file(path)
        if "Tr" not in rows:
            raise ValueError(f"{path}: no 'Tr' row (has {', '.join(rows) or 'none'})")
        value, where = rows["Tr"], str(path)
    M = np.asarray(value, dtype=np.float64)
    if M.size == 12:
        M = np.vstack([M.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
    elif M.shape != (4, 4):
        raise ValueError(f"{where}: Tr must be 12 numbers, 3x4 or 4x4, got shape {M.shape}")
    return _check_rigid(M, f"{where} (Tr)", 1e-5).copy()


def _calibrations(calib: Any, sequences: list[str]) -> dict[str, tuple[np.ndarray, str]]:
    """Tr (4x4) and where it came from, per sequence; see kitti_pairs for what `calib` takes."""
    out: dict[str, tuple[np.ndarray, str]] = {}
    if calib is None:
        for seq in sequences:
            if seq not in KITTI_ODOMETRY_TR:
                raise ValueError(f"no built-in Tr for sequence {seq!r} (only 00-10): pass "
                                 "calib (a calib.txt per sequence or the dataset root)")
            out[seq] = (_as_calibration(KITTI_ODOMETRY_TR[seq], f"built-in Tr {seq}"),
                        "builtin")
        return out
    if isinstance(calib, Mapping):
        named = {_sequence_name(k): v for k, v in calib.items()}
        missing = [seq for seq in sequences if seq not in named]
        if missing:
            raise ValueError(f"calib has no entry for sequence(s) {', '.join(missing)}")
        for seq in sequences:
            source = named[seq]
            label = Path(source).as_posix() if isinstance(source, (str, Path)) else "given"
            out[seq] = (_as_calibration(source, f"calib[{seq}]"), label)
        return out
    if isinstance(calib, (str, Path)):
        base = Path(calib)
        if base.is_file():
            if len(sequences) != 1:
                raise ValueError(f"{base}: one calib.txt for {len(sequences)} sequences; Tr "
                                 "differs between sequences: pass {sequence: calib.txt} or "
                                 "the dataset root (sequences/NN/calib.txt)")
            return {sequences[0]: (_as_calibration(base, str(base)), base.as_posix())}
        for seq in sequences:
            candidates = [base / "sequences" / seq / "calib.txt", base / seq / "calib.txt"]
            found = next((p for p in candidates if p.is_file()), None)
            if found is None:
                raise FileNotFoundError(f"{base}: no calib.txt for sequence {seq} (looked for "
                                        f"{', '.join(str(p) for p in candidates)})")
            out[seq] = (_as_calibration(found, str(found)), found.as_posix())
        return out
    # one Tr (array) for a single sequence
    if len(sequences) != 1:
        raise ValueError("one Tr array for several sequences: pass {sequence: Tr}")
    return {sequences[0]: (_as_calibration(calib, "calib"), "given")}


def kitti_relative_pose(P_target: np.ndarray, P_source: np.ndarray,
                        Tr: np.ndarray) -> np.ndarray:
    """T_velo_target<-velo_source = Tr^-1 P_target^-1 P_source Tr (4x4 float64).

    P_* are 4x4 T_world_cam0 poses (read_kitti_poses), Tr the 4x4 Velodyne -> cam0 transform
    (``p_cam0 = Tr p_velo``): a source Velodyne point goes to its cam0, to the world, to the
    target cam0 and to the target Velodyne frame.
    """
    P_target, P_source, Tr = (np.asarray(m, dtype=np.float64) for m in (P_target, P_source, Tr))
    return np.linalg.inv(Tr) @ np.linalg.inv(P_target) @ P_source @ Tr


def fcgf_pair_indices(positions: np.ndarray, frames: Sequence[int] | None = None, *,
                      min_distance_m: float = 10.0, window: int = 100) -> list[tuple[int, int]]:
    """The FCGF KITTI pair rule (KITTINMPairDataset, lib/data_loaders.py of chrischoy/FCGF;
    after 3DFeatNet's process_kitti_data.m): (source, target) frame pairs of one sequence.

    ``positions`` (N, 3) are the cam0 positions (translation of each pose, metres), frame i at
    row i; ``frames`` the frame ids that have a scan (default: all). Starting at the first
    frame ``c``:

    - look at the frames ``c .. c + window - 1`` (100, c included) and find the first ``j``
      with ``|p_j - p_c| > min_distance_m`` (strictly more than 10 m);
    - none: ``c += 1`` and no pair;
    - else the pair is ``(c, j - 1)``: the LAST frame before the first one more than 10 m
      away (so the pair is at most 10 m apart; FCGF's "- 1"), kept when ``j - 1`` has a scan;
      then ``c = j``, the frame right after the pair's target;
    - repeat while ``c`` is a frame with a scan.

    FCGF's loop also ends when ``c`` lands on a frame without a scan; so does this one. A
    first frame already more than 10 m away (j = c + 1) gives FCGF's degenerate (c, c).
    On a straight line at 1 m per frame this gives (0, 10), (11, 21), (22, 32), ...
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    have = set(range(len(positions))) if frames is None else {int(f) for f in frames}
    if not have:
        return []
    bad = sorted(f for f in have if not 0 <= f < len(positions))
    if bad:
        raise ValueError(f"frames {bad[:5]} have no pose ({len(positions)} poses)")
    pairs = []
    current = min(have)
    while current in have:
        distance = np.linalg.norm(positions[current:current + window] - positions[current],
                                  axis=1)
        beyond = np.flatnonzero(distance > min_distance_m)
        if len(beyond) == 0:
            current += 1
            continue
        target = current + int(beyond[0]) - 1
        if target in have:
            pairs.append((current, target))
            current = target + 1
        # FCGF leaves `current` unchanged when the target has no scan, and loops forever on
        # it; step on instead (identical wherever FCGF terminates).
        else:
            current += 1
    return pairs


def _poses_files(poses: Any, sequences: Sequence[Any] | None) -> dict[str, Path]:
    """{sequence: poses file} from a folder, a file, a list of files or a mapping."""
    if isinstance(poses, Mapping):
        files = {_sequence_name(k): Path(v) for k, v in poses.items()}
    elif isinstance(poses, (str, Path)):
        base = Path(poses)
        if base.is_file():
            files = {_sequence_name(base.stem): base}
        elif base.is_dir():
            folder = base / "poses" if (base / "poses").is_dir() else base
            files = {_sequence_name(p.stem): p for p in sorted(folder.glob("*.txt"))
                     if re.fullmatch(r"\d+", p.stem)}
            if not files:
                raise FileNotFoundError(f"{base}: no NN.txt poses file (or poses/NN.txt)")
        else:
            raise FileNotFoundError(f"{base}: no such poses file or folder")
    else:
        files = {_sequence_name(Path(p).stem): Path(p) for p in poses}
    if sequences is not None:
        wanted = [_sequence_name(s) for s in sequences]
        missing = [s for s in wanted if s not in files]
        if missing:
            raise FileNotFoundError(f"no poses file for sequence(s) {', '.join(missing)} "
                                    f"(have {', '.join(sorted(files)) or 'none'})")
        files = {s: files[s] for s in wanted}
    return dict(sorted(files.items()))


def kitti_pairs(poses: Any, sequences: Sequence[Any] | None = None, calib: Any = None, *,
                scans_root: str | Path | None = None, min_distance_m: float = 10.0,
                window: int = 100,
                exclude: Iterable[tuple[Any, int, int]] = FCGF_EXCLUDED_PAIRS) -> PairList:
    """KITTI odometry registration pairs by the FCGF rule, from the official poses alone.

    Args:
        poses: a folder of ``NN.txt`` (or holding ``poses/NN.txt``), one poses file, a list of
            files, or {sequence: file}; 12- or 13-column lines (see read_kitti_poses).
        sequences: which sequences (``8`` or ``"08"``); None: every poses file found.
        calib: the Velodyne -> cam0 ``Tr`` per sequence: None (the built-in values of the
            official calib.txt files, sequences 00-10), the dataset root holding
            ``sequences/NN/calib.txt``, one calib.txt (a single sequence), or
            {sequence: calib.txt path | 12 numbers | 3x4 | 4x4}.
        scans_root: when given, pairs use only frames whose ``velodyne/NNNNNN.bin`` exists
            under it (FCGF lists the scans on disk); None: every posed frame counts.
        min_distance_m, window: the rule's 10 m and 100 frames (fcgf_pair_indices).
        exclude: (sequence, source, target) pairs dropped after the rule; FCGF's one
            ``(8, 15, 58)`` by default.

    Returns a PairList (records in sequence then frame order): source = the earlier frame c,
    target = the later frame, paths ``sequences/NN/velodyne/NNNNNN.bin`` relative to the
    odometry ``dataset`` folder, ``T_target_source = Tr^-1 P_target^-1 P_source Tr`` (the
    official ground truth in the Velodyne frame), sensor ``kitti/velodyne``; extra keys
    ``source_frame``, ``target_frame``, ``distance_m`` (between cam0 positions) and
    ``reference: official``. Sequences 08-10 give the standard 555 pairs.
    """
    from cvsd_model.datasets.kitti import KITTI_SENSOR

    files = _poses_files(poses, sequences)
    if not files:
        raise ValueError("no sequence to build pairs for")
    calibrations = _calibrations(calib, list(files))
    excluded = {(_sequence_name(s), int(a), int(b)) for s, a, b in exclude}
    records = PairList()
    dropped = []
    for seq, file in files.items():
        P = read_kitti_poses(file)
        frames = None
        if scans_root is not None:
            velodyne = Path(scans_root) / "sequences" / seq / "velodyne"
            frames = sorted(int(p.stem) for p in velodyne.glob("*.bin") if p.stem.isdigit())
            if not frames:
                raise FileNotFoundError(f"{velodyne}: no NNNNNN.bin scan")
        Tr = calibrations[seq][0]
        for source, target in fcgf_pair_indices(P[:, :3, 3], frames,
                                                min_distance_m=min_distance_m, window=window):
            if (seq, source, target) in excluded:
                dropped.append([seq, source, target])
                continue
            T = kitti_relative_pose(P[target], P[source], Tr)
            distance = float(np.linalg.norm(P[target, :3, 3] - P[source, :3, 3]))
            records.append(PairRecord(
                KITTI_SCAN_PATH.format(sequence=seq, frame=source),
                KITTI_SCAN_PATH.format(sequence=seq, frame=target), T, KITTI_SENSOR, seq,
                {"source_frame": source, "target_frame": target,
                 "distance_m": _round(distance), "reference": "official"},
                where=f"KITTI {seq} pair ({source}, {target})"))
    records.meta = {
        "dataset": "kitti_odometry",
        "root": "the KITTI odometry 'dataset' folder (holds sequences/NN/velodyne)",
        "rule": "fcgf: from frame c, first frame j in c..c+window-1 more than min_distance_m "
                "from c (cam0 positions); pair (c, j - 1); next c = j",
        "min_distance_m": float(min_distance_m), "window": int(window),
        "sequences": list(files), "excluded": sorted(dropped),
        "calib": {seq: label for seq, (_, label) in calibrations.items()},
        "convention": "T_target_source = Tr^-1 P_target^-1 P_source Tr, Velodyne frames",
        "poses": {seq: file.name for seq, file in files.items()},
    }
    return records


# --------------------------------------------------------------------------------------------
# nuScenes
# --------------------------------------------------------------------------------------------
def nuscenes_pairs(dataroot: str | Path, version: str = "v1.0-trainval",
                   split: str | Sequence[str] | None = None,
                   split_file: str | Path | None = None, *, min_gap_m: float = 1.0,
                   max_gap_m: float = 5.0, max_pairs: int | None = None, seed: int = 0,
                   check_files: bool = False) -> PairList:
    """nuScenes LIDAR_TOP key-frame pairs 1-5 m apart within a scene, from the v1.0 tables.

    Args:
        dataroot: folder holding ``<version>/{sample, sample_data, calibrated_sensor,
            ego_pose, sensor, scene}.json`` (and the ``samples/`` blobs).
        version: the table folder (``v1.0-trainval``, ``v1.0-mini``, ...).
        split, split_file: the scenes, as NuScenesFrames takes them: None (all scenes of the
            version), a split name (``train``, ``val``; looked up in `split_file` JSON
            {name: [scene names]} or the official splits shipped with the package) or a list
            of scene names.
        min_gap_m, max_gap_m: inclusive bounds on the distance between the two frames' ego
            positions (ego_pose translation at each sweep's own timestamp, metres, 3-D).
        max_pairs, seed: keep at most `max_pairs` pairs, drawn uniformly without replacement
            by ``numpy.random.default_rng(seed)`` over the full candidate list, kept in the
            list's order (None: all).
        check_files: consider only key frames whose LiDAR file exists under `dataroot`.

    Within a scene, every pair of LIDAR_TOP key frames (i earlier, j later by timestamp) with
    a gap in range is a candidate: source = the earlier sweep, target = the later one.
    Ground truth through each sweep's own ego pose:
    ``T_target_source = inv(T_global_ego(t_j) T_ego_lidar_j) T_global_ego(t_i) T_ego_lidar_i``
    (points stay in the LIDAR_TOP frame). Records are ordered by scene name, then i, then j;
    sensor ``nuscenes/LIDAR_TOP``, sequence = scene name, extra keys ``source_token``,
    ``target_token`` (sample_data tokens), ``gap_m``, ``reference: official``.
    """
    from cvsd_model.datasets import require_dir
    from cvsd_model.datasets.nuscenes import (LIDAR_CHANNEL, NUSCENES_SENSOR, _read_table,
                                              _select_scenes, invert_rigid, pose_matrix)

    if not 0.0 <= min_gap_m <= max_gap_m:
        raise ValueError(f"need 0 <= min_gap_m <= max_gap_m, got {min_gap_m}, {max_gap_m}")
    if max_pairs is not None and max_pairs < 0:
        raise ValueError(f"max_pairs must be >= 0 or None, got {max_pairs}")
    dataroot = require_dir(Path(dataroot), "nuScenes dataroot")
    tables_dir = require_dir(dataroot / version, f"nuScenes table folder ({version})")
    table = {name: _read_table(tables_dir, name)
             for name in ("sensor", "calibrated_sensor", "scene", "sample")}
    lidar_sensors = {row["token"] for row in table["sensor"] if row["channel"] == LIDAR_CHANNEL}
    if not lidar_sensors:
        raise ValueError(f"{tables_dir}/sensor.json has no {LIDAR_CHANNEL} sensor")
    calibrated = {row["token"]: row for row in table["calibrated_sensor"]
                  if row["sensor_token"] in lidar_sensors}
    scenes = {row["name"]: row for row in table["scene"]}
    chosen = _select_scenes(set(scenes), split, split_file, tables_dir)
    scene_name = {scenes[name]["token"]: name for name in chosen}
    sample_scene = {row["token"]: scene_name[row["scene_token"]] for row in table["sample"]
                    if row["scene_token"] in scene_name}
    del table

    sweeps: dict[str, list[dict[str, Any]]] = {}
    for row in _read_table(tables_dir, "sample_data"):
        if (row.get("is_key_frame") and row["calibrated_sensor_token"] in calibrated
                and row["sample_token"] in sample_scene):
            if check_files and not (dataroot / row["filename"]).is_file():
                continue
            sweeps.setdefault(sample_scene[row["sample_token"]], []).append(row)
    needed = {row["ego_pose_token"] for rows in sweeps.values() for row in rows}
    ego = {row["token"]: row for row in _read_table(tables_dir, "ego_pose")
           if row["token"] in needed}
    missing = sorted(needed - set(ego))
    if missing:
        raise ValueError(f"{tables_dir}/ego_pose.json lacks {len(missing)} ego pose(s) of "
                         f"LIDAR_TOP key frames, e.g. {missing[0]}")

    candidates = []
    for name in sorted(sweeps):
        rows = sorted(sweeps[name], key=lambda row: (row["timestamp"], row["token"]))
        T_global_lidar = [pose_matrix(ego[row["ego_pose_token"]])
                          @ pose_matrix(calibrated[row["calibrated_sensor_token"]])
                          for row in rows]
        position = np.array([pose_matrix(ego[row["ego_pose_token"]])[:3, 3] for row in rows])
        for i in range(len(rows)):
            gaps = np.linalg.norm(position[i + 1:] - position[i], axis=1)
            for offset in np.flatnonzero((gaps >= min_gap_m) & (gaps <= max_gap_m)):
                j = i + 1 + int(offset)
                candidates.append((name, rows[i], rows[j], float(gaps[offset]),
                                   invert_rigid(T_global_lidar[j]) @ T_global_lidar[i]))
    total = len(candidates)
    if max_pairs is not None and total > max_pairs:
        keep = np.sort(np.random.default_rng(seed).choice(total, size=max_pairs, replace=False))
        candidates = [candidates[k] for k in keep]
    records = PairList()
    for name, src, tgt, gap, T in candidates:
        records.append(PairRecord(
            src["filename"], tgt["filename"], T, NUSCENES_SENSOR, name,
            {"source_token": src["token"], "target_token": tgt["token"], "gap_m": _round(gap),
             "reference": "official"},
            where=f"nuScenes {name} pair ({src['token']}, {tgt['token']})"))
    records.meta = {
        "dataset": "nuscenes", "version": version,
        "root": "the nuScenes dataroot (holds samples/LIDAR_TOP)",
        "split": split if isinstance(split, str) or split is None else sorted(chosen),
        "scenes": len(chosen), "min_gap_m": float(min_gap_m), "max_gap_m": float(max_gap_m),
        "candidates": total, "max_pairs": max_pairs, "seed": int(seed),
        "convention": "T_target_source = inv(T_global_lidar(target)) T_global_lidar(source), "
                      "each through the ego pose at its own timestamp",
    }
    return records


# --------------------------------------------------------------------------------------------
# ICP-refined ground truth
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IcpResult:
    """A refined T_target_source and Open3D's fitness (inlier share) and inlier RMSE (m)."""

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse: float


def refine_with_icp(record: PairRecord | np.ndarray, points_src: np.ndarray,
                    points_tgt: np.ndarray, *, voxel_size: float = 0.05,
                    max_correspondence_m: float = 0.2, max_iterations: int = 200
                    ) -> IcpResult:
    """Point-to-point ICP (Open3D) started at the record's T_target_source.

    Both clouds ((N, 3+) in their own sensor frames, metres) are voxel-downsampled at
    `voxel_size` (0.05 m, as FCGF before its ICP); ICP pairs each source point with the
    nearest target point within `max_correspondence_m` (0.2 m) for up to `max_iterations`
    (200). The result is the whole refined transform T_target_source (not an increment).
    """
    import open3d as o3d  # deferred: seconds to import

    T0 = record.T_target_source if isinstance(record, PairRecord) else \
        _check_rigid(record, "initial transform", 1e-4)

    def cloud(points: np.ndarray) -> Any:
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
            np.ascontiguousarray(xyz[np.isfinite(xyz).all(axis=1)])))
        return pcd.voxel_down_sample(voxel_size) if voxel_size > 0 else pcd

    registration = o3d.pipelines.registration
    result = registration.registration_icp(
        cloud(points_src), cloud(points_tgt), max_correspondence_m, np.asarray(T0, np.float64),
        registration.TransformationEstimationPointToPoint(),
        registration.ICPConvergenceCriteria(max_iteration=int(max_iterations)))
    T = np.array(result.transformation, dtype=np.float64)
    # Re-orthonormalise the rotation (Open3D accumulates float64 products over iterations).
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return IcpResult(T, float(result.fitness), float(result.inlier_rmse))


def icp_cache_path(pair_list_path: str | Path) -> Path:
    """The ICP cache beside a pair list: ``<stem>.icp.json`` in the same folder."""
    path = Path(pair_list_path)
    return path.with_name(f"{path.name[:-5] if path.name.endswith('.json') else path.name}"
                          ".icp.json")


def refine_pair_list(records: Sequence[PairRecord], root: str | Path, cache: str | Path, *,
                     voxel_size: float = 0.05, max_correspondence_m: float = 0.2,
                     max_iterations: int = 200, read_points=None) -> PairList:
    """ICP-refined copies of `records` (``reference: icp_refined``), cached in `cache`.

    Scans are read from `root` with cvsd_model.io.read_points (or `read_points`). The cache
    JSON maps each pair's key (``source|target``) to the starting transform, the ICP settings
    and the result; an entry is reused only when both match, so a changed ground truth or
    setting recomputes. The cache is rewritten (atomically) after every new result, so an
    interrupted refinement resumes. Each refined record keeps the starting ground truth in
    ``T_official`` and Open3D's ``icp_fitness`` / ``icp_rmse_m``.
    """
    if read_points is None:
        from cvsd_model.io import read_points
    cache = Path(cache)
    params = {"method": "open3d point-to-point", "voxel_size": float(voxel_size),
              "max_correspondence_m": float(max_correspondence_m),
              "max_iterations": int(max_iterations)}
    entries: dict[str, Any] = {}
    if cache.is_file():
        try:
            document = json.loads(cache.read_text())
        except json.JSONDecodeError as exc:
            raise PairListError(f"{cache}: invalid ICP cache JSON ({exc})") from None
        if not isinstance(document, dict) or document.get("format") != ICP_CACHE_FORMAT:
            raise PairListError(f"{cache}: not an ICP cache ({ICP_CACHE_FORMAT})")
        entries = dict(document.get("entries", {}))
    out = PairList(meta=dict(getattr(records, "meta", {})))
    for record in records:
        start = _rounded(record.T_target_source)
        entry = entries.get(record.key)
        if not (entry and entry.get("params") == params and entry.get("T_init") == start):
            result = refine_with_icp(record, read_points(Path(root) / record.source),
                                     read_points(Path(root) / record.target),
                                     voxel_size=voxel_size,
                                     max_correspondence_m=max_correspondence_m,
                                     max_iterations=max_iterations)
            entry = {"T_init": start, "params": params,
                     "T_refined": _rounded(result.T_target_source),
                     "fitness": _round(result.fitness), "inlier_rmse": _round(result.inlier_rmse)}
            entries[record.key] = entry
            _atomic_write(cache, json.dumps({"format": ICP_CACHE_FORMAT, "entries": entries},
                                            sort_keys=True, indent=1) + "\n")
        out.append(record.with_transform(
            np.array(entry["T_refined"]), reference="icp_refined", T_official=start,
            icp_fitness=entry["fitness"], icp_rmse_m=entry["inlier_rmse"]))
    out.meta["icp"] = params
    return out

