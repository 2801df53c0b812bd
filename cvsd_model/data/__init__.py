"""Data utilities: augmentations for training and benchmark variants (sparse / dropout scans)."""
from cvsd_model.data.augment import (
    beam_ids_from_elevation,
    elevation_deg,
    keep_every_nth_beam,
    point_dropout,
    random_point_dropout,
    random_rigid_view,
    random_yaw_offset,
)

__all__ = [
    "beam_ids_from_elevation",
    "elevation_deg",
    "keep_every_nth_beam",
    "point_dropout",
    "random_point_dropout",
    "random_rigid_view",
    "random_yaw_offset",
]
