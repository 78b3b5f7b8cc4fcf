"""Episode storage and segment-pair sampling for preference queries.

Collected transitions go in; pairs of fixed-length segments, each lying inside
one episode, come out as *query* TensorDicts (the layout of
:class:`~torchrl_annopref.PreferenceBuffer`, before labelling).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key

from torchrl_annopref._utils import check_int, make_generator
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.device import DEVICE_TYPING, checked_device, to_device

__all__ = ["TrajectoryBuffer"]

_DONE_KEYS = (("next", "done"), ("next", "terminated"), ("next", "truncated"))


class TrajectoryBuffer:
    """Keeps the most recent episodes and samples segment pairs from them.

    :meth:`extend` takes transitions as a TorchRL collector yields them: batch
    ``[T_collected]`` (one environment) or ``[num_envs, T_collected]`` (time
    last, one stream per environment, the same number of streams every call).
    Episodes are cut after every step whose done flag is set (any of
    ``done_keys`` present, OR-ed), and an episode still running at the end of a
    batch is continued by the next :meth:`extend`. At most ``max_episodes``
    episodes are kept, the oldest finished ones dropped first; the episodes
    still running count towards the limit.

    :meth:`sample` draws each segment independently and uniformly among all
    windows of ``segment_length`` consecutive steps that lie inside one stored
    episode (finished, or still running when ``include_ongoing``). Episodes
    shorter than the segment have no window and are never sampled; if no
    episode is long enough, :meth:`sample` raises.

    Args:
        max_episodes (int): episodes kept. Default 100.
        segment_length (int): default T of sampled segments. Default 50 (the paper).

    Keyword Args:
        keys (PreferenceKeys, optional): the names of the entries of the queries
            :meth:`sample` builds (segment roots, and the per-step ``observation``,
            ``action`` and ``env_reward`` inside them), and of the steps of :meth:`episodes`.
            Default ``PreferenceKeys()`` (docs/keys.md).
        observation_key (NestedKey): where the transitions hold the observation, default
            ``keys.observation``; values ``[*, obs_dim]``.
        action_key (NestedKey): where they hold the action, default ``keys.action``;
            values ``[*, act_dim]``.
        reward_key (NestedKey): the *true* reward of step t, default
            ``("next", "reward")``; ``[*]`` or ``[*, 1]``. Use
            ``("next", "env_reward")`` behind a ``RewardModelTransform``.
        done_keys (sequence of NestedKey): flags that end an episode after the
            step, default ``("next", "done")``, ``("next", "terminated")``,
            ``("next", "truncated")``; those present are OR-ed, at least one
            must be.
        include_ongoing (bool): sample from running episodes too. Default True.
        extra_keys (sequence of NestedKey): further per-step entries carried into
            the segments unchanged under the same key, e.g. ``"physics"`` (the
            states :class:`~torchrl_annopref.human.DMCPhysicsState` records, which
            the labelling app needs to render a clip). Default none.
        generator (torch.Generator, optional) / seed (int, optional): the
            sampling RNG, as in :class:`~torchrl_annopref.ScriptedTeacher`. A CPU
            generator: the same draws whatever ``device`` is.
        device (DEVICE_TYPING, optional): where the episodes are stored, and so the
            device of the segments :meth:`sample` returns. Default ``None``: the device
            of the transitions handed to :meth:`extend` (all of them on one device).
            ``"cpu"`` keeps the pool off a GPU whatever the collector yields; query
            selection scores CPU segments with an ensemble on a GPU by moving them
            there (:func:`~torchrl_annopref.select_queries`).

    Floating-point observations, actions and rewards are stored as float32.

    Examples:
        >>> buffer = TrajectoryBuffer(max_episodes=10, segment_length=5, seed=0)
        >>> buffer.extend(collected)  # doctest: +SKIP
        >>> queries = buffer.sample(8)  # doctest: +SKIP
        >>> queries["segment_0", "observation"].shape  # doctest: +SKIP
        torch.Size([8, 5, obs_dim])
    """

    def __init__(
        self,
        max_episodes: int = 100,
        segment_length: int = 50,
        *,
        keys: PreferenceKeys | None = None,
        observation_key: NestedKey | None = None,
        action_key: NestedKey | None = None,
        reward_key: NestedKey = ("next", "reward"),
        done_keys: Sequence[NestedKey] = _DONE_KEYS,
        include_ongoing: bool = True,
        extra_keys: Sequence[NestedKey] = (),
        generator: torch.Generator | None = None,
        seed: int | None = None,
        device: DEVICE_TYPING | None = None,
    ):
        for name, value in (("max_episodes", max_episodes), ("segment_length", segment_length)):
            check_int(name, value)
        self.device = checked_device(device, "device")
        if not done_keys:
            raise ValueError("done_keys must name at least one done flag.")
        self.max_episodes = max_episodes
        self.segment_length = segment_length
        self.keys = resolve_keys(keys)
        self.observation_key = unravel_key(self.keys.observation if observation_key is None else observation_key)
        self.action_key = unravel_key(self.keys.action if action_key is None else action_key)
        self.reward_key = unravel_key(reward_key)
        self.done_keys = [unravel_key(k) for k in done_keys]
        self.include_ongoing = include_ongoing
        self.extra_keys = [unravel_key(k) for k in extra_keys]
        self.generator = make_generator(generator, seed)
        self._finished: deque[TensorDict] = deque()
        self._ongoing: list[list[TensorDict]] | None = None  # per stream, chunks of the running episode
        self._storage: tuple | None = None  # (T, steps, offsets, windows), cached until extend

    # -- filling ---------------------------------------------------------------
    def extend(self, transitions: TensorDictBase) -> None:
        """Adds collected transitions ``[T_collected]`` or ``[num_envs, T_collected]``."""
        if transitions.batch_dims not in (1, 2):
            raise ValueError(
                "transitions must have batch [T] or [num_envs, T] (time last), "
                f"got batch_size {tuple(transitions.batch_size)}."
            )
        steps = self._steps(transitions)
        done = self._done(transitions)
        if transitions.batch_dims == 1:
            steps, done = steps.unsqueeze(0), done.unsqueeze(0)
        num_streams = steps.batch_size[0]
        if self._ongoing is None:
            self._ongoing = [[] for _ in range(num_streams)]
        elif len(self._ongoing) != num_streams:
            raise ValueError(
                f"this buffer was filled from {len(self._ongoing)} stream(s); got a batch of {num_streams}."
            )
        for stream, (stream_steps, stream_done) in enumerate(zip(steps.unbind(0), done.unbind(0))):
            start = 0
            for end in (torch.nonzero(stream_done).flatten() + 1).tolist():
                self._ongoing[stream].append(stream_steps[start:end])
                self._finished.append(torch.cat(self._ongoing[stream]))
                self._ongoing[stream] = []
                start = end
            if start < stream_steps.batch_size[0]:
                self._ongoing[stream].append(stream_steps[start:])
        num_running = sum(bool(chunks) for chunks in self._ongoing)
        while self._finished and len(self._finished) + num_running > self.max_episodes:
            self._finished.popleft()
        self._storage = None

    def _steps(self, transitions: TensorDictBase) -> TensorDict:
        values = {}
        for name, key in (
            ("observation", self.observation_key),
            ("action", self.action_key),
            ("env_reward", self.reward_key),
        ):
            if key not in transitions.keys(include_nested=True):
                raise KeyError(f"transitions lack {key!r} (the {name}); they have {_keys(transitions)}.")
            value = transitions.get(key)
            if value.is_floating_point():
                value = value.to(torch.float32)
            values[name] = value
        reward = values["env_reward"]
        if reward.ndim == transitions.batch_dims + 1 and reward.shape[-1] == 1:
            values["env_reward"] = reward.squeeze(-1)
        for name in ("observation", "action"):
            if values[name].ndim != transitions.batch_dims + 1:
                raise ValueError(
                    f"{name} must have shape [*batch, dim] for batch {tuple(transitions.batch_size)}, "
                    f"got {tuple(values[name].shape)}."
                )
        if values["env_reward"].ndim != transitions.batch_dims:
            raise ValueError(
                f"the reward at {self.reward_key!r} must have shape [*batch] or [*batch, 1], got {tuple(reward.shape)}."
            )
        steps = TensorDict({}, batch_size=transitions.batch_size)
        for name, value in values.items():
            steps.set(getattr(self.keys, name), value)
        for key in self.extra_keys:
            if key not in transitions.keys(include_nested=True):
                raise KeyError(f"transitions lack the extra key {key!r}; they have {_keys(transitions)}.")
            steps.set(key, transitions.get(key))  # as is: physics states must replay exactly
        # A copy: collectors may hand out the same buffers again on the next iteration.
        return self._stored(steps).clone()

    def _stored(self, steps: TensorDict) -> TensorDict:
        return steps if self.device is None else to_device(steps, self.device)

    def _done(self, transitions: TensorDictBase) -> torch.Tensor:
        present = [k for k in self.done_keys if k in transitions.keys(include_nested=True)]
        if not present:
            raise KeyError(f"transitions have none of the done flags {self.done_keys}; they have {_keys(transitions)}.")
        flags = [transitions.get(k).reshape(transitions.batch_size).to(torch.bool) for k in present]
        return torch.stack(flags).any(0)

    # -- reading ---------------------------------------------------------------
    def episodes(self) -> list[TensorDict]:
        """Stored episodes, oldest first, running ones last (when ``include_ongoing``).

        Each is a TensorDict ``[L]`` with the entries ``keys.observation``, ``keys.action`` and
        ``keys.env_reward`` (default ``"observation"``, ``"action"``, ``"env_reward"``), and the extra keys.
        """
        out = list(self._finished)
        if self.include_ongoing and self._ongoing is not None:
            out += [torch.cat(chunks) for chunks in self._ongoing if chunks]
        return out

    def drop_running_episodes(self) -> None:
        """Forgets the steps of the episodes still running, keeping the finished ones.

        For envs reset while their episodes ran (a run resumed with every env started anew):
        the next steps begin new episodes, which must not be joined to the old ones' steps.
        """
        if self._ongoing is not None:
            self._ongoing = [[] for _ in self._ongoing]

    def __len__(self) -> int:
        """Number of stored episodes, running ones included."""
        running = sum(bool(chunks) for chunks in self._ongoing) if self._ongoing is not None else 0
        return len(self._finished) + running

    def episode_returns(self) -> torch.Tensor:
        """True returns ``[num_finished]`` of the stored finished episodes, oldest first."""
        reward = self.keys.env_reward
        return torch.stack([ep.get(reward).sum() for ep in self._finished]) if self._finished else torch.zeros(0)

    def mean_episode_return(self, last: int = 10) -> float:
        """Mean true return of the ``last`` finished episodes (B-Pref's margin uses 10)."""
        check_int("last", last)
        returns = self.episode_returns()
        if returns.numel() == 0:
            raise RuntimeError("no finished episode yet.")
        return returns[-last:].mean().item()

    def _windows(self, segment_length: int) -> tuple[TensorDict, torch.Tensor, torch.Tensor]:
        """Eligible episodes concatenated, with each one's offset and number of windows."""
        if self._storage is not None and self._storage[0] == segment_length:
            return self._storage[1:]
        episodes = [ep for ep in self.episodes() if ep.batch_size[0] >= segment_length]
        if not episodes:
            longest = max((ep.batch_size[0] for ep in self.episodes()), default=0)
            raise ValueError(
                f"no stored episode has segment_length={segment_length} steps (longest: {longest}); "
                "collect more, or sample shorter segments."
            )
        lengths = torch.tensor([ep.batch_size[0] for ep in episodes])
        offsets = torch.cumsum(lengths, 0) - lengths
        self._storage = (segment_length, torch.cat(episodes), offsets, lengths - segment_length + 1)
        return self._storage[1:]

    def sample(self, num_pairs: int, segment_length: int | None = None) -> TensorDict:
        """Samples ``num_pairs`` segment pairs.

        Returns:
            a query TensorDict ``[num_pairs]`` with, for ``i`` in {0, 1} and the names of
            :attr:`keys` (these are the defaults), ``("segment_i", "observation")``
            ``[N, T, obs_dim]``, ``("segment_i", "action")`` ``[N, T, act_dim]``,
            ``("segment_i", "env_reward")`` ``[N, T]`` and the extra keys.
        """
        check_int("num_pairs", num_pairs)
        T = self.segment_length if segment_length is None else segment_length
        check_int("segment_length", T)
        storage, offsets, windows = self._windows(T)
        # A uniform draw over all windows, mapped to (episode, start).
        window = torch.randint(int(windows.sum()), (2, num_pairs), generator=self.generator)
        ends = torch.cumsum(windows, 0)
        episode = torch.searchsorted(ends, window, right=True)
        start = window - (ends[episode] - windows[episode])
        index = (offsets[episode] + start).unsqueeze(-1) + torch.arange(T)  # [2, N, T]
        segments = storage[index.to(storage.device)]
        queries = TensorDict({}, batch_size=[num_pairs])
        for root, segment in zip(self.keys.segments, segments):
            queries.set(root, segment)
        return queries

    # -- checkpointing ---------------------------------------------------------
    def state_dict(self) -> dict:
        """Episodes, running chunks and RNG state, for a checkpoint (plain dicts of tensors:
        ``torch.load(weights_only=True)`` reads them back)."""
        return {
            "finished": [ep.to_dict() for ep in self._finished],
            "ongoing": None if self._ongoing is None else [[c.to_dict() for c in s] for s in self._ongoing],
            "rng_state": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict`; the buffer then samples what the saved one would have."""
        self._finished = deque(self._stored(_from_dict(ep)) for ep in state["finished"])
        ongoing = state["ongoing"]
        self._ongoing = None if ongoing is None else [[self._stored(_from_dict(c)) for c in s] for s in ongoing]
        self.generator.set_state(state["rng_state"])
        self._storage = None

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(episodes={len(self)}, max_episodes={self.max_episodes}, "
            f"segment_length={self.segment_length})"
        )


def _keys(td: TensorDictBase) -> list[str]:
    return sorted(map(str, td.keys(include_nested=True, leaves_only=True)))


def _from_dict(steps: dict) -> TensorDict:
    return TensorDict(steps, batch_size=[]).auto_batch_size_(batch_dims=1)
