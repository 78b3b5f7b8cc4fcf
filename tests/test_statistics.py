import re

import numpy as np
import pytest
from scipy import stats

from torchrl_annopref.evaluation import (
    aggregate_with_ci,
    bootstrap_ci,
    by_seed,
    counted,
    format_ci,
    iqm,
    mean,
    mean_ci,
    median,
    optimality_gap,
    paired_by_seed,
    performance_profile,
    probability_of_improvement,
    ratio_of_means_ci,
    verdict,
)


def test_point_estimates_against_closed_forms():
    scores = np.array([[0.1, 0.9], [0.4, 0.5], [0.7, 1.2], [0.2, 0.3]])  # [runs=4, tasks=2]
    assert mean(scores) == pytest.approx(scores.mean())
    assert median(scores) == pytest.approx(np.median([0.35, 0.725]))
    # pooled and sorted: .1 .2 .3 .4 | .5 .7 .9 1.2 -> middle four .3 .4 .5 .7
    assert iqm(scores) == pytest.approx((0.3 + 0.4 + 0.5 + 0.7) / 4)
    assert optimality_gap(scores) == pytest.approx(np.mean([0.9, 0.1, 0.6, 0.5, 0.3, 0.0, 0.8, 0.7]))
    rng = np.random.default_rng(0)
    for n in (7, 10, 13):
        x = rng.normal(size=(n, 3))
        assert iqm(x) == pytest.approx(stats.trim_mean(x.ravel(), 0.25))


def test_probability_of_improvement_equals_brute_force_and_mann_whitney():
    rng = np.random.default_rng(1)
    x, y = rng.integers(0, 5, size=(6, 3)).astype(float), rng.integers(0, 5, size=(4, 3)).astype(float)
    brute = np.mean([np.mean([(a > b) + 0.5 * (a == b) for a in x[:, t] for b in y[:, t]]) for t in range(3)])
    assert probability_of_improvement(x, y) == pytest.approx(brute)
    u = [stats.mannwhitneyu(x[:, t], y[:, t]).statistic / (6 * 4) for t in range(3)]
    assert probability_of_improvement(x, y) == pytest.approx(np.mean(u))
    assert probability_of_improvement(x, x) == pytest.approx(0.5)


def test_stratified_bootstrap_equals_a_brute_force_loop():
    rng = np.random.default_rng(2)
    scores = rng.uniform(size=(5, 3))
    estimate, low, high = bootstrap_ci(iqm, scores, reps=300, seed=7)
    # the same draws, written as a loop: per replicate, per task, resample that task's runs
    draw_rng = np.random.default_rng(7)
    index = draw_rng.integers(0, 5, size=(300, 5, 3))
    values = [iqm(np.stack([scores[index[r, :, t], t] for t in range(3)], 1)) for r in range(300)]
    assert estimate == pytest.approx(iqm(scores))
    assert (low, high) == pytest.approx(tuple(np.quantile(values, [0.025, 0.975])))


def test_two_methods_bootstrap_with_equal_run_counts_equals_a_brute_force_loop():
    # Two methods with the same number of runs: each method's runs are resampled with its own draws
    # (x's draws first, then y's, from one generator), not with shared (paired) indices, which equal
    # run counts would allow silently.
    rng = np.random.default_rng(4)
    x, y = rng.uniform(size=(5, 3)), rng.uniform(size=(5, 3)) + 0.1
    reps = 200

    def difference(a, b):
        return iqm(a) - iqm(b)

    for statistic in (difference, probability_of_improvement):
        estimate, low, high = bootstrap_ci(statistic, x, y, reps=reps, seed=11)
        draw_rng = np.random.default_rng(11)
        index_x = draw_rng.integers(0, 5, size=(reps, 5, 3))
        index_y = draw_rng.integers(0, 5, size=(reps, 5, 3))
        values, paired = [], []
        for r in range(reps):
            rx = np.stack([x[index_x[r, :, t], t] for t in range(3)], 1)
            ry = np.stack([y[index_y[r, :, t], t] for t in range(3)], 1)
            values.append(statistic(rx, ry))
            paired.append(statistic(rx, np.stack([y[index_x[r, :, t], t] for t in range(3)], 1)))
        assert estimate == pytest.approx(statistic(x, y))
        assert (low, high) == pytest.approx(tuple(np.quantile(values, [0.025, 0.975])))
        assert (low, high) != pytest.approx(tuple(np.quantile(paired, [0.025, 0.975])))


def test_bootstrap_interval_of_the_mean_matches_the_normal_interval():
    scores = np.random.default_rng(3).normal(loc=0.5, scale=0.1, size=(400, 1))
    estimate, low, high = bootstrap_ci(mean, scores, reps=2000, seed=0)
    half = 1.96 * scores.std(ddof=1) / np.sqrt(400)
    assert low == pytest.approx(estimate - half, abs=0.002)
    assert high == pytest.approx(estimate + half, abs=0.002)


def test_interval_covers_the_truth_at_the_stated_rate():
    rng = np.random.default_rng(4)
    covered = 0
    for trial in range(100):
        scores = rng.normal(loc=1.0, size=(30, 2))
        _, low, high = bootstrap_ci(mean, scores, reps=400, seed=trial)
        covered += low <= 1.0 <= high
    assert 87 <= covered <= 100  # 95 % nominal; binomial(100, .95) is >= 89 with probability > .98


def test_aggregates_and_profiles():
    scores = np.linspace(0, 1, 12).reshape(4, 3)
    out = aggregate_with_ci(scores, reps=200)
    assert set(out) == {"mean", "median", "iqm", "optimality_gap"}
    for estimate, low, high in out.values():
        assert low <= estimate <= high or np.isclose(low, estimate) or np.isclose(high, estimate)
    profile = performance_profile(scores, [-1, 0.5, 2])
    np.testing.assert_allclose(profile, [1.0, (scores > 0.5).mean(), 0.0])


def test_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        mean([[0.1, np.nan]])
    with pytest.raises(ValueError, match=r"\[runs, tasks\]"):
        mean(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(mean, np.zeros((3, 2)), confidence=1.5)


def test_performance_profile_counts_scores_strictly_above_the_threshold():
    # rliable's score distribution is P(score > tau): a score exactly at tau does not count.
    scores = np.array([[0.0, 0.5], [0.5, 1.0], [0.25, 0.5]])  # [runs=3, tasks=2]
    profile = performance_profile(scores, [0.0, 0.25, 0.5, 1.0])
    # per task, the share of runs strictly above tau, then the mean over the two tasks
    np.testing.assert_allclose(profile, [(2 / 3 + 1) / 2, (1 / 3 + 1) / 2, (0 + 1 / 3) / 2, 0.0])


def test_one_dimensional_scores_are_one_task_and_median_is_over_task_means():
    runs = np.array([0.2, 0.4, 0.9])
    assert mean(runs) == mean(runs[:, None]) == pytest.approx(0.5)
    assert iqm(runs) == iqm(runs[:, None])
    # three tasks whose means (0.1, 0.2, 0.9) have a median (0.2) unlike their mean (0.4)
    scores = np.array([[0.0, 0.1, 0.8], [0.2, 0.3, 1.0]])
    assert median(scores) == pytest.approx(0.2)


def test_missing_or_empty_scores_are_refused_by_name():
    with pytest.raises(ValueError, match=r"^scores contain NaN or inf\.$"):
        mean([[0.1, None]])  # a run that recorded nothing
    for shape in [(0, 3), (3, 0)]:
        with pytest.raises(
            ValueError, match=re.escape(f"scores must be [runs, tasks] (or [runs]), got shape {shape}.")
        ):
            iqm(np.zeros(shape))


def test_bootstrap_defaults_and_arguments_reach_every_aggregate():
    scores = np.random.default_rng(5).uniform(size=(6, 2))
    # the documented defaults: 2000 replicates, a 95 % interval, seed 0
    assert bootstrap_ci(iqm, scores) == bootstrap_ci(iqm, scores, reps=2000, confidence=0.95, seed=0)
    assert aggregate_with_ci(scores) == {
        name: bootstrap_ci(fn, scores, reps=2000, confidence=0.95, seed=0)
        for name, fn in [("mean", mean), ("median", median), ("iqm", iqm), ("optimality_gap", optimality_gap)]
    }
    custom = aggregate_with_ci(scores, reps=50, confidence=0.5, seed=3)
    assert custom["iqm"] == bootstrap_ci(iqm, scores, reps=50, confidence=0.5, seed=3)
    assert custom["iqm"] != bootstrap_ci(iqm, scores, reps=2000, confidence=0.5, seed=3)
    # a single replicate is allowed: the interval collapses onto that replicate's value
    _, low, high = bootstrap_ci(mean, scores, reps=1, seed=0)
    assert low == high


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"confidence": 0.0}, "confidence must be in (0, 1), got 0.0."),
        ({"confidence": 1.0}, "confidence must be in (0, 1), got 1.0."),
        ({"reps": 0}, "reps must be a positive int, got 0."),
    ],
)
def test_bootstrap_refuses_bad_settings_by_name(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        bootstrap_ci(mean, np.zeros((3, 2)), **kwargs)


# -- paired comparisons ------------------------------------------------------------------------
from torchrl_annopref.evaluation import (  # noqa: E402
    exchange_rate,
    minimal_detectable_difference,
    paired_t_interval,
    paired_win_rate,
    pooled_sd,
)


def test_paired_t_interval_is_scipys_for_one_task_and_the_stratified_regression_for_several():
    d = np.random.default_rng(6).normal(0.05, 0.1, size=7)
    estimate, low, high = paired_t_interval(d)
    ci = stats.ttest_1samp(d, 0).confidence_interval(0.95)
    assert (estimate, low, high) == pytest.approx((d.mean(), ci.low, ci.high), abs=1e-12)
    assert paired_t_interval(d, confidence=0.9)[2] < high
    # two tasks as strata: a least-squares fit with one mean per task, the estimate the mean of the task means
    d2 = np.random.default_rng(7).normal([0.0, 0.3], [0.05, 0.2], size=(6, 2))
    X = np.kron(np.ones((6, 1)), np.eye(2))  # rows (seed, task) in d2.ravel() order
    beta, rss, *_ = np.linalg.lstsq(X, d2.ravel(), rcond=None)
    sigma2 = rss[0] / (12 - 2)
    se = np.sqrt(sigma2 * (np.ones(2) / 2) @ np.linalg.inv(X.T @ X) @ (np.ones(2) / 2))
    half = stats.t.ppf(0.975, 10) * se
    assert paired_t_interval(d2) == pytest.approx((beta.mean(), beta.mean() - half, beta.mean() + half), abs=1e-12)
    assert pooled_sd(d2) == pytest.approx(np.sqrt(sigma2))
    with pytest.raises(ValueError, match="at least 2 runs per task, got 1"):
        paired_t_interval([[0.1, 0.2]])


def test_paired_t_interval_covers_the_truth_at_the_stated_rate_with_five_seeds():
    rng = np.random.default_rng(8)
    covered = sum(
        low <= 0.2 <= high for low, high in (paired_t_interval(rng.normal(0.2, 0.1, 5))[1:] for _ in range(2000))
    )
    assert 0.935 <= covered / 2000 <= 0.965  # 95 %: the t-interval is exact for normal differences


def test_the_minimal_detectable_difference_is_detected_at_the_stated_power():
    sd, n = 0.1, 5
    delta = minimal_detectable_difference(sd, n)
    rng = np.random.default_rng(9)
    rejected = np.mean([stats.ttest_1samp(rng.normal(delta, sd, n), 0).pvalue < 0.05 for _ in range(4000)])
    assert rejected == pytest.approx(0.8, abs=0.02)  # simulated power of the two-sided paired t-test
    normal = (stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * sd / np.sqrt(2000)
    assert minimal_detectable_difference(sd, 1000, 2) == pytest.approx(normal, rel=0.002)  # many runs: the normal form
    assert minimal_detectable_difference(sd, 5, 2) < delta < minimal_detectable_difference(sd, 3)
    assert minimal_detectable_difference(2 * sd, n) == pytest.approx(2 * delta)  # in units of the SD
    assert minimal_detectable_difference(sd, n, power=0.9) > delta
    with pytest.raises(ValueError, match="runs must be an int >= 2"):
        minimal_detectable_difference(sd, 1)


def test_paired_win_rate_counts_each_seed_against_its_own_pair():
    d = np.array([[0.1, -0.2], [0.0, 0.3], [-0.1, 0.4]])
    brute = np.mean([np.mean([(x > 0) + 0.5 * (x == 0) for x in d[:, t]]) for t in range(2)])
    assert paired_win_rate(d) == pytest.approx(brute) == pytest.approx((1.5 / 3 + 2 / 3) / 2)
    # a shift every seed shares: each seed wins against its pair, yet unpaired P(X > Y) stays far from 1
    y = np.array([0.1, 0.5, 0.9, 0.3, 0.7])
    assert paired_win_rate(y + 0.05 - y) == 1.0 and probability_of_improvement(y + 0.05, y) < 0.65


def test_exchange_rate_interpolates_in_log_labels_and_is_nan_without_a_rise():
    kw = {"marked_labels": 50, "low_labels": 100, "high_labels": 200}
    assert exchange_rate([[0.55]], [[0.5]], [[0.6]], **kw) == pytest.approx(100 * 2**0.5 / 50)
    assert exchange_rate([[0.5]], [[0.5]], [[0.6]], **kw) == pytest.approx(2.0)  # as good as 100 plain labels
    assert exchange_rate([[0.4]], [[0.5]], [[0.6]], **kw) == pytest.approx(1.0)  # extrapolated below: 50 plain labels
    marked = np.array([[0.5, 0.7], [0.6, 0.8]])  # [runs, tasks]: the means over everything are read
    assert exchange_rate(marked, [[0.5]], [[0.7]], **kw) == pytest.approx(100 * 2**0.75 / 50)
    assert np.isnan(exchange_rate([[0.5]], [[0.6]], [[0.6]], **kw))
    with pytest.raises(ValueError, match="high_labels must exceed low_labels"):
        exchange_rate([[0.5]], [[0.6]], [[0.6]], marked_labels=50, low_labels=100, high_labels=100)


def test_a_paired_bootstrap_draws_the_same_runs_of_every_array():
    rng = np.random.default_rng(10)
    a, b = rng.uniform(size=(5, 2)), rng.uniform(size=(5, 2))
    estimate, low, high = bootstrap_ci(lambda x, y: float((x - y).mean()), a, b, reps=300, seed=3, paired=True)
    index = np.random.default_rng(3).integers(0, 5, size=(300, 5, 2))
    values = [np.mean([a[index[r, :, t], t] - b[index[r, :, t], t] for t in range(2)]) for r in range(300)]
    assert estimate == pytest.approx((a - b).mean())
    assert (low, high) == pytest.approx(tuple(np.quantile(values, [0.025, 0.975])))
    # the same as the bootstrap of the differences themselves
    assert bootstrap_ci(lambda d: float(d.mean()), a - b, reps=300, seed=3) == pytest.approx((estimate, low, high))
    with pytest.raises(ValueError, match="paired arrays must have one shape"):
        bootstrap_ci(lambda x, y: 0.0, a, b[:4], paired=True)


# -- the benchmarks' cells: mean_ci, ratio_of_means_ci and the table helpers ------------------------------------
def test_mean_ci_is_the_stratified_bootstrap_of_the_first_seeds_every_task_has():
    columns = [[0.2, 0.5, 0.9, 0.4], [0.6, 0.1, 0.3]]  # 4 seeds of one task, 3 of the other
    est, low, high = mean_ci(columns, reps=500, seed=3)
    truncated = np.array([[0.2, 0.6], [0.5, 0.1], [0.9, 0.3]])  # [seeds, tasks], the first 3 of each
    assert est == pytest.approx(truncated.mean())
    # the interval by hand: each task's seeds resampled independently, the 2.5% and 97.5% quantiles of the means
    draws = np.random.default_rng(3).integers(0, 3, size=(500, 3, 2))
    means = truncated[draws, np.arange(2)[None, None, :]].mean(axis=(1, 2))
    assert (low, high) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))
    assert mean_ci([[0.2, 0.5, 0.9, 123.0], [0.6, 0.1, 0.3]], reps=500, seed=3) == (est, low, high)  # 4th seed unused


def test_mean_ci_with_one_seed_has_no_interval_and_with_none_no_value():
    est, low, high = mean_ci([[0.3], [0.5, 0.9]])
    assert est == pytest.approx(0.4) and np.isnan(low) and np.isnan(high)
    assert mean_ci([[], [0.5, 0.6]]) is None
    with pytest.raises(ValueError, match="NaN"):
        mean_ci([[0.1, float("nan")]])


def test_ratio_of_means_ci_resamples_the_seeds_of_both_sides_together():
    x = [np.array([0.4, 0.8, 0.5, 0.7]), np.array([0.2, 0.3, 0.6])]
    y = [np.array([1.0, 1.0, 0.9, 1.1]), np.array([0.5, 0.4, 0.8])]
    est, low, high = ratio_of_means_ci(list(zip(x, y)), reps=400, seed=1)
    xs, ys = np.array([a[:3] for a in x]).T, np.array([b[:3] for b in y]).T  # [3 seeds, 2 tasks]
    assert est == pytest.approx(np.mean(xs.mean(0) / ys.mean(0)))
    draws = np.random.default_rng(1).integers(0, 3, size=(400, 3, 2))  # one draw for x and y: paired
    t = np.arange(2)[None, None, :]
    shares = (xs[draws, t].mean(1) / ys[draws, t].mean(1)).mean(1)
    assert (low, high) == pytest.approx(tuple(np.quantile(shares, [0.025, 0.975])))
    one = ratio_of_means_ci([([0.3], [0.6])])
    assert one[0] == pytest.approx(0.5) and np.isnan(one[1]) and np.isnan(one[2])
    assert ratio_of_means_ci([([], [])]) is None


ROWS = [
    {"seed": 0, "condition": "a", "task": "t", "labels": 25, "score": 0.2},
    {"seed": 0, "condition": "a", "task": "t", "labels": 50, "score": 0.6},
    {"seed": 1, "condition": "a", "task": "t", "labels": 25, "score": float("nan")},
    {"seed": 1, "condition": "a", "task": "t", "labels": 50, "score": 0.5},
    {"seed": 2, "condition": "a", "task": "u", "labels": 25, "score": 0.9},
    {"seed": 1, "condition": "b", "task": "t", "labels": 25, "score": 0.1},
    {"seed": 0, "condition": "b", "task": "t", "labels": 25, "score": 0.3},
]


def test_by_seed_averages_the_matching_finite_rows_of_each_seed():
    assert by_seed(ROWS, "score", condition="a", task="t") == pytest.approx({0: 0.4, 1: 0.5})  # NaN left out
    assert by_seed(ROWS, "score", condition="a", labels=25) == pytest.approx({0: 0.2, 2: 0.9})
    assert by_seed(ROWS, "missing", condition="a") == {}
    assert by_seed(ROWS, "score", condition="c") == {}


def test_paired_by_seed_pairs_the_seeds_both_have_in_seed_order():
    d = paired_by_seed(ROWS, "score", "a", "b", task="t")
    assert list(d) == [0, 1]
    assert d == pytest.approx({0: 0.4 - 0.3, 1: 0.5 - 0.1})
    assert paired_by_seed(ROWS, "score", "a", "b", task="u") == {}


def test_the_cells_in_words():
    assert format_ci((0.12345, -0.0004, 1.5)) == "0.123 [-0.000, 1.500]"
    assert format_ci((0.5, float("nan"), float("nan"))) == "0.500 (1 seed)"
    assert format_ci((0.05, -0.01, 0.125), digits=2, signed=True) == "+0.05 [-0.01, +0.12]"  # .125 rounds to even
    with pytest.raises(ValueError, match="digits"):
        format_ci((0.5, 0.4, 0.6), digits=-1)
    assert [verdict(*ci) for ci in [(0.001, 0.2), (-0.2, -0.001), (0.0, 0.2), (-0.2, 0.0)]] == [
        "better",
        "worse",
        "no difference shown",
        "no difference shown",
    ]
    assert (counted(0, "run"), counted(1, "run"), counted(2, "cell")) == ("0 runs", "1 run", "2 cells")
