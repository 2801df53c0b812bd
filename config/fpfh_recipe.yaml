# Recipe for the classical FPFH backend: the keys here replace config/cvsd_reg.yaml's (the paper's
# recipe, which stays the default); every other key keeps the paper's value.
#   cvsd-register SOURCE TARGET --config config/fpfh_recipe.yaml
#   load_config("config/fpfh_recipe.yaml")
#   register_node: recipe_file: fpfh_recipe.yaml (see config/register_node.yaml)
#
# Why FPFH needs more, tighter correspondences than the paper's M_inf 2048 / K_inf 512 / 1.5 m:
# the paper's values go with the learned descriptor, whose confidence head (w_k) removes most wrong
# pairs before RANSAC. FPFH has no such head (w_k = 1). On sparse scans (every 4th beam of a
# 64-beam KITTI scan), with delta_r = 1.5 m, a pose about 1 m off gets as much RANSAC support as the
# true one (likely from ground rings matched at equal range). bench/registration.py (docs/benchmarks.md), SR at 1 m / 2 deg on
# the precise real pairs, full / sparse / dropout:
#   offsets 0-1 (where these values were chosen): paper 100 / 96.2 / 96.2 %, this file 100 / 100 / 100 %
#   held-out offsets 2-5:                           paper 98.1 / 94.2 / 98.1 %, this file 100 / 98.1 / 100 %
# Not solved by either: the Livox MID-100 pair mlcc_mid100_L2_12_13 (5 of 8 held-out cases fail).
matching:
  num_superpoints: 4096
  top_k: 1024
ransac:
  inlier_threshold: 1.0
