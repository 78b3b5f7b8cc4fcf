# @package _global_
# SAC on the true reward, an upper reference: no labels, no reward model.
method: sac
reward:
  annotation_coef: 0.0
  structural_coef: 0.0
feedback:
  oracle: none
