"""RewardModelTransform(standardize=True): the reward SAC sees has the replay buffer's mean 0 and std 1,
refit at every relabel, identical on every storage, kept in the state_dict and shared with clones."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import ReplayBuffer

from test_transform_traps import STORAGES, _learned, _pendulum, stored, transitions
from torchrl_annopref import RewardModelEnsemble, RewardModelTransform


def filled(storage: str, ens, start=0):
    make_storage, ndim = STORAGES[storage]
    rb = ReplayBuffer(storage=make_storage())
    rb.extend(transitions(start, 5, ndim=ndim))
    return rb


def population_stats(values: torch.Tensor) -> tuple[float, float]:
    values = values.detach().double().flatten()
    return float(values.mean()), float(((values - values.mean()) ** 2).mean().sqrt())


@pytest.mark.parametrize("storage", STORAGES)
def test_after_a_relabel_the_stored_reward_has_mean_0_and_std_1(storage):
    ens = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
    transform = RewardModelTransform(ens, standardize=True)
    rb = filled(storage, ens)
    transform.relabel_replay_buffer(rb, batch_size=4)  # several chunks: the statistics span them all
    data = stored(rb)
    raw = _learned(ens, data)
    loc, scale = population_stats(raw)
    assert float(transform.reward_loc) == pytest.approx(loc, rel=1e-6)
    assert float(transform.reward_scale) == pytest.approx(scale, rel=1e-6)
    torch.testing.assert_close(data["next", "reward"], (raw - loc) / scale, rtol=1e-5, atol=1e-6)
    assert population_stats(data["next", "reward"]) == pytest.approx((0.0, 1.0), abs=1e-5)
    members = ens.member_rewards(data["observation"], data["action"])
    torch.testing.assert_close(data["next", "reward_std"], members.std(0, correction=0).unsqueeze(-1) / scale)
    torch.testing.assert_close(data["next", "env_reward"], (data["tid"].float() / 100).unsqueeze(-1))


def test_statistics_are_refit_at_every_relabel_and_applied_to_every_env_step():
    ens = RewardModelEnsemble(3, 1, num_cells=16, depth=1, seed=0)
    transform = RewardModelTransform(ens, standardize=True)
    env = _pendulum().append_transform(transform)
    rollout = env.rollout(5)
    torch.testing.assert_close(rollout["next", "reward"], _learned(ens, rollout))  # identity before any fit
    rb = ReplayBuffer(storage=STORAGES["lazy-tensor"][0]())
    rb.extend(env.rollout(20))
    transform.relabel_replay_buffer(rb)
    with torch.no_grad():
        ens.weights[-1].mul_(5.0)  # a reward update that makes the learned reward 5x larger
    transform.relabel_replay_buffer(rb)
    loc, scale = population_stats(_learned(ens, rb[:]))
    assert float(transform.reward_scale) == pytest.approx(scale, rel=1e-6)
    rollout = env.rollout(5)
    torch.testing.assert_close(rollout["next", "reward"], (_learned(ens, rollout) - loc) / scale, rtol=1e-5, atol=1e-6)


def test_the_statistics_are_in_the_state_dict_and_shared_with_clones():
    ens = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
    transform = RewardModelTransform(ens, standardize=True)
    clone = transform.clone()  # what TorchRL makes when a TransformedEnv wraps the training env
    transform.relabel_replay_buffer(filled("lazy-tensor", ens))
    assert float(clone.reward_scale) == float(transform.reward_scale) != 1.0
    restored = RewardModelTransform(ens, standardize=True)
    restored.load_state_dict(transform.state_dict())
    assert (float(restored.reward_loc), float(restored.reward_scale)) == (
        float(transform.reward_loc),
        float(transform.reward_scale),
    )


def test_a_constant_learned_reward_is_only_centred():
    ens = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
    with torch.no_grad():
        ens.weights[-1].zero_()  # every step gets the output bias: a constant reward
    transform = RewardModelTransform(ens, standardize=True)
    rb = filled("lazy-tensor", ens)
    transform.relabel_replay_buffer(rb)
    assert float(transform.reward_scale) == 1.0
    torch.testing.assert_close(stored(rb)["next", "reward"], torch.zeros(15, 1), atol=1e-6, rtol=0)


def test_without_standardize_the_reward_is_the_raw_ensemble_mean():
    ens = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    rb = filled("lazy-tensor", ens)
    transform.relabel_replay_buffer(rb)
    torch.testing.assert_close(stored(rb)["next", "reward"], _learned(ens, stored(rb)))
    assert (float(transform.reward_loc), float(transform.reward_scale)) == (0.0, 1.0)
