"""cvsd_model: CVSD-Reg global LiDAR registration in PyTorch (no ROS imports)."""

__version__ = "0.1.0"
