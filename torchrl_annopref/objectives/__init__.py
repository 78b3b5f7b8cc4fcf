from torchrl_annopref.objectives.annotated_preference import (
    EXPLANATION_MODES,
    LOGIT_MODES,
    STRUCTURAL_SCOPES,
    AnnotatedPreferenceLoss,
)
from torchrl_annopref.objectives.functional import (
    bradley_terry_logits,
    bradley_terry_probability,
    contribution_annotation_loss,
    mark_cross_entropy,
    preference_accuracy,
    preference_loss,
    saliency_annotation_loss,
    saliency_marked_share,
    standardize_steps,
    step_contributions,
    structural_loss,
)

__all__ = [
    "EXPLANATION_MODES",
    "LOGIT_MODES",
    "STRUCTURAL_SCOPES",
    "AnnotatedPreferenceLoss",
    "bradley_terry_logits",
    "bradley_terry_probability",
    "contribution_annotation_loss",
    "mark_cross_entropy",
    "preference_accuracy",
    "preference_loss",
    "saliency_annotation_loss",
    "saliency_marked_share",
    "standardize_steps",
    "step_contributions",
    "structural_loss",
]
