"""Integrated Gradients of a network at every step of a batch of segments."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from torchrl_annopref.saliency.paths import attribute_along_path

__all__ = ["integrated_gradients"]


def integrated_gradients(
    model: Callable[[torch.Tensor], torch.Tensor],
    inputs: torch.Tensor,
    *,
    baseline: str | torch.Tensor = "zeros",
    n_steps: int = 32,
    method: str = "gausslegendre",
    internal_batch_size: int | None = 8,
    output_indices: Sequence[int] | None = None,
) -> torch.Tensor:
    """Integrated Gradients of ``model`` at every step of ``inputs``.

    Every step is explained separately: its attribution integrates the
    gradient of ``model`` at that step along the straight path from the
    step's baseline to the step's input.

    Args:
        model: maps a batch of step inputs ``[M, D]`` to ``[M]`` or ``[M, K]``,
            each row independently of the others (eval mode).
        inputs: ``[N, T, D]``, one row per step of each segment.

    Keyword Args:
        baseline: ``"zeros"``, ``"mean"`` (each segment's mean over its steps) or
            a tensor broadcastable to ``inputs``.
        n_steps, method: the path's points and quadrature rule, one of
            :data:`~torchrl_annopref.saliency.INTEGRATION_METHODS`
            (:func:`~torchrl_annopref.saliency.path_quadrature`; captum's names and, but for
            ``riemann_trapezoid``, its numbers).
        internal_batch_size: points of the path evaluated at once, each covering
            all N·T steps; bounds memory. Default 8; ``None`` evaluates all
            ``n_steps`` at once.
        output_indices: outputs to explain when the model has K > 1; default all.

    Returns:
        attributions ``[N, T, K', D]``, K' the number of explained outputs (1 for
        a model with one output). Completeness: summed over D they approximate
        ``model(x) - model(baseline)`` at each step.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_annopref.teachers import integrated_gradients
        >>> model = nn.Linear(3, 1)
        >>> x = torch.randn(2, 5, 3)  # 2 segments of 5 steps
        >>> attributions = integrated_gradients(model, x, n_steps=8)
        >>> attributions.shape
        torch.Size([2, 5, 1, 3])
        >>> gap = model(x) - model(torch.zeros_like(x))  # completeness, exact for a linear model
        >>> torch.allclose(attributions.sum(-1), gap, atol=1e-5)
        True
    """
    if inputs.ndim != 3:
        raise ValueError(f"inputs must have shape [N, T, D], got {tuple(inputs.shape)}.")
    if isinstance(baseline, str):
        if baseline == "zeros":
            base = torch.zeros_like(inputs)
        elif baseline == "mean":
            base = inputs.mean(1, keepdim=True).expand_as(inputs)
        else:
            raise ValueError(f"baseline must be 'zeros', 'mean' or a tensor, got {baseline!r}.")
    else:
        base = torch.as_tensor(baseline, dtype=inputs.dtype, device=inputs.device).expand_as(inputs)
    x, base = inputs.detach(), base.detach()
    D = x.shape[-1]

    def outputs(points: torch.Tensor) -> torch.Tensor:  # [S, N, T, D] -> [S, N, T, K]
        return model(points.reshape(-1, D)).reshape(*points.shape[:-1], -1)

    with torch.no_grad():
        num_outputs = outputs(x[None, :, :1]).shape[-1]
    targets = range(num_outputs) if output_indices is None else list(output_indices)

    def gradient(points: torch.Tensor) -> torch.Tensor:  # [S, N, T, D] -> [K', S, N, T, D]
        # Each step's output depends on that step's input only, so the gradient of the sum
        # over all points and steps is every step's own gradient: one backward per output.
        points = points.detach().requires_grad_(True)
        with torch.enable_grad():
            out = outputs(points)
            return torch.stack([torch.autograd.grad(out[..., j].sum(), points, retain_graph=True)[0] for j in targets])

    attributions = attribute_along_path(
        gradient, x, base, n_steps=n_steps, method=method, chunk_size=internal_batch_size
    )  # [K', N, T, D]
    return attributions.movedim(0, -2).detach()
