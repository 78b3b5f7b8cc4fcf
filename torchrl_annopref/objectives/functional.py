r"""The equations of the annotated preference loss, one plain tensor function each.

:class:`~torchrl_annopref.objectives.AnnotatedPreferenceLoss` is these functions
composed; the scripted teacher draws its labels from the same Bradley–Terry
model. They hold no state, take any leading batch shape and are differentiable
where a loss term needs it, so a new loss can reuse them term by term.

Notation: E ensemble members; N pairs of segments σ0, σ1 of T steps each;
r_t the reward of step t (one member's); R(σ) = Σ_t r_t the return of a
segment; y = P(σ1 ≻ σ0) ∈ [0, 1] the teacher's label (0.5: "equal");
e_t ∈ {0, 1} the teacher's marks (1: step t mattered); ξ_t ≥ 0 the per-step
saliency of the reward (:mod:`torchrl_annopref.saliency`). Where a function
takes both segments of a pair at once they are stacked on dim -2:
``[..., N, 2, T]``, index 0 for σ0 and 1 for σ1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "bradley_terry_logits",
    "bradley_terry_probability",
    "contribution_annotation_loss",
    "mark_cross_entropy",
    "preference_accuracy",
    "preference_loss",
    "saliency_annotation_loss",
    "saliency_marked_share",
    "standardize_steps",
    "step_contributions",
    "structural_loss",
]


def bradley_terry_logits(return_0: torch.Tensor, return_1: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    r"""The Bradley–Terry logit of σ1 over σ0: z = β (R(σ1) − R(σ0)).

    Under the Bradley–Terry model P(σ1 ≻ σ0) = exp(β R(σ1)) / (exp(β R(σ0)) + exp(β R(σ1)))
    = sigmoid(z): the odds of preferring a segment grow exponentially with its
    return. The learned reward uses β = 1; a scripted teacher's β is its rationality.

    Args:
        return_0: R(σ0), ``[*B]`` (e.g. ``[E, N]``: one return per member and pair).
        return_1: R(σ1), broadcastable with ``return_0``.
        beta: inverse temperature β. Default 1.

    Returns:
        z, the broadcast shape of the returns.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import bradley_terry_logits
        >>> bradley_terry_logits(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 2.0]))
        tensor([2., 0.])
    """
    return beta * (return_1 - return_0)


def bradley_terry_probability(return_0: torch.Tensor, return_1: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    r"""P(σ1 ≻ σ0) = sigmoid(β (R(σ1) − R(σ0))), the Bradley–Terry preference probability.

    Args and shapes as :func:`bradley_terry_logits`; returns probabilities in [0, 1].

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import bradley_terry_probability
        >>> bradley_terry_probability(torch.tensor([0.0, 2.0]), torch.tensor([0.0, 0.0]), beta=0.5)
        tensor([0.5000, 0.2689])
    """
    return torch.sigmoid(bradley_terry_logits(return_0, return_1, beta))


def preference_loss(logits: torch.Tensor, preference: torch.Tensor) -> torch.Tensor:
    r"""The preference (PEBBLE / B-Pref reward) loss: the cross-entropy between label and model.

    L_preference = −(1/EN) Σ_m Σ_n [ y_n log P_mn + (1 − y_n) log(1 − P_mn) ],
    with P_mn = sigmoid(z_mn) the Bradley–Terry probability of member m on pair n.
    The label may be soft: y = 0.5 is minimal at equal returns.

    Args:
        logits: z ``[*E, N]``, from :func:`bradley_terry_logits`.
        preference: y ``[N]`` (or any shape that broadcasts to ``logits``), floating point.

    Returns:
        the mean over every entry of ``logits``, a scalar.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import preference_loss
        >>> logits = torch.tensor([[0.0, 0.0], [0.0, 0.0]])  # 2 members, 2 pairs, no preference
        >>> preference_loss(logits, torch.tensor([1.0, 0.5]))  # log 2
        tensor(0.6931)
    """
    return F.binary_cross_entropy_with_logits(logits, preference.expand_as(logits))


def preference_accuracy(logits: torch.Tensor, preference: torch.Tensor) -> torch.Tensor:
    r"""How often a member orders a decisive pair like its label: mean of [z > 0] = [y > 0.5].

    Counted over members and the pairs with y ≠ 0.5 (a tie has no order to
    agree with); a member with z = 0 counts as preferring σ0. A diagnostic:
    not differentiable.

    Args:
        logits: z ``[*E, N]`` (members, or any leading dims).
        preference: y ``[N]``.

    Returns:
        a float32 scalar in [0, 1]; NaN when every label is 0.5.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import preference_accuracy
        >>> logits = torch.tensor([[2.0, -1.0, 0.3], [1.0, 1.0, 0.3]])
        >>> preference_accuracy(logits, torch.tensor([1.0, 1.0, 0.5]))  # 3 of 4 (the tie is left out)
        tensor(0.7500)
    """
    decisive = preference != 0.5
    if not decisive.any():
        return torch.tensor(float("nan"), device=logits.device)
    correct = (logits[..., decisive] > 0) == (preference[decisive] > 0.5)
    return correct.float().mean()


def mark_cross_entropy(logits: torch.Tensor, marks: torch.Tensor, label_smoothing: float) -> torch.Tensor:
    r"""Σ_t BCE(sigmoid(ℓ_t), ẽ_t) per segment, averaged over every other dim: the annotation term.

    ẽ_t = e_t (1 − ε) + ε/2 smooths the marks towards 1/2 by ε, and
    BCE(p, q) = −[q log p + (1 − q) log(1 − p)]. Both annotation losses are this
    cross-entropy on different logits ℓ (:func:`saliency_annotation_loss`,
    :func:`contribution_annotation_loss`).

    Args:
        logits: ℓ ``[*B, T]``, one logit per step that the step was marked.
        marks: e, bool or 0/1, broadcastable to ``logits`` (e.g. ``[N, 2, T]`` for
            logits ``[E, N, 2, T]``).
        label_smoothing: ε in [0, 1].

    Returns:
        a scalar: the sum over T, averaged over ``*B``.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import mark_cross_entropy
        >>> logits = torch.zeros(2, 3)  # two segments of 3 steps, no opinion: log 2 per step
        >>> mark_cross_entropy(logits, torch.tensor([[True, False, False], [False, False, True]]), 0.1)
        tensor(2.0794)
    """
    target = marks.to(logits.dtype) * (1 - label_smoothing) + label_smoothing / 2
    bce = F.binary_cross_entropy_with_logits(logits, target.expand_as(logits), reduction="none")
    return bce.sum(-1).mean()


def standardize_steps(x: torch.Tensor) -> torch.Tensor:
    r"""x standardised over a segment's steps: (x_t − mean_t x) / (std_t x + 1e-6).

    The standard deviation is the population one (divides by T); 1e-6 keeps a
    constant segment finite (it maps to zeros).

    Args:
        x: ``[*B, T]``.

    Returns:
        ``[*B, T]``.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import standardize_steps
        >>> standardize_steps(torch.tensor([[1.0, 3.0], [2.0, 2.0]]))
        tensor([[-1.0000,  1.0000],
                [ 0.0000,  0.0000]])
    """
    return (x - x.mean(-1, keepdim=True)) / (x.std(-1, keepdim=True, correction=0) + 1e-6)


def saliency_annotation_loss(
    saliency: torch.Tensor, marks: torch.Tensor, *, label_smoothing: float, standardize: bool = False
) -> torch.Tensor:
    r"""The paper's annotation loss: the marks against the reward's saliency.

    L_annotation = (1/2N) Σ_{pairs} Σ_{σ ∈ {σ0, σ1}} Σ_t BCE(sigmoid(ℓ_t), ẽ_t),
    averaged over members, with ℓ = ξ (``standardize=False``, the paper) or
    ℓ = :func:`standardize_steps` (ξ), and ẽ the smoothed marks of
    :func:`mark_cross_entropy`. Since ξ ≥ 0, raw logits give sigmoid(ℓ) ≥ 1/2 on
    every step: unmarked steps can only be pushed towards zero saliency, which
    is what standardising changes.

    Args:
        saliency: ξ ``[E, N, 2, T]`` of the annotated pairs (any ``[*B, T]``).
        marks: e ``[N, 2, T]``, broadcastable to ``saliency``.
        label_smoothing: ε in [0, 1].
        standardize: use the standardised saliency as the logit.

    Returns:
        a scalar.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import saliency_annotation_loss
        >>> xi = torch.tensor([[[[0.0, 4.0]]]])  # one member, one pair, one segment shown, T = 2
        >>> marks = torch.tensor([[[False, True]]])
        >>> saliency_annotation_loss(xi, marks, label_smoothing=0.0)  # log 2 + log(1 + e^-4)
        tensor(0.7113)
        >>> saliency_annotation_loss(xi, marks, label_smoothing=0.0, standardize=True)
        tensor(0.6265)
    """
    return mark_cross_entropy(standardize_steps(saliency) if standardize else saliency, marks, label_smoothing)


def step_contributions(rewards: torch.Tensor, preference: torch.Tensor) -> torch.Tensor:
    r"""Each step's reward as a share of the preference: centred on the pair, signed towards y.

    c_t = s_i (r_t − r̄) for step t of σi, r̄ the mean reward over the pair's 2T
    steps and s_0 = 1 − 2y, s_1 = 2y − 1 (positive on the preferred segment,
    scaled by how decisive y is); ``c_t = |r_t − r̄|`` for a tie (y = 0.5), where
    either segment's extremes may be what the teacher compared.

    Args:
        rewards: r ``[*E, N, 2, T]``.
        preference: y ``[N]``.

    Returns:
        c ``[*E, N, 2, T]``.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import step_contributions
        >>> rewards = torch.tensor([[[0.0, 3.0], [1.0, 4.0]]])  # one pair, T = 2; r̄ = 2
        >>> step_contributions(rewards, torch.tensor([1.0]))  # σ1 preferred
        tensor([[[ 2., -1.],
                 [-1.,  2.]]])
        >>> step_contributions(rewards, torch.tensor([0.5]))
        tensor([[[2., 1.],
                 [1., 2.]]])
    """
    centred = rewards - rewards.mean((-2, -1), keepdim=True)
    toward = torch.stack([1 - 2 * preference, 2 * preference - 1], -1)[..., None]  # [N, 2, 1]
    return torch.where((preference == 0.5)[..., None, None], centred.abs(), centred * toward)


def contribution_annotation_loss(
    rewards: torch.Tensor, marks: torch.Tensor, preference: torch.Tensor, *, label_smoothing: float
) -> torch.Tensor:
    r"""The contribution annotation loss: the marks against the reward itself.

    L_contribution = (1/2N) Σ_{pairs} Σ_{σ} Σ_t BCE(sigmoid(ℓ_t), ẽ_t), averaged over
    members, with ℓ = :func:`standardize_steps` (c) and c the
    :func:`step_contributions`: a marked step is asked to carry more of the
    preference than the segment's other steps, in the very sum of rewards
    that the Bradley–Terry model compares. Needs no input gradients.

    Args:
        rewards: r ``[E, N, 2, T]`` of the annotated pairs.
        marks: e ``[N, 2, T]``.
        preference: y ``[N]``.
        label_smoothing: ε in [0, 1].

    Returns:
        a scalar.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import contribution_annotation_loss
        >>> rewards = torch.tensor([[[[0.0, 3.0], [1.0, 4.0]]]])  # one member, one pair, T = 2
        >>> marks = torch.tensor([[[True, False], [False, True]]])  # each segment's larger contribution
        >>> contribution_annotation_loss(rewards, marks, torch.tensor([1.0]), label_smoothing=0.0)
        tensor(0.6265)
    """
    return mark_cross_entropy(standardize_steps(step_contributions(rewards, preference)), marks, label_smoothing)


def structural_loss(saliency: torch.Tensor) -> torch.Tensor:
    r"""The structural (sparsity) loss: L_structural = (1/2N) Σ_{pairs} Σ_{σ} ‖ξ(σ)‖₁.

    Averaged over members. ξ ≥ 0, so ‖ξ(σ)‖₁ = Σ_t ξ_t: an L1 prior that makes
    the explanation sparse, like a teacher's few marks.

    Args:
        saliency: ξ ``[E, N, 2, T]`` (any ``[*B, T]``), non-negative.

    Returns:
        the sum over T averaged over ``*B``, a scalar.

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import structural_loss
        >>> structural_loss(torch.tensor([[1.0, 0.0, 2.0], [0.0, 0.0, 1.0]]))
        tensor(2.)
    """
    return saliency.sum(-1).mean()


def saliency_marked_share(saliency: torch.Tensor, marks: torch.Tensor) -> torch.Tensor:
    r"""The share of saliency mass on marked steps: Σ ξ_t e_t / Σ ξ_t (a diagnostic).

    Summed over every dim; the denominator is clamped at 1e-12, so an all-zero
    saliency gives 0.

    Args:
        saliency: ξ ``[E, N, 2, T]`` (any ``[*B, T]``).
        marks: e, broadcastable to ``saliency``.

    Returns:
        a scalar in [0, 1].

    Examples:
        >>> import torch
        >>> from torchrl_annopref.objectives import saliency_marked_share
        >>> saliency_marked_share(torch.tensor([3.0, 1.0]), torch.tensor([True, False]))
        tensor(0.7500)
    """
    return (saliency * marks).sum() / saliency.sum().clamp_min(1e-12)
