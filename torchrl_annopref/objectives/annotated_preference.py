"""The reward-model loss of annotated PEBBLE: Bradley–Terry + explanation terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from torchrl_annopref.reward.ensemble import RewardModelEnsemble
from torchrl_annopref.saliency import SALIENCY_METHODS, segment_saliency

LOGIT_MODES = ("raw", "standardized")
STRUCTURAL_SCOPES = ("annotated", "all")
EXPLANATION_MODES = ("saliency", "contribution")


class AnnotatedPreferenceLoss(LossModule):
    """L_total = L_preference + α1 · L_annotation + α2 · L_structural, averaged over members.

    For member m, segment σ of T steps and x_t = concat(s_t, a_t):

    - R_m(σ) = Σ_t r_m(x_t); P_m(σ1 ≻ σ0) = sigmoid(R_m(σ1) − R_m(σ0)).
    - L_preference: soft cross-entropy between the label y = P(σ1 ≻ σ0) and
      P_m, averaged over pairs (the PEBBLE / B-Pref reward loss).
    - ξ_m(σ)_t: per-step saliency of r_m (SmoothGrad by default, see
      :mod:`torchrl_annopref.saliency`).
    - L_annotation = (1/2N) Σ_{annotated pairs, both segments} Σ_t BCE(sigmoid(logit_t), ẽ_t)
      with ẽ = e(1 − ε) + ε/2 (label smoothing ε) and logit = ξ (``"raw"``, the
      paper) or ξ standardised over the segment's steps (``"standardized"``).
    - L_structural = (1/2N) Σ_{annotated pairs, both segments} ‖ξ(σ)‖₁.

    With ``explanation="contribution"`` the annotation term reads the marks
    against the reward itself instead of its saliency: each step's learned
    reward, centred on the pair's mean and signed towards the preferred segment
    (its magnitude for a 0.5 label), standardised over the segment's steps, is
    the logit that the step was marked. The marks then ask the steps they point
    at to carry the preference, in the very sum the Bradley–Terry model compares.

    N counts the annotated pairs of the batch; queries without explanations
    contribute to the preference term only, unless ``structural_scope="all"``,
    which puts every pair of the batch in the structural term (it needs no
    marks: the structural-only control is ``annotation_coef=0`` with it). With
    both coefficients 0 no saliency is computed and the loss is exactly the
    PEBBLE loss.

    Reads a batch ``[N]`` of :class:`~torchrl_annopref.PreferenceBuffer`
    queries: ``(segment_i, observation)`` ``[N, T, obs]``, ``(segment_i,
    action)`` ``[N, T, act]``, ``(segment_i, explanation)`` ``[N, T]`` bool,
    ``annotated`` ``[N]`` bool and ``preference`` ``[N]``. Key names can be
    changed with :meth:`set_keys`.

    Returns a TensorDict with ``loss_preference``, ``loss_annotation`` and
    ``loss_structural`` (already weighted: their sum is L_total) and detached
    diagnostics: ``preference_accuracy`` (members' agreement with the
    non-tied labels; NaN if all are ties) and, when saliency is computed,
    ``saliency_mean`` (mean ξ_t) and ``saliency_marked_share`` (the share of
    saliency mass that falls on marked steps).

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
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys; change them with :meth:`set_keys`.

        Attributes:
            segment_0, segment_1: roots of the two segments of a query.
            observation, action, explanation: entries inside each segment root.
            annotated: whether a query carries explanations, ``[N]`` bool.
            preference: P(segment_1 ≻ segment_0), ``[N]``.
        """

        segment_0: NestedKey = "segment_0"
        segment_1: NestedKey = "segment_1"
        observation: NestedKey = "observation"
        action: NestedKey = "action"
        explanation: NestedKey = "explanation"
        annotated: NestedKey = "annotated"
        preference: NestedKey = "preference"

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
    ):
        super().__init__()
        if saliency not in SALIENCY_METHODS:
            raise ValueError(f"saliency={saliency!r} is not one of {SALIENCY_METHODS}.")
        if logits not in LOGIT_MODES:
            raise ValueError(f"logits={logits!r} is not one of {LOGIT_MODES}.")
        if explanation not in EXPLANATION_MODES:
            raise ValueError(f"explanation={explanation!r} is not one of {EXPLANATION_MODES}.")
        if structural_scope not in STRUCTURAL_SCOPES:
            raise ValueError(f"structural_scope={structural_scope!r} is not one of {STRUCTURAL_SCOPES}.")
        for name, value in (("annotation_coef", annotation_coef), ("structural_coef", structural_coef)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}.")
        if not 0 <= label_smoothing <= 1:
            raise ValueError(f"label_smoothing must be in [0, 1], got {label_smoothing}.")
        self.reward_model = reward_model
        self.annotation_coef = float(annotation_coef)
        self.structural_coef = float(structural_coef)
        self.label_smoothing = float(label_smoothing)
        self.saliency = saliency
        self.logits = logits
        self.structural_scope = structural_scope
        self.explanation = explanation
        self.generator = generator
        saliency_options = {
            "smoothgrad": {"samples": smoothgrad_samples, "noise": smoothgrad_noise},
            "gradient": {},
            "integrated_gradients": {"steps": ig_steps},
        }
        self._saliency_options = saliency_options[saliency]

    @property
    def functional(self) -> bool:
        # The ensemble is trained in place and shared with RewardModelTransform.
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        segment_keys = [
            (seg, leaf) if isinstance(seg, str) else (*seg, leaf)
            for seg in (k.segment_0, k.segment_1)
            for leaf in (k.observation, k.action, k.explanation)
        ]
        return [*segment_keys, k.annotated, k.preference]

    @in_keys.setter
    def in_keys(self, value):
        pass  # derived from tensor_keys

    out_keys = ["loss_preference", "loss_annotation", "loss_structural", "preference_accuracy"]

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

    @staticmethod
    def _standardized(x: torch.Tensor) -> torch.Tensor:
        """``x`` standardised over its last (step) dimension."""
        return (x - x.mean(-1, keepdim=True)) / (x.std(-1, keepdim=True, correction=0) + 1e-6)

    def _mark_bce(self, logits: torch.Tensor, marks: torch.Tensor) -> torch.Tensor:
        """Σ_t BCE(sigmoid(logit_t), smoothed mark_t), averaged over members and segments."""
        target = marks * (1 - self.label_smoothing) + self.label_smoothing / 2
        bce = F.binary_cross_entropy_with_logits(logits, target.expand_as(logits), reduction="none")
        return bce.sum(-1).mean()

    @staticmethod
    def _contributions(rewards: torch.Tensor, preference: torch.Tensor) -> torch.Tensor:
        """Per-step rewards ``[E, N, 2, T]`` centred on the pair's mean, signed towards the label."""
        centred = rewards - rewards.mean((-2, -1), keepdim=True)
        toward = torch.stack([1 - 2 * preference, 2 * preference - 1], -1)[..., None]  # [N, 2, 1]
        return torch.where((preference == 0.5)[:, None, None], centred.abs(), centred * toward)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        observation = self._pair(tensordict, k.observation)  # [N, 2, T, obs]
        action = self._pair(tensordict, k.action)
        preference = tensordict.get(k.preference).to(observation.dtype)  # [N]

        rewards = self.reward_model.member_rewards(observation, action)  # [E, N, 2, T]
        returns = rewards.sum(-1)
        logits = returns[..., 1] - returns[..., 0]  # [E, N]
        loss_preference = F.binary_cross_entropy_with_logits(logits, preference.expand_as(logits))

        decisive = preference != 0.5
        with torch.no_grad():
            correct = (logits[:, decisive] > 0) == (preference[decisive] > 0.5)
            accuracy = correct.float().mean() if decisive.any() else torch.tensor(float("nan"))

        zero = loss_preference.new_zeros(())
        out = {
            "loss_preference": loss_preference,
            "loss_annotation": zero,
            "loss_structural": zero,
            "preference_accuracy": accuracy,
        }
        annotated = tensordict.get(k.annotated)
        marks = self._pair(tensordict, k.explanation).to(rewards.dtype)  # [N, 2, T]
        if self.annotation_coef > 0 and self.explanation == "contribution" and annotated.any():
            contributions = self._contributions(rewards[:, annotated], preference[annotated])
            out["loss_annotation"] = self.annotation_coef * self._mark_bce(
                self._standardized(contributions), marks[annotated]
            )
        annotate_saliency = self.annotation_coef > 0 and self.explanation == "saliency"
        scope = annotated
        if self.structural_coef > 0 and self.structural_scope == "all":
            scope = torch.ones_like(annotated)
        if (annotate_saliency or self.structural_coef > 0) and scope.any():
            index = scope.nonzero().squeeze(-1)
            xi = self.saliency_map(observation[index], action[index])  # [E, Ns, 2, T]
            marked, scope_marks = annotated[index], marks[index]
            if annotate_saliency and marked.any():
                xi_marked = xi[:, marked]
                explanation_logits = xi_marked if self.logits == "raw" else self._standardized(xi_marked)
                out["loss_annotation"] = self.annotation_coef * self._mark_bce(
                    explanation_logits, scope_marks[marked]
                )
            if self.structural_coef > 0:
                out["loss_structural"] = self.structural_coef * xi.sum(-1).mean()
            with torch.no_grad():
                out["saliency_mean"] = xi.mean()
                out["saliency_marked_share"] = (xi * scope_marks).sum() / xi.sum().clamp_min(1e-12)
        return TensorDict(out, batch_size=[])
