"""Synthetic scenes for the LiDAR simulator: triangle meshes with per-triangle reflectivity.

A :class:`Scene` is one merged triangle soup (vertices, triangles) with, per triangle, a
reflectivity in [0, 1] and a semantic label, plus an Open3D ``RaycastingScene`` built on first
use. Units are metres; z is up; the ground is the plane z = 0.

:func:`make_urban_scene` builds a seeded, deliberately irregular town: a street grid with
jittered offsets, curbed blocks filled with buildings of random footprint, height and yaw,
parked cars, street lights with reflective signs, trees and dashed lane markings. Nothing is
mirror- or rotation-symmetric, so registration against it is well posed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "LABELS",
    "SurfaceMesh",
    "Scene",
    "RayHits",
    "box_mesh",
    "cylinder_mesh",
    "sphere_mesh",
    "rectangle_mesh",
    "make_urban_scene",
    "voxel_downsample_with_intensity",
]

LABELS = ("ground", "sidewalk", "marking", "building", "car", "pole", "sign", "trunk", "canopy",
          "wall")
_LABEL_INDEX = {name: k for k, name in enumerate(LABELS)}


@dataclass
class SurfaceMesh:
    """One surface: a triangle mesh with a single reflectivity and semantic label."""

    vertices: np.ndarray  # (V, 3) float
    triangles: np.ndarray  # (T, 3) int
    reflectivity: float
    label: str

    def __post_init__(self) -> None:
        if not 0.0 <= self.reflectivity <= 1.0:
            raise ValueError(f"reflectivity must be in [0, 1], got {self.reflectivity}")
        if self.label not in _LABEL_INDEX:
            raise ValueError(f"unknown label {self.label!r}; expected one of {', '.join(LABELS)}")


# --------------------------------------------------------------------------------------------
# primitives
# --------------------------------------------------------------------------------------------
def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_mesh(center, size, yaw: float = 0.0, *, bottom: bool = False):
    """Box of ``size`` (dx, dy, dz) centred at ``center``, rotated by ``yaw`` about z.

    Faces wind outward. The bottom face is left out by default: boxes stand on the ground and
    a face hidden in it only costs triangles.
    """
    hx, hy, hz = (0.5 * float(v) for v in size)
    corners = np.array([[sx * hx, sy * hy, sz * hz]
                        for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
    # corner index = 4*(z>0) + 2*(y>0) + (x>0)
    faces = [(4, 5, 7), (4, 7, 6),  # top (+z)
             (0, 1, 5), (0, 5, 4),  # -y
             (2, 6, 7), (2, 7, 3),  # +y
             (0, 4, 6), (0, 6, 2),  # -x
             (1, 3, 7), (1, 7, 5)]  # +x
    if bottom:
        faces += [(0, 2, 3), (0, 3, 1)]
    vertices = corners @ _yaw_matrix(yaw).T + np.asarray(center, dtype=float)
    return vertices, np.array(faces, dtype=np.int64)


def cylinder_mesh(base_center, radius: float, height: float, segments: int = 12):
    """Vertical capped cylinder standing on ``base_center`` (its bottom cap omitted)."""
    angles = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    bottom = np.column_stack([ring, np.zeros(segments)])
    top = np.column_stack([ring, np.full(segments, height)])
    vertices = np.vstack([bottom, top, [[0.0, 0.0, height]]]) + np.asarray(base_center, float)
    k = np.arange(segments)
    nxt = (k + 1) % segments
    sides = np.concatenate([np.stack([k, nxt, segments + nxt], 1),
                            np.stack([k, segments + nxt, segments + k], 1)])
    cap = np.stack([np.full(segments, 2 * segments), segments + k, segments + nxt], 1)
    return vertices, np.concatenate([sides, cap]).astype(np.int64)


def sphere_mesh(center, radius: float, rings: int = 8, segments: int = 12):
    """UV sphere (``rings`` latitude bands, ``segments`` longitude slices)."""
    vertices = [[0.0, 0.0, radius]]
    for r in range(1, rings):
        polar = math.pi * r / rings
        for s in range(segments):
            az = 2 * math.pi * s / segments
            vertices.append([radius * math.sin(polar) * math.cos(az),
                             radius * math.sin(polar) * math.sin(az), radius * math.cos(polar)])
    vertices.append([0.0, 0.0, -radius])
    south = len(vertices) - 1
    triangles = []
    for s in range(segments):
        triangles.append((0, 1 + s, 1 + (s + 1) % segments))
    for r in range(rings - 2):
        a0, b0 = 1 + r * segments, 1 + (r + 1) * segments
        for s in range(segments):
            s1 = (s + 1) % segments
            triangles += [(a0 + s, b0 + s, b0 + s1), (a0 + s, b0 + s1, a0 + s1)]
    last = 1 + (rings - 2) * segments
    for s in range(segments):
        triangles.append((south, last + (s + 1) % segments, last + s))
    return np.asarray(vertices) + np.asarray(center, float), np.array(triangles, dtype=np.int64)


def rectangle_mesh(corner, edge_u, edge_v):
    """Planar rectangle spanned by two edge vectors from ``corner`` (normal = u x v)."""
    p0 = np.asarray(corner, float)
    u, v = np.asarray(edge_u, float), np.asarray(edge_v, float)
    vertices = np.stack([p0, p0 + u, p0 + u + v, p0 + v])
    return vertices, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


# --------------------------------------------------------------------------------------------
# scene
# --------------------------------------------------------------------------------------------
@dataclass
class RayHits:
    """First hits of a batch of rays; rays that miss have ``range = inf`` and ``triangle = -1``."""

    range: np.ndarray  # (R,) float32, metres along unit directions
    triangle: np.ndarray  # (R,) int64
    normal: np.ndarray  # (R, 3) float32, unit normal of the hit triangle (winding side)

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


@dataclass
class Scene:
    """Merged triangle mesh with per-triangle reflectivity and label, ray-castable."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) int64
    triangle_reflectivity: np.ndarray  # (T,) float32
    triangle_label: np.ndarray  # (T,) int16, index into LABELS
    # Street centre-line segments (x0, y0, x1, y1) and the half width kept free of objects;
    # used to draw collision-free sensor poses. Empty for hand-built scenes.
    street_segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    lane_half_width_m: float = 0.0
    _raycaster: object = field(default=None, init=False, repr=False)

    @classmethod
    def from_meshes(cls, meshes, *, street_segments=None, lane_half_width_m: float = 0.0) -> "Scene":
        """Merge :class:`SurfaceMesh` parts into one scene."""
        meshes = list(meshes)
        if not meshes:
            raise ValueError("a scene needs at least one mesh")
        vertices, triangles, reflectivity, labels = [], [], [], []
        offset = 0
        for mesh in meshes:
            v = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
            t = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
            if t.size and (t.min() < 0 or t.max() >= len(v)):
                raise ValueError(f"mesh {mesh.label!r} has triangle indices outside its vertices")
            vertices.append(v)
            triangles.append(t + offset)
            reflectivity.append(np.full(len(t), mesh.reflectivity, dtype=np.float32))
            labels.append(np.full(len(t), _LABEL_INDEX[mesh.label], dtype=np.int16))
            offset += len(v)
        segments = np.zeros((0, 4)) if street_segments is None else np.asarray(street_segments, float)
        return cls(np.concatenate(vertices).astype(np.float32), np.concatenate(triangles),
                   np.concatenate(reflectivity), np.concatenate(labels),
                   segments.reshape(-1, 4), float(lane_half_width_m))

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def _scene(self):
        if self._raycaster is None:
            import open3d as o3d  # deferred: Open3D takes seconds to import

            raycaster = o3d.t.geometry.RaycastingScene()
            raycaster.add_triangles(o3d.core.Tensor(np.ascontiguousarray(self.vertices, np.float32)),
                                    o3d.core.Tensor(np.ascontiguousarray(self.triangles, np.uint32)))
            self._raycaster = raycaster
        return self._raycaster

    def raycast(self, origins, directions, num_threads: int = 0) -> RayHits:
        """First hit of each ray; ``directions`` must be unit vectors (ranges are in metres)."""
        import open3d as o3d

        directions = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float32), directions.shape)
        rays = np.ascontiguousarray(np.concatenate([origins, directions], axis=1))
        result = self._scene().cast_rays(o3d.core.Tensor(rays), nthreads=num_threads)
        t_hit = result["t_hit"].numpy()
        primitive = result["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t_hit)
        primitive[~hit] = -1
        return RayHits(t_hit.astype(np.float32), primitive,
                       result["primitive_normals"].numpy().astype(np.float32))

    def distance_to_surface(self, points, num_threads: int = 0) -> np.ndarray:
        """Unsigned distance (m) from each query point to the nearest scene surface."""
        import open3d as o3d

        query = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3])
        return self._scene().compute_distance(o3d.core.Tensor(query), nthreads=num_threads).numpy()

    def triangle_areas(self) -> np.ndarray:
        a, b, c = (self.vertices[self.triangles[:, k]].astype(np.float64) for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def as_point_cloud(self, voxel_size: float = 0.2, seed: int = 0,
                       samples_per_voxel_face: float = 2.0) -> np.ndarray:
        """Dense world-frame cloud of every surface (N, 4): x, y, z, reflectivity.

        Area-uniform samples, then one averaged point per voxel. This is the "CAD / survey map"
        view: it includes faces no street-level sensor sees (roofs); :func:`make_map` gives the
        sensor-visible map instead.
        """
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        rng = np.random.default_rng(seed)
        areas = self.triangle_areas()
        count = int(math.ceil(areas.sum() * samples_per_voxel_face / voxel_size ** 2))
        chosen = rng.choice(len(areas), size=count, p=areas / areas.sum())
        u, v = rng.random(count), rng.random(count)
        flip = u + v > 1.0  # fold the unit square onto the triangle for uniform barycentrics
        u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
        a, b, c = (self.vertices[self.triangles[chosen, k]] for k in range(3))
        points = a + u[:, None].astype(np.float32) * (b - a) + v[:, None].astype(np.float32) * (c - a)
        cloud = np.column_stack([points, self.triangle_reflectivity[chosen]])
        return voxel_downsample_with_intensity(cloud, voxel_size)

    def random_sensor_poses(self, count: int, seed: int = 0, height_m: float = 1.8,
                            yaw_std_deg: float = 10.0, edge_margin_m: float = 20.0) -> np.ndarray:
        """``count`` sensor poses (count, 4, 4) T_world_sensor on free street lanes.

        The heading follows the street (either direction) with Gaussian jitter. Poses keep
        ``edge_margin_m`` from the ends of the streets (the scene edge), where half of a scan
        would see nothing.
        """
        if len(self.street_segments) == 0:
            raise ValueError("this scene has no street segments to place sensors on")
        rng = np.random.default_rng(seed)
        seg = self.street_segments
        lengths = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
        poses = np.tile(np.eye(4), (count, 1, 1))
        for k in range(count):
            x0, y0, x1, y1 = seg[rng.choice(len(seg), p=lengths / lengths.sum())]
            heading = math.atan2(y1 - y0, x1 - x0)
            margin = min(0.45, edge_margin_m / max(float(np.hypot(x1 - x0, y1 - y0)), 1e-9))
            along = rng.uniform(margin, 1.0 - margin)
            lateral = rng.uniform(-self.lane_half_width_m, self.lane_half_width_m)
            x = x0 + along * (x1 - x0) - lateral * math.sin(heading)
            y = y0 + along * (y1 - y0) + lateral * math.cos(heading)
            yaw = heading + (math.pi if rng.random() < 0.5 else 0.0) \
                + math.radians(rng.normal(0.0, yaw_std_deg))
            poses[k, :3, :3] = _yaw_matrix(yaw)
            poses[k, :3, 3] = (x, y, height_m)
        return poses


def voxel_downsample_with_intensity(cloud: np.ndarray, voxel_size: float) -> np.ndarray:
    """Average all rows (x, y, z, intensity) that share a voxel; returns (M, 4) float32."""
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    cloud = np.asarray(cloud, dtype=np.float64)
    if len(cloud) == 0:
        return np.zeros((0, cloud.shape[1] if cloud.ndim == 2 else 4), dtype=np.float32)
    keys = np.floor(cloud[:, :3] / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0 ** 62:
        # one integer per voxel sorts far faster than unique rows
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), cloud.shape[1]))
    for column in range(cloud.shape[1]):
        sums[:, column] = np.bincount(inverse, weights=cloud[:, column], minlength=len(counts))
    return (sums / counts[:, None]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# procedural town
# --------------------------------------------------------------------------------------------
def _rect_corners(cx, cy, w, d, yaw) -> np.ndarray:
    half = np.array([[-w, -d], [w, -d], [w, d], [-w, d]]) * 0.5
    c, s = math.cos(yaw), math.sin(yaw)
    return half @ np.array([[c, s], [-s, c]]) + (cx, cy)


def _rects_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test for two convex quads (4 x 2 corners), with a clearance margin."""
    for quad in (a, b):
        for k in range(4):
            edge = quad[(k + 1) % 4] - quad[k]
            axis = np.array([-edge[1], edge[0]]) / (np.hypot(*edge) + 1e-12)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


def _place_buildings(rng, x0: float, y0: float, x1: float, y1: float):
    """Footprints (cx, cy, w, d, height, yaw) inside the block interior [x0, x1] x [y0, y1].

    Buildings first line the four block edges (street canyons), with random frontage, depth,
    setback and gaps; a few free-standing ones at arbitrary angles then fill the courtyard.
    Candidates that leave the block or come within 0.3 m of a placed one are dropped.
    """
    placed: list[np.ndarray] = []
    out = []
    block_yaw = math.radians(rng.normal(0.0, 2.0))

    def try_place(cx, cy, w, d, yaw) -> bool:
        quad = _rect_corners(cx, cy, w, d, yaw)
        # A rotated footprint pokes past the block edge at its corners: push it back inside.
        shift = np.array([max(0.0, x0 - quad[:, 0].min()) - max(0.0, quad[:, 0].max() - x1),
                          max(0.0, y0 - quad[:, 1].min()) - max(0.0, quad[:, 1].max() - y1)])
        quad = quad + shift
        cx, cy = cx + shift[0], cy + shift[1]
        if (quad[:, 0].min() < x0 - 1e-9 or quad[:, 0].max() > x1 + 1e-9
                or quad[:, 1].min() < y0 - 1e-9 or quad[:, 1].max() > y1 + 1e-9):
            return False
        if any(_rects_overlap(quad, other, 0.3) for other in placed):
            return False
        placed.append(quad)
        height = float(np.exp(rng.uniform(math.log(4.0), math.log(30.0))))
        out.append((cx, cy, w, d, height, yaw))
        return True

    width, depth_room = x1 - x0, y1 - y0
    # Edges: 0 = south (y0), 1 = north (y1), 2 = west (x0), 3 = east (x1).
    for edge in range(4):
        along_len = width if edge < 2 else depth_room
        across_len = depth_room if edge < 2 else width
        t = rng.uniform(0.0, 4.0)
        while t < along_len - 4.0:
            frontage = min(rng.uniform(6.0, 16.0), along_len - t)
            # Narrow blocks get one row of buildings through their whole depth.
            depth_limit = across_len - 0.5 if across_len < 16.0 else across_len / 2 - 0.5
            depth = min(rng.uniform(6.0, 14.0), depth_limit)
            if frontage < 4.0 or depth < 4.0:
                break
            setback = rng.uniform(0.0, 2.0)
            yaw = block_yaw + math.radians(rng.normal(0.0, 4.0))
            centre_along = t + frontage / 2
            centre_across = setback + depth / 2
            if edge == 0:
                cx, cy, w, d = x0 + centre_along, y0 + centre_across, frontage, depth
            elif edge == 1:
                cx, cy, w, d = x0 + centre_along, y1 - centre_across, frontage, depth
            elif edge == 2:
                cx, cy, w, d = x0 + centre_across, y0 + centre_along, depth, frontage
            else:
                cx, cy, w, d = x1 - centre_across, y0 + centre_along, depth, frontage
            if not try_place(cx, cy, w, d, yaw):
                t += 2.0  # blocked (usually by a corner building): slide along and retry
                continue
            # near-continuous frontage (0.5 m passages) or a proper gap between buildings
            t += frontage + (0.5 if rng.random() < 0.4 else rng.uniform(1.5, 8.0))
    for _ in range(12):
        w, d = rng.uniform(4.0, 12.0), rng.uniform(4.0, 12.0)
        if w >= width or d >= depth_room:
            continue
        try_place(rng.uniform(x0 + w / 2, x1 - w / 2), rng.uniform(y0 + d / 2, y1 - d / 2), w, d,
                  rng.uniform(-math.pi / 2, math.pi / 2))
    return out


def make_urban_scene(seed: int = 0, size_m: float = 120.0, *, block_pitch_m: float = 40.0,
                     street_width_m: float = 12.0, sidewalk_width_m: float = 3.0,
                     park_probability: float = 0.15, cars_per_100m: float = 6.0) -> Scene:
    """A seeded procedural town of ``size_m`` x ``size_m`` centred on the origin.

    Streets run along x and y on a jittered grid (pitch ``block_pitch_m``); cars park at the
    curbs (about ``cars_per_100m`` per side, none in intersections), and the lanes within
    ``street_width_m / 2 - 3.5`` m of each centre line stay free for
    :meth:`Scene.random_sensor_poses`. Blocks too narrow for buildings (< 5 m inside the
    sidewalks, typically at the scene rim) carry only sidewalk and street furniture.
    Reflectivities: asphalt 0.08-0.15,
    concrete sidewalks 0.3-0.4, lane paint 0.8, facades 0.2-0.7 per building, car paint
    0.1-0.9, poles 0.5, retro-reflective signs 0.95, bark 0.25, foliage 0.35-0.5.
    """
    if size_m < 30.0:
        raise ValueError(f"size_m must be at least 30 m, got {size_m}")
    rng = np.random.default_rng(seed)
    half = size_m / 2.0
    half_street = street_width_m / 2.0
    meshes: list[SurfaceMesh] = []

    def add(mesh, reflectivity, label):
        vertices, triangles = mesh
        meshes.append(SurfaceMesh(vertices, triangles, float(np.clip(reflectivity, 0, 1)), label))


    # Street centre lines: a grid whose lines are jittered so no two layouts (or axes) match.
    def street_lines() -> np.ndarray:
        count = max(1, int(size_m // block_pitch_m))
        lines = (np.arange(count) - (count - 1) / 2.0) * block_pitch_m
        lines = lines + rng.uniform(-0.15, 0.15, size=count) * block_pitch_m
        return np.clip(lines, -half + half_street + 4.0, half - half_street - 4.0)

    xs, ys = np.sort(street_lines()), np.sort(street_lines())  # x = const lines, y = const lines
    segments = [(x, -half, x, half) for x in xs] + [(-half, y, half, y) for y in ys]

    # Asphalt only where the streets are: the blocks' curbed slabs cover the rest, so the
    # dense "survey" cloud holds no hidden ground under them.
    asphalt = rng.uniform(0.08, 0.15)
    for x in xs:
        add(rectangle_mesh((x - half_street, -half, 0.0), (street_width_m, 0, 0), (0, size_m, 0)),
            asphalt, "ground")
    for y in ys:
        add(rectangle_mesh((-half, y - half_street, 0.0), (size_m, 0, 0), (0, street_width_m, 0)),
            asphalt, "ground")

    def crossings(x0, y0, x1, y1) -> np.ndarray:
        """Distances along a street (from its start) to the centres of the streets it crosses."""
        return (ys - y0) if x0 == x1 else (xs - x0)

    def in_intersection(t: float, t_cross: np.ndarray, clearance: float) -> bool:
        return bool(np.any(np.abs(t - t_cross) < half_street + clearance))

    # Dashed lane markings along every centre line (slightly above the asphalt).
    for x0, y0, x1, y1 in segments:
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        phase = rng.uniform(0, 9.0)
        t_cross = crossings(x0, y0, x1, y1)
        for start in np.arange(phase, length - 3.0, 9.0):
            if in_intersection(start + 1.5, t_cross, 1.5):
                continue
            corner = (x0 + ux * start + uy * 0.075, y0 + uy * start - ux * 0.075, 0.005)
            add(rectangle_mesh(corner, (ux * 3.0, uy * 3.0, 0), (-uy * 0.15, ux * 0.15, 0)),
                0.8, "marking")

    # Blocks are the rectangles between streets (and the scene edge).
    def intervals(lines):
        edges = [-half] + [v for c in lines for v in (c - half_street, c + half_street)] + [half]
        # every gap gets a slab, however narrow, so the ground has no holes
        return [(edges[k], edges[k + 1]) for k in range(0, len(edges), 2)
                if edges[k + 1] - edges[k] > 1e-6]

    poles_and_trees: list[tuple[float, float]] = []
    for bx0, bx1 in intervals(xs):
        for by0, by1 in intervals(ys):
            # Curbed block slab (sidewalk everywhere the block is not built on).
            add(box_mesh(((bx0 + bx1) / 2, (by0 + by1) / 2, 0.075), (bx1 - bx0, by1 - by0, 0.15)),
                rng.uniform(0.3, 0.4), "sidewalk")
            # Street furniture on the sidewalk ring of the block.
            for edge in range(4):
                if edge < 2:
                    y = by0 + 1.0 if edge == 0 else by1 - 1.0
                    length, make = bx1 - bx0, (lambda t, y=y: (bx0 + t, y))
                else:
                    x = bx0 + 1.0 if edge == 2 else bx1 - 1.0
                    length, make = by1 - by0, (lambda t, x=x: (x, by0 + t))
                for t in np.arange(rng.uniform(2, 12), length - 2, rng.uniform(12, 25)):
                    poles_and_trees.append(make(t + rng.normal(0, 1.0)))
            ix0, ix1 = bx0 + sidewalk_width_m, bx1 - sidewalk_width_m
            iy0, iy1 = by0 + sidewalk_width_m, by1 - sidewalk_width_m
            if ix1 - ix0 < 5.0 or iy1 - iy0 < 5.0:  # too narrow for a building
                continue
            is_park = rng.random() < park_probability
            if is_park:
                for _ in range(int(rng.integers(4, 12))):
                    poles_and_trees.append((rng.uniform(ix0, ix1), rng.uniform(iy0, iy1)))
                # A low wall closes one side of the park.
                add(box_mesh(((ix0 + ix1) / 2, iy0 + 0.2, 0.6), (ix1 - ix0, 0.4, 1.2)),
                    rng.uniform(0.3, 0.6), "wall")
                continue
            for cx, cy, w, d, height, yaw in _place_buildings(rng, ix0, iy0, ix1, iy1):
                facade = rng.uniform(0.2, 0.7)
                add(box_mesh((cx, cy, height / 2), (w, d, height), yaw), facade, "building")
    for px, py in poles_and_trees:
        if rng.random() < 0.4:  # street light with a sign plate at a random height and side
            height = rng.uniform(5.0, 9.0)
            add(cylinder_mesh((px, py, 0.0), rng.uniform(0.08, 0.15), height, 10), 0.5, "pole")
            yaw = rng.uniform(0, 2 * math.pi)
            add(box_mesh((px + 0.25 * math.cos(yaw), py + 0.25 * math.sin(yaw),
                          rng.uniform(2.0, 3.0)), (0.05, 0.7, 0.5), yaw, bottom=True),
                0.95, "sign")
        else:
            trunk_h, canopy_r = rng.uniform(1.8, 4.0), rng.uniform(1.2, 3.2)
            add(cylinder_mesh((px, py, 0.0), rng.uniform(0.12, 0.3), trunk_h + canopy_r, 8),
                0.25, "trunk")
            add(sphere_mesh((px, py, trunk_h + canopy_r * 0.8), canopy_r, 6, 10),
                rng.uniform(0.35, 0.5), "canopy")

    # Parked cars along both curbs of every street, gaps at random.
    for x0, y0, x1, y1 in segments:
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        heading = math.atan2(uy, ux)
        t_cross = crossings(x0, y0, x1, y1)
        for side in (-1.0, 1.0):
            t = rng.uniform(0, 8)
            while t < length - 5:
                # no parking inside (or right next to) a crossing street
                # a slot every ~7.25 m; this probability gives ~cars_per_100m per side
                if (rng.random() < cars_per_100m * 7.25 / 100.0
                        and not in_intersection(t, t_cross, 4.0)):
                    offset = side * (half_street - 1.3)
                    cx, cy = x0 + ux * t - uy * offset, y0 + uy * t + ux * offset
                    yaw = heading + math.radians(rng.normal(0, 3))
                    car_l, car_w = rng.uniform(3.8, 5.0), rng.uniform(1.7, 2.0)
                    paint = rng.uniform(0.1, 0.9)
                    add(box_mesh((cx, cy, 0.65), (car_l, car_w, 0.8), yaw, bottom=True), paint, "car")
                    add(box_mesh((cx - 0.2 * car_l * math.cos(yaw), cy - 0.2 * car_l * math.sin(yaw),
                                  1.3), (car_l * 0.5, car_w * 0.9, 0.5), yaw), paint, "car")
                t += rng.uniform(5.5, 9.0)

    # parked cars occupy 0.3 .. 2.3 m from the curb; 1.2 m more keeps the sensor clear of them
    return Scene.from_meshes(meshes, street_segments=segments, lane_half_width_m=half_street - 3.5)
