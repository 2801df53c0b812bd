# Recipe for the classical FPFH backend: the keys here replace config/cvsd_reg.yaml's (the paper's
# recipe, which stays the default); every other key, M_inf 2048, K_inf 512, N_r 20,000,
# delta_r 1.5 m, N_lgr 50 and delta_lgr 0.6 m included, keeps the paper's value.
#   cvsd-register SOURCE TARGET --config config/fpfh_recipe.yaml
#   load_config("config/fpfh_recipe.yaml")
#   register_node: recipe_file: fpfh_recipe.yaml (see config/register_node.yaml)
#
# Why FPFH needs more than RANSAC's single best hypothesis: the paper's recipe goes with the learned
# descriptor, whose confidence head (w_k) removes most wrong pairs before RANSAC. FPFH has no such
# head (w_k = 1), and a wrong pose can collect as many descriptor-match inliers as the true one:
#   - sparse KITTI (every 4th beam): a pose ~1 m short of the true motion, supported by ground
#     rings matched at equal range;
#   - Livox MID-100 (a 38 deg field of view on a facade ~19 m away): a pose ~5 deg off whose
#     inlier count exceeds the true one's, though fewer of its points touch the other scan.
# Refining the 8 best distinct RANSAC hypotheses and keeping the one whose source overlaps the
# target most picks the true pose in those cases. Measured in docs/benchmarks.md (bench/registration.py).
verification:
  num_starts: 8
