"""Descriptor backends (FPFH via Open3D, the learned cvsd encoder)."""
from cvsd_model.descriptors.base import (  # noqa: F401
    DescriptorBackend,
    Descriptors,
    available_backends,
    make_backend,
    register_backend,
)
