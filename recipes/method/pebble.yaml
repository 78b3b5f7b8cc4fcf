# @package _global_
# PEBBLE: the preferences alone; no marks are made and the loss has no annotation or structural term.
method: pebble
reward:
  annotation_coef: 0.0
  structural_coef: 0.0
feedback:
  oracle: none
