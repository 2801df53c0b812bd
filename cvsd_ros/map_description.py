"""A prior map described once (plain Python, no rclpy).

Submaps overlap (100 m tiles stepped by 40 m hold every part of the map about six times), so
describing each submap describes the map six times over. Here the map's dense points (the
backend's voxel means) are made once, their features are computed tile by tile, each tile with
the backend's `describe_margin` of context around it (so a tile's features equal the whole
map's), and a submap indexes into the result: its rows and its superpoints.

Tiles are independent: `workers > 1` spreads them over processes (concurrent.futures; each
worker builds the backend from the recipe). A backend without a describe margin (cvsd: its
attention sees the cloud as a whole) cannot be described piece by piece; the map is then
described submap by submap (cvsd_ros.prior_map.build_map).
"""
from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np
import torch

from cvsd_model.config import RegistrationConfig
from cvsd_model.descriptors.base import DescriptorBackend, Descriptors, dense_descriptors, make_backend

__all__ = ["MapDescription", "can_describe_once", "dense_points", "describe_features", "describe_map",
           "DEFAULT_TILE_SIZE"]

# [m] edge of the tiles a map's features are computed in: large against the FPFH margin (5.2 m
# of context on each side costs (1 + 2 * 5.2 / 200)^2 - 1 = 11 % more points than the tile holds;
# 22 % at 100 m), small enough that one tile's neighbour search stays well inside memory (~0.7 M
# points of a dense town).
DEFAULT_TILE_SIZE = 200.0


@dataclass
class MapDescription:
    """The dense points and features of a whole map.

    centre: (3,) float64 map-frame position that `points` are relative to (float32 stays exact
            to ~0.1 mm within a few km of it, whatever the map's own coordinates).
    points: (V, 3) float32 dense points (the backend's voxel means), relative to `centre`.
    codes: (V, D) the features quantized to 8 bits (uint8 = round(255 f) for features in
           [0, 1] such as normalised FPFH, int8 = round(127 f) otherwise): a quarter of float32
           on disk and in memory (a 1 km town: ~5 M points x 33 bins), exact to 0.002 per
           element; `features(rows)` gives them back L2-normalised. A map answers the same from
           its first start and from the cache, since both read the codes. None until the
           features are computed (`describe_features`): the dense points come first.
    """

    centre: np.ndarray
    points: torch.Tensor
    codes: Optional[torch.Tensor]
    num_input_points: int
    tile_size: float
    margin: float
    seconds: float = 0.0
    # The float64 dense points (relative to `centre`) until the features are computed from them:
    # FPFH of the float32-rounded points differs in ~0.1 % of elements (a neighbour on the radius).
    exact: Optional[np.ndarray] = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def has_features(self) -> bool:
        return self.codes is not None

    def xy(self) -> np.ndarray:
        """(V, 2) float64 map-frame XY of the dense points."""
        return self.points[:, :2].numpy().astype(np.float64) + self.centre[:2]

    def map_points(self) -> np.ndarray:
        """(V, 3) float64 map-frame dense points."""
        return self.points.numpy().astype(np.float64) + self.centre

    def features(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """(R, D) float32 L2-normalised features of `rows` (all rows: None)."""
        if self.codes is None:
            raise RuntimeError("the map description has no features yet (describe_features)")
        codes = self.codes if rows is None else self.codes.index_select(0, rows)
        scale = 255.0 if codes.dtype == torch.uint8 else 127.0
        return torch.nn.functional.normalize(codes.to(torch.float32) / scale, dim=1)

    def descriptors(self, rows: np.ndarray, superpoints: np.ndarray, origin: np.ndarray) -> Descriptors:
        """The Descriptors of a submap that holds `rows`, in its local frame (map frame shifted
        by `origin`), with `superpoints` (indices into `rows`) as its superpoints."""
        index = torch.from_numpy(np.asarray(rows, dtype=np.int64))
        shift = torch.from_numpy((self.centre - np.asarray(origin, dtype=np.float64)).astype(np.float32))
        local = self.points.index_select(0, index) + shift
        return dense_descriptors(local, self.features(index),
                                 torch.from_numpy(np.asarray(superpoints, dtype=np.int64)), len(rows))

    def superpoint_descriptors(self, submaps: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[Descriptors]:
        """Only the superpoints of each (rows, superpoints, origin) submap (what the descriptor
        screen reads; no dense copy), gathered for all of them at once: one gather and one
        normalisation instead of one per submap (a 1 km town's 625 submaps: 0.56 s of a restart
        from the cache, where one by one took 9.3 s in a profile on a busy machine)."""
        if not submaps:
            return []
        picked = [np.asarray(rows)[np.asarray(superpoints, dtype=np.int64)] for rows, superpoints, _ in submaps]
        index = torch.from_numpy(np.concatenate(picked).astype(np.int64))
        points, features = self.points.index_select(0, index), self.features(index)
        out, begin = [], 0
        for (rows, _, origin), rows_picked in zip(submaps, picked):
            end = begin + len(rows_picked)
            shift = torch.from_numpy((self.centre - np.asarray(origin, dtype=np.float64)).astype(np.float32))
            out.append(Descriptors(points=points[begin:end] + shift, features=features[begin:end],
                                   num_input_points=len(rows)))
            begin = end
        return out


def quantize(features: np.ndarray) -> np.ndarray:
    """8-bit codes of features with |f| <= 1 (see MapDescription.codes)."""
    if features.size and features.min() >= 0:
        return np.round(np.clip(features, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.round(np.clip(features, -1.0, 1.0) * 127.0).astype(np.int8)


def can_describe_once(backend: DescriptorBackend) -> bool:
    return backend.describe_margin is not None


def _tiles(xy: np.ndarray, tile_size: float) -> Iterable[tuple[float, float]]:
    """Lower-left corners of the tiles (a grid from the points' minimum) that hold points."""
    lo = xy.min(axis=0)
    cells = np.floor((xy - lo) / tile_size).astype(np.int64)
    for i, j in np.unique(cells, axis=0):
        yield float(lo[0] + i * tile_size), float(lo[1] + j * tile_size)


# One backend per worker process, built once from the recipe (a backend holds no state that a
# pickle could carry cheaply: FPFH holds none, and cvsd never tiles).
_WORKER_BACKEND: Optional[DescriptorBackend] = None


def _init_worker(config: RegistrationConfig, threads: int) -> None:
    global _WORKER_BACKEND
    torch.set_num_threads(max(1, threads))
    _WORKER_BACKEND = make_backend(config.backend, config)


def _tile_features(context: np.ndarray, core: np.ndarray) -> np.ndarray:
    """Worker: features of the context's points, kept for its core rows."""
    assert _WORKER_BACKEND is not None
    return _WORKER_BACKEND.dense_features(torch.from_numpy(context))[torch.from_numpy(core)].numpy()


def dense_points(points: np.ndarray, registrator) -> MapDescription:
    """The dense points of a whole map ((N, 3+) map-frame points, one voxel grid): a description
    without features yet (`codes` None). They are also the map's fine-stage target
    (cvsd_ros.prior_map.fine_target), so a map can answer before its features exist."""
    import time

    from cvsd_model.registration import prepare_points

    backend = registrator.backend
    if backend.describe_margin is None:
        raise ValueError(f"the {backend.name} backend cannot describe a map piece by piece (no describe margin)")
    start = time.perf_counter()
    # The layout drops tiles too small for the recipe (prior_map.lay_out_described_once).
    pts = prepare_points(points, 1, torch.device("cpu"))
    xyz = pts[:, :3].to(torch.float64).numpy()
    centre = np.zeros(3)
    centre[:2] = np.round((xyz[:, :2].min(axis=0) + xyz[:, :2].max(axis=0)) / 2)
    voxels = backend.dense_voxels(torch.from_numpy(np.c_[xyz - centre, pts[:, 3:].numpy()]))
    return MapDescription(centre=centre, points=voxels.to(torch.float32), codes=None,
                          num_input_points=int(pts.shape[0]), tile_size=0.0, margin=float(backend.describe_margin),
                          seconds=time.perf_counter() - start, exact=voxels.numpy())


def describe_features(description: MapDescription, registrator, tile_size: float = DEFAULT_TILE_SIZE,
                      workers: int = 1, progress: Callable[[int, int], None] | None = None,
                      cancelled: Callable[[], bool] = lambda: False) -> MapDescription:
    """Fill in the features of `description`'s dense points (in place), tile by tile, each tile
    with `describe_margin` of context, from the exact (float64) dense points that dense_points
    made (kept until now). progress(done, total) after each tile;
    cancelled() is checked between tiles (raises cvsd_ros.prior_map.Cancelled)."""
    import time

    from cvsd_ros.prior_map import Cancelled

    backend = registrator.backend
    margin = backend.describe_margin
    if margin is None:
        raise ValueError(f"the {backend.name} backend cannot describe a map piece by piece (no describe margin)")
    if not (tile_size > 2 * margin and math.isfinite(tile_size)):
        raise ValueError(f"describe tile_size must exceed twice the describe margin ({2 * margin:.1f} m), "
                         f"got {tile_size}")
    start = time.perf_counter()
    if description.exact is None:
        raise ValueError("describe_features needs the description's float64 dense points (made by dense_points; "
                         "a description read back from a map cache already has its features)")
    local = description.exact
    xy = local[:, :2]
    features = None
    jobs = []
    for x0, y0 in _tiles(xy, tile_size):
        in_core = (xy[:, 0] >= x0) & (xy[:, 0] < x0 + tile_size) & (xy[:, 1] >= y0) & (xy[:, 1] < y0 + tile_size)
        near = ((xy[:, 0] >= x0 - margin) & (xy[:, 0] < x0 + tile_size + margin)
                & (xy[:, 1] >= y0 - margin) & (xy[:, 1] < y0 + tile_size + margin))
        context_rows = np.flatnonzero(near)
        core_rows = np.flatnonzero(in_core)
        jobs.append((context_rows, core_rows, np.flatnonzero(in_core[context_rows])))
    total = len(jobs)

    def store(core_rows: np.ndarray, values: np.ndarray) -> None:
        nonlocal features
        codes = quantize(values)
        if features is None:
            features = np.zeros((local.shape[0], values.shape[1]), codes.dtype)
        elif features.dtype != codes.dtype:  # a tile with negative features: every tile signed
            features = (features.astype(np.float32) * (127.0 / 255.0)).round().astype(np.int8)
            codes = codes.astype(np.int8) if codes.dtype == np.uint8 else codes
        features[core_rows] = codes

    if workers <= 1:
        for done, (context_rows, core_rows, core_in_context) in enumerate(jobs, 1):
            if cancelled():
                raise Cancelled("map description abandoned")
            values = backend.dense_features(torch.from_numpy(local[context_rows]))
            store(core_rows, values[torch.from_numpy(core_in_context)].numpy())
            if progress:
                progress(done, total)
    else:
        threads = max(1, torch.get_num_threads() // workers)
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                 initargs=(registrator.config, threads)) as pool:
            futures = [(core_rows, pool.submit(_tile_features, local[context_rows], core_in_context))
                       for context_rows, core_rows, core_in_context in jobs]
            for done, (core_rows, future) in enumerate(futures, 1):
                if cancelled():
                    for _, pending in futures:
                        pending.cancel()
                    raise Cancelled("map description abandoned")
                store(core_rows, future.result())
                if progress:
                    progress(done, total)
    if features is None:
        raise ValueError("the map has no points to describe")
    description.codes = torch.from_numpy(features)
    description.exact = None
    description.tile_size = float(tile_size)
    description.margin = float(margin)
    description.seconds += time.perf_counter() - start
    return description


def describe_map(points: np.ndarray, registrator, tile_size: float = DEFAULT_TILE_SIZE, workers: int = 1,
                 progress: Callable[[int, int], None] | None = None,
                 cancelled: Callable[[], bool] = lambda: False) -> MapDescription:
    """The dense points and features of a whole map ((N, 3+) map-frame points), each computed
    once: `dense_points`, then `describe_features`."""
    return describe_features(dense_points(points, registrator), registrator, tile_size=tile_size, workers=workers,
                             progress=progress, cancelled=cancelled)
