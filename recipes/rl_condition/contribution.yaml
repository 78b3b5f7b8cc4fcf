# @package _global_
# The project's annotated loss: the marks read against each step's learned reward.
defaults:
  - override /method: annopref
reward:
  explanation: contribution
  structural_coef: 0.0
