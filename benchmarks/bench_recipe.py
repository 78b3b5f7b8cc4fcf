"""Env steps/s of the recipe against a plain TorchRL SAC loop, side by side in one process.

    python benchmarks/bench_recipe.py [--frames 3000] [--init 500]

1. baseline: a plain TorchRL SAC loop (Collector, ReplayBuffer on
   LazyTensorStorage, SACLoss, SoftUpdate) with the recipe's env, networks,
   batch and update ratio (one update per env step);
2. ``method=sac`` of ``recipes/sac_annopref.py``;
3. ``method=annopref`` (state-entropy pre-training, feedback rounds with
   SmoothGrad, relabelling) on the same schedule.

All use the quick preset's sizes (256x2 nets, batch 256). Every run has the
same random seed steps; the steps/s are over the whole run, start-up excluded.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
sys.path.insert(0, str(RECIPES))

from hydra import compose, initialize_config_dir  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402

from sac_annopref import run  # noqa: E402
from utils import SACAgent, env_dims, make_env, make_replay_buffer  # noqa: E402


def config(frames: int, init: int, *overrides):
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose("config", overrides=[
            "preset=quick", f"collector.total_frames={frames}", f"collector.init_random_frames={init}",
            f"collector.unsup_frames={init}", f"feedback.every={max(frames // 4, 1)}", f"eval.every={10 * frames}",
            f"checkpoint.every={10 * frames}", "logger.backend=csv", "logger.progress_bar=false",
            f"run_dir={tempfile.mkdtemp()}", *overrides,
        ])


def plain_torchrl_sac(cfg) -> float:
    """Steps/s of a plain TorchRL SAC loop with the recipe's networks, batch and UTD."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)  # as run() does
    torch.manual_seed(cfg.seed)
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_env(cfg.env, cfg.env.seed)
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    replay = make_replay_buffer(cfg)
    collector = Collector(
        env, agent.actor, frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=cfg.collector.total_frames, init_random_frames=cfg.collector.init_random_frames,
    )
    start = time.perf_counter()
    for batch in collector:
        replay.extend(batch.reshape(-1))
        if collector._frames > cfg.collector.init_random_frames:
            for _ in range(batch.numel() * cfg.optim.utd_ratio):
                agent.update(replay.sample())
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return cfg.collector.total_frames / elapsed


def recipe(cfg) -> float:
    start = time.perf_counter()
    run(cfg)
    return cfg.collector.total_frames / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--init", type=int, default=500)
    args = parser.parse_args()
    runs = {
        "plain TorchRL SAC loop": lambda: plain_torchrl_sac(config(args.frames, args.init, "method=sac")),
        "recipe method=sac": lambda: recipe(config(args.frames, args.init, "method=sac")),
        "recipe method=annopref": lambda: recipe(config(args.frames, args.init, "method=annopref")),
    }
    results = {}
    for name, measure in runs.items():
        results[name] = measure()
        print(f"{name}: {results[name]:.1f} env steps/s", flush=True)
    base = results["plain TorchRL SAC loop"]
    print(f"\nwalker-walk (action repeat 4), 256x2 nets, batch 256, UTD 1, {args.frames} steps "
          f"({args.init} random), torch threads {torch.get_num_threads()}")
    for name, fps in results.items():
        print(f"{name:26s} {fps:7.1f} env steps/s   x{fps / base:.2f} of the plain loop")
    print(f"annopref / sac (extra cost of reward learning): x{results['recipe method=annopref'] / results['recipe method=sac']:.2f}")


if __name__ == "__main__":
    main()
