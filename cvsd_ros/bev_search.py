"""Where in a large map could a scan be? A bird's-eye-view place search (plain Python, torch).

Registering a scan against every submap of a 1 km map costs minutes; descriptor agreement with
FPFH does not single out the right submap on an aggregated map (docs/benchmarks_history.md, Large maps).
Vertical structure does: walls, poles, trees and parked cars form a 2-D pattern that a scan sees
around the sensor and the map holds everywhere. This module finds where that pattern fits:

1. **Map image** (`BevIndex`, once per map): an XY grid of `cell` metres. A cell whose points
   span more than `min_span` metres in z is structure (+1); a cell with points that span less
   (ground) is free (-1); a cell without points is unknown (0).
2. **Query kernels**: the query's cells within `radius` of the sensor, rasterised the same way,
   for headings every `yaw_step_deg` over the whole circle (z spans need no knowledge of the
   sensor's height; the query is levelled first when its tilt is known, `locate(..., level=)`).
   A scan that covers less than `narrow_azimuth_deg` of azimuth (a solid-state sensor) is
   searched every `narrow_yaw_step_deg` instead: its few structure cells lie far out, where a
   heading error moves them most.
3. **Correlation**: for each heading the kernels are slid over the map image (FFT products per
   heading, batched): the score of a sensor position is the number of query structure cells that
   land on map structure, minus those that land on map ground, minus `free_weight` times the
   query's ground cells that land on map structure (the scan saw the floor where the map has a
   wall). The best score over headings at each position gives a score image; its `candidates`
   highest peaks at least `peak_separation` apart, where the map observed something within
   `support_cells` cells (a sensor stands near what its map saw), are the places to register
   against.

Only positions matter here: the registration that follows is rotation invariant and finds the
pose itself; the heading search only makes the position score sharp.

Settings, chosen on the calibration split's town (seed 7, 300 m, mapped by a 64-beam drive;
live scans at unvisited street poses, any heading; experiments run during issue 19, their
scripts not kept): with the 40 m radius, 6 deg headings and no free term of before, a 70 deg
solid-state scan's place was among the 16 returned for 10 of 30 queries; an 80 m radius 21, the
free term (0.5) 22, 3 deg headings for narrow scans 25, while spinning scans (VLP-16) stayed 30 /
30 at rank 1 (a free weight of 1.0 lost VLP-16 places: 26 / 30). Counting place and heading
(within 4 m and 10 deg) over 40 solid-state queries: 28 found, 22 first; min_span 0.5 instead of
1.0 and 10 m between a narrow scan's places: 30 found, 26 first; VLP-16 and OS1-128 (30 each)
unchanged (30 found, 29-30 first). Finer cells (1 m) found 28 of 30 but cost 4x.

Cost: headings x 2 FFTs of the map image, padded to a size of factors 2, 3 and 5 (`fft_size`):
the 1 km bench town at 2 m cells is 665 x 602 cells, FFT 675 x 625 (0.7 s a query on 2 cores,
docs/benchmarks_history.md). An experiment not kept in the repo (2026-12-16, the bench's 1 km town, 20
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
    min_span: float = 0.5           # [m] z extent of the points in a cell that makes it structure
    radius: float = 80.0            # [m] query points used, around the sensor
    yaw_step_deg: float = 6.0       # heading step of the kernels
    narrow_yaw_step_deg: float = 3.0   # ... for a scan covering less than narrow_azimuth_deg
    narrow_azimuth_deg: float = 180.0
    free_weight: float = 0.5        # penalty of a query ground cell on map structure
    support_cells: int = 3          # places need a map cell observed within this many cells
    headings_per_place: int = 3     # a place's best heading, and others scoring >= heading_ratio of it
    heading_ratio: float = 0.8
    heading_separation_deg: float = 30.0
    # (place, heading) pairs returned, best first. The right place's rank over the 24 global
    # searches of `bench/node.py --place-search --size-m 1000 ...` (docs/benchmarks_history.md): 1st 19,
    # 2nd 3, 5th 1, 14th 1 (a plain street). The relocalizer checks every one quickly (ambiguity).
    candidates: int = 16
    # [m] between two returned places; at most a quarter of the map's larger extent, so that a
    # room-sized map still offers several places. A narrow scan's places may lie closer
    # (narrow_peak_separation): its cone fits many headings at neighbouring positions.
    peak_separation: float = 30.0
    narrow_peak_separation: float = 10.0
    yaw_chunk: int = 15             # headings per FFT batch (bounds memory)

    def __post_init__(self) -> None:
        for name in ("cell", "min_span", "radius", "yaw_step_deg", "narrow_yaw_step_deg", "narrow_azimuth_deg",
                     "peak_separation", "narrow_peak_separation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"BEV search {name} must be > 0, got {value}")
        if self.radius < 2 * self.cell:
            raise ValueError(f"BEV search radius {self.radius} m must cover at least two cells of {self.cell} m")
        if self.candidates < 1 or self.yaw_chunk < 1:
            raise ValueError("BEV search candidates and yaw_chunk must be >= 1")
        if not (math.isfinite(self.free_weight) and self.free_weight >= 0) or self.support_cells < 0:
            raise ValueError("BEV search free_weight and support_cells must be >= 0")
        if self.headings_per_place < 1 or not 0 < self.heading_ratio <= 1 or not self.heading_separation_deg > 0:
            raise ValueError("BEV search needs headings_per_place >= 1, heading_ratio in (0, 1] and "
                             "heading_separation_deg > 0")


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


def _query_kernels(near: torch.Tensor, yaws: torch.Tensor, cell: float, k: int,
                   min_span: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(structure, ground): (Y, k, k) masks of the query points `near` (within the radius) for
    each heading, the sensor at the centre cell (k // 2, k // 2); one scatter over every
    heading's points. Ground = observed cells that are not structure."""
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
    observed = torch.isfinite(zmax)
    structure = observed & (zmax - zmin > min_span)
    shape = (len(yaws), k, k)
    return structure.float().view(shape), (observed & ~structure).float().view(shape)


def _column_extremes(xyz: torch.Tensor, cell: float) -> torch.Tensor:
    """The lowest and highest point of each XY column of edge `cell` (at the column's centre):
    all a kernel reads of a cell is its z extent, so a 120k-point scan rotates as ~2 x its
    occupied columns (cell = a quarter of the kernel's: the shift is under the kernel's cell)."""
    if xyz.shape[0] == 0:
        return xyz
    ij = torch.floor(xyz[:, :2] / cell).long()
    ij -= ij.min(dim=0).values
    width = int(ij[:, 1].max()) + 1
    # One integer key per column (a 1-D unique is an order of magnitude faster than unique(dim=0)).
    keys, inverse = torch.unique(ij[:, 0] * width + ij[:, 1], return_inverse=True)
    zmax = torch.full((len(keys),), -math.inf, dtype=xyz.dtype).scatter_reduce(0, inverse, xyz[:, 2], "amax")
    zmin = torch.full((len(keys),), math.inf, dtype=xyz.dtype).scatter_reduce(0, inverse, xyz[:, 2], "amin")
    lowest = torch.floor(xyz[:, :2] / cell).long().min(dim=0).values
    columns = torch.stack([keys // width, keys % width], dim=1) + lowest
    centre = (columns.to(xyz.dtype) + 0.5) * cell
    return torch.cat([torch.cat([centre, zmin[:, None]], 1), torch.cat([centre, zmax[:, None]], 1)])


def azimuth_coverage_deg(xyz: torch.Tensor, bin_deg: float = 5.0) -> float:
    """Degrees of azimuth (sensor frame, bins of `bin_deg`) that hold at least one point."""
    if xyz.shape[0] == 0:
        return 0.0
    azimuth = torch.atan2(xyz[:, 1], xyz[:, 0])
    bins = torch.floor((azimuth + math.pi) / math.radians(bin_deg)).long().clamp(0, int(round(360 / bin_deg)) - 1)
    return float(torch.unique(bins).numel() * bin_deg)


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
        extent = xyz[:, :2].max(dim=0).values.numpy() - xyz[:, :2].min(dim=0).values.numpy()
        self.peak_separation = float(min(s.peak_separation, max(float(extent.max()) / 4, s.cell)))
        lo = xyz[:, :2].min(dim=0).values.numpy() - pad
        hi = xyz[:, :2].max(dim=0).values.numpy() + pad
        self.origin = (float(lo[0]), float(lo[1]))
        self.shape = (int(math.ceil((hi[1] - lo[1]) / s.cell)), int(math.ceil((hi[0] - lo[0]) / s.cell)))
        self.image = structure_grid(xyz, self.origin, self.shape, s.cell, s.min_span)
        # The correlation is circular over the FFT's size; the image's margin of a kernel's width
        # of unknown (0) cells on every side keeps a kernel from wrapping onto the far edge.
        self.fft_shape = (fft_size(self.shape[0]), fft_size(self.shape[1]))
        self._image_fft = torch.fft.rfft2(self.image, s=self.fft_shape)
        self._structure_fft = torch.fft.rfft2((self.image > 0).float(), s=self.fft_shape)
        observed = (self.image != 0).float()[None, None]
        width = 2 * s.support_cells + 1
        self._support = torch.nn.functional.max_pool2d(observed, width, stride=1, padding=s.support_cells)[0, 0] > 0
        self._yaws = torch.arange(0.0, 2 * math.pi, math.radians(s.yaw_step_deg))
        self._narrow_yaws = torch.arange(0.0, 2 * math.pi, math.radians(s.narrow_yaw_step_deg))

    def is_narrow(self, query_points: np.ndarray) -> bool:
        """Whether the scan covers less than narrow_azimuth_deg of azimuth (a solid-state sensor)."""
        query = torch.as_tensor(np.asarray(query_points, dtype=np.float64)[:, :3])
        return azimuth_coverage_deg(query[torch.isfinite(query).all(dim=1)]) < self.settings.narrow_azimuth_deg

    def headings(self, query_points: np.ndarray) -> torch.Tensor:
        """The kernel headings [rad] searched for this query (narrow scans: the finer step)."""
        return self._narrow_yaws if self.is_narrow(query_points) else self._yaws

    def _kernels(self, query_points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(structure, ground kernels (Y, k, k), the headings) of a (levelled) query."""
        s = self.settings
        query = torch.as_tensor(np.asarray(query_points, dtype=np.float64)[:, :3])
        query = query[torch.isfinite(query).all(dim=1)]
        yaws = self.headings(query.numpy())
        near = _column_extremes(query[(query[:, :2] ** 2).sum(dim=1) <= s.radius ** 2], s.cell / 4)
        structure, ground = _query_kernels(near, yaws, s.cell, self.kernel_cells, s.min_span)
        return structure, ground, yaws

    def score_image(self, query_points: np.ndarray, kernels=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(best score per map cell, heading index of that score, the headings), the first two
        (H, W): the score of the sensor standing in that cell (its base frame: `query_points`
        levelled)."""
        s = self.settings
        structure, ground, yaws = kernels if kernels is not None else self._kernels(query_points)
        best = torch.full(self.fft_shape, -math.inf)
        best_yaw = torch.zeros(self.fft_shape, dtype=torch.long)
        for start in range(0, len(yaws), s.yaw_chunk):
            # corr[p] = sum_u K[u] * M[u + p]: the kernel's corner cell placed on map cell p.
            chunk = slice(start, start + s.yaw_chunk)
            spectrum = self._image_fft[None] * torch.conj(torch.fft.rfft2(structure[chunk], s=self.fft_shape))
            if s.free_weight > 0:
                spectrum = spectrum - s.free_weight * self._structure_fft[None] * torch.conj(
                    torch.fft.rfft2(ground[chunk], s=self.fft_shape))
            scores = torch.fft.irfft2(spectrum, s=self.fft_shape)
            value, index = scores.max(dim=0)
            better = value > best
            best = torch.where(better, value, best)
            best_yaw = torch.where(better, index + start, best_yaw)
        # The sensor sits half a kernel from its corner: sensor cell q scores corr[q - half].
        half = self.kernel_cells // 2
        best = torch.roll(best, shifts=(half, half), dims=(0, 1))[:self.shape[0], :self.shape[1]]
        best_yaw = torch.roll(best_yaw, shifts=(half, half), dims=(0, 1))[:self.shape[0], :self.shape[1]]
        return best, best_yaw, yaws

    def heading_scores(self, row: int, col: int, structure: torch.Tensor, ground: torch.Tensor) -> torch.Tensor:
        """(Y,) the score of every heading for the sensor in map cell (row, col), written out:
        the kernels against the map window around the cell (what the FFT computes everywhere)."""
        half = self.kernel_cells // 2
        pad = torch.nn.functional.pad(self.image, (half, half, half, half))
        window = pad[row:row + self.kernel_cells, col:col + self.kernel_cells]
        scores = (structure * window).sum(dim=(1, 2))
        if self.settings.free_weight > 0:
            scores = scores - self.settings.free_weight * (ground * (window > 0)).sum(dim=(1, 2))
        return scores

    def locate(self, query_points: np.ndarray) -> list[PlaceCandidate]:
        """The `candidates` best (place, heading) pairs (map frame), best first: places at least
        peak_separation apart, each near something the map observed (support_cells); at each,
        its best heading and up to `headings_per_place - 1` more that score at least
        `heading_ratio` of it and differ by `heading_separation_deg` (a room or a crossing looks
        alike from several headings; the fine stage decides)."""
        s = self.settings
        kernels = self._kernels(query_points)
        best, best_yaw, yaws = self.score_image(query_points, kernels)
        best = torch.where(self._support, best, torch.full_like(best, -math.inf))
        spacing = min(self.peak_separation, s.narrow_peak_separation) if len(yaws) == len(self._narrow_yaws) \
            and s.narrow_yaw_step_deg != s.yaw_step_deg else self.peak_separation
        separation = max(1, int(round(spacing / s.cell)))
        scores = best.clone()
        out: list[PlaceCandidate] = []
        min_gap = math.radians(s.heading_separation_deg)
        while len(out) < s.candidates:
            flat = int(torch.argmax(scores))
            row, col = divmod(flat, self.shape[1])
            value = float(scores[row, col])
            if not math.isfinite(value):
                break
            x, y = self.origin[0] + (col + 0.5) * s.cell, self.origin[1] + (row + 0.5) * s.cell
            chosen = [float(yaws[best_yaw[row, col]])]
            out.append(PlaceCandidate(x=x, y=y, yaw=chosen[0], score=value))
            if s.headings_per_place > 1:
                per_heading = self.heading_scores(row, col, kernels[0], kernels[1])
                for k in torch.argsort(per_heading, descending=True).tolist():
                    if len(chosen) >= s.headings_per_place or len(out) >= s.candidates:
                        break
                    yaw, score = float(yaws[k]), float(per_heading[k])
                    if score < s.heading_ratio * value:
                        break
                    if all(abs(math.remainder(yaw - c, 2 * math.pi)) >= min_gap for c in chosen):
                        chosen.append(yaw)
                        out.append(PlaceCandidate(x=x, y=y, yaw=yaw, score=score))
            scores[max(0, row - separation):row + separation + 1, max(0, col - separation):col + separation + 1] = -math.inf
        return out
