# The data of the CPU-trained Stage-2 checkpoint (partial: merged over stage2.yaml and
# stage2_small.yaml): simulated multi-sensor pairs (16 / 32 / 64 / 128 beams and a solid-state
# pattern, against a 64- or 128-beam target) and the real KITTI 00 + Ouster OS-1-128 pairs of
# ../shared/data, balanced per epoch. Nothing of the held-out evaluation (AV2, small_gicp,
# Hesai, Livox scans) is here.
#   OMP_NUM_THREADS=1 python -m cvsd_model.cli.train stage2 --config config/train/stage2.yaml \
#       --config config/train/stage2_small.yaml --config config/train/stage2_cpu.yaml \
#       [--config config/train/stage2_relocalization.yaml] --output runs/stage2_cpu_<recipe>
steps: 600
checkpoint_every: 200
data:
  max_points: 20000              # per scan (stage2_small.yaml's 30000 was too slow for one session)
  sources:
    - {name: pair_list, path: config/train/pairs/shared_train.json, root: ../shared/data}
    - {name: sim, length: 400, source_sensors: [vlp16, hdl32e, hdl64e, os1_128, solid_state], target_sensors: [hdl64e, os1_128], scene_seeds: [0, 1, 2], gap_m: [1.0, 8.0], yaw_std_deg: 10.0, num_threads: 1}
