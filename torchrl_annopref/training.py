"""Training a reward ensemble on a PreferenceBuffer, the B-Pref way."""

from __future__ import annotations

from typing import cast

import torch

from torchrl_annopref._utils import check_int, check_number
from torchrl_annopref.data.preference_buffer import PreferenceBuffer
from torchrl_annopref.device import module_device, to_device
from torchrl_annopref.objectives.annotated_preference import AnnotatedPreferenceLoss

__all__ = ["make_reward_optimizer", "train_reward_model"]


def make_reward_optimizer(
    loss_module: AnnotatedPreferenceLoss,
    *,
    lr: float = 5e-4,
    betas: tuple[float, float] = (0.9, 0.9),
    weight_decay: float = 0.05,
) -> torch.optim.AdamW:
    """AdamW over the ensemble's parameters with the paper's settings."""
    return torch.optim.AdamW(loss_module.parameters(), lr=lr, betas=betas, weight_decay=weight_decay)


#: ``train_reward_model``'s and ``PreferenceFeedback``'s default cap on epochs per round, the recipe's
#: ``reward.max_epochs`` (B-Pref's training-accuracy rule stops a round earlier where it is met).
MAX_EPOCHS = 50


def train_reward_model(
    loss_module: AnnotatedPreferenceLoss,
    buffer: PreferenceBuffer,
    optimizer: torch.optim.Optimizer | None = None,
    *,
    batch_size: int = 32,
    max_epochs: int = MAX_EPOCHS,
    target_accuracy: float | None = 0.97,
    max_updates: int | None = None,
    generator: torch.Generator | None = None,
    compile: bool = False,
) -> list[dict[str, float]]:
    """Trains for shuffled epochs until the epoch's training accuracy reaches ``target_accuracy``.

    B-Pref's rule: stop after the first epoch whose preference accuracy over
    the non-tied labels is ≥ 97 %, or after ``max_epochs``. ``target_accuracy=None``
    never stops early; ``max_updates`` stops after that many minibatch updates in all
    (within an epoch if need be), which gives every round the same amount of training.

    Returns one dict per epoch: every scalar of the loss output averaged over
    the epoch's minibatches (weighted by their size; ``preference_accuracy``
    weighted by their non-tied labels), plus ``loss`` (the total), ``epoch`` and
    ``updates`` (minibatch updates so far).

    Devices: each minibatch is moved to the device of ``loss_module.reward_model``'s
    parameters (not copied when it is there already, as with
    ``PreferenceBuffer(..., device=that_device)``), and the epoch's metrics stay there
    until the epoch ends: the only reads back to the host are one an epoch (for the
    history and the early stop), plus whatever the loss itself reads. ``generator``
    is a CPU generator: the minibatch order is the same on every device.

    ``compile=True`` runs the loss under :func:`torch.compile` (Inductor), its backward
    compiled with it by AOTAutograd; the optimiser's step stays eager. Every explanation
    compiles: the saliency maps' input gradients are written out
    (:meth:`~torchrl_annopref.RewardModelEnsemble.reward_and_input_gradient`), so no
    double backward is needed. Random draws stay eager (``fallback_random``), so a
    compiled run draws the SmoothGrad noise an eager one draws and gives its losses and
    parameters to float rounding. The loss branches on its batch (annotated queries or
    not), so it runs as a few compiled pieces, compiled anew for new minibatch shapes
    (past ``torch._dynamo.config.recompile_limit``, those pieces run eagerly).
    The first minibatches pay the compilation.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import (AnnotatedPreferenceLoss, PreferenceBuffer, RewardModelEnsemble,
        ...                               train_reward_model)
        >>> def segment():  # 40 segments of 5 steps, 3-d observations, 2-d actions, no marks
        ...     return {"observation": torch.randn(40, 5, 3), "action": torch.randn(40, 5, 2),
        ...             "explanation": torch.zeros(40, 5, dtype=torch.bool)}
        >>> buffer = PreferenceBuffer(64)
        >>> _ = buffer.extend(TensorDict({"segment_0": segment(), "segment_1": segment(),
        ...                               "preference": torch.randint(2, (40,)).float(),
        ...                               "annotated": torch.zeros(40, dtype=torch.bool)}, [40]))
        >>> loss = AnnotatedPreferenceLoss(RewardModelEnsemble(3, 2, num_cells=8, depth=1, seed=0))
        >>> history = train_reward_model(loss, buffer, batch_size=16, target_accuracy=None, max_updates=5)
        >>> [(h["epoch"], h["updates"]) for h in history]  # 3 minibatches an epoch, stopped after 5
        [(0, 3), (1, 5)]
    """
    if len(buffer) == 0:
        raise ValueError("the PreferenceBuffer is empty: label some queries first.")
    check_int("max_epochs", max_epochs)
    if max_updates is not None:
        check_int("max_updates", max_updates)
    if target_accuracy is not None:
        check_number("target_accuracy", target_accuracy, 0, 1, low_open=True)
    if not isinstance(compile, bool):
        raise TypeError(f"compile must be a bool, got {compile!r}.")
    if optimizer is None:
        optimizer = make_reward_optimizer(loss_module)
    # fallback_random: the noise is drawn eagerly, as without compile (same draws, same losses).
    forward = torch.compile(loss_module, options={"fallback_random": True}) if compile else loss_module
    device = module_device(loss_module.reward_model)
    history, updates = [], 0
    for epoch in range(max_epochs):
        # Weighted sums kept on the model's device in float64 (what Python floats were), read once an epoch.
        sums: dict[str, torch.Tensor] = {}
        weights: dict[str, torch.Tensor] = {}
        for batch in buffer.iterate(batch_size, generator=generator):
            if updates == max_updates:
                break
            updates += 1
            batch = to_device(batch, device)
            losses = forward(batch)
            total = cast(torch.Tensor, sum(value for key, value in losses.items() if key.startswith("loss_")))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            decisive = (batch.get(loss_module.tensor_keys.preference) != 0.5).sum()
            scalars = dict(losses.items())
            scalars["loss"] = total
            for key, value in scalars.items():
                value = value.detach().to(device, torch.float64)
                weight = decisive if key == "preference_accuracy" else batch.shape[0]
                kept = ~value.isnan() & (weight != 0)  # a NaN (no decisive label) or a zero weight adds nothing
                sums[key] = sums.get(key, 0.0) + torch.where(kept, value * weight, 0.0)
                weights[key] = weights.get(key, 0.0) + kept.double() * weight
        metrics = _epoch_means(sums, weights)
        metrics["epoch"], metrics["updates"] = epoch, updates
        history.append(metrics)
        if updates == max_updates:
            break
        if target_accuracy is not None and metrics.get("preference_accuracy", 0.0) >= target_accuracy:
            break
    return history


def _epoch_means(sums: dict[str, torch.Tensor], weights: dict[str, torch.Tensor]) -> dict[str, float]:
    """Each key's weighted mean over the epoch, for the keys with some weight; one read from the device."""
    if not sums:
        return {}
    values = torch.stack([torch.stack([sums[key], weights[key]]) for key in sums]).tolist()
    return {key: total / weight for key, (total, weight) in zip(sums, values) if weight != 0}
