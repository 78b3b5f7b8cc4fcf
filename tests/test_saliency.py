import pytest
import torch
from captum.attr import IntegratedGradients

from torchrl_annopref import RewardModelEnsemble
from torchrl_annopref.saliency import (
    attribute_along_path,
    gradient_saliency,
    integrated_gradients_saliency,
    path_quadrature,
    segment_saliency,
    smoothgrad_saliency,
)
from torchrl_annopref.teachers import integrated_gradients

OBS, ACT, T = 4, 2, 5


@pytest.fixture
def ens():
    return RewardModelEnsemble(OBS, ACT, num_cells=[16, 16], activation="tanh", seed=3)


@pytest.fixture
def segments():
    g = torch.Generator().manual_seed(0)
    return torch.randn(3, 2, T, OBS, generator=g), torch.randn(3, 2, T, ACT, generator=g)


def _squeezed(member):
    """captum's forward function for one member: ``[N, D] -> [N]``."""
    return lambda inp: member(inp).squeeze(-1)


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
    torch.testing.assert_close(
        smoothgrad_saliency(ens, obs, act, samples=3, noise=0.0), gradient_saliency(ens, obs, act)
    )


def test_integrated_gradients_match_captum_and_completeness(ens, segments):
    obs, act = segments
    steps = 20
    xi = integrated_gradients_saliency(ens, obs, act, steps=steps)
    x = torch.cat([obs, act], -1).reshape(-1, OBS + ACT)
    for m in range(3):
        member = ens.member_module(m)
        ig = IntegratedGradients(_squeezed(member))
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
    with pytest.raises(ValueError, match="samples must be a positive int, got 0"):
        smoothgrad_saliency(ens, obs, act, samples=0)
    with pytest.raises(ValueError, match="steps must be a positive int, got 0"):
        integrated_gradients_saliency(ens, obs, act, steps=0)


def test_defaults_and_dispatch_by_name(ens, segments):
    obs, act = segments
    g = lambda: torch.Generator().manual_seed(11)  # noqa: E731
    # SmoothGrad is the default method, with K = 16 and noise 0.01 (the paper's settings)
    default = segment_saliency(ens, obs, act, generator=g())
    torch.testing.assert_close(default, smoothgrad_saliency(ens, obs, act, samples=16, noise=0.01, generator=g()))
    assert not torch.allclose(default, smoothgrad_saliency(ens, obs, act, samples=15, noise=0.01, generator=g()))
    assert not torch.allclose(default, smoothgrad_saliency(ens, obs, act, samples=16, noise=0.5, generator=g()))
    torch.testing.assert_close(smoothgrad_saliency(ens, obs, act, generator=g()), default)
    # IG by name, its options forwarded; 32 steps by default
    torch.testing.assert_close(
        segment_saliency(ens, obs, act, "integrated_gradients", steps=3),
        integrated_gradients_saliency(ens, obs, act, steps=3),
    )
    assert torch.equal(
        integrated_gradients_saliency(ens, obs, act), integrated_gradients_saliency(ens, obs, act, steps=32)
    )
    assert not torch.allclose(
        integrated_gradients_saliency(ens, obs, act, steps=3), integrated_gradients_saliency(ens, obs, act, steps=32)
    )


def test_one_sample_and_one_step_are_allowed(ens, segments):
    obs, act = segments
    x = torch.cat([obs, act], -1)
    eps = torch.randn((1, *x.shape), generator=torch.Generator().manual_seed(2))
    noisy = x + eps[0] * 0.3 * x.std(dim=-2, keepdim=True, unbiased=False)
    xi = smoothgrad_saliency(ens, obs, act, samples=1, noise=0.3, generator=torch.Generator().manual_seed(2))
    ig = integrated_gradients_saliency(ens, obs, act, steps=1)  # the midpoint rule's one point, x / 2
    for m in range(3):
        member = ens.member_module(m)
        torch.testing.assert_close(xi[m], _member_grad(member, noisy).abs().sum(-1))
        torch.testing.assert_close(ig[m], (x * _member_grad(member, x / 2)).abs().sum(-1))


def test_single_unbatched_segment_takes_the_noise_scale_over_its_steps(ens, segments):
    # [T, D] and [N, T, D] inputs: the std is over the step dimension (-2) whatever the batch dims
    obs, act = segments[0][0], segments[1][0]  # [2, T, obs]: two segments
    for o, a in ((obs, act), (obs[0], act[0])):
        x = torch.cat([o, a], -1)
        eps = torch.randn((2, *x.shape), generator=torch.Generator().manual_seed(4))
        xi = smoothgrad_saliency(ens, o, a, samples=2, noise=0.5, generator=torch.Generator().manual_seed(4))
        std = x.std(dim=-2, keepdim=True, unbiased=False)
        for m in range(3):
            member = ens.member_module(m)
            grads = torch.stack([_member_grad(member, x + eps[k] * 0.5 * std) for k in range(2)])
            torch.testing.assert_close(xi[m], grads.mean(0).abs().sum(-1))


@pytest.mark.parametrize("shape", ["per_feature", "per_step"])
def test_integrated_gradients_from_a_baseline_match_captum(ens, segments, shape):
    obs, act = segments
    x = torch.cat([obs, act], -1)
    if shape == "per_feature":
        baseline = torch.linspace(-1.0, 1.0, OBS + ACT)  # broadcast to every step
    else:
        baseline = torch.randn(x.shape, generator=torch.Generator().manual_seed(8))
    xi = integrated_gradients_saliency(ens, obs, act, steps=20, baseline=baseline)
    flat, base = x.reshape(-1, OBS + ACT), baseline.expand_as(x).reshape(-1, OBS + ACT)
    for m in range(3):
        member = ens.member_module(m)
        attr = IntegratedGradients(_squeezed(member)).attribute(
            flat, baselines=base, n_steps=20, method="riemann_middle"
        )
        torch.testing.assert_close(xi[m].reshape(-1), attr.abs().sum(-1), rtol=1e-4, atol=1e-5)
    assert not torch.allclose(xi, integrated_gradients_saliency(ens, obs, act, steps=20), atol=1e-3)


def test_double_precision_inputs_are_integrated_in_double(segments):
    ens = RewardModelEnsemble(OBS, ACT, num_cells=[16, 16], activation="tanh", seed=3).double()
    obs, act = (s.double() for s in segments)
    x = torch.cat([obs, act], -1)
    ig = integrated_gradients_saliency(ens, obs, act, steps=7)
    alphas = [(s + 0.5) / 7 for s in range(7)]  # Python floats: exact midpoints
    eps = torch.randn((3, *x.shape), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    xi = smoothgrad_saliency(ens, obs, act, samples=3, noise=0.2, generator=torch.Generator().manual_seed(1))
    std = x.std(dim=-2, keepdim=True, unbiased=False)
    for m in range(3):
        member = ens.member_module(m).double()
        mean_grad = sum(_member_grad(member, a * x) for a in alphas) / 7
        torch.testing.assert_close(ig[m], (x * mean_grad).abs().sum(-1), rtol=1e-12, atol=1e-12)
        grads = torch.stack([_member_grad(member, x + eps[k] * 0.2 * std) for k in range(3)])
        torch.testing.assert_close(xi[m], grads.mean(0).abs().sum(-1), rtol=1e-12, atol=1e-12)
    assert ig.dtype == xi.dtype == torch.float64


def test_negative_noise_is_refused_by_name(ens, segments):
    with pytest.raises(ValueError, match=r"^noise must be >= 0, got -0\.1\.$"):
        smoothgrad_saliency(ens, *segments, noise=-0.1)


# --- the one Integrated Gradients: quadrature, path, and both callers agreeing -----------------


@pytest.mark.parametrize("method", ["riemann_left", "riemann_right", "riemann_middle", "riemann_trapezoid"])
def test_path_quadrature_riemann_rules(method):
    alphas, weights = path_quadrature(4, method, dtype=torch.float64)
    expected = {
        "riemann_left": [0, 1 / 4, 2 / 4, 3 / 4],
        "riemann_right": [1 / 4, 2 / 4, 3 / 4, 1],
        "riemann_middle": [1 / 8, 3 / 8, 5 / 8, 7 / 8],
        "riemann_trapezoid": [0, 1 / 3, 2 / 3, 1],
    }[method]
    assert alphas.tolist() == pytest.approx(expected)
    assert float(weights.sum()) == pytest.approx(1.0)  # every rule integrates a constant exactly
    # ... and a linear function exactly where the rule is symmetric (trapezoid, midpoint).
    if method in ("riemann_middle", "riemann_trapezoid"):
        assert float((weights * alphas).sum()) == pytest.approx(0.5)


def test_path_quadrature_gauss_legendre_is_exact_to_degree_2n_minus_1():
    alphas, weights = path_quadrature(4, dtype=torch.float64)
    for degree in range(8):  # ∫₀¹ α^k dα = 1/(k+1)
        assert float((weights * alphas**degree).sum()) == pytest.approx(1 / (degree + 1), abs=1e-12)
    assert float((weights * alphas**8).sum()) != pytest.approx(1 / 9, abs=1e-9)
    assert alphas.dtype == torch.float64 and bool(((alphas > 0) & (alphas < 1)).all())


def test_path_quadrature_refuses_bad_arguments():
    with pytest.raises(ValueError, match="method must be one of"):
        path_quadrature(4, "simpson")
    with pytest.raises(ValueError, match="riemann_trapezoid needs n_steps >= 2"):
        path_quadrature(1, "riemann_trapezoid")
    with pytest.raises(ValueError, match="^n_steps must be a positive int, got 0"):
        path_quadrature(0)
    alphas, weights = path_quadrature(2, "riemann_trapezoid", dtype=torch.float64)  # the fewest it takes
    assert alphas.tolist() == [0.0, 1.0] and weights.tolist() == [0.5, 0.5]


def test_trapezoid_differs_from_captum_by_its_weights_only(ens, segments):
    # captum weights its trapezoid's n points 1/n (ends halved) on a grid of spacing 1/(n-1),
    # so its integral is ours times (n-1)/n: the one rule whose numbers we do not share.
    obs, act = segments
    member = ens.member_module(0)
    x = ens.concat_inputs(obs, act).reshape(-1, T, OBS + ACT)
    ours = integrated_gradients(member, x, n_steps=5, method="riemann_trapezoid")
    theirs = IntegratedGradients(_squeezed(member)).attribute(
        x.reshape(-1, OBS + ACT), n_steps=5, method="riemann_trapezoid"
    )
    assert torch.allclose(ours.reshape(-1, OBS + ACT) * 4 / 5, theirs, atol=1e-6)


def test_chunked_path_equals_the_whole_path_in_value_and_gradient(ens, segments):
    obs, act = segments
    x = ens.concat_inputs(obs, act)

    def gradient(points):
        return ens.reward_and_input_gradient(points)[1]

    whole = attribute_along_path(gradient, x, torch.zeros_like(x), n_steps=7)
    chunked = attribute_along_path(gradient, x, torch.zeros_like(x), n_steps=7, chunk_size=3)
    assert whole.shape == (ens.num_members, *x.shape)
    assert torch.allclose(whole, chunked, atol=1e-6)
    g_whole = torch.autograd.grad(whole.square().sum(), ens.weights[0])[0]
    g_chunked = torch.autograd.grad(chunked.square().sum(), ens.weights[0])[0]
    assert g_whole.abs().sum() > 0 and torch.allclose(g_whole, g_chunked, atol=1e-5)
    with pytest.raises(ValueError, match="^chunk_size must be a positive int, got 0"):
        attribute_along_path(gradient, x, torch.zeros_like(x), n_steps=7, chunk_size=0)


@pytest.mark.parametrize("method", ["riemann_middle", "gausslegendre"])
def test_loss_saliency_and_oracle_attributions_are_one_integrated_gradients(ens, segments, method):
    # The loss's IG (analytic gradient of the ensemble) and the oracle's (autograd of any network)
    # give the same numbers for a member taken out as a plain nn.Sequential.
    obs, act = segments
    xi = integrated_gradients_saliency(ens, obs, act, steps=6, method=method)  # [E, 3, 2, T]
    x = ens.concat_inputs(obs, act).reshape(-1, T, OBS + ACT)
    for m in range(ens.num_members):
        oracle = integrated_gradients(ens.member_module(m), x, n_steps=6, method=method, internal_batch_size=4)
        assert torch.allclose(oracle.abs().sum((-2, -1)).reshape(3, 2, T), xi[m], atol=1e-5)
