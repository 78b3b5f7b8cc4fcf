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
    exchange_rate,
    iqm,
    mean,
    median,
    minimal_detectable_difference,
    optimality_gap,
    paired_t_interval,
    paired_win_rate,
    performance_profile,
    pooled_sd,
    probability_of_improvement,
    stratified_bootstrap_indices,
)

__all__ = [
    "AGGREGATES",
    "aggregate_with_ci",
    "bootstrap_ci",
    "exchange_rate",
    "held_out_pairs",
    "iqm",
    "mean",
    "median",
    "minimal_detectable_difference",
    "optimality_gap",
    "paired_t_interval",
    "paired_win_rate",
    "performance_profile",
    "pooled_sd",
    "probability_of_improvement",
    "recent_transitions",
    "reward_quality",
    "step_correlations",
    "stratified_bootstrap_indices",
]
