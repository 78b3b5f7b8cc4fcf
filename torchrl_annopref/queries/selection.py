"""Which segment pairs to ask the trainer about (B-Pref / PEBBLE query selection).

Every informative method scores a pool of candidate pairs with the reward
ensemble and keeps the ``num_queries`` highest scores. Scores, for member m's
P_m = P_m(σ1 ≻ σ0) = sigmoid(R_m(σ1) − R_m(σ0)) with R_m the sum of member m's
per-step rewards over the segment:

- ``"disagreement"``: the standard deviation of P_m across members
  (population std, as B-Pref's ``np.std``).
- ``"entropy"``: B-Pref's definition, the mean over members of each member's
  Bernoulli entropy H(P_m).
- ``"predictive_entropy"``: the entropy of the members' mean, H(mean_m P_m).
- ``"uniform"``: no score; a uniformly random subset.

Devices: the candidates may be on any device (a query pool on the CPU): the ensemble
moves the segments it scores to its own device, the scores are on the ensemble's
device, and the chosen indices come back on the CPU, so the queries are taken
from the candidates where they are (docs/device.md).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_annopref._utils import check_int
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.data.segments import TrajectoryBuffer
from torchrl_annopref.objectives.functional import bradley_terry_logits
from torchrl_annopref.reward.ensemble import RewardModelEnsemble

__all__ = [
    "SELECTION_METHODS",
    "member_preference_logits",
    "disagreement_scores",
    "entropy_scores",
    "predictive_entropy_scores",
    "select_indices",
    "select_queries",
    "sample_queries",
]

#: The query selection methods of :func:`select_queries` and :func:`sample_queries`.
SELECTION_METHODS = ("uniform", "disagreement", "entropy", "predictive_entropy")


def member_preference_logits(
    candidates: TensorDictBase, ensemble: RewardModelEnsemble, *, keys: PreferenceKeys | None = None
) -> torch.Tensor:
    """R_m(σ1) − R_m(σ0) for every member and pair, ``[E, N]``.

    Args:
        candidates: queries ``[N]`` with ``("segment_i", "observation")``
            ``[N, T, obs_dim]`` and ``("segment_i", "action")`` ``[N, T, act_dim]``.
        ensemble: has ``member_rewards(observation, action) -> [E, *B]``, as
            :class:`~torchrl_annopref.RewardModelEnsemble` (which moves the segments to its device).

    Keyword Args:
        keys (PreferenceKeys, optional): the names of those entries. Default ``PreferenceKeys()``.

    Returns the logits on the ensemble's device.
    """
    keys = resolve_keys(keys)
    observations, actions = keys.segment_entries("observation"), keys.segment_entries("action")
    keys.check(candidates, observations + actions, "query selection")
    with torch.no_grad():
        returns = [
            ensemble.member_rewards(candidates.get(obs), candidates.get(act)).sum(-1)
            for obs, act in zip(observations, actions)
        ]
    return bradley_terry_logits(returns[0], returns[1])


def _bernoulli_entropy(logit: torch.Tensor) -> torch.Tensor:
    # H(sigmoid(z)) with log p and log(1 - p) from logsigmoid, stable for large |z|.
    p = torch.sigmoid(logit)
    return -(p * torch.nn.functional.logsigmoid(logit) + (1 - p) * torch.nn.functional.logsigmoid(-logit))


def disagreement_scores(
    candidates: TensorDictBase, ensemble: RewardModelEnsemble, *, keys: PreferenceKeys | None = None
) -> torch.Tensor:
    """Std across members of P_m(σ1 ≻ σ0), ``[N]``."""
    return torch.sigmoid(member_preference_logits(candidates, ensemble, keys=keys)).std(0, correction=0)


def entropy_scores(
    candidates: TensorDictBase, ensemble: RewardModelEnsemble, *, keys: PreferenceKeys | None = None
) -> torch.Tensor:
    """B-Pref's entropy: mean over members of H(P_m(σ1 ≻ σ0)), ``[N]``."""
    return _bernoulli_entropy(member_preference_logits(candidates, ensemble, keys=keys)).mean(0)


def predictive_entropy_scores(
    candidates: TensorDictBase, ensemble: RewardModelEnsemble, *, keys: PreferenceKeys | None = None
) -> torch.Tensor:
    """Entropy of the ensemble's mean prediction, H(mean_m P_m), ``[N]``."""
    p = torch.sigmoid(member_preference_logits(candidates, ensemble, keys=keys)).mean(0)
    # p is an average of sigmoids, so it is never exactly 0 or 1 unless it saturates.
    p = p.clamp(torch.finfo(p.dtype).tiny, 1 - torch.finfo(p.dtype).eps)
    return -(p * p.log() + (1 - p) * (1 - p).log())


_SCORES = {
    "disagreement": disagreement_scores,
    "entropy": entropy_scores,
    "predictive_entropy": predictive_entropy_scores,
}


def _check(method: str, num_queries: int) -> None:
    if method not in SELECTION_METHODS:
        raise ValueError(f"method={method!r} is not a selection method; choose one of {SELECTION_METHODS}.")
    check_int("num_queries", num_queries)


def select_indices(
    candidates: TensorDictBase,
    ensemble: RewardModelEnsemble,
    num_queries: int,
    method: str = "disagreement",
    *,
    generator: torch.Generator | None = None,
    keys: PreferenceKeys | None = None,
) -> torch.Tensor:
    """Indices ``[num_queries]`` (on the CPU) of the chosen candidates, highest score first.

    ``"uniform"`` draws a random subset (with ``generator``, a CPU generator) and ignores
    ``ensemble``, which may then be ``None``. ``keys`` names the segments' entries scored
    (default ``PreferenceKeys()``).
    """
    _check(method, num_queries)
    n = candidates.batch_size[0]
    if num_queries > n:
        raise ValueError(f"cannot select num_queries={num_queries} from {n} candidates.")
    if method == "uniform":
        return torch.randperm(n, generator=generator)[:num_queries]
    return _SCORES[method](candidates, ensemble, keys=keys).topk(num_queries).indices.cpu()


def select_queries(
    candidates: TensorDictBase,
    ensemble: RewardModelEnsemble,
    num_queries: int,
    method: str = "disagreement",
    *,
    generator: torch.Generator | None = None,
    keys: PreferenceKeys | None = None,
) -> TensorDictBase:
    """The ``num_queries`` candidates ``[num_queries]`` that ``method`` ranks highest, on the candidates' device.

    Args:
        candidates: query TensorDict ``[N]`` (see :func:`member_preference_logits`).
        ensemble: the reward ensemble (unused for ``"uniform"``).
        num_queries: how many to keep, at most N.
        method: one of :data:`SELECTION_METHODS`.

    Keyword Args:
        generator: RNG of ``"uniform"``.
        keys (PreferenceKeys, optional): the names of the candidates' entries. Default ``PreferenceKeys()``.
    """
    return candidates[select_indices(candidates, ensemble, num_queries, method, generator=generator, keys=keys)]


def sample_queries(
    buffer: TrajectoryBuffer,
    ensemble: RewardModelEnsemble,
    num_queries: int,
    method: str = "disagreement",
    *,
    large_batch: int = 10,
    segment_length: int | None = None,
    keys: PreferenceKeys | None = None,
) -> TensorDictBase:
    """Samples candidates from ``buffer`` and selects ``num_queries`` of them (B-Pref's scheme).

    ``"uniform"`` samples ``num_queries`` pairs directly; the informative
    methods score ``large_batch * num_queries`` uniformly sampled pairs and
    keep the top ``num_queries``. (Using uniform for the first round, before
    the ensemble has learnt anything, is the caller's choice.)

    Args:
        buffer: has ``sample(num_pairs, segment_length) -> queries``, as
            :class:`~torchrl_annopref.data.segments.TrajectoryBuffer`; its
            generator drives all the randomness here.
        ensemble, num_queries, method: as :func:`select_queries`.

    Keyword Args:
        large_batch (int): candidate pool size as a multiple of ``num_queries``. Default 10 (B-Pref).
        segment_length (int, optional): forwarded to ``buffer.sample``.
        keys (PreferenceKeys, optional): the names of the sampled queries' entries; default
            ``buffer.keys`` (the schema a :class:`~torchrl_annopref.TrajectoryBuffer` builds
            queries with), else ``PreferenceKeys()``.
    """
    _check(method, num_queries)
    check_int("large_batch", large_batch)
    if method == "uniform":
        return buffer.sample(num_queries, segment_length)
    candidates = buffer.sample(large_batch * num_queries, segment_length)
    keys = getattr(buffer, "keys", None) if keys is None else keys
    return select_queries(candidates, ensemble, num_queries, method, keys=keys)
