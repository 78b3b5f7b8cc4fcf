"""Each equation of torchrl_annopref.objectives.functional against a computation written differently:
explicit loops over members, pairs, segments and steps with Python's math module."""

import math

import pytest
import torch

from torchrl_annopref.objectives import (
    bradley_terry_logits,
    bradley_terry_probability,
    contribution_annotation_loss,
    mark_cross_entropy,
    preference_accuracy,
    preference_loss,
    saliency_annotation_loss,
    saliency_marked_share,
    standardize_steps,
    step_contributions,
    structural_loss,
)

E, N, T = 3, 5, 4


def _randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _marks(seed=1):
    return torch.rand(N, 2, T, generator=torch.Generator().manual_seed(seed)) < 0.4


PREFERENCE = torch.tensor([1.0, 0.0, 0.5, 0.7, 0.3], dtype=torch.float64)


def _bce(z, q):
    p = 1 / (1 + math.exp(-z))
    return -(q * math.log(p) + (1 - q) * math.log(1 - p))


def _standardized(values):
    mean = sum(values) / len(values)
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
    return [(v - mean) / (std + 1e-6) for v in values]


@pytest.mark.parametrize("beta", [1.0, 0.5, 3.0])
def test_bradley_terry_is_the_softmax_of_scaled_returns(beta):
    returns_0, returns_1 = _randn(E, N, seed=2), _randn(N, seed=3)  # broadcast: one σ1 return for all members
    logits = bradley_terry_logits(returns_0, returns_1, beta)
    probability = bradley_terry_probability(returns_0, returns_1, beta)
    assert logits.shape == probability.shape == (E, N)
    for m in range(E):
        for n in range(N):
            r0, r1 = returns_0[m, n].item(), returns_1[n].item()
            assert logits[m, n].item() == pytest.approx(beta * (r1 - r0), rel=1e-12)
            softmax = math.exp(beta * r1) / (math.exp(beta * r0) + math.exp(beta * r1))
            assert probability[m, n].item() == pytest.approx(softmax, rel=1e-12)


def test_preference_loss_is_the_mean_cross_entropy_and_its_gradient_is_p_minus_y():
    logits = _randn(E, N, seed=4).requires_grad_(True)
    loss = preference_loss(logits, PREFERENCE)
    expected = sum(_bce(logits[m, n].item(), PREFERENCE[n].item()) for m in range(E) for n in range(N)) / (E * N)
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    (grad,) = torch.autograd.grad(loss, logits)
    for m in range(E):
        for n in range(N):
            p = 1 / (1 + math.exp(-logits[m, n].item()))
            assert grad[m, n].item() == pytest.approx((p - PREFERENCE[n].item()) / (E * N), rel=1e-9)


def test_preference_accuracy_counts_decisive_pairs_only():
    logits = _randn(E, N, seed=5)
    logits[0, 0] = 0.0  # no preference counts as choosing segment_0
    correct = decisive = 0
    for m in range(E):
        for n in range(N):
            y = PREFERENCE[n].item()
            if y != 0.5:
                decisive += 1
                correct += (logits[m, n].item() > 0) == (y > 0.5)
    accuracy = preference_accuracy(logits, PREFERENCE)
    assert accuracy.dtype == torch.float32
    assert accuracy.item() == pytest.approx(correct / decisive)
    assert math.isnan(preference_accuracy(logits, torch.full((N,), 0.5)).item())


@pytest.mark.parametrize("eps", [0.0, 0.3, 1.0])
def test_mark_cross_entropy_sums_steps_and_averages_the_rest(eps):
    logits, marks = _randn(E, N, 2, T, seed=6), _marks()
    expected = 0.0
    for m in range(E):
        for n in range(N):
            for i in range(2):
                for t in range(T):
                    target = float(marks[n, i, t]) * (1 - eps) + eps / 2
                    expected += _bce(logits[m, n, i, t].item(), target) / (E * N * 2)
    loss = mark_cross_entropy(logits, marks, eps)
    assert loss.item() == pytest.approx(expected, rel=1e-12)
    assert torch.equal(mark_cross_entropy(logits, marks.double(), eps), loss)  # bool or 0/1 marks


def test_standardize_steps_uses_the_population_std():
    x = _randn(N, 2, T, seed=7)
    x[0, 0] = 2.5  # a constant segment maps to zeros
    z = standardize_steps(x)
    for n in range(N):
        for i in range(2):
            assert z[n, i].tolist() == pytest.approx(_standardized(x[n, i].tolist()), rel=1e-9, abs=1e-12)
    assert z[0, 0].abs().max().item() == 0


@pytest.mark.parametrize("standardize", [False, True])
def test_saliency_annotation_loss_equals_the_papers_equation(standardize):
    xi, marks, eps = _randn(E, N, 2, T, seed=8).abs(), _marks(9), 0.1
    expected = 0.0
    for m in range(E):
        for n in range(N):
            for i in range(2):
                logits = xi[m, n, i].tolist()
                logits = _standardized(logits) if standardize else logits
                target = [float(e) * (1 - eps) + eps / 2 for e in marks[n, i]]
                expected += sum(_bce(z, q) for z, q in zip(logits, target)) / (2 * N) / E
    loss = saliency_annotation_loss(xi, marks, label_smoothing=eps, standardize=standardize)
    assert loss.item() == pytest.approx(expected, rel=1e-9)


def _contributions_by_hand(rewards, y):
    """[2][T] lists for one member and pair: centred on the pair's 2T steps, towards the preferred segment."""
    mean = sum(rewards[0] + rewards[1]) / (2 * len(rewards[0]))
    out = []
    for i in range(2):
        centred = [r - mean for r in rewards[i]]
        if y == 0.5:
            out.append([abs(c) for c in centred])
        else:
            weight = (2 * y - 1) if i == 1 else (1 - 2 * y)  # signed towards the preferred segment, soft labels scaled
            out.append([weight * c for c in centred])
    return out


def test_step_contributions_equal_their_definition():
    rewards = _randn(E, N, 2, T, seed=10)
    c = step_contributions(rewards, PREFERENCE)
    assert c.shape == (E, N, 2, T)
    for m in range(E):
        for n in range(N):
            expected = _contributions_by_hand(rewards[m, n].tolist(), PREFERENCE[n].item())
            for i in range(2):
                assert c[m, n, i].tolist() == pytest.approx(expected[i], rel=1e-12, abs=1e-15)
    # the preferred segment's steps above the pair's mean contribute positively
    hard = torch.tensor([1.0], dtype=torch.float64)
    pair = torch.tensor([[[0.0, 0.0], [5.0, 1.0]]], dtype=torch.float64)  # mean 1.5
    assert step_contributions(pair, hard)[0, 1].tolist() == [3.5, -0.5]


@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_contribution_annotation_loss_equals_its_equation(eps):
    rewards, marks = _randn(E, N, 2, T, seed=11), _marks(12)
    expected = 0.0
    for m in range(E):
        for n in range(N):
            contributions = _contributions_by_hand(rewards[m, n].tolist(), PREFERENCE[n].item())
            for i in range(2):
                target = [float(e) * (1 - eps) + eps / 2 for e in marks[n, i]]
                expected += sum(_bce(z, q) for z, q in zip(_standardized(contributions[i]), target)) / (2 * N) / E
    loss = contribution_annotation_loss(rewards, marks, PREFERENCE, label_smoothing=eps)
    assert loss.item() == pytest.approx(expected, rel=1e-9)


def test_structural_loss_is_the_mean_l1_norm_per_segment():
    xi = _randn(E, N, 2, T, seed=13).abs()
    expected = sum(sum(abs(v) for v in xi[m, n, i].tolist()) for m in range(E) for n in range(N) for i in range(2))
    assert structural_loss(xi).item() == pytest.approx(expected / (2 * N) / E, rel=1e-12)


def test_saliency_marked_share_is_the_marked_mass_over_the_total():
    xi, marks = _randn(E, N, 2, T, seed=14).abs(), _marks(15)
    marked = total = 0.0
    for m in range(E):
        for n in range(N):
            for i in range(2):
                for t in range(T):
                    total += xi[m, n, i, t].item()
                    marked += xi[m, n, i, t].item() if marks[n, i, t] else 0.0
    assert saliency_marked_share(xi, marks).item() == pytest.approx(marked / total, rel=1e-12)
    assert saliency_marked_share(torch.zeros(E, N, 2, T), marks).item() == 0  # no saliency: no NaN


def test_preference_accuracy_takes_any_leading_dims():
    from torchrl_annopref.objectives import preference_accuracy

    logits = torch.tensor([[2.0, -1.0, 0.3, 0.0], [1.0, 1.0, -0.3, 0.0]])
    preference = torch.tensor([1.0, 1.0, 0.5, 0.0])  # the tie left out; z = 0 prefers segment 0
    # by hand: member 0 right on pairs 0 and 3, wrong on 1; member 1 right on 0, 1 and 3
    assert preference_accuracy(logits, preference) == pytest.approx(5 / 6)
    assert preference_accuracy(logits[0], preference) == pytest.approx(2 / 3)
    assert preference_accuracy(logits.expand(2, 2, 4), preference) == pytest.approx(5 / 6)


def _contribution_loss_by_torch_loops(rewards, marks, preference, eps):
    """L_contribution with torch scalars, one member, pair, segment and step at a time: autograd through
    it is an independent gradient (the pair's mean, the tie's |.|, the standardisation all differentiated)."""
    total = rewards.new_zeros(())
    for m in range(E):
        for n in range(N):
            steps = [rewards[m, n, i, t] for i in range(2) for t in range(T)]
            mean = sum(steps) / (2 * T)
            y = float(preference[n])
            for i in range(2):
                centred = [rewards[m, n, i, t] - mean for t in range(T)]
                c = (
                    [c.abs() for c in centred]
                    if y == 0.5
                    else [((2 * y - 1) if i == 1 else (1 - 2 * y)) * c for c in centred]
                )
                mu = sum(c) / T
                sd = torch.sqrt(sum((v - mu) ** 2 for v in c) / T)
                for t in range(T):
                    z = (c[t] - mu) / (sd + 1e-6)
                    q = float(marks[n, i, t]) * (1 - eps) + eps / 2
                    total = total + (torch.nn.functional.softplus(-z) * q + torch.nn.functional.softplus(z) * (1 - q))
    return total / (2 * N) / E


@pytest.mark.parametrize(
    "preference", [torch.full((N,), 0.5, dtype=torch.float64), PREFERENCE], ids=["all-ties", "mixed"]
)
def test_contribution_annotation_loss_gradient_equals_autograd_of_its_equation(preference):
    # A tie's contribution |r_t - r̄| depends on the pair's mean r̄ through every step of both segments:
    # detaching r̄ (or the segment's mean and std in the standardisation) changes this gradient.
    rewards = _randn(E, N, 2, T, seed=21).requires_grad_()
    marks = _marks(22)
    loss = contribution_annotation_loss(rewards, marks, preference, label_smoothing=0.1)
    (grad,) = torch.autograd.grad(loss, rewards)
    reference = rewards.detach().clone().requires_grad_()
    expected_loss = _contribution_loss_by_torch_loops(reference, marks, preference, 0.1)
    (expected,) = torch.autograd.grad(expected_loss, reference)
    assert loss.item() == pytest.approx(expected_loss.item(), rel=1e-9)
    torch.testing.assert_close(grad, expected, rtol=1e-7, atol=1e-10)
    # the pair's mean carries gradient: every step of a tie pair moves with every other
    detached = rewards.detach().clone().requires_grad_()
    centred = detached - detached.mean((-2, -1), keepdim=True).detach()
    c = torch.where(
        (preference == 0.5)[..., None, None],
        centred.abs(),
        centred * torch.stack([1 - 2 * preference, 2 * preference - 1], -1)[..., None],
    )
    wrong = mark_cross_entropy(standardize_steps(c), marks, 0.1)
    (wrong_grad,) = torch.autograd.grad(wrong, detached)
    assert not torch.allclose(wrong_grad, grad, rtol=1e-3, atol=1e-6)


def test_documented_defaults_are_beta_one_and_raw_saliency_logits():
    r0, r1 = _randn(E, N, seed=30), _randn(E, N, seed=31)
    torch.testing.assert_close(bradley_terry_probability(r0, r1), torch.sigmoid(r1 - r0), rtol=0, atol=0)
    torch.testing.assert_close(bradley_terry_logits(r0, r1), r1 - r0, rtol=0, atol=0)
    xi, marks = _randn(E, N, 2, T, seed=32), _marks(33)
    torch.testing.assert_close(
        saliency_annotation_loss(xi, marks, label_smoothing=0.1),
        saliency_annotation_loss(xi, marks, label_smoothing=0.1, standardize=False),
        rtol=0,
        atol=0,
    )
    assert not torch.allclose(
        saliency_annotation_loss(xi, marks, label_smoothing=0.1),
        saliency_annotation_loss(xi, marks, label_smoothing=0.1, standardize=True),
    )
