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
#   - sparse KITTI (every 4th beam): a pose ~1 m short of the true motion (likely ground
#     rings matched at equal range);
#   - Livox MID-100 (one unit, a narrow field of view): a pose ~3-6 deg off with more top-K
#     support than the true one.
# Refining the 8 best distinct RANSAC hypotheses and keeping the one whose source overlaps the
# target most picks the true pose in those cases. bench/registration.py, SR at 1 m / 2 deg,
# precise pairs, full / sparse / dropout, paper's recipe -> this file (docs/benchmarks_history.md,
# sections registration and registration-offsets-2-5, FPFH descriptors through this project's
# pose pipeline, not CVSD-Reg):
#   offsets 0-1 (seed 2026): 100 / 96.2 / 96.2 %  ->  100 / 100 / 100 %
#   offsets 2-5 (seed 2026): 98.1 / 94.2 / 98.1 % ->  100 / 98.1 / 100 %
#   Livox MID-100 L2_12_13, offsets 2-5: 3 of 8   ->  8 of 8
# Chosen on offset seed 0, offsets 0-5 of the same 16 scan pairs (section registration-selection
# there): the runs above are fresh offsets of the scans that chose it, not a held-out set.
verification:
  num_starts: 8
