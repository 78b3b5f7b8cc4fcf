"""Query selection: which segment pairs to show the trainer."""

from torchrl_annopref.queries.selection import (
    SELECTION_METHODS,
    disagreement_scores,
    entropy_scores,
    member_preference_logits,
    predictive_entropy_scores,
    sample_queries,
    select_indices,
    select_queries,
)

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
