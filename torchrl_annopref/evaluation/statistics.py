"""Aggregate scores over runs and tasks with stratified-bootstrap intervals (rliable's method).

Scores are arrays ``[runs, tasks]`` of normalised scores (one number per run and task, e.g. the
mean normalised eval return over training). Following Agarwal et al. (2021), "Deep RL at the
edge of the statistical precipice": point estimates pool all runs and tasks; intervals come from
a *stratified* bootstrap that resamples runs with replacement independently within each task;
the interval is the percentile interval of the bootstrap distribution.

rliable 1.2.0 does not work under numpy 2 (its arch dependency fails to import or rejects its
random_state argument), so this is a small numpy implementation
of the same estimators, tested against closed forms and a brute-force bootstrap.

For comparisons paired by seed (two methods run on the same seeds), :func:`paired_t_interval`,
:func:`minimal_detectable_difference` and :func:`paired_win_rate` say what a handful of seeds can
resolve, and :func:`exchange_rate` reads how many plain labels a marked one is worth; the t-based
ones use scipy's t and noncentral t distributions.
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
    paired: bool = False,
) -> tuple[float, float, float]:
    """Point estimate and percentile stratified-bootstrap interval of ``statistic(*score_arrays)``.

    Each array is ``[runs, tasks]`` and resampled independently (two methods' runs are not
    paired); ``paired=True``: the arrays share their runs (row ``i`` of every array is seed ``i``),
    have one shape, and each replicate draws the same rows of all of them. Returns
    ``(estimate, low, high)``.
    """
    check_number("confidence", confidence, 0, 1, low_open=True, high_open=True)
    check_int("reps", reps)
    arrays = [_as_scores(a) for a in score_arrays]
    if paired and len({a.shape for a in arrays}) > 1:
        raise ValueError(f"paired arrays must have one shape [runs, tasks], got {[a.shape for a in arrays]}.")
    rng = np.random.default_rng(seed)
    task_index = [np.arange(a.shape[1])[None, :] for a in arrays]
    if paired:
        draws = [stratified_bootstrap_indices(arrays[0].shape[0], arrays[0].shape[1], reps, rng)] * len(arrays)
    else:
        draws = [stratified_bootstrap_indices(a.shape[0], a.shape[1], reps, rng) for a in arrays]
    values = np.array([statistic(*(a[d[r], t] for a, d, t in zip(arrays, draws, task_index))) for r in range(reps)])
    alpha = (1 - confidence) / 2
    low, high = np.quantile(values, [alpha, 1 - alpha])
    return float(statistic(*arrays)), float(low), float(high)


def mean_ci(
    columns, *, reps: int = 2000, confidence: float = 0.95, seed: int | None = 0
) -> tuple[float, float, float] | None:
    """The mean over seeds and tasks of per-task values, with its stratified-bootstrap interval.

    ``columns`` holds one sequence per task of its values over seeds, in seed order; the counts may
    differ: every task gives its first ``n`` values, ``n`` the smallest count, so that the scores are
    ``[n, tasks]`` as :func:`bootstrap_ci` (with :func:`mean`) takes them. Returns ``(estimate, low,
    high)``; with one seed the mean and NaN bounds (one value has no interval); ``None`` where a task
    has no value.

    Examples:
        >>> est, low, high = mean_ci([[0.2, 0.4, 0.3], [0.5, 0.7]])  # two seeds of each task are used
        >>> round(est, 3), low <= est <= high
        (0.45, True)
        >>> mean_ci([[0.2], [0.6, 0.8]])  # one seed: the mean, no interval
        (0.4, nan, nan)
        >>> mean_ci([[], [0.5]]) is None
        True
    """
    n = min(len(c) for c in columns)
    if n == 0:
        return None
    if n == 1:
        return float(np.mean([c[0] for c in columns])), float("nan"), float("nan")
    scores = np.array([list(c)[:n] for c in columns], dtype=float).T
    return bootstrap_ci(mean, scores, reps=reps, confidence=confidence, seed=seed)


def ratio_of_means_ci(
    pairs, *, reps: int = 2000, confidence: float = 0.95, seed: int | None = 0
) -> tuple[float, float, float] | None:
    """The mean over tasks of ``mean(x) / mean(y)``, with a paired stratified-bootstrap interval over seeds.

    ``pairs`` holds one ``(x, y)`` per task: the two values of each seed, ``x[i]`` and ``y[i]`` from seed
    ``i`` (e.g. a condition's score and a reference's); every task gives its first ``n`` seeds, ``n``
    the smallest count, and each replicate draws the same seeds of ``x`` and ``y`` (``paired=True``).
    Returns ``(estimate, low, high)``; with one seed the ratio and NaN bounds; ``None`` without a seed.

    Examples:
        >>> est, low, high = ratio_of_means_ci([([0.4, 0.6, 0.5], [0.8, 1.0, 1.2])])
        >>> round(est, 3), low <= est <= high
        (0.5, True)
        >>> ratio_of_means_ci([([0.3], [0.6]), ([0.2, 0.9], [0.4, 0.5])])  # one seed of the first task
        (0.5, nan, nan)
    """
    n = min(len(x) for x, _ in pairs)
    if n == 0:
        return None
    x, y = (np.array([list(p[i])[:n] for p in pairs], dtype=float).T for i in (0, 1))

    def share(a: np.ndarray, b: np.ndarray) -> float:
        return float((a.mean(0) / b.mean(0)).mean())

    if n == 1:
        return share(x, y), float("nan"), float("nan")
    return bootstrap_ci(share, x, y, reps=reps, confidence=confidence, seed=seed, paired=True)


def aggregate_with_ci(scores, *, reps: int = 2000, confidence: float = 0.95, seed: int | None = 0) -> dict:
    """``{name: (estimate, low, high)}`` for mean, median, IQM and optimality gap."""
    return {
        name: bootstrap_ci(fn, scores, reps=reps, confidence=confidence, seed=seed) for name, fn in AGGREGATES.items()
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


# -- paired comparisons: what a handful of seeds can resolve --------------------------------------
def _t_quantile(q: float, df: float) -> float:
    try:
        from scipy import stats
    except ImportError as err:  # scipy is in the recipes and dev extras
        raise ImportError("the t-interval and the detectable difference need scipy: pip install scipy") from err
    return float(stats.t.ppf(q, df))


def paired_t_interval(differences, confidence: float = 0.95) -> tuple[float, float, float]:
    """Mean of paired differences ``[runs, tasks]`` (or ``[runs]``) and its Student-t interval.

    With one task, the classic paired t-interval: mean ± t_{n-1} · sd / sqrt(n). With several, tasks
    are strata with the same number of runs: the estimate is the mean over all differences, its
    standard error ``s_p / sqrt(runs · tasks)`` with ``s_p`` the within-task standard deviation pooled
    over tasks, and ``tasks · (runs − 1)`` degrees of freedom. Returns ``(estimate, low, high)``;
    needs at least two runs.

    Examples:
        >>> est, low, high = paired_t_interval([0.1, 0.3, 0.2, 0.4])
        >>> round(est, 3), round(low, 3), round(high, 3)
        (0.25, 0.045, 0.455)
    """
    check_number("confidence", confidence, 0, 1, low_open=True, high_open=True)
    d = _as_scores(differences)
    runs, tasks = d.shape
    if runs < 2:
        raise ValueError(f"a t-interval needs at least 2 runs per task, got {runs}.")
    sd = pooled_sd(d)
    half = _t_quantile(0.5 + confidence / 2, tasks * (runs - 1)) * sd / np.sqrt(runs * tasks)
    estimate = float(d.mean())
    return estimate, float(estimate - half), float(estimate + half)


def pooled_sd(differences) -> float:
    """The within-task standard deviation of ``differences`` ``[runs, tasks]`` pooled over tasks
    (``sqrt`` of the mean of the per-task variances, ``ddof=1``); with one task, the sample SD."""
    d = _as_scores(differences)
    if d.shape[0] < 2:
        raise ValueError(f"a standard deviation needs at least 2 runs per task, got {d.shape[0]}.")
    return float(np.sqrt(d.var(0, ddof=1).mean()))


def minimal_detectable_difference(
    sd: float, runs: int, tasks: int = 1, *, power: float = 0.8, alpha: float = 0.05
) -> float:
    """The smallest true mean difference a two-sided paired t-test of level ``alpha`` detects with
    probability ``power``, given paired differences of standard deviation ``sd``, ``runs`` seeds per task
    and ``tasks`` tasks (:func:`paired_t_interval`'s test: ``tasks · (runs − 1)`` degrees of freedom).

    Solved exactly on the noncentral t distribution: the power at a true difference δ is
    ``P(|T| > t_{1−α/2})`` for T noncentral t with noncentrality δ · sqrt(runs · tasks) / sd. For many runs
    it tends to the normal approximation (z_{1−α/2} + z_{power}) · sd / sqrt(runs · tasks), 2.80 · sd / sqrt(n)
    at the defaults; with few it is larger (the t-quantile and the estimated SD).

    Examples:
        >>> round(minimal_detectable_difference(0.1, 5), 3)
        0.168
        >>> round(minimal_detectable_difference(0.1, 500), 4)  # near 2.80 * 0.1 / sqrt(500) = 0.0125
        0.0126
    """
    check_number("sd", sd, 0, low_open=True)
    check_int("runs", runs, low=2)
    check_int("tasks", tasks)
    check_number("power", power, 0, 1, low_open=True, high_open=True)
    check_number("alpha", alpha, 0, 1, low_open=True, high_open=True)
    from scipy import optimize, stats  # _t_quantile names the missing package

    df, n = tasks * (runs - 1), runs * tasks
    critical = _t_quantile(1 - alpha / 2, df)

    def shortfall(delta: float) -> float:
        nc = delta * np.sqrt(n) / sd
        # the far tail's probability, NaN in scipy once it underflows, is then 0
        return stats.nct.sf(critical, df, nc) + np.nan_to_num(stats.nct.cdf(-critical, df, nc)) - power

    high = 3 * sd / np.sqrt(n)  # above the normal approximation's 2.8 sd / sqrt(n)
    while shortfall(high) < 0:
        high *= 2
    return float(optimize.brentq(shortfall, 0.0, high, xtol=1e-12 * sd))


def paired_win_rate(differences) -> float:
    """The paired probability of improvement: the share of paired runs whose difference is above 0
    (ties counting one half), averaged over tasks. ``differences`` ``[runs, tasks]``.

    Unlike :func:`probability_of_improvement` (every run of one method against every run of the
    other, unpaired), it compares each seed with its own pair.

    Examples:
        >>> paired_win_rate([0.2, -0.1, 0.0, 0.3])
        0.625
    """
    d = _as_scores(differences)
    return float(((d > 0) + 0.5 * (d == 0)).mean(0).mean())


def exchange_rate(marked, plain_low, plain_high, *, marked_labels: int, low_labels: int, high_labels: int) -> float:
    """How many plain labels one marked label is worth, read from a quality measure.

    ``marked``, ``plain_low`` and ``plain_high`` are the measure's values ``[runs, tasks]`` with
    ``marked_labels`` marked labels and ``low_labels`` / ``high_labels`` plain ones. The plain quality
    is interpolated linearly in log2(labels) between its two budgets (extrapolated beyond them) to
    the number of plain labels n that reach the marked mean; returns ``n / marked_labels`` (NaN when
    the plain quality does not rise from ``low_labels`` to ``high_labels``: no rate can be read).

    Examples:
        >>> exchange_rate([[0.7]], [[0.5]], [[0.6]], marked_labels=50, low_labels=100, high_labels=200)
        8.0
    """
    for name, value in (("marked_labels", marked_labels), ("low_labels", low_labels), ("high_labels", high_labels)):
        check_int(name, value)
    if high_labels <= low_labels:
        raise ValueError(f"high_labels must exceed low_labels, got {high_labels} and {low_labels}.")
    q, low, high = (float(_as_scores(a).mean()) for a in (marked, plain_low, plain_high))
    if high <= low:
        return float("nan")
    return float(low_labels * (high_labels / low_labels) ** ((q - low) / (high - low)) / marked_labels)
