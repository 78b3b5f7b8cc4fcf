"""Proposed marks: the rule against hand-computed steps, determinism, counts, devices and refusals."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_annopref import (
    GroundTruthOracle,
    MarkProposer,
    MarkRestrictions,
    PreferenceKeys,
    RewardModelEnsemble,
    propose_marks,
)


class FirstFeatureReward(nn.Module):
    """Two members whose mean reward of a step is its first observation feature: r_0 = 2 x_0, r_1 = 0."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(2.0))  # where the model computes

    def member_rewards(self, observation, action):
        r = observation[..., 0] * self.scale
        return torch.stack([r, torch.zeros_like(r)])


def queries_with_rewards(r0, r1, preference=None, act_dim=1):
    """Queries [N] whose steps' first observation feature is the given per-step reward [N, T]."""
    r0, r1 = torch.as_tensor(r0, dtype=torch.float32), torch.as_tensor(r1, dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            seg: {
                "observation": torch.cat([r[..., None], torch.randn(*r.shape, 2, generator=g)], -1),
                "action": torch.randn(*r.shape, act_dim, generator=g),
                "env_reward": r.clone(),
            }
            for seg, r in (("segment_0", r0), ("segment_1", r1))
        },
        batch_size=[r0.shape[0]],
    )
    if preference is not None:
        td["preference"] = torch.as_tensor(preference, dtype=torch.float32)
    return td


def steps(mask: torch.Tensor) -> list:
    """The marked step indices of every segment of [N, 2, T] proposals."""
    return [[torch.nonzero(seg).flatten().tolist() for seg in pair] for pair in mask]


# Per-step rewards of one pair, T = 10; with fraction 0.2, k = 2 steps a segment.
R0 = [[0.0, 5.0, 1.0, -2.0, 3.0, 0.5, -1.0, 4.0, 2.0, 0.0]]  # return 12.5
R1 = [[1.0, -3.0, 6.0, 0.0, 2.0, -4.0, 7.0, 1.0, 0.0, 3.0]]  # return 13: the model prefers σ1
# The pair's mean: 25.5 / 20 = 1.275.
FIFTH = MarkRestrictions(fraction=0.2)


@pytest.mark.parametrize(
    "preference, mode, expected",
    [
        # σ1 preferred: σ0's two lowest rewards (-2 at 3, -1 at 6), σ1's two highest (7 at 6, 6 at 2).
        (1.0, "given", [[[3, 6], [2, 6]]]),
        # σ0 preferred: σ0's highest (5 at 1, 4 at 7), σ1's lowest (-4 at 5, -3 at 1).
        (0.0, "given", [[[1, 7], [1, 5]]]),
        # A tie: the steps farthest from the pair's mean 1.275: σ0 5 (3.725 at 1) and -2 (3.275 at 3);
        # σ1 7 (5.725 at 6) and -4 (5.275 at 5).
        (0.5, "given", [[[1, 3], [5, 6]]]),
        # The model's own preference is σ1 (13 > 12.5), whatever the label says.
        (0.0, "predicted", [[[3, 6], [2, 6]]]),
    ],
)
def test_the_rule_against_hand_computed_steps(preference, mode, expected):
    queries = queries_with_rewards(R0, R1, [preference])
    proposals = propose_marks(FirstFeatureReward(), queries, FIFTH, preference=mode)
    assert proposals.dtype == torch.bool and proposals.shape == (1, 2, 10)
    assert steps(proposals) == expected


def test_a_real_ensemble_whose_mean_reward_is_set_by_hand():
    # Two linear members (identity activations): r_0 = 3 x_0 + 1 and r_1 = -x_0 - 1, mean x_0.
    ensemble = RewardModelEnsemble(
        3, 1, num_members=2, num_cells=[1], activation="identity", output_activation="identity"
    )
    with torch.no_grad():
        for p in [*ensemble.weights, *ensemble.biases]:
            p.zero_()
        ensemble.weights[0][:, 0, 0] = 1.0  # h = x_0
        ensemble.weights[1][:, 0, 0] = torch.tensor([3.0, -1.0])
        ensemble.biases[1][:, 0] = torch.tensor([1.0, -1.0])
    queries = queries_with_rewards(R0, R1, [1.0])
    assert steps(propose_marks(ensemble, queries, FIFTH, preference="given")) == [[[3, 6], [2, 6]]]


def test_with_the_true_reward_as_the_model_the_proposals_are_the_ground_truth_oracles_marks():
    g = torch.Generator().manual_seed(1)
    n, T = 64, 50
    queries = queries_with_rewards(
        torch.randn(n, T, generator=g),
        torch.randn(n, T, generator=g),
        torch.tensor([0.0, 1.0, 0.5])[torch.randint(3, (n,), generator=g)],
    )
    restrictions = MarkRestrictions(fraction=0.1)
    proposals = propose_marks(FirstFeatureReward(), queries, restrictions, preference="given")
    marks = GroundTruthOracle(restrictions)(queries.clone())
    assert torch.equal(
        proposals, torch.stack([marks["segment_0", "explanation"], marks["segment_1", "explanation"]], 1)
    )


def test_ties_go_to_the_lower_step_index_and_calls_are_deterministic():
    flat = [[1.0] * 10]
    proposals = propose_marks(FirstFeatureReward(), queries_with_rewards(flat, flat, [1.0]), FIFTH, preference="given")
    assert steps(proposals) == [[[0, 1], [0, 1]]]
    ensemble = RewardModelEnsemble(3, 1, num_members=3, num_cells=16, depth=2, seed=4)
    g = torch.Generator().manual_seed(2)
    queries = queries_with_rewards(torch.randn(32, 50, generator=g), torch.randn(32, 50, generator=g))
    first = propose_marks(ensemble, queries)
    assert torch.equal(first, propose_marks(ensemble, queries.clone()))
    copy = RewardModelEnsemble(3, 1, num_members=3, num_cells=16, depth=2, seed=4)
    assert torch.equal(first, propose_marks(copy, queries))  # a function of the weights alone


def test_the_predicted_preference_is_the_ensemble_means():
    ensemble = RewardModelEnsemble(3, 1, num_members=3, num_cells=16, depth=2, seed=5)
    g = torch.Generator().manual_seed(3)
    queries = queries_with_rewards(torch.randn(40, 20, generator=g), torch.randn(40, 20, generator=g))
    with torch.no_grad():
        returns = [
            ensemble.member_rewards(queries[s, "observation"], queries[s, "action"]).mean(0).sum(-1)
            for s in ("segment_0", "segment_1")
        ]
    queries["preference"] = (returns[1] > returns[0]).float()
    assert 0 < queries["preference"].sum() < 40  # both directions occur
    assert torch.equal(propose_marks(ensemble, queries), propose_marks(ensemble, queries, preference="given"))


@pytest.mark.parametrize(
    "restrictions, count",
    [
        (None, 5),  # 10 % of 50
        (MarkRestrictions(fraction=0.25), 13),  # round half up of 12.5
        (MarkRestrictions(fraction=0.5, max_marks=3), 3),
        (MarkRestrictions(fraction=None, max_marks=7), 7),
    ],
)
def test_each_segment_gets_the_count_of_the_restrictions(restrictions, count):
    g = torch.Generator().manual_seed(4)
    queries = queries_with_rewards(torch.randn(6, 50, generator=g), torch.randn(6, 50, generator=g))
    proposals = propose_marks(FirstFeatureReward(), queries, restrictions)
    assert proposals.sum(-1).tolist() == [[count, count]] * 6


def test_spans_place_the_count_in_at_most_that_many_runs():
    g = torch.Generator().manual_seed(5)
    queries = queries_with_rewards(torch.randn(20, 50, generator=g), torch.randn(20, 50, generator=g), torch.ones(20))
    restrictions = MarkRestrictions(fraction=0.2, num_spans=2)
    proposals = propose_marks(FirstFeatureReward(), queries, restrictions, preference="given")
    assert (proposals.sum(-1) == 10).all()
    starts = proposals[..., 0].long() + (proposals[..., 1:] & ~proposals[..., :-1]).sum(-1)
    assert (starts <= 2).all() and (starts == 2).any()
    # The same placement as the restrictions give the scores of the rule (here: σ1's rewards, σ0's negated).
    scores = torch.stack([-queries["segment_0", "env_reward"], queries["segment_1", "env_reward"]], 1)
    assert torch.equal(proposals, restrictions(scores))


def test_proposer_writes_the_proposals_under_the_schema_and_leaves_the_marks():
    keys = PreferenceKeys(segment_0="left", observation="obs", proposal="suggested")
    queries = queries_with_rewards(R0, R1, [1.0])
    queries["segment_0", "explanation"] = torch.zeros(1, 10, dtype=torch.bool)
    queries = PreferenceKeys().rename(queries, keys)
    proposer = MarkProposer(FirstFeatureReward(), FIFTH, preference="given", keys=keys)
    assert proposer.out_keys == [("left", "suggested"), ("segment_1", "suggested")]
    assert ("left", "obs") in proposer.in_keys and "preference" in proposer.in_keys
    out = proposer(queries)
    assert out is queries
    assert torch.nonzero(out["left", "suggested"][0]).flatten().tolist() == [3, 6]
    assert torch.nonzero(out["segment_1", "suggested"][0]).flatten().tolist() == [2, 6]
    assert not out["left", "explanation"].any()  # the person's marks are not touched


def test_no_gradient_reaches_the_model():
    ensemble = RewardModelEnsemble(3, 1, num_members=2, num_cells=8, seed=0)
    proposals = propose_marks(ensemble, queries_with_rewards(R0, R1))
    assert not proposals.requires_grad and all(p.grad is None for p in ensemble.parameters())


def test_refusals_name_what_is_wrong():
    model, queries = FirstFeatureReward(), queries_with_rewards(R0, R1)
    with pytest.raises(ValueError, match=r"preference must be one of \('predicted', 'given'\), got 'label'"):
        propose_marks(model, queries, preference="label")
    with pytest.raises(ValueError, match="preference must be one of"):
        MarkProposer(model, preference="label")
    with pytest.raises(
        KeyError, match=r"propose_marks needs .+preference.+without a label, use preference=.+predicted"
    ):
        propose_marks(model, queries, preference="given")
    with pytest.raises(ValueError, match="proposals are not drawn at random.*miss_prob=0 and stray_prob=0"):
        propose_marks(model, queries, MarkRestrictions(miss_prob=0.1))
    with pytest.raises(TypeError, match="restrictions must be a MarkRestrictions, got float"):
        propose_marks(model, queries, 0.1)
    with pytest.raises(ValueError, match=r"TensorDict of batch \[N\].*got \(1, 1\)"):
        propose_marks(model, queries.unsqueeze(0))
    with pytest.raises(KeyError, match=r"propose_marks needs .+segment_1.+action"):
        propose_marks(model, queries.exclude(("segment_1", "action")))
    mismatched = TensorDict(
        {
            "segment_0": queries["segment_0"].to_dict(),
            "segment_1": {k: v[:, :8] for k, v in queries["segment_1"].items()},
        },
        [1],
    )
    with pytest.raises(
        ValueError,
        match=r"\('segment_1', 'observation'\) must have shape \[N=1, T, features\] "
        r"with the T of \('segment_0', 'observation'\) \(10\), got \(1, 8, 3\)",
    ):
        propose_marks(model, mismatched)


class WrongShapeReward(nn.Module):
    def member_rewards(self, observation, action):
        return observation[..., 0]  # [N, T]: no member dimension


def test_a_model_that_returns_the_wrong_shape_and_a_label_of_the_wrong_shape_are_refused():
    queries = queries_with_rewards(R0, R1)
    with pytest.raises(
        ValueError,
        match=r"member_rewards must return \[E, N, T\] = \[E, 1, 10\] for 'segment_0', "
        r"got \(1, 10\)",
    ):
        propose_marks(WrongShapeReward(), queries)
    labelled = queries_with_rewards(R0 * 2, R1 * 2)  # two queries
    labelled.set("preference", torch.ones(2, 3))  # three labels a query
    with pytest.raises(ValueError, match=r"'preference' must have shape \[N\] = \[2\], got \(2, 3\)"):
        propose_marks(FirstFeatureReward(), labelled, preference="given")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_model_on_the_gpu_proposes_for_queries_on_the_cpu():
    ensemble = RewardModelEnsemble(3, 1, num_members=3, num_cells=16, depth=2, seed=6)
    g = torch.Generator().manual_seed(6)
    queries = queries_with_rewards(torch.randn(32, 50, generator=g), torch.randn(32, 50, generator=g), torch.ones(32))
    on_cpu = propose_marks(ensemble, queries, preference="given")
    ensemble.cuda()
    from_gpu = propose_marks(ensemble, queries, preference="given")
    assert from_gpu.device.type == "cpu" and torch.equal(from_gpu, on_cpu)
    on_gpu = propose_marks(ensemble, queries.cuda(), preference="given")
    assert on_gpu.device.type == "cuda" and torch.equal(on_gpu.cpu(), on_cpu)
