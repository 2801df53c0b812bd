# Stage 2: pairwise registration fine-tuning of the student. Every value is the paper's
# (Appendix A, Table A1) unless its comment says the paper is silent.
# `cvsd-train stage2 --config config/train/stage2.yaml --init STAGE1_CKPT [--set key=value ...]`
# (or --set init=scratch for the paper's Stage-2-only ablation)
stage: stage2
variant: paper                   # recipe label: paper | relocalization (stage2_relocalization.yaml) | custom
output_dir: runs/stage2
seed: 0
steps: 20000                     # paper: 20k
batch_size: 1                    # pairs per micro-batch per process (paper silent)
grad_accumulation: 1
precision: auto                  # as in stage1.yaml
device: auto
log_every: 10
checkpoint_every: 2000
# Max global gradient norm (paper silent; 0 disables). Measured on the CPU config (stage2.yaml +
# stage2_small.yaml + stage2_cpu.yaml, 60 steps from scratch): median 4.3, p90 10.9, p99 24.0,
# max 31.8 (step 1; later spikes 11-14 on single pairs). 12 is ~3x the median: it leaves
# ordinary steps alone and caps the start-up and the rare single-pair spikes.
# Measured on the small network: re-measure for the paper's once a Stage-1 checkpoint exists.
grad_clip: 12.0
# The Stage-1 checkpoint to fine-tune (--init CKPT), or `scratch`: random weights, the paper's
# Stage-2-only ablation (its "w/o Stage-1" control). Left empty on purpose: a run without either
# stops with an error instead of silently training the ablation. The checkpoint's metadata
# records which (init: path + sha256, or kind scratch / ablation stage2_only).
init: ""
trunk_lr_scale: 0.05             # trunk lr = 0.05 x head lr = 2.5e-6
optimizer:
  lr: 5.0e-5                     # head (confidence head) lr
  weight_decay: 0.05             # paper silent; PTv3's value
  betas: [0.9, 0.999]
scheduler:
  warmup_steps: 0                # paper silent: the Stage-1 cosine decay
  min_lr_ratio: 0.0
network: {}                      # {} = the init checkpoint's architecture, or the paper's from scratch
data:
  sources:                       # pair sources (cvsd_model.datasets.pairs), balanced per epoch
    # icp_cache: FILE refines the official KITTI ground truth by ICP (cached); "" keeps the official poses
    - {name: kitti, root: data/kitti/odometry/dataset, poses: data/kitti/odometry/dataset/poses, sequences: ["00", "01", "02", "03", "04", "05", "06", "07"], icp_cache: ""}
    - {name: nuscenes, dataroot: data/nuscenes, version: v1.0-trainval, split: train}
  max_points: 0                  # point budget per scan, 0 = all (paper silent)
  max_range: 0.0
  num_workers: 4                 # DataLoader processes reading and augmenting pairs ahead of the step; 0 = in the loop
  prefetch_factor: 2             # batches each worker keeps ready
matching:
  num_superpoints: 1024          # M_sp (training)
  top_k: 1024                    # correspondences (training)
  mutual: true
augment:
  dropout_p: 0.5                 # density-aware point dropout, per scan
  dropout_rho_min: 0.25
  dropout_min_points: 500
  query_yaw_deg: 0.0             # paper: no heading augmentation
  query_tilt_deg: 0.0
loss:
  temperature: 0.07
  positive_radius: 1.0           # m, mutual-nearest superpoints within it are positives (paper silent)
  pose_weight: 0.5               # lambda_p
  translation_weight: 0.1        # lambda_t
  pose_top_k: 128
