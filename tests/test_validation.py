"""The one validator of numeric arguments (``torchrl_annopref._utils``): what it accepts and how it refuses."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from torchrl_annopref._utils import check_int, check_number


@pytest.mark.parametrize(
    "value, low, message",
    [
        (0, 1, "n must be a positive int, got 0."),
        (True, 1, "n must be a positive int, got True."),
        (2.0, 1, "n must be a positive int, got 2.0."),
        (-1, 0, "n must be an int >= 0, got -1."),
        ("3", 0, "n must be an int >= 0, got '3'."),
    ],
)
def test_check_int_refuses_by_name(value, low, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        check_int("n", value, low)


def test_check_int_returns_what_it_accepts():
    assert check_int("n", 1) == 1 and check_int("n", 0, low=0) == 0 and check_int("n", 10**12) == 10**12
    out = check_int("n", np.int64(3))  # numpy's integers are integers
    assert out == 3 and type(out) is int
    with pytest.raises(ValueError, match="n must be a positive int, got np.True_"):
        check_int("n", np.bool_(True))  # numpy's bool is not an integer either


@pytest.mark.parametrize(
    "value, bounds, message",
    [
        (0, dict(low=0, high=1, low_open=True), "x must be in (0, 1], got 0."),
        (1, dict(low=0, high=1, high_open=True), "x must be in [0, 1), got 1."),
        (1.5, dict(low=0, high=1), "x must be in [0, 1], got 1.5."),
        (-0.1, dict(low=0), "x must be >= 0, got -0.1."),
        (0.0, dict(low=0, low_open=True), "x must be > 0, got 0.0."),
        (3, dict(high=2), "x must be <= 2, got 3."),
        (2, dict(high=2, high_open=True), "x must be < 2, got 2."),
        (math.nan, {}, "x must be a finite number, got nan."),
        (math.inf, dict(low=0), "x must be a finite number, got inf."),
        (False, dict(low=0, high=1), "x must be a finite number, got False."),
        ("0.5", {}, "x must be a finite number, got '0.5'."),
    ],
)
def test_check_number_refuses_by_name_with_the_interval(value, bounds, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        check_number("x", value, **bounds)


def test_check_number_keeps_both_ends_of_a_closed_interval_and_returns_a_float():
    for value in (0, 0.5, 1):
        out = check_number("x", value, 0, 1)
        assert out == value and type(out) is float
    assert check_number("x", -7) == -7.0  # no bounds: any finite number
    assert check_number("x", np.float32(0.25), 0, 1) == 0.25 and check_number("x", np.int64(1), 0, 1) == 1.0
    with pytest.raises(ValueError, match="x must be a finite number"):
        check_number("x", np.float64("nan"))
