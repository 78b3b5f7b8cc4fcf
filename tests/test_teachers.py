"""ScriptedTeacher: B-Pref semantics, checked against independent computations."""

import math
import re

import pytest
import torch
from tensordict import TensorDict

from torchrl_annopref.teachers import PRESETS, ScriptedTeacher, myopic_returns


def make_queries(r0: torch.Tensor, r1: torch.Tensor) -> TensorDict:
    n, T = r0.shape
    return TensorDict(
        {
            "segment_0": {"env_reward": r0, "observation": torch.randn(n, T, 3)},
            "segment_1": {"env_reward": r1, "observation": torch.randn(n, T, 3)},
        },
        batch_size=[n],
    )


def returns_queries(g0: torch.Tensor, g1: torch.Tensor, T: int = 5) -> TensorDict:
    """Segments whose whole return sits on their first step, so sums are exact."""
    r0, r1 = torch.zeros(len(g0), T), torch.zeros(len(g1), T)
    r0[:, 0], r1[:, 0] = g0, g1
    return make_queries(r0, r1)


def binomial_bound(n: int, p: float, sigmas: float = 4.5) -> float:
    return sigmas * math.sqrt(p * (1 - p) / n)


def test_presets_are_bpref_parameters():
    oracle = dict(beta=-1.0, gamma=1.0, eps_mistake=0.0, eps_skip=0.0, eps_equal=0.0)
    assert PRESETS["oracle"] == oracle
    assert PRESETS["noisy"] == {**oracle, "beta": 1.0}
    assert PRESETS["mistake"] == {**oracle, "eps_mistake": 0.1}
    assert PRESETS["skip"] == {**oracle, "eps_skip": 0.1}
    assert PRESETS["equal"] == {**oracle, "eps_equal": 0.1}
    assert PRESETS["myopic"] == {**oracle, "gamma": 0.9}
    combined = ScriptedTeacher.from_preset("mistake", gamma=0.9, eps_equal=0.2, seed=0)
    assert combined.config == {**oracle, "eps_mistake": 0.1, "gamma": 0.9, "eps_equal": 0.2}


def test_is_a_tensordict_module():
    teacher = ScriptedTeacher(reward_key="true_reward")
    assert teacher.in_keys == [("segment_0", "true_reward"), ("segment_1", "true_reward")]
    assert teacher.out_keys == ["preference"]
    assert teacher.reward_key == "true_reward"


def test_oracle_is_the_sign_of_the_return_difference():
    g = torch.Generator().manual_seed(0)
    r0, r1 = torch.randn(500, 20, generator=g), torch.randn(500, 20, generator=g)
    queries = make_queries(r0, r1)
    out, kept = ScriptedTeacher.from_preset("oracle", seed=0).label(queries)
    assert kept.all() and out.batch_size == torch.Size([500])
    expected = torch.tensor([1.0 if b.sum() > a.sum() else 0.0 for a, b in zip(r0, r1)])
    assert torch.equal(out["preference"], expected)
    assert out["preference"].dtype == torch.float32
    # the queries' other entries travel with their label
    assert torch.equal(out["segment_0", "observation"], queries["segment_0", "observation"])


def test_mistake_flips_at_rate_eps():
    n = 20000
    g = torch.Generator().manual_seed(1)
    g0 = torch.rand(n, generator=g) * 10
    g1 = g0 + torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)  # never equal
    queries = returns_queries(g0, g1)
    oracle = (g1 > g0).float()
    out = ScriptedTeacher.from_preset("mistake", seed=0)(queries)
    flip_rate = (out["preference"] != oracle).float().mean().item()
    assert abs(flip_rate - 0.1) < binomial_bound(n, 0.1)
    assert set(out["preference"].unique().tolist()) <= {0.0, 1.0}


def test_noisy_labels_follow_bradley_terry():
    n, beta = 40000, 1.0
    g = torch.Generator().manual_seed(2)
    delta = torch.rand(n, generator=g) * 8 - 4  # G1 - G0
    queries = returns_queries(torch.zeros(n), delta)
    labels = ScriptedTeacher.from_preset("noisy", seed=0)(queries)["preference"]
    edges = torch.linspace(-4, 4, 9)
    for lo, hi in zip(edges[:-1], edges[1:]):
        in_bin = (delta >= lo) & (delta < hi)
        predicted = torch.tensor([1 / (1 + math.exp(-beta * d)) for d in delta[in_bin].tolist()]).mean().item()
        observed = labels[in_bin].mean().item()
        assert abs(observed - predicted) < binomial_bound(int(in_bin.sum()), predicted), (lo, observed, predicted)


def test_skip_removes_exactly_the_pairs_at_or_below_the_threshold():
    teacher = ScriptedTeacher.from_preset("skip", seed=0)
    teacher.update_thresholds(500.0, 50, 1000)  # margin 25, thres_skip 2.5
    assert teacher.thres_skip == pytest.approx(2.5)
    values = torch.tensor([-1.0, 0.0, 2.0, 2.5, 3.0, 10.0])
    g0, g1 = torch.cartesian_prod(values, values).unbind(-1)
    out, kept = teacher.label(returns_queries(g0, g1))
    expected = torch.tensor([max(a, b) > 2.5 for a, b in zip(g0.tolist(), g1.tolist())])
    assert torch.equal(kept, expected)
    assert out.batch_size[0] == int(expected.sum())
    assert torch.equal(out["segment_0", "env_reward"][:, 0], g0[expected])
    assert torch.equal(out["preference"], (g1[expected] > g0[expected]).float())


def test_no_skipping_without_a_positive_threshold():
    # eps_skip = 0 keeps even pairs whose returns are all <= 0 (B-Pref skips only while thres_skip > 0).
    teacher = ScriptedTeacher.from_preset("oracle")
    out, kept = teacher.label(returns_queries(torch.tensor([0.0, -3.0]), torch.tensor([-1.0, -2.0])))
    assert kept.all() and torch.equal(out["preference"], torch.tensor([0.0, 1.0]))


def test_all_skipped_gives_an_empty_batch():
    teacher = ScriptedTeacher.from_preset("skip", seed=0)
    teacher.update_thresholds(500.0, 50, 1000)
    out = teacher(returns_queries(torch.zeros(4), torch.ones(4)))
    assert out.batch_size == torch.Size([0]) and out["preference"].shape == (0,)


def test_equal_gives_half_exactly_below_the_threshold_and_overrides_mistakes():
    # eps_mistake = 1 flips every label, so any 0.5 must come from the equal rule applied last.
    teacher = ScriptedTeacher(eps_equal=0.1, eps_mistake=1.0, seed=0)
    teacher.update_thresholds(500.0, 50, 1000)  # thres_equal 2.5
    g0 = torch.full((7,), 5.0)
    g1 = g0 + torch.tensor([-3.0, -2.5, -1.0, 0.0, 1.0, 2.5, 3.0])
    out = teacher(returns_queries(g0, g1))
    expected = []
    for a, b in zip(g0.tolist(), g1.tolist()):
        expected.append(0.5 if abs(a - b) < 2.5 else 1.0 - float(b > a))
    assert out["preference"].tolist() == expected


def test_equal_uses_undiscounted_returns():
    teacher = ScriptedTeacher(eps_equal=0.1, gamma=0.5, seed=0)
    teacher.update_thresholds(500.0, 50, 1000)  # thres_equal 2.5
    T = 5
    r0, r1 = torch.zeros(1, T), torch.zeros(1, T)
    r0[0, 0], r1[0, -1] = 4.0, 6.0  # |G0 - G1| = 2 < 2.5, though discounted they differ by 5.75
    assert teacher(make_queries(r0, r1))["preference"].item() == 0.5


def test_myopic_weights_step_t_by_gamma_power():
    gamma, T = 0.9, 10
    g = torch.Generator().manual_seed(3)
    r = torch.rand(4, T, generator=g)
    loop = torch.tensor([sum(gamma ** (T - 1 - t) * row[t].item() for t in range(T)) for row in r])
    assert torch.allclose(myopic_returns(r, gamma), loop)
    # A large early reward loses to a small final one for the myopic teacher only.
    r0, r1 = torch.zeros(1, T), torch.zeros(1, T)
    r0[0, 0], r1[0, -1] = 1.0, 0.5
    queries = make_queries(r0, r1)
    assert ScriptedTeacher.from_preset("oracle")(queries.clone())["preference"].item() == 0.0
    assert ScriptedTeacher.from_preset("myopic")(queries.clone())["preference"].item() == 1.0
    # and on random pairs it labels by the discounted returns
    r0, r1 = torch.rand(300, T, generator=g), torch.rand(300, T, generator=g)
    labels = ScriptedTeacher.from_preset("myopic")(make_queries(r0, r1))["preference"]
    weights = torch.tensor([gamma ** (T - 1 - t) for t in range(T)])
    assert torch.equal(labels, ((r1 * weights).sum(1) > (r0 * weights).sum(1)).float())


def test_thresholds_follow_the_margin_formula_after_every_update():
    teacher = ScriptedTeacher(eps_skip=0.1, eps_equal=0.3)
    for mean_return, T, max_steps in [(800.0, 50, 1000), (120.0, 50, 1000), (300.0, 25, 500), (-40.0, 50, 1000)]:
        teacher.update_thresholds(mean_return, T, max_steps)
        margin = mean_return * T / max_steps
        # The same formula every round: B-Pref multiplies by eps a second time after round one.
        assert teacher.margin == pytest.approx(margin)
        assert teacher.thres_skip == pytest.approx(0.1 * margin)
        assert teacher.thres_equal == pytest.approx(0.3 * margin)


def test_seeded_and_resumable():
    g = torch.Generator().manual_seed(4)
    batches = [make_queries(torch.randn(50, 8, generator=g), torch.randn(50, 8, generator=g)) for _ in range(3)]

    def teacher():
        t = ScriptedTeacher(beta=1.0, eps_mistake=0.2, eps_equal=0.1, seed=123)
        t.update_thresholds(100.0, 8, 100)
        return t

    straight = teacher()
    labels = [straight(b.clone())["preference"] for b in batches]
    first = teacher()
    first(batches[0].clone())
    resumed = ScriptedTeacher(beta=1.0, eps_mistake=0.2, eps_equal=0.1, seed=999)
    resumed.load_state_dict(first.state_dict())
    assert resumed.thres_equal == straight.thres_equal
    assert all(torch.equal(resumed(b.clone())["preference"], y) for b, y in zip(batches[1:], labels[1:]))
    other = ScriptedTeacher(beta=2.0, seed=0)
    with pytest.raises(ValueError, match="parameters"):
        other.load_state_dict(first.state_dict())
    generator = torch.Generator().manual_seed(123)
    assert torch.equal(
        ScriptedTeacher(beta=1.0, generator=generator)(batches[0].clone())["preference"],
        ScriptedTeacher(beta=1.0, seed=123)(batches[0].clone())["preference"],
    )


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"beta": float("nan")}, "beta"),
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": 1.5}, "gamma"),
        ({"eps_mistake": -0.1}, "eps_mistake"),
        ({"eps_mistake": 1.5}, "eps_mistake"),
        ({"eps_skip": -0.1}, "eps_skip"),
        ({"eps_equal": float("inf")}, "eps_equal"),
        ({"beta": "1"}, "beta"),
    ],
)
def test_bad_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ScriptedTeacher(**kwargs)


def test_bad_inputs():
    with pytest.raises(ValueError, match="preset"):
        ScriptedTeacher.from_preset("lazy")
    teacher = ScriptedTeacher()
    queries = make_queries(torch.zeros(3, 4), torch.zeros(3, 4))
    del queries["segment_1", "env_reward"]
    with pytest.raises(KeyError, match="env_reward"):
        teacher(queries)
    with pytest.raises(ValueError, match="same length"):
        teacher(
            TensorDict(
                {"segment_0": {"env_reward": torch.zeros(3, 4)}, "segment_1": {"env_reward": torch.zeros(3, 5)}},
                batch_size=[3],
            )
        )
    nan = torch.zeros(3, 4)
    nan[1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        teacher(make_queries(nan, torch.zeros(3, 4)))
    with pytest.raises(RuntimeError, match="update_thresholds"):
        ScriptedTeacher.from_preset("equal")(make_queries(torch.zeros(3, 4), torch.zeros(3, 4)))
    for args, name in [
        ((float("nan"), 50, 1000), "mean_episode_return"),
        ((1.0, 0, 1000), "segment_length"),
        ((1.0, 50, 0), "max_episode_steps"),
    ]:
        with pytest.raises(ValueError, match=name):
            teacher.update_thresholds(*args)


def test_accepts_trailing_singleton_rewards():
    queries = TensorDict(
        {"segment_0": {"env_reward": torch.zeros(2, 4, 1)}, "segment_1": {"env_reward": torch.ones(2, 4, 1)}},
        batch_size=[2],
    )
    assert ScriptedTeacher()(queries)["preference"].tolist() == [1.0, 1.0]


@pytest.mark.parametrize("beta", [0.25, 3.0])
def test_a_stochastic_teacher_prefers_with_probability_sigmoid_of_beta_times_the_return_gap(beta):
    """The label frequency against sigmoid(beta (G1 - G0)), for a beta other than 1 (beta ignored would fail)."""
    n, gap = 20_000, 0.5
    queries = TensorDict(
        {"segment_0": {"env_reward": torch.zeros(n, 5)}, "segment_1": {"env_reward": torch.full((n, 5), gap / 5)}}, [n]
    )
    labels = ScriptedTeacher(beta=beta, seed=0)(queries)["preference"]
    expected = 1 / (1 + math.exp(-beta * gap))
    assert abs(labels.mean().item() - expected) < 4 * math.sqrt(expected * (1 - expected) / n)


def test_myopic_returns_on_batched_double_rewards():
    # [*B, T] with two batch dims, in float64: the weights are exact powers of gamma
    r = torch.rand(2, 3, 7, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    loop = torch.tensor(
        [[sum(0.9 ** (6 - t) * row[t].item() for t in range(7)) for row in b] for b in r], dtype=torch.float64
    )
    torch.testing.assert_close(myopic_returns(r, 0.9), loop, rtol=1e-14, atol=1e-14)


def test_beta_scales_the_return_gap_between_nonzero_returns():
    # G0 = 3 and G1 = 3.5: the label follows sigmoid(beta (G1 - G0)), not a function of G1 + G0.
    n, beta = 20_000, 2.0
    labels = ScriptedTeacher(beta=beta, seed=1)(returns_queries(torch.full((n,), 3.0), torch.full((n,), 3.5)))
    expected = 1 / (1 + math.exp(-beta * 0.5))
    assert abs(labels["preference"].mean().item() - expected) < 4 * math.sqrt(expected * (1 - expected) / n)


def test_stochastic_labels_are_bernoulli_draws_from_the_teachers_generator():
    # One uniform draw per pair and batch, compared with sigmoid(beta * gap); nothing else drawn
    # (eps_mistake = 0 draws no flips), so a second batch continues the same stream.
    g = torch.Generator().manual_seed(6)
    gap = torch.randn(2, 50, generator=g)
    teacher = ScriptedTeacher(beta=1.5, seed=42)
    stream = torch.Generator().manual_seed(42)
    for batch in gap:
        labels = teacher(returns_queries(torch.zeros(50), batch))["preference"]
        expected = (torch.rand(50, generator=stream) < torch.sigmoid(1.5 * batch)).float()
        assert torch.equal(labels, expected)


def test_beta_zero_is_deterministic():
    g = torch.Generator().manual_seed(7)
    g0, g1 = torch.randn(64, generator=g), torch.randn(64, generator=g)
    out = ScriptedTeacher(beta=0.0, seed=0)(returns_queries(g0, g1))
    assert torch.equal(out["preference"], (g1 > g0).float())


def test_skip_thresholds_below_one_still_skip():
    teacher = ScriptedTeacher(eps_skip=0.1, seed=0)
    teacher.update_thresholds(100.0, 50, 1000)  # margin 5, thres_skip 0.5
    _, kept = teacher.label(returns_queries(torch.tensor([0.2, 0.2, 0.7]), torch.tensor([0.4, 0.6, 0.1])))
    assert kept.tolist() == [False, True, True]


def test_one_step_segments_and_unit_thresholds():
    # T = 1: rewards [N, 1] are N one-step segments, not a trailing singleton to squeeze
    queries = make_queries(torch.tensor([[1.0], [0.0]]), torch.tensor([[0.0], [2.0]]))
    assert ScriptedTeacher()(queries)["preference"].tolist() == [0.0, 1.0]
    teacher = ScriptedTeacher(eps_equal=0.5)
    teacher.update_thresholds(4.0, 1, 1)  # the smallest segment and episode: margin 4
    assert teacher.thres_equal == 2.0


def test_extra_repr_names_the_five_parameters():
    assert ScriptedTeacher.from_preset("noisy", seed=0).extra_repr() == (
        "beta=1.0, gamma=1.0, eps_mistake=0.0, eps_skip=0.0, eps_equal=0.0"
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"beta": float("nan")}, "beta must be a finite number, got nan."),
        ({"gamma": 0.0}, "gamma must be in (0, 1], got 0.0."),
        ({"gamma": 1.5}, "gamma must be in (0, 1], got 1.5."),
        ({"eps_mistake": 1.5}, "eps_mistake must be in [0, 1], got 1.5."),
        ({"eps_skip": -0.1}, "eps_skip must be >= 0, got -0.1."),
        ({"eps_equal": -0.1}, "eps_equal must be >= 0, got -0.1."),
    ],
)
def test_bad_parameters_are_named_exactly(kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        ScriptedTeacher(**kwargs)


def test_bad_inputs_are_named_exactly():
    teacher = ScriptedTeacher()
    for args, message in [
        ((float("nan"), 50, 1000), "mean_episode_return must be a finite number, got nan."),
        ((1.0, True, 1000), "segment_length must be a positive int, got True."),
        ((1.0, 50, 0), "max_episode_steps must be a positive int, got 0."),
    ]:
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            teacher.update_thresholds(*args)
    queries = make_queries(torch.zeros(3, 4), torch.zeros(3, 4))
    del queries["segment_1", "env_reward"]
    message = (
        "ScriptedTeacher needs the true per-step reward at ('segment_1', 'env_reward') (shape [N, T]); the "
        "queries have [\"('segment_0', 'env_reward')\", \"('segment_0', 'observation')\", "
        "\"('segment_1', 'observation')\"]."
    )
    with pytest.raises(KeyError) as missing:
        teacher(queries)
    assert missing.value.args == (message,)
    wide = TensorDict(
        {"segment_0": {"env_reward": torch.zeros(3, 4, 2)}, "segment_1": {"env_reward": torch.zeros(3, 4, 2)}},
        batch_size=[3],
    )
    with pytest.raises(
        ValueError, match=re.escape("('segment_0', 'env_reward') must have shape [N, T] with N = 3, got (3, 4, 2).")
    ):
        teacher(wide)
    uneven = TensorDict(
        {"segment_0": {"env_reward": torch.zeros(3, 4)}, "segment_1": {"env_reward": torch.zeros(3, 5)}}, batch_size=[3]
    )
    with pytest.raises(ValueError, match=re.escape("both segments must have the same length; got (3, 4) and (3, 5).")):
        teacher(uneven)
    with pytest.raises(
        ValueError, match=re.escape("queries must have one batch dimension [N], got batch_size (3, 4).")
    ):
        teacher(TensorDict({"segment_0": {"env_reward": torch.zeros(3, 4)}}, batch_size=[3, 4]))
    message = (
        "this teacher skips or answers 'equal' relative to a margin: call "
        "update_thresholds(mean_episode_return, segment_length, max_episode_steps) before labelling."
    )
    for preset in ("skip", "equal"):
        with pytest.raises(RuntimeError, match=f"^{re.escape(message)}$"):
            ScriptedTeacher.from_preset(preset)(make_queries(torch.zeros(3, 4), torch.zeros(3, 4)))


def test_a_stochastic_teacher_draws_from_the_bradley_terry_model_the_loss_learns():
    """One model of preference for teacher and reward: its draw is uniform < P(σ1 ≻ σ0) of objectives."""
    from torchrl_annopref.objectives import bradley_terry_probability

    g = torch.Generator().manual_seed(4)
    r0, r1 = torch.randn(300, 6, generator=g), torch.randn(300, 6, generator=g)
    labels = ScriptedTeacher(beta=0.7, gamma=0.9, seed=5)(make_queries(r0, r1))["preference"]
    p1 = bradley_terry_probability(myopic_returns(r0, 0.9), myopic_returns(r1, 0.9), beta=0.7)
    assert torch.equal(labels, (torch.rand(300, generator=torch.Generator().manual_seed(5)) < p1).float())
