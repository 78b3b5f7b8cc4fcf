"""Typed calls of the public API, checked by mypy (``mypy``; the files are listed in pyproject.toml).

Not run by pytest. ``correct_calls`` must type-check cleanly. Each call in ``wrong_calls`` passes an
argument of the wrong type and carries ``# type: ignore[arg-type]``: with ``warn_unused_ignores`` on,
mypy fails if one of those calls stops being an error, so a public signature that loses its types
(or accepts anything) is caught, not only a call that breaks one.

What mypy cannot catch here: one of the project's TensorDict modules passed where another is
expected (an ``AnnotatedPreferenceLoss`` for a ``RewardModelEnsemble``). Their base classes come from
tensordict and torchrl, which ship no types, so mypy treats those classes as compatible with anything
(docs/decisions.md). Plain classes (``TrajectoryBuffer``, ``PreferenceBuffer``), numbers, strings and
tensors are checked.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    RewardModelTransform,
    ScriptedTeacher,
    TrajectoryBuffer,
    make_reward_optimizer,
    sample_queries,
    train_reward_model,
)
from torchrl_annopref.evaluation import aggregate_with_ci, bootstrap_ci, iqm
from torchrl_annopref.saliency import smoothgrad_saliency


def correct_calls(episodes: TrajectoryBuffer, segments: tuple[torch.Tensor, torch.Tensor]) -> float:
    ensemble = RewardModelEnsemble(3, 2, num_cells=[8, 8], seed=0)
    transform = RewardModelTransform(ensemble, standardize=True)
    loss = AnnotatedPreferenceLoss(ensemble, explanation="contribution", structural_coef=0.0)
    buffer = PreferenceBuffer(capacity=700, path="run/labels")
    queries: TensorDictBase = sample_queries(episodes, ensemble, 16, "disagreement")
    teacher = ScriptedTeacher.from_preset("oracle", seed=0)
    buffer.extend(GroundTruthOracle(seed=0)(teacher(queries)))
    history: list[dict[str, float]] = train_reward_model(
        loss, buffer, make_reward_optimizer(loss, lr=3e-4), max_epochs=2
    )
    feedback = PreferenceFeedback(episodes, loss, buffer, teacher, reward_transform=transform, every=400, seed=0)
    metrics: dict[str, float] = feedback.run_round()
    xi: torch.Tensor = smoothgrad_saliency(ensemble, *segments, samples=4)
    low, point, high = bootstrap_ci(iqm, [[0.1, 0.2]], reps=100)
    return history[-1]["preference_accuracy"] + metrics["feedback/labels"] + float(xi.sum()) + low + point + high


def wrong_calls(episodes: TrajectoryBuffer, ensemble: RewardModelEnsemble, loss: AnnotatedPreferenceLoss) -> None:
    RewardModelEnsemble("3", 2)  # type: ignore[arg-type]
    RewardModelEnsemble(3, 2, num_cells=300.0)  # type: ignore[arg-type]
    AnnotatedPreferenceLoss(ensemble, annotation_coef="0.25")  # type: ignore[arg-type]
    PreferenceBuffer(capacity="700")  # type: ignore[arg-type]
    TrajectoryBuffer(max_episodes=100.5)  # type: ignore[arg-type]
    sample_queries(episodes, ensemble, "16")  # type: ignore[arg-type]
    train_reward_model(loss, episodes)  # type: ignore[arg-type]
    train_reward_model(loss, PreferenceBuffer(700), max_epochs="10")  # type: ignore[arg-type]
    ScriptedTeacher.from_preset(0)  # type: ignore[arg-type]
    smoothgrad_saliency(ensemble, torch.zeros(1, 3), torch.zeros(1, 2), samples=1.5)  # type: ignore[arg-type]
    aggregate_with_ci([[0.1]], reps="2000")  # type: ignore[arg-type]
    PreferenceFeedback(episodes, loss, PreferenceBuffer(700), ScriptedTeacher(), every="400")  # type: ignore[arg-type]
