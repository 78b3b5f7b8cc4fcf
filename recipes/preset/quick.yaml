# @package _global_
# The short CPU demo: `python recipes/sac_annopref.py preset=quick`.
# walker-walk with an action repeat of 4 (episodes of 250 agent steps), 10k agent steps,
# 256x2 SAC nets, batch 256, UTD 1, a 3 x 2x128 reward ensemble, 100 labels, SmoothGrad K=4;
# the SAC update compiled (optim.compile).
threads: 1
env:
  frame_skip: 4
collector:
  total_frames: 10000
  init_random_frames: 1000
  unsup_frames: 1000
network:
  num_cells: [256, 256]
optim:
  batch_size: 256
  compile: true           # the update under torch.compile: ~1.25x faster here (docs/recipe.md, Speed)
replay_buffer:
  size: 100000
reward:
  # Raw logits (the paper) did not learn at this scale: eval return 47 at 10k steps, a random
  # policy's ~48; standardised logits reached 74 (one seed each, docs/recipe.md).
  logits: standardized
  num_cells: 128
  depth: 2
  smoothgrad_samples: 4
  max_epochs: 20
feedback:
  every: 1500
  per_round: 20
  max: 100
eval:
  every: 2000
  episodes: 3
checkpoint:
  every: 2000
logger:
  log_every: 500
