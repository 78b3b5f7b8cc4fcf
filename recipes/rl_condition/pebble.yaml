# @package _global_
# The RL benchmark's baseline: PEBBLE, preferences only.
method: pebble
