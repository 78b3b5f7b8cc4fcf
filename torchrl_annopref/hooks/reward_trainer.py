"""A feedback round's reward training: the optimiser, the minibatch order and the rule of how long."""

from __future__ import annotations

import math
from typing import Any

import torch

from torchrl_annopref._utils import check_int, check_number, make_generator
from torchrl_annopref.data import PreferenceBuffer
from torchrl_annopref.objectives import AnnotatedPreferenceLoss
from torchrl_annopref.training import MAX_EPOCHS, make_reward_optimizer, train_reward_model

__all__ = ["RewardTrainer"]


class RewardTrainer:
    """Trains the reward model on the whole preference buffer once a round, by one rule.

    Each call, ``trainer(preference_buffer)``, runs :func:`~torchrl_annopref.train_reward_model`
    over the buffer with this trainer's optimiser (kept from round to round: the model is not
    reset) and minibatch order, and returns its history (one dict of epoch means per epoch:
    every scalar of the loss's output, ``loss``, ``epoch``, ``updates``). The rule: up to
    ``max_epochs`` shuffled epochs of minibatches of ``batch_size`` labels, stopped after
    the first epoch whose training accuracy reaches ``target_accuracy`` (B-Pref's rule;
    ``None``: never early) or after ``max_updates`` minibatch updates in all. With
    ``updates_per_round`` instead of ``max_epochs``, a round runs about that many updates:
    ``ceil(updates_per_round / minibatches per epoch)`` epochs, whatever the buffer holds.

    :meth:`state_dict`: ``"rounds_trained"`` (rounds this trainer ran), ``"generator"`` (the
    minibatch order's), ``"reward_model"`` and ``"optimizer"`` (their ``state_dict()``) and
    ``"loss_generator"`` (the state of ``loss.generator``, the SmoothGrad noise's, which the loss
    keeps outside its own state_dict; ``None`` without one).

    Args:
        loss: the reward loss; its ``reward_model`` is trained.
        optimizer: of the reward model. Default: :func:`~torchrl_annopref.make_reward_optimizer`.

    Keyword Args:
        batch_size (int): labels per minibatch. Default 32.
        max_epochs (int, optional): epochs per round at most. Default 50 (``training.MAX_EPOCHS``).
        target_accuracy (float, optional): in (0, 1], or ``None``. Default 0.97.
        max_updates (int, optional): minibatch updates per round at most. Default: no cap.
        updates_per_round (int, optional): see above; not with ``max_epochs``.
        generator (torch.Generator, optional) / seed (int, optional): the minibatch order.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import AnnotatedPreferenceLoss, PreferenceBuffer, RewardModelEnsemble
        >>> from torchrl_annopref.hooks import RewardTrainer
        >>> def segment():  # 40 segments of 5 steps, 3-d observations, 2-d actions, no marks
        ...     return {"observation": torch.randn(40, 5, 3), "action": torch.randn(40, 5, 2),
        ...             "explanation": torch.zeros(40, 5, dtype=torch.bool)}
        >>> buffer = PreferenceBuffer(64)
        >>> _ = buffer.extend(TensorDict({"segment_0": segment(), "segment_1": segment(),
        ...     "preference": torch.randint(2, (40,)).float(), "annotated": torch.zeros(40, dtype=torch.bool)}, [40]))
        >>> loss = AnnotatedPreferenceLoss(RewardModelEnsemble(3, 2, num_cells=8, depth=1, seed=0))
        >>> trainer = RewardTrainer(loss, batch_size=16, target_accuracy=None, updates_per_round=7, seed=0)
        >>> history = trainer(buffer)  # 3 minibatches an epoch: ceil(7 / 3) = 3 epochs
        >>> [(h["epoch"], h["updates"]) for h in history], trainer.rounds_trained
        ([(0, 3), (1, 6), (2, 9)], 1)
    """

    def __init__(
        self,
        loss: AnnotatedPreferenceLoss,
        optimizer: torch.optim.Optimizer | None = None,
        *,
        batch_size: int = 32,
        max_epochs: int | None = None,
        target_accuracy: float | None = 0.97,
        max_updates: int | None = None,
        updates_per_round: int | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ):
        if max_epochs is not None and updates_per_round is not None:
            raise ValueError(
                "give max_epochs or updates_per_round, not both: updates_per_round sets the epochs of each round."
            )
        check_int("batch_size", batch_size)
        optional = {"max_epochs": max_epochs, "max_updates": max_updates, "updates_per_round": updates_per_round}
        for name, value in optional.items():
            if value is not None:
                check_int(name, value)
        if target_accuracy is not None:
            check_number("target_accuracy", target_accuracy, 0, 1, low_open=True)
        self.loss = loss
        self.optimizer = make_reward_optimizer(loss) if optimizer is None else optimizer
        self.batch_size, self.target_accuracy, self.max_updates = batch_size, target_accuracy, max_updates
        self.max_epochs = MAX_EPOCHS if max_epochs is None and updates_per_round is None else max_epochs
        self.updates_per_round = updates_per_round
        self.generator = make_generator(generator, seed)
        self.rounds_trained = 0

    def epochs(self, num_labels: int) -> int:
        """The epochs a round over ``num_labels`` labels runs at most."""
        if self.updates_per_round is None:
            assert self.max_epochs is not None
            return self.max_epochs
        return math.ceil(self.updates_per_round / math.ceil(num_labels / self.batch_size))

    def __call__(self, preference_buffer: PreferenceBuffer) -> list[dict[str, float]]:
        """One round's training on every label of ``preference_buffer`` (not empty); returns its history."""
        history = train_reward_model(
            self.loss,
            preference_buffer,
            self.optimizer,
            batch_size=self.batch_size,
            max_epochs=self.epochs(len(preference_buffer)),
            target_accuracy=self.target_accuracy,
            max_updates=self.max_updates,
            generator=self.generator,
        )
        self.rounds_trained += 1
        return history

    def state_dict(self) -> dict[str, Any]:
        loss_generator = self._loss_generator()
        return {
            "rounds_trained": self.rounds_trained,
            "generator": self.generator.get_state(),
            "reward_model": self.loss.reward_model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "loss_generator": None if loss_generator is None else loss_generator.get_state(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        loss_generator, saved = self._loss_generator(), state_dict["loss_generator"]
        if (loss_generator is None) != (saved is None):
            has = "has none" if loss_generator is None else "has one"
            raise ValueError(
                f"the saved loss {'had no' if saved is None else 'had a'} random generator; this loss {has}: build "
                "the loss as the saved run did (AnnotatedPreferenceLoss(generator=...))."
            )
        self.rounds_trained = state_dict["rounds_trained"]
        self.generator.set_state(state_dict["generator"])
        self.loss.reward_model.load_state_dict(state_dict["reward_model"])
        self.optimizer.load_state_dict(state_dict["optimizer"])
        if loss_generator is not None:
            loss_generator.set_state(saved)

    def _loss_generator(self) -> torch.Generator | None:
        generator = getattr(self.loss, "generator", None)
        return generator if isinstance(generator, torch.Generator) else None

    def __repr__(self) -> str:
        rule = (
            f"max_epochs={self.max_epochs}" if self.updates_per_round is None else f"updates={self.updates_per_round}"
        )
        return (
            f"{type(self).__name__}({rule}, batch_size={self.batch_size}, target_accuracy={self.target_accuracy}, "
            f"max_updates={self.max_updates}, rounds_trained={self.rounds_trained})"
        )
