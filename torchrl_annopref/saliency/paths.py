"""Integrated Gradients: the straight path from a baseline, and its quadrature.

The one implementation of IG in the package. The loss's saliency
(:func:`~torchrl_annopref.saliency.integrated_gradients_saliency`, differentiable
through the reward model's analytic input gradient) and the explanation oracle's
attributions (:func:`~torchrl_annopref.teachers.integrated_gradients`, autograd
of any network) differ only in how they take the gradient at the path's points;
both pass that gradient to :func:`attribute_along_path`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from torchrl_annopref._utils import check_int

#: The quadrature rules of :func:`path_quadrature`, named as captum names them.
INTEGRATION_METHODS = ("riemann_left", "riemann_right", "riemann_middle", "riemann_trapezoid", "gausslegendre")


def path_quadrature(
    n_steps: int,
    method: str = "gausslegendre",
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points α_s in [0, 1] and weights w_s with ``∫₀¹ f(α) dα ≈ Σ_s w_s f(α_s)``, each ``[n_steps]``.

    ``riemann_left`` / ``riemann_right`` / ``riemann_middle``: α_s = s/S, (s+1)/S,
    (s+½)/S with w_s = 1/S; ``riemann_trapezoid``: α_s = s/(S−1), the two end
    points weighted half (S ≥ 2); ``gausslegendre``: the S-point Gauss–Legendre
    rule mapped to [0, 1], exact for polynomials of degree 2S−1.

    Examples:
        >>> alphas, weights = path_quadrature(2, "riemann_middle", dtype=torch.float64)
        >>> alphas.tolist(), weights.tolist()
        ([0.25, 0.75], [0.5, 0.5])
        >>> alphas, weights = path_quadrature(3, dtype=torch.float64)  # exact for α⁵
        >>> round(float((weights * alphas**5).sum()), 12)
        0.166666666667
    """
    check_int("n_steps", n_steps)
    s = np.arange(n_steps, dtype=np.float64)
    if method == "gausslegendre":
        nodes, gauss_weights = np.polynomial.legendre.leggauss(n_steps)
        alphas, weights = (1 + nodes) / 2, gauss_weights / 2
    elif method == "riemann_trapezoid":
        if n_steps < 2:
            raise ValueError(f"riemann_trapezoid needs n_steps >= 2 (both end points), got {n_steps}.")
        alphas = s / (n_steps - 1)
        weights = np.full(n_steps, 1 / (n_steps - 1))
        weights[[0, -1]] /= 2
    elif method in ("riemann_left", "riemann_right", "riemann_middle"):
        offset = {"riemann_left": 0.0, "riemann_right": 1.0, "riemann_middle": 0.5}[method]
        alphas, weights = (s + offset) / n_steps, np.full(n_steps, 1 / n_steps)
    else:
        raise ValueError(f"method must be one of {INTEGRATION_METHODS}, got {method!r}.")
    return (
        torch.as_tensor(alphas, dtype=dtype, device=device),
        torch.as_tensor(weights, dtype=dtype, device=device),
    )


def attribute_along_path(
    gradient: Callable[[torch.Tensor], torch.Tensor],
    inputs: torch.Tensor,
    baseline: torch.Tensor,
    *,
    n_steps: int,
    method: str = "gausslegendre",
    chunk_size: int | None = None,
) -> torch.Tensor:
    """Integrated Gradients ``IG = (x − x0) · ∫₀¹ ∇f(x0 + α (x − x0)) dα`` by :func:`path_quadrature`.

    Args:
        gradient: maps the path's points ``[S', *X]`` (``X = inputs.shape``) to the
            gradients of the explained function there, ``[*L, S', *X]``, where ``L``
            are leading dimensions of its own (ensemble members, explained outputs).
        inputs: x, ``[*X]``.
        baseline: x0, broadcastable to ``[*X]``, on ``inputs``' device.

    Keyword Args:
        n_steps, method: the quadrature (:func:`path_quadrature`).
        chunk_size: path points passed to ``gradient`` at once (bounds memory);
            ``None`` passes all ``n_steps`` at once.

    Returns:
        the attributions ``[*L, *X]``, differentiable wherever ``gradient`` is. Summed
        over the features they approximate ``f(x) − f(x0)`` (completeness).

    Examples:
        >>> import torch
        >>> x = torch.tensor([1.0, 2.0])
        >>> gradient = lambda points: 2 * points  # f(x) = Σ x², one gradient per point
        >>> ig = attribute_along_path(gradient, x, torch.zeros(2), n_steps=1)
        >>> ig.tolist(), float(ig.sum())  # the one-point Gauss rule is exact for a linear gradient
        ([1.0, 4.0], 5.0)
    """
    if chunk_size is not None:
        check_int("chunk_size", chunk_size)
    alphas, weights = path_quadrature(n_steps, method, dtype=inputs.dtype, device=inputs.device)
    delta = inputs - baseline.expand_as(inputs)
    shape = (-1, *([1] * inputs.ndim))
    step = chunk_size or n_steps
    total = torch.zeros((), dtype=inputs.dtype, device=inputs.device)
    for start in range(0, n_steps, step):
        chunk = slice(start, start + step)
        grad = gradient(baseline + alphas[chunk].view(shape) * delta)  # [*L, S', *X]
        total = total + (grad * weights[chunk].view(shape)).sum(-inputs.ndim - 1)
    return delta * total
