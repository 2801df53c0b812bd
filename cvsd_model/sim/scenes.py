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
import torch

from cvsd_model.sampling import voxel_downsample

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
          "wall", "furniture")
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
    means, _ = voxel_downsample(torch.from_numpy(cloud), voxel_size)
    return means.numpy().astype(np.float32)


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


class _Parts:
    """Primitives grouped by (label, reflectivity); one SurfaceMesh per group keeps merging cheap."""

    def __init__(self):
        self.groups: dict = {}

    def add(self, mesh, reflectivity, label) -> None:
        vertices, triangles = mesh
        key = (label, float(np.clip(reflectivity, 0.0, 1.0)))
        group = self.groups.setdefault(key, [[], [], 0])
        group[0].append(np.asarray(vertices, dtype=np.float64))
        group[1].append(np.asarray(triangles, dtype=np.int64) + group[2])
        group[2] += len(vertices)

    def meshes(self) -> list:
        return [SurfaceMesh(np.concatenate(v), np.concatenate(t), refl, label)
                for (label, refl), (v, t, _) in self.groups.items()]


def _terrain(rng, amplitude: float):
    """Gentle rolling ground h(x, y): a few long plane waves, |h| <= amplitude."""
    count = 4
    weights = rng.dirichlet(np.ones(count)) * amplitude
    wavenumber = 2 * math.pi / rng.uniform(25.0, 70.0, count)
    direction = rng.uniform(0.0, 2 * math.pi, count)
    phase = rng.uniform(0.0, 2 * math.pi, count)
    kx, ky = wavenumber * np.cos(direction), wavenumber * np.sin(direction)

    def height(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        return np.sum(weights * np.sin(np.multiply.outer(x, kx) + np.multiply.outer(y, ky) + phase),
                      axis=-1)
    return height


def _terrain_patch(corners, height, z_offset: float, cell: float = 2.5):
    """Quad (4 x 2, counter-clockwise) draped on the terrain as a bilinear grid of triangles."""
    c0, c1, c2, c3 = (np.asarray(c, float) for c in corners)
    nu = max(1, int(math.ceil(max(np.hypot(*(c1 - c0)), np.hypot(*(c2 - c3))) / cell)))
    nv = max(1, int(math.ceil(max(np.hypot(*(c3 - c0)), np.hypot(*(c2 - c1))) / cell)))
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="xy")
    u, v = u.ravel()[:, None], v.ravel()[:, None]
    xy = (1 - u) * (1 - v) * c0 + u * (1 - v) * c1 + u * v * c2 + (1 - u) * v * c3
    vertices = np.column_stack([xy, height(xy[:, 0], xy[:, 1]) + z_offset])
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="xy")
    a = (j * (nu + 1) + i).ravel()
    b, c, d = a + 1, a + nu + 2, a + nu + 1
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, triangles


def _curb_strip(p0, p1, height, bottom: float, top: float, cell: float = 2.5):
    """Vertical strip following the terrain between z = h + bottom and h + top along p0 -> p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(1, int(math.ceil(np.hypot(*(p1 - p0)) / cell)))
    xy = p0 + np.linspace(0, 1, n + 1)[:, None] * (p1 - p0)
    h = height(xy[:, 0], xy[:, 1])
    vertices = np.vstack([np.column_stack([xy, h + bottom]), np.column_stack([xy, h + top])])
    k = np.arange(n)
    triangles = np.concatenate([np.stack([k, k + 1, n + 2 + k], 1), np.stack([k, n + 2 + k, n + 1 + k], 1)])
    return vertices, triangles


def _blob_mesh(rng, center, radii, noise: float = 0.2, rings: int = 4, segments: int = 7):
    """A lumpy ellipsoid: a coarse UV sphere scaled per axis with radial noise on every vertex."""
    vertices, triangles = sphere_mesh((0.0, 0.0, 0.0), 1.0, rings, segments)
    vertices = vertices * (1.0 + rng.uniform(-noise, noise, (len(vertices), 1)))
    return vertices * np.asarray(radii, float) + np.asarray(center, float), triangles


def _cone_mesh(base_center, radius: float, height: float, segments: int = 8):
    """Cone standing on ``base_center`` with its bottom disc (visible from below)."""
    angles = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(segments)])
    vertices = np.vstack([ring, [[0.0, 0.0, height], [0.0, 0.0, 0.0]]]) + np.asarray(base_center, float)
    k = np.arange(segments)
    nxt = (k + 1) % segments
    triangles = np.concatenate([np.stack([k, nxt, np.full(segments, segments)], 1),
                                np.stack([np.full(segments, segments + 1), nxt, k], 1)])
    return vertices, triangles


def _gable_mesh(center, length: float, width: float, rise: float, yaw: float):
    """Pitched roof: ridge along the local x axis, eaves at ``center`` z."""
    hx, hy = length / 2, width / 2
    local = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0],
                      [-hx, 0, rise], [hx, 0, rise]], dtype=float)
    triangles = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [1, 2, 5], [3, 0, 4]])
    return local @ _yaw_matrix(yaw).T + np.asarray(center, float), triangles


def _lying_cylinder(center, radius: float, width: float, yaw: float, segments: int = 8):
    """Cylinder whose axis is horizontal, across the ``yaw`` direction (a wheel)."""
    vertices, triangles = cylinder_mesh((0.0, 0.0, -width / 2), radius, width, segments)
    vertices = vertices[:, [0, 2, 1]]  # axis z -> y
    triangles = triangles[:, [0, 2, 1]]
    return vertices @ _yaw_matrix(yaw).T + np.asarray(center, float), triangles


def _add_building(parts: _Parts, rng, cx, cy, w, d, height, yaw, base_z) -> None:
    """A building of footprint w x d (local x, y) with facade relief and a roof.

    Styles: recessed windows between piers and floor bands, stacked balconies, cornices with
    pilasters, a ground-floor arcade, or a plain wall with a shop awning; roofs get a
    set-back penthouse, plant boxes or (low buildings) a gable.
    """
    R = _yaw_matrix(yaw)
    origin = np.array([cx, cy, base_z])
    facade = rng.uniform(0.2, 0.7)

    def box(center, size, bottom=False):
        parts.add(box_mesh(R @ np.asarray(center, float) + origin, size, yaw, bottom=bottom),
                  facade, "building")

    def fbox(side, s0, s1, z0, z1, o0, o1, bottom=False):
        """Box on facade ``side`` (0: -y, 1: +x, 2: +y, 3: -x): along-facade [s0, s1],
        height [z0, z1], distance out of the footprint plane [o0, o1]."""
        sc, sl, zc, zl, oc, ol = (s0 + s1) / 2, s1 - s0, (z0 + z1) / 2, z1 - z0, (o0 + o1) / 2, o1 - o0
        if sl <= 1e-3 or zl <= 1e-3 or ol <= 1e-3:
            return
        if side == 0:
            box((sc, -d / 2 - oc, zc), (sl, ol, zl), bottom)
        elif side == 2:
            box((-sc, d / 2 + oc, zc), (sl, ol, zl), bottom)
        elif side == 1:
            box((w / 2 + oc, sc, zc), (ol, sl, zl), bottom)
        else:
            box((-w / 2 - oc, -sc, zc), (ol, sl, zl), bottom)

    floor_h = rng.uniform(2.9, 3.8)
    floors = max(1, int(height // floor_h))
    style = rng.choice(["reveal", "balcony", "ledge", "arcade", "plain"], p=[0.3, 0.2, 0.2, 0.15, 0.15])
    lengths = (w, d, w, d)
    if style == "reveal" and min(w, d) > 3.0:
        depth = rng.uniform(0.35, 0.7)
        box((0, 0, height / 2), (w - 2 * depth, d - 2 * depth, height))
        pitch, pier, sill, lintel = rng.uniform(2.2, 3.8), rng.uniform(0.4, 1.1), rng.uniform(0.7, 1.1), \
            rng.uniform(0.3, 0.7)
        band_out = 0.0 if rng.random() < 0.5 else -depth * rng.uniform(0.3, 0.6)
        for side in range(4):
            L = lengths[side]
            # irregular bays: each facade draws its own pier spacing
            cuts = [-L / 2]
            while cuts[-1] < L / 2 - 1.5 * pitch:
                cuts.append(cuts[-1] + pitch * rng.uniform(0.6, 1.5))
            cuts.append(L / 2)
            for s in cuts:
                fbox(side, max(-L / 2, s - pier / 2), min(L / 2, s + pier / 2), 0.0, height, -depth, 0.0)
            for f in range(1, floors):
                fbox(side, -L / 2, L / 2, f * floor_h - lintel, f * floor_h + sill, -depth, band_out)
            fbox(side, -L / 2, L / 2, max(floors * floor_h - lintel, height - 1.2), height, -depth, 0.0)
    elif style == "arcade" and d > 6.0 and height > 6.0:
        ground = rng.uniform(3.5, 5.0)
        recess = rng.uniform(1.5, 2.5)
        box((0, 0, (ground + height) / 2), (w, d, height - ground), bottom=True)
        box((0, recess / 2, ground / 2), (w, d - recess, ground))
        n = max(1, int(round(w / rng.uniform(3.0, 4.5))))
        for s in np.linspace(-w / 2 + 0.25, w / 2 - 0.25, n + 1):
            box((s, -d / 2 + 0.25, ground / 2), (0.45, 0.45, ground))
    else:
        box((0, 0, height / 2), (w, d, height))
        if style == "balcony":
            for side in range(4):
                L = lengths[side]
                for _ in range(int(rng.integers(0, max(1, int(L // 5)) + 1))):
                    bw, bd = rng.uniform(2.0, 4.0), rng.uniform(0.9, 1.6)
                    if bw > L - 1.0:
                        continue
                    s0 = rng.uniform(-L / 2 + 0.3, L / 2 - 0.3 - bw)
                    for f in range(1, floors):
                        if rng.random() < 0.85:
                            z = f * floor_h
                            fbox(side, s0, s0 + bw, z - 0.2, z, 0.0, bd, bottom=True)
                            fbox(side, s0, s0 + bw, z, z + 1.0, bd - 0.1, bd)
                            fbox(side, s0, s0 + 0.08, z, z + 1.0, 0.0, bd - 0.1)
                            fbox(side, s0 + bw - 0.08, s0 + bw, z, z + 1.0, 0.0, bd - 0.1)
        elif style == "ledge":
            out = rng.uniform(0.15, 0.4)
            every = int(rng.integers(1, 3))
            for side in range(4):
                L = lengths[side]
                for f in range(every, floors, every):
                    fbox(side, -L / 2 - out, L / 2 + out, f * floor_h - 0.15, f * floor_h + 0.15, 0.0, out,
                         bottom=True)
                fbox(side, -L / 2 - 0.5, L / 2 + 0.5, height - 0.6, height, 0.0, 0.5, bottom=True)
                s = -L / 2 + rng.uniform(0.5, 3.0)
                while s < L / 2 - 0.5:
                    fbox(side, s - 0.25, s + 0.25, 0.0, height - 0.6, 0.0, 0.25)
                    s += rng.uniform(2.0, 6.0)
        else:  # plain: a shop awning on some sides
            for side in range(4):
                if rng.random() < 0.5 and lengths[side] > 4.0:
                    L = lengths[side]
                    s0 = rng.uniform(-L / 2, 0.0)
                    s1 = min(L / 2, s0 + rng.uniform(3.0, L))
                    fbox(side, s0, s1, 2.8, 3.0, 0.0, rng.uniform(1.0, 1.8), bottom=True)
    # street level: plinth course, entrance steps, shop fascia (what a scanner sees most of)
    ground_out = depth if style == "reveal" and min(w, d) > 3.0 else 0.0
    for side in range(4):
        L = lengths[side]
        if L < 3.0:
            continue
        if rng.random() < 0.6:
            fbox(side, -L / 2, L / 2, -0.1, rng.uniform(0.4, 1.0), -ground_out, rng.uniform(0.08, 0.25))
        for _ in range(int(rng.integers(0, 3))):
            sw = rng.uniform(1.2, 2.5)
            s0 = rng.uniform(-L / 2, L / 2 - sw)
            out = rng.uniform(0.6, 1.5)
            fbox(side, s0, s0 + sw, -0.1, 0.3, -ground_out, out)
            fbox(side, s0 + 0.2, s0 + sw - 0.2, 0.3, 0.45, -ground_out, out - 0.35)
        if rng.random() < 0.4:
            s0 = rng.uniform(-L / 2, L / 2 - 2.0)
            s1 = min(L / 2, s0 + rng.uniform(2.0, 6.0))
            fbox(side, s0, s1, 2.7, 3.3, 0.0, rng.uniform(0.15, 0.4), bottom=True)
    # roof
    roof = rng.random()
    if height < 12.0 and roof < 0.4 and style != "reveal":
        if w >= d:
            parts.add(_gable_mesh(origin + R @ (0, 0, height), w + 0.4, d + 0.4, rng.uniform(1.5, 3.5), yaw),
                      facade * 0.8, "building")
        else:
            parts.add(_gable_mesh(origin + R @ (0, 0, height), d + 0.4, w + 0.4, rng.uniform(1.5, 3.5),
                                  yaw + math.pi / 2), facade * 0.8, "building")
    elif roof < 0.7 and min(w, d) > 8.0:  # set-back penthouse, off centre
        pw, pd = w * rng.uniform(0.4, 0.75), d * rng.uniform(0.4, 0.75)
        ox, oy = rng.uniform(-(w - pw) / 2, (w - pw) / 2), rng.uniform(-(d - pd) / 2, (d - pd) / 2)
        ph = rng.uniform(2.5, 4.5)
        box((ox, oy, height + ph / 2), (pw, pd, ph))
    else:
        for _ in range(int(rng.integers(0, 4))):
            uw, ud, uh = rng.uniform(1.0, 3.0), rng.uniform(1.0, 3.0), rng.uniform(0.8, 2.5)
            if uw < w - 1 and ud < d - 1:
                box((rng.uniform(-(w - uw) / 2, (w - uw) / 2), rng.uniform(-(d - ud) / 2, (d - ud) / 2),
                     height + uh / 2), (uw, ud, uh))


def _add_tree(parts: _Parts, rng, x, y, z, *, spread: float = 3.0) -> None:
    """Trunk plus an irregular canopy (lumpy ellipsoid blobs), or a conifer of stacked cones."""
    foliage = rng.uniform(0.35, 0.5)
    if rng.random() < 0.2:  # conifer
        trunk_h = rng.uniform(0.8, 1.8)
        radius = rng.uniform(1.2, min(2.6, spread))
        parts.add(cylinder_mesh((x, y, z), rng.uniform(0.12, 0.25), trunk_h + 1.0, 7), 0.25, "trunk")
        base = z + trunk_h
        for _ in range(int(rng.integers(2, 4))):
            h = radius * rng.uniform(1.4, 2.2)
            parts.add(_cone_mesh((x + rng.normal(0, 0.1), y + rng.normal(0, 0.1), base), radius, h, 8),
                      foliage, "canopy")
            base += h * rng.uniform(0.4, 0.6)
            radius *= rng.uniform(0.6, 0.8)
        return
    trunk_h = rng.uniform(2.3, 4.0)
    crown_r = rng.uniform(1.4, spread)
    crown_h = rng.uniform(2.0, 5.5)
    lean = rng.normal(0, 0.3, 2)
    parts.add(cylinder_mesh((x, y, z), rng.uniform(0.12, 0.3), trunk_h + 0.8, 7), 0.25, "trunk")
    for _ in range(int(rng.integers(3, 7))):
        r = rng.uniform(0.6, 1.0) * min(crown_r, 1.8) * np.array([1.0, rng.uniform(0.7, 1.3), rng.uniform(0.6, 1.1)])
        reach = max(0.0, crown_r - r[:2].max())
        angle = rng.uniform(0, 2 * math.pi)
        off = rng.uniform(0, reach)
        cz = z + trunk_h + r[2] * 0.7 + rng.uniform(0.0, max(0.0, crown_h - 2 * r[2]))
        parts.add(_blob_mesh(rng, (x + lean[0] + off * math.cos(angle), y + lean[1] + off * math.sin(angle), cz),
                             r), foliage, "canopy")


def _add_car(parts: _Parts, rng, cx, cy, z, heading) -> float:
    """A parked vehicle (small car, sedan, SUV, van or box truck) on wheels; returns its length."""
    kind = rng.choice(["small", "sedan", "suv", "van", "truck"], p=[0.25, 0.35, 0.2, 0.15, 0.05])
    length, width, body_h, cabin_h, cabin_frac, cabin_off = {
        "small": (rng.uniform(3.4, 4.0), rng.uniform(1.6, 1.75), 0.65, rng.uniform(0.5, 0.6), 0.6, -0.05),
        "sedan": (rng.uniform(4.3, 4.9), rng.uniform(1.75, 1.9), 0.7, rng.uniform(0.45, 0.55), 0.5, -0.05),
        "suv": (rng.uniform(4.4, 5.0), rng.uniform(1.85, 2.0), 0.9, rng.uniform(0.6, 0.75), 0.65, -0.1),
        "van": (rng.uniform(4.8, 5.6), rng.uniform(1.9, 2.0), 1.2, rng.uniform(0.7, 0.9), 0.75, -0.1),
        "truck": (rng.uniform(6.5, 8.0), 2.0, 1.0, rng.uniform(1.6, 2.2), 0.72, -0.12),
    }[kind]
    R = _yaw_matrix(heading)
    origin = np.array([cx, cy, z])
    paint = rng.uniform(0.1, 0.9)
    clearance = 0.3 if kind != "truck" else 0.45
    parts.add(box_mesh(origin + R @ (0, 0, clearance + body_h / 2), (length, width, body_h), heading,
                       bottom=True), paint, "car")
    cabin_l = length * cabin_frac
    parts.add(box_mesh(origin + R @ (length * cabin_off, 0, clearance + body_h + cabin_h / 2),
                       (cabin_l, width * (0.9 if kind != "truck" else 1.0), cabin_h), heading), paint, "car")
    wheel_r = 0.32 if kind != "truck" else 0.45
    for sx in (-0.33, 0.33):
        for sy in (-1, 1):
            parts.add(_lying_cylinder(origin + R @ (sx * length, sy * (width / 2 - 0.12), wheel_r), wheel_r,
                                      0.22, heading, 8), 0.05, "car")
    return length


def _add_furniture(parts: _Parts, rng, kind: str, x, y, z, facing: float) -> None:
    """One piece of street furniture at (x, y) on the ground z; ``facing`` is the street direction."""
    if kind == "light":
        height = rng.uniform(5.0, 9.0)
        parts.add(cylinder_mesh((x, y, z), rng.uniform(0.08, 0.15), height, 8), 0.5, "pole")
        arm = rng.uniform(1.0, 2.5)
        toward = facing - math.pi / 2  # over the street
        parts.add(box_mesh((x + arm / 2 * math.cos(toward), y + arm / 2 * math.sin(toward), z + height - 0.1),
                           (arm, 0.12, 0.12), toward, bottom=True), 0.5, "pole")
        parts.add(box_mesh((x + arm * math.cos(toward), y + arm * math.sin(toward), z + height - 0.25),
                           (0.6, 0.3, 0.2), toward, bottom=True), 0.6, "pole")
    elif kind == "sign":
        height = rng.uniform(2.2, 3.2)
        parts.add(cylinder_mesh((x, y, z), 0.04, height, 6), 0.5, "pole")
        yaw = facing + rng.choice([0.0, math.pi / 2, math.pi]) + rng.normal(0, 0.2)
        size = rng.uniform(0.5, 0.9)
        parts.add(box_mesh((x + 0.06 * math.cos(yaw + math.pi / 2), y + 0.06 * math.sin(yaw + math.pi / 2),
                            z + height - size / 2), (size, 0.05, size * rng.uniform(0.7, 1.4)), yaw,
                           bottom=True), 0.95, "sign")
    elif kind == "traffic_light":
        parts.add(cylinder_mesh((x, y, z), 0.1, 3.6, 8), 0.5, "pole")
        parts.add(box_mesh((x, y, z + 3.0), (0.35, 0.3, 1.0), facing + rng.normal(0, 0.05), bottom=True), 0.3,
                  "sign")
    elif kind == "bin":
        parts.add(cylinder_mesh((x, y, z), rng.uniform(0.25, 0.35), rng.uniform(0.8, 1.1), 8),
                  rng.uniform(0.2, 0.5), "furniture")
    elif kind == "bench":
        yaw = facing + rng.normal(0, 0.05)
        c, s = math.cos(yaw), math.sin(yaw)
        length = rng.uniform(1.5, 2.2)
        parts.add(box_mesh((x, y, z + 0.45), (length, 0.5, 0.08), yaw, bottom=True), 0.4, "furniture")
        parts.add(box_mesh((x - 0.25 * -s, y - 0.25 * c, z + 0.75), (length, 0.06, 0.45), yaw, bottom=True),
                  0.4, "furniture")
        for side in (-0.4, 0.4):
            parts.add(box_mesh((x + side * length * c, y + side * length * s, z + 0.2), (0.08, 0.5, 0.4), yaw),
                      0.4, "furniture")
    elif kind == "bollards":
        count = int(rng.integers(3, 7))
        gap = rng.uniform(1.0, 1.6)
        for k in range(count):
            t = (k - (count - 1) / 2) * gap
            parts.add(cylinder_mesh((x + t * math.cos(facing), y + t * math.sin(facing), z), 0.1,
                                    rng.uniform(0.8, 1.0), 8), 0.45, "furniture")
    elif kind == "hydrant":
        parts.add(cylinder_mesh((x, y, z), 0.15, 0.7, 8), 0.6, "furniture")
    elif kind == "column":  # advertising column
        parts.add(cylinder_mesh((x, y, z), rng.uniform(0.5, 0.7), rng.uniform(2.5, 3.2), 10), 0.55, "furniture")
    elif kind == "shelter":  # bus shelter: roof, back wall, one side wall
        c, s = math.cos(facing), math.sin(facing)
        length = rng.uniform(3.0, 5.0)
        parts.add(box_mesh((x, y, z + 2.5), (length, 1.6, 0.12), facing, bottom=True), 0.4, "furniture")
        parts.add(box_mesh((x - 0.7 * s, y + 0.7 * c, z + 1.25), (length, 0.08, 2.4), facing), 0.3, "furniture")
        parts.add(box_mesh((x + length / 2 * c, y + length / 2 * s, z + 1.25), (0.08, 1.4, 2.4), facing), 0.3,
                  "furniture")
    elif kind == "planter":
        size = rng.uniform(0.8, 1.5)
        parts.add(box_mesh((x, y, z + 0.3), (size, size, 0.6), facing), 0.35, "furniture")
        parts.add(_blob_mesh(rng, (x, y, z + 0.8), (size * 0.5, size * 0.5, rng.uniform(0.4, 0.8))),
                  rng.uniform(0.35, 0.5), "canopy")
    elif kind == "cabinet":  # utility box
        parts.add(box_mesh((x, y, z + 0.65), (rng.uniform(0.6, 1.2), 0.4, 1.3), facing + rng.normal(0, 0.1)), 0.5,
                  "furniture")


def _add_hedge(parts: _Parts, rng, p0, p1, height_fn, z_offset) -> None:
    """Hedge of uneven, staggered box sections from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.hypot(*(p1 - p0)))
    if length < 1.0:
        return
    u = (p1 - p0) / length
    yaw = math.atan2(u[1], u[0])
    foliage = rng.uniform(0.35, 0.5)
    t = 0.0
    while t < length - 0.5:
        seg = min(rng.uniform(1.5, 4.0), length - t)
        c = p0 + u * (t + seg / 2) + np.array([-u[1], u[0]]) * rng.normal(0, 0.1)
        h = rng.uniform(0.8, 1.7)
        parts.add(box_mesh((c[0], c[1], height_fn(*c) + z_offset + h / 2), (seg + 0.2, rng.uniform(0.6, 1.1), h),
                           yaw + rng.normal(0, 0.04)), foliage, "canopy")
        t += seg


def _add_fence(parts: _Parts, rng, p0, p1, height_fn, z_offset) -> None:
    """Post-and-rail fence from p0 to p1 (posts every ~2.2 m, two rails)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.hypot(*(p1 - p0)))
    if length < 1.0:
        return
    u = (p1 - p0) / length
    yaw = math.atan2(u[1], u[0])
    height = rng.uniform(1.0, 1.8)
    refl = rng.uniform(0.3, 0.6)
    n = max(1, int(round(length / rng.uniform(1.8, 2.6))))
    for k in range(n + 1):
        c = p0 + u * length * k / n
        parts.add(box_mesh((c[0], c[1], height_fn(*c) + z_offset + height / 2 - 0.1), (0.1, 0.1, height + 0.2),
                           yaw), refl, "wall")
    mid = (p0 + p1) / 2
    zmid = height_fn(*mid) + z_offset
    for rail in (height * 0.45, height - 0.05):
        parts.add(box_mesh((mid[0], mid[1], zmid + rail), (length, 0.06, 0.1), yaw, bottom=True), refl, "wall")


def _line_intersection(a, b) -> np.ndarray:
    """Point where lines n . p = c meet; a and b are (n, c)."""
    return np.linalg.solve(np.array([a[0], b[0]]), np.array([a[1], b[1]]))


def make_urban_scene(seed: int = 0, size_m: float = 120.0, *, block_pitch_m: float = 40.0,
                     street_width_m: float = 12.0, sidewalk_width_m: float = 3.0,
                     park_probability: float = 0.15, cars_per_100m: float = 6.0,
                     terrain_amplitude_m: float = 0.25) -> Scene:
    """A seeded procedural town of ``size_m`` x ``size_m`` centred on the origin.

    Two families of streets cross at jittered positions and slightly different angles (no
    right angles, no grid symmetry), each street with its own width (``street_width_m``
    -10 % .. +25 %). The ground rolls gently (``|z| <= terrain_amplitude_m``); blocks are curbed
    (0.15 m) sidewalk slabs. Blocks hold street-canyon buildings with facade relief (recessed
    windows, balconies, cornices and pilasters, arcades, awnings) and varied roofs
    (penthouses, plant, gables), or are parks (trees, hedges, fences, benches) or plazas
    (fountain, bollards, benches, planters). Sidewalks carry street lights with arms, signs,
    traffic lights at corners, bins, benches, bollards, hydrants, bus shelters, advertising
    columns, planters, utility cabinets and trees with irregular (lumpy multi-blob or conifer)
    crowns. Vehicles of five kinds park at the curbs (about ``cars_per_100m`` per side, none in
    intersections); the lanes within ``min(street width) / 2 - 3.5`` m of each centre line stay
    free for :meth:`Scene.random_sensor_poses`. Reflectivities: asphalt 0.08-0.15, concrete
    sidewalks 0.3-0.4, lane paint 0.8, facades 0.2-0.7 per building, car paint 0.1-0.9, poles
    0.5, retro-reflective signs 0.95, bark 0.25, foliage 0.35-0.5.
    """
    if size_m < 30.0:
        raise ValueError(f"size_m must be at least 30 m, got {size_m}")
    rng = np.random.default_rng(seed)
    half = size_m / 2.0
    curb = 0.15
    parts = _Parts()
    height = _terrain(rng, terrain_amplitude_m)

    # ---- street lines: family 0 runs roughly along y (x ~ const), family 1 roughly along x.
    count = max(1, int(size_m // block_pitch_m))
    families = []
    base_angle = [0.0, math.radians(rng.uniform(-8.0, 8.0))]
    for fam in range(2):
        for _ in range(200):
            offsets = (np.arange(count) - (count - 1) / 2.0) * block_pitch_m \
                + rng.uniform(-0.15, 0.15, size=count) * block_pitch_m
            angles = base_angle[fam] + np.radians(rng.uniform(-7.0, 7.0, size=count))
            widths = street_width_m * rng.uniform(0.9, 1.25, size=count)
            order = np.argsort(offsets)
            offsets, angles, widths = offsets[order], angles[order], widths[order]
            # positions where each centre line meets the two scene edges it runs between
            ends = offsets[:, None] + np.tan(angles)[:, None] * np.array([-half, half])[None, :]
            lim = half - widths[:, None] / 2 - 4.0
            ok = np.all(np.abs(ends) <= lim)
            if count > 1:
                gaps = np.diff(ends, axis=0) - (widths[1:, None] + widths[:-1, None]) / 2
                ok = ok and bool(np.all(gaps >= 14.0))
            if ok:
                break
        families.append((offsets, angles, widths))

    streets = []  # (normal, c, width, family)
    for fam, (offsets, angles, widths) in enumerate(families):
        for off, ang, wid in zip(offsets, angles, widths):
            if fam == 0:  # x = off + tan(ang) * y
                n = np.array([math.cos(ang), -math.sin(ang)])
                c = off * math.cos(ang)
            else:  # y = off + tan(ang) * x
                n = np.array([-math.sin(ang), math.cos(ang)])
                c = off * math.cos(ang)
            streets.append((n, c, wid, fam))
    boundary = {"W": (np.array([1.0, 0.0]), -half), "E": (np.array([1.0, 0.0]), half),
                "S": (np.array([0.0, 1.0]), -half), "N": (np.array([0.0, 1.0]), half)}
    segments = []
    for n, c, wid, fam in streets:
        a, b = (boundary["S"], boundary["N"]) if fam == 0 else (boundary["W"], boundary["E"])
        p0, p1 = _line_intersection((n, c), a), _line_intersection((n, c), b)
        segments.append((p0[0], p0[1], p1[0], p1[1]))
        # asphalt strip between the street's two edges
        lo, hi = (n, c - wid / 2), (n, c + wid / 2)
        quad = [_line_intersection(lo, a), _line_intersection(hi, a), _line_intersection(hi, b),
                _line_intersection(lo, b)]
        if fam == 1:
            quad = [quad[0], quad[3], quad[2], quad[1]]
        parts.add(_terrain_patch(quad, height, 0.0), rng.uniform(0.08, 0.15), "ground")
    segments = np.array(segments)
    half_streets = np.array([s[2] / 2 for s in streets])

    def crossings(k):
        """(distance along street k to each crossing street's centre, that street's half width)."""
        x0, y0, x1, y1 = segments[k]
        p0, u = np.array([x0, y0]), np.array([x1 - x0, y1 - y0]) / math.hypot(x1 - x0, y1 - y0)
        out = []
        for j, (n, c, wid, fam) in enumerate(streets):
            if fam != streets[k][3]:
                p = _line_intersection((streets[k][0], streets[k][1]), (n, c))
                sin = abs(float(n @ u))
                out.append((float((p - p0) @ u), wid / 2 / max(sin, 0.5)))
        return out

    def in_intersection(t, cross, clearance):
        return any(abs(t - tc) < hw + clearance for tc, hw in cross)

    # ---- lane markings: dashes along every centre line, a stop bar before each crossing
    for k, (x0, y0, x1, y1) in enumerate(segments):
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        cross = crossings(k)
        for start in np.arange(rng.uniform(0, 9.0), length - 3.0, 9.0):
            if in_intersection(start + 1.5, cross, 1.5):
                continue
            corner = np.array([x0 + ux * start + uy * 0.075, y0 + uy * start - ux * 0.075])
            quad = [corner, corner + (ux * 3, uy * 3), corner + (ux * 3 - uy * 0.15, uy * 3 + ux * 0.15),
                    corner + (-uy * 0.15, ux * 0.15)]
            parts.add(_terrain_patch(quad, height, 0.03, cell=10.0), 0.8, "marking")

    # ---- blocks: the convex quads between consecutive streets of each family
    def bands(fam):
        lines = sorted([s for s in streets if s[3] == fam], key=lambda s: s[1])
        lo_edge = boundary["W"] if fam == 0 else boundary["S"]
        hi_edge = boundary["E"] if fam == 0 else boundary["N"]
        cuts = [(lo_edge, True)]
        for n, c, wid, _ in lines:
            cuts += [((n, c - wid / 2), False), ((n, c + wid / 2), False)]
        cuts.append((hi_edge, True))
        return [(cuts[k], cuts[k + 1]) for k in range(0, len(cuts), 2)]

    poles_and_trees = []
    for (xlo, xlo_rim), (xhi, xhi_rim) in bands(0):
        for (ylo, ylo_rim), (yhi, yhi_rim) in bands(1):
            # half-planes n . p <= c in order S, E, N, W; corner k joins planes k-1 and k
            planes = [((-ylo[0]), -ylo[1]), (xhi[0], xhi[1]), (yhi[0], yhi[1]), ((-xlo[0]), -xlo[1])]
            rim = [ylo_rim, xhi_rim, yhi_rim, xlo_rim]

            def corners_of(planes_):
                return np.array([_line_intersection(planes_[k - 1], planes_[k]) for k in range(4)])

            def inset(by):
                return [(n, c - by) for n, c in planes]

            outer = corners_of(planes)
            # skip degenerate slivers
            if min(np.hypot(*(outer[(k + 1) % 4] - outer[k])) for k in range(4)) < 1.0:
                continue
            parts.add(_terrain_patch(outer, height, curb), rng.uniform(0.3, 0.4), "sidewalk")
            for k in range(4):
                if not rim[k]:
                    parts.add(_curb_strip(outer[k], outer[(k + 1) % 4], height, -0.05, curb), 0.35, "sidewalk")
            # street furniture along the curbs
            for k in range(4):
                if rim[k]:
                    continue
                a, b = outer[k], outer[(k + 1) % 4]
                length = float(np.hypot(*(b - a)))
                u = (b - a) / length
                inward = np.array([-u[1], u[0]])
                facing = math.atan2(u[1], u[0])
                t = rng.uniform(1.0, 6.0)
                while t < length - 1.0:
                    near_corner = t < 3.0 or t > length - 3.0
                    kind = "traffic_light" if near_corner and rng.random() < 0.5 else rng.choice(
                        ["tree", "light", "sign", "bin", "bench", "bollards", "hydrant", "column", "shelter",
                         "planter", "cabinet", "none"],
                        p=[0.3, 0.14, 0.1, 0.07, 0.07, 0.06, 0.04, 0.03, 0.03, 0.05, 0.04, 0.07])
                    depth = {"bench": 1.6, "shelter": 1.8, "planter": 1.4, "column": 1.3}.get(kind, 0.7)
                    p = a + u * t + inward * (depth + rng.normal(0, 0.1))
                    if kind == "tree":
                        poles_and_trees.append((p, "tree"))
                    elif kind != "none":
                        _add_furniture(parts, rng, kind, p[0], p[1], float(height(*p)) + curb, facing)
                    t += rng.uniform(3.0, 10.0)
            inner_planes = inset(sidewalk_width_m)
            inner = corners_of(inner_planes)
            edge_len = [float(np.hypot(*(inner[(k + 1) % 4] - inner[k]))) for k in range(4)]
            if min(edge_len) < 5.0 or not _convex_ccw(inner):
                continue
            kind = rng.random()
            if kind < park_probability:
                _fill_park(parts, rng, inner, height, curb, poles_and_trees)
            elif kind < park_probability + 0.1:
                _fill_plaza(parts, rng, inner, height, curb, poles_and_trees)
            else:
                _fill_block(parts, rng, inner, inner_planes, height, curb)

    for p, _ in poles_and_trees:
        _add_tree(parts, rng, p[0], p[1], float(height(*p)) + curb)

    # ---- parked vehicles along both curbs of every street, gaps at random
    for k, (x0, y0, x1, y1) in enumerate(segments):
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        heading = math.atan2(uy, ux)
        cross = crossings(k)
        hs = half_streets[k]
        for side in (-1.0, 1.0):
            t = rng.uniform(0, 8)
            while t < length - 5:
                # a slot every ~7.25 m; this probability gives ~cars_per_100m per side
                if rng.random() < cars_per_100m * 7.25 / 100.0 and not in_intersection(t, cross, 5.0):
                    offset = side * (hs - 1.3)
                    cx, cy = x0 + ux * t - uy * offset, y0 + uy * t + ux * offset
                    yaw = heading + math.radians(rng.normal(0, 1.5)) + (math.pi if rng.random() < 0.5 else 0.0)
                    _add_car(parts, rng, cx, cy, float(height(cx, cy)), yaw)
                t += rng.uniform(5.5, 9.0)

    # parked cars occupy 0.3 .. 2.3 m from the curb; 1.2 m more keeps the sensor clear of them
    return Scene.from_meshes(parts.meshes(), street_segments=segments,
                             lane_half_width_m=float(half_streets.min()) - 3.5)


def _convex_ccw(quad) -> bool:
    for k in range(4):
        a, b, c = quad[k], quad[(k + 1) % 4], quad[(k + 2) % 4]
        if (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) <= 0:
            return False
    return True


def _inside(planes, points, margin: float = 0.0) -> bool:
    points = np.atleast_2d(points)
    return all(bool(np.all(points @ n <= c - margin + 1e-9)) for n, c in planes)


def _random_point_in(rng, quad, planes, margin: float = 0.0):
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    for _ in range(50):
        p = rng.uniform(lo, hi)
        if _inside(planes, p, margin):
            return p
    return None


def _fill_block(parts: _Parts, rng, quad, planes, height, curb) -> None:
    """Buildings lining the four edges of the block interior (street canyons), then a few
    free-standing ones in the courtyard; garden walls or hedges close some gaps."""
    placed: list[np.ndarray] = []
    block_jitter = math.radians(rng.normal(0.0, 1.5))

    def try_place(cx, cy, w, d, yaw) -> bool:
        foot = _rect_corners(cx, cy, w, d, yaw)
        # A rotated footprint pokes past the block edges at its corners: push it back inside.
        for _ in range(3):
            for n, c in planes:
                excess = float((foot @ n).max() - c)
                if excess > 0:
                    foot = foot - n * excess
        cx, cy = foot.mean(axis=0)
        if not _inside(planes, foot):
            return False
        if any(_rects_overlap(foot, other, 0.3) for other in placed):
            return False
        placed.append(foot)
        h = float(np.exp(rng.uniform(math.log(4.0), math.log(30.0))))
        base = float(height(foot[:, 0], foot[:, 1]).min()) + curb - 0.1
        _add_building(parts, rng, cx, cy, w, d, h, yaw, base)
        return True

    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        along_len = float(np.hypot(*(b - a)))
        u = (b - a) / along_len
        v = np.array([-u[1], u[0]])  # into the block
        others = [quad[j] for j in range(4) if j not in (k, (k + 1) % 4)]
        across_len = min(float((p - a) @ v) for p in others)
        edge_yaw = math.atan2(u[1], u[0]) + block_jitter
        t = rng.uniform(0.0, 4.0)
        while t < along_len - 4.0:
            frontage = min(rng.uniform(6.0, 16.0), along_len - t)
            depth_limit = across_len - 0.5 if across_len < 16.0 else across_len / 2 - 0.5
            depth = min(rng.uniform(6.0, 14.0), depth_limit)
            if frontage < 4.0 or depth < 4.0:
                break
            setback = rng.uniform(0.0, 2.0)
            yaw = edge_yaw + math.radians(rng.normal(0.0, 3.0))
            centre = a + u * (t + frontage / 2) + v * (setback + depth / 2)
            if not try_place(centre[0], centre[1], frontage, depth, yaw):
                t += 2.0
                continue
            gap = 0.5 if rng.random() < 0.4 else rng.uniform(1.5, 8.0)
            if gap > 3.0 and rng.random() < 0.6:  # close the gap: garden wall, fence or hedge
                p0 = a + u * (t + frontage + 0.4) + v * 0.4
                p1 = a + u * (t + frontage + gap - 0.4) + v * 0.4
                if _inside(planes, np.array([p0, p1])):
                    choice = rng.random()
                    if choice < 0.35:
                        mid = (p0 + p1) / 2
                        wall_h = rng.uniform(0.8, 2.2)
                        parts.add(box_mesh((mid[0], mid[1], float(height(*mid)) + curb + wall_h / 2 - 0.1),
                                           (float(np.hypot(*(p1 - p0))), 0.3, wall_h + 0.2), math.atan2(u[1], u[0])),
                                  rng.uniform(0.3, 0.6), "wall")
                    elif choice < 0.7:
                        _add_fence(parts, rng, p0, p1, height, curb)
                    else:
                        _add_hedge(parts, rng, p0, p1, height, curb)
            t += frontage + gap
    for _ in range(8):
        w, d = rng.uniform(4.0, 12.0), rng.uniform(4.0, 12.0)
        p = _random_point_in(rng, quad, planes, margin=min(w, d) / 2)
        if p is not None:
            try_place(p[0], p[1], w, d, rng.uniform(-math.pi, math.pi))


def _fill_park(parts: _Parts, rng, quad, height, curb, trees) -> None:
    """Trees and bushes, a hedge or fence on some sides, benches along a path, a low wall."""
    planes = [(np.array([-(quad[(k + 1) % 4] - quad[k])[1], (quad[(k + 1) % 4] - quad[k])[0]]) * -1
               / np.hypot(*(quad[(k + 1) % 4] - quad[k])), 0.0) for k in range(4)]
    planes = [(n, float(n @ quad[k])) for k, (n, _) in enumerate(planes)]
    for _ in range(int(rng.integers(5, 14))):
        p = _random_point_in(rng, quad, planes, margin=1.0)
        if p is not None:
            trees.append((p, "tree"))
    for _ in range(int(rng.integers(3, 9))):
        p = _random_point_in(rng, quad, planes, margin=1.0)
        if p is not None:
            r = rng.uniform(0.5, 1.3)
            parts.add(_blob_mesh(rng, (p[0], p[1], float(height(*p)) + curb + r * 0.5),
                                 (r * rng.uniform(1.0, 2.0), r, r * rng.uniform(0.6, 1.0)), noise=0.25),
                      rng.uniform(0.35, 0.5), "canopy")
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        u = (b - a) / np.hypot(*(b - a))
        v = np.array([-u[1], u[0]])
        choice = rng.random()
        gate = rng.uniform(0.3, 0.7)
        length = float(np.hypot(*(b - a)))
        pieces = [(a + v * 0.3, a + u * (gate * length - 1.5) + v * 0.3),
                  (a + u * (gate * length + 1.5) + v * 0.3, b + v * 0.3)]
        for p0, p1 in pieces:
            if choice < 0.35:
                _add_hedge(parts, rng, p0, p1, height, curb)
            elif choice < 0.6:
                _add_fence(parts, rng, p0, p1, height, curb)
            elif choice < 0.75:
                mid = (p0 + p1) / 2
                parts.add(box_mesh((mid[0], mid[1], float(height(*mid)) + curb + 0.5),
                                   (float(np.hypot(*(p1 - p0))), 0.4, 1.2), math.atan2(u[1], u[0])),
                          rng.uniform(0.3, 0.6), "wall")
    centre = quad.mean(axis=0)
    for _ in range(int(rng.integers(1, 4))):
        p = centre + rng.normal(0, 2.0, 2)
        _add_furniture(parts, rng, "bench", p[0], p[1], float(height(*p)) + curb, rng.uniform(0, 2 * math.pi))


def _fill_plaza(parts: _Parts, rng, quad, height, curb, trees) -> None:
    """Open paved square: a fountain or sculpture, bollard rows, benches, planters, trees, a kiosk."""
    centre = quad.mean(axis=0) + rng.normal(0, 2.0, 2)
    z = float(height(*centre)) + curb
    if rng.random() < 0.6:
        r = rng.uniform(2.0, 4.0)
        parts.add(cylinder_mesh((centre[0], centre[1], z), r, 0.5, 20), 0.4, "furniture")
        parts.add(cylinder_mesh((centre[0], centre[1], z), rng.uniform(0.3, 0.6), rng.uniform(1.5, 3.0), 10),
                  0.45, "furniture")
    else:  # a stepped plinth with a sculpture
        size = rng.uniform(2.0, 4.0)
        yaw = rng.uniform(0, math.pi)
        for step in range(3):
            parts.add(box_mesh((centre[0], centre[1], z + 0.2 * step + 0.1), (size - 0.6 * step,) * 2 + (0.2,), yaw),
                      0.45, "furniture")
        parts.add(box_mesh((centre[0], centre[1], z + 0.6 + 1.0), (0.6, 0.8, 2.0), yaw + 0.4), 0.3, "furniture")
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        length = float(np.hypot(*(b - a)))
        u = (b - a) / length
        v = np.array([-u[1], u[0]])
        facing = math.atan2(u[1], u[0])
        t = rng.uniform(2.0, 6.0)
        while t < length - 2.0:
            p = a + u * t + v * rng.uniform(1.0, 4.0)
            kind = rng.choice(["bench", "planter", "bollards", "tree", "light", "bin", "none"],
                              p=[0.2, 0.15, 0.15, 0.2, 0.1, 0.1, 0.1])
            if kind == "tree":
                trees.append((p, "tree"))
            elif kind != "none":
                _add_furniture(parts, rng, kind, p[0], p[1], float(height(*p)) + curb, facing)
            t += rng.uniform(4.0, 9.0)
    if rng.random() < 0.7:  # kiosk
        p = quad[int(rng.integers(4))] * 0.7 + quad.mean(axis=0) * 0.3
        yaw = rng.uniform(0, math.pi)
        parts.add(box_mesh((p[0], p[1], float(height(*p)) + curb + 1.4), (rng.uniform(2.5, 4.0), 2.5, 2.8), yaw),
                  rng.uniform(0.3, 0.6), "building")
        parts.add(box_mesh((p[0], p[1], float(height(*p)) + curb + 2.9), (4.5, 3.5, 0.15), yaw, bottom=True),
                  0.4, "building")
