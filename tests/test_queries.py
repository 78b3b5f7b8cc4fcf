"""Query selection against a brute-force, loop-based computation."""

import math
import statistics

import pytest
import torch
from tensordict import TensorDict

from torchrl_annopref.queries import (
    SELECTION_METHODS,
    disagreement_scores,
    entropy_scores,
    predictive_entropy_scores,
    sample_queries,
    select_indices,
    select_queries,
)
from torchrl_annopref.reward.ensemble import RewardModelEnsemble

OBS, ACT, T = 4, 2, 6


@pytest.fixture(scope="module")
def ensemble():
    return RewardModelEnsemble(OBS, ACT, num_members=4, num_cells=16, depth=2, seed=0)


@pytest.fixture(scope="module")
def candidates():
    g = torch.Generator().manual_seed(0)
    n = 60
    return TensorDict(
        {s: {"observation": torch.randn(n, T, OBS, generator=g) * 2, "action": torch.randn(n, T, ACT, generator=g)}
         for s in ("segment_0", "segment_1")},
        batch_size=[n],
    )


def entropy(p: float) -> float:
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


def brute_force_scores(candidates, ensemble):
    """Per pair and member, with the members as separate nn.Sequential copies."""
    members = [ensemble.member_module(m) for m in range(ensemble.num_members)]
    scores = {"disagreement": [], "entropy": [], "predictive_entropy": []}
    with torch.no_grad():
        for i in range(candidates.batch_size[0]):
            probs = []
            for net in members:
                returns = []
                for s in ("segment_0", "segment_1"):
                    total = 0.0
                    for t in range(T):
                        x = torch.cat([candidates[s, "observation"][i, t], candidates[s, "action"][i, t]])
                        total += net(x).item()
                    returns.append(total)
                probs.append(1 / (1 + math.exp(-(returns[1] - returns[0]))))
            scores["disagreement"].append(statistics.pstdev(probs))
            scores["entropy"].append(statistics.fmean(entropy(p) for p in probs))
            scores["predictive_entropy"].append(entropy(statistics.fmean(probs)))
    return scores


def test_scores_and_selection_match_brute_force(candidates, ensemble):
    expected = brute_force_scores(candidates, ensemble)
    computed = {
        "disagreement": disagreement_scores(candidates, ensemble),
        "entropy": entropy_scores(candidates, ensemble),
        "predictive_entropy": predictive_entropy_scores(candidates, ensemble),
    }
    k = 10
    for method, values in expected.items():
        assert torch.allclose(computed[method].double(), torch.tensor(values, dtype=torch.double), atol=1e-5)
        top = sorted(range(len(values)), key=lambda i: -values[i])[:k]
        assert select_indices(candidates, ensemble, k, method).tolist() == top
        chosen = select_queries(candidates, ensemble, k, method)
        assert chosen.batch_size == torch.Size([k])
        assert torch.equal(chosen["segment_1", "observation"], candidates["segment_1", "observation"][top])


def test_scores_do_not_track_gradients(candidates, ensemble):
    assert not disagreement_scores(candidates, ensemble).requires_grad


def test_uniform_is_a_seeded_subset(candidates):
    a = select_indices(candidates, None, 20, "uniform", generator=torch.Generator().manual_seed(1))
    b = select_indices(candidates, None, 20, "uniform", generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.unique().numel() == 20 and a.max() < 60


class RecordingBuffer:
    def __init__(self, candidates):
        self.candidates, self.requests = candidates, []

    def sample(self, num_pairs, segment_length=None):
        self.requests.append((num_pairs, segment_length))
        return self.candidates[:num_pairs]


def test_sample_queries_scores_a_pool_of_large_batch_times_num_queries(candidates, ensemble):
    buffer = RecordingBuffer(candidates)
    out = sample_queries(buffer, ensemble, 5, "disagreement", large_batch=12)
    assert buffer.requests == [(60, None)] and out.batch_size == torch.Size([5])
    top = disagreement_scores(candidates, ensemble).topk(5).indices
    assert torch.equal(out["segment_0", "action"], candidates["segment_0", "action"][top])
    sample_queries(buffer, ensemble, 5, "uniform", segment_length=T)
    assert buffer.requests[-1] == (5, T)


def test_bad_inputs(candidates, ensemble):
    assert set(SELECTION_METHODS) == {"uniform", "disagreement", "entropy", "predictive_entropy"}
    with pytest.raises(ValueError, match="method"):
        select_queries(candidates, ensemble, 5, "kcenter")
    with pytest.raises(ValueError, match="num_queries"):
        select_queries(candidates, ensemble, 0, "entropy")
    with pytest.raises(ValueError, match="61"):
        select_queries(candidates, ensemble, 61, "entropy")
    with pytest.raises(ValueError, match="large_batch"):
        sample_queries(RecordingBuffer(candidates), ensemble, 5, "entropy", large_batch=0)
