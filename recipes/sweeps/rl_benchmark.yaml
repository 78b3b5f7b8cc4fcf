# @package _global_
# The RL benchmark: does a marked label save labels in RL? 2 tasks x 6 conditions x 5 seeds = 60 runs of
# 50k agent steps at the quick preset's sizes (action repeat 4, 256x2 SAC nets, a 3 x 2x128 reward ensemble),
# 100 labels in rounds of 20 (50 for contribution_50labels), oracle teacher.
#   python recipes/rl_benchmark.py                                                # on this machine, 2 runs at a time
#   python recipes/sac_annopref.py -m +sweeps=rl_benchmark +sweeps/launcher=slurm  # the same grid on a cluster
# Each run writes runs/rl_benchmark/<task>/<condition>/seed<seed>/; the conditions are recipes/rl_condition/*.yaml.
defaults:
  - override /preset: quick
  - _self_

sweep_name: rl_benchmark
run_dir: runs/${sweep_name}/${env.name}/${hydra:runtime.choices.rl_condition}/seed${seed}

env:
  # Each seed gets its own training and evaluation env seeds; every condition shares them (paired by seed).
  seed: ${oc.decode:100${seed}}
  eval_seed: ${oc.decode:200${seed}}
collector:
  total_frames: 50000
logger:
  backend: csv
  progress_bar: false

hydra:
  sweeper:
    params:
      env.name: walker-walk,cheetah-run
      +rl_condition: pebble,contribution,contribution_50labels,contribution_random,contribution_standardized,paper
      seed: range(5)
  sweep:
    dir: runs/${sweep_name}
    subdir: ${env.name}/${hydra:runtime.choices.rl_condition}/seed${seed}
