"""Evaluation: statistics for reporting RL results (rliable's estimators on numpy) and the learned reward's quality."""

from torchrl_annopref.evaluation.reward_quality import (
    held_out_pairs,
    recent_transitions,
    reward_quality,
    step_correlations,
)
from torchrl_annopref.evaluation.statistics import (
    AGGREGATES,
    aggregate_with_ci,
    bootstrap_ci,
    iqm,
    mean,
    median,
    optimality_gap,
    performance_profile,
    probability_of_improvement,
    stratified_bootstrap_indices,
)

__all__ = [
    "AGGREGATES",
    "aggregate_with_ci",
    "bootstrap_ci",
    "held_out_pairs",
    "iqm",
    "mean",
    "median",
    "optimality_gap",
    "performance_profile",
    "probability_of_improvement",
    "recent_transitions",
    "reward_quality",
    "step_correlations",
    "stratified_bootstrap_indices",
]
