"""The cells of the benchmarks' markdown tables: per-seed values from result rows, an interval, a verdict.

A *row* is a dict of one run's results (at one budget, for example) with at least a ``"seed"`` key, a
``"condition"`` key where conditions are compared, and the measures as numbers (NaN: not measured); the
reward-learning and RL benchmarks' CSV readers give such rows. The intervals are
:mod:`~torchrl_annopref.evaluation.statistics`' (:func:`~torchrl_annopref.evaluation.mean_ci`, ...).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from torchrl_annopref._utils import check_int

__all__ = ["by_seed", "counted", "format_ci", "paired_by_seed", "verdict"]


def by_seed(rows: Iterable[Mapping], metric: str, **where) -> dict[int, float]:
    """``{seed: the mean of metric}`` over the rows whose fields equal ``where`` and whose ``metric`` is a
    finite number (the mean over a seed's budgets, say, unless ``where`` names one).

    Examples:
        >>> rows = [
        ...     {"seed": 0, "condition": "a", "labels": 25, "accuracy": 0.6},
        ...     {"seed": 0, "condition": "a", "labels": 50, "accuracy": 0.8},
        ...     {"seed": 1, "condition": "a", "labels": 25, "accuracy": float("nan")},
        ...     {"seed": 1, "condition": "b", "labels": 25, "accuracy": 0.5},
        ... ]
        >>> by_seed(rows, "accuracy", condition="a")
        {0: 0.7}
        >>> by_seed(rows, "accuracy", labels=25)
        {0: 0.6, 1: 0.5}
    """
    values: dict[int, list[float]] = {}
    for row in rows:
        value = row.get(metric, math.nan)
        if all(row[k] == v for k, v in where.items()) and np.isfinite(value):
            values.setdefault(row["seed"], []).append(value)
    return {seed: float(np.mean(v)) for seed, v in values.items()}


def paired_by_seed(rows: Iterable[Mapping], metric: str, condition: str, baseline: str, **where) -> dict[int, float]:
    """``{seed: condition's metric − baseline's}`` (each :func:`by_seed`) over the seeds both have, in seed order.

    Examples:
        >>> rows = [
        ...     {"seed": 0, "condition": "marked", "score": 0.7},
        ...     {"seed": 0, "condition": "plain", "score": 0.5},
        ...     {"seed": 1, "condition": "marked", "score": 0.4},
        ...     {"seed": 2, "condition": "plain", "score": 0.6},
        ... ]
        >>> {s: round(d, 3) for s, d in paired_by_seed(rows, "score", "marked", "plain").items()}
        {0: 0.2}
    """
    rows = list(rows)
    a = by_seed(rows, metric, condition=condition, **where)
    b = by_seed(rows, metric, condition=baseline, **where)
    return {s: a[s] - b[s] for s in sorted(set(a) & set(b))}


def format_ci(ci: tuple[float, float, float], *, digits: int = 3, signed: bool = False) -> str:
    """``(estimate, low, high)`` as a table cell: ``0.512 [0.480, 0.544]`` (``digits`` decimals; ``signed``: every
    number with its sign, as differences are shown); NaN bounds (one seed, no interval:
    :func:`~torchrl_annopref.evaluation.mean_ci`) give ``0.512 (1 seed)``.

    Examples:
        >>> format_ci((0.5123, 0.48, 0.5441))
        '0.512 [0.480, 0.544]'
        >>> format_ci((0.05, -0.01, 0.12), digits=2, signed=True)
        '+0.05 [-0.01, +0.12]'
        >>> format_ci((0.5, float("nan"), float("nan")))
        '0.500 (1 seed)'
    """
    check_int("digits", digits, low=0)
    estimate, low, high = ci
    number = f"{'+' if signed else ''}.{digits}f"
    if np.isnan(low):
        return f"{estimate:{number}} (1 seed)"
    return f"{estimate:{number}} [{low:{number}}, {high:{number}}]"


def verdict(low: float, high: float) -> str:
    """A difference's interval in words: ``better`` (above 0), ``worse`` (below 0) or ``no difference shown``.

    Examples:
        >>> verdict(0.01, 0.2), verdict(-0.3, -0.1), verdict(-0.1, 0.2)
        ('better', 'worse', 'no difference shown')
    """
    if low > 0:
        return "better"
    if high < 0:
        return "worse"
    return "no difference shown"


def counted(n: int, noun: str) -> str:
    """``n`` and ``noun``, plural unless n is 1.

    Examples:
        >>> counted(1, "seed"), counted(3, "run")
        ('1 seed', '3 runs')
    """
    return f"{n} {noun}" + "s" * (n != 1)
