# @package _global_
# The short CPU demo: `python recipes/sac_annopref.py preset=quick`.
# walker-walk with an action repeat of 4 (episodes of 250 agent steps), 20k agent steps,
# 256x2 SAC nets, batch 256, UTD 1, a 3 x 2x128 reward ensemble, 100 labels; the SAC update
# compiled (optim.compile).
#
# The annotated loss here is the project's `contribution` variant (alpha_1 = 0.25, alpha_2 = 0):
# the marks are read against each step's learned reward, not against its saliency. With the
# paper's saliency loss this preset's annopref stayed at a random policy's level on two seeds
# of three (true eval return 23 / 24 / 69 at 20k steps, seeds 0-2, random ~50); the contribution
# variant rises above it on every seed (docs/recipe.md, docs/decisions.md). `reward.explanation=saliency
# reward.structural_coef=0.1` runs the paper's loss at this scale.
threads: 1
env:
  frame_skip: 4
collector:
  total_frames: 20000
  init_random_frames: 1000
  unsup_frames: 1000
network:
  num_cells: [256, 256]
optim:
  batch_size: 256
  compile: true           # the update under torch.compile: faster at these sizes (docs/benchmarks.md)
replay_buffer:
  size: 100000
reward:
  num_cells: 128
  depth: 2
  explanation: contribution
  structural_coef: 0.0
  # Used when the paper's saliency loss is switched back on: standardised logits (raw ones did
  # not learn at this scale, docs/recipe.md) and SmoothGrad with 4 samples.
  logits: standardized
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
