"""The frozen DINOv2 teacher of Stage 1 and the lifting of its features onto LiDAR points."""
