# @package _global_
# The quick preset with the paper's saliency loss (at the quick preset's standardised logits and
# K = 4), not the preset's contribution variant: the smoke grid's loss (recipes/sweeps/smoke.yaml).
# A preset, not a key of the sweep, so that method=pebble (recipes/method/pebble.yaml, composed
# after the preset) still zeroes the coefficients.
defaults:
  - quick
  - _self_
reward:
  explanation: saliency
  structural_coef: 0.1
