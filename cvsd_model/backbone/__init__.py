"""The PTv3 student backbone in pure PyTorch: serialization, sparse convolution, the network."""
from cvsd_model.backbone.ptv3 import BackboneOutput, PointTransformerV3, PTv3Config  # noqa: F401
from cvsd_model.backbone.voxelization import VoxelGrid, normalize_intensity, voxelize  # noqa: F401
