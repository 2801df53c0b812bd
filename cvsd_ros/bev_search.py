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

Cost: headings x 2 FFTs of the map image, padded to a size of factors 2, 3 and 5 (`fft_size`):
the 1 km bench town at 2 m cells is 665 x 602 cells, FFT 675 x 625 (0.7 s a query on 2 cores,
docs/benchmarks.md). An experiment not kept in the repo (2026-12-16, the bench's 1 km town, 20
queries): a two-level search (the whole map at 4 m cells, or at every second heading, then 2 m
around the 10 best peaks) was 2-3x faster but lost
the right place for 2 (every second heading) and 15-16 (4 m cells, pooled or rasterised) of the
20 queries, so one level it is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["BevSettings", "BevIndex", "PlaceCandidate", "fft_size", "structure_grid"]


@dataclass(frozen=True)
class BevSettings:
    cell: float = 2.0               # [m] grid cell
    min_span: float = 1.0           # [m] z extent of the points in a cell that makes it structure
    radius: float = 40.0            # [m] query points used, around the sensor
    yaw_step_deg: float = 6.0       # heading step of the kernels
    # Peaks returned, best first. The right place's rank over the 24 global searches of
    # `bench/node.py --place-search --size-m 1000 ...` (docs/benchmarks.md): 1st 19, 2nd 3, 5th 1,
    # 14th 1 (a plain street). The relocalizer stops at the first confident one, so the places
    # after the first cost a fine stage each (~0.2-0.5 s) only where the first is not right.
    candidates: int = 16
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


def fft_size(n: int) -> int:
    """The smallest n' >= n whose prime factors are 2, 3 and 5 (FFTs of such sizes are fast;
    a map image of 2 x 3 x 97 cells is not)."""
    size = max(1, int(n))
    while True:
        m = size
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return size
        size += 1


def _query_kernels(near: torch.Tensor, yaws: torch.Tensor, cell: float, k: int, min_span: float) -> torch.Tensor:
    """(Y, k, k) structure masks of the query points `near` (within the radius) for each heading,
    the sensor at the centre cell (k // 2, k // 2); one scatter over every heading's points."""
    half = k // 2
    c, si = torch.cos(yaws)[:, None], torch.sin(yaws)[:, None]
    x = c * near[None, :, 0] - si * near[None, :, 1]                      # (Y, N)
    y = si * near[None, :, 0] + c * near[None, :, 1]
    ix = torch.floor(x / cell + half + 0.5).long()
    iy = torch.floor(y / cell + half + 0.5).long()
    inside = (ix >= 0) & (ix < k) & (iy >= 0) & (iy < k)
    heading = torch.arange(len(yaws))[:, None].expand_as(ix)
    flat = ((heading * k + iy) * k + ix)[inside]
    z = near[:, 2].float()[None].expand_as(x)[inside]
    count = len(yaws) * k * k
    zmax = torch.full((count,), -math.inf).scatter_reduce(0, flat, z, "amax")
    zmin = torch.full((count,), math.inf).scatter_reduce(0, flat, z, "amin")
    # Structure cells only: a query's own ground says nothing the map's ground does not.
    return (torch.isfinite(zmax) & (zmax - zmin > min_span)).float().view(len(yaws), k, k)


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
        self.shape = (int(math.ceil((hi[1] - lo[1]) / s.cell)), int(math.ceil((hi[0] - lo[0]) / s.cell)))
        self.image = structure_grid(xyz, self.origin, self.shape, s.cell, s.min_span)
        # The correlation is circular over the FFT's size; the image's margin of a kernel's width
        # of unknown (0) cells on every side keeps a kernel from wrapping onto the far edge.
        self.fft_shape = (fft_size(self.shape[0]), fft_size(self.shape[1]))
        self._image_fft = torch.fft.rfft2(self.image, s=self.fft_shape)
        self._yaws = torch.arange(0.0, 2 * math.pi, math.radians(s.yaw_step_deg))

    def score_image(self, query_points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(best score per map cell, heading index of that score), both (H, W): the score of
        the sensor standing in that cell."""
        s = self.settings
        query = torch.as_tensor(np.asarray(query_points, dtype=np.float64)[:, :3])
        query = query[torch.isfinite(query).all(dim=1)]
        near = query[(query[:, :2] ** 2).sum(dim=1) <= s.radius ** 2]
        kernels = _query_kernels(near, self._yaws, s.cell, self.kernel_cells, s.min_span)
        best = torch.full(self.fft_shape, -math.inf)
        best_yaw = torch.zeros(self.fft_shape, dtype=torch.long)
        for start in range(0, len(self._yaws), s.yaw_chunk):
            # corr[p] = sum_u K[u] * M[u + p]: the kernel's corner cell placed on map cell p.
            spectrum = torch.conj(torch.fft.rfft2(kernels[start:start + s.yaw_chunk], s=self.fft_shape))
            scores = torch.fft.irfft2(self._image_fft[None] * spectrum, s=self.fft_shape)
            value, index = scores.max(dim=0)
            better = value > best
            best = torch.where(better, value, best)
            best_yaw = torch.where(better, index + start, best_yaw)
        # The sensor sits half a kernel from its corner: sensor cell q scores corr[q - half].
        half = self.kernel_cells // 2
        best = torch.roll(best, shifts=(half, half), dims=(0, 1))[:self.shape[0], :self.shape[1]]
        best_yaw = torch.roll(best_yaw, shifts=(half, half), dims=(0, 1))[:self.shape[0], :self.shape[1]]
        return best, best_yaw

    def locate(self, query_points: np.ndarray) -> list[PlaceCandidate]:
        """The `candidates` best sensor positions (map frame), best first, at least
        peak_separation apart."""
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
