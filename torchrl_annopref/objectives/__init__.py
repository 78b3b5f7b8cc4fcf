from torchrl_annopref.objectives.annotated_preference import LOGIT_MODES, AnnotatedPreferenceLoss

__all__ = ["LOGIT_MODES", "AnnotatedPreferenceLoss"]
