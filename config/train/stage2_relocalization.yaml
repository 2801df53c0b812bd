# The relocalization recipe of Stage 2 (beyond the paper): a relocalizer meets any heading
# against its map, so the query is rotated by a uniform yaw in [-180, 180] deg and a small
# roll / pitch. Partial: merged over config/train/stage2.yaml.
variant: relocalization
augment:
  query_yaw_deg: 180.0
  query_tilt_deg: 5.0
