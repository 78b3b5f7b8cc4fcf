"""PEBBLE's state-entropy reward for unsupervised pre-training, as a TensorDict module."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer

from torchrl_annopref._utils import check_int

__all__ = ["StateEntropyReward"]


class StateEntropyReward(TensorDictModuleBase):
    """PEBBLE's intrinsic reward: the distance from s_t to its k-th nearest stored state.

    For a batch of states ``s`` ``[B, D]`` and the reference states ``S``
    ``[M, D]`` (the replay buffer's, ``s`` among them), the reward of ``s_b``
    is ``d_k(s_b) / std``: ``d_k`` the Euclidean distance to its k-th nearest
    neighbour in ``S`` other than itself (the (k+1)-th smallest distance, the
    state being in ``S`` at distance 0) and ``std`` the running standard
    deviation of every ``d_k`` computed so far (PEBBLE's ``s_ent_stats``), so
    the reward's scale stays steady while the buffer grows. The running
    statistics are buffers: they are in :meth:`state_dict` and on the module's
    device, and updating them reads nothing back to the host.

    Devices: distances are computed on the device of the states handed in (a SAC
    batch on the GPU: on the GPU), the reference states are moved there
    ``chunk`` at a time (a replay buffer on the CPU stays there), and the reward is
    written on that device. The running statistics stay on the module's device
    (``.to()``); a module elsewhere than the states copies the batch's distances to
    it and the std back, each call: keep both on one device.

    Args:
        reference: where the reference states come from: a TorchRL
            :class:`~torchrl.data.ReplayBuffer` (its stored ``observation_key``
            entries, any storage shape, flattened to ``[M, D]``) or a callable
            returning ``[M, D]``.

    Keyword Args:
        k (int): the neighbour. Default 5 (PEBBLE).
        chunk (int): reference states per distance block, to bound memory. Default 10,000.
        observation_key (NestedKey): read, ``[B, D]``. Default ``"observation"``.
        reward_key (NestedKey): written, ``[B, 1]``. Default ``("next", "reward")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_annopref import StateEntropyReward
        >>> replay = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        >>> _ = replay.extend(TensorDict({"observation": torch.randn(50, 3)}, [50]))
        >>> intrinsic = StateEntropyReward(replay, k=5)
        >>> batch = intrinsic(replay.sample())
        >>> batch["next", "reward"].shape
        torch.Size([8, 1])
    """

    def __init__(
        self,
        reference: ReplayBuffer | Callable[[], torch.Tensor],
        *,
        k: int = 5,
        chunk: int = 10_000,
        observation_key: NestedKey = "observation",
        reward_key: NestedKey = ("next", "reward"),
    ):
        super().__init__()
        check_int("k", k)
        check_int("chunk", chunk)
        self.reference = reference
        self.k, self.chunk = k, chunk
        self.in_keys, self.out_keys = [observation_key], [reward_key]
        # Float64: the sums of squared deviations over millions of distances lose float32's precision.
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("m2", torch.zeros((), dtype=torch.float64))

    def reference_states(self) -> torch.Tensor:
        """The reference states ``[M, D]``."""
        if isinstance(self.reference, ReplayBuffer):
            if not len(self.reference):
                raise RuntimeError("StateEntropyReward: the replay buffer is empty, there are no reference states.")
            states = self.reference[:].get(self.in_keys[0])
            return states.reshape(-1, states.shape[-1])
        return self.reference()

    @torch.no_grad()
    def knn_distance(self, states: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """``d_k`` ``[B]`` of ``states`` ``[B, D]`` against ``reference`` ``[M, D]`` (M > k)."""
        if reference.shape[0] <= self.k:
            raise ValueError(
                f"StateEntropyReward needs more than k={self.k} reference states, got {reference.shape[0]}."
            )
        k = self.k + 1  # the state itself is among the references, at distance 0
        # Moved a chunk at a time: a CPU replay buffer's states never sit on the GPU all at once.
        nearest = torch.cat(
            [
                torch.cdist(states, part.to(states.device, states.dtype))
                .topk(min(k, part.shape[0]), dim=1, largest=False)
                .values
                for part in reference.split(self.chunk)
            ],
            dim=1,
        )
        return nearest.topk(k, dim=1, largest=False).values[:, -1]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the intrinsic reward ``[*B, 1]`` of ``tensordict``'s states ``[*B, D]``."""
        states = tensordict.get(self.in_keys[0])
        distance = self.knn_distance(states.reshape(-1, states.shape[-1]), self.reference_states())
        self._update(distance)
        # Population std of all distances so far; 1 until two have been seen, as PEBBLE.
        std = torch.where(self.count > 1, (self.m2 / self.count.clamp_min(1)).sqrt(), torch.ones_like(self.m2))
        reward = distance / std.clamp_min(1e-8).to(distance.device, distance.dtype)
        return tensordict.set(self.out_keys[0], reward.reshape(*states.shape[:-1], 1))

    def _update(self, x: torch.Tensor) -> None:
        # Chan et al.'s parallel update of the running mean and sum of squared deviations.
        x = x.to(self.mean.device, torch.float64)
        n = torch.tensor(float(x.numel()), dtype=torch.float64, device=x.device)
        mean = x.mean()
        m2 = ((x - mean) ** 2).sum()
        total = self.count + n
        delta = mean - self.mean
        self.mean += delta * n / total
        self.m2 += m2 + delta**2 * self.count * n / total
        self.count.copy_(total)
