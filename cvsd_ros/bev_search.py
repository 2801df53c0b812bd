"""Where in a large map could a scan be? A bird's-eye-view place search (plain Python, torch).

Registering a scan against every submap of a 1 km map costs minutes; descriptor agreement with
FPFH does not single out the right submap on an aggregated map (docs/benchmarks.md, Large maps).
Vertical structure does: walls, poles, trees and parked cars form a 2-D pattern that a scan sees
around the sensor and the map holds everywhere. This module finds where that pattern fits:

1. **Map image** (`BevIndex`, once per map): an XY grid of `cell` metres. A cell whose points
   span more than `min_span` metres in z is structure (+1); a cell with points that span less
   (ground) is free (-1); a cell without points is unknown (0).
2. **Query kernels**: the query's structure cells within `radius` of the sensor, rasterised the
   same way, for headings every `yaw_step_deg` over the whole circle (z spans need no knowledge
   of the sensor's height, and a LiDAR's z axis is close to the map's).
3. **Correlation**: for each heading the kernel is slid over the map image (one FFT product per
   heading, batched): the score of a sensor position is the number of query structure cells that
   land on map structure minus those that land on map ground. The best score over headings at
   each position gives a score image; its `candidates` highest peaks at least
   `peak_separation` apart are the places to register against.

Only positions matter here: the registration that follows is rotation invariant and finds the
pose itself; the heading search only makes the position score sharp.

Cost: headings x (FFT of the padded map image) -- 60 headings on a 1 km map at 2 m cells is
60 x 2 FFTs of 560 x 560, well under a second on two cores.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["BevSettings", "BevIndex", "PlaceCandidate", "structure_grid"]


@dataclass(frozen=True)
class BevSettings:
    cell: float = 2.0               # [m] grid cell
    min_span: float = 1.0           # [m] z extent of the points in a cell that makes it structure
    radius: float = 40.0            # [m] query points used, around the sensor
    yaw_step_deg: float = 6.0       # heading step of the kernels
    candidates: int = 3             # peaks returned
    peak_separation: float = 30.0   # [m] between two returned peaks
    yaw_chunk: int = 15             # headings per FFT batch (bounds memory)

    def __post_init__(self) -> None:
        for name in ("cell", "min_span", "radius", "yaw_step_deg", "peak_separation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"BEV search {name} must be > 0, got {value}")
        if self.radius < 2 * self.cell:
            raise ValueError(f"BEV search radius {self.radius} m must cover at least two cells of {self.cell} m")
        if self.candidates < 1 or self.yaw_chunk < 1:
            raise ValueError("BEV search candidates and yaw_chunk must be >= 1")


@dataclass(frozen=True)
class PlaceCandidate:
    x: float
    y: float
    yaw: float          # [rad] heading of the best kernel (coarse, yaw_step_deg)
    score: float        # structure cells on structure minus on ground


def structure_grid(xyz: torch.Tensor, origin: tuple[float, float], shape: tuple[int, int], cell: float,
                   min_span: float) -> torch.Tensor:
    """(H, W) float32 image: +1 structure, -1 observed ground, 0 unknown (rows = y, columns = x)."""
    height, width = shape
    ix = torch.floor((xyz[:, 0] - origin[0]) / cell).long()
    iy = torch.floor((xyz[:, 1] - origin[1]) / cell).long()
    inside = (ix >= 0) & (ix < width) & (iy >= 0) & (iy < height)
    flat = (iy * width + ix)[inside]
    z = xyz[inside, 2].float()
    count = height * width
    zmax = torch.full((count,), -math.inf).scatter_reduce(0, flat, z, "amax")
    zmin = torch.full((count,), math.inf).scatter_reduce(0, flat, z, "amin")
    observed = torch.isfinite(zmax)
    image = torch.zeros(count)
    image[observed] = -1.0
    image[observed & (zmax - zmin > min_span)] = 1.0
    return image.view(height, width)


class BevIndex:
    """The map image and its FFT, built once per map (see the module docstring)."""

    def __init__(self, map_points: np.ndarray, settings: BevSettings | None = None):
        self.settings = s = settings or BevSettings()
        xyz = torch.as_tensor(np.asarray(map_points, dtype=np.float64)[:, :3])
        xyz = xyz[torch.isfinite(xyz).all(dim=1)]
        if xyz.shape[0] == 0:
            raise ValueError("BEV index: the map has no finite points")
        self.kernel_cells = 2 * int(math.ceil(s.radius / s.cell)) + 1
        pad = self.kernel_cells * s.cell
        lo = xyz[:, :2].min(dim=0).values.numpy() - pad
        hi = xyz[:, :2].max(dim=0).values.numpy() + pad
        self.origin = (float(lo[0]), float(lo[1]))
        width = int(math.ceil((hi[0] - lo[0]) / s.cell))
        height = int(math.ceil((hi[1] - lo[1]) / s.cell))
        self.shape = (height, width)
        self.image = structure_grid(xyz, self.origin, self.shape, s.cell, s.min_span)
        self._image_fft = torch.fft.rfft2(self.image)

    def _kernels(self, query_xyz: torch.Tensor, yaws: torch.Tensor) -> torch.Tensor:
        """(Y, H, W) structure masks of the query for each heading, the sensor at cell (0, 0) of a
        map-sized array (wrapped), so that correlation index = the sensor's map cell."""
        s = self.settings
        half = self.kernel_cells // 2
        near = query_xyz[(query_xyz[:, :2] ** 2).sum(dim=1) <= s.radius ** 2]
        kernels = torch.zeros((len(yaws),) + self.shape)
        for k, yaw in enumerate(yaws.tolist()):
            c, si = math.cos(yaw), math.sin(yaw)
            rotated = near.clone()
            rotated[:, 0] = c * near[:, 0] - si * near[:, 1]
            rotated[:, 1] = si * near[:, 0] + c * near[:, 1]
            local = structure_grid(rotated, (-(half + 0.5) * s.cell, -(half + 0.5) * s.cell),
                                   (self.kernel_cells, self.kernel_cells), s.cell, s.min_span)
            mask = (local > 0).float()
            # Place the kernel so that its centre (the sensor) is at index (0, 0), wrapping around.
            kernels[k] = torch.roll(torch.nn.functional.pad(
                mask, (0, self.shape[1] - self.kernel_cells, 0, self.shape[0] - self.kernel_cells)),
                shifts=(-half, -half), dims=(0, 1))
        return kernels

    def score_image(self, query_points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(best score per map cell, heading index of that score), both (H, W)."""
        s = self.settings
        query = torch.as_tensor(np.asarray(query_points, dtype=np.float64)[:, :3])
        query = query[torch.isfinite(query).all(dim=1)]
        yaws = torch.arange(0.0, 2 * math.pi, math.radians(s.yaw_step_deg))
        best = torch.full(self.shape, -math.inf)
        best_yaw = torch.zeros(self.shape, dtype=torch.long)
        for start in range(0, len(yaws), s.yaw_chunk):
            chunk = yaws[start:start + s.yaw_chunk]
            kernels = self._kernels(query, chunk)
            # corr[p] = sum_u K[u] * M[u + p]: the kernel's sensor cell placed on map cell p.
            scores = torch.fft.irfft2(self._image_fft[None] * torch.conj(torch.fft.rfft2(kernels)), s=self.shape)
            value, index = scores.max(dim=0)
            better = value > best
            best = torch.where(better, value, best)
            best_yaw = torch.where(better, index + start, best_yaw)
        self._yaws = yaws
        return best, best_yaw

    def locate(self, query_points: np.ndarray) -> list[PlaceCandidate]:
        """The `candidates` best sensor positions (map frame), best first."""
        s = self.settings
        best, best_yaw = self.score_image(query_points)
        separation = max(1, int(round(s.peak_separation / s.cell)))
        scores = best.clone()
        out = []
        for _ in range(s.candidates):
            flat = int(torch.argmax(scores))
            row, col = divmod(flat, self.shape[1])
            value = float(scores[row, col])
            if not math.isfinite(value):
                break
            out.append(PlaceCandidate(x=self.origin[0] + (col + 0.5) * s.cell,
                                      y=self.origin[1] + (row + 0.5) * s.cell,
                                      yaw=float(self._yaws[best_yaw[row, col]]), score=value))
            scores[max(0, row - separation):row + separation + 1, max(0, col - separation):col + separation + 1] = -math.inf
        return out
