"""PEBBLE's critic reset after unsupervised pre-training, as a feedback-round callback."""

from __future__ import annotations

import torch
from torchrl.objectives import LossModule

__all__ = ["ResetCritic"]


class ResetCritic:
    """Puts a TorchRL loss's Q networks and their targets back to their initial weights.

    PEBBLE drops the critic learnt on the state-entropy reward once the first
    learned reward is in: registered as ``feedback.register_callback("round_end",
    ResetCritic(loss, optimizer))`` on a :class:`~torchrl_annopref.PreferenceFeedback`,
    it resets at the end of the first round that trained the reward model
    (``feedback.reward_updates == 1``; a human teacher's first round may bring no label) and never again.
    :meth:`reset` does it at once.

    The initial weights are copied when it is built, so build it with the loss, before
    any update; they are in :meth:`state_dict`. With ``optimizer`` the critic's
    optimiser state (Adam's moments) is cleared too, as a fresh optimiser's.

    Args:
        loss_module: a loss holding ``params_key`` and ``target_params_key``, e.g.
            :class:`~torchrl.objectives.SACLoss` or :class:`~torchrl.objectives.TD3Loss`.
        optimizer (torch.optim.Optimizer, optional): the optimiser over the critic's parameters.

    Keyword Args:
        params_key (str): default ``"qvalue_network_params"``.
        target_params_key (str): default ``"target_qvalue_network_params"``; ``None`` for a loss
            without target networks.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SACLoss
        >>> from torchrl_annopref import ResetCritic
        >>> net = nn.Sequential(MLP(in_features=3, out_features=2, num_cells=[8]), NormalParamExtractor())
        >>> actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), ["loc", "scale"],
        ...                            spec=Bounded(-1.0, 1.0, (1,)), distribution_class=TanhNormal)
        >>> loss = SACLoss(actor, ValueOperator(MLP(in_features=4, out_features=1, num_cells=[8]),
        ...                                     ["observation", "action"]))
        >>> reset_critic = ResetCritic(loss)
        >>> _ = loss.qvalue_network_params.data.add_(1.0)  # training moves the critic
        >>> reset_critic.reset()
        >>> (loss.qvalue_network_params.data == reset_critic.initial).all()
        True
    """

    def __init__(
        self,
        loss_module: LossModule,
        optimizer: torch.optim.Optimizer | None = None,
        *,
        params_key: str = "qvalue_network_params",
        target_params_key: str | None = "target_qvalue_network_params",
    ):
        for key in (params_key, target_params_key):
            if key is not None and not hasattr(loss_module, key):
                raise AttributeError(
                    f"{type(loss_module).__name__} has no {key!r}: name its critic parameters "
                    "with params_key / target_params_key."
                )
        self.params = getattr(loss_module, params_key)
        self.target_params = None if target_params_key is None else getattr(loss_module, target_params_key)
        self.optimizer = optimizer
        self.initial = self.params.data.clone()

    def reset(self) -> None:
        """The critic (and its targets) back to the initial weights; its optimiser state cleared."""
        with torch.no_grad():
            self.params.data.copy_(self.initial)
            if self.target_params is not None:
                self.target_params.data.copy_(self.initial)
        if self.optimizer is not None:
            for param in self.params.values(True, True):
                self.optimizer.state.pop(param, None)

    def __call__(self, feedback, metrics: dict) -> None:
        if feedback.reward_updates == 1 and "reward/loss" in metrics:  # this round trained the first learned reward
            self.reset()
            metrics["feedback/critic_reset"] = 1.0

    def state_dict(self) -> dict:
        return {"initial": self.initial.clone()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.initial.copy_(state_dict["initial"])
