import pytest
import torch
from captum.attr import IntegratedGradients

from torchrl_annopref import RewardModelEnsemble
from torchrl_annopref.saliency import (
    gradient_saliency,
    integrated_gradients_saliency,
    segment_saliency,
    smoothgrad_saliency,
)

OBS, ACT, T = 4, 2, 5


@pytest.fixture
def ens():
    return RewardModelEnsemble(OBS, ACT, num_cells=[16, 16], activation="tanh", seed=3)


@pytest.fixture
def segments():
    g = torch.Generator().manual_seed(0)
    return torch.randn(3, 2, T, OBS, generator=g), torch.randn(3, 2, T, ACT, generator=g)


def _member_grad(member, x, create_graph=False):
    x = x.detach().requires_grad_(True)
    (g,) = torch.autograd.grad(member(x).sum(), x, create_graph=create_graph)
    return g


def test_gradient_saliency_equals_per_member_autograd(ens, segments):
    obs, act = segments
    xi = gradient_saliency(ens, obs, act)
    assert xi.shape == (3, 3, 2, T)
    x = torch.cat([obs, act], -1)
    for m in range(3):
        expected = _member_grad(ens.member_module(m), x).abs().sum(-1)
        torch.testing.assert_close(xi[m], expected)


def test_smoothgrad_equals_independent_computation(ens, segments):
    obs, act = segments
    K, noise = 4, 0.3
    xi = smoothgrad_saliency(ens, obs, act, samples=K, noise=noise, generator=torch.Generator().manual_seed(5))
    x = torch.cat([obs, act], -1)
    eps = torch.randn((K, *x.shape), generator=torch.Generator().manual_seed(5))
    std = x.std(dim=-2, keepdim=True, unbiased=False)  # per feature, over the segment's steps
    for m in range(3):
        member = ens.member_module(m)
        grads = torch.stack([_member_grad(member, x + eps[k] * noise * std) for k in range(K)])
        torch.testing.assert_close(xi[m], grads.mean(0).abs().sum(-1))


def test_smoothgrad_without_noise_is_the_gradient(ens, segments):
    obs, act = segments
    torch.testing.assert_close(smoothgrad_saliency(ens, obs, act, samples=3, noise=0.0), gradient_saliency(ens, obs, act))


def test_integrated_gradients_match_captum_and_completeness(ens, segments):
    obs, act = segments
    steps = 20
    xi = integrated_gradients_saliency(ens, obs, act, steps=steps)
    x = torch.cat([obs, act], -1).reshape(-1, OBS + ACT)
    for m in range(3):
        member = ens.member_module(m)
        ig = IntegratedGradients(lambda inp: member(inp).squeeze(-1))
        attr = ig.attribute(x, baselines=torch.zeros_like(x), n_steps=steps, method="riemann_middle")
        torch.testing.assert_close(xi[m].reshape(-1), attr.abs().sum(-1), rtol=1e-4, atol=1e-5)
        # completeness: attributions sum to F(x) - F(0), up to the quadrature error
        gap = (member(x) - member(torch.zeros_like(x))).squeeze(-1)
        torch.testing.assert_close(attr.sum(-1), gap, rtol=0, atol=2e-3)


@pytest.mark.parametrize("activation", ["tanh", "leaky_relu", "relu", "silu"])
def test_saliency_is_differentiable_like_double_backward(segments, activation):
    ens = RewardModelEnsemble(OBS, ACT, num_cells=[16, 16], activation=activation, seed=3)
    obs, act = segments
    xi = gradient_saliency(ens, obs, act)
    xi.sum().backward()
    x = torch.cat([obs, act], -1)
    for m in range(3):
        member = ens.member_module(m)
        loss = _member_grad(member, x, create_graph=True).abs().sum()
        expected = torch.autograd.grad(loss, [member[0].weight, member[2].weight])
        torch.testing.assert_close(ens.weights[0].grad[m], expected[0].T)
        torch.testing.assert_close(ens.weights[1].grad[m], expected[1].T)


def test_unknown_method_and_bad_arguments(ens, segments):
    obs, act = segments
    with pytest.raises(ValueError, match="saliency method 'shap'"):
        segment_saliency(ens, obs, act, "shap")
    with pytest.raises(ValueError, match="samples must be >= 1"):
        smoothgrad_saliency(ens, obs, act, samples=0)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        integrated_gradients_saliency(ens, obs, act, steps=0)
