# Recipe for the classical FPFH backend: the keys here replace config/cvsd_reg.yaml's (the paper's
# recipe, which stays the default); every other key keeps the paper's value.
#   cvsd-register SOURCE TARGET --config config/fpfh_recipe.yaml
#   load_config("config/fpfh_recipe.yaml")
#   register_node: set the same keys as recipe.* parameters (config/register_node.yaml shows how)
#
# Why FPFH needs more, tighter correspondences than the paper's M_inf 2048 / K_inf 512 / 1.5 m:
# the paper's values go with the learned descriptor, whose confidence head (w_k) removes most wrong
# pairs before RANSAC. FPFH has no such head (w_k = 1), and on sparse scans (every 4th beam of a
# 64-beam KITTI scan) the ground rings give many pairs that agree with "the sensor did not move".
# With delta_r = 1.5 m RANSAC then cannot tell the true pose from one 1-1.5 m short of it, and LGR
# (delta_lgr 0.6 m) stays there. Measured by bench/registration.py on real pairs, 4 held-out offsets
# per pair x 3 RANSAC seeds (468 runs, docs/benchmarks.md): 15 failures at 1 m / 2 deg with the
# paper's values, 5 with delta_r 1.0 m alone, 1 with the three values below.
matching:
  num_superpoints: 4096
  top_k: 1024
ransac:
  inlier_threshold: 1.0
