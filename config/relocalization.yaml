# Product recipe for relocalization (issue 13): a sparse query (a 16-beam LiDAR, or a random
# quarter / tenth of a scan) against a dense prior map, at any heading and metres of offset.
# Partial recipe over config/cvsd_reg.yaml (the paper's recipe, which stays the default there and
# is unchanged): the keys below replace the paper's, every other key keeps its value.
#   cvsd-register SOURCE TARGET --config config/relocalization.yaml
#   load_config("config/relocalization.yaml")
#   register_node: recipe_file: relocalization.yaml (see config/register_node.yaml)
# Only the classical FPFH backend is tuned here (the learned backend cannot yet be trained for
# this case). Settings were chosen (issue 13) on bench/registration.py cases with offset seed 13
# (query thinned, target full); that selection run was not recorded, so its figures are not
# quoted here. What it gives is in docs/benchmarks.md, Registration (registration-cross): seed
# 2026, the same scan pairs, so fresh offsets, not a held-out set. The numbers in the comments
# below are from the selection cases (issue 13), not a recorded run.
#
# Why the paper's FPFH recipe fails here: between a 16-beam query and its 64-beam map few of the
# superpoint matches are right (8 KITTI selection pairs, 2048 superpoints a side, mutual pairs
# within 0.6 m of the reference: 1-14 of ~420, median 2.5, i.e. 0.2-3 %), and 3-point RANSAC needs
# an all-inlier triplet: at 1 % inliers 20,000 hypotheses find one with probability
# 1 - exp(-20000 * 0.01^3) = 2 %.

fpfh:
  # Descriptor neighbourhoods that the sparse cloud fills as much as the dense one: with the
  # paper's 2.5 m / 100-neighbour cap a dense map fills the cap within ~1.7 m while the 16-beam
  # query reaches 2.5 m, so the two clouds describe different neighbourhoods. At 0.45 m voxels a
  # 2.0 m radius holds ~60 ground points, under the cap in both clouds (KISS-Matcher's rule, which
  # uses 0.9 / 1.5 m radii at 0.3 m). 0.45 m voxels instead of 0.3 m: 2.2x fewer points for the
  # FPFH that dominates the time; the fine stage restores the accuracy (0.3 m and 0.45 m: the same
  # errors, within 2 cm / 0.05 deg, on the first 5 selection cases; 0.45 m ~35 % faster).
  voxel_size: 0.45
  normal_radius: 1.2
  normal_max_nn: 60
  feature_radius: 2.0
  feature_max_nn: 100
  implementation: open3d     # the same voxel means / FPS rule in C++: FPS 1.2 s -> 0.33 s on KITTI

matching:
  # Match each query superpoint against every dense map point, not against the map's own FPS
  # superpoints: those rarely sit where the query's do. Right mutual matches on 6 KITTI / AV2 /
  # Ouster / small_gicp selection cases (16-beam query, paper's descriptor): against the map's
  # superpoints 1-14, against its dense points 6-27.
  target_points: dense
  top_k: 1024                # all mutual pairs (~700-900 of 2048)

coarse:
  # The consistency graph (cvsd_model/coarse.py): seeds by second-order length compatibility,
  # one fit per seed's 15 most compatible partners, the best fit by inliers at delta_r. It scores
  # 100 hypotheses instead of 20,000 and needs no all-inlier triplet; test_estimation.py shows it
  # recovering a pose at 98 % outliers where RANSAC at the same budget does not.
  estimator: consistency
  compatibility_threshold: 0.6   # [m] ~ two superpoint-to-voxel position errors (KISS-Matcher: 2 x 0.3 m)
  num_seeds: 100
  neighbours: 15

lgr:
  patch_size: 0              # superpoint pairs only: the fine stage below does the dense alignment

fine:
  # Point-to-plane ICP of the query's voxel points against the map's (small_gicp), then fitness =
  # share of query points within 0.5 m of the map. With verify (below) the fitness factor is not
  # the confidence any more: the verification's P(right) is, calibrated on the relocalization
  # calibration split (docs/benchmarks.md, Relocalization with live scans).
  enabled: true
  method: PLANE_ICP
  max_correspondence_distance: 1.0
  max_iterations: 30
  inlier_distance: 0.5
  fitness_midpoint: 0.6      # factor 0.5 at fitness 0.6, 0.9 at 0.69, 0.9995 at 0.9
  fitness_scale: 0.04

confidence:
  # LGR inliers on superpoints are few even for right poses (1-133 on the selection cases: the
  # fine stage, not LGR, makes them precise), so the inlier factor only asks for some support:
  # sigmoid(n_inliers): 0.5 at 0, 0.95 at 3, 0.99 at 5. confidence = this x the fitness factor.
  inlier_midpoint: 0.0
  inlier_scale: 1.0

verify:
  # Pose verification (cvsd_model/verify.py): the confidence is P(pose right) from agreement in
  # the space the map observed, visibility contradictions and the ICP information's weakest
  # direction, whatever the two sensors; the relocalizer compares the best distinct poses
  # (ambiguity). The weights are the logistic model fitted by
  #   .venv/bin/python bench/relocalization.py --split calibration --calibrate --sequences DIR
  # on the calibration split only (simulated town seed 7, HKU_1, HKU_2, KAIST03: every pose the
  # search verified, labelled right within 1 m / 2 deg; the run and its record:
  # bench/results/relocalization_calibration.json, docs/benchmarks.md "Relocalization with live
  # scans (calibration split)"). The fitted bias needed no lowering for "at most 1 wrong pose in
  # 100 at 0.9" there; the report split (docs/benchmarks.md) says how it holds on other data.
  enabled: true
  weights:
    bias: -6.2509
    agreement: 0.6557
    structure_agreement: 6.2958
    contradiction: -8.8131
    contradicted_cell_share: -2.5034
    log_constraint: 1.0502
