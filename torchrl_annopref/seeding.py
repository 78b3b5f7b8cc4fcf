"""Independent random streams from one seed."""

from __future__ import annotations

import zlib

import numpy as np


def spawn_seeds(seed: int, *names: str) -> dict[str, int]:
    """One child seed per name, drawn from ``numpy.random.SeedSequence``.

    Handing the same seed to every component (the query pool, the teacher, the
    oracle, the reward model) makes their random streams copies of one another:
    the teacher's first noise draw is then the pool's first segment draw. The
    children here are ``SeedSequence(seed, spawn_key=(crc32(name),))``: independent
    streams, the same for the same ``(seed, name)`` on every machine, and a
    component's seed does not change when another name is added.

    Returns ``{name: int}`` with each value in ``[0, 2**32)``, for ``torch.manual_seed``
    or any ``seed=`` argument of this library.

    Examples:
        >>> from torchrl_annopref.seeding import spawn_seeds
        >>> seeds = spawn_seeds(0, "teacher", "query_pool")
        >>> seeds == spawn_seeds(0, "query_pool", "teacher")  # by name, not by position
        True
        >>> seeds["teacher"] != seeds["query_pool"]
        True
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}.")
    if len(set(names)) != len(names):
        raise ValueError(f"names must be distinct, got {names}.")
    return {
        name: int(np.random.SeedSequence(int(seed), spawn_key=(zlib.crc32(name.encode()),)).generate_state(1)[0])
        for name in names
    }
