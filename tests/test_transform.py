import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import CatTensors, DoubleToFloat, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_annopref import RewardModelEnsemble, RewardModelTransform


def _dmc_env():
    pytest.importorskip("dm_control")
    from torchrl.envs import DMControlEnv

    env = DMControlEnv("walker", "walk")
    obs_keys = [k for k in env.observation_spec.keys()]
    return TransformedEnv(env, CatTensors(obs_keys, "observation", del_keys=True)).append_transform(DoubleToFloat())


def _gym_env():
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    from torchrl.envs import GymEnv

    return TransformedEnv(GymEnv("HalfCheetah-v5"), DoubleToFloat())


@pytest.mark.parametrize("make_env", [_dmc_env, _gym_env], ids=["dmc-walker-walk", "gym-halfcheetah"])
def test_env_specs_and_rewards(make_env):
    base = make_env()
    obs_dim = base.observation_spec["observation"].shape[-1]
    act_dim = base.action_spec.shape[-1]
    ens = RewardModelEnsemble(obs_dim, act_dim, num_cells=32, seed=0)
    env = make_env().append_transform(RewardModelTransform(ens))
    check_env_specs(env, seed=0)
    assert env.reward_keys == ["reward"]

    env.set_seed(1)
    torch.manual_seed(1)
    rollout = env.rollout(8)
    # learned reward of step t from (s_t, a_t)
    rewards = ens.member_rewards(rollout["observation"], rollout["action"])
    torch.testing.assert_close(rollout["next", "reward"], rewards.mean(0).unsqueeze(-1))
    torch.testing.assert_close(rollout["next", "reward_std"], rewards.std(0, correction=0).unsqueeze(-1))
    # the true reward is kept: replay the same actions in an identically seeded base env
    base.set_seed(1)
    td = base.reset()
    for t in range(8):
        td["action"] = rollout["action"][t]
        td = base.step(td)
        torch.testing.assert_close(rollout["next", "env_reward"][t], td["next", "reward"])
        td = td["next"]


def test_transform_shares_the_ensemble():
    ens = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    td = TensorDict(
        observation=torch.randn(4, 3),
        action=torch.randn(4, 1),
        next=TensorDict(reward=torch.zeros(4, 1), batch_size=[4]),
        batch_size=[4],
    )
    before = transform(td.clone())["next", "reward"]
    with torch.no_grad():
        ens.biases[-1].add_(0.5)  # a reward update, in place
    after = transform(td.clone())["next", "reward"]
    assert not torch.allclose(before, after)
    assert transform.reward_model is ens


def test_relabel_replay_buffer_in_place_keeps_true_reward():
    ens = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    n = 50
    data = TensorDict(
        observation=torch.randn(n, 3),
        action=torch.randn(n, 1),
        next=TensorDict(reward=torch.randn(n, 1), observation=torch.randn(n, 3), batch_size=[n]),
        batch_size=[n],
    )
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(data)
    assert transform.relabel_replay_buffer(rb, batch_size=16) == n
    stored = rb[:]
    expected = ens.member_rewards(data["observation"], data["action"]).mean(0).unsqueeze(-1)
    torch.testing.assert_close(stored["next", "reward"], expected)
    torch.testing.assert_close(stored["next", "env_reward"], data["next", "reward"])
    # a second relabel after a reward update moves nothing twice
    with torch.no_grad():
        ens.biases[-1].add_(0.3)
    transform.relabel_replay_buffer(rb)
    stored = rb[:]
    torch.testing.assert_close(stored["next", "env_reward"], data["next", "reward"])
    expected = ens.member_rewards(data["observation"], data["action"]).mean(0).unsqueeze(-1)
    torch.testing.assert_close(stored["next", "reward"], expected)


def test_missing_reward_is_an_error():
    transform = RewardModelTransform(RewardModelEnsemble(3, 1, num_cells=8))
    td = TensorDict(
        observation=torch.randn(2, 3), action=torch.randn(2, 1), next=TensorDict(batch_size=[2]), batch_size=[2]
    )
    with pytest.raises(KeyError, match="true reward"):
        transform(td)
