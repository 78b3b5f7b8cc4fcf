"""A feedback round's last step: the replay buffer's rewards rewritten by the new reward model."""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data import ReplayBuffer

from torchrl_annopref.reward import RewardModelTransform

__all__ = ["ReplayRelabeller"]


class ReplayRelabeller:
    """Relabels a replay buffer in place after each reward update.

    ``relabeller()`` calls ``reward_transform.relabel_replay_buffer(replay_buffer)``: every
    stored transition's ``("next", "reward")`` [N, 1] becomes the learned reward of the
    current model (the true one kept as ``("next", "env_reward")``), and a standardising
    transform refits its statistics over them. Without a replay buffer it does nothing.

    :meth:`state_dict`: ``{"standardization": {name: tensor}}``, the transform's own buffers
    (its standardisation statistics, e.g. ``reward_loc`` and ``reward_scale``), not its
    ensemble's: the reward model's weights are the :class:`RewardTrainer`'s. They are loaded in
    place, so clones of the transform that share them (an env's) see them too.

    Args:
        reward_transform: the transform that computes the learned reward.
        replay_buffer: relabelled (any TorchRL storage
            :meth:`~torchrl_annopref.RewardModelTransform.relabel_replay_buffer` accepts), or ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_annopref import RewardModelEnsemble, RewardModelTransform
        >>> from torchrl_annopref.hooks import ReplayRelabeller
        >>> ensemble = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0)
        >>> replay = ReplayBuffer(storage=LazyTensorStorage(100))
        >>> _ = replay.extend(TensorDict({"observation": torch.randn(10, 3), "action": torch.rand(10, 1),
        ...     "next": {"reward": torch.zeros(10, 1)}}, [10]))
        >>> relabeller = ReplayRelabeller(RewardModelTransform(ensemble), replay)
        >>> relabeller()
        >>> stored = replay[:]
        >>> torch.allclose(stored["next", "reward"].squeeze(-1), ensemble.mean_reward(stored["observation"],
        ...     stored["action"]))
        True
    """

    def __init__(self, reward_transform: RewardModelTransform, replay_buffer: ReplayBuffer | None = None):
        self.reward_transform = reward_transform
        self.replay_buffer = replay_buffer

    def __call__(self) -> None:
        """Relabels the replay buffer, if there is one."""
        if self.replay_buffer is not None:
            self.reward_transform.relabel_replay_buffer(self.replay_buffer)

    def state_dict(self) -> dict[str, Any]:
        own = self.reward_transform.named_buffers(recurse=False)  # the transform's, not its ensemble's
        return {"standardization": {name: buffer.clone() for name, buffer in own}}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        with torch.no_grad():
            for name, value in state_dict["standardization"].items():
                getattr(self.reward_transform, name).copy_(value)  # in place: the transform's clones share them
