"""Statistics for reporting RL results (rliable's estimators on numpy)."""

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
    "iqm",
    "mean",
    "median",
    "optimality_gap",
    "performance_profile",
    "probability_of_improvement",
    "stratified_bootstrap_indices",
]
