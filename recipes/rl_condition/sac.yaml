# @package _global_
# The true-reward ceiling: SAC on the environment's reward, no labels, at the same budget, sizes and seeds.
defaults:
  - override /method: sac
