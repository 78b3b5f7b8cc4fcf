"""Simulated step-level explanations: which timesteps of each segment a trainer marks.

An explanation oracle scores every step of both segments of a query, and a
:class:`MarkRestrictions` turns the scores into boolean marks the way a
person would give them: few marks, possibly grouped into a few contiguous
spans, with missed and stray marks. Two scorers:

- :class:`IntegratedGradientsOracle`: per-step attribution magnitude of a
  pre-trained expert's critic Q(s, a) (the paper's oracle), or of its actor.
- :class:`GroundTruthOracle`: how much each step's true reward separates the
  pair; needs no expert.

The expert is stored in the checkpoint format of :func:`save_expert_checkpoint`.
``docs/teachers.md`` explains how a mask is made, step by step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from captum.attr import IntegratedGradients
from tensordict import NestedKey, TensorDictBase, unravel_key
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import MLP

from torchrl_annopref._utils import make_generator
from torchrl_annopref.data.preference_buffer import SEGMENT_KEYS

__all__ = [
    "MarkRestrictions",
    "ExplanationOracle",
    "GroundTruthOracle",
    "IntegratedGradientsOracle",
    "RandomMarks",
    "integrated_gradients",
    "EXPERT_CHECKPOINT_KEYS",
    "build_expert_networks",
    "save_expert_checkpoint",
    "load_expert_checkpoint",
    "load_expert_critic",
    "load_expert_actor",
]


def _probability(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}.")
    return float(value)


# -- from scores to marks -------------------------------------------------------
class MarkRestrictions:
    """Turns per-step scores into marks, with the restrictions a human has.

    1. **count**: ``k = max(1, round_half_up(fraction * T))`` marks, capped at
       ``max_marks`` (either may be ``None``, not both).
    2. **placement**: the k highest-scoring steps; with ``num_spans`` set, the k
       marks are instead placed in at most ``num_spans`` contiguous runs, choosing
       the runs whose scores sum highest (exact, by dynamic programming).
    3. **misses**: each chosen step is dropped with probability ``miss_prob``.
    4. **strays**: each step not chosen in 2 is marked with probability ``stray_prob``.

    Steps 3–4 share one uniform draw u per step: a chosen step is kept if
    ``u >= miss_prob``, an unchosen one is marked if ``u < stray_prob``.

    Keyword Args:
        fraction (float, optional): share of the T steps to mark, in (0, 1]. Default 0.1.
        max_marks (int, optional): at most this many marks.
        num_spans (int, optional): at most this many contiguous runs of marks.
        miss_prob (float): probability of missing a chosen step. Default 0.
        stray_prob (float): probability of marking an unchosen step. Default 0.
    """

    def __init__(
        self,
        *,
        fraction: float | None = 0.1,
        max_marks: int | None = None,
        num_spans: int | None = None,
        miss_prob: float = 0.0,
        stray_prob: float = 0.0,
    ):
        if fraction is None and max_marks is None:
            raise ValueError("give fraction or max_marks (or both) to fix how many steps are marked.")
        if fraction is not None and (
            isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not 0.0 < fraction <= 1.0
        ):
            raise ValueError(f"fraction must be in (0, 1], got {fraction!r}.")
        for name, value in (("max_marks", max_marks), ("num_spans", num_spans)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive int or None, got {value!r}.")
        self.fraction = None if fraction is None else float(fraction)
        self.max_marks = max_marks
        self.num_spans = num_spans
        self.miss_prob = _probability("miss_prob", miss_prob)
        self.stray_prob = _probability("stray_prob", stray_prob)

    def num_marks(self, segment_length: int) -> int:
        """k, the number of marks chosen in a segment of ``segment_length`` steps."""
        k = segment_length
        if self.fraction is not None:
            k = max(1, math.floor(self.fraction * segment_length + 0.5))
        if self.max_marks is not None:
            k = min(k, self.max_marks)
        return min(k, segment_length)

    def __call__(self, scores: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Marks ``[*B, T]`` bool for scores ``[*B, T]`` (finite; higher = more important).

        ``generator`` drives misses and strays (the global RNG if ``None``).
        """
        if scores.ndim < 1 or scores.shape[-1] < 1:
            raise ValueError(f"scores must have shape [*B, T] with T >= 1, got {tuple(scores.shape)}.")
        if not torch.isfinite(scores).all():
            raise ValueError("scores must be finite.")
        T = scores.shape[-1]
        k = self.num_marks(T)
        flat = scores.reshape(-1, T)
        if self.num_spans is None or self.num_spans >= k:
            chosen = torch.zeros_like(flat, dtype=torch.bool)
            chosen.scatter_(1, flat.topk(k, dim=1).indices, True)
        else:
            chosen = _best_spans(flat, k, self.num_spans)
        if self.miss_prob > 0 or self.stray_prob > 0:
            u = torch.rand(flat.shape, generator=generator).to(flat.device)
            chosen = torch.where(chosen, u >= self.miss_prob, u < self.stray_prob)
        return chosen.reshape(scores.shape)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(fraction={self.fraction}, max_marks={self.max_marks}, "
            f"num_spans={self.num_spans}, miss_prob={self.miss_prob}, stray_prob={self.stray_prob})"
        )


def _best_spans(scores: torch.Tensor, k: int, num_spans: int) -> torch.Tensor:
    """Exactly k marked steps in at most ``num_spans`` runs, maximising the marked scores' sum.

    Dynamic programme over steps, vectorised over rows of ``scores`` ``[M, T]``:
    ``value[:, j, c, m]`` is the best sum with j marks in c runs so far, the current
    step marked (m=1) or not (m=0).
    """
    M, T = scores.shape
    neg = torch.finfo(scores.dtype).min / 4  # "impossible", safe to add scores to
    value = torch.full((M, k + 1, num_spans + 1, 2), neg, dtype=scores.dtype, device=scores.device)
    value[:, 0, 0, 0] = 0.0
    from_unmarked, from_marked = [], []  # back-pointers: the previous step's m
    for t in range(T):
        x = scores[:, t, None, None]
        stay = torch.maximum(value[..., 0], value[..., 1])
        prev_unmarked = value[..., 0] >= value[..., 1]
        new = torch.full_like(value, neg)
        new[..., 0] = stay
        cont = value[:, :-1, 1:, 1]  # extend the current run
        open_ = value[:, :-1, :-1, 0]  # start run c from an unmarked step
        new[:, 1:, 1:, 1] = x + torch.maximum(cont, open_)
        continued = torch.zeros_like(prev_unmarked)
        continued[:, 1:, 1:] = cont > open_
        from_unmarked.append(~prev_unmarked)
        from_marked.append(continued)
        value = new
    final = value[:, k]  # [M, S + 1, 2]
    best = final.reshape(M, -1).argmax(1)
    c, m = best // 2, best % 2
    j = torch.full((M,), k, dtype=torch.long, device=scores.device)
    rows = torch.arange(M, device=scores.device)
    marks = torch.zeros(M, T, dtype=torch.bool, device=scores.device)
    for t in range(T - 1, -1, -1):
        marked = m == 1
        marks[:, t] = marked
        prev_marked = torch.where(
            marked, from_marked[t][rows, j, c], from_unmarked[t][rows, j, c]
        ).long()
        c = torch.where(marked & (prev_marked == 0), c - 1, c)
        j = torch.where(marked, j - 1, j)
        m = prev_marked
    return marks


# -- oracles ------------------------------------------------------------------------
class ExplanationOracle(TensorDictModuleBase):
    """Base of the simulated explainers: scores steps, then marks them.

    Subclasses implement :meth:`step_scores`. Calling the oracle on queries
    ``[N]`` writes, in place, ``("segment_i", "explanation")`` ``[N, T]`` bool
    for both segments and ``"annotated"`` ``[N]`` bool, and returns the queries.

    Args:
        restrictions (MarkRestrictions, optional): how scores become marks.
            Default: ``MarkRestrictions()`` (10% of the steps, top scores).

    Keyword Args:
        annotation_prob (float): probability that a query is annotated at all;
            unannotated ones get all-False masks. Default 1.
        generator (torch.Generator, optional) / seed (int, optional): the RNG
            of misses, strays and ``annotation_prob``.
        explanation_key (NestedKey): per-segment output key. Default ``"explanation"``.
        annotated_key (NestedKey): default ``"annotated"``.
    """

    def __init__(
        self,
        restrictions: MarkRestrictions | None = None,
        *,
        annotation_prob: float = 1.0,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        explanation_key: NestedKey = "explanation",
        annotated_key: NestedKey = "annotated",
    ):
        super().__init__()
        self.restrictions = MarkRestrictions() if restrictions is None else restrictions
        self.annotation_prob = _probability("annotation_prob", annotation_prob)
        self.generator = make_generator(generator, seed)
        self.explanation_keys = [unravel_key((s, explanation_key)) for s in SEGMENT_KEYS]
        self.annotated_key = unravel_key(annotated_key)
        self.in_keys = []  # set by subclasses
        self.out_keys = [*self.explanation_keys, self.annotated_key]

    def step_scores(self, queries: TensorDictBase) -> torch.Tensor:
        """Importance of every step, ``[2, N, T]`` (segment_0 then segment_1)."""
        raise NotImplementedError

    def forward(self, queries: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in queries.keys(include_nested=True):
                raise KeyError(f"{type(self).__name__} needs {key!r}; the queries have {_keys(queries)}.")
        scores = self.step_scores(queries)
        marks = self.restrictions(scores, self.generator)
        n = queries.batch_size[0]
        annotated = torch.ones(n, dtype=torch.bool, device=marks.device)
        if self.annotation_prob < 1:
            annotated = (torch.rand(n, generator=self.generator) < self.annotation_prob).to(marks.device)
        marks = marks & annotated[:, None]
        for key, mask in zip(self.explanation_keys, marks):
            queries.set(key, mask)
        queries.set(self.annotated_key, annotated)
        return queries


class GroundTruthOracle(ExplanationOracle):
    """Marks the steps whose true reward most separates the pair.

    With m the mean true reward over all 2T steps of the pair, the score of step
    t of segment i is ``r_t - m`` if segment i is the preferred one,
    ``m - r_t`` if it is the other, and ``|r_t - m|`` for both when the label is
    0.5. So the preferred segment's marks fall on its best steps and the other's
    on its worst: the steps that explain the label. The marks follow the given
    label, mistaken or not, as a trainer's would.

    Reads ``("segment_i", reward_key)`` ``[N, T]`` and ``preference_key`` ``[N]``
    (label the queries with a :class:`~torchrl_annopref.ScriptedTeacher` first).
    Arguments as :class:`ExplanationOracle`, plus ``reward_key`` (default
    ``"env_reward"``) and ``preference_key`` (default ``"preference"``).
    """

    def __init__(
        self,
        restrictions: MarkRestrictions | None = None,
        *,
        reward_key: NestedKey = "env_reward",
        preference_key: NestedKey = "preference",
        **kwargs,
    ):
        super().__init__(restrictions, **kwargs)
        self.reward_keys = [unravel_key((s, reward_key)) for s in SEGMENT_KEYS]
        self.preference_key = unravel_key(preference_key)
        self.in_keys = [*self.reward_keys, self.preference_key]

    def step_scores(self, queries: TensorDictBase) -> torch.Tensor:
        rewards = torch.stack([_squeeze_last(queries.get(k)) for k in self.reward_keys])  # [2, N, T]
        preference = queries.get(self.preference_key).reshape(-1)
        centred = rewards - rewards.mean(dim=(0, 2), keepdim=True)
        # +1 for the preferred segment, -1 for the other; 0 marks "equal".
        sign = torch.stack([1 - 2 * preference, 2 * preference - 1]).to(rewards.dtype)[..., None]
        return torch.where(sign == 0, centred.abs(), sign * centred)


def integrated_gradients(
    model: Callable[[torch.Tensor], torch.Tensor],
    inputs: torch.Tensor,
    *,
    baseline: str | torch.Tensor = "zeros",
    n_steps: int = 32,
    method: str = "gausslegendre",
    internal_batch_size: int | None = 8,
    output_indices: Sequence[int] | None = None,
) -> torch.Tensor:
    """Integrated Gradients (captum) of ``model`` at every step of ``inputs``.

    Every step is explained separately: its attribution integrates the
    gradient of ``model`` at that step along the straight path from the
    step's baseline to the step's input.

    Args:
        model: maps a batch of step inputs ``[M, D]`` to ``[M]`` or ``[M, K]``,
            each row independently of the others (eval mode).
        inputs: ``[N, T, D]``, one row per step of each segment.

    Keyword Args:
        baseline: ``"zeros"``, ``"mean"`` (each segment's mean over its steps) or
            a tensor broadcastable to ``inputs``.
        n_steps, method: as :meth:`captum.attr.IntegratedGradients.attribute`.
        internal_batch_size: points of the path evaluated at once, each covering
            all N·T steps; bounds memory. Default 8; ``None`` evaluates all
            ``n_steps`` at once.
        output_indices: outputs to explain when the model has K > 1; default all.

    Returns:
        attributions ``[N, T, K', D]``, K' the number of explained outputs (1 for
        a model with one output). Completeness: summed over D they approximate
        ``model(x) - model(baseline)`` at each step.
    """
    if inputs.ndim != 3:
        raise ValueError(f"inputs must have shape [N, T, D], got {tuple(inputs.shape)}.")
    if isinstance(baseline, str):
        if baseline == "zeros":
            base = torch.zeros_like(inputs)
        elif baseline == "mean":
            base = inputs.mean(1, keepdim=True).expand_as(inputs)
        else:
            raise ValueError(f"baseline must be 'zeros', 'mean' or a tensor, got {baseline!r}.")
    else:
        base = torch.as_tensor(baseline, dtype=inputs.dtype, device=inputs.device).expand_as(inputs)
    N, T, D = inputs.shape
    # All N*T steps form one captum example, explaining the sum of their outputs.
    # Each step's output depends on that step's input only, so the gradient of
    # the sum at a step is that step's own gradient and the attributions are
    # exactly the per-step ones; captum then differentiates n_steps scalars
    # rather than n_steps * N * T (it unbinds outputs into scalars).
    x = inputs.detach().reshape(1, N * T, D)
    base = base.detach().reshape(1, N * T, D)

    def outputs(z):
        out = model(z.reshape(-1, D))
        return out.reshape(z.shape[0], z.shape[1], -1)

    with torch.no_grad():
        num_outputs = outputs(x[:, :1]).shape[-1]
    targets = range(num_outputs) if output_indices is None else list(output_indices)
    attributions = []
    with torch.enable_grad():
        for j in targets:
            ig = IntegratedGradients(lambda z, j=j: outputs(z)[..., j].sum(1))
            attributions.append(
                ig.attribute(x, baselines=base, n_steps=n_steps, method=method, internal_batch_size=internal_batch_size)
            )
    return torch.stack(attributions, -2).reshape(N, T, len(attributions), D).detach()


class IntegratedGradientsOracle(ExplanationOracle):
    """Marks the steps where a pre-trained expert's attributions are largest (the paper's oracle).

    The score of a step is ``Σ_outputs Σ_features |IG|`` of ``model`` at that
    step (:func:`integrated_gradients`). The scores do not depend on the label.

    Args:
        model: the expert network, mapping a batch of steps ``[M, D]`` to
            ``[M, 1]``/``[M]`` (critic) or ``[M, K]`` (actor). For
            ``inputs="observation_action"`` (default) it is the critic Q and
            x_t = concat(s_t, a_t), as :func:`load_expert_critic` returns; for
            ``inputs="observation"`` it is the actor and x_t = s_t, as
            :func:`load_expert_actor` returns.
        restrictions: as :class:`ExplanationOracle`.

    Keyword Args:
        inputs (str): ``"observation_action"`` or ``"observation"``.
        baseline, n_steps, method, internal_batch_size, output_indices: as
            :func:`integrated_gradients`. Defaults: zeros, 32, gausslegendre, 8.
        observation_key, action_key: per-segment keys. Defaults ``"observation"``, ``"action"``.
        annotation_prob, generator, seed, explanation_key, annotated_key: as
            :class:`ExplanationOracle`.
    """

    def __init__(
        self,
        model: Callable[[torch.Tensor], torch.Tensor],
        restrictions: MarkRestrictions | None = None,
        *,
        inputs: str = "observation_action",
        baseline: str | torch.Tensor = "zeros",
        n_steps: int = 32,
        method: str = "gausslegendre",
        internal_batch_size: int | None = 8,
        output_indices: Sequence[int] | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        **kwargs,
    ):
        super().__init__(restrictions, **kwargs)
        if inputs not in ("observation_action", "observation"):
            raise ValueError(f"inputs must be 'observation_action' or 'observation', got {inputs!r}.")
        if isinstance(baseline, str) and baseline not in ("zeros", "mean"):
            raise ValueError(f"baseline must be 'zeros', 'mean' or a tensor, got {baseline!r}.")
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
            raise ValueError(f"n_steps must be a positive int, got {n_steps!r}.")
        self.model = model
        self.inputs = inputs
        self.baseline = baseline
        self.n_steps = n_steps
        self.method = method
        self.internal_batch_size = internal_batch_size
        self.output_indices = output_indices
        keys = [observation_key] + ([action_key] if inputs == "observation_action" else [])
        self.segment_input_keys = [[unravel_key((s, k)) for k in keys] for s in SEGMENT_KEYS]
        self.in_keys = [k for keys_ in self.segment_input_keys for k in keys_]

    def step_scores(self, queries: TensorDictBase) -> torch.Tensor:
        x = torch.stack([torch.cat([queries.get(k) for k in keys], -1) for keys in self.segment_input_keys])
        two, N, T, D = x.shape
        attributions = integrated_gradients(
            self.model,
            x.reshape(two * N, T, D),
            baseline=self.baseline,
            n_steps=self.n_steps,
            method=self.method,
            internal_batch_size=self.internal_batch_size,
            output_indices=self.output_indices,
        )
        return attributions.abs().sum(dim=(-2, -1)).reshape(two, N, T)


class RandomMarks(TensorDictModuleBase):
    """The "random marks" control: moves every segment's marks to random steps.

    Each segment keeps its number of marks, placed uniformly at random
    without replacement; ``"annotated"`` is unchanged. Apply it after an oracle.

    Keyword Args:
        generator / seed: the RNG. explanation_key: default ``"explanation"``.
    """

    def __init__(
        self,
        *,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        explanation_key: NestedKey = "explanation",
    ):
        super().__init__()
        self.generator = make_generator(generator, seed)
        self.in_keys = [unravel_key((s, explanation_key)) for s in SEGMENT_KEYS]
        self.out_keys = list(self.in_keys)

    def forward(self, queries: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            mask = queries.get(key)
            counts = mask.sum(-1, keepdim=True)
            # A step's rank in a random order; the `count` first steps are marked.
            order = torch.rand(mask.shape, generator=self.generator).argsort(-1)
            ranks = order.argsort(-1).to(mask.device)
            queries.set(key, ranks < counts)
        return queries


# -- expert checkpoint -------------------------------------------------------------
#: Keys of an expert checkpoint (a dict written with :func:`torch.save`).
EXPERT_CHECKPOINT_KEYS = ("actor", "critic", "config", "env_name", "observation_dim", "action_dim")
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU, "silu": nn.SiLU}
_DEFAULT_CELLS = [256, 256]


def build_expert_networks(observation_dim: int, action_dim: int, config: dict) -> tuple[nn.Module, nn.Module]:
    """The expert's actor and critic, as stored in an expert checkpoint.

    - actor: :class:`torchrl.modules.MLP` ``[*, obs_dim] -> [*, 2 * act_dim]``,
      the (loc, scale) parameters of SAC's tanh-normal policy, split in two
      halves as :class:`torchrl.modules.NormalParamExtractor` does.
    - critic: one Q network, :class:`torchrl.modules.MLP`
      ``[*, obs_dim + act_dim] -> [*, 1]`` on x = concat(observation, action).

    ``config["num_cells"]`` (hidden widths, default [256, 256]) and
    ``config["activation"]`` (one of relu, tanh, elu, leaky_relu, silu;
    default relu) shape both; other config entries are ignored here.
    """
    num_cells = list(config.get("num_cells", _DEFAULT_CELLS))
    activation = config.get("activation", "relu")
    if activation not in _ACTIVATIONS:
        raise ValueError(f"config['activation']={activation!r} is not one of {sorted(_ACTIVATIONS)}.")
    kwargs = dict(num_cells=num_cells, activation_class=_ACTIVATIONS[activation])
    actor = MLP(in_features=observation_dim, out_features=2 * action_dim, **kwargs)
    critic = MLP(in_features=observation_dim + action_dim, out_features=1, **kwargs)
    return actor, critic


def save_expert_checkpoint(
    path: str | Path,
    *,
    actor: nn.Module,
    critic: nn.Module,
    config: dict,
    env_name: str,
    observation_dim: int,
    action_dim: int,
) -> None:
    """Writes an expert checkpoint: networks built by :func:`build_expert_networks`.

    ``config`` must be a plain dict (ints, floats, strings, lists) so that the
    checkpoint loads with ``torch.load(weights_only=True)``.
    """
    torch.save(
        {
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            "config": dict(config),
            "env_name": str(env_name),
            "observation_dim": int(observation_dim),
            "action_dim": int(action_dim),
        },
        path,
    )


def load_expert_checkpoint(path: str | Path, *, observation_dim: int, action_dim: int, env_name: str) -> dict:
    """Loads an expert checkpoint and checks it was trained on this task.

    Raises:
        ValueError: a key of :data:`EXPERT_CHECKPOINT_KEYS` is missing, or the
            checkpoint's ``env_name``, ``observation_dim`` or ``action_dim``
            differs from the ones given.
    """
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, dict):
        raise ValueError(f"{path} is not an expert checkpoint (a dict with keys {EXPERT_CHECKPOINT_KEYS}).")
    missing = [k for k in EXPERT_CHECKPOINT_KEYS if k not in checkpoint]
    if missing:
        raise ValueError(f"{path} is not an expert checkpoint: it lacks {missing}.")
    for name, expected in (("env_name", env_name), ("observation_dim", observation_dim), ("action_dim", action_dim)):
        if checkpoint[name] != expected:
            raise ValueError(
                f"the expert in {path} was trained with {name}={checkpoint[name]!r}, "
                f"but this run has {name}={expected!r}."
            )
    return checkpoint


def _load_network(path, which: str, observation_dim: int, action_dim: int, env_name: str) -> nn.Module:
    checkpoint = load_expert_checkpoint(path, observation_dim=observation_dim, action_dim=action_dim, env_name=env_name)
    actor, critic = build_expert_networks(observation_dim, action_dim, checkpoint["config"])
    net = actor if which == "actor" else critic
    try:
        net.load_state_dict(checkpoint[which])
    except RuntimeError as err:
        raise ValueError(f"the {which} in {path} does not match its config {checkpoint['config']}: {err}") from err
    net.eval().requires_grad_(False)
    return net


def load_expert_critic(path: str | Path, *, observation_dim: int, action_dim: int, env_name: str) -> nn.Module:
    """The expert's critic Q, ``[M, obs_dim + act_dim] -> [M, 1]``, frozen, in eval mode."""
    return _load_network(path, "critic", observation_dim, action_dim, env_name)


class _ActorLoc(nn.Module):
    """The location half of the actor's output: the policy's action before tanh."""

    def __init__(self, net: nn.Module, action_dim: int):
        super().__init__()
        self.net = net
        self.action_dim = action_dim

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation)[..., : self.action_dim]


def load_expert_actor(path: str | Path, *, observation_dim: int, action_dim: int, env_name: str) -> nn.Module:
    """The expert's actor as ``[M, obs_dim] -> [M, act_dim]`` (the pre-tanh location), frozen."""
    return _ActorLoc(_load_network(path, "actor", observation_dim, action_dim, env_name), action_dim).eval()


def _squeeze_last(x: torch.Tensor) -> torch.Tensor:
    return x.squeeze(-1) if x.ndim == 3 and x.shape[-1] == 1 else x


def _keys(td: TensorDictBase) -> list[str]:
    return sorted(map(str, td.keys(include_nested=True, leaves_only=True)))
