# @package _global_
# Run a sweep as a SLURM job array (hydra-submitit-launcher), one run per job:
#   python recipes/sac_annopref.py -m +sweeps=paper_grid +sweeps/launcher=slurm hydra.launcher.partition=cpu
# A job that reaches its time limit is requeued (up to max_num_timeout times) and, with resume=auto,
# continues from its last checkpoint; a run without a checkpoint starts from scratch.
defaults:
  - override /hydra/launcher: submitit_slurm

threads: 4                  # = cpus_per_task
resume: auto

hydra:
  launcher:
    cpus_per_task: 4
    mem_gb: 16
    timeout_min: 1440       # per job; a 2M-step run takes longer on CPU and is requeued
    max_num_timeout: 20
    array_parallelism: 120  # jobs of the array running at once
    # The recipe imports its modules as recipes.<module> (recipes.envs, recipes.sac_agent, ...): a job's fresh Python
    # finds them through the editable install, or, with this line, in the checkout it was launched from (the repo root).
    setup:
      - export PYTHONPATH=${hydra.runtime.cwd}:$PYTHONPATH
