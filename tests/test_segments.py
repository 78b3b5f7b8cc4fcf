"""TrajectoryBuffer: episode splitting and segment sampling."""

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_annopref.data.segments import TrajectoryBuffer


def collected(episode_lengths, *, first_id=0, obs_dim=3, act_dim=2, done_key=("next", "done"), trailing_open=0):
    """Transitions [T] whose observation is (episode id, step index, noise): episode
    boundaries are readable from the data. ``trailing_open`` steps of a further
    episode end the batch without a done flag."""
    obs, done = [], []
    lengths = list(episode_lengths) + ([trailing_open] if trailing_open else [])
    for i, length in enumerate(lengths):
        step = torch.arange(length, dtype=torch.float32)
        o = torch.randn(length, obs_dim)
        o[:, 0], o[:, 1] = first_id + i, step
        obs.append(o)
        d = torch.zeros(length, 1, dtype=torch.bool)
        if i < len(episode_lengths):
            d[-1] = True
        done.append(d)
    obs, done = torch.cat(obs), torch.cat(done)
    n = obs.shape[0]
    return TensorDict(
        {
            "observation": obs,
            "action": obs[:, :1].expand(n, act_dim) * 10,  # action = 10 * episode id
            ("next", "reward"): (obs[:, 1:2] / 100),  # reward = step / 100, shape [T, 1]
            done_key: done,
        },
        batch_size=[n],
    )


def check_segments(queries, T):
    for s in ("segment_0", "segment_1"):
        obs = queries[s, "observation"]
        assert obs.shape[1] == T and obs.dtype == torch.float32
        episode, step = obs[..., 0], obs[..., 1]
        assert (episode == episode[:, :1]).all(), "a segment crosses an episode boundary"
        assert (step.diff(dim=1) == 1).all(), "a segment's steps are not consecutive"
        assert torch.equal(queries[s, "env_reward"], step / 100)
        assert torch.equal(queries[s, "action"], 10 * episode[..., None].expand(-1, -1, 2))


def test_splits_episodes_at_done_flags():
    buffer = TrajectoryBuffer(10, 5, seed=0)
    buffer.extend(collected([7, 3, 9], trailing_open=4))
    episodes = buffer.episodes()
    assert [ep.batch_size[0] for ep in episodes] == [7, 3, 9, 4]
    for i, ep in enumerate(episodes):
        assert (ep["observation"][:, 0] == i).all()
        assert torch.equal(ep["observation"][:, 1], torch.arange(ep.batch_size[0], dtype=torch.float32))
        assert ep["env_reward"].shape == ep.batch_size
    assert buffer.episode_returns().tolist() == pytest.approx([sum(range(L)) / 100 for L in (7, 3, 9)])
    assert buffer.mean_episode_return(last=2) == pytest.approx((sum(range(3)) + sum(range(9))) / 200)


def test_an_episode_continues_across_batches():
    buffer = TrajectoryBuffer(10, 5, seed=0)
    data = collected([12])
    buffer.extend(data[:5])
    assert [ep.batch_size[0] for ep in buffer.episodes()] == [5]  # running
    buffer.extend(data[5:])
    (episode,) = buffer.episodes()
    assert torch.equal(episode["observation"], data["observation"])
    assert buffer.episode_returns().numel() == 1


def test_several_streams_and_other_done_flags():
    buffer = TrajectoryBuffer(10, 4, seed=0)
    a = collected([6], first_id=0, done_key=("next", "terminated"), trailing_open=4)
    b = collected([3], first_id=10, done_key=("next", "terminated"), trailing_open=7)
    buffer.extend(torch.stack([a, b]))  # [num_envs=2, T=10]
    assert sorted(ep.batch_size[0] for ep in buffer.episodes()) == [3, 4, 6, 7]
    with pytest.raises(ValueError, match="stream"):
        buffer.extend(a)


def test_keeps_the_most_recent_episodes():
    buffer = TrajectoryBuffer(3, 2, seed=0)
    buffer.extend(collected([4, 5, 6, 7]))
    assert [ep["observation"][0, 0].item() for ep in buffer.episodes()] == [1, 2, 3]
    buffer.extend(collected([2], first_id=4, trailing_open=3))  # a finished one and a running one
    assert [ep["observation"][0, 0].item() for ep in buffer.episodes()] == [3, 4, 5]
    assert len(buffer) == 3


def test_segments_lie_inside_one_episode_and_carry_the_true_reward():
    buffer = TrajectoryBuffer(10, 8, seed=0)
    buffer.extend(collected([20, 9, 30, 8], trailing_open=12))
    queries = buffer.sample(500)
    assert queries.batch_size == torch.Size([500])
    check_segments(queries, 8)
    check_segments(buffer.sample(50, segment_length=12), 12)


def test_every_window_is_equally_likely():
    # Windows of 5 steps: 6 in an episode of 10, 1 in one of 5, none in one of 3.
    buffer = TrajectoryBuffer(10, 5, seed=0)
    buffer.extend(collected([10, 5, 3]))
    queries = buffer.sample(7000)
    episode = torch.cat([queries[s, "observation"][:, 0, 0] for s in ("segment_0", "segment_1")])
    start = torch.cat([queries[s, "observation"][:, 0, 1] for s in ("segment_0", "segment_1")])
    assert not (episode == 2).any()
    n = episode.numel()
    for e, s in [(0, t) for t in range(6)] + [(1, 0)]:
        share = ((episode == e) & (start == s)).float().mean().item()
        assert abs(share - 1 / 7) < 4.5 * math.sqrt((1 / 7) * (6 / 7) / n)


def test_running_episodes_can_be_left_out():
    buffer = TrajectoryBuffer(10, 5, include_ongoing=False, seed=0)
    buffer.extend(collected([6], trailing_open=20))
    episodes = buffer.sample(200)["segment_0", "observation"][:, 0, 0]
    assert (episodes == 0).all()


def test_short_episodes_are_never_sampled_and_none_long_enough_raises():
    buffer = TrajectoryBuffer(10, 50, seed=0)
    buffer.extend(collected([20, 30]))
    with pytest.raises(ValueError, match="longest: 30"):
        buffer.sample(4)
    check_segments(buffer.sample(4, segment_length=25), 25)


def test_seeded():
    data = collected([30, 40])
    a, b = TrajectoryBuffer(seed=3, segment_length=10), TrajectoryBuffer(seed=3, segment_length=10)
    a.extend(data)
    b.extend(data)
    assert (a.sample(16) == b.sample(16)).all()


def test_state_round_trip():
    buffer = TrajectoryBuffer(10, 5, seed=0)
    buffer.extend(collected([8, 9], trailing_open=3))
    restored = TrajectoryBuffer(10, 5, seed=1)
    restored.load_state_dict(buffer.state_dict())
    more = collected([4], first_id=2)
    restored.extend(more)  # continues the running episode
    buffer.extend(more)
    assert [ep.batch_size[0] for ep in restored.episodes()] == [8, 9, 7]
    assert (restored.sample(10) == buffer.sample(10)).all()


def test_custom_true_reward_key():
    data = collected([12])
    data["next", "env_reward"] = data.pop(("next", "reward"))
    buffer = TrajectoryBuffer(10, 5, reward_key=("next", "env_reward"), seed=0)
    buffer.extend(data)
    check_segments(buffer.sample(10), 5)


def test_bad_inputs():
    with pytest.raises(ValueError, match="max_episodes"):
        TrajectoryBuffer(0)
    with pytest.raises(ValueError, match="segment_length"):
        TrajectoryBuffer(10, -1)
    buffer = TrajectoryBuffer(10, 5)
    data = collected([12])
    with pytest.raises(KeyError, match="done flags"):
        buffer.extend(data.exclude(("next", "done")))
    with pytest.raises(KeyError, match="reward"):
        buffer.extend(data.exclude(("next", "reward")))
    with pytest.raises(ValueError, match="batch"):
        buffer.extend(data[0])
    with pytest.raises(ValueError, match="num_pairs"):
        buffer.sample(0)
    with pytest.raises(RuntimeError, match="finished"):
        buffer.mean_episode_return()


def test_with_a_torchrl_collector():
    pytest.importorskip("gymnasium")
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1")  # truncates after 200 steps
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=150, total_frames=450)
    buffer = TrajectoryBuffer(10, 50, seed=0)
    rewards = []
    for data in collector:
        buffer.extend(data)
        rewards.append(data["next", "reward"].squeeze(-1))
    collector.shutdown()
    assert [ep.batch_size[0] for ep in buffer.episodes()] == [200, 200, 50]
    assert torch.allclose(torch.cat([ep["env_reward"] for ep in buffer.episodes()]), torch.cat(rewards))
    queries = buffer.sample(4)
    assert queries["segment_1", "observation"].shape == (4, 50, 3)
    assert queries["segment_1", "action"].shape == (4, 50, 1)


def test_extra_keys_are_carried_into_segments_unchanged():
    steps = 12
    td = TensorDict(
        {
            "observation": torch.randn(steps, 3),
            "action": torch.randn(steps, 1),
            "physics": torch.arange(steps * 2, dtype=torch.float64).reshape(steps, 2),
            "next": {"reward": torch.randn(steps, 1), "done": torch.zeros(steps, 1, dtype=torch.bool)},
        },
        batch_size=[steps],
    )
    buffer = TrajectoryBuffer(segment_length=4, extra_keys=["physics"], seed=0)
    buffer.extend(td)
    queries = buffer.sample(5)
    physics, obs = queries["segment_0", "physics"], queries["segment_0", "observation"]
    assert physics.dtype == torch.float64 and physics.shape == (5, 4, 2)
    start = (physics[:, 0, 0] / 2).long()  # physics row i holds 2i, 2i+1
    index = start[:, None] + torch.arange(4)
    assert torch.equal(obs, td["observation"][index])
    with pytest.raises(KeyError, match="extra key"):
        TrajectoryBuffer(extra_keys=["qpos"]).extend(td)


def test_dropping_the_running_episodes_keeps_the_finished_ones_and_starts_new_ones_apart():
    buffer = TrajectoryBuffer(10, segment_length=2, seed=0)
    steps = torch.arange(10.0)
    done = torch.zeros(10, dtype=torch.bool)
    done[3] = True  # one finished episode of 4 steps, one running of 6
    buffer.extend(
        TensorDict(
            {
                "observation": steps.unsqueeze(-1),
                "action": steps.unsqueeze(-1),
                "next": {"reward": steps.unsqueeze(-1), "done": done.unsqueeze(-1)},
            },
            [10],
        )
    )
    assert [len(ep) for ep in buffer.episodes()] == [4, 6]
    buffer.drop_running_episodes()
    assert [len(ep) for ep in buffer.episodes()] == [4] and len(buffer) == 1
    more = TensorDict(
        {
            "observation": -steps[:3].unsqueeze(-1),
            "action": steps[:3].unsqueeze(-1),
            "next": {"reward": steps[:3].unsqueeze(-1), "done": torch.zeros(3, 1, dtype=torch.bool)},
        },
        [3],
    )
    buffer.extend(more)
    running = buffer.episodes()[-1]
    assert torch.equal(running["observation"].squeeze(-1), -steps[:3])  # a new episode, not the old one's tail
