"""ROS 2 shell around cvsd_model: PointCloud2 conversion, bag tooling and the registration node."""
