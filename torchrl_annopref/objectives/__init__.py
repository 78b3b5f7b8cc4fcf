from torchrl_annopref.objectives.annotated_preference import (
    LOGIT_MODES,
    STRUCTURAL_SCOPES,
    AnnotatedPreferenceLoss,
)

__all__ = ["LOGIT_MODES", "STRUCTURAL_SCOPES", "AnnotatedPreferenceLoss"]
