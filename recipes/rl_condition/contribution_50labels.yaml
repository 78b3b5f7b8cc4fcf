# @package _global_
# The contribution loss with half of PEBBLE's labels: does a marked label replace two plain ones?
defaults:
  - contribution
feedback:
  max: 50
