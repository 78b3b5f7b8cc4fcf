"""Query selection against a brute-force, loop-based computation."""

import math
import re
import statistics

import pytest
import torch
from tensordict import TensorDict

from torchrl_annopref.queries import (
    SELECTION_METHODS,
    disagreement_scores,
    entropy_scores,
    member_preference_logits,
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
        {
            s: {"observation": torch.randn(n, T, OBS, generator=g) * 2, "action": torch.randn(n, T, ACT, generator=g)}
            for s in ("segment_0", "segment_1")
        },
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


def test_defaults_are_disagreement_over_ten_times_the_queries(candidates, ensemble):
    top = disagreement_scores(candidates, ensemble).topk(4).indices
    assert torch.equal(select_indices(candidates, ensemble, 4), top)
    assert torch.equal(
        select_queries(candidates, ensemble, 4)["segment_0", "action"], candidates["segment_0", "action"][top]
    )
    buffer = RecordingBuffer(candidates)
    out = sample_queries(buffer, ensemble, 6)
    assert buffer.requests == [(60, None)]  # B-Pref's large batch: 10 x num_queries
    assert torch.equal(
        out["segment_1", "observation"], select_queries(candidates, ensemble, 6)["segment_1", "observation"]
    )


def test_sample_queries_forwards_method_and_segment_length(candidates, ensemble):
    buffer = RecordingBuffer(candidates)
    out = sample_queries(buffer, ensemble, 3, "entropy", large_batch=20, segment_length=T)
    assert buffer.requests == [(60, T)]
    top = entropy_scores(candidates, ensemble).topk(3).indices
    assert torch.equal(out["segment_0", "observation"], candidates["segment_0", "observation"][top])
    sample_queries(buffer, ensemble, 60, "entropy", large_batch=1)  # the smallest pool: every candidate
    assert buffer.requests[-1] == (60, None)


def test_select_queries_draws_uniform_subsets_from_its_generator(candidates):
    chosen = select_queries(candidates, None, 5, "uniform", generator=torch.Generator().manual_seed(9))
    index = select_indices(candidates, None, 5, "uniform", generator=torch.Generator().manual_seed(9))
    assert torch.equal(chosen["segment_0", "action"], candidates["segment_0", "action"][index])


def test_one_query_or_every_candidate_can_be_selected(candidates, ensemble):
    scores = disagreement_scores(candidates, ensemble)
    assert select_indices(candidates, ensemble, 1).tolist() == [scores.argmax().item()]
    assert torch.equal(select_indices(candidates, ensemble, 60), scores.argsort(descending=True))


def test_predictive_entropy_of_saturated_predictions_is_finite_and_lowest():
    # identity-output members with large weights: P is exactly 0 or 1 in float32 for most pairs
    ens = RewardModelEnsemble(OBS, ACT, num_members=2, num_cells=[4], output_activation="identity", seed=0)
    with torch.no_grad():
        ens.weights[-1].mul_(500.0)
    g = torch.Generator().manual_seed(1)
    pairs = TensorDict(
        {
            s: {"observation": torch.randn(20, T, OBS, generator=g), "action": torch.randn(20, T, ACT, generator=g)}
            for s in ("segment_0", "segment_1")
        },
        batch_size=[20],
    )
    pairs["segment_1"][1] = pairs["segment_0"][1].clone()  # equal segments: P = 1/2, the most uncertain pair
    p = torch.sigmoid(member_preference_logits(pairs, ens)).mean(0)
    assert (p == 1).any() and (p == 0).any()
    scores = predictive_entropy_scores(pairs, ens)
    assert torch.isfinite(scores).all() and (scores >= 0).all()
    assert scores[1].item() == pytest.approx(math.log(2))
    assert scores[(p == 0) | (p == 1)].max() < 1e-5


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_queries": True}, "num_queries must be a positive int, got True."),
        ({"num_queries": 2.0}, "num_queries must be a positive int, got 2.0."),
        ({"large_batch": True}, "large_batch must be a positive int, got True."),
        ({"large_batch": 0}, "large_batch must be a positive int, got 0."),
    ],
)
def test_sample_queries_refuses_non_int_counts_by_name(candidates, ensemble, kwargs, message):
    kwargs = {"num_queries": 3, **kwargs}
    with pytest.raises(ValueError, match=re.escape(message)):
        sample_queries(RecordingBuffer(candidates), ensemble, method="entropy", **kwargs)


def test_member_preference_logits_are_signed_towards_segment_1(candidates, ensemble):
    # The scores are symmetric in the logit's sign (std, entropy of p and 1 - p), so the sign is checked here:
    # z_m = R_m(σ1) − R_m(σ0), positive where member m prefers σ1.
    logits = member_preference_logits(candidates, ensemble)
    assert logits.shape == (ensemble.num_members, candidates.batch_size[0])
    with torch.no_grad():
        for m in range(ensemble.num_members):
            net = ensemble.member_module(m)
            returns = [
                net(torch.cat([candidates[s, "observation"], candidates[s, "action"]], -1)).squeeze(-1).sum(-1)
                for s in ("segment_0", "segment_1")
            ]
            torch.testing.assert_close(logits[m], returns[1] - returns[0], rtol=1e-5, atol=1e-5)
    swapped = (
        candidates.clone()
        .rename_key_("segment_0", "tmp")
        .rename_key_("segment_1", "segment_0")
        .rename_key_("tmp", "segment_1")
    )
    torch.testing.assert_close(member_preference_logits(swapped, ensemble), -logits)
