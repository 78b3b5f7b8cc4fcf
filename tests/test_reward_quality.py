"""torchrl_annopref.evaluation.reward_quality: correlations against scipy, the replay buffer's last items, held-out
pairs that share no step with a label, preference accuracy against a brute-force loop."""

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_annopref import RewardModelEnsemble, TrajectoryBuffer
from torchrl_annopref.evaluation import (
    NoHeldOutWindow,
    held_out_pairs,
    recent_transitions,
    reward_quality,
    step_correlations,
)


def test_step_correlations_equal_scipys_with_and_without_ties():
    rng = np.random.default_rng(0)
    x = rng.normal(size=200)
    y = 0.5 * x + rng.normal(size=200)
    pearson, spearman = step_correlations(torch.tensor(x), torch.tensor(y)).tolist()
    assert pearson == pytest.approx(stats.pearsonr(x, y).statistic, abs=1e-12)
    assert spearman == pytest.approx(stats.spearmanr(x, y).statistic, abs=1e-12)
    tied_x, tied_y = rng.integers(0, 4, 50).astype(float), rng.integers(0, 3, 50).astype(float)  # many ties
    _, spearman = step_correlations(torch.tensor(tied_x, dtype=torch.float32), torch.tensor(tied_y)).tolist()
    assert spearman == pytest.approx(stats.spearmanr(tied_x, tied_y).statistic, abs=1e-12)
    assert np.isnan(step_correlations(torch.ones(5), torch.arange(5.0))).all()  # a constant reward: no correlation
    with pytest.raises(ValueError, match="same length >= 2, got 3 and 4 values"):
        step_correlations(torch.zeros(3), torch.zeros(4))


def test_recent_transitions_are_the_last_written_before_and_after_the_storage_wraps():
    rb = ReplayBuffer(storage=LazyTensorStorage(5))
    rb.extend(TensorDict(step=torch.arange(3), batch_size=[3]))
    assert recent_transitions(rb, 2)["step"].tolist() == [1, 2]
    assert recent_transitions(rb, 10)["step"].tolist() == [0, 1, 2]  # fewer held than asked: all
    rb.extend(TensorDict(step=torch.arange(3, 12), batch_size=[9]))  # 12 written into 5 slots
    assert recent_transitions(rb, 4)["step"].tolist() == [8, 9, 10, 11]
    assert recent_transitions(rb, 5)["step"].tolist() == [7, 8, 9, 10, 11]
    with pytest.raises(ValueError, match="the replay buffer is empty"):
        recent_transitions(ReplayBuffer(storage=LazyTensorStorage(5)), 2)


def filled_pool(episodes=4, length=12, segment_length=4, seed=0) -> TrajectoryBuffer:
    """A pool of ``episodes`` finished episodes whose observation's first entry is the global step index."""
    steps = episodes * length
    obs = torch.randn(steps, 3)
    obs[:, 0] = torch.arange(steps, dtype=torch.float32)
    pool = TrajectoryBuffer(10, segment_length=segment_length, seed=seed)
    pool.extend(
        TensorDict(
            {
                "observation": obs,
                "action": torch.rand(steps, 1),
                "next": {"reward": torch.randn(steps), "done": torch.arange(steps) % length == length - 1},
            },
            [steps],
        )
    )
    return pool


def test_held_out_pairs_share_no_step_with_a_labelled_query_and_cover_every_other_window():
    pool = filled_pool()
    labelled = pool.sample(3)
    labelled_steps = {
        int(v) for root in ("segment_0", "segment_1") for v in labelled[root, "observation"][..., 0].flatten()
    }
    state = pool.generator.get_state()
    held_out = held_out_pairs(pool, 4000, labelled=labelled, seed=1)
    assert torch.equal(pool.generator.get_state(), state)  # the queries' stream is not touched
    starts = set()
    for root in ("segment_0", "segment_1"):
        index = held_out[root, "observation"][..., 0].long()  # [N, T] global steps
        assert (index[:, 1:] - index[:, :-1] == 1).all()  # consecutive steps
        assert (index[:, 0] // 12 == index[:, -1] // 12).all()  # inside one episode
        assert not set(index.flatten().tolist()) & labelled_steps  # no labelled step
        starts |= set(index[:, 0].tolist())
    # brute force: every window of 4 steps inside an episode of 12 with no labelled step is drawn (uniform draws)
    eligible = {
        e * 12 + s for e in range(4) for s in range(9) if not set(range(e * 12 + s, e * 12 + s + 4)) & labelled_steps
    }
    assert starts == eligible
    again = held_out_pairs(pool, 4000, labelled=labelled, seed=1)
    assert torch.equal(
        again["segment_0", "observation"], held_out["segment_0", "observation"]
    )  # the same pool, the same pairs
    assert not torch.equal(
        held_out_pairs(pool, 4000, labelled=labelled, seed=2)["segment_0", "observation"],
        held_out["segment_0", "observation"],
    )
    rewards = held_out["segment_1", "env_reward"]
    assert rewards.shape == (4000, 4)


def test_held_out_pairs_refuse_a_pool_whose_every_window_is_labelled():
    pool = filled_pool(episodes=1, length=4, segment_length=4)
    with pytest.raises(NoHeldOutWindow, match="every window of the query pool's 1 episodes holds a labelled step"):
        held_out_pairs(pool, 2, labelled=pool.sample(1), seed=0)
    with pytest.raises(NoHeldOutWindow, match="no episode of segment_length=8 steps"):
        held_out_pairs(filled_pool(segment_length=8, length=6), 2)


def test_reward_quality_is_brute_force_accuracy_and_scipy_correlations_and_ignores_affine_changes():
    torch.manual_seed(0)
    ensemble = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0)
    obs, act = torch.randn(300, 3), torch.rand(300, 1)
    true = torch.randn(300)
    transitions = TensorDict({"observation": obs, "action": act, ("next", "env_reward"): true.unsqueeze(-1)}, [300])
    pool = filled_pool(episodes=6, length=20, segment_length=5)
    queries = held_out_pairs(pool, 200, seed=0)
    queries["segment_1", "env_reward"][:7] = queries["segment_0", "env_reward"][:7]  # 7 pairs tie on the true return
    quality = reward_quality(ensemble, transitions, queries)
    with torch.no_grad():
        learned = ensemble.member_rewards(obs, act).mean(0).numpy()
    assert quality["pearson"] == pytest.approx(stats.pearsonr(learned, true.numpy()).statistic, abs=1e-6)
    assert quality["spearman"] == pytest.approx(stats.spearmanr(learned, true.numpy()).statistic, abs=1e-6)
    correct = []
    for i in range(200) if torch.no_grad() else ():  # one pair at a time
        r = [
            float(
                ensemble.member_rewards(queries[f"segment_{j}", "observation"][i], queries[f"segment_{j}", "action"][i])
                .mean(0)
                .sum()
                .detach()
            )
            for j in (0, 1)
        ]
        t = [float(queries[f"segment_{j}", "env_reward"][i].sum()) for j in (0, 1)]
        if t[0] != t[1]:
            correct.append(0.5 if r[0] == r[1] else float((r[1] > r[0]) == (t[1] > t[0])))
    assert quality["pairs"] == len(correct) == 193
    assert quality["accuracy"] == pytest.approx(np.mean(correct), abs=1e-12)

    class Scaled(torch.nn.Module):  # the same reward standardised: a positive affine change
        def member_rewards(self, observation, action):
            return 3.0 * ensemble.member_rewards(observation, action) - 2.0

    scaled = reward_quality(Scaled(), transitions, queries)
    assert {k: v for k, v in scaled.items() if k != "spearman"} == pytest.approx(
        {k: v for k, v in quality.items() if k != "spearman"}, abs=1e-6
    )
    assert scaled["spearman"] == pytest.approx(
        quality["spearman"], abs=1e-3
    )  # float32 rounding may reorder close rewards
    assert set(reward_quality(ensemble, transitions)) == {"pearson", "spearman"}  # no queries, no accuracy
