# @package _global_
# The contribution loss with SAC seeing its reward standardised over the replay buffer at every reward
# update: does the explanation term's smaller reward scale (about half of PEBBLE's offline) cost RL?
defaults:
  - contribution
reward:
  standardize: true
