"""Recording what the labelling app needs to render: the physics state of every step."""

from __future__ import annotations

import torch
from torchrl.data import Unbounded
from torchrl.envs.transforms import Transform

from torchrl_annopref._compat import wrapped_env

__all__ = ["DMCPhysicsState"]


class DMCPhysicsState(Transform):
    """Writes dm_control's ``physics.get_state()`` as ``"physics"`` ``[P]`` float64 at every step.

    Append it to a TorchRL :class:`~torchrl.envs.DMControlEnv` (any transforms may sit
    between); ``td["physics"]`` then matches ``td["observation"]`` step for step (the
    state *before* the action), so segments cut from collected data carry
    ``("segment_i", "physics")`` ``[N, T, P]`` for :class:`~torchrl_annopref.human.DMCRenderer`.
    For walker P = 18 (qpos 9 + qvel 9): about 150 bytes a step.
    """

    def __init__(self, out_key: str = "physics"):
        super().__init__(in_keys=[], out_keys=[out_key])
        self.out_key = out_key

    def _physics(self):
        env = self.parent.base_env if self.parent is not None else None
        dm_env = wrapped_env(env)
        physics = getattr(dm_env, "physics", None)
        if physics is None:
            raise RuntimeError("DMCPhysicsState needs a TorchRL DMControlEnv as its base env.")
        return physics

    def _state(self, like) -> torch.Tensor:
        state = torch.as_tensor(self._physics().get_state().copy(), dtype=torch.float64)
        return state.expand(*like.batch_size, state.shape[-1]).clone() if like.batch_size else state

    def _call(self, next_tensordict):
        next_tensordict.set(self.out_key, self._state(next_tensordict))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        tensordict_reset.set(self.out_key, self._state(tensordict_reset))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        size = self._physics().get_state().shape[0]
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, size), dtype=torch.float64, device=observation_spec.device
        )
        return observation_spec
