"""StateEntropyReward against a brute-force k-NN and a two-pass standard deviation."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_annopref import StateEntropyReward


def brute_force_knn(states: torch.Tensor, reference: torch.Tensor, k: int) -> list[float]:
    """For each state, every distance to the references sorted in Python; the k+1-th (itself first)."""
    out = []
    for s in states.tolist():
        distances = sorted(math.dist(s, r) for r in reference.tolist())
        out.append(distances[k])
    return out


@pytest.mark.parametrize("chunk", [7, 10_000])
def test_rewards_are_the_knn_distance_over_the_running_std(chunk):
    g = torch.Generator().manual_seed(0)
    reference = torch.randn(60, 4, generator=g, dtype=torch.float64)
    intrinsic = StateEntropyReward(lambda: reference, k=3, chunk=chunk)
    seen = []
    for rows in (torch.arange(0, 10), torch.arange(10, 25)):
        batch = TensorDict({"observation": reference[rows]}, [len(rows)])
        reward = intrinsic(batch)["next", "reward"]
        assert reward.shape == (len(rows), 1)
        seen += brute_force_knn(reference[rows], reference, k=3)
        mean = sum(seen) / len(seen)
        std = math.sqrt(sum((d - mean) ** 2 for d in seen) / len(seen))
        expected = torch.tensor(brute_force_knn(reference[rows], reference, k=3), dtype=torch.float64) / std
        torch.testing.assert_close(reward.squeeze(-1), expected)
    assert int(intrinsic.count) == 25


def test_reads_a_replay_buffer_of_any_storage_shape_and_keeps_its_statistics_in_the_state_dict():
    g = torch.Generator().manual_seed(1)
    states = torch.randn(2, 15, 3, generator=g)
    replay = ReplayBuffer(storage=LazyTensorStorage(100, ndim=2), batch_size=6)
    replay.extend(TensorDict({"observation": states}, [2, 15]))
    intrinsic = StateEntropyReward(replay, k=2)
    assert intrinsic.reference_states().shape == (30, 3)
    batch = TensorDict({"observation": states[0, :4]}, [4])
    first = intrinsic(batch.clone())["next", "reward"]
    expected = torch.tensor(brute_force_knn(states[0, :4], states.reshape(-1, 3), k=2))
    torch.testing.assert_close(first.squeeze(-1) * float(intrinsic.m2.div(intrinsic.count).sqrt()), expected)

    copy = StateEntropyReward(replay, k=2)
    copy.load_state_dict(intrinsic.state_dict())
    torch.testing.assert_close(copy(batch.clone())["next", "reward"], intrinsic(batch.clone())["next", "reward"])


def test_refuses_too_few_references_and_an_empty_buffer():
    with pytest.raises(ValueError, match="more than k=5 reference states, got 4"):
        StateEntropyReward(lambda: torch.zeros(4, 2))(TensorDict({"observation": torch.zeros(1, 2)}, [1]))
    with pytest.raises(RuntimeError, match="replay buffer is empty"):
        StateEntropyReward(ReplayBuffer(storage=LazyTensorStorage(10)))(
            TensorDict({"observation": torch.zeros(1, 2)}, [1])
        )
    with pytest.raises(ValueError, match="k must be a positive int"):
        StateEntropyReward(lambda: torch.zeros(4, 2), k=0)
