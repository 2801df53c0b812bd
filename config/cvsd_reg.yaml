# CVSD-Reg registration recipe: the one place its defaults are written.
# Values follow the paper's "Inference" section and hyperparameter table (Table A1):
# M_inf = 2048 FPS superpoints, top-K_inf = 512 correspondences by s = ReLU(C) * w,
# 3-point RANSAC with N_r = 20,000 hypotheses at delta_r = 1.5 m, then LGR with
# N_lgr = 50 iterations at delta_lgr = 0.6 m, no post-hoc ICP.
# Override per call: load_config(path, **{"ransac.num_hypotheses": 5000}) or
# `cvsd-register --config FILE` with a YAML holding only the keys to change.

backend: fpfh          # descriptor backend: fpfh (classical, Open3D) | cvsd (learned PTv3 student)
device: auto           # auto | cpu | cuda | cuda:N
seed: 0                # seeds RANSAC sampling: the same inputs give the same result
min_points: 100        # fewer finite points than this in a cloud is an error

matching:
  num_superpoints: 2048   # M_inf, farthest point sampling per cloud
  top_k: 512              # K_inf, correspondences kept by score s = ReLU(C) * w
  mutual: true            # mutual nearest neighbours in descriptor space
  # superpoints: source superpoints against target superpoints (the paper) | dense: against every
  # dense target point (voxel points of the fpfh backend), for a sparse query in a dense map
  target_points: superpoints

ransac:
  num_hypotheses: 20000   # N_r, 3-point hypotheses scored in one vectorised pass
  inlier_threshold: 1.5   # delta_r [m]
  chunk_size: 4096        # hypotheses scored per batch (bounds memory, not results)

coarse:
  # Not in the paper. ransac: the paper's 3-point RANSAC above | consistency: the pairwise
  # consistency graph of cvsd_model/coarse.py (seeds by second-order compatibility, one fit per
  # seed's consensus set, scored like RANSAC hypotheses at delta_r); the other keys are its own.
  estimator: ransac
  compatibility_threshold: 1.0   # [m] two pairs are compatible when their lengths differ by less
  num_seeds: 100                 # consensus sets fitted (the correspondences with most support)
  neighbours: 40                 # partners per seed in its consensus set

lgr:
  iterations: 50          # N_lgr
  inlier_threshold: 0.6   # delta_lgr [m]
  # GeoTransformer's LGR refines on dense point pairs found inside matched superpoint patches,
  # not on the superpoints themselves: each top-K pair contributes the mutual feature matches
  # among its patch_size nearest dense points. 0 refines on the superpoint pairs only.
  patch_size: 16

verification:
  # Not in the paper, whose recipe refines only RANSAC's best hypothesis (num_starts 1, the
  # default). With num_starts N > 1, the N best RANSAC hypotheses that differ pairwise by more than
  # distinct_translation or distinct_rotation_deg are each refined by LGR, and the refined pose
  # under which the most source points fall in a target-occupied cell of edge overlap_cell wins.
  num_starts: 1
  distinct_translation: 1.0    # [m]
  distinct_rotation_deg: 3.0   # [deg]
  overlap_cell: 0.3            # [m] about the dense points' spacing (fpfh.voxel_size)

fine:
  # Not in the paper (no post-hoc ICP). enabled: ICP of the source's dense points against the
  # target's after LGR (small_gicp, cvsd_model/fine.py); kept only if it does not lower the fitness
  # (share of source points within inlier_distance of the target), and the fitness multiplies the
  # confidence by sigmoid((fitness - fitness_midpoint) / fitness_scale).
  enabled: false
  method: PLANE_ICP                 # PLANE_ICP | GICP | ICP (small_gicp registration types)
  max_correspondence_distance: 1.0  # [m]
  max_iterations: 30
  num_neighbors: 10                 # neighbours for target normals / covariances
  inlier_distance: 0.5              # [m] fitness radius
  num_threads: 2
  fitness_midpoint: 0.3
  fitness_scale: 0.05

confidence:
  # confidence = sigmoid((n_inliers - inlier_midpoint) / inlier_scale) where n_inliers counts the
  # dense correspondences within delta_lgr after LGR. Measured by bench/registration.py (real
  # pairs, docs/benchmarks_history.md, Registration): successes had >= 66 such inliers, unrelated scans <= 11, near-miss
  # failures 22 and 58. 30 / 5 puts confidence 0.5 at 30 inliers and 0.9 at 41.
  inlier_midpoint: 30.0
  inlier_scale: 5.0

verify:
  # Not in the paper. enabled (needs fine.enabled): the confidence is cvsd_model/verify.py's
  # P(pose right) from evidence that does not depend on how alike the two sensors are, instead
  # of the inlier x fitness factors above. config/relocalization.yaml turns it on and holds the
  # calibrated weights; the values here are the evidence's own settings (module docstring).
  enabled: false
  max_points: 4000            # query points sampled for agreement and the ICP information
  max_rays: 60000             # query returns sampled for the visibility test
  max_map_points: 20000       # map points within the query's range sampled for it ...
  max_range: 80.0             # [m] ... and within this of the sensor (XY)
  inlier_distance: 0.5        # [m] a query point agrees with the map (= fine.inlier_distance)
  observed_radius: 2.0        # [m] ... lies in space the map observed (beyond ICP's 1 m reach)
  structure_cell: 0.5         # [m] XY cell of the query ...
  structure_span: 0.3         # [m] ... whose z extent over this makes its points structure
  ray_tolerance_deg: 0.5      # a map point is on a query ray within this angle ...
  ray_tolerance_m: 0.15       # [m] ... and this lateral distance
  min_incidence: 0.3          # |cos| between ray and map normal: grazing surfaces are no evidence
  max_surface_variation: 0.03 # only surfaces (lambda_min / sum lambda): not foliage or clutter
  free_margin: 0.5            # [m] a map point this far in front of the ray's return was seen through
  free_margin_fraction: 0.05  # ... or this share of the range, if larger
  cell_deg: 10.0              # direction cells (azimuth x elevation) of contradicted_cell_share
  cell_min_points: 3          # evidence a cell needs to count
  distinct_translation: 2.0   # [m] two poses this far apart (or rotated) are distinct: ambiguity
  distinct_rotation_deg: 5.0
  # The confidence is multiplied by 1 - exp(-constraint / this), constraint = the ICP information
  # along the pose's weakest direction [sampled inliers]: a solid-state scan facing one flat wall,
  # slid 3-10 m along it, keeps agreement 1.0 and no contradiction, constraint 0.4-0.5 (factor
  # 0.2); right poses in the calibration split have constraint >= 9 (factor >= 0.99).
  degenerate_constraint: 2.0
  num_threads: 2
  weights:                    # logistic model over cvsd_model.verify.FEATURES (calibrated values:
    bias: 0.0                 # config/relocalization.yaml)
    agreement: 0.0
    structure_agreement: 0.0
    contradiction: 0.0
    contradicted_cell_share: 0.0
    log_constraint: 0.0

fpfh:
  voxel_size: 0.3         # [m] downsampling before normals / FPFH
  normal_radius: 1.0      # [m]
  normal_max_nn: 30
  feature_radius: 2.5     # [m]
  feature_max_nn: 100
  max_range: 0.0          # [m] drop points farther than this from the sensor; 0 keeps all
  # torch: voxel means and FPS of cvsd_model/sampling.py (the paper recipe's runs) | open3d: Open3D's
  # C++ voxel_down_sample and farthest_point_down_sample (the same FPS rule, 3-4x faster)
  implementation: torch

cvsd:
  checkpoint: ""          # directory (or .safetensors) written by cvsd-model; required by the cvsd backend
  voxel_size: 0.1         # [m] student voxelisation (paper Table A1); must equal the checkpoint's
  # Intensity scales differ by sensor (KITTI 0-1, Ouster/Velodyne 0-255, the Livox sample all 0).
  # checkpoint: the rule the network was trained with | auto: per cloud by its maximum
  # (<= 1 kept, <= 255 divided by 255, <= 65535 by 65535) | scale: divide by intensity_scale | zero
  intensity_rule: checkpoint
  intensity_scale: 255.0
  precision: auto         # auto (bfloat16 only where the hardware has it natively: CUDA cc >= 8.0, CPU avx512_bf16/amx_bf16; else float32) | float32 | bfloat16
