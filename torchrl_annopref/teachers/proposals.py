r"""Proposed marks: the steps of each segment that the reward model being trained finds decisive.

A person marking a query starts from these proposals and keeps, removes or adds marks, instead of
marking from an empty timeline. The rule is the ground-truth oracle's
(:class:`~torchrl_annopref.teachers.GroundTruthOracle`) with the learned reward in place of the
true one, so a proposal is what the person would mark if the model were right:

- r_t = (1/E) Σ_m r_m(s_t, a_t), the ensemble-mean learned reward of step t of either segment;
  R_i = Σ_t r_t over segment σi;
- ŷ, the preference the proposals explain: the queries' label y (``preference="given"``), or the
  model's own, ŷ = 1 if R_1 > R_0, 0 if R_1 < R_0 and 0.5 if they are equal (``"predicted"``, what
  can be shown before the person answers);
- c_t = s_i (r_t − r̄) with r̄ the mean of r over the pair's 2T steps, s_0 = 1 − 2ŷ,
  s_1 = 2ŷ − 1, and c_t = |r_t − r̄| for ŷ = 0.5
  (:func:`~torchrl_annopref.objectives.step_contributions`): positive where the step's reward
  supports the preference;
- the proposal of each segment is its k highest-scoring steps, k = ``restrictions.num_marks(T)``
  (10 % of the steps by default, as the oracle), ties going to the lower step index; with
  ``restrictions.num_spans`` below k, the best k steps in at most that many runs (the restrictions'
  exact placement).

So the preferred segment's proposals fall on its highest learned rewards and the other's on its
lowest. Nothing is drawn at random: the same model and queries give the same proposals.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.device import module_device, to_device
from torchrl_annopref.objectives.functional import step_contributions
from torchrl_annopref.reward import RewardModelEnsemble
from torchrl_annopref.teachers.marks import MarkRestrictions

__all__ = ["PROPOSAL_PREFERENCES", "MarkProposer", "propose_marks"]

#: The ``preference=`` choices of :func:`propose_marks`: which preference the proposals explain.
PROPOSAL_PREFERENCES = ("predicted", "given")


def propose_marks(
    reward_model: RewardModelEnsemble,
    queries: TensorDictBase,
    restrictions: MarkRestrictions | None = None,
    *,
    preference: str = "predicted",
    keys: PreferenceKeys | None = None,
) -> torch.Tensor:
    r"""The steps of each segment that ``reward_model`` finds decisive, ``[N, 2, T]`` bool.

    With r_t the ensemble-mean learned reward, r̄ its mean over the pair's 2T steps and ŷ the
    preference explained, step t of segment σi scores c_t = s_i (r_t − r̄), s_0 = 1 − 2ŷ,
    s_1 = 2ŷ − 1 (``|r_t − r̄|`` for ŷ = 0.5), and each segment's k = ``restrictions.num_marks(T)``
    highest-scoring steps are proposed, ties to the lower index (the module docstring gives the
    whole rule).

    Args:
        reward_model: has ``member_rewards(observation, action) -> [E, N, T]``, as
            :class:`~torchrl_annopref.RewardModelEnsemble`. It computes where its parameters are:
            the segments are moved there.
        queries: TensorDict ``[N]`` with ``("segment_i", "observation")`` ``[N, T, obs]`` and
            ``("segment_i", "action")`` ``[N, T, act]``, and ``"preference"`` ``[N]`` for
            ``preference="given"`` (or the names ``keys`` gives them).
        restrictions: how many steps, and how placed. Default ``MarkRestrictions()`` (10 % of the
            steps, the highest scores). It must have no misses or strays: proposals are not drawn.

    Keyword Args:
        preference: ``"predicted"`` (default; the model's own preference, so the proposals can
            be shown before the person answers) or ``"given"`` (the queries' label).
        keys (PreferenceKeys, optional): the names of the entries read. Default ``PreferenceKeys()``.

    Returns:
        The proposals, ``[N, 2, T]`` bool (segment_0 then segment_1 on dim 1), on the device of the
        queries' observations. Computed without gradients and without a host sync.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import RewardModelEnsemble
        >>> from torchrl_annopref.teachers import MarkRestrictions, propose_marks
        >>> model = RewardModelEnsemble(3, 1, num_members=2, num_cells=8, seed=0)
        >>> queries = TensorDict({s: {"observation": torch.randn(4, 20, 3), "action": torch.randn(4, 20, 1)}
        ...                       for s in ("segment_0", "segment_1")}, [4])
        >>> proposals = propose_marks(model, queries)  # the model's own preference explained
        >>> proposals.shape, proposals.sum(-1).tolist()  # 10 % of 20 steps, in each segment
        (torch.Size([4, 2, 20]), [[2, 2], [2, 2], [2, 2], [2, 2]])
        >>> torch.equal(propose_marks(model, queries), proposals)  # nothing is random
        True
        >>> queries["preference"] = torch.ones(4)  # σ1 preferred: its best steps and σ0's worst
        >>> propose_marks(model, queries, MarkRestrictions(fraction=0.25), preference="given").sum(-1).tolist()
        [[5, 5], [5, 5], [5, 5], [5, 5]]
    """
    if preference not in PROPOSAL_PREFERENCES:
        raise ValueError(f"preference must be one of {PROPOSAL_PREFERENCES}, got {preference!r}.")
    restrictions = _checked_restrictions(restrictions)
    keys = resolve_keys(keys)
    observations, actions = _segments(queries, keys, preference)
    n, steps = observations[0].shape[:2]
    out_device = observations[0].device
    device = module_device(reward_model)
    with torch.no_grad():
        rewards = []
        for key, o, a in zip(keys.segments, observations, actions):
            r = reward_model.member_rewards(to_device(o, device), to_device(a, device))
            if r.ndim != 3 or r.shape[1:] != (n, steps):
                raise ValueError(
                    f"reward_model.member_rewards must return [E, N, T] = [E, {n}, {steps}] for "
                    f"{key!r}, got {tuple(r.shape)}."
                )
            rewards.append(r)
        reward = torch.stack(rewards, -2).mean(0)  # [N, 2, T]
        if preference == "given":
            y = queries.get(keys.preference)
            if y.shape != (n,):
                raise ValueError(f"{keys.preference!r} must have shape [N] = [{n}], got {tuple(y.shape)}.")
            y = to_device(y, reward.device).to(reward.dtype)
        else:
            returns = reward.sum(-1)  # [N, 2]
            y = (returns[:, 1] > returns[:, 0]).to(reward.dtype) + 0.5 * (returns[:, 1] == returns[:, 0]).to(
                reward.dtype
            )
        proposals = _highest(step_contributions(reward, y), restrictions)  # scores [N, 2, T]
    return to_device(proposals, out_device)


def _checked_restrictions(restrictions: MarkRestrictions | None) -> MarkRestrictions:
    """``restrictions`` (default ``MarkRestrictions()``), refused if it would draw marks at random."""
    restrictions = MarkRestrictions() if restrictions is None else restrictions
    if not isinstance(restrictions, MarkRestrictions):
        raise TypeError(f"restrictions must be a MarkRestrictions, got {type(restrictions).__name__}.")
    if restrictions.miss_prob > 0 or restrictions.stray_prob > 0:
        raise ValueError(
            f"proposals are not drawn at random, but {restrictions} misses or strays; "
            "give restrictions with miss_prob=0 and stray_prob=0."
        )
    return restrictions


def _segments(queries: TensorDictBase, keys: PreferenceKeys, preference: str) -> tuple[list, list]:
    """The two segments' observations and actions ``[N, T, features]`` (one ``T``), checked, as read by ``keys``."""
    if not isinstance(queries, TensorDictBase) or queries.batch_dims != 1:
        got = tuple(queries.batch_size) if isinstance(queries, TensorDictBase) else type(queries).__name__
        raise ValueError(f"queries must be a TensorDict of batch [N] (one query per row), got {got}.")
    needed = keys.segment_entries("observation") + keys.segment_entries("action")
    if preference == "given":
        needed.append(keys.preference)
    try:
        keys.check(queries, needed, "propose_marks")
    except KeyError as e:
        hint = " (without a label, use preference='predicted')" if preference == "given" else ""
        raise KeyError(f"{e.args[0]}{hint}") from None
    observations = [queries.get(key) for key in keys.segment_entries("observation")]
    actions = [queries.get(key) for key in keys.segment_entries("action")]
    n = queries.batch_size[0]
    steps = observations[0].shape[1] if observations[0].ndim == 3 else -1  # -1: refused just below
    for key, x in zip(needed[:4], observations + actions):
        if x.ndim != 3 or x.shape[:2] != (n, steps):
            raise ValueError(
                f"{key!r} must have shape [N={n}, T, features] with the T of "
                f"{needed[0]!r} ({steps}), got {tuple(x.shape)}."
            )
    return observations, actions


def _highest(scores: torch.Tensor, restrictions: MarkRestrictions) -> torch.Tensor:
    """Each segment's ``restrictions.num_marks(T)`` highest ``scores`` ``[N, 2, T]``, ties to the lower index."""
    k = restrictions.num_marks(scores.shape[-1])
    if restrictions.num_spans is not None and restrictions.num_spans < k:
        return restrictions(scores)  # the exact span placement: deterministic, nothing drawn
    # A stable sort: among equal scores the lower step index comes first.
    order = scores.sort(dim=-1, descending=True, stable=True).indices[..., :k]
    return torch.zeros_like(scores, dtype=torch.bool).scatter_(-1, order, True)


class MarkProposer(TensorDictModuleBase):
    """Writes :func:`propose_marks`'s proposals into the queries, beside the segments.

    Calling it on queries ``[N]`` writes ``("segment_i", "proposal")`` ``[N, T]`` bool for both
    segments (``keys.proposal``; the person's own marks stay in ``explanation``) and returns the
    queries. It holds the reward model (the same object, so the proposals follow its training).

    Args:
        reward_model: as :func:`propose_marks`'s, e.g. a :class:`~torchrl_annopref.RewardModelEnsemble`.
        restrictions (MarkRestrictions, optional): as :func:`propose_marks`'s.

    Keyword Args:
        preference (str): ``"predicted"`` (default) or ``"given"``, as :func:`propose_marks`'s.
        keys (PreferenceKeys, optional): the names of the entries read and written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import RewardModelEnsemble
        >>> from torchrl_annopref.teachers import MarkProposer
        >>> proposer = MarkProposer(RewardModelEnsemble(3, 1, num_members=2, num_cells=8, seed=0))
        >>> queries = TensorDict({s: {"observation": torch.randn(4, 20, 3), "action": torch.randn(4, 20, 1)}
        ...                       for s in ("segment_0", "segment_1")}, [4])
        >>> proposer(queries)["segment_1", "proposal"].sum(-1).tolist()
        [2, 2, 2, 2]
        >>> proposer.out_keys
        [('segment_0', 'proposal'), ('segment_1', 'proposal')]
    """

    def __init__(
        self,
        reward_model: RewardModelEnsemble,
        restrictions: MarkRestrictions | None = None,
        *,
        preference: str = "predicted",
        keys: PreferenceKeys | None = None,
    ):
        super().__init__()
        if preference not in PROPOSAL_PREFERENCES:
            raise ValueError(f"preference must be one of {PROPOSAL_PREFERENCES}, got {preference!r}.")
        self.reward_model = reward_model
        self.restrictions = MarkRestrictions() if restrictions is None else restrictions
        self.preference = preference
        self.keys = resolve_keys(keys)
        self.in_keys = self.keys.segment_entries("observation") + self.keys.segment_entries("action")
        if preference == "given":
            self.in_keys.append(self.keys.preference)
        self.out_keys = self.keys.segment_entries("proposal")

    def forward(self, queries: TensorDictBase) -> TensorDictBase:
        proposals = propose_marks(
            self.reward_model, queries, self.restrictions, preference=self.preference, keys=self.keys
        )
        for key, mask in zip(self.out_keys, proposals.unbind(1)):
            queries.set(key, mask)
        return queries
