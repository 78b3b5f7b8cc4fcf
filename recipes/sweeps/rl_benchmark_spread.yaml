# @package _global_
# The RL benchmark with the labels spread over the run: 2 tasks x 6 conditions x 5 seeds = 60 runs of 50k agent
# steps at the quick preset's sizes, as sweeps/rl_benchmark.yaml, but every budget in 10 rounds 5000 steps apart
# (at steps 2000, 7000, ..., 47000; rounds of max / 10 labels: 10 for 100 labels, 5 for 50, 20 for 200), so the
# reward keeps learning from the agent's newer behaviour; with true-reward SAC as the ceiling and PEBBLE at 200
# labels for the exchange rate. The learned reward's quality (eval.reward_quality) is logged at every round and
# evaluation.
#   python recipes/rl_benchmark.py --protocol rl_benchmark_spread                        # 2 runs at a time
#   python recipes/sac_annopref.py -m +sweeps=rl_benchmark_spread +sweeps/launcher=slurm  # on a cluster
# Each run writes runs/rl_benchmark_spread/<task>/<condition>/seed<seed>/.
defaults:
  - rl_benchmark
  - _self_

sweep_name: rl_benchmark_spread
feedback:
  every: 5000
  per_round: ${ceil_div:${feedback.max},10}

hydra:
  sweeper:
    params:
      +rl_condition: pebble,contribution,contribution_random,contribution_50labels,pebble_200labels,sac
