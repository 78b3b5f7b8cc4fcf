# The paper's grid as a wandb sweep (the same 360 runs as `+sweeps=paper_grid`), from the repository root:
#   wandb sweep --project torchrl-annopref recipes/sweeps/wandb/paper_grid.yaml   # prints the sweep id
#   wandb agent ENTITY/torchrl-annopref/SWEEP_ID                                  # on each machine, as often as wanted
# Each agent run is one hydra run of the recipe: `+sweeps=paper_grid` gives it the same run_dir
# (runs/paper_grid/<task>/<teacher>/<method>/seed<seed>) and env seeds as the hydra multirun, and
# `${args_no_hyphens}` appends this run's grid point as hydra overrides (env.name=... seed=...).
program: recipes/sac_annopref.py
name: paper_grid
method: grid
metric:
  name: eval/score
  goal: maximize
parameters:
  env.name:
    values: [walker-walk, cheetah-run, hopper-hop]
  feedback.teacher:
    values: [oracle, noisy, mistake, skip, equal, myopic]
  method:
    values: [annopref, pebble]
  seed:
    values: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
command:
  - ${env}
  - ${interpreter}
  - ${program}
  - +sweeps=paper_grid
  - logger.backend=wandb
  - logger.mode=online      # a sweep's runs report to the wandb server
  - ${args_no_hyphens}
