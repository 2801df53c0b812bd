"""Synthetic scenes and ray-cast LiDAR models with exact ground truth (demos, tests)."""
from .scenes import (LABELS, RayHits, Scene, SurfaceMesh, box_mesh, cylinder_mesh, make_urban_scene,
                     rectangle_mesh, sphere_mesh, voxel_downsample_with_intensity)
from .sensors import SPINNING_PRESETS, SolidStateLidar, SpinningLidar, make_map, simulate_scan

__all__ = ["LABELS", "RayHits", "Scene", "SurfaceMesh", "box_mesh", "cylinder_mesh", "sphere_mesh",
           "rectangle_mesh", "make_urban_scene", "voxel_downsample_with_intensity",
           "SPINNING_PRESETS", "SpinningLidar", "SolidStateLidar", "simulate_scan", "make_map"]
