# A CPU-sized variant of Stage 1 (partial: merged over config/train/stage1.yaml).
# Small PTv3 and a random-weight 2-layer DINOv2 teacher with the same interface as ViT-L/14:
# for tests, demos and pipeline checks on a laptop. Its teacher features mean nothing.
steps: 100
log_every: 1
checkpoint_every: 50
device: cpu
precision: float32
network:
  backbone:
    enc_channels: [16, 32, 64]
    enc_depths: [1, 1, 1]
    enc_heads: [1, 2, 4]
    enc_patch_size: [256, 256, 256]
    dec_channels: [32, 32]
    dec_depths: [1, 1]
    dec_heads: [2, 2]
    dec_patch_size: [256, 256]
    strides: [2, 2]
    stem_kernel: 3
    drop_path: 0.0
  descriptor_dim: 32
  confidence_projection_dim: 16
  confidence_hidden_dim: 16
data:
  max_points: 6000
  num_workers: 0                 # tests: batches built in the loop (test_train_data.py runs workers)
teacher:
  image_size: [112, 224]
  random_init: {hidden_size: 64, num_hidden_layers: 2, num_attention_heads: 2, patch_size: 14, image_size: 224}
  device: cpu
loss:
  num_anchors: 512
