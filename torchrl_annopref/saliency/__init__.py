"""Per-step saliency of a reward ensemble on trajectory segments.

Every method here turns gradients of the reward with respect to x_t =
concat(s_t, a_t) into one number per step, ``Σ_features |·|`` (the paper's
step-level explanation ξ). Inputs are segments ``[*B, T, obs_dim]`` and
``[*B, T, act_dim]``; outputs are ``[E, *B, T]``, one row per ensemble member.

The gradients come from :meth:`RewardModelEnsemble.reward_and_input_gradient`,
which is differentiable with respect to the parameters, so these maps can be
used inside a loss and trained through with a plain ``backward()``.

Devices: the maps are computed and returned on the ensemble's device; inputs on
another device are moved there (:meth:`RewardModelEnsemble.concat_inputs`).
"""

from __future__ import annotations

import torch

from torchrl_annopref._utils import check_int, check_number
from torchrl_annopref.reward.ensemble import RewardModelEnsemble
from torchrl_annopref.saliency.paths import INTEGRATION_METHODS, attribute_along_path, path_quadrature

#: The names :func:`segment_saliency` dispatches on.
SALIENCY_METHODS = ("smoothgrad", "gradient", "integrated_gradients")


def _step_magnitude(grad: torch.Tensor) -> torch.Tensor:
    return grad.abs().sum(-1)


def gradient_saliency(model: RewardModelEnsemble, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Plain input-gradient saliency ``ξ_t = Σ_f |∂r/∂x_{t,f}|``, ``[E, *B, T]``."""
    x = model.concat_inputs(observation, action)
    _, grad = model.reward_and_input_gradient(x)
    return _step_magnitude(grad)


def smoothgrad_saliency(
    model: RewardModelEnsemble,
    observation: torch.Tensor,
    action: torch.Tensor,
    *,
    samples: int = 16,
    noise: float = 0.01,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """SmoothGrad saliency ``ξ_t = Σ_f |(1/K) Σ_k ∂r/∂x_{t,f}(x + ε_k)|``, ``[E, *B, T]``.

    ε_k ~ N(0, (noise · std(x))²) with the std taken per feature over the
    segment's T steps (the paper: noise "derived from the input trajectory").
    The same K noise draws are used by every member.

    Args:
        samples: K, the number of noisy copies (≥ 1).
        noise: noise scale relative to each feature's std over the segment.
        generator: optional RNG for the noise. The noise is drawn on the generator's
            device and moved to the ensemble's, so a seeded CPU generator gives the same
            noise whatever device the ensemble is on. Without one it is drawn from the
            global RNG of the ensemble's device (CPU and CUDA draws differ).

    Examples:
        >>> import torch
        >>> from torchrl_annopref import RewardModelEnsemble
        >>> model = RewardModelEnsemble(3, 2, num_cells=8, depth=1, seed=0)
        >>> obs, act = torch.randn(4, 10, 3), torch.randn(4, 10, 2)
        >>> xi = smoothgrad_saliency(model, obs, act, generator=torch.Generator().manual_seed(0))
        >>> xi.shape, xi.device  # [E, *B, T], where the ensemble is
        (torch.Size([3, 4, 10]), device(type='cpu'))
    """
    check_int("samples", samples)
    check_number("noise", noise, 0)
    x = model.concat_inputs(observation, action)
    scale = noise * x.detach().std(dim=-2, keepdim=True, correction=0)
    # A generator only draws on its own device: draw there, then move the noise to x.
    device = x.device if generator is None else generator.device
    eps = torch.randn((samples, *x.shape), generator=generator, dtype=x.dtype, device=device).to(x.device)
    _, grad = model.reward_and_input_gradient(x + eps * scale)  # [E, K, *B, T, D]
    return _step_magnitude(grad.mean(1))


def integrated_gradients_saliency(
    model: RewardModelEnsemble,
    observation: torch.Tensor,
    action: torch.Tensor,
    *,
    steps: int = 32,
    baseline: torch.Tensor | None = None,
    method: str = "riemann_middle",
) -> torch.Tensor:
    """Integrated-Gradients saliency ``ξ_t = Σ_f |IG_{t,f}|``, ``[E, *B, T]``.

    IG_{t,f} = (x − x0)_{t,f} · Σ_s w_s ∂r/∂x_{t,f}(x0 + α_s (x − x0))
    (:func:`attribute_along_path`), by default with the midpoint rule
    α_s = (s + 1/2)/S, w_s = 1/S.

    Args:
        steps: S, the number of points on the path.
        baseline: x0, broadcastable to ``[*B, T, D]``, on any device (moved to the
            ensemble's); zeros by default.
        method: the quadrature rule, one of :data:`INTEGRATION_METHODS`.
    """
    check_int("steps", steps)
    x = model.concat_inputs(observation, action)
    x0 = torch.zeros_like(x) if baseline is None else baseline.to(x.device).expand_as(x)
    ig = attribute_along_path(
        lambda points: model.reward_and_input_gradient(points)[1], x, x0, n_steps=steps, method=method
    )  # [E, *B, T, D]
    return _step_magnitude(ig)


def segment_saliency(
    model: RewardModelEnsemble,
    observation: torch.Tensor,
    action: torch.Tensor,
    method: str = "smoothgrad",
    **kwargs,
) -> torch.Tensor:
    """Dispatches to one of :data:`SALIENCY_METHODS` by name; ``[E, *B, T]``."""
    functions = {
        "smoothgrad": smoothgrad_saliency,
        "gradient": gradient_saliency,
        "integrated_gradients": integrated_gradients_saliency,
    }
    if method not in functions:
        raise ValueError(f"saliency method {method!r} is not one of {SALIENCY_METHODS}.")
    return functions[method](model, observation, action, **kwargs)


__all__ = [
    "INTEGRATION_METHODS",
    "SALIENCY_METHODS",
    "attribute_along_path",
    "gradient_saliency",
    "integrated_gradients_saliency",
    "path_quadrature",
    "segment_saliency",
    "smoothgrad_saliency",
]
