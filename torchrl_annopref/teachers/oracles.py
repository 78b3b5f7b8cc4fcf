"""Simulated step-level explanations: which timesteps of each segment a trainer marks.

An explanation oracle scores every step of both segments of a query, and a
:class:`~torchrl_annopref.teachers.MarkRestrictions` turns the scores into marks.
Two scorers:

- :class:`IntegratedGradientsOracle`: per-step attribution magnitude of a
  pre-trained expert's critic Q(s, a) (the paper's oracle), or of its actor.
- :class:`GroundTruthOracle`: how much each step's true reward separates the
  pair; needs no expert.

The expert is stored in the checkpoint format of
:func:`~torchrl_annopref.teachers.save_expert_checkpoint`.
``docs/teachers.md`` explains how a mask is made, step by step.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_annopref._utils import check_int, check_number, make_generator
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.device import module_device, to_device
from torchrl_annopref.teachers.attribution import integrated_gradients
from torchrl_annopref.teachers.marks import MarkRestrictions, RandomMarks

__all__ = ["ORACLES", "ExplanationOracle", "GroundTruthOracle", "IntegratedGradientsOracle", "make_explanation_oracle"]

#: The kinds of :func:`make_explanation_oracle`.
ORACLES = ("ground_truth", "ig", "random", "none")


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
            of misses, strays and ``annotation_prob``; its state is in
            :meth:`state_dict` (under ``"_extra_state"``), beside the scorer's weights.
        keys (PreferenceKeys, optional): the names of the entries read and written (the
            segment roots, ``explanation`` and ``annotated``, and what the scorer reads).
            Default ``PreferenceKeys()``.
        explanation_key, annotated_key (NestedKey, optional): shorthands that rename ``keys``'s
            ``explanation`` and ``annotated``.
    """

    def __init__(
        self,
        restrictions: MarkRestrictions | None = None,
        *,
        annotation_prob: float = 1.0,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        keys: PreferenceKeys | None = None,
        explanation_key: NestedKey | None = None,
        annotated_key: NestedKey | None = None,
    ):
        super().__init__()
        self.restrictions = MarkRestrictions() if restrictions is None else restrictions
        self.annotation_prob = check_number("annotation_prob", annotation_prob, 0, 1)
        self.generator = make_generator(generator, seed)
        self.keys = resolve_keys(keys, explanation=explanation_key, annotated=annotated_key)
        self.explanation_keys = self.keys.segment_entries("explanation")
        self.annotated_key = self.keys.annotated
        self.in_keys: list = []  # set by subclasses
        self.out_keys = [*self.explanation_keys, self.annotated_key]

    def step_scores(self, queries: TensorDictBase) -> torch.Tensor:
        """Importance of every step, ``[2, N, T]`` (segment_0 then segment_1)."""
        raise NotImplementedError

    def forward(self, queries: TensorDictBase) -> TensorDictBase:
        self.keys.check(queries, self.in_keys, type(self).__name__)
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

    # In state_dict() under "_extra_state", beside the scorer's weights (an expert critic that is a module).
    def get_extra_state(self) -> dict:
        """The generator's state: what a resume needs beyond the parameters."""
        return {"rng_state": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.generator.set_state(state["rng_state"])


class GroundTruthOracle(ExplanationOracle):
    """Marks the steps whose true reward most separates the pair.

    With m the mean true reward over all 2T steps of the pair, the score of step
    t of segment i is ``r_t - m`` if segment i is the preferred one,
    ``m - r_t`` if it is the other, and ``|r_t - m|`` for both when the label is
    0.5. So the preferred segment's marks fall on its best steps and the other's
    on its worst: the steps that explain the label. The marks follow the given
    label, mistaken or not, as a trainer's would.

    Reads ``("segment_i", "env_reward")`` ``[N, T]`` and ``"preference"`` ``[N]``, or
    the names ``keys`` gives them (label the queries with a
    :class:`~torchrl_annopref.ScriptedTeacher` first). Arguments as :class:`ExplanationOracle`,
    plus the shorthands ``reward_key`` and ``preference_key`` that rename ``keys``'s
    ``env_reward`` and ``preference``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import GroundTruthOracle, MarkRestrictions
        >>> queries = TensorDict({"segment_0": {"env_reward": torch.arange(10.0).expand(2, 10)},
        ...     "segment_1": {"env_reward": torch.ones(2, 10)}, "preference": torch.zeros(2)}, [2])
        >>> oracle = GroundTruthOracle(MarkRestrictions(fraction=0.2), seed=0)
        >>> oracle(queries)["segment_0", "explanation"][0].nonzero().flatten().tolist()  # its best steps
        [8, 9]
        >>> list(oracle.state_dict())  # the generator's state
        ['_extra_state']
    """

    def __init__(
        self,
        restrictions: MarkRestrictions | None = None,
        *,
        keys: PreferenceKeys | None = None,
        reward_key: NestedKey | None = None,
        preference_key: NestedKey | None = None,
        **kwargs,
    ):
        super().__init__(
            restrictions, keys=resolve_keys(keys, env_reward=reward_key, preference=preference_key), **kwargs
        )
        self.reward_keys = self.keys.segment_entries("env_reward")
        self.preference_key = self.keys.preference
        self.in_keys = [*self.reward_keys, self.preference_key]

    def step_scores(self, queries: TensorDictBase) -> torch.Tensor:
        rewards = torch.stack([_squeeze_last(queries.get(k)) for k in self.reward_keys])  # [2, N, T]
        preference = queries.get(self.preference_key).reshape(-1)
        centred = rewards - rewards.mean(dim=(0, 2), keepdim=True)
        # +1 for the preferred segment, -1 for the other; 0 marks "equal".
        sign = torch.stack([1 - 2 * preference, 2 * preference - 1]).to(rewards.dtype)[..., None]
        return torch.where(sign == 0, centred.abs(), sign * centred)


class IntegratedGradientsOracle(ExplanationOracle):
    """Marks the steps where a pre-trained expert's attributions are largest (the paper's oracle).

    The score of a step is ``Σ_outputs Σ_features |IG|`` of ``model`` at that
    step (:func:`integrated_gradients`). The scores do not depend on the label.

    Args:
        model: the expert network, mapping a batch of steps ``[M, D]`` to
            ``[M, 1]``/``[M]`` (critic) or ``[M, K]`` (actor). For
            ``inputs="observation_action"`` (default) it is the critic Q and
            x_t = concat(s_t, a_t), as
            :func:`~torchrl_annopref.teachers.load_expert_critic` returns; for
            ``inputs="observation"`` it is the actor and x_t = s_t, as
            :func:`~torchrl_annopref.teachers.load_expert_actor` returns.
        restrictions: as :class:`ExplanationOracle`.

    Keyword Args:
        inputs (str): ``"observation_action"`` or ``"observation"``.
        baseline, n_steps, method, internal_batch_size, output_indices: as
            :func:`integrated_gradients`. Defaults: zeros, 32, gausslegendre, 8.
        annotation_prob, generator, seed, keys: as :class:`ExplanationOracle`; ``keys`` also
            names the ``observation`` and ``action`` read, which ``observation_key`` and
            ``action_key`` rename.
    """

    def __init__(
        self,
        model: nn.Module,
        restrictions: MarkRestrictions | None = None,
        *,
        inputs: str = "observation_action",
        baseline: str | torch.Tensor = "zeros",
        n_steps: int = 32,
        method: str = "gausslegendre",
        internal_batch_size: int | None = 8,
        output_indices: Sequence[int] | None = None,
        keys: PreferenceKeys | None = None,
        observation_key: NestedKey | None = None,
        action_key: NestedKey | None = None,
        **kwargs,
    ):
        super().__init__(
            restrictions, keys=resolve_keys(keys, observation=observation_key, action=action_key), **kwargs
        )
        if inputs not in ("observation_action", "observation"):
            raise ValueError(f"inputs must be 'observation_action' or 'observation', got {inputs!r}.")
        if isinstance(baseline, str) and baseline not in ("zeros", "mean"):
            raise ValueError(f"baseline must be 'zeros', 'mean' or a tensor, got {baseline!r}.")
        check_int("n_steps", n_steps)
        self.model = model
        self.inputs = inputs
        self.baseline = baseline
        self.n_steps = n_steps
        self.method = method
        self.internal_batch_size = internal_batch_size
        self.output_indices = output_indices
        fields = ["observation", "action"] if inputs == "observation_action" else ["observation"]
        self.segment_input_keys = [list(entries) for entries in zip(*map(self.keys.segment_entries, fields))]
        self.in_keys = [k for keys_ in self.segment_input_keys for k in keys_]

    def step_scores(self, queries: TensorDictBase) -> torch.Tensor:
        x = torch.stack([torch.cat([queries.get(k) for k in keys], -1) for keys in self.segment_input_keys])
        two, N, T, D = x.shape
        # The expert runs where its weights are (a CPU checkpoint, or moved with .to); the scores go back to x's device.
        device = module_device(self.model)
        baseline = self.baseline if isinstance(self.baseline, str) else to_device(self.baseline, device)
        attributions = integrated_gradients(
            self.model,
            to_device(x.reshape(two * N, T, D), device),
            baseline=baseline,
            n_steps=self.n_steps,
            method=self.method,
            internal_batch_size=self.internal_batch_size,
            output_indices=self.output_indices,
        )
        return attributions.abs().sum(dim=(-2, -1)).reshape(two, N, T).to(x.device)


def make_explanation_oracle(
    kind: str,
    restrictions: MarkRestrictions | None = None,
    *,
    seed: int | None = None,
    random_marks_seed: int | None = None,
    critic: nn.Module | None = None,
    keys: PreferenceKeys | None = None,
) -> nn.Module | None:
    """The simulated explainer of one of :data:`ORACLES`, called on labelled queries ``[N]``.

    - ``"ground_truth"``: :class:`GroundTruthOracle` (reads ``("segment_i", "env_reward")``
      and ``"preference"``);
    - ``"ig"``: :class:`IntegratedGradientsOracle` of ``critic`` (reads
      ``("segment_i", "observation")`` and ``("segment_i", "action")``);
    - ``"random"``: the random-marks control, the ground-truth oracle's count of marks at
      random steps (``nn.Sequential`` of it and :class:`RandomMarks`);
    - ``"none"``: ``None``, no step is marked.

    Each writes ``("segment_i", "explanation")`` ``[N, T]`` bool and ``"annotated"`` ``[N]``.

    Args:
        kind: one of :data:`ORACLES`.
        restrictions: how scores become marks. Default ``MarkRestrictions()``.

    Keyword Args:
        seed (int, optional): the oracle's generator (misses and strays).
        random_marks_seed (int, optional): the generator of :class:`RandomMarks` (``"random"``);
            give it a stream of its own, not ``seed``.
        critic: the expert critic Q of ``"ig"``, ``[M, obs_dim + act_dim] -> [M, 1]``, e.g.
            :func:`~torchrl_annopref.teachers.load_expert_critic`'s.
        keys (PreferenceKeys, optional): the names of the entries read and written (the names
            above are the defaults).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref.teachers import make_explanation_oracle
        >>> queries = TensorDict({"segment_0": {"env_reward": torch.randn(4, 20)},
        ...     "segment_1": {"env_reward": torch.randn(4, 20)}, "preference": torch.ones(4)}, [4])
        >>> oracle = make_explanation_oracle("random", seed=0, random_marks_seed=1)
        >>> oracle(queries)["segment_1", "explanation"].sum(-1).tolist()  # 10% of the steps, at random
        [2, 2, 2, 2]
        >>> make_explanation_oracle("none") is None
        True
    """
    if kind not in ORACLES:
        raise ValueError(f"kind must be one of {ORACLES}, got {kind!r}.")
    if kind == "none":
        return None
    if kind == "ig":
        if critic is None:
            raise ValueError("kind='ig' needs the expert's critic (load_expert_critic).")
        return IntegratedGradientsOracle(critic, restrictions, seed=seed, keys=keys)
    oracle = GroundTruthOracle(restrictions, seed=seed, keys=keys)
    return nn.Sequential(oracle, RandomMarks(seed=random_marks_seed, keys=keys)) if kind == "random" else oracle


def _squeeze_last(x: torch.Tensor) -> torch.Tensor:
    return x.squeeze(-1) if x.ndim == 3 and x.shape[-1] == 1 else x
