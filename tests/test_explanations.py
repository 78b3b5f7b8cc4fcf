"""Explanation oracles, mark restrictions and the expert checkpoint."""

import itertools
import math

import pytest
import torch
from captum.attr import IntegratedGradients
from tensordict import TensorDict
from torch import nn

from torchrl_annopref.teachers import (
    GroundTruthOracle,
    IntegratedGradientsOracle,
    MarkRestrictions,
    RandomMarks,
    build_expert_networks,
    integrated_gradients,
    load_expert_actor,
    load_expert_checkpoint,
    load_expert_critic,
    save_expert_checkpoint,
)

OBS, ACT = 3, 2


def small_critic(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(OBS + ACT, 16), nn.Tanh(), nn.Linear(16, 1)).requires_grad_(False)


def queries(n=6, T=10, seed=0, preference=None):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            s: {
                "observation": torch.randn(n, T, OBS, generator=g),
                "action": torch.randn(n, T, ACT, generator=g),
                # distinct rewards, so "the k best steps" is unambiguous
                "env_reward": torch.stack([torch.randperm(T, generator=g) for _ in range(n)]).float() / T,
            }
            for s in ("segment_0", "segment_1")
        },
        batch_size=[n],
    )
    if preference is not None:
        td["preference"] = torch.as_tensor(preference, dtype=torch.float32)
    return td


def runs(mask_row):
    """Number of contiguous runs of True."""
    padded = torch.cat([torch.zeros(1, dtype=torch.bool), mask_row])
    return int((padded[1:] & ~padded[:-1]).sum())


# -- integrated gradients ----------------------------------------------------------
@pytest.mark.parametrize("baseline", ["zeros", "mean"])
def test_integrated_gradients_completeness(baseline):
    critic = small_critic()
    x = torch.randn(4, 7, OBS + ACT) * 2
    attributions = integrated_gradients(critic, x, baseline=baseline, n_steps=64)
    assert attributions.shape == (4, 7, 1, OBS + ACT)
    base = torch.zeros_like(x) if baseline == "zeros" else x.mean(1, keepdim=True).expand_as(x)
    difference = (critic(x) - critic(base)).squeeze(-1)
    assert torch.allclose(attributions.sum(-1).squeeze(-1), difference, atol=1e-4)
    assert difference.abs().mean() > 0.05  # not a trivial zero-vs-zero check


def test_integrated_gradients_equal_captum_per_step():
    # Reference: captum on each step as its own example (the straightforward, slow way).
    critic = small_critic(1)
    x = torch.randn(3, 5, OBS + ACT)
    reference = IntegratedGradients(lambda z: critic(z)[:, 0]).attribute(
        x.reshape(15, -1), baselines=torch.zeros(15, OBS + ACT), n_steps=20
    )
    ours = integrated_gradients(critic, x, n_steps=20)
    assert torch.allclose(ours.reshape(15, -1), reference, atol=1e-6)


def test_integrated_gradients_of_a_multi_output_actor():
    # tanh: a smooth network, so the path integral converges fast
    actor, _ = build_expert_networks(OBS, ACT, {"num_cells": [8], "activation": "tanh"})
    x = torch.randn(2, 4, OBS)
    attributions = integrated_gradients(actor, x, n_steps=32)
    assert attributions.shape == (2, 4, 2 * ACT, OBS)
    completeness = attributions.sum(-1)
    assert torch.allclose(completeness, actor(x) - actor(torch.zeros_like(x)), atol=1e-4)
    only_first = integrated_gradients(actor, x, n_steps=32, output_indices=[0])
    assert torch.allclose(only_first[:, :, 0], attributions[:, :, 0])


def test_ig_oracle_marks_the_largest_attributions():
    critic = small_critic()
    td = queries(n=5, T=20)
    oracle = IntegratedGradientsOracle(critic, MarkRestrictions(fraction=0.2), n_steps=16, seed=0)
    out = oracle(td)
    assert out is td and out["annotated"].all()
    for s in ("segment_0", "segment_1"):
        x = torch.cat([td[s, "observation"], td[s, "action"]], -1)
        magnitude = integrated_gradients(critic, x, n_steps=16).abs().sum((-2, -1))
        expected = torch.zeros(5, 20, dtype=torch.bool).scatter_(1, magnitude.topk(4).indices, True)
        assert torch.equal(out[s, "explanation"], expected)


def test_ig_oracle_on_the_actor_reads_observations_only():
    actor, _ = build_expert_networks(OBS, ACT, {"num_cells": [8]})
    oracle = IntegratedGradientsOracle(actor, inputs="observation", baseline="mean", n_steps=8, seed=0)
    assert oracle.in_keys == [("segment_0", "observation"), ("segment_1", "observation")]
    out = oracle(queries(n=3, T=30))
    assert out["segment_0", "explanation"].sum(-1).tolist() == [3, 3, 3]


# -- ground truth ---------------------------------------------------------------------
def test_ground_truth_marks_the_steps_that_separate_the_pair():
    td = queries(n=3, T=10, preference=[1.0, 0.0, 0.5])
    GroundTruthOracle(MarkRestrictions(max_marks=3, fraction=None), seed=0)(td)
    r0, r1 = td["segment_0", "env_reward"], td["segment_1", "env_reward"]
    e0, e1 = td["segment_0", "explanation"], td["segment_1", "explanation"]

    def marked(mask_row):
        return set(torch.nonzero(mask_row).flatten().tolist())

    def top(values, k=3):
        return set(sorted(range(len(values)), key=lambda t: -values[t])[:k])

    # segment_1 preferred: its best steps and segment_0's worst
    assert marked(e1[0]) == top(r1[0].tolist()) and marked(e0[0]) == top((-r0[0]).tolist())
    # segment_0 preferred
    assert marked(e0[1]) == top(r0[1].tolist()) and marked(e1[1]) == top((-r1[1]).tolist())
    # equal: the steps furthest from the pair's mean reward, in either direction
    m = torch.cat([r0[2], r1[2]]).mean().item()
    assert marked(e0[2]) == top([abs(v - m) for v in r0[2].tolist()])
    assert marked(e1[2]) == top([abs(v - m) for v in r1[2].tolist()])


# -- restrictions ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, T, k",
    [({}, 50, 5), ({"fraction": 0.25}, 10, 3), ({"fraction": 0.01}, 20, 1), ({"max_marks": 4}, 100, 4),
     ({"fraction": None, "max_marks": 7}, 5, 5), ({"fraction": 1.0}, 9, 9)],
)
def test_mark_count(kwargs, T, k):
    restrictions = MarkRestrictions(**kwargs)
    assert restrictions.num_marks(T) == k
    scores = torch.rand(4, 3, T)
    marks = restrictions(scores)
    assert marks.shape == scores.shape and marks.dtype == torch.bool
    assert (marks.sum(-1) == k).all()
    # without spans: the k best steps
    assert torch.equal(marks, torch.zeros_like(marks).scatter_(-1, scores.topk(k, -1).indices, True))


@pytest.mark.parametrize("num_spans", [1, 2, 3])
def test_spans_are_the_best_contiguous_placement(num_spans):
    T, k = 9, 4
    restrictions = MarkRestrictions(fraction=None, max_marks=k, num_spans=num_spans)
    scores = torch.randn(40, T, generator=torch.Generator().manual_seed(num_spans))
    marks = restrictions(scores)
    for row, mask in zip(scores, marks):
        assert mask.sum() == k and runs(mask) <= num_spans
        # brute force over every placement of k marks in at most num_spans runs
        best = max(
            sum(row[list(c)].tolist())
            for c in itertools.combinations(range(T), k)
            if runs(torch.zeros(T, dtype=torch.bool).index_fill_(0, torch.tensor(c), True)) <= num_spans
        )
        assert row[mask].sum().item() == pytest.approx(best, abs=1e-5)


def test_one_span_on_a_peak():
    # The top 3 steps are 1, 4 and 5 (5 + 2 + 2), but one run of 3 does best on the plateau (6 > 5).
    scores = torch.tensor([[0.0, 5.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    marks = MarkRestrictions(fraction=None, max_marks=3, num_spans=1)(scores)
    assert marks[0].tolist() == [False, False, False, False, True, True, True, False]


def test_misses_drop_marks_at_rate():
    scores = torch.rand(300, 50, generator=torch.Generator().manual_seed(0))
    clean = MarkRestrictions(fraction=0.2, num_spans=2)(scores)
    noisy = MarkRestrictions(fraction=0.2, num_spans=2, miss_prob=0.3)(scores, torch.Generator().manual_seed(1))
    assert not (noisy & ~clean).any()
    kept = noisy.sum().item() / clean.sum().item()
    n = clean.sum().item()
    assert abs(kept - 0.7) < 4.5 * math.sqrt(0.21 / n)


def test_strays_add_marks_at_rate():
    scores = torch.rand(2000, 50, generator=torch.Generator().manual_seed(0))
    clean = MarkRestrictions(fraction=0.1)(scores)
    noisy = MarkRestrictions(fraction=0.1, stray_prob=0.05)(scores, torch.Generator().manual_seed(1))
    assert (noisy | ~clean).all()  # every chosen mark kept
    n = (~clean).sum().item()
    rate = (noisy & ~clean).sum().item() / n
    assert abs(rate - 0.05) < 4.5 * math.sqrt(0.05 * 0.95 / n)


def test_restrictions_compose_with_either_oracle_and_are_seeded():
    restrictions = MarkRestrictions(fraction=0.2, num_spans=1, miss_prob=0.2, stray_prob=0.05)
    a = GroundTruthOracle(restrictions, seed=7)(queries(n=4, T=20, preference=[1, 0, 1, 0.5]))
    b = GroundTruthOracle(restrictions, seed=7)(queries(n=4, T=20, preference=[1, 0, 1, 0.5]))
    assert torch.equal(a["segment_0", "explanation"], b["segment_0", "explanation"])
    out = IntegratedGradientsOracle(small_critic(), MarkRestrictions(fraction=0.2, num_spans=1), n_steps=4)(
        queries(n=4, T=20)
    )
    for s in ("segment_0", "segment_1"):
        assert all(m.sum() == 4 and runs(m) == 1 for m in out[s, "explanation"])


def test_annotation_prob():
    oracle = GroundTruthOracle(annotation_prob=0.3, seed=0)
    out = oracle(queries(n=4000, T=10, preference=torch.ones(4000)))
    rate = out["annotated"].float().mean().item()
    assert abs(rate - 0.3) < 4.5 * math.sqrt(0.21 / 4000)
    assert not out["segment_0", "explanation"][~out["annotated"]].any()
    assert (out["segment_1", "explanation"][out["annotated"]].sum(-1) == 1).all()


def test_random_marks_keep_the_count_and_move_the_marks():
    td = GroundTruthOracle(MarkRestrictions(fraction=0.2), seed=0)(queries(n=200, T=20, preference=torch.ones(200)))
    before = td["segment_1", "explanation"].clone()
    RandomMarks(seed=0)(td)
    after = td["segment_1", "explanation"]
    assert torch.equal(after.sum(-1), before.sum(-1))
    assert (after != before).any(-1).float().mean() > 0.9
    # positions are uniform: every step marked about 20% of the time
    assert (after.float().mean(0) - 0.2).abs().max() < 4.5 * math.sqrt(0.16 / 200)


# -- expert checkpoint --------------------------------------------------------------
def test_expert_checkpoint_round_trip(tmp_path):
    config = {"num_cells": [16, 16], "activation": "tanh", "lr": 3e-4}
    actor, critic = build_expert_networks(OBS, ACT, config)
    path = tmp_path / "expert.pt"
    save_expert_checkpoint(path, actor=actor, critic=critic, config=config, env_name="walker-walk",
                           observation_dim=OBS, action_dim=ACT)
    checkpoint = torch.load(path, weights_only=True)
    assert set(checkpoint) == {"actor", "critic", "config", "env_name", "observation_dim", "action_dim"}
    x = torch.randn(5, OBS + ACT)
    loaded_critic = load_expert_critic(path, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")
    assert torch.equal(loaded_critic(x), critic(x))
    assert not any(p.requires_grad for p in loaded_critic.parameters())
    loaded_actor = load_expert_actor(path, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")
    assert torch.equal(loaded_actor(x[:, :OBS]), actor(x[:, :OBS])[:, :ACT])


def test_expert_checkpoint_refuses_another_task(tmp_path):
    actor, critic = build_expert_networks(OBS, ACT, {})
    path = tmp_path / "expert.pt"
    save_expert_checkpoint(path, actor=actor, critic=critic, config={}, env_name="walker-walk",
                           observation_dim=OBS, action_dim=ACT)
    for kwargs, name in [
        ({"observation_dim": OBS + 1, "action_dim": ACT, "env_name": "walker-walk"}, "observation_dim"),
        ({"observation_dim": OBS, "action_dim": ACT + 1, "env_name": "walker-walk"}, "action_dim"),
        ({"observation_dim": OBS, "action_dim": ACT, "env_name": "cheetah-run"}, "env_name"),
    ]:
        with pytest.raises(ValueError, match=name):
            load_expert_critic(path, **kwargs)
    broken = tmp_path / "broken.pt"
    torch.save({"critic": critic.state_dict()}, broken)
    with pytest.raises(ValueError, match="lacks"):
        load_expert_checkpoint(broken, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")
    mismatched = tmp_path / "mismatched.pt"
    save_expert_checkpoint(mismatched, actor=actor, critic=critic, config={"num_cells": [8]},
                           env_name="walker-walk", observation_dim=OBS, action_dim=ACT)
    with pytest.raises(ValueError, match="does not match"):
        load_expert_critic(mismatched, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")


# -- errors ---------------------------------------------------------------------------
def test_bad_inputs():
    for kwargs, name in [({"fraction": 0.0}, "fraction"), ({"fraction": 1.5}, "fraction"),
                         ({"max_marks": 0}, "max_marks"), ({"num_spans": 0}, "num_spans"),
                         ({"miss_prob": 1.2}, "miss_prob"), ({"stray_prob": -0.1}, "stray_prob"),
                         ({"fraction": None}, "fraction or max_marks")]:
        with pytest.raises(ValueError, match=name):
            MarkRestrictions(**kwargs)
    with pytest.raises(ValueError, match="finite"):
        MarkRestrictions()(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(KeyError, match="preference"):
        GroundTruthOracle()(queries())
    with pytest.raises(ValueError, match="annotation_prob"):
        GroundTruthOracle(annotation_prob=2.0)
    with pytest.raises(ValueError, match="baseline"):
        IntegratedGradientsOracle(small_critic(), baseline="ones")
    with pytest.raises(ValueError, match="inputs"):
        IntegratedGradientsOracle(small_critic(), inputs="action")
    with pytest.raises(ValueError, match="n_steps"):
        IntegratedGradientsOracle(small_critic(), n_steps=0)
    with pytest.raises(ValueError, match="activation"):
        build_expert_networks(OBS, ACT, {"activation": "gelu"})
    with pytest.raises(ValueError, match=r"\[N, T, D\]"):
        integrated_gradients(small_critic(), torch.randn(4, OBS + ACT))


@pytest.mark.parametrize("baseline", ["mean", "tensor"])
def test_ig_oracle_attributes_against_its_baseline(baseline):
    """The oracle's scores are captum's per-step |IG| from the baseline it was given, not from zeros."""
    critic = small_critic(2)
    td = queries(n=3, T=8, seed=1)
    x = torch.stack([torch.cat([td[s, "observation"], td[s, "action"]], -1) for s in ("segment_0", "segment_1")])
    if baseline == "mean":
        option, base = "mean", x.mean(2, keepdim=True).expand_as(x)  # each segment's mean step
    else:
        option = torch.linspace(-1.0, 1.0, OBS + ACT)
        base = option.expand_as(x)
    oracle = IntegratedGradientsOracle(critic, baseline=option, n_steps=24, seed=0)
    scores = oracle.step_scores(td)  # [2, N, T]
    reference = IntegratedGradients(lambda z: critic(z)[:, 0]).attribute(
        x.reshape(-1, OBS + ACT), baselines=base.reshape(-1, OBS + ACT), n_steps=24
    )
    torch.testing.assert_close(scores, reference.abs().sum(-1).reshape(2, 3, 8), rtol=1e-5, atol=1e-6)
    from_zeros = IntegratedGradientsOracle(critic, n_steps=24).step_scores(td)
    assert (scores - from_zeros).abs().max() > 0.05  # the baseline matters for this critic
