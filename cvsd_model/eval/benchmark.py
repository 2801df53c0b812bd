"""The evaluation harness: one method over one pair list, per-pair results appended to a JSONL
file so that an interrupted run resumes where it stopped.

    records = read_pair_list("kitti_test.json")
    method = make_method("fpfh")
    results = run_benchmark(records, method, "out/kitti_fpfh.jsonl",
                            loader=PairLoader("/data/kitti/dataset"))

Scans are read by ``PairLoader`` from the dataset root: HeLiPR scans (``helipr/*`` sensor
labels) with their record layouts (cvsd_model.datasets.helipr), everything else with
cvsd_model.io.read_points. Record keys that change what is loaded (cvsd_model.datasets.reloc):
``source_offset`` (4x4 applied to the source as read; the listed ground truth includes it) and
``target_submap`` (the target is the merge of the listed scans carried into the target frame,
thinned to one averaged point per ``submap_voxel_m`` cell). A ``cameras`` callable gives the
frames their cameras (for methods that need them, e.g. dinov2-projection).

Results file (JSON Lines): the first line describes the run
``{"type": "run", "method": ..., "label": ..., "fingerprint": ..., "settings": ...}``; every
other line is one pair's ``PairResult`` (``"type": "pair"``), appended and flushed as soon as it
is known. A resumed run checks that the file's fingerprint is the method's (a file never mixes
settings), drops a half-written last line, and skips the pairs already there.

Errors: RTE / RRE by cvsd_model.eval.metrics.registration_errors; a method that raises or gives
no pose scores infinite errors (a failure at every threshold). Negatives (``negative: true``,
no correct transform) get no errors and never count as successes; they only enter failure
detection.
"""
from __future__ import annotations

import json
import math
import os
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from cvsd_model.datasets.frames import CameraView, LidarCameraFrame
from cvsd_model.datasets.pairs import PairRecord
from cvsd_model.eval.methods import Method, MethodOutput
from cvsd_model.eval.metrics import registration_errors, success_flags
from cvsd_model.geometry import SUCCESS_THRESHOLDS

__all__ = [
    "RESULTS_FORMAT",
    "THRESHOLD_NAMES",
    "BenchmarkError",
    "PairResult",
    "PairLoader",
    "load_scan",
    "pair_keys",
    "read_results",
    "run_benchmark",
    "kitti_camera_lookup",
]

RESULTS_FORMAT = "cvsd-eval-results/1"
#: Column names of the three success thresholds (cvsd_model.geometry.SUCCESS_THRESHOLDS).
THRESHOLD_NAMES = tuple(f"{t:g}m/{r:g}deg" for t, r in SUCCESS_THRESHOLDS)


class BenchmarkError(RuntimeError):
    """A results file cannot be resumed (another method or settings, not a results file)."""


@dataclass
class PairResult:
    """One pair's outcome. Errors are None for negatives; inf for a failed positive."""

    key: str
    index: int
    source: str
    target: str
    sensor: str
    sequence: str
    method: str
    negative: bool
    T_gt: list | None
    transform: list | None
    rte_m: float | None
    rre_deg: float | None
    success: dict[str, bool]
    confidence: float | None
    valid: bool
    num_inliers: int | None
    num_correspondences: int | None
    time_s: float
    timings: dict[str, float] = field(default_factory=dict)
    error: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["type"] = "pair"
        for key in ("rte_m", "rre_deg", "confidence"):
            value = out[key]
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return out

    @classmethod
    def from_json(cls, entry: dict[str, Any]) -> "PairResult":
        data = {k: v for k, v in entry.items() if k != "type"}
        for key in ("rte_m", "rre_deg", "confidence"):
            value = data.get(key)
            if isinstance(value, str):
                data[key] = float(value)
        return cls(**data)

    @property
    def score(self) -> float:
        """The method's confidence for ranking: -inf when it raised or gave none."""
        if self.error or self.confidence is None or math.isnan(self.confidence):
            return -math.inf
        return float(self.confidence)

    def succeeded(self, threshold: str = THRESHOLD_NAMES[0]) -> bool:
        return bool(self.success.get(threshold, False))


# --------------------------------------------------------------------------------------------
# loading scans
# --------------------------------------------------------------------------------------------
def load_scan(root: str | Path, path: str, sensor: str) -> np.ndarray:
    """(N, 4) float32 of one scan: HeLiPR layouts for ``helipr/<Sensor>`` labels, otherwise
    cvsd_model.io.read_points. `path` relative to `root` (an absolute path is used as is)."""
    from cvsd_model.datasets.helipr import helipr_sensor_of, read_helipr_scan
    from cvsd_model.io import read_points

    file = Path(path) if Path(path).is_absolute() else Path(root) / path
    name = helipr_sensor_of(sensor)
    if name is not None:
        return read_helipr_scan(file, name)
    return read_points(file)


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, :3] = (points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    return out


def _moved_cameras(cameras: Sequence[CameraView], offset: np.ndarray) -> tuple:
    """The cameras of a cloud moved by `offset`: T_cam_lidar' = T_cam_lidar inv(offset)."""
    inverse = np.linalg.inv(offset)
    return tuple(CameraView(c.name, c.image, c.intrinsics, c.T_cam_lidar @ inverse,
                            c.image_path) for c in cameras)


class PairLoader:
    """record -> (source frame, target frame), as the methods get them (see module doc).

    Args:
        root: the dataset root the records' paths are relative to.
        cameras: optional ``cameras(scan_path) -> tuple[CameraView, ...]``; without it the
            frames have no cameras.
        cache: how many merged submaps to keep in memory (relocalization lists reuse a map
            for several queries and negatives).
    """

    def __init__(self, root: str | Path, cameras: Callable[[str], Sequence[CameraView]]
                 | None = None, cache: int = 4):
        self.root = Path(root)
        self.cameras = cameras
        self.cache = int(cache)
        self._maps: dict[str, np.ndarray] = {}

    def _frame(self, path: str, sensor: str, points: np.ndarray) -> LidarCameraFrame:
        cameras = tuple(self.cameras(path)) if self.cameras is not None else ()
        return LidarCameraFrame(path, points, cameras, sensor)

    def _submap(self, record: PairRecord) -> np.ndarray:
        from cvsd_model.sim import voxel_downsample_with_intensity

        entries = record.extra["target_submap"]
        voxel = float(record.extra.get("submap_voxel_m", 0.2))
        key = json.dumps([entries, voxel], sort_keys=True)
        if key not in self._maps:
            parts = [_transform(np.asarray(entry["T_target_scan"], dtype=np.float64),
                                load_scan(self.root, entry["scan"], record.target_sensor))
                     for entry in entries]
            merged = voxel_downsample_with_intensity(np.concatenate(parts), voxel)
            while len(self._maps) >= max(self.cache, 1):
                self._maps.pop(next(iter(self._maps)))
            self._maps[key] = merged
        return self._maps[key]

    def __call__(self, record: PairRecord) -> tuple[LidarCameraFrame, LidarCameraFrame]:
        source = self._frame(record.source, record.source_sensor,
                             load_scan(self.root, record.source, record.source_sensor))
        offset = record.extra.get("source_offset")
        if offset is not None:
            offset = np.asarray(offset, dtype=np.float64)
            source = LidarCameraFrame(source.name, _transform(offset, source.points),
                                      _moved_cameras(source.cameras, offset), source.sensor)
        if "target_submap" in record.extra:
            target = self._frame(record.target, record.target_sensor, self._submap(record))
        else:
            target = self._frame(record.target, record.target_sensor,
                                 load_scan(self.root, record.target, record.target_sensor))
        return source, target


def kitti_camera_lookup(dataset) -> Callable[[str], tuple[CameraView, ...]]:
    """cameras(scan_path) of a KITTI frame dataset (KittiOdometryFrames: names ``<seq>/NNNNNN``
    for ``sequences/<seq>/velodyne/NNNNNN.bin``; KittiObjectFrames: names ``NNNNNN``)."""
    index = {name: k for k, name in enumerate(dataset.names)}

    def cameras(path: str) -> tuple[CameraView, ...]:
        parts = Path(path).parts
        stem = Path(path).stem
        names = [stem]
        if "sequences" in parts:
            names.insert(0, f"{parts[parts.index('sequences') + 1]}/{stem}")
        for name in names:
            if name in index:
                return tuple(c.view() for c in dataset.cameras(index[name]))
        raise FileNotFoundError(f"{path}: no camera frame named {' or '.join(names)}")

    return cameras


# --------------------------------------------------------------------------------------------
# results file
# --------------------------------------------------------------------------------------------
def pair_keys(records: Sequence[PairRecord]) -> list[str]:
    """One key per record: ``source|target``, with ``#k`` for the k-th repeat of a key."""
    seen: dict[str, int] = {}
    keys = []
    for record in records:
        count = seen.get(record.key, 0)
        seen[record.key] = count + 1
        keys.append(record.key if count == 0 else f"{record.key}#{count}")
    return keys


def read_results(path: str | Path) -> tuple[dict[str, Any], list[PairResult]]:
    """(run header, pair results) of a results file; a half-written last line is ignored."""
    path = Path(path)
    lines = path.read_text().splitlines(keepends=True)
    header: dict[str, Any] | None = None
    results = []
    for number, line in enumerate(lines, start=1):
        if not line.endswith("\n") and number == len(lines):
            break  # interrupted mid-write
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as exc:
            raise BenchmarkError(f"{path}:{number}: not JSON ({exc})") from None
        if entry.get("type") == "run":
            if header is None:
                header = entry
            continue
        results.append(PairResult.from_json(entry))
    if header is None or header.get("format") != RESULTS_FORMAT:
        raise BenchmarkError(f"{path}: not a {RESULTS_FORMAT} results file (no run line)")
    return header, results


def _truncate_partial_line(path: Path) -> None:
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        with path.open("r+b") as handle:
            handle.truncate(cut)


def _evaluate(record: PairRecord, key: str, index: int, method: Method,
              output: MethodOutput | None, seconds: float, error: str) -> PairResult:
    negative = bool(record.extra.get("negative", False))
    T = None if output is None or output.transform is None else \
        np.asarray(output.transform, dtype=np.float64)
    if negative:
        rte = rre = None
        success = {name: False for name in THRESHOLD_NAMES}
    else:
        rte, rre = registration_errors(T, record.T_target_source)
        success = {name: bool(success_flags(rte, rre, t, r))
                   for name, (t, r) in zip(THRESHOLD_NAMES, SUCCESS_THRESHOLDS)}
    return PairResult(
        key=key, index=index, source=record.source, target=record.target,
        sensor=record.sensor, sequence=record.sequence, method=method.name, negative=negative,
        T_gt=None if negative else record.T_target_source.tolist(),
        transform=None if T is None else T.tolist(), rte_m=rte, rre_deg=rre, success=success,
        confidence=None if output is None else float(output.confidence),
        valid=bool(output.valid) if output is not None else False,
        num_inliers=None if output is None else output.num_inliers,
        num_correspondences=None if output is None else output.num_correspondences,
        time_s=float(seconds),
        timings={} if output is None else {k: float(v) for k, v in output.timings.items()},
        error=error, info={} if output is None else dict(output.info))


def run_benchmark(records: Sequence[PairRecord], method: Method, results_path: str | Path, *,
                  loader: Callable[[PairRecord], tuple], limit: int | None = None,
                  progress: bool = True, warm_up: bool = True,
                  meta: dict[str, Any] | None = None) -> list[PairResult]:
    """Run `method` on every record not yet in `results_path`, appending one line per pair.

    Args:
        records: the pair list (its order is the run order).
        method: a cvsd_model.eval.methods.Method.
        results_path: the JSONL file (created with its run line, or resumed).
        loader: record -> (source, target) frames (PairLoader).
        limit: run at most the first `limit` records of the list (None: all).
        progress: show a tqdm bar (pairs done / to do, the last pair's errors).
        warm_up: one untimed registration of the first pair to run, so that first-call
            costs (thread pools, lazy imports) are not timed.
        meta: extra keys of the run line (pair-list name, dataset root...).

    Returns every result of the file for this list (the resumed ones and the new ones), in
    list order. Wall time per pair covers the method's whole registration, not the reading.
    """
    from tqdm import tqdm

    path = Path(results_path)
    records = list(records)[:limit] if limit is not None else list(records)
    keys = pair_keys(records)
    done: dict[str, PairResult] = {}
    if path.is_file() and path.stat().st_size > 0:
        header, previous = read_results(path)
        if header.get("fingerprint") != method.fingerprint() or \
                header.get("method") != method.name:
            raise BenchmarkError(
                f"{path} holds results of {header.get('method')} with fingerprint "
                f"{header.get('fingerprint')}, not of {method.name} {method.fingerprint()}: "
                "write to another file (a results file never mixes settings)")
        _truncate_partial_line(path)
        done = {result.key: result for result in previous}
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {"type": "run", "format": RESULTS_FORMAT, "method": method.name,
                  "label": method.label, "score": method.score_name,
                  "fingerprint": method.fingerprint(), "settings": method.settings(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S"), **(meta or {})}
        path.write_text(json.dumps(header, sort_keys=True, default=str) + "\n")
    todo = [(k, record, key) for k, (record, key) in enumerate(zip(records, keys))
            if key not in done]
    if todo and warm_up:
        try:
            method.register(*loader(todo[0][1]))
        except Exception:  # a failing pair is recorded below, with its reason
            pass
    bar = tqdm(total=len(records), initial=len(records) - len(todo), desc=method.name,
               unit="pair", dynamic_ncols=True, disable=not progress)
    with path.open("a") as handle:
        for index, record, key in todo:
            source, target = loader(record)
            output, error = None, ""
            start = time.perf_counter()
            try:
                output = method.register(source, target)
            except Exception as exc:  # a method failing on a pair is a failure, with why
                line = str(exc).splitlines()[0] if str(exc) else ""
                error = f"{type(exc).__name__}: {line}"[:300]
                if os.environ.get("CVSD_EVAL_TRACEBACK"):
                    traceback.print_exc()
            seconds = time.perf_counter() - start
            result = _evaluate(record, key, index, method, output, seconds, error)
            handle.write(json.dumps(result.to_json(), sort_keys=True) + "\n")
            handle.flush()
            os.fsync(handle.fileno())
            done[key] = result
            bar.update(1)
            if result.negative:
                bar.set_postfix_str(f"negative conf {result.score:.2f}")
            else:
                bar.set_postfix_str(f"rte {result.rte_m:.2f} m rre {result.rre_deg:.2f} deg")
    bar.close()
    return [done[key] for key in keys if key in done]


def iter_results(paths: Iterable[str | Path]) -> Iterable[tuple[dict[str, Any], list]]:
    """(header, results) of several results files."""
    for path in paths:
        yield read_results(path)
