# @package _global_
# PEBBLE with twice the labels: the upper end of the label exchange rate (how many plain labels a marked one is worth).
defaults:
  - pebble
feedback:
  max: 200
