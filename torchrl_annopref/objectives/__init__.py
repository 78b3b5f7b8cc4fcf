from torchrl_annopref.objectives.annotated_preference import (
    EXPLANATION_MODES,
    LOGIT_MODES,
    STRUCTURAL_SCOPES,
    AnnotatedPreferenceLoss,
)

__all__ = ["EXPLANATION_MODES", "LOGIT_MODES", "STRUCTURAL_SCOPES", "AnnotatedPreferenceLoss"]
