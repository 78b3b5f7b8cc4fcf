#!/usr/bin/env python
"""The learned reward inside each ParallelEnv worker vs once outside the batched env.

Steps a ``ParallelEnv`` of ``--workers`` Pendulum-v1 copies with uniform random actions, in two
layouts over the same ensemble (the paper's reward model by default: 3 members, 3 hidden layers of
300, LeakyReLU, tanh output):

- ``outside``: ``TransformedEnv(ParallelEnv(N, make_base_env), RewardModelTransform(ensemble))``,
  the library's default layout: one batched reward call per step in this process;
- ``inside``: ``ParallelEnv(N, make_env)``, each worker's env ending with its own
  ``RewardModelTransform`` over the copy of the ensemble it received: one single-row reward call
  per step in each worker, in parallel.

Each measurement is one ``rollout(--steps)`` of every layout, interleaved over ``--rounds`` rounds
(order rotated each round); env steps/s count every worker's steps. It also times
``RewardModelTransform.sync_workers`` (what the inside layout adds per reward update).

Usage::

    python benchmarks/bench_reward_in_workers.py [--workers 2] [--steps 500] [--rounds 5] [--cells 300]
        [--start-method fork|spawn]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import torch
from torchrl.envs import Compose, DoubleToFloat, GymEnv, ParallelEnv, TransformedEnv

from benchmarks._common import interleaved, machine_line, paired_ratio
from torchrl_annopref import RewardModelEnsemble, RewardModelTransform


def make_base_env() -> TransformedEnv:
    return TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())


def make_env(ensemble: RewardModelEnsemble) -> TransformedEnv:
    return TransformedEnv(GymEnv("Pendulum-v1"), Compose(DoubleToFloat(), RewardModelTransform(ensemble)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--cells", type=int, default=300)
    parser.add_argument("--start-method", default="fork", choices=["fork", "spawn"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(machine_line())
    ensemble = RewardModelEnsemble(3, 1, num_cells=args.cells, depth=3, seed=0)
    envs = {
        "outside": TransformedEnv(
            ParallelEnv(args.workers, make_base_env, mp_start_method=args.start_method), RewardModelTransform(ensemble)
        ),
        "inside": ParallelEnv(args.workers, functools.partial(make_env, ensemble), mp_start_method=args.start_method),
    }
    try:
        for env in envs.values():
            env.set_seed(0)
            env.rollout(10)  # workers started, warm
        times = interleaved(
            {name: functools.partial(env.rollout, args.steps, break_when_any_done=False) for name, env in envs.items()},
            args.rounds,
            warm=set(envs),
        )
        relabeller = RewardModelTransform(ensemble)
        sync = []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            relabeller.sync_workers(envs["inside"])
            sync.append(time.perf_counter() - t0)
    finally:
        for env in envs.values():
            env.close()
    frames = args.workers * args.steps
    print(
        f"ParallelEnv({args.workers}) of Pendulum-v1 ({args.start_method}), ensemble 3 x {args.cells} x 3, "
        f"rollouts of {args.steps} steps, {args.rounds} interleaved rounds"
    )
    print(f"  {'layout':<8} {'env steps/s (median)':>22} {'range':>20}")
    for name, ts in times.items():
        rates = [frames / t for t in ts]
        print(f"  {name:<8} {statistics.median(rates):>22.0f} {min(rates):>9.0f}-{max(rates):<10.0f}")
    print(
        f"  inside / outside env steps/s (median of per-round ratios): {paired_ratio(times, 'outside', 'inside'):.2f}x"
    )
    print(
        f"  sync_workers per reward update: median {statistics.median(sync) * 1e3:.1f} ms "
        f"(min {min(sync) * 1e3:.1f}, max {max(sync) * 1e3:.1f})"
    )


if __name__ == "__main__":
    main()
