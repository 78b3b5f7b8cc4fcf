"""Small helpers shared across the package."""

from __future__ import annotations

import math
import numbers

import torch


def make_generator(generator: torch.Generator | None = None, seed: int | None = None) -> torch.Generator:
    """The CPU generator to draw from: ``generator`` if given, else a new one seeded by ``seed``
    (non-deterministically when ``seed`` is None)."""
    if generator is not None:
        if generator.device.type != "cpu":
            raise ValueError(f"generator must be a CPU generator, got one on {generator.device}.")
        return generator
    generator = torch.Generator()
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(seed)
    return generator


def check_int(name: str, value, low: int = 1) -> int:
    """``value`` as an int if it is an integer (Python's or numpy's; a bool is not) >= ``low``; else a
    ValueError naming the argument."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        wanted = "a positive int" if low == 1 else f"an int >= {low}"
        raise ValueError(f"{name} must be {wanted}, got {value!r}.")
    return int(value)


def check_number(
    name: str,
    value,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` as a float if it is a finite real number (Python's or numpy's; a bool is not) within the bounds given
    (``low_open`` / ``high_open``: the bound itself excluded); else a ValueError naming the argument.

    Examples:
        >>> check_number("tau", 0.5, 0, 1, low_open=True)
        0.5
        >>> check_number("tau", 0, 0, 1, low_open=True)
        Traceback (most recent call last):
        ...
        ValueError: tau must be in (0, 1], got 0.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}.")
    x = float(value)
    below = low is not None and (x <= low if low_open else x < low)
    above = high is not None and (x >= high if high_open else x > high)
    if below or above:
        if low is not None and high is not None:
            wanted = f"in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        elif low is not None:
            wanted = f"{'>' if low_open else '>='} {low}"
        else:
            wanted = f"{'<' if high_open else '<='} {high}"
        raise ValueError(f"{name} must be {wanted}, got {value!r}.")
    return x
