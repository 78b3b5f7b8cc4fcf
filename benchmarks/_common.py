"""Helpers shared by the benchmark scripts: the recipe's config (and the quick preset's, as the benchmarks time
it), a random replay batch, interleaved timing rounds, paired ratios, the machine, and the check that the ensemble
and its per-member copies got the same gradients."""

from __future__ import annotations

import math
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def recipe_config(*overrides: str):
    """``recipes/config.yaml`` composed by hydra with ``overrides``, as the recipe's command line would."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose("config", overrides=list(overrides))


LOG_EVERY = 250  # one quick-preset episode (1000 physics steps / action repeat 4)


def quick_config(frames: int, init: int, *overrides):
    """The quick preset over ``frames`` steps, no evaluation or checkpoint inside them, a metrics row per episode."""
    return recipe_config(
        "preset=quick",
        f"collector.total_frames={frames}",
        f"collector.init_random_frames={init}",
        f"collector.unsup_frames={init}",
        f"eval.every={10 * frames}",
        f"checkpoint.every={10 * frames}",
        "logger.backend=csv",
        "logger.progress_bar=false",
        f"logger.log_every={LOG_EVERY}",
        f"run_dir={tempfile.mkdtemp()}",
        *overrides,
    )


def random_batch(batch_size: int, obs_dim: int, act_dim: int, seed: int):
    """A replay-buffer batch of the recipe's keys, random values."""
    from tensordict import TensorDict

    generator = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.randn(2, batch_size, obs_dim, generator=generator)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.rand(batch_size, act_dim, generator=generator) * 2 - 1,
            "next": {
                "observation": next_obs,
                "reward": torch.rand(batch_size, 1, generator=generator),
                "terminated": torch.zeros(batch_size, 1, dtype=torch.bool),
                "done": torch.zeros(batch_size, 1, dtype=torch.bool),
            },
        },
        [batch_size],
    )


def machine_line() -> str:
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (
        f"machine: nproc={os.cpu_count()}, CPU '{model}', torch {torch.__version__}, "
        f"torch threads {torch.get_num_threads()}, python {platform.python_version()}, "
        f"load average {os.getloadavg()[0]:.2f} (other jobs share the machine)"
    )


def interleaved(fns: dict, rounds: int, target_s: float = 0.5, warm: set = frozenset()) -> dict[str, list[float]]:
    """Per-call seconds, measured in interleaved rounds with the order rotated each round.

    Functions not in ``warm`` are called once first (warm-up, and to size an
    inner repeat count so that one measurement lasts about ``target_s``).
    """
    inner = {}
    for name, fn in fns.items():
        if name in warm:
            inner[name] = 1
            continue
        t0 = time.perf_counter()
        fn()
        inner[name] = max(1, math.ceil(target_s / max(time.perf_counter() - t0, 1e-9)))
    names = list(fns)
    times = {name: [] for name in names}
    for r in range(rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            fn, n = fns[name], inner[name]
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            times[name].append((time.perf_counter() - t0) / n)
    return times


def paired_ratio(times: dict, num: str, den: str) -> float:
    """Median over rounds of times[num][r] / times[den][r]."""
    return statistics.median(a / b for a, b in zip(times[num], times[den]))


def ratio_line(times: dict, label: str, num: str, den: str, indent: int = 2, fmt: str = ".2f") -> None:
    print(f"{' ' * indent}{label:<44} {paired_ratio(times, num, den):{fmt}}x")


def summary(times: dict, unit: float = 1e3, suffix: str = "ms") -> None:
    width = max(len(n) for n in times)
    for name, ts in times.items():
        print(
            f"  {name:<{width}}  median {statistics.median(ts) * unit:9.2f} {suffix}"
            f"   (min {min(ts) * unit:.2f}, max {max(ts) * unit:.2f}, n={len(ts)})"
        )


def max_relative_weight_grad_difference(ensemble, members) -> float:
    """Largest relative difference between the ensemble's weight gradients and those of its
    per-member ``nn.Sequential`` copies (``ensemble.member_module(i)``) after both ran backward."""
    err = 0.0
    for m, member in enumerate(members):
        linears = [layer for layer in member if isinstance(layer, torch.nn.Linear)]
        for w, linear in zip(ensemble.weights, linears):
            ref = linear.weight.grad.T
            err = max(err, float((w.grad[m] - ref).abs().max() / ref.abs().max().clamp_min(1e-12)))
    return err
