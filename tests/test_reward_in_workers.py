"""The recipe's ``env.reward_in_workers``: the learned reward computed in each copy of a batched env, kept current."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from recipes.checkpoint import load_replay_buffer
from recipes.config_schema import ConfigError, validate_config
from recipes.envs import env_dims, make_env
from recipes.reward_learning import make_reward_learning
from recipes.sac_annopref import run
from test_recipe import tiny_cfg
from torchrl_annopref import RewardModelTransform

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

WORKERS = ["env.num_envs=2", "collector.frames_per_batch=2", "env.reward_in_workers=true"]


def test_reward_in_workers_needs_a_batched_env(tmp_path):
    with pytest.raises(ConfigError, match=r"env.reward_in_workers: true needs env.num_envs > 1"):
        validate_config(tiny_cfg(tmp_path / "run", "env.reward_in_workers=true"))


@pytest.mark.parametrize("batched", ["serial", pytest.param("parallel", marks=pytest.mark.slow)])
def test_each_copy_computes_the_learned_reward_and_sync_reaches_it(tmp_path, batched):
    cfg = tiny_cfg(tmp_path, *WORKERS, f"env.batched={batched}")
    ensemble, _, _ = make_reward_learning(*env_dims(cfg.env), cfg, seed=0)
    env = make_env(cfg.env, 0, ensemble, standardize_reward=True, num_envs=2, reward_in_workers=True)
    relabeller = RewardModelTransform(ensemble, standardize=True)
    try:
        assert not any(isinstance(t, RewardModelTransform) for t in env.transform)  # none outside the workers
        check_env_specs(env)
        relabeller.reward_loc.fill_(0.5)  # a refit of the standardisation, as a round's relabel does
        assert relabeller.sync_workers(env) == 2
        td = env.rollout(3)
        with torch.no_grad():
            rewards = ensemble.member_rewards(td["observation"], td["action"])
        torch.testing.assert_close(td["next", "reward"].squeeze(-1), rewards.mean(0) - 0.5)
        torch.testing.assert_close(td["next", "reward_std"].squeeze(-1), rewards.std(0, correction=0))
        assert "env_reward" in td["next"].keys()
    finally:
        env.close()


@pytest.mark.parametrize("batched", ["serial", pytest.param("parallel", marks=pytest.mark.slow)])
def test_a_run_with_the_reward_in_the_workers_keeps_their_copies_current(tmp_path, batched):
    # Every stored transition carries the current learned reward: those before the last round as
    # relabelled in this process, those after it as the workers computed them, with the statistics
    # the last round refit (stale copies would write them with the identity standardisation).
    # 3 rounds of 4 labels 100 frames apart, then 100 frames more with the last round's reward.
    summary = run(
        tiny_cfg(tmp_path, *WORKERS, f"env.batched={batched}", "reward.standardize=true", "collector.total_frames=400")
    )
    assert summary["step"] == 400 and summary["labels"] == 12
    cfg = tiny_cfg(tmp_path)
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    ensemble, _, _ = make_reward_learning(*env_dims(cfg.env), cfg, seed=0)
    ensemble.load_state_dict(checkpoint["feedback"]["trainer"]["reward_model"])
    standardization = checkpoint["feedback"]["relabelling"]["standardization"]
    loc, scale = standardization["reward_loc"], standardization["reward_scale"]
    assert scale != 1.0  # refit by the rounds
    stored = load_replay_buffer(cfg, tmp_path, checkpoint)[:]
    with torch.no_grad():
        mean = ensemble.member_rewards(stored["observation"], stored["action"]).mean(0).unsqueeze(-1)
    torch.testing.assert_close(stored["next", "reward"], (mean - loc) / scale)
