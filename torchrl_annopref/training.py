"""Training a reward ensemble on a PreferenceBuffer, the B-Pref way."""

from __future__ import annotations

import math

import torch

from torchrl_annopref.data.preference_buffer import PreferenceBuffer
from torchrl_annopref.objectives.annotated_preference import AnnotatedPreferenceLoss


def make_reward_optimizer(
    loss_module: AnnotatedPreferenceLoss,
    *,
    lr: float = 5e-4,
    betas: tuple[float, float] = (0.9, 0.9),
    weight_decay: float = 0.05,
) -> torch.optim.AdamW:
    """AdamW over the ensemble's parameters with the paper's settings."""
    return torch.optim.AdamW(loss_module.parameters(), lr=lr, betas=betas, weight_decay=weight_decay)


def train_reward_model(
    loss_module: AnnotatedPreferenceLoss,
    buffer: PreferenceBuffer,
    optimizer: torch.optim.Optimizer | None = None,
    *,
    batch_size: int = 32,
    max_epochs: int = 200,
    target_accuracy: float = 0.97,
    generator: torch.Generator | None = None,
) -> list[dict[str, float]]:
    """Trains for shuffled epochs until the epoch's training accuracy reaches ``target_accuracy``.

    B-Pref's rule: stop after the first epoch whose preference accuracy over
    the non-tied labels is ≥ 97 %, or after ``max_epochs``.

    Returns one dict per epoch: every scalar of the loss output averaged over
    the epoch's minibatches (weighted by their size; ``preference_accuracy``
    weighted by their non-tied labels), plus ``loss`` (the total) and ``epoch``.
    """
    if len(buffer) == 0:
        raise ValueError("the PreferenceBuffer is empty: label some queries first.")
    if optimizer is None:
        optimizer = make_reward_optimizer(loss_module)
    history = []
    for epoch in range(max_epochs):
        sums: dict[str, float] = {}
        weights: dict[str, float] = {}
        for batch in buffer.iterate(batch_size, generator=generator):
            losses = loss_module(batch)
            total = sum(value for key, value in losses.items() if key.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            decisive = float((batch["preference"] != 0.5).sum())
            scalars = {key: float(value.detach()) for key, value in losses.items()}
            scalars["loss"] = float(total.detach())
            for key, value in scalars.items():
                weight = decisive if key == "preference_accuracy" else float(batch.shape[0])
                if math.isnan(value) or weight == 0:
                    continue
                sums[key] = sums.get(key, 0.0) + value * weight
                weights[key] = weights.get(key, 0.0) + weight
        metrics = {key: sums[key] / weights[key] for key in sums}
        metrics["epoch"] = epoch
        history.append(metrics)
        if metrics.get("preference_accuracy", 0.0) >= target_accuracy:
            break
    return history
