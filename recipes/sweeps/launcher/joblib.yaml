# @package _global_
# Run a sweep's jobs in parallel on this machine (hydra-joblib-launcher), one torch thread each:
#   python recipes/sac_annopref.py -m +sweeps=paper_grid +sweeps/launcher=joblib hydra.launcher.n_jobs=8
defaults:
  - override /hydra/launcher: joblib

threads: 1                  # one process per core: torch's own threads would oversubscribe the CPU

hydra:
  launcher:
    n_jobs: -1              # -1: as many parallel runs as cores
