"""The reward-model loss of annotated PEBBLE: Bradley–Terry + explanation terms."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key, unravel_key_list
from tensordict.nn import dispatch
from torchrl.objectives import LossModule

from torchrl_annopref._compat import accepted_key_names
from torchrl_annopref._utils import check_number
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.device import module_device, to_device
from torchrl_annopref.objectives.functional import (
    bradley_terry_logits,
    contribution_annotation_loss,
    preference_accuracy,
    preference_loss,
    saliency_annotation_loss,
    saliency_marked_share,
    structural_loss,
)
from torchrl_annopref.reward.ensemble import RewardModelEnsemble
from torchrl_annopref.saliency import SALIENCY_METHODS, segment_saliency

#: ``AnnotatedPreferenceLoss(logits=...)``: the Bradley-Terry logits of raw or standardized step rewards.
LOGIT_MODES = ("raw", "standardized")
#: ``AnnotatedPreferenceLoss(structural_scope=...)``: which pairs the structural loss covers.
STRUCTURAL_SCOPES = ("annotated", "all")
#: ``AnnotatedPreferenceLoss(explanation=...)``: what the marks are read against.
EXPLANATION_MODES = ("saliency", "contribution")
#: ``AnnotatedPreferenceLoss(label_smoothing=...)``: ε's interval, both ends included (ε = 1 smooths every
#: mark's target to 1/2, so the marks then carry nothing); the recipe's config check uses it too.
LABEL_SMOOTHING_RANGE = (0, 1)
_DEFAULT_KEYS = PreferenceKeys()


class AnnotatedPreferenceLoss(LossModule):
    """L_total = L_preference + α1 · L_annotation + α2 · L_structural, averaged over members.

    Each term is one function of :mod:`torchrl_annopref.objectives.functional`,
    where its equation and shapes are written out; :meth:`forward` composes them.
    For member m, segment σ of T steps and x_t = concat(s_t, a_t):

    - R_m(σ) = Σ_t r_m(x_t); P_m(σ1 ≻ σ0) = sigmoid(R_m(σ1) − R_m(σ0))
      (:func:`~torchrl_annopref.objectives.bradley_terry_logits`).
    - L_preference: soft cross-entropy between the label y = P(σ1 ≻ σ0) and
      P_m, averaged over pairs, the PEBBLE / B-Pref reward loss
      (:func:`~torchrl_annopref.objectives.preference_loss`).
    - ξ_m(σ)_t: per-step saliency of r_m (SmoothGrad by default, see
      :mod:`torchrl_annopref.saliency`).
    - L_annotation = (1/2N) Σ_{annotated pairs, both segments} Σ_t BCE(sigmoid(logit_t), ẽ_t)
      with ẽ = e(1 − ε) + ε/2 (label smoothing ε) and logit = ξ (``"raw"``, the
      paper) or ξ standardised over the segment's steps (``"standardized"``)
      (:func:`~torchrl_annopref.objectives.saliency_annotation_loss`).
    - L_structural = (1/2N) Σ_{annotated pairs, both segments} ‖ξ(σ)‖₁
      (:func:`~torchrl_annopref.objectives.structural_loss`).

    With ``explanation="contribution"`` the annotation term reads the marks
    against the reward itself instead of its saliency: each step's learned
    reward, centred on the pair's mean and signed towards the preferred segment
    (its magnitude for a 0.5 label), standardised over the segment's steps, is
    the logit that the step was marked
    (:func:`~torchrl_annopref.objectives.contribution_annotation_loss`). The
    marks then ask the steps they point at to carry the preference, in the very
    sum the Bradley–Terry model compares.

    N counts the annotated pairs of the batch; queries without explanations
    contribute to the preference term only, unless ``structural_scope="all"``,
    which puts every pair of the batch in the structural term (it needs no
    marks: the structural-only control is ``annotation_coef=0`` with it). With
    both coefficients 0 no saliency is computed and the loss is exactly the
    PEBBLE loss.

    Reads a batch ``[*B]`` (usually ``[N]``) of
    :class:`~torchrl_annopref.PreferenceBuffer` queries: ``(segment_i,
    observation)`` ``[*B, T, obs]``, ``(segment_i, action)`` ``[*B, T, act]``,
    ``(segment_i, explanation)`` ``[*B, T]`` bool, ``annotated`` ``[*B]`` bool
    and ``preference`` ``[*B]``. Several batch dims are flattened into one (the
    loss of a ``[2, 3]`` batch is that of its ``[6]`` flattening). A batch on
    another device than the ensemble's is moved to the ensemble's. Key names
    are those of the schema ``keys`` (:class:`~torchrl_annopref.PreferenceKeys`,
    the names above by default), and are changed one at a time with
    :meth:`set_keys`, which :attr:`in_keys` follows; assigning ``in_keys``
    directly raises.

    Returns a TensorDict with ``loss_preference``, ``loss_annotation`` and
    ``loss_structural`` (already weighted: their sum is L_total) and detached
    diagnostics: ``preference_accuracy`` (members' agreement with the
    non-tied labels; NaN if all are ties) and, when the options compute
    saliency (``annotation_coef > 0`` with ``explanation="saliency"``, or
    ``structural_coef > 0``), ``saliency_mean`` (mean ξ_t) and
    ``saliency_marked_share`` (the share of saliency mass that falls on marked
    steps), over the pairs the saliency terms cover (NaN for a batch without
    any). :attr:`out_keys` lists exactly these keys.

    Args:
        reward_model: the ensemble to train (shared, not copied).

    Keyword Args:
        annotation_coef: α1. Default 0.25 (the paper).
        structural_coef: α2. Default 0.1 (the paper).
        smoothgrad_samples: K. Default 16 (the paper).
        smoothgrad_noise: noise relative to each feature's std over the segment. Default 0.01.
        label_smoothing: ε applied to the explanation masks. Default 0.1.
        saliency: one of ``"smoothgrad"``, ``"gradient"``, ``"integrated_gradients"``.
        logits: ``"raw"`` (default, the paper) or ``"standardized"``.
        ig_steps: path points for ``saliency="integrated_gradients"``.
        structural_scope: ``"annotated"`` (default) or ``"all"``: which pairs the
            structural term covers.
        explanation: ``"saliency"`` (default, the paper) or ``"contribution"``:
            what the annotation term compares the marks with.
        generator: RNG for the SmoothGrad noise (global RNG if None).
        keys: the schema of the queries read (its roots, ``observation``, ``action``,
            ``explanation``, ``annotated`` and ``preference``), as
            ``set_keys(**those fields)``. Default ``PreferenceKeys()``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import AnnotatedPreferenceLoss, RewardModelEnsemble
        >>> g = torch.Generator().manual_seed(0)
        >>> segment = lambda: {"observation": torch.randn(4, 10, 3, generator=g),
        ...                    "action": torch.randn(4, 10, 2, generator=g),
        ...                    "explanation": torch.rand(4, 10, generator=g) < 0.2}
        >>> queries = TensorDict({"segment_0": segment(), "segment_1": segment(),
        ...                       "annotated": torch.ones(4, dtype=torch.bool),
        ...                       "preference": torch.tensor([1.0, 0.0, 0.5, 1.0])}, batch_size=[4])
        >>> loss = AnnotatedPreferenceLoss(RewardModelEnsemble(3, 2, num_cells=[16], seed=0), saliency="gradient")
        >>> out = loss(queries)
        >>> sorted(out.keys()) == sorted(loss.out_keys)
        True
        >>> loss.out_keys
        ['loss_preference', 'loss_annotation', 'loss_structural', 'preference_accuracy',
         'saliency_mean', 'saliency_marked_share']
        >>> total = sum(value for key, value in out.items() if key.startswith("loss_"))
        >>> total.backward()

        The same loss from tensors as keyword arguments, named after the flattened in-keys:

        >>> flat = {"_".join(key) if isinstance(key, tuple) else key: queries.get(key) for key in loss.in_keys}
        >>> sorted(flat)[:2]
        ['annotated', 'preference']
        >>> loss_preference, *_ = loss(**flat)
        >>> torch.equal(loss_preference, out["loss_preference"])
        True
        >>> loss.set_keys(preference="label")
        >>> loss.in_keys[-1]
        'label'

        Every key of a renamed schema at once:

        >>> from torchrl_annopref import PreferenceKeys
        >>> renamed = AnnotatedPreferenceLoss(loss.reward_model, keys=PreferenceKeys(observation="obs", action="act"))
        >>> renamed.in_keys[:3]
        [('segment_0', 'obs'), ('segment_0', 'act'), ('segment_0', 'explanation')]
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys; change them with :meth:`set_keys` (or ``keys=``).

        The defaults are :class:`~torchrl_annopref.PreferenceKeys`'s.

        Attributes:
            segment_0, segment_1: roots of the two segments of a query.
            observation, action, explanation: entries inside each segment root.
            annotated: whether a query carries explanations, ``[N]`` bool.
            preference: P(segment_1 ≻ segment_0), ``[N]``.
        """

        segment_0: NestedKey = _DEFAULT_KEYS.segment_0
        segment_1: NestedKey = _DEFAULT_KEYS.segment_1
        observation: NestedKey = _DEFAULT_KEYS.observation
        action: NestedKey = _DEFAULT_KEYS.action
        explanation: NestedKey = _DEFAULT_KEYS.explanation
        annotated: NestedKey = _DEFAULT_KEYS.annotated
        preference: NestedKey = _DEFAULT_KEYS.preference

    default_keys = _AcceptedKeys

    def __init__(
        self,
        reward_model: RewardModelEnsemble,
        *,
        annotation_coef: float = 0.25,
        structural_coef: float = 0.1,
        smoothgrad_samples: int = 16,
        smoothgrad_noise: float = 0.01,
        label_smoothing: float = 0.1,
        saliency: str = "smoothgrad",
        logits: str = "raw",
        ig_steps: int = 32,
        structural_scope: str = "annotated",
        explanation: str = "saliency",
        generator: torch.Generator | None = None,
        keys: PreferenceKeys | None = None,
    ):
        super().__init__()
        if keys is not None:
            keys = resolve_keys(keys)
            self.set_keys(**{name: getattr(keys, name) for name in accepted_key_names(self)})
        if saliency not in SALIENCY_METHODS:
            raise ValueError(f"saliency={saliency!r} is not one of {SALIENCY_METHODS}.")
        if logits not in LOGIT_MODES:
            raise ValueError(f"logits={logits!r} is not one of {LOGIT_MODES}.")
        if explanation not in EXPLANATION_MODES:
            raise ValueError(f"explanation={explanation!r} is not one of {EXPLANATION_MODES}.")
        if structural_scope not in STRUCTURAL_SCOPES:
            raise ValueError(f"structural_scope={structural_scope!r} is not one of {STRUCTURAL_SCOPES}.")
        for name, value in (("annotation_coef", annotation_coef), ("structural_coef", structural_coef)):
            check_number(name, value, 0)
        check_number("label_smoothing", label_smoothing, *LABEL_SMOOTHING_RANGE)
        self.reward_model = reward_model
        self.annotation_coef = float(annotation_coef)
        self.structural_coef = float(structural_coef)
        self.label_smoothing = float(label_smoothing)
        self.saliency = saliency
        self.logits = logits
        self.structural_scope = structural_scope
        self.explanation = explanation
        self.generator = generator
        saliency_options: dict[str, dict[str, Any]] = {
            "smoothgrad": {"samples": smoothgrad_samples, "noise": smoothgrad_noise},
            "gradient": {},
            "integrated_gradients": {"steps": ig_steps},
        }
        self._saliency_options = saliency_options[saliency]
        self._out_keys = None  # derived from the options until select_out_keys sets it

    @property
    def functional(self) -> bool:
        # The ensemble is trained in place and shared with RewardModelTransform.
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def reset_parameters_recursive(self) -> None:
        """Re-initialises every member of the ensemble, each independently (:meth:`RewardModelEnsemble.reset_parameters`)."""
        # LossModule's version resets the networks it holds outside the submodules (functional losses).
        self.reward_model.reset_parameters_recursive()

    @property
    def in_keys(self) -> list[NestedKey]:
        """The entries :meth:`forward` reads, derived from the tensor keys (see :meth:`set_keys`)."""
        k = self.tensor_keys
        segment_keys = [
            unravel_key((seg, leaf))
            for seg in (k.segment_0, k.segment_1)
            for leaf in (k.observation, k.action, k.explanation)
        ]
        return [*segment_keys, unravel_key(k.annotated), unravel_key(k.preference)]

    @in_keys.setter
    def in_keys(self, value):
        fields = ", ".join(f"{name}=..." for name in accepted_key_names(self))
        raise AttributeError(
            f"{type(self).__name__}.in_keys is derived from its tensor keys and cannot be assigned; "
            f"rename the entries it reads with set_keys({fields})."
        )

    @property
    def _computes_saliency(self) -> bool:
        return (self.annotation_coef > 0 and self.explanation == "saliency") or self.structural_coef > 0

    @property
    def out_keys(self) -> list[str]:
        """The entries :meth:`forward` writes: the saliency diagnostics only where saliency is computed."""
        if self._out_keys is not None:  # set by select_out_keys
            return self._out_keys
        keys = ["loss_preference", "loss_annotation", "loss_structural", "preference_accuracy"]
        return keys + ["saliency_mean", "saliency_marked_share"] if self._computes_saliency else keys

    @out_keys.setter
    def out_keys(self, value):
        self._out_keys = unravel_key_list(list(value))

    def _pair(self, tensordict: TensorDictBase, leaf: NestedKey) -> torch.Tensor:
        """Stacks a per-segment entry of both segments along dim 1: ``[N, 2, ...]``."""
        k = self.tensor_keys
        return torch.stack([tensordict.get((seg, leaf)) for seg in (k.segment_0, k.segment_1)], dim=1)

    def saliency_map(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ξ ``[E, *B, T]`` for segments ``[*B, T, obs]``, ``[*B, T, act]`` with this loss's settings."""
        options = dict(self._saliency_options)
        if self.saliency == "smoothgrad":
            options["generator"] = self.generator
        return segment_saliency(self.reward_model, observation, action, self.saliency, **options)

    def _queries(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The entries read, on the ensemble's device, as one batch dim ``[N]`` (a ``[*B]`` batch is flattened)."""
        present = tensordict.keys(include_nested=True)
        missing = [key for key in self.in_keys if key not in present]
        if missing:
            raise KeyError(
                f"{type(self).__name__} reads {missing[0]!r}, which the batch lacks (it has "
                f"{sorted(map(str, tensordict.keys(True, True)))}); name the entries with keys=PreferenceKeys(...) "
                "or set_keys(...)."
            )
        for key in (self.tensor_keys.annotated, self.tensor_keys.preference):
            shape = tensordict.get(key).shape
            if shape != tensordict.batch_size:
                raise ValueError(
                    f"{key!r} must hold one value per query, shape [*B] = {list(tensordict.batch_size)} "
                    f"(the batch size), got {list(shape)}; a batch of N queries has batch_size [N]."
                )
        return to_device(tensordict.select(*self.in_keys), module_device(self.reward_model)).reshape(-1)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The loss terms of a batch ``[*B]`` of queries (see the class docstring).

        Called with tensors as keyword arguments instead of a TensorDict (TorchRL's
        convention, as ``SACLoss`` is), each named after an entry of :attr:`in_keys` with its
        parts joined by ``"_"`` (``segment_0_observation``, ..., ``annotated``, ``preference``),
        it returns the values of :attr:`out_keys` as a tuple, in that order.
        """
        k = self.tensor_keys
        tensordict = self._queries(tensordict)
        observation = self._pair(tensordict, k.observation)  # [N, 2, T, obs]
        action = self._pair(tensordict, k.action)
        marks = self._pair(tensordict, k.explanation)  # [N, 2, T]
        annotated = tensordict.get(k.annotated)  # [N]
        preference = tensordict.get(k.preference).to(observation.dtype)

        rewards = self.reward_model.member_rewards(observation, action)  # [E, N, 2, T]
        returns = rewards.sum(-1)
        logits = bradley_terry_logits(returns[..., 0], returns[..., 1])  # [E, N]
        loss_preference = preference_loss(logits, preference)
        zero = loss_preference.new_zeros(())
        out = {
            "loss_preference": loss_preference,
            "loss_annotation": zero,
            "loss_structural": zero,
            "preference_accuracy": preference_accuracy(logits, preference),
        }
        if self.annotation_coef > 0 and self.explanation == "contribution" and annotated.any():
            out["loss_annotation"] = self.annotation_coef * contribution_annotation_loss(
                rewards[:, annotated], marks[annotated], preference[annotated], label_smoothing=self.label_smoothing
            )
        if self._computes_saliency:
            out.update(self._saliency_terms(observation, action, marks, annotated))
        return TensorDict(out, batch_size=[])

    def _saliency_terms(
        self, observation: torch.Tensor, action: torch.Tensor, marks: torch.Tensor, annotated: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The saliency-based loss terms and diagnostics, over the pairs they cover.

        Those are the annotated pairs, or every pair for the structural term with
        ``structural_scope="all"``. The diagnostics are NaN for a batch without a
        covered pair, so that the output keys do not depend on the batch.
        """
        covered = annotated
        if self.structural_coef > 0 and self.structural_scope == "all":
            covered = torch.ones_like(annotated)
        if not covered.any():
            nan = torch.full((), float("nan"), dtype=observation.dtype, device=observation.device)
            return {"saliency_mean": nan, "saliency_marked_share": nan.clone()}
        xi = self.saliency_map(observation[covered], action[covered])  # [E, N_covered, 2, T]
        marked, covered_marks = annotated[covered], marks[covered]
        out = {}
        if self.annotation_coef > 0 and self.explanation == "saliency" and marked.any():
            out["loss_annotation"] = self.annotation_coef * saliency_annotation_loss(
                xi[:, marked],
                covered_marks[marked],
                label_smoothing=self.label_smoothing,
                standardize=self.logits == "standardized",
            )
        if self.structural_coef > 0:
            out["loss_structural"] = self.structural_coef * structural_loss(xi)
        with torch.no_grad():
            out["saliency_mean"] = xi.mean()
            out["saliency_marked_share"] = saliency_marked_share(xi, covered_marks)
        return out
