"""Explanation oracles, mark restrictions and the expert checkpoint."""

import itertools
import math
import re
from pathlib import Path

import pytest
import torch
from captum.attr import IntegratedGradients
from tensordict import TensorDict
from torch import nn

from torchrl_annopref.teachers import (
    ORACLES,
    GroundTruthOracle,
    IntegratedGradientsOracle,
    MarkRestrictions,
    RandomMarks,
    build_expert_networks,
    integrated_gradients,
    load_expert_actor,
    load_expert_checkpoint,
    load_expert_critic,
    make_explanation_oracle,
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
    [
        ({}, 50, 5),
        ({"fraction": 0.25}, 10, 3),
        ({"fraction": 0.01}, 20, 1),
        ({"max_marks": 4}, 100, 4),
        ({"fraction": None, "max_marks": 7}, 5, 5),
        ({"fraction": 1.0}, 9, 9),
    ],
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
    save_expert_checkpoint(
        path, actor=actor, critic=critic, config=config, env_name="walker-walk", observation_dim=OBS, action_dim=ACT
    )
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
    save_expert_checkpoint(
        path, actor=actor, critic=critic, config={}, env_name="walker-walk", observation_dim=OBS, action_dim=ACT
    )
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
    save_expert_checkpoint(
        mismatched,
        actor=actor,
        critic=critic,
        config={"num_cells": [8]},
        env_name="walker-walk",
        observation_dim=OBS,
        action_dim=ACT,
    )
    with pytest.raises(ValueError, match="does not match"):
        load_expert_critic(mismatched, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")


# -- errors ---------------------------------------------------------------------------
def test_bad_inputs():
    for kwargs, name in [
        ({"fraction": 0.0}, "fraction"),
        ({"fraction": 1.5}, "fraction"),
        ({"max_marks": 0}, "max_marks"),
        ({"num_spans": 0}, "num_spans"),
        ({"miss_prob": 1.2}, "miss_prob"),
        ({"miss_prob": -0.1}, "miss_prob"),
        ({"stray_prob": -0.1}, "stray_prob"),
        ({"fraction": None}, "fraction or max_marks"),
    ]:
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


# -- what the surviving mutants asked for ------------------------------------------------
def test_integrated_gradients_options_reach_captum():
    critic = small_critic(3)
    x = torch.randn(2, 3, OBS + ACT, generator=torch.Generator().manual_seed(2)) * 3
    flat = x.reshape(6, -1)

    def captum(**kwargs):
        return IntegratedGradients(lambda z: critic(z)[:, 0]).attribute(
            flat, baselines=torch.zeros_like(flat), **kwargs
        )

    # a crude two-point rule is far from the integral, so the step count and the rule both show
    two_left = integrated_gradients(critic, x, n_steps=2, method="riemann_left")
    assert torch.allclose(two_left.reshape(6, -1), captum(n_steps=2, method="riemann_left"), atol=1e-6)
    assert not torch.allclose(two_left.reshape(6, -1), captum(n_steps=2, method="gausslegendre"), atol=1e-4)
    assert not torch.allclose(two_left.reshape(6, -1), captum(n_steps=50, method="riemann_left"), atol=1e-4)
    # defaults: 32 points of Gauss-Legendre
    assert torch.equal(
        integrated_gradients(critic, x), integrated_gradients(critic, x, n_steps=32, method="gausslegendre")
    )
    oracle = IntegratedGradientsOracle(critic, seed=0)
    td = queries(n=2, T=3, seed=4)
    scores = oracle.step_scores(td)
    x = torch.cat([torch.cat([td[s, "observation"], td[s, "action"]], -1) for s in ("segment_0", "segment_1")])
    expected = integrated_gradients(critic, x, n_steps=32).abs().sum((-2, -1)).reshape(2, 2, 3)  # both segments at once
    assert torch.equal(scores, expected)
    two = IntegratedGradientsOracle(critic, n_steps=2, method="riemann_left").step_scores(td)
    assert torch.equal(
        two, integrated_gradients(critic, x, n_steps=2, method="riemann_left").abs().sum((-2, -1)).reshape(2, 2, 3)
    )
    assert not torch.allclose(two, scores, atol=1e-4)


def test_output_indices_select_the_explained_outputs():
    actor, _ = build_expert_networks(OBS, ACT, {"num_cells": [8], "activation": "tanh"})
    x = torch.randn(2, 4, OBS)
    every = integrated_gradients(actor, x, n_steps=8)
    chosen = integrated_gradients(actor, x, n_steps=8, output_indices=[2, 0])
    assert chosen.shape == (2, 4, 2, OBS)
    assert torch.allclose(chosen, every[:, :, [2, 0]])
    td = queries(n=2, T=4)
    oracle = IntegratedGradientsOracle(actor, inputs="observation", n_steps=8, output_indices=[1])
    assert oracle.inputs == "observation"
    expected = torch.stack(
        [
            integrated_gradients(actor, td[s, "observation"], n_steps=8, output_indices=[1]).abs().sum((-2, -1))
            for s in ("segment_0", "segment_1")
        ]
    )
    assert torch.allclose(oracle.step_scores(td), expected)


def test_a_float64_baseline_for_float32_inputs():
    critic = small_critic(1)
    x = torch.randn(2, 3, OBS + ACT)
    base = torch.linspace(-1.0, 1.0, OBS + ACT, dtype=torch.float64)
    out = integrated_gradients(critic, x, baseline=base, n_steps=8)
    assert out.dtype == torch.float32
    assert torch.equal(out, integrated_gradients(critic, x, baseline=base.float(), n_steps=8))


def test_ig_oracle_passes_the_oracle_options_on():
    td = queries(n=200, T=10)
    oracle = IntegratedGradientsOracle(
        small_critic(), n_steps=4, annotation_prob=0.5, seed=3, explanation_key="marks", annotated_key="has_marks"
    )
    out = oracle(td)
    assert ("segment_0", "marks") in out.keys(True) and "annotated" not in out.keys()
    assert torch.equal(out["has_marks"], torch.rand(200, generator=torch.Generator().manual_seed(3)) < 0.5)


def test_oracle_draws_only_what_it_needs_from_its_generator():
    # Without misses or strays the marks draw nothing; annotation_prob < 1 draws one number per query;
    # annotation_prob = 1 draws none, so misses continue the same stream call after call.
    out = GroundTruthOracle(annotation_prob=0.5, generator=torch.Generator().manual_seed(8))(
        queries(n=50, T=10, preference=torch.ones(50))
    )
    assert torch.equal(out["annotated"], torch.rand(50, generator=torch.Generator().manual_seed(8)) < 0.5)
    restrictions = MarkRestrictions(fraction=0.3, miss_prob=0.5)
    oracle = GroundTruthOracle(restrictions, seed=9)
    stream = torch.Generator().manual_seed(9)
    for seed in (1, 2):
        td = queries(n=5, T=10, seed=seed, preference=torch.ones(5))
        scores = GroundTruthOracle().step_scores(td)
        expected = restrictions(scores, stream)
        out = oracle(td)
        assert torch.equal(torch.stack([out["segment_0", "explanation"], out["segment_1", "explanation"]]), expected)


def test_ground_truth_scores_are_centred_on_each_pairs_mean():
    td = queries(n=4, T=6, preference=[1.0, 0.0, 0.5, 1.0])
    for i, s in enumerate(("segment_0", "segment_1")):  # pairs and segments at different reward levels
        td[s, "env_reward"] += torch.tensor([0.0, 2.0, -1.0, 5.0])[:, None] + i
    scores = GroundTruthOracle().step_scores(td)
    for n, y in enumerate([1.0, 0.0, 0.5, 1.0]):
        r0, r1 = td["segment_0", "env_reward"][n], td["segment_1", "env_reward"][n]
        m = torch.cat([r0, r1]).mean()
        if y == 0.5:
            expected = [(r0 - m).abs(), (r1 - m).abs()]
        else:
            sign = 1.0 if y == 1.0 else -1.0
            expected = [-sign * (r0 - m), sign * (r1 - m)]
        torch.testing.assert_close(scores[:, n], torch.stack(expected))


@pytest.mark.parametrize("n", [1, 3])
def test_rewards_with_a_trailing_singleton_or_one_step_give_the_same_marks(n):
    td = queries(n=n, T=8, preference=torch.ones(n))
    squeezed = GroundTruthOracle(MarkRestrictions(max_marks=2, fraction=None))(td.clone())
    singleton = td.clone()
    for s in ("segment_0", "segment_1"):
        singleton[s, "env_reward"] = td[s, "env_reward"][..., None]
    singleton = GroundTruthOracle(MarkRestrictions(max_marks=2, fraction=None))(singleton)
    for s in ("segment_0", "segment_1"):
        assert torch.equal(singleton[s, "explanation"], squeezed[s, "explanation"])
    # one-step segments: [N, 1] rewards are one step each, marked since k >= 1
    short = queries(n=n, T=1, preference=torch.ones(n))
    out = GroundTruthOracle()(short)
    assert out["segment_0", "explanation"].shape == (n, 1) and out["segment_1", "explanation"].all()


def test_random_marks_are_seeded_by_seed_or_generator():
    td = GroundTruthOracle(seed=0)(queries(n=30, T=20, preference=torch.ones(30)))
    a = RandomMarks(seed=5)(td.clone())
    b = RandomMarks(generator=torch.Generator().manual_seed(5))(td.clone())
    for s in ("segment_0", "segment_1"):
        assert torch.equal(a[s, "explanation"], b[s, "explanation"])
        assert not torch.equal(a[s, "explanation"], td[s, "explanation"])


def test_random_marks_place_each_segments_mark_uniformly_and_independently():
    n, T = 4000, 8
    td = TensorDict(
        {
            s: {"explanation": torch.zeros(n, T, dtype=torch.bool).index_fill_(1, torch.tensor([0]), True)}
            for s in ("segment_0", "segment_1")
        },
        batch_size=[n],
    )
    moved = RandomMarks(seed=1)(td)["segment_0", "explanation"]
    position = moved.float().argmax(-1)
    counts = torch.bincount(position, minlength=T).float() / n
    assert (counts - 1 / T).abs().max() < 4.5 * math.sqrt((1 / T) * (1 - 1 / T) / n)
    # consecutive rows are independent: the pair of positions is uniform over T * T
    pairs = torch.bincount(position[0::2] * T + position[1::2], minlength=T * T).float() / (n // 2)
    assert (pairs - 1 / T**2).abs().max() < 4.5 * math.sqrt((1 / T**2) / (n // 2))


def test_random_marks_of_a_single_query_move_uniformly():
    # one query at a time (N = 1): the step order is drawn per row, whatever the batch size
    td = TensorDict(
        {
            s: {"explanation": torch.zeros(1, 8, dtype=torch.bool).index_fill_(1, torch.tensor([0]), True)}
            for s in ("segment_0", "segment_1")
        },
        batch_size=[1],
    )
    marks = RandomMarks(seed=2)
    position = torch.stack([marks(td.clone())["segment_1", "explanation"][0].float().argmax() for _ in range(800)])
    counts = torch.bincount(position, minlength=8).float() / 800
    assert (counts - 1 / 8).abs().max() < 4.5 * math.sqrt((1 / 8) * (7 / 8) / 800)


def test_spans_in_double_precision_resolve_differences_below_float32():
    scores = torch.tensor([[1.0, 1.0, 1.0 + 1e-9, 1.0 + 1e-9, 1.0]], dtype=torch.float64)
    marks = MarkRestrictions(fraction=None, max_marks=2, num_spans=1)(scores)
    assert marks[0].tolist() == [False, False, True, True, False]


def test_expert_networks_follow_the_config():
    actor, critic = build_expert_networks(OBS, ACT, {})  # defaults: two ReLU layers of 256
    for net, (d_in, d_out) in ((actor, (OBS, 2 * ACT)), (critic, (OBS + ACT, 1))):
        linears = [m for m in net if isinstance(m, nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [(d_in, 256), (256, 256), (256, d_out)]
        assert sum(isinstance(m, nn.ReLU) for m in net) == 2
    actor, critic = build_expert_networks(OBS, ACT, {"num_cells": [8], "activation": "elu"})
    assert [type(m) for m in actor] == [nn.Linear, nn.ELU, nn.Linear] == [type(m) for m in critic]
    assert critic(torch.zeros(5, OBS + ACT)).shape == (5, 1)


def test_expert_checkpoint_refuses_pickled_objects_and_non_dicts(tmp_path):
    actor, critic = build_expert_networks(OBS, ACT, {"num_cells": [4]})
    path = tmp_path / "expert.pt"
    save_expert_checkpoint(
        path,
        actor=actor,
        critic=critic,
        config={"num_cells": [4], "extra": Path("x")},
        env_name="walker-walk",
        observation_dim=OBS,
        action_dim=ACT,
    )
    with pytest.raises(Exception, match="[Ww]eights only load failed"):  # weights_only: no arbitrary objects
        load_expert_checkpoint(path, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")
    listed = tmp_path / "list.pt"
    torch.save([1, 2], listed)
    message = (
        f"{listed} is not an expert checkpoint (a dict with keys ('actor', 'critic', 'config', 'env_name', "
        "'observation_dim', 'action_dim'))."
    )
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        load_expert_checkpoint(listed, observation_dim=OBS, action_dim=ACT, env_name="walker-walk")


def test_restrictions_accept_one_step_and_unbatched_scores():
    assert MarkRestrictions()(torch.tensor([[0.3]])).tolist() == [[True]]
    marks = MarkRestrictions(fraction=None, max_marks=2)(torch.tensor([0.1, 0.9, 0.5, 0.7]))
    assert marks.tolist() == [False, True, False, True]
    assert repr(MarkRestrictions(fraction=0.2, num_spans=2)) == (
        "MarkRestrictions(fraction=0.2, max_marks=None, num_spans=2, miss_prob=0.0, stray_prob=0.0)"
    )


def test_bad_inputs_are_named_exactly():
    for kwargs, message in [
        ({"fraction": None}, "give fraction or max_marks (or both) to fix how many steps are marked."),
        ({"fraction": True}, "fraction must be a finite number, got True."),
        ({"max_marks": True}, "max_marks must be a positive int, got True."),
        ({"num_spans": 0}, "num_spans must be a positive int, got 0."),
        ({"miss_prob": True}, "miss_prob must be a finite number, got True."),
        ({"stray_prob": 1.5}, "stray_prob must be in [0, 1], got 1.5."),
    ]:
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            MarkRestrictions(**kwargs)
    for scores in (torch.tensor(0.5), torch.zeros(3, 0)):
        message = f"scores must have shape [*B, T] with T >= 1, got {tuple(scores.shape)}."
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            MarkRestrictions()(scores)
    with pytest.raises(ValueError, match=r"^scores must be finite\.$"):
        MarkRestrictions()(torch.tensor([[0.0, float("inf")]]))
    with pytest.raises(ValueError, match=re.escape("annotation_prob must be in [0, 1], got 2.0.")):
        GroundTruthOracle(annotation_prob=2.0)
    td = queries(n=2, T=3)
    with pytest.raises(KeyError) as missing:
        GroundTruthOracle()(td)
    assert missing.value.args == (
        "GroundTruthOracle needs 'preference'; the queries have [\"('segment_0', 'action')\", "
        "\"('segment_0', 'env_reward')\", \"('segment_0', 'observation')\", \"('segment_1', 'action')\", "
        "\"('segment_1', 'env_reward')\", \"('segment_1', 'observation')\"].",
    )
    with pytest.raises(ValueError, match=re.escape("baseline must be 'zeros', 'mean' or a tensor, got 'ones'.")):
        integrated_gradients(small_critic(), torch.randn(2, 3, OBS + ACT), baseline="ones")
    for n_steps in (True, 2.0):
        with pytest.raises(ValueError, match=re.escape(f"n_steps must be a positive int, got {n_steps!r}.")):
            IntegratedGradientsOracle(small_critic(), n_steps=n_steps)
    assert IntegratedGradientsOracle(small_critic(), n_steps=1).n_steps == 1


def test_the_factory_builds_each_kind_with_its_own_streams():
    noisy = MarkRestrictions(fraction=0.3, miss_prob=0.3, stray_prob=0.1)

    def marks(oracle):
        out = oracle(queries(seed=1, preference=torch.tensor([0.0, 1.0, 0.5, 1.0, 0.0, 1.0])))
        return torch.stack([out["segment_0", "explanation"], out["segment_1", "explanation"]])

    assert ORACLES == ("ground_truth", "ig", "random", "none")
    assert make_explanation_oracle("none") is None
    truth = make_explanation_oracle("ground_truth", noisy, seed=3)
    assert type(truth) is GroundTruthOracle and truth.restrictions is noisy
    assert torch.equal(marks(truth), marks(GroundTruthOracle(noisy, seed=3)))
    ig = make_explanation_oracle("ig", noisy, seed=3, critic=small_critic())
    assert type(ig) is IntegratedGradientsOracle and torch.equal(
        marks(ig), marks(IntegratedGradientsOracle(small_critic(), noisy, seed=3))
    )
    control = make_explanation_oracle("random", noisy, seed=3, random_marks_seed=4)
    expected = nn.Sequential(GroundTruthOracle(noisy, seed=3), RandomMarks(seed=4))
    assert torch.equal(marks(control), marks(expected))
    with pytest.raises(
        ValueError, match="^" + re.escape("kind='ig' needs the expert's critic (load_expert_critic).") + "$"
    ):
        make_explanation_oracle("ig")
    with pytest.raises(ValueError, match=re.escape(f"kind must be one of {ORACLES}, got 'oracle'.")):
        make_explanation_oracle("oracle")


@pytest.mark.parametrize("internal_batch_size, expected_calls", [(3, [3, 3, 1]), (None, [7]), (8, [7])])
def test_integrated_gradients_evaluate_at_most_internal_batch_size_path_points_at_once(
    internal_batch_size, expected_calls
):
    # internal_batch_size bounds memory: the model sees at most that many path points (each of all
    # N·T steps) per call, beside the one probe of its output width; the attributions are the same.
    critic = small_critic(1)
    seen = []

    def recording(z):
        seen.append(z.shape[0])
        return critic(z)

    x = torch.randn(2, 5, OBS + ACT, generator=torch.Generator().manual_seed(0))
    out = integrated_gradients(recording, x, n_steps=7, internal_batch_size=internal_batch_size)
    assert seen[0] == 2 and [rows // 10 for rows in seen[1:]] == expected_calls  # probe: one step per segment
    assert torch.allclose(out, integrated_gradients(critic, x, n_steps=7, internal_batch_size=None), atol=1e-6)


def test_the_ig_oracle_passes_its_internal_batch_size_on():
    rows = []

    class Recording(nn.Module):
        def __init__(self):
            super().__init__()
            self.critic = small_critic(2)

        def forward(self, z):
            rows.append(z.shape[0])
            return self.critic(z)

    queries_ = queries(n=2, T=5)
    IntegratedGradientsOracle(Recording(), n_steps=5, internal_batch_size=2, seed=0)(queries_)
    steps = 2 * 2 * 5  # both segments of both queries
    assert [r // steps for r in rows[1:]] == [2, 2, 1]  # after the probe of the output width
