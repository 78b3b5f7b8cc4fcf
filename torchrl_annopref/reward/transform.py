"""A TorchRL Transform that replaces the true reward by the learned one."""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Composite, ReplayBuffer, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_annopref.reward.ensemble import RewardModelEnsemble


class RewardModelTransform(Transform):
    """Writes the ensemble-mean learned reward for step t, computed from (s_t, a_t).

    Inside a :class:`~torchrl.envs.TransformedEnv`, at every step it moves
    the environment's ``("next", "reward")`` to ``("next", "env_reward")``
    and writes ``("next", "reward")`` = mean over members of r_m(s_t, a_t)
    and ``("next", "reward_std")`` = their standard deviation (both
    ``[*B, 1]``). ``env_reward`` and ``reward_std`` are declared in the
    observation spec (as :class:`~torchrl.envs.transforms.RewardSum` does),
    so ``reward`` stays the env's only reward key; reset writes zeros there.

    Called on a TensorDict of transitions (``transform(td)``, or appended to
    a replay buffer) it relabels them the same way. The true reward is moved
    only once: relabelling again after a reward update keeps the original
    ``env_reward``. :meth:`relabel_replay_buffer` relabels a whole buffer in place.

    The transform holds the ensemble itself (no copy), so a reward update is
    seen by the very next step. Append it last (outermost): in an env, TorchRL
    hands a transform's ``_step`` the action after the inverse transforms of
    the whole chain, so transforms that change action values should come
    before it only if the reward is meant to see the base env's action.

    Args:
        reward_model: the ensemble.

    Keyword Args:
        observation_key, action_key: inputs read at time t (root of the step tensordict).
        reward_key, env_reward_key, reward_std_key: entries written under ``"next"``.
    """

    def __init__(
        self,
        reward_model: RewardModelEnsemble,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
        reward_std_key: NestedKey = "reward_std",
    ):
        super().__init__(
            in_keys=[observation_key, action_key],
            out_keys=[reward_key, env_reward_key, reward_std_key],
        )
        self.reward_model = reward_model

    @property
    def _reward_key(self):
        return self.out_keys[0]

    @property
    def _env_reward_key(self):
        return self.out_keys[1]

    @property
    def _reward_std_key(self):
        return self.out_keys[2]

    @torch.no_grad()
    def learned_reward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ensemble mean and std of the reward, each ``[*B, 1]``."""
        rewards = self.reward_model.member_rewards(observation, action)  # [E, *B]
        return rewards.mean(0).unsqueeze(-1), rewards.std(0, correction=0).unsqueeze(-1)

    def _relabel(self, step: TensorDictBase, next_step: TensorDictBase, keep_true_reward: bool) -> None:
        if keep_true_reward:
            true_reward = next_step.get(self._reward_key, None)
            if true_reward is None:
                raise KeyError(
                    f"{type(self).__name__}: neither {('next', self._reward_key)} nor "
                    f"{('next', self._env_reward_key)} is present to keep the true reward."
                )
            next_step.set(self._env_reward_key, true_reward)
        mean, std = self.learned_reward(step.get(self.in_keys[0]), step.get(self.in_keys[1]))
        next_step.set(self._reward_key, mean.to(next_step.get(self._env_reward_key).dtype))
        next_step.set(self._reward_std_key, std)

    def _has_true_reward(self, next_step: TensorDictBase) -> bool:
        return self._env_reward_key in next_step.keys(include_nested=True)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._relabel(tensordict, next_tensordict, keep_true_reward=True)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        zero = self.parent.full_reward_spec[self._reward_key].zero()
        tensordict_reset.set(self._env_reward_key, zero)
        tensordict_reset.set(self._reward_std_key, zero.to(torch.float32))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabels transitions ``[*B]`` holding observation, action and ``("next", "reward")``."""
        next_step = tensordict.get("next")
        self._relabel(tensordict, next_step, keep_true_reward=not self._has_true_reward(next_step))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # everything happens in _step, which sees (s_t, a_t)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        reward_spec = self.parent.full_reward_spec[self._reward_key]
        observation_spec[self._env_reward_key] = reward_spec.clone()
        observation_spec[self._reward_std_key] = Unbounded(
            shape=reward_spec.shape, dtype=torch.float32, device=reward_spec.device
        )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        spec = reward_spec[self._reward_key]
        reward_spec[self._reward_key] = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return reward_spec

    @torch.no_grad()
    def relabel_replay_buffer(self, replay_buffer: ReplayBuffer, batch_size: int = 65536) -> int:
        """Relabels every stored transition of ``replay_buffer`` in place; returns how many.

        Works on TensorDict storages (e.g. :class:`~torchrl.data.LazyTensorStorage`,
        :class:`~torchrl.data.LazyMemmapStorage`) by chunks of ``batch_size``
        transitions, so memory stays bounded for a 1M-transition buffer.
        """
        storage = replay_buffer.storage
        count = len(storage)
        if count == 0:
            return 0
        # Decided once: after the first chunk the storage holds env_reward for every row.
        keep_true_reward = not self._has_true_reward(storage.get(torch.arange(1))["next"])
        for start in range(0, count, batch_size):
            index = torch.arange(start, min(start + batch_size, count))
            chunk = storage.get(index)
            self._relabel(chunk, chunk.get("next"), keep_true_reward)
            storage.set(index, chunk, set_cursor=False)
        return count
