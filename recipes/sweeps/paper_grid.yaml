# @package _global_
# The paper's grid: 3 DMC tasks x 6 B-Pref teachers x 2 methods x 10 seeds = 360 runs of 2M steps.
#   python recipes/sac_annopref.py -m +sweeps=paper_grid hydra/launcher=joblib            # local, in parallel
#   python recipes/sac_annopref.py -m +sweeps=paper_grid +sweeps/launcher=slurm           # SLURM (submitit)
# Any key of the grid can be narrowed on the command line, e.g. `env.name=hopper-hop seed=0,1`.
# Each run writes runs/paper_grid/<task>/<teacher>/<method>/seed<seed>/ (metrics.csv, config.yaml,
# checkpoint, labels; hydra's .hydra/ beside them); `python recipes/analyze.py runs/paper_grid` reads them.
sweep_name: paper_grid
run_dir: runs/${sweep_name}/${env.name}/${feedback.teacher}/${method}/seed${seed}

env:
  # Each seed gets its own training and evaluation env seeds (seed 0: 1000 and 2000, the recipe's
  # defaults; seed s: 100<s> and 200<s>); both methods share them, as in the paper.
  seed: ${oc.decode:100${seed}}
  eval_seed: ${oc.decode:200${seed}}

hydra:
  sweeper:
    params:
      env.name: walker-walk,cheetah-run,hopper-hop
      feedback.teacher: oracle,noisy,mistake,skip,equal,myopic
      method: annopref,pebble
      seed: range(10)
  sweep:
    dir: runs/${sweep_name}
    subdir: ${env.name}/${feedback.teacher}/${method}/seed${seed}
