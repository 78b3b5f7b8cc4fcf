# @package _global_
# The contribution loss's control: as many marks per segment as the oracle gives, at random steps.
defaults:
  - contribution
feedback:
  oracle: random
