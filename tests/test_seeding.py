"""spawn_seeds: one root seed, independent child streams by name."""

import numpy as np
import pytest
import torch

from torchrl_annopref.seeding import spawn_seeds


def test_children_are_numpy_seed_sequence_children_keyed_by_name():
    import zlib

    seeds = spawn_seeds(7, "teacher", "oracle")
    for name, value in seeds.items():  # independently: SeedSequence's documented child construction
        expected = np.random.SeedSequence(7, spawn_key=(zlib.crc32(name.encode()),)).generate_state(1)[0]
        assert value == int(expected)
    assert spawn_seeds(7, "oracle") == {"oracle": seeds["oracle"]}  # adding a name changes no other
    assert spawn_seeds(8, "oracle") != {"oracle": seeds["oracle"]}


def test_child_streams_are_not_copies_of_each_other_or_of_the_root():
    names = [f"part{i}" for i in range(50)]
    seeds = spawn_seeds(0, *names)
    assert len(set(seeds.values())) == len(names) and 0 not in seeds.values()
    draws = np.stack([torch.rand(1000, generator=torch.Generator().manual_seed(s)).numpy() for s in seeds.values()])
    correlation = np.corrcoef(draws)[~np.eye(len(names), dtype=bool)]
    assert np.abs(correlation).max() < 0.2  # 1000 uniform draws: |r| of independent streams is ~0.03


@pytest.mark.parametrize(
    "seed, names, message",
    [
        (-1, ("a",), "seed must be a non-negative int, got -1"),
        (True, ("a",), "seed must be a non-negative int, got True"),
        (1.5, ("a",), "seed must be a non-negative int, got 1.5"),
        (0, ("a", "a"), "names must be distinct"),
    ],
)
def test_bad_arguments_are_refused(seed, names, message):
    with pytest.raises(ValueError, match=message):
        spawn_seeds(seed, *names)
