"""How well a learned reward matches the true one on the agent's own recent data.

The policy's return is a noisy ruler for a property of the reward: :func:`reward_quality`
measures the reward itself, where the agent is, at any point of a run:

- the per-step Pearson and Spearman correlation of the ensemble's mean reward with the true
  reward over the last transitions written to the replay buffer (:func:`recent_transitions`);
- the preference accuracy on segment pairs drawn from the query pool that no label covers
  (:func:`held_out_pairs`): the fraction of pairs where the learned return orders the two
  segments as the true return does.

Everything is computed on the reward model's device; the results are read back to the host
once per call, so a loop calls it at its feedback rounds and evaluations, not per step.
"""

from __future__ import annotations

from typing import cast

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_annopref._utils import check_int
from torchrl_annopref.data import PreferenceKeys, TrajectoryBuffer

__all__ = ["NoHeldOutWindow", "held_out_pairs", "recent_transitions", "reward_quality", "step_correlations"]


class NoHeldOutWindow(ValueError):
    """The query pool holds no window :func:`held_out_pairs` may draw: no episode is a segment long, or every
    window holds a labelled step. A state of the run, not a bad argument: collecting more makes it pass."""


def recent_transitions(replay_buffer: ReplayBuffer, num: int) -> TensorDictBase:
    """The last ``num`` items written to ``replay_buffer`` (all of them if it holds fewer), oldest first.

    Before the storage is full these are its last ``num`` slots; once it has wrapped round, the
    ``num`` slots before the write cursor (``replay_buffer.write_count`` modulo the capacity, a
    round-robin writer's order). Returns a TensorDict ``[min(num, len(replay_buffer))]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(4))
        >>> _ = rb.extend(TensorDict(step=torch.arange(6), batch_size=[6]))  # 4 and 5 overwrite 0 and 1
        >>> recent_transitions(rb, 3)["step"]
        tensor([3, 4, 5])
    """
    check_int("num", num)
    size = len(replay_buffer)
    if size == 0:
        raise ValueError("the replay buffer is empty: collect transitions before measuring the reward on them.")
    num = min(num, size)
    capacity = replay_buffer.storage.max_size
    end = replay_buffer.write_count % capacity if size == capacity else size
    return replay_buffer[torch.arange(end - num, end) % capacity]


def _ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks 1..n of ``x`` ``[n]``, ties given their average rank (``scipy.stats.rankdata``'s default)."""
    _, inverse, counts = torch.unique(x, sorted=True, return_inverse=True, return_counts=True)
    counts = counts.to(torch.float64)
    return (torch.cumsum(counts, 0) - (counts - 1) / 2)[inverse]  # a value's last copy's rank, less half its ties


def _pearson(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    x, y = x - x.mean(), y - y.mean()
    return (x * y).sum() / (x.norm() * y.norm())  # NaN where either is constant


def step_correlations(learned: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Pearson's and Spearman's correlation of two reward sequences ``[n]`` (n >= 2): a tensor ``[2]``.

    Computed in float64 on the inputs' device; Spearman's is Pearson's of the ranks, ties given their
    average rank. A constant sequence gives NaN for both (there is no correlation to speak of).

    Examples:
        >>> import torch
        >>> step_correlations(torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([1.0, 4.0, 9.0, 16.0]))
        tensor([0.9844, 1.0000], dtype=torch.float64)
    """
    learned, true = learned.reshape(-1).to(torch.float64), true.reshape(-1).to(torch.float64)
    if learned.shape != true.shape or learned.numel() < 2:
        raise ValueError(
            f"learned and true rewards must be two sequences of the same length >= 2, got "
            f"{learned.numel()} and {true.numel()} values."
        )
    return torch.stack([_pearson(learned, true), _pearson(_ranks(learned), _ranks(true))])


def held_out_pairs(
    query_pool: TrajectoryBuffer, num_pairs: int, *, labelled: TensorDictBase | None = None, seed: int = 0
) -> TensorDict:
    """``num_pairs`` segment pairs from the query pool's episodes that share no step with a labelled query.

    Windows are those :meth:`TrajectoryBuffer.sample` draws from (``query_pool.segment_length``
    consecutive steps inside one stored episode); a window holding any step of ``labelled`` (queries
    ``[L]`` in the pool's key layout, e.g. a preference buffer's rows) is left out, a step being one
    ``(observation, action)`` row, compared exactly. Each segment is drawn uniformly among the windows
    left, independently, by a new generator seeded with ``seed``: the same pool gives the same pairs,
    and the pool's own generator (the queries' stream) is not touched.

    Returns a query TensorDict ``[num_pairs]`` in the pool's layout (its ``keys``),
    on the pool's device. Raises :class:`NoHeldOutWindow` (a ``ValueError``) if no window is left.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import TrajectoryBuffer
        >>> pool = TrajectoryBuffer(10, segment_length=5, seed=0)
        >>> pool.extend(TensorDict({"observation": torch.randn(40, 3), "action": torch.randn(40, 1),
        ...     "next": {"reward": torch.randn(40), "done": torch.arange(40) % 20 == 19}}, [40]))
        >>> labelled = pool.sample(2)
        >>> held_out = held_out_pairs(pool, 8, labelled=labelled, seed=0)
        >>> held_out["segment_0", "observation"].shape
        torch.Size([8, 5, 3])
    """
    check_int("num_pairs", num_pairs)
    keys, T = query_pool.keys, query_pool.segment_length
    episodes = [ep for ep in query_pool.episodes() if ep.batch_size[0] >= T]
    if not episodes:
        raise NoHeldOutWindow(f"the query pool has no episode of segment_length={T} steps yet: collect more first.")
    steps = cast(TensorDictBase, torch.cat(episodes))  # TensorDicts concatenate into one
    lengths = torch.tensor([ep.batch_size[0] for ep in episodes])
    offsets = torch.cumsum(lengths, 0) - lengths
    starts = torch.cat(
        [offset + torch.arange(length - T + 1) for offset, length in zip(offsets.tolist(), lengths.tolist())]
    )
    if labelled is not None and len(labelled):
        rows = torch.cat([steps.get(keys.observation), steps.get(keys.action)], -1).to(torch.float32)
        marked = [
            torch.cat([labelled.get(o), labelled.get(a)], -1).reshape(-1, rows.shape[-1])
            for o, a in zip(keys.segment_entries("observation"), keys.segment_entries("action"))
        ]
        both = torch.cat([rows, *(m.to(rows.device, torch.float32) for m in marked)])
        ids = torch.unique(both, dim=0, return_inverse=True)[1]
        taken = torch.isin(ids[: len(rows)], ids[len(rows) :]).cpu()
        covered = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(taken.long(), 0)])
        starts = starts[covered[starts + T] == covered[starts]]  # no labelled step inside
    if not len(starts):
        raise NoHeldOutWindow(
            f"every window of the query pool's {len(episodes)} episodes holds a labelled step: "
            "no held-out pair can be drawn."
        )
    generator = torch.Generator().manual_seed(seed)
    chosen = starts[torch.randint(len(starts), (2, num_pairs), generator=generator)]
    segments = steps[(chosen.unsqueeze(-1) + torch.arange(T)).to(steps.device)]  # [2, N, T]
    queries = TensorDict({}, batch_size=[num_pairs])
    for root, segment in zip(keys.segments, segments):
        queries.set(root, segment)
    return queries


@torch.no_grad()
def reward_quality(
    reward_model,
    transitions: TensorDictBase,
    queries: TensorDictBase | None = None,
    *,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    reward_key: NestedKey = ("next", "env_reward"),
    keys: PreferenceKeys | None = None,
) -> dict[str, float]:
    """The learned reward against the true one: per-step correlations and held-out preference accuracy.

    Args:
        reward_model: a :class:`~torchrl_annopref.RewardModelEnsemble` (anything with
            ``member_rewards(observation, action) -> [E, *B]``); its members' mean is the learned reward.
        transitions: a TensorDict ``[N]`` (N >= 2) with the observation ``[N, obs_dim]``, the action
            ``[N, act_dim]`` and the true reward ``[N]`` or ``[N, 1]`` (e.g. :func:`recent_transitions`
            of a replay buffer behind a :class:`~torchrl_annopref.RewardModelTransform`, which keeps the
            true reward at ``("next", "env_reward")``).
        queries: segment pairs ``[P]`` with ``(segment_i, observation)`` ``[P, T, obs_dim]``, ``(segment_i,
            action)`` and the true ``(segment_i, env_reward)`` ``[P, T]`` (e.g. :func:`held_out_pairs`);
            ``None``: no accuracy.

    Keyword Args:
        observation_key, action_key, reward_key: the entries of ``transitions``.
        keys (PreferenceKeys, optional): the layout of ``queries``. Default ``PreferenceKeys()``.

    Returns:
        ``{"pearson", "spearman"}`` over the transitions (:func:`step_correlations`) and, with ``queries``,
        ``"accuracy"``: over the pairs whose true returns differ, the fraction whose learned returns
        (summed ensemble means) are ordered the same way, a tie of learned returns counting one half
        (NaN if every pair ties on the true return), and ``"pairs"``, the number of those pairs. Affine
        changes of the learned reward (a standardisation) change none of them.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import RewardModelEnsemble
        >>> ensemble = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0)
        >>> obs, act = torch.randn(100, 3), torch.rand(100, 1)
        >>> true = ensemble.member_rewards(obs, act).mean(0).detach()  # the model *is* the true reward here
        >>> transitions = TensorDict({"observation": obs, "action": act, ("next", "env_reward"): true}, [100])
        >>> quality = reward_quality(ensemble, transitions)
        >>> round(quality["pearson"], 6), round(quality["spearman"], 6)
        (1.0, 1.0)
    """
    keys = PreferenceKeys() if keys is None else keys
    learned = reward_model.member_rewards(transitions.get(observation_key), transitions.get(action_key)).mean(0)
    true = transitions.get(reward_key).reshape(learned.shape).to(learned.device)
    values = [step_correlations(learned, true)]
    if queries is not None:
        returns = []  # [2, P] each: learned and true returns of segment 0 and 1
        for obs, act, reward in zip(
            keys.segment_entries("observation"), keys.segment_entries("action"), keys.segment_entries("env_reward")
        ):
            segment_learned = reward_model.member_rewards(queries.get(obs), queries.get(act)).mean(0).sum(-1)
            returns.append((segment_learned, queries.get(reward).to(segment_learned.device).sum(-1)))
        learned_diff = (returns[1][0] - returns[0][0]).to(torch.float64)
        true_diff = (returns[1][1] - returns[0][1]).to(torch.float64)
        decided = true_diff != 0
        agree = torch.where(learned_diff == 0, 0.5, (torch.sign(learned_diff) == torch.sign(true_diff)).double())
        count = decided.sum()
        values.append(torch.stack([(agree * decided).sum() / count, count.double()]))
    out = torch.cat(values).tolist()  # the one host read
    names = ["pearson", "spearman"] + (["accuracy", "pairs"] if queries is not None else [])
    result = dict(zip(names, out))
    if "pairs" in result:
        result["pairs"] = int(result["pairs"])
    return result
