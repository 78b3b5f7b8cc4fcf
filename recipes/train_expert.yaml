# recipes/train_expert.py's config: the recipe's (config.yaml) with the method group set to sac (recipes/method/sac.yaml:
# SAC on the true reward, no labels, no reward model), so the run's stored config.yaml is the one that ran.
defaults:
  - config
  - override method: sac
  - _self_
