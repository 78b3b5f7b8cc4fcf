import pytest
import torch
from tensordict import TensorDict

from torchrl_annopref import RewardModelEnsemble
from torchrl_annopref.reward import ACTIVATIONS


def test_defaults_are_the_papers():
    ens = RewardModelEnsemble(5, 2)
    assert ens.num_members == 3
    assert ens.num_cells == [300, 300, 300]
    assert ens.output_activation == "tanh"
    assert ens.activation == "leaky_relu"  # B-Pref's reward network
    assert [tuple(w.shape) for w in ens.weights] == [(3, 7, 300), (3, 300, 300), (3, 300, 300), (3, 300, 1)]


def test_tensordict_io_member_dim_first():
    ens = RewardModelEnsemble(4, 2, num_cells=8, seed=0)
    td = TensorDict(observation=torch.randn(5, 7, 4), action=torch.randn(5, 7, 2), batch_size=[5, 7])
    out = ens(td)
    assert out.batch_size == torch.Size([3, 5, 7])
    assert out["member_reward"].shape == (3, 5, 7, 1)
    assert out["member_reward"].abs().max() <= 1  # tanh output


@pytest.mark.parametrize("rows", [18, 2048], ids=["unpadded", "padded"])  # padding starts at 1024 rows
@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_vectorised_equals_independent_members(activation, rows):
    ens = RewardModelEnsemble(4, 2, num_cells=[9, 7], activation=activation, seed=1)
    obs, act = torch.randn(rows // 3, 3, 4), torch.randn(rows // 3, 3, 2)
    rewards = ens.member_rewards(obs, act)
    x = torch.cat([obs, act], -1)
    for m in range(3):
        member = ens.member_module(m)
        torch.testing.assert_close(rewards[m], member(x).squeeze(-1))


@pytest.mark.parametrize("rows", [10, 1030], ids=["unpadded", "padded"])
@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("output_activation", ["tanh", "sigmoid", "identity"])
def test_analytic_input_gradient_equals_autograd(activation, output_activation, rows):
    ens = RewardModelEnsemble(
        4, 2, num_cells=[9, 7, 5], activation=activation, output_activation=output_activation, seed=2
    )
    x = torch.randn(rows, 6, requires_grad=True)
    reward, grad = ens.reward_and_input_gradient(x)
    for m in range(3):
        member = ens.member_module(m)
        (expected,) = torch.autograd.grad(member(x).sum(), x)
        torch.testing.assert_close(grad[m], expected)
        torch.testing.assert_close(reward[m], member(x).squeeze(-1))


@pytest.mark.parametrize("rows", [5, 1200])  # the stacked small-batch path and the vmap path
def test_mean_reward_is_the_members_mean_with_their_population_std_and_gradients(rows):
    ens = RewardModelEnsemble(4, 2, num_members=4, num_cells=8, seed=1)
    obs, act = torch.randn(rows, 4), torch.randn(rows, 2)
    members = torch.stack([ens.member_module(i)(torch.cat([obs, act], -1)).squeeze(-1) for i in range(4)])  # [E, N]
    mean, std = ens.mean_reward(obs, act, with_std=True)
    assert mean.shape == std.shape == (rows,)
    torch.testing.assert_close(mean, members.sum(0) / 4)
    torch.testing.assert_close(std, ((members - members.sum(0) / 4) ** 2).sum(0).div(4).sqrt())
    assert torch.equal(ens.mean_reward(obs, act), mean)
    # Gradients flow: each member's parameters get 1/E of that member's own gradient.
    (g_mean,) = torch.autograd.grad(ens.mean_reward(obs, act).sum(), ens.weights[0])
    (g_members,) = torch.autograd.grad(ens.member_rewards(obs, act).sum(), ens.weights[0])
    assert g_mean.abs().sum() > 0
    torch.testing.assert_close(g_mean, g_members / 4)


def test_seeded_construction_is_reproducible_and_members_differ():
    a, b, c = RewardModelEnsemble(3, 1, seed=7), RewardModelEnsemble(3, 1, seed=7), RewardModelEnsemble(3, 1, seed=8)
    for wa, wb, wc in zip(a.weights, b.weights, c.weights):
        assert torch.equal(wa, wb)
        assert not torch.equal(wa, wc)
        assert not torch.equal(wa[0], wa[1])  # members initialised separately


def test_padding_does_not_change_parameters_or_state_dict():
    ens = RewardModelEnsemble(3, 1, num_cells=[5, 300], seed=0)
    # stored parameters keep their real sizes; padding exists only at compute time
    assert {k: tuple(v.shape) for k, v in ens.state_dict().items()} == {
        "weights.0": (3, 4, 5),
        "weights.1": (3, 5, 300),
        "weights.2": (3, 300, 1),
        "biases.0": (3, 5),
        "biases.1": (3, 300),
        "biases.2": (3, 1),
    }


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"activation": "gelu"}, "activation='gelu'"),
        ({"output_activation": "softmax"}, "output_activation='softmax'"),
        ({"num_members": 0}, "num_members"),
        ({"num_cells": [4, 0]}, "num_cells"),
    ],
)
def test_bad_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RewardModelEnsemble(3, 1, **kwargs)


def test_bad_input_shape_names_dims():
    ens = RewardModelEnsemble(3, 1, num_cells=4)
    with pytest.raises(ValueError, match=r"observation \[..., 3\] and action \[..., 1\]"):
        ens.member_rewards(torch.randn(2, 4), torch.randn(2, 1))


def _bpref_member(x, weights, biases):
    """B-Pref's reward MLP written out: LeakyReLU with negative slope 0.01 (the literal, not the module's
    constant) after each hidden layer, tanh on the output."""
    h = x
    for w, b in zip(weights[:-1], biases[:-1]):
        z = h @ w + b
        h = torch.where(z > 0, z, 0.01 * z)
    return torch.tanh(h @ weights[-1] + biases[-1]).squeeze(-1)


def test_default_hidden_activation_is_leaky_relu_with_slope_one_hundredth():
    # A known example first: one unit, pre-activation -5, so the slope alone decides the reward.
    ens = RewardModelEnsemble(1, 1, num_members=1, num_cells=[1], output_activation="identity")
    with torch.no_grad():
        ens.weights[0].copy_(torch.ones(1, 2, 1))
        ens.weights[1].copy_(torch.ones(1, 1, 1))
        for b in ens.biases:
            b.zero_()
    obs, act = torch.tensor([[-3.0]]), torch.tensor([[-2.0]])
    assert ens.member_rewards(obs, act).item() == pytest.approx(-0.05)
    _, grad = ens.reward_and_input_gradient(torch.tensor([[-3.0, -2.0]]))
    torch.testing.assert_close(grad, torch.full((1, 1, 2), 0.01))
    assert ens.member_module(0)(torch.tensor([[-3.0, -2.0]])).item() == pytest.approx(-0.05)
    # Then the default network on random inputs, against the hand-written member and its autograd gradient.
    ens = RewardModelEnsemble(4, 2, num_cells=[9, 7], seed=4)
    x = torch.randn(50, 6, generator=torch.Generator().manual_seed(0)) * 3
    reward, grad = ens.reward_and_input_gradient(x)
    for m in range(3):
        weights, biases = [w[m] for w in ens.weights], [b[m] for b in ens.biases]
        xm = x.clone().requires_grad_(True)
        expected = _bpref_member(xm, weights, biases)
        (expected_grad,) = torch.autograd.grad(expected.sum(), xm)
        torch.testing.assert_close(reward[m], expected.detach())
        torch.testing.assert_close(grad[m], expected_grad)
        torch.testing.assert_close(ens.member_module(m)(x).squeeze(-1), expected.detach())


def test_initialisation_is_torch_linear_default_for_weights_and_biases():
    ens = RewardModelEnsemble(7, 3, num_cells=[400], seed=5)
    for w, b in zip(ens.weights, ens.biases):
        bound = 1 / w.shape[1] ** 0.5  # uniform in +-1/sqrt(fan_in)
        for p in (w, b):
            assert p.abs().max() <= bound
            if p.numel() >= 100:  # enough draws to reach both ends of the range
                assert p.max() > 0.9 * bound and p.min() < -0.9 * bound
    again = RewardModelEnsemble(7, 3, num_cells=[400], seed=5)
    for b, b_again in zip(ens.biases, again.biases):
        assert torch.equal(b, b_again)  # the seed covers the biases too


@pytest.mark.parametrize("output_activation", ["silu", "leaky_relu"])
def test_analytic_input_gradient_through_output_activations_that_read_the_pre_activation(output_activation):
    ens = RewardModelEnsemble(4, 2, num_cells=[9], activation="tanh", output_activation=output_activation, seed=3)
    x = torch.randn(12, 6, generator=torch.Generator().manual_seed(1)) * 3
    _, grad = ens.reward_and_input_gradient(x)
    for m in range(3):
        xm = x.clone().requires_grad_(True)
        (expected,) = torch.autograd.grad(ens.member_module(m)(xm).sum(), xm)
        torch.testing.assert_close(grad[m], expected)


def test_float64_inputs_are_cast_to_the_parameters_dtype():
    ens = RewardModelEnsemble(3, 1, num_cells=4, seed=0)
    obs, act = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 1, dtype=torch.float64)
    rewards = ens.member_rewards(obs, act)
    assert rewards.dtype == torch.float32
    torch.testing.assert_close(rewards, ens.member_rewards(obs.float(), act.float()))
    out = ens(TensorDict(observation=obs.float(), action=act.float(), batch_size=[5]))
    assert out.device == torch.device("cpu")  # the output lives where the rewards were computed


@pytest.mark.parametrize("name", ["observation_dim", "action_dim", "num_members"])
def test_bad_sizes_are_named_exactly(name):
    kwargs = {"observation_dim": 3, "action_dim": 1, name: 0}
    with pytest.raises(ValueError, match=rf"^{name} must be a positive int, got 0\.$"):
        RewardModelEnsemble(kwargs.pop("observation_dim"), kwargs.pop("action_dim"), **kwargs)


def test_bad_input_messages_give_the_shapes():
    import re

    ens = RewardModelEnsemble(3, 1, num_cells=4)
    message = "expected inputs whose last dimension is observation_dim + action_dim = 3 + 1 = 4, got shape (2, 5)."
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        ens.rewards_from_input(torch.randn(2, 5))
    message = "observation (2, 3) and action (4, 1) must share their batch dimensions."
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        ens.member_rewards(torch.randn(2, 3), torch.randn(4, 1))
