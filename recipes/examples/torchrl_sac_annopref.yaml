# TorchRL's SAC example settings (sota-implementations/sac/config.yaml in TorchRL's repository), at a CPU
# size, plus the `feedback` group the annotated-PEBBLE lines read.
# `python recipes/examples/torchrl_sac_annopref.py env.name=Pendulum-v1 collector.total_frames=20000` runs it.
env:
  name: HalfCheetah-v5    # a gymnasium id
  seed: 42

collector:
  total_frames: 100_000
  init_random_frames: 5000
  frames_per_batch: 1000
  device: cpu

replay_buffer:
  size: 1_000_000
  prefetch: 3             # as the example: batches sampled ahead, renewed after every relabel

optim:
  utd_ratio: 1.0
  gamma: 0.99
  loss_function: l2
  lr: 3.0e-4
  weight_decay: 0.0
  batch_size: 256
  target_update_polyak: 0.995
  alpha_init: 1.0
  adam_eps: 1.0e-8

network:
  hidden_sizes: [256, 256]
  activation: relu
  default_policy_scale: 1.0
  scale_lb: 0.1

logger:
  eval_iter: 25000        # frames between evaluations on the eval env (true reward)
  eval_episodes: 1

feedback:                 # annotated PEBBLE: the lines tagged `# annopref` in the script
  start: 10000            # frames of seed steps and state-entropy pre-training before the first round
  every: 10000
  per_round: 20
  max: 100
  segment_length: 50
  labels: null            # a folder makes the preference buffer durable (a rerun there reuses its labels)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
