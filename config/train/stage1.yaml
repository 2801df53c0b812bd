# Stage 1: cross-modal distillation of the PTv3 student from a frozen DINOv2 teacher.
# Every value is the paper's (Appendix A, Table A1) unless its comment says the paper is silent.
# `cvsd-train stage1 --config config/train/stage1.yaml [--set key=value ...]`
stage: stage1
output_dir: runs/stage1          # a run directory; --output overrides
seed: 0
steps: 100000                    # paper: 100k
batch_size: 1                    # frames per micro-batch per process (paper silent)
grad_accumulation: 1             # micro-batches per optimizer step
precision: auto                  # autocast dtype: auto (bf16 only where the hardware has it natively, cvsd_model.precision) | float32 | bfloat16
device: auto                     # auto (cuda if available) | cpu | cuda[:N]
log_every: 10                    # steps between CSV / TensorBoard rows
checkpoint_every: 5000           # steps between checkpoints (and at the end)
grad_clip: 0.0                   # max gradient norm, 0 disables (paper silent)
optimizer:
  lr: 1.0e-4                     # paper: AdamW, lr 1e-4
  weight_decay: 0.05             # paper silent; PTv3's value
  betas: [0.9, 0.999]            # torch defaults (paper silent)
scheduler:
  warmup_steps: 0                # paper: cosine decay, no warm-up stated
  min_lr_ratio: 0.0              # cosine decays to lr * this
network: {}                      # PTv3 / head overrides (cvsd_model.network.NetworkConfig); {} = the paper's
data:
  # Frame datasets (cvsd_model.datasets registry) and their arguments. Training data only: the
  # paper evaluates on KITTI 08-10 and nuScenes val (Appendix A, "Evaluation protocols"; its
  # Stage 2 trains on KITTI 00-07 and nuScenes train), so Stage 1 takes the same 00-07 and
  # train split: a distilled student that has seen the test scans would leak into every result.
  # kitti_odometry attaches both colour cameras (image_2 and, where present, image_3).
  sources:
    - {name: kitti_odometry, root: data/kitti/odometry/dataset, sequences: ["00", "01", "02", "03", "04", "05", "06", "07"]}
    - {name: nuscenes, dataroot: data/nuscenes, version: v1.0-trainval, split: train}
  max_points: 0                  # point budget per frame, 0 = all (paper silent)
  max_range: 0.0                 # metres, 0 = no crop
  num_workers: 4                 # DataLoader processes reading, decoding and augmenting frames ahead of
                                 # the step (the teacher stays in the main process); 0 = in the loop
  prefetch_factor: 2             # batches each worker keeps ready
augment:
  max_rotation_deg: 15.0         # rotation about a random axis, angle ~ U[-15, 15] deg
  max_translation: 2.0           # t ~ U[-2, 2]^3 m
teacher:
  model: facebook/dinov2-large   # HF id or a local directory
  image_size: [448, 896]         # (H, W): a 32 x 64 map of 1024-d patch tokens
  random_init: null              # Dinov2Config keys: a random-weight teacher (tests only)
  seed: 0
  device: auto
  cache_dir: ""                  # on-disk cache of teacher maps; "" disables
  cache_dtype: float16
  min_depth: 0.5                 # m, a point is lifted from a camera only at depths in [min, max]
  max_depth: 120.0               # (paper, Appendix A: z_min 0.5, z_max 120)
loss:
  w_distill: 1.0
  w_sph: 0.3
  w_infonce: 0.5
  w_eq: 0.3
  lambda_mse: 0.1
  margin: 0.2                    # rad
  temperature: 0.07
  num_anchors: 2048              # M_rv, at most one per voxel of either view
  # What each term's mean weighs equally: voxel | point. The paper writes means over points and
  # is silent on what a point is; PTv3's own pipeline (Pointcept GridSample) keeps one random
  # point per voxel in training, and the student gives all points of a voxel one descriptor, so
  # `voxel` (every voxel the same weight, shared by its points) is that pipeline's expectation.
  # It also keeps near-range voxels, which hold most of a scan's points (density ~ 1 / r^2), from
  # dominating the distillation; `point` is the plain mean over points.
  average: voxel
