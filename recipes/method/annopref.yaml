# @package _global_
# Annotated PEBBLE: the preferences, the marks and the loss's annotation and structural terms at
# config.yaml's coefficients (reward.annotation_coef, reward.structural_coef) and oracle (feedback.oracle).
method: annopref
