# A CPU-sized Stage 2 (partial: merged over config/train/stage2.yaml): a small PTv3 at 0.25 m
# voxels that describes a 124k-point KITTI scan in well under a second on a 2-core CPU (the
# paper's network takes ~12 s there), trained from scratch with one learning rate for trunk and
# head (trunk_lr_scale 1: the paper's 0.05 protects Stage-1 features that a from-scratch run
# does not have). For the checkpoint trained on this machine and for tests.
device: cpu
precision: float32
log_every: 10
checkpoint_every: 500
# From scratch, said out loud (no DINOv2 weights here, so no Stage 1): the learning rates below
# assume it. --init CKPT (a Stage-1 checkpoint of this network) overrides it.
init: scratch
trunk_lr_scale: 1.0
optimizer:
  lr: 1.0e-3
network:
  backbone:
    voxel_size: 0.25
    enc_channels: [16, 32, 64, 128]
    enc_depths: [1, 1, 2, 1]
    enc_heads: [1, 2, 4, 8]
    enc_patch_size: [256, 256, 256, 256]
    dec_channels: [32, 32, 64]
    dec_depths: [1, 1, 1]
    dec_heads: [2, 2, 4]
    dec_patch_size: [256, 256, 256]
    strides: [2, 2, 2]
    stem_kernel: 3
    drop_path: 0.0
  descriptor_dim: 32
  confidence_projection_dim: 16
  confidence_hidden_dim: 32
matching:
  num_superpoints: 512
  top_k: 512
data:
  max_points: 30000
  max_range: 60.0
  num_workers: 0                 # CPU tests and the 2-core runs: workers would take the cores the step uses
