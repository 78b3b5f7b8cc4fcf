# @package _global_
# A tiny grid that runs on a 2-core CPU in about 30 minutes, one run at a time (29 min measured, docs/reproducing.md): walker-walk,
# the 6 B-Pref teachers, both methods, 2 seeds; the quick preset's sizes (action repeat 4,
# 256x2 SAC nets, a 3 x 2x128 reward ensemble) at 1500 agent steps, 40 labels, an eval every 250 steps.
#   python recipes/sac_annopref.py -m +sweeps=smoke hydra/launcher=joblib hydra.launcher.n_jobs=1
# Far too short to say anything about the methods: it exercises the sweep and recipes/analyze.py.
defaults:
  - paper_grid              # the run_dir layout and the per-seed env seeds
  - override /preset: quick_saliency  # the quick preset with the paper grid's saliency loss
  - _self_

sweep_name: smoke

collector:
  total_frames: 1500
  init_random_frames: 250
  unsup_frames: 250
feedback:
  every: 250
  per_round: 10
  max: 40
eval:
  every: 250
  episodes: 2
checkpoint:
  every: 100000            # only the ones around feedback rounds and at the end
logger:
  backend: csv
  progress_bar: false
  log_every: 250

hydra:
  sweeper:
    params:
      env.name: walker-walk
      feedback.teacher: oracle,noisy,mistake,skip,equal,myopic
      method: annopref,pebble
      seed: range(2)
