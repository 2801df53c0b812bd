"""Sources of registration pairs for Stage-2 training and evaluation, and their balancing.

Every source is a sized, indexable collection whose items are ``PointPair``s:

- ``PairDataset``: the scans of a pair list (cvsd_model.datasets.pairs) read from a root;
- ``SimulatedPairs``: pairs ray-cast in the procedural town of cvsd_model.sim with chosen
  sensors (16 / 32 / 64 / 128 beams, solid state), with exact ground truth;
- ``ConcatPairs``: several sources behind one index, addressed as ``(source, index)``.

``BalancedSampler`` draws the same number of samples from every source in each epoch
(seeded by ``(seed, epoch)`` only), the paper's per-epoch data-source balancing.

Frames and units (as everywhere in the project): points are (N, 4) float32 x, y, z (metres,
each scan in its own sensor frame) and intensity (the sensor's own scale; the simulator gives
reflectivity x |cos incidence|, 0..1); ``T_target_source`` (4, 4) float64 maps source points
into the target frame, ``p_target = R p_source + t``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from cvsd_model.datasets.pairs import PairRecord, read_pair_list

__all__ = [
    "PointPair",
    "PairDataset",
    "SimulatedPairs",
    "SIM_SENSORS",
    "make_sim_sensor",
    "ConcatPairs",
    "BalancedSampler",
]


@dataclass(frozen=True)
class PointPair:
    """Two scans and the transform between them.

    ``source`` (N, 4) and ``target`` (M, 4) float32 in their own sensor frames;
    ``T_target_source`` (4, 4) float64 maps source points into the target frame.
    """

    name: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    source_sensor: str
    target_sensor: str
    sequence: str = ""


def _subsample(points: np.ndarray, max_points: int | None, rng: np.random.Generator
               ) -> np.ndarray:
    if max_points and len(points) > max_points:
        return points[np.sort(rng.choice(len(points), size=max_points, replace=False))]
    return points


class PairDataset:
    """The scans of a pair list, read with cvsd_model.io.read_points from `root`.

    Args:
        records: PairRecords, or a pair-list JSON path (read_pair_list).
        root: the dataset root the records' paths are relative to (absolute paths, when the
            list allows them, are used as they are).
        max_points: keep at most this many points per scan (uniform, without replacement),
            drawn from ``numpy.random.default_rng([seed, index])`` (the same subsample in
            every epoch, worker and process); None keeps all.
        seed: seed of that subsampling.

    ``dataset[i]`` is a PointPair named ``<sequence>/<source stem>-><target stem>``.
    """

    def __init__(self, records: Sequence[PairRecord] | str | Path, root: str | Path, *,
                 max_points: int | None = None, seed: int = 0) -> None:
        if isinstance(records, (str, Path)):
            records = read_pair_list(records)
        self.records: list[PairRecord] = list(records)
        if not all(isinstance(r, PairRecord) for r in self.records):
            raise TypeError("records must be PairRecord instances")
        if max_points is not None and max_points < 1:
            raise ValueError(f"max_points must be >= 1 or None, got {max_points}")
        self.root = Path(root)
        self.max_points = max_points
        self.seed = int(seed)
        self.meta = dict(getattr(records, "meta", {}))

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> PointPair:
        from cvsd_model.io import read_points

        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"PairDataset indices are integers, got {type(index).__name__}")
        if not -len(self) <= index < len(self):
            raise IndexError(f"PairDataset index {index} out of range ({len(self)} pairs)")
        index = int(index) % len(self)
        record = self.records[index]
        rng = np.random.default_rng([self.seed, index])
        source = _subsample(read_points(self.root / record.source), self.max_points, rng)
        target = _subsample(read_points(self.root / record.target), self.max_points, rng)
        name = f"{record.sequence}/{Path(record.source).stem}->{Path(record.target).stem}"
        return PointPair(name, source, target, np.array(record.T_target_source),
                         record.source_sensor, record.target_sensor, record.sequence)

    def __repr__(self) -> str:
        return f"PairDataset({len(self)} pairs, root={self.root})"


# --------------------------------------------------------------------------------------------
# simulated pairs
# --------------------------------------------------------------------------------------------
#: Sensor names accepted by SimulatedPairs / make_sim_sensor.
SIM_SENSORS = ("vlp16", "hdl32e", "hdl64e", "os1_128", "solid_state")
_SPINNING_BEAMS = {"vlp16": 16, "hdl32e": 32, "hdl64e": 64, "os1_128": 128}
_ALIASES = {"16": "vlp16", "32": "hdl32e", "64": "hdl64e", "128": "os1_128",
            "livox": "solid_state", "avia": "solid_state", "solid-state": "solid_state"}


def make_sim_sensor(name: str | int, **kwargs: Any):
    """A cvsd_model.sim sensor by name: ``vlp16`` (16 beams), ``hdl32e`` (32), ``hdl64e``
    (64), ``os1_128`` (128; also the beam counts as names) or ``solid_state`` (a Livox-like
    non-repetitive rosette, 70.4 deg field of view; aliases ``livox``, ``avia``). Keyword
    arguments go to the sensor class (range, noise...)."""
    from cvsd_model.sim import SolidStateLidar, SpinningLidar

    key = _ALIASES.get(str(name).lower(), str(name).lower())
    if key in _SPINNING_BEAMS:
        return SpinningLidar(beams=_SPINNING_BEAMS[key], **kwargs)
    if key == "solid_state":
        return SolidStateLidar(**kwargs)
    raise ValueError(f"unknown simulated sensor {name!r}; known: {', '.join(SIM_SENSORS)}")


def _sensor_label(sensor: Any) -> str:
    from cvsd_model.sim import SolidStateLidar

    if isinstance(sensor, SolidStateLidar):
        return "sim/solid_state"
    for name, beams in _SPINNING_BEAMS.items():
        if getattr(sensor, "beams", None) == beams:
            return f"sim/{name}"
    return f"sim/spinning{getattr(sensor, 'beams', '?')}"


def _yaw(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class SimulatedPairs:
    """Pairs ray-cast in cvsd_model.sim's procedural town, with exact ground truth.

    Item ``i`` depends only on ``(seed, i)``: its generator picks the town (one of
    `scene_seeds`), the sensors (one of `source_sensors` and of `target_sensors`), a target
    pose on a free street lane (Scene.random_sensor_poses), and the source pose relative to
    it, ``T_target_source = [Rz(dyaw) | (dx, dy, 0)]`` with ``|(dx, dy)|`` uniform in
    `gap_m` (metres; along the street either way, at most 0.5 m sideways) and dyaw Gaussian
    with `yaw_std_deg`; then each scan's noise seed. Both poses sit at the same height, so
    the ground truth is exact (up to float rounding): ``inv(T_world_target) T_world_source``.

    Args:
        length: number of items.
        source_sensors, target_sensors: a sensor name (see make_sim_sensor), a sim sensor, or
            a list of them to draw from per item (e.g. query ``["vlp16", "hdl32e",
            "os1_128", "solid_state"]`` against target ``"hdl64e"``). Solid-state sensors get
            a per-item start time in their endless non-repetitive pattern.
        scene_seeds: seeds of make_urban_scene towns (built once, on first use).
        scene_size_m: the towns' size.
        gap_m: (min, max) horizontal distance between the two sensor positions.
        yaw_std_deg: spread of the relative heading.
        seed: the source's seed.
        max_points: keep at most this many points per scan (None: all).
        num_threads: ray-casting threads (0: Open3D's default).
    """

    def __init__(self, length: int, source_sensors: Any = "vlp16",
                 target_sensors: Any = "hdl64e", *, scene_seeds: Sequence[int] = (0,),
                 scene_size_m: float = 120.0, gap_m: tuple[float, float] = (1.0, 5.0),
                 yaw_std_deg: float = 5.0, seed: int = 0, max_points: int | None = None,
                 num_threads: int = 0) -> None:
        if length < 0:
            raise ValueError(f"length must be >= 0, got {length}")
        if not 0.0 <= gap_m[0] <= gap_m[1]:
            raise ValueError(f"gap_m must be (min, max) with 0 <= min <= max, got {gap_m}")
        if not scene_seeds:
            raise ValueError("scene_seeds must name at least one town")
        self.length = int(length)
        self.source_sensors = self._sensors(source_sensors)
        self.target_sensors = self._sensors(target_sensors)
        self.scene_seeds = tuple(int(s) for s in scene_seeds)
        self.scene_size_m = float(scene_size_m)
        self.gap_m = (float(gap_m[0]), float(gap_m[1]))
        self.yaw_std_deg = float(yaw_std_deg)
        self.seed = int(seed)
        self.max_points = max_points
        self.num_threads = int(num_threads)
        self._scenes: dict[int, Any] = {}

    @staticmethod
    def _sensors(spec: Any) -> tuple:
        items = list(spec) if isinstance(spec, (list, tuple)) else [spec]
        if not items:
            raise ValueError("need at least one sensor")
        return tuple(make_sim_sensor(s) if isinstance(s, (str, int)) else s for s in items)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_scenes"] = {}  # Open3D ray-casting scenes do not pickle; rebuilt per worker
        return state

    def scene(self, scene_seed: int):
        """The town of `scene_seed` (cached)."""
        from cvsd_model.sim import make_urban_scene

        if scene_seed not in self._scenes:
            self._scenes[scene_seed] = make_urban_scene(seed=scene_seed,
                                                        size_m=self.scene_size_m)
        return self._scenes[scene_seed]

    def __len__(self) -> int:
        return self.length

    def plan(self, index: int) -> dict[str, Any]:
        """What item `index` is made of (no ray casting): town seed, sensors, the two world
        poses T_world_target / T_world_source, T_target_source and the scans' noise seeds."""
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"SimulatedPairs indices are integers, got {type(index).__name__}")
        if not -self.length <= index < self.length:
            raise IndexError(f"SimulatedPairs index {index} out of range ({self.length})")
        index = int(index) % self.length
        rng = np.random.default_rng([self.seed, index])
        scene_seed = self.scene_seeds[int(rng.integers(len(self.scene_seeds)))]
        source_sensor = self.source_sensors[int(rng.integers(len(self.source_sensors)))]
        target_sensor = self.target_sensors[int(rng.integers(len(self.target_sensors)))]
        pose_seed, source_seed, target_seed = (int(v) for v in rng.integers(0, 2**31, 3))
        distance = rng.uniform(*self.gap_m)
        lateral = rng.uniform(-0.5, 0.5) if distance > 0 else 0.0
        lateral = math.copysign(min(abs(lateral), distance), lateral)
        along = math.sqrt(max(distance ** 2 - lateral ** 2, 0.0)) * (1 if rng.random() < 0.5
                                                                     else -1)
        T_target_source = np.eye(4)
        T_target_source[:3, :3] = _yaw(math.radians(rng.normal(0.0, self.yaw_std_deg)))
        T_target_source[:3, 3] = (along, lateral, 0.0)
        starts = rng.uniform(0.0, 100.0, 2)
        source_sensor, target_sensor = (
            dataclasses.replace(sensor, start_time_s=float(start))
            if hasattr(sensor, "start_time_s") else sensor
            for sensor, start in zip((source_sensor, target_sensor), starts))
        T_world_target = self.scene(scene_seed).random_sensor_poses(1, seed=pose_seed)[0]
        return {"index": index, "scene_seed": scene_seed,
                "source_sensor": source_sensor, "target_sensor": target_sensor,
                "T_world_target": T_world_target,
                "T_world_source": T_world_target @ T_target_source,
                "T_target_source": T_target_source,
                "source_seed": source_seed, "target_seed": target_seed}

    def __getitem__(self, index: int) -> PointPair:
        from cvsd_model.sim import simulate_scan

        plan = self.plan(index)
        scene = self.scene(plan["scene_seed"])
        source = simulate_scan(scene, plan["source_sensor"], plan["T_world_source"],
                               seed=plan["source_seed"], num_threads=self.num_threads)
        target = simulate_scan(scene, plan["target_sensor"], plan["T_world_target"],
                               seed=plan["target_seed"], num_threads=self.num_threads)
        rng = np.random.default_rng([self.seed, plan["index"], 1])
        source = _subsample(source, self.max_points, rng)
        target = _subsample(target, self.max_points, rng)
        source_label = _sensor_label(plan["source_sensor"])
        target_label = _sensor_label(plan["target_sensor"])
        return PointPair(f"sim-town{plan['scene_seed']}/{plan['index']:06d}", source, target,
                         np.linalg.inv(plan["T_world_target"]) @ plan["T_world_source"],
                         source_label, target_label, f"sim-town{plan['scene_seed']}")

    def __repr__(self) -> str:
        labels = lambda sensors: "|".join(_sensor_label(s) for s in sensors)  # noqa: E731
        return (f"SimulatedPairs({self.length} pairs, {labels(self.source_sensors)} -> "
                f"{labels(self.target_sensors)}, towns {list(self.scene_seeds)})")


# --------------------------------------------------------------------------------------------
# several sources, balanced
# --------------------------------------------------------------------------------------------
class ConcatPairs:
    """Several pair sources behind one index: ``pairs[(k, i)]`` is item i of source k, and an
    integer index runs through the sources in order (source 0 first)."""

    def __init__(self, sources: Sequence[Any], names: Sequence[str] | None = None) -> None:
        self.sources = list(sources)
        if not self.sources:
            raise ValueError("ConcatPairs needs at least one source")
        self.names = list(names) if names is not None else \
            [type(s).__name__ + str(k) for k, s in enumerate(self.sources)]
        if len(self.names) != len(self.sources):
            raise ValueError("one name per source")
        self.offsets = np.cumsum([0] + [len(s) for s in self.sources])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(source, index within it) of global integer `index`."""
        if not 0 <= index < len(self):
            raise IndexError(f"ConcatPairs index {index} out of range ({len(self)})")
        k = int(np.searchsorted(self.offsets, index, side="right")) - 1
        return k, int(index - self.offsets[k])

    def __getitem__(self, index: int | tuple[int, int]) -> PointPair:
        k, i = index if isinstance(index, tuple) else self.locate(int(index))
        return self.sources[k][i]


class BalancedSampler:
    """Per-epoch balancing over pair sources: every epoch draws `per_source` items from each.

    Args:
        sizes: the sources' lengths (or the sources themselves).
        per_source: items per source per epoch; None: the smallest source's length.
        seed: the sampler's seed.

    Epoch e's plan depends only on ``(seed, e)``: source k contributes `per_source` distinct
    indices drawn by ``default_rng([seed, e, k])`` when it has that many, else whole seeded
    permutations repeated (every item as evenly as possible); the ``K * per_source`` entries
    ``(k, index)`` are then shuffled by ``default_rng([seed, e])``. Iterating yields the plan
    of the epoch set by ``set_epoch`` (as torch's DistributedSampler); ``draw(n)`` is the
    n-th sample of the endless sequence epoch 0, epoch 1, ... (a pure function of n, for a
    trainer that counts samples).
    """

    def __init__(self, sizes: Sequence[Any], per_source: int | None = None,
                 seed: int = 0) -> None:
        sizes = [s if isinstance(s, (int, np.integer)) else len(s) for s in sizes]
        if not sizes or min(sizes) < 1:
            raise ValueError(f"every source needs at least one item, got sizes {sizes}")
        self.sizes = [int(s) for s in sizes]
        self.per_source = int(min(self.sizes) if per_source is None else per_source)
        if self.per_source < 1:
            raise ValueError(f"per_source must be >= 1, got {per_source}")
        self.seed = int(seed)
        self.epoch = 0
        self._cache: tuple[int, list[tuple[int, int]]] | None = None

    def __len__(self) -> int:
        return len(self.sizes) * self.per_source

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def epoch_plan(self, epoch: int) -> list[tuple[int, int]]:
        """The (source, index) entries of epoch `epoch`, in the order they are drawn."""
        if self._cache is not None and self._cache[0] == epoch:
            return list(self._cache[1])
        entries = []
        for k, size in enumerate(self.sizes):
            rng = np.random.default_rng([self.seed, int(epoch), k])
            if size >= self.per_source:
                chosen = rng.choice(size, size=self.per_source, replace=False)
            else:
                rounds = -(-self.per_source // size)
                chosen = np.concatenate([rng.permutation(size) for _ in range(rounds)])
                chosen = chosen[:self.per_source]
            entries.extend((k, int(i)) for i in chosen)
        order = np.random.default_rng([self.seed, int(epoch)]).permutation(len(entries))
        plan = [entries[i] for i in order]
        self._cache = (int(epoch), plan)
        return list(plan)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self.epoch_plan(self.epoch))

    def draw(self, n: int) -> tuple[int, int]:
        """Sample `n` (0-based) of the endless sequence of epochs: (source, index)."""
        epoch, position = divmod(int(n), len(self))
        return self.epoch_plan(epoch)[position]

