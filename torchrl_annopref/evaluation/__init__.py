"""Evaluation: statistics for reporting RL results (rliable's estimators on numpy), the cells of the benchmarks'
tables and the learned reward's quality."""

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
    mean_ci,
    median,
    minimal_detectable_difference,
    optimality_gap,
    paired_t_interval,
    paired_win_rate,
    performance_profile,
    pooled_sd,
    probability_of_improvement,
    ratio_of_means_ci,
    stratified_bootstrap_indices,
)
from torchrl_annopref.evaluation.tables import by_seed, counted, format_ci, paired_by_seed, verdict

__all__ = [
    "AGGREGATES",
    "aggregate_with_ci",
    "bootstrap_ci",
    "by_seed",
    "counted",
    "exchange_rate",
    "format_ci",
    "held_out_pairs",
    "iqm",
    "mean",
    "mean_ci",
    "median",
    "minimal_detectable_difference",
    "optimality_gap",
    "paired_by_seed",
    "paired_t_interval",
    "paired_win_rate",
    "performance_profile",
    "pooled_sd",
    "probability_of_improvement",
    "ratio_of_means_ci",
    "recent_transitions",
    "reward_quality",
    "step_correlations",
    "stratified_bootstrap_indices",
    "verdict",
]
