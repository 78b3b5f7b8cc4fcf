# @package _global_
# A 10-minute demo on a 2-core CPU: small nets, 30k steps, 120 labels, SmoothGrad K=4.
collector:
  total_frames: 30000
  init_random_frames: 1000
  unsup_frames: 4000
network:
  num_cells: [256, 256]
optim:
  batch_size: 256
replay_buffer:
  size: 100000
reward:
  num_cells: 128
  depth: 2
  smoothgrad_samples: 4
  max_epochs: 30
feedback:
  every: 5000
  per_round: 20
  max: 120
eval:
  every: 5000
  episodes: 3
checkpoint:
  every: 5000
logger:
  log_every: 500
