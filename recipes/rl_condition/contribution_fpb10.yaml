# @package _global_
# The contribution loss collecting ten steps before each burst of ten updates (UTD 1, frames_per_batch 10): the
# speed option of docs/benchmarks.md, run for its effect on learning beside `contribution` on the same seeds.
defaults:
  - contribution
collector:
  frames_per_batch: 10
