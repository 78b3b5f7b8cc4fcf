"""Small helpers shared across the package."""

from __future__ import annotations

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


def check_positive_int(name: str, value) -> None:
    """Refuses anything but an int >= 1 (bools included), naming the argument."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}.")
