"""Env factories for the transform's contract tests, importable so that a spawned ParallelEnv's workers can unpickle them."""

from __future__ import annotations

import torch
from torchrl.envs import Compose, DoubleToFloat, GymEnv, TransformedEnv

from torchrl_annopref import RewardModelEnsemble, RewardModelTransform

OBS_DIM, ACT_DIM = 3, 1  # Pendulum-v1


def make_base_env() -> TransformedEnv:
    """Pendulum-v1 with float32 entries: the cheap real env of the contract tests."""
    return TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())


def make_env(ensemble: RewardModelEnsemble, standardize: bool = False) -> TransformedEnv:
    """The base env with the learned reward computed inside it (the in-worker layout)."""
    return TransformedEnv(
        GymEnv("Pendulum-v1"), Compose(DoubleToFloat(), RewardModelTransform(ensemble, standardize=standardize))
    )


def make_ensemble(seed: int = 0, **kwargs) -> RewardModelEnsemble:
    return RewardModelEnsemble(OBS_DIM, ACT_DIM, num_cells=16, depth=2, seed=seed, **kwargs)


def expected_rewards(ensemble: RewardModelEnsemble, observation: torch.Tensor, action: torch.Tensor):
    """Mean and std over members of r_m(s, a) ``[*B, 1]``, each member run as its own nn.Sequential
    (an independent computation from the ensemble's vectorised one)."""
    x = torch.cat([observation, action], -1)
    with torch.no_grad():
        rewards = torch.stack([ensemble.member_module(m)(x) for m in range(ensemble.num_members)])
    return rewards.mean(0), rewards.std(0, correction=0)
