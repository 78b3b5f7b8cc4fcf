"""Aggregate scores over runs and tasks with stratified-bootstrap intervals (rliable's method).

Scores are arrays ``[runs, tasks]`` of normalised scores (one number per run and task, e.g. the
mean normalised eval return over training). Following Agarwal et al. (2021), "Deep RL at the
edge of the statistical precipice": point estimates pool all runs and tasks; intervals come from
a *stratified* bootstrap that resamples runs with replacement independently within each task;
the interval is the percentile interval of the bootstrap distribution.

rliable 1.2.0 does not work under numpy 2 (its arch dependency fails to import or rejects its
random_state argument), so this is a small numpy implementation
of the same estimators, tested against closed forms and a brute-force bootstrap.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from torchrl_annopref._utils import check_int, check_number


def _as_scores(scores) -> np.ndarray:
    scores = np.asarray(scores, dtype=float)
    if scores.ndim == 1:
        scores = scores[:, None]
    if scores.ndim != 2 or scores.shape[0] < 1 or scores.shape[1] < 1:
        raise ValueError(f"scores must be [runs, tasks] (or [runs]), got shape {scores.shape}.")
    if not np.isfinite(scores).all():
        raise ValueError("scores contain NaN or inf.")
    return scores


def mean(scores) -> float:
    """Mean over all runs and tasks."""
    return float(_as_scores(scores).mean())


def median(scores) -> float:
    """Median over tasks of the per-task mean score (rliable's definition)."""
    return float(np.median(_as_scores(scores).mean(0)))


def iqm(scores) -> float:
    """Interquartile mean: the mean of the pooled run×task scores with ⌊n/4⌋ cut from each end.

    The same trimming as ``scipy.stats.trim_mean(x, 0.25)``, which rliable uses.
    """
    x = np.sort(_as_scores(scores).ravel())
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def optimality_gap(scores, gamma: float = 1.0) -> float:
    """Mean of max(gamma − score, 0): how far runs fall short of the target score ``gamma``."""
    return float(np.maximum(gamma - _as_scores(scores), 0).mean())


#: The aggregates by name (what ``aggregate_with_ci``'s ``aggregates`` take).
AGGREGATES: dict[str, Callable[[np.ndarray], float]] = {
    "mean": mean,
    "median": median,
    "iqm": iqm,
    "optimality_gap": optimality_gap,
}


def stratified_bootstrap_indices(runs: int, tasks: int, reps: int, rng: np.random.Generator) -> np.ndarray:
    """Run indices ``[reps, runs, tasks]``: each task's runs resampled independently with replacement."""
    return rng.integers(0, runs, size=(reps, runs, tasks))


def bootstrap_ci(
    statistic: Callable[..., float],
    *score_arrays,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int | None = 0,
) -> tuple[float, float, float]:
    """Point estimate and percentile stratified-bootstrap interval of ``statistic(*score_arrays)``.

    Each array is ``[runs, tasks]`` and resampled independently (two methods' runs are not
    paired). Returns ``(estimate, low, high)``.
    """
    check_number("confidence", confidence, 0, 1, low_open=True, high_open=True)
    check_int("reps", reps)
    arrays = [_as_scores(a) for a in score_arrays]
    rng = np.random.default_rng(seed)
    task_index = [np.arange(a.shape[1])[None, :] for a in arrays]
    draws = [stratified_bootstrap_indices(a.shape[0], a.shape[1], reps, rng) for a in arrays]
    values = np.array(
        [statistic(*(a[d[r], t] for a, d, t in zip(arrays, draws, task_index))) for r in range(reps)]
    )
    alpha = (1 - confidence) / 2
    low, high = np.quantile(values, [alpha, 1 - alpha])
    return float(statistic(*arrays)), float(low), float(high)


def aggregate_with_ci(scores, *, reps: int = 2000, confidence: float = 0.95, seed: int | None = 0) -> dict:
    """``{name: (estimate, low, high)}`` for mean, median, IQM and optimality gap."""
    return {
        name: bootstrap_ci(fn, scores, reps=reps, confidence=confidence, seed=seed)
        for name, fn in AGGREGATES.items()
    }


def probability_of_improvement(x, y) -> float:
    """P(X > Y) averaged over tasks, ties counted half (the Mann–Whitney U statistic / (n·m)).

    ``x`` ``[runs_x, tasks]`` and ``y`` ``[runs_y, tasks]`` are two methods' scores on the same tasks.
    """
    x, y = _as_scores(x), _as_scores(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y must cover the same tasks, got {x.shape[1]} and {y.shape[1]}.")
    greater = (x[:, None, :] > y[None, :, :]).mean((0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean((0, 1))
    return float((greater + 0.5 * ties).mean())


def performance_profile(scores, thresholds) -> np.ndarray:
    """Fraction of runs whose score exceeds each threshold, averaged over tasks: ``[len(thresholds)]``."""
    scores = _as_scores(scores)
    thresholds = np.asarray(thresholds, dtype=float)
    return (scores[None, :, :] > thresholds[:, None, None]).mean((1, 2))
