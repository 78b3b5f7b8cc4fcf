"""A TorchRL Transform that replaces the true reward by the learned one."""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Iterator
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, is_tensor_collection, lazy_stack
from torchrl.data import Composite, ListStorage, ReplayBuffer, TensorStorage, Unbounded
from torchrl.envs import EnvBase, ParallelEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.transforms import Transform, TransformedEnv

from torchrl_annopref._compat import clear_prefetch_queue, futures_lock
from torchrl_annopref.device import to_device
from torchrl_annopref.reward.ensemble import RewardModelEnsemble, checked_pickle_state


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

    Episode returns: a :class:`~torchrl.envs.transforms.RewardSum` appended
    *before* this transform sums the true reward (its ``episode_reward`` is the
    task's return); appended *after* it, it sums the learned reward.

    Evaluation envs: TorchRL's examples build an eval env from
    ``train_env.transform.clone()``, which would copy this transform and make
    the eval returns learned ones. A clone therefore raises at its first reset
    or step when it sits on another base env than the transform it was cloned
    from. Build the eval env before appending this transform to the training
    env, or clone what comes before it (``train_env.transform[:-1].clone()``).
    TorchRL's own clones (when computing the parent env of a later transform,
    or when a :class:`~torchrl.envs.TransformedEnv` wraps the training env)
    stay on the same base env and work.

    Standardisation (``standardize=True``): the written reward is
    ``(mean - reward_loc) / reward_scale`` and ``reward_std`` is divided by
    ``reward_scale``, where the two buffers are the learned reward's mean and
    standard deviation over the replay buffer, refit by every
    :meth:`relabel_replay_buffer` (identity until the first). An explanation term
    that keeps the learned reward small then cannot shrink what SAC sees next to
    its entropy bonus; Bradley–Terry leaves the reward's offset and scale free, so
    this discards nothing the labels say. The buffers are in the transform's
    ``state_dict`` and shared with its clones.

    Devices: the ensemble computes where its parameters are, and the transform moves
    observations and actions there and writes the rewards back on the device of the
    tensordict it was handed (nothing is copied when both are on one device). So a
    replay buffer on the CPU is relabelled by an ensemble on a GPU chunk by chunk, and
    an ensemble moved on its own (``loss.to("cuda")``) keeps serving a CPU env. Note
    that the ensemble is a submodule of the transform: TorchRL moves a transform to
    its env's device when it is appended (``env.append_transform``) and when a
    collector moves its env (``env_device``), and the ensemble, shared with the
    loss, moves with it; to keep it on another device than the env, move it after
    the collector is built. The standardisation buffers are the transform's: they
    follow its ``.to()`` and are applied on the tensordict's device. Specs keep the
    env's device (docs/device.md).

    Args:
        reward_model: the ensemble.

    Keyword Args:
        observation_key, action_key: inputs read at time t (root of the step tensordict).
        reward_key, env_reward_key, reward_std_key: entries written under ``"next"``.
        standardize: standardise the written reward with the replay buffer's statistics (above).

    Examples:
        >>> import torch
        >>> from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
        >>> from torchrl_annopref import RewardModelEnsemble, RewardModelTransform
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
        >>> obs_dim = env.observation_spec["observation"].shape[-1]
        >>> act_dim = env.action_spec.shape[-1]
        >>> ensemble = RewardModelEnsemble(obs_dim, act_dim, num_cells=16, depth=1)
        >>> env = env.append_transform(RewardModelTransform(ensemble))
        >>> rollout = env.rollout(5)
        >>> sorted(rollout["next"].keys())
        ['done', 'env_reward', 'observation', 'reward', 'reward_std', 'terminated', 'truncated']
        >>> rollout["next", "reward"].shape, rollout["next", "env_reward"].shape
        (torch.Size([5, 1]), torch.Size([5, 1]))
        >>> learned = ensemble.mean_reward(rollout["observation"], rollout["action"])
        >>> torch.allclose(rollout["next", "reward"], learned.unsqueeze(-1))
        True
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
        standardize: bool = False,
    ):
        super().__init__(
            in_keys=[observation_key, action_key],
            out_keys=[reward_key, env_reward_key, reward_std_key],
        )
        self.reward_model = reward_model
        self.standardize = standardize
        self.register_buffer("reward_loc", torch.zeros(()))
        self.register_buffer("reward_scale", torch.ones(()))
        # Set on clones only: a weak reference to the base env of the transform cloned from.
        self._cloned_on = None

    @property
    def _reward_key(self):
        return self.out_keys[0]

    @property
    def _env_reward_key(self):
        return self.out_keys[1]

    @property
    def _reward_std_key(self):
        return self.out_keys[2]

    def _base_env(self) -> EnvBase | None:
        """The env under the TransformedEnv holding this transform; None outside an env."""
        try:
            env = self.container
        except ValueError:  # TorchRL raises this for a transform held by a replay buffer
            return None
        return None if env is None else env.base_env

    def clone(self) -> RewardModelTransform:
        """A transform sharing the ensemble, usable only on this transform's base env (see the class doc)."""
        clone = super().clone()
        base_env = self._base_env()
        clone._cloned_on = weakref.ref(base_env) if base_env is not None else None
        return clone

    def __getstate__(self) -> dict:
        # TorchRL's Transform pickles its container as a strong reference; the weak reference to
        # the base env cloned from is resolved here. A clone on that very base env would pass its
        # check: it is kept as checked. Any other clone stays one from another env, so an unpickled
        # eval-env clone raises at its first step as the original would (the env is not pickled).
        state = super().__getstate__()
        if self._cloned_on is not None:
            same_env = self._cloned_on() is not None and self._cloned_on() is self._base_env()
            state["_cloned_on"] = None if same_env else _another_env
        return checked_pickle_state(self, state)

    def _check_not_cloned_from_another_env(self) -> None:
        if self._cloned_on is None:
            return
        if self._cloned_on() is not self._base_env():
            raise RuntimeError(
                f"{type(self).__name__} was cloned from the transforms of another env (as in "
                "`eval_env = TransformedEnv(make_env(), train_env.transform.clone())`): this env "
                "would report the learned reward instead of the true one. Build the eval env before "
                "appending the RewardModelTransform to the training env, or clone only the transforms "
                "before it (`train_env.transform[:-1].clone()`). To learn the reward in a second env on "
                "purpose, append a new RewardModelTransform(reward_model) to it."
            )
        self._cloned_on = None  # same base env (a TorchRL-internal clone): checked once

    @torch.no_grad()
    def learned_reward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Ensemble mean and std of the reward, each ``[*B, 1]``, on ``observation``'s device
        (computed on the ensemble's), not standardised."""
        mean, std = self.reward_model.mean_reward(observation, action, with_std=True)  # [*B], on the ensemble's device
        return to_device(mean.unsqueeze(-1), observation.device), to_device(std.unsqueeze(-1), observation.device)

    def _move_true_reward(self, next_step: TensorDictBase) -> None:
        true_reward = next_step.get(self._reward_key, None)
        if true_reward is None:
            raise KeyError(
                f"{type(self).__name__}: neither {('next', self._reward_key)} nor "
                f"{('next', self._env_reward_key)} is present to keep the true reward."
            )
        next_step.set(self._env_reward_key, true_reward)

    def _relabel(self, step: TensorDictBase, next_step: TensorDictBase, keep_true_reward: bool) -> None:
        if keep_true_reward:
            self._move_true_reward(next_step)
        mean, std = self.learned_reward(step.get(self.in_keys[0]), step.get(self.in_keys[1]))
        if self.standardize:
            loc, scale = to_device(self.reward_loc, mean.device), to_device(self.reward_scale, mean.device)
            mean, std = (mean - loc) / scale, std / scale
        next_step.set(self._reward_key, mean.to(next_step.get(self._env_reward_key).dtype))
        next_step.set(self._reward_std_key, std)

    def _has_true_reward(self, next_step: TensorDictBase) -> bool:
        return self._env_reward_key in next_step.keys(include_nested=True)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._check_not_cloned_from_another_env()
        self._relabel(tensordict, next_tensordict, keep_true_reward=True)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._check_not_cloned_from_another_env()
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
    def sync_workers(self, env: EnvBase) -> int:
        """Copies this transform's state into the RewardModelTransforms inside ``env``'s workers; returns how many.

        For the layout where each worker of a batched env (:class:`~torchrl.envs.ParallelEnv`,
        :class:`~torchrl.envs.SerialEnv`, or a :class:`~torchrl.envs.TransformedEnv` over one)
        computes the learned reward itself, its env ending with a ``RewardModelTransform`` over
        a copy of the ensemble: a worker process holds its own copy (pickled under spawn,
        copied on write under fork), which a reward update in this process does not reach.
        This transform's ``state_dict()`` (the ensemble's parameters and the standardisation
        statistics) is written into every worker's copy, found by the batched env's
        ``state_dict()``; nothing else of the workers is written. Call it after every reward
        update and relabel (the recipe does so at the end of each feedback round, and after
        loading a checkpoint). A copy is found by its entries: a transform in a worker whose
        ``state_dict`` holds this one's keys, shapes and dtypes.

        Raises:
            TypeError: ``env`` is not a batched env.
            ValueError: a worker holds no matching copy (name the fix: build each worker's
                env with ``RewardModelTransform(ensemble)`` over an ensemble of this shape).

        Examples:
            >>> import functools
            >>> from torchrl.envs import Compose, DoubleToFloat, GymEnv, SerialEnv, TransformedEnv
            >>> from torchrl_annopref import RewardModelEnsemble, RewardModelTransform
            >>> def make_env(ensemble):
            ...     return TransformedEnv(GymEnv("Pendulum-v1"), Compose(DoubleToFloat(), RewardModelTransform(ensemble)))
            >>> ensemble = RewardModelEnsemble(3, 1, num_cells=8, seed=0)
            >>> env = SerialEnv(2, functools.partial(make_env, ensemble))  # or ParallelEnv
            >>> relabeller = RewardModelTransform(ensemble, standardize=True)
            >>> _ = relabeller.reward_loc.fill_(0.5)  # as a relabel_replay_buffer refit would
            >>> relabeller.sync_workers(env)
            2
            >>> [state["transforms.1.reward_loc"].item() for state in env.state_dict().values()]
            [0.5, 0.5]
            >>> env.close()
        """
        batched = env
        while isinstance(batched, TransformedEnv):
            batched = batched.base_env
        if not isinstance(batched, BatchedEnvBase):
            raise TypeError(
                f"{type(self).__name__}.sync_workers takes a batched env (ParallelEnv, SerialEnv, or a "
                f"TransformedEnv over one), got {type(env).__name__}; an env in this process shares the "
                "ensemble already and needs no sync."
            )
        own = {key: value.detach().cpu() for key, value in self.state_dict().items()}
        state = batched.state_dict()  # {"worker<i>": that worker's env state}, to find the copies
        prefixes = {}
        for worker, worker_state in state.items():
            prefixes[worker] = _prefixes_holding(worker_state, own)
            if not prefixes[worker]:
                raise ValueError(
                    f"{worker} of the {type(batched).__name__} holds no RewardModelTransform over an ensemble "
                    f"like this one (entries {sorted(own)} of these shapes): build each worker's env with "
                    "RewardModelTransform(ensemble) over an ensemble of the same architecture, or keep the "
                    "transform outside the batched env (TransformedEnv(batched_env, transform))."
                )
        if not isinstance(batched, ParallelEnv):  # SerialEnv: its envs are in this process
            for worker, worker_state in state.items():
                worker_state.update({p + key: value for p in prefixes[worker] for key, value in own.items()})
            batched.load_state_dict(state)
            return sum(map(len, prefixes.values()))
        # ParallelEnv: a worker env's state_dict() is its transform's. Sent as a call of the workers'
        # env.transform.load_state_dict (TorchRL's chained attribute dispatch), not through
        # ParallelEnv.load_state_dict: in TorchRL 0.14 that one leaves the workers' done flags set, so
        # the next reset or step returns before the workers have written their results.
        if len({tuple(p) for p in prefixes.values()}) != 1:
            raise ValueError(
                f"the workers of this ParallelEnv hold their RewardModelTransforms at different places "
                f"({prefixes}); sync_workers sends one state to all: build every worker's env alike."
            )
        entries = {p + key: value for p in prefixes["worker0"] for key, value in own.items()}
        for worker, result in zip(state, batched.transform.load_state_dict(entries, strict=False)):
            if result.unexpected_keys:
                raise RuntimeError(f"{worker} did not take {result.unexpected_keys} from sync_workers.")
        return len(entries) // len(own) * batched.num_workers

    @torch.no_grad()
    def relabel_replay_buffer(self, replay_buffer: ReplayBuffer, batch_size: int = 65536) -> int:
        """Relabels every stored transition of ``replay_buffer`` in place; returns how many.

        Works on :class:`~torchrl.data.ReplayBuffer` and its TensorDict variants
        (prioritized included) over these storages, by chunks of ``batch_size``
        transitions so memory stays bounded for a 1M-transition buffer:

        - :class:`~torchrl.data.LazyTensorStorage` and :class:`~torchrl.data.LazyMemmapStorage`,
          any ``ndim`` (``ndim=2`` storages from batched envs hold ``[time, env]``;
          only the filled rows are read). The true reward is moved to
          ``env_reward`` once for the whole storage, on the first relabel of a
          storage that lacks it; later relabels keep it. So extend such a
          storage with transitions that carry ``env_reward`` (from an env that
          ends with this transform) once it has been relabelled. A memmap
          storage cannot gain entries after its first write: fill it from such
          an env, or relabelling it raises.
        - :class:`~torchrl.data.ListStorage` (the default storage of
          ``ReplayBuffer()``) and its subclasses, when they hold TensorDicts;
          the true reward is moved per transition, where it has not been yet.

        With ``standardize=True`` the statistics are refit first, from the learned
        reward of every stored transition (a forward pass more over the buffer).

        The writer's cursor and the buffer's length are unchanged. Batches that a
        ``prefetch=k`` buffer sampled ahead carry the old rewards: they are
        dropped, and the next :meth:`~torchrl.data.ReplayBuffer.sample` draws fresh ones
        (a sampler without replacement skips their transitions for the rest of its epoch).
        """
        storage = replay_buffer.storage
        if isinstance(storage, TensorStorage):
            relabel = self._relabel_tensor_storage
        elif isinstance(storage, ListStorage):
            relabel = self._relabel_list_storage
        else:
            raise TypeError(
                f"{type(self).__name__}.relabel_replay_buffer cannot relabel a {type(storage).__name__}: "
                "use a LazyTensorStorage, LazyMemmapStorage or ListStorage, or relabel sampled batches "
                "by appending the transform to the replay buffer (replay_buffer.append_transform(transform))."
            )
        if len(storage) == 0:
            return 0
        if self.standardize:
            self._fit_standardization(storage, batch_size)
        with _prefetch_dropped(replay_buffer):
            return relabel(storage, batch_size)

    def _fit_standardization(self, storage, batch_size: int) -> None:
        """``reward_loc`` / ``reward_scale``: mean and std of the learned reward over ``storage``."""
        tensor_storage = isinstance(storage, TensorStorage)
        rows = storage.shape[0] if tensor_storage else len(storage)  # a [rows, num_envs] storage: by rows
        total: Any = 0.0  # tensors on the storage's device from the first chunk on
        total_sq: Any = 0.0
        count = 0
        for start in range(0, rows, batch_size):
            index = slice(start, min(start + batch_size, rows))
            steps = storage.get(index) if tensor_storage else lazy_stack(list(storage.get(list(range(rows))[index])))
            mean = self.learned_reward(steps.get(self.in_keys[0]), steps.get(self.in_keys[1]))[0].double()
            total, total_sq, count = total + mean.sum(), total_sq + mean.square().sum(), count + mean.numel()
        loc = total / count
        std = (total_sq / count - loc.square()).clamp_min(0).sqrt()
        self.reward_loc.copy_(loc)  # copy_ crosses devices: the buffers stay where the transform is
        self.reward_scale.copy_(torch.where(std > 1e-8, std, torch.ones_like(std)))  # a constant reward: only centred

    def _relabel_tensor_storage(self, storage: TensorStorage, batch_size: int) -> int:
        first = storage.get(slice(0, 1))
        if not is_tensor_collection(first):
            raise TypeError(
                f"{type(self).__name__}.relabel_replay_buffer needs TensorDict transitions; this "
                f"{type(storage).__name__} holds {type(first).__name__}."
            )
        first_next = first.get("next")
        keep_true_reward = not self._has_true_reward(first_next)
        new_entries = {}
        if keep_true_reward:
            new_entries[self._env_reward_key] = first_next.get(self._reward_key)
        if self._reward_std_key not in first_next.keys(include_nested=True):
            new_entries[self._reward_std_key] = torch.zeros_like(first_next.get(self._reward_key), dtype=torch.float32)
        if new_entries:
            self._write_new_entries(storage, TensorDict(new_entries, batch_size=first_next.batch_size))
        # storage.shape is the filled part, [rows, *per_row] (per_row = num_envs for ndim=2).
        rows, *per_row = storage.shape
        row_numel = torch.Size(per_row).numel()
        rows_per_chunk = max(1, batch_size // row_numel)
        for start in range(0, rows, rows_per_chunk):
            index = slice(start, min(start + rows_per_chunk, rows))
            chunk = storage.get(index)
            # Only the reward entries are written back (a memmap storage rewrites no observation),
            # copied: as views of the storage, env_reward would alias the reward being overwritten.
            next_step = chunk.get("next").select(self._reward_key, self._env_reward_key, strict=False).clone()
            self._relabel(chunk, next_step, keep_true_reward)
            storage.set(index, TensorDict(next=next_step, batch_size=chunk.batch_size), set_cursor=False)
        return rows * row_numel

    def _write_new_entries(self, storage: TensorStorage, first_row: TensorDictBase) -> None:
        # A locked storage (memmap) silently drops entries it does not hold, which would lose
        # the true reward: write them for row 0 (the values the relabel writes there anyway)
        # and read them back before any reward is overwritten.
        storage.set(slice(0, 1), TensorDict(next=first_row, batch_size=first_row.batch_size), set_cursor=False)
        stored = storage.get(slice(0, 1)).get("next").keys(include_nested=True)
        missing = [("next", key) for key in first_row.keys(include_nested=True) if key not in stored]
        if missing:
            raise RuntimeError(
                f"{type(self).__name__}.relabel_replay_buffer: this {type(storage).__name__} cannot take "
                f"the new entries {missing} (its entries are fixed at the first write), so relabelling "
                "would overwrite the true reward without keeping it. Fill the buffer from an env whose "
                "last transform is this RewardModelTransform (its transitions carry them), or use a "
                "LazyTensorStorage."
            )

    def _relabel_list_storage(self, storage: ListStorage, batch_size: int) -> int:
        count = len(storage)
        for start in range(0, count, batch_size):
            index = list(range(start, min(start + batch_size, count)))
            items = storage.get(index)  # a list, or a lazy stack for LazyStackStorage
            if not all(is_tensor_collection(item) for item in items):
                raise TypeError(
                    f"{type(self).__name__}.relabel_replay_buffer needs TensorDict transitions; this "
                    f"{type(storage).__name__} holds {sorted({type(item).__name__ for item in items})}."
                )
            # Shallow copies: the stored objects may be the caller's own TensorDicts (rb.add).
            items = [item.copy() for item in items]
            for item in items:  # items may differ: some added after an earlier relabel
                if not self._has_true_reward(item.get("next")):
                    self._move_true_reward(item.get("next"))
            chunk = lazy_stack(items)
            self._relabel(chunk, chunk.get("next"), keep_true_reward=False)
            storage.set(index, items, set_cursor=False)
        return count


def _prefixes_holding(state: dict, own: dict) -> list[str]:
    """The submodule paths p under which ``state`` holds every entry of ``own`` (``p + key``), alike in shape and dtype."""
    first = next(iter(own))
    prefixes = [key[: -len(first)] for key in state if key == first or key.endswith("." + first)]
    return [
        p
        for p in prefixes
        if all(
            p + key in state and state[p + key].shape == value.shape and state[p + key].dtype == value.dtype
            for key, value in own.items()
        )
    ]


def _another_env() -> None:
    """Stands for the (dead) weak reference of an unpickled clone from another env: never its base env."""
    return None


@contextlib.contextmanager
def _prefetch_dropped(replay_buffer: ReplayBuffer) -> Iterator[None]:
    """Drops the batches a ``prefetch=k`` buffer sampled ahead, and holds off new ones meanwhile.

    TorchRL 0.14 has no public call for this (``synchronize()`` keeps the queue): its own
    ``load_state_dict`` and ``loads`` drop the queue with these private members, under this
    lock. Holding the lock while relabelling keeps ``sample()`` from prefetching rows that
    are half relabelled; the next ``sample()`` draws fresh batches and prefetches again.
    """
    with futures_lock(replay_buffer):
        clear_prefetch_queue(replay_buffer)
        yield
