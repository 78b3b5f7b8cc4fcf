# @package _global_
# The RL benchmark's baseline: PEBBLE, preferences only.
defaults:
  - override /method: pebble
