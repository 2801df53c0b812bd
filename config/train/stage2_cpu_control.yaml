# The issue-22 Stage-2-only control, trained on this 2-core CPU (partial: merged over stage2.yaml,
# stage2_small.yaml, stage2_cpu.yaml and stage2_relocalization.yaml). From scratch: no DINOv2
# weights can be downloaded here, so there is no Stage-1 checkpoint to start from.
# Longer than the 600-step runs of stage2_cpu.yaml (5x the steps) and with more simulated
# variety (3000 items over six towns instead of 400 over three), since the sim item of an index
# is fixed and 400 items would be seen ~4 times each. The real pairs are stage2_cpu.yaml's
# (KITTI 00 + Ouster); the held-out pairs of bench/checkpoint_eval.py and the sequences of
# bench/relocalization.py stay out.
#   OMP_NUM_THREADS=2 python -m cvsd_model.cli.train stage2 --config config/train/stage2.yaml \
#       --config config/train/stage2_small.yaml --config config/train/stage2_cpu.yaml \
#       --config config/train/stage2_relocalization.yaml --config config/train/stage2_cpu_control.yaml \
#       --output runs/stage2_cpu_control
steps: 3000
checkpoint_every: 500
data:
  num_workers: 1                 # one worker ray-casts the next sim pair while the step runs (1.3 s/step vs ~5)
  sources:
    - {name: pair_list, path: config/train/pairs/shared_train.json, root: ../shared/data}
    - {name: sim, length: 3000, source_sensors: [vlp16, hdl32e, hdl64e, os1_128, solid_state], target_sensors: [hdl64e, os1_128], scene_seeds: [0, 1, 2, 3, 4, 5], gap_m: [1.0, 8.0], yaw_std_deg: 10.0, num_threads: 1}
