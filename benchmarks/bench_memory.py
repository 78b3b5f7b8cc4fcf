"""Resident memory (RSS) of the recipe's buffers as they grow, projected to the paper's scale.

    python benchmarks/bench_memory.py [--sizes 10000,100000,1000000] [--no-reward-batch]

Each figure comes from its own fresh process (so one measurement's freed memory
does not hide the next one's), read from ``/proc/self/statm`` before and after
the buffer is filled; the data written is built first, so only the buffer's own
storage is counted:

1. the replay buffer of ``recipes/checkpoint.make_replay_buffer`` (a ``LazyTensorStorage``
   of capacity N, filled with N copies of a real ``method=annopref`` walker-walk
   transition, the ``REPLAY_KEYS`` the recipe stores: observation and next
   observation (24), action (6), the learned and the true reward, its spread,
   done and terminated);
2. the ``PreferenceBuffer`` with 70 / 350 / 700 labelled queries of 2 x 50 steps
   (the paper's 700 queries, explanations and true rewards kept);
3. the ``TrajectoryBuffer`` the queries are drawn from (the paper's 100 episodes
   of 1000 steps, collected one step at a time, as the recipe did when this was written);
4. the baseline process: the recipe's modules imported, the training and eval
   envs, the paper's SAC (1024x2 nets, their optimisers) and reward ensemble;
5. the peak RSS of one paper-sized annotated reward batch (32 pairs x 2 x 50
   steps, SmoothGrad K=16, 3 x 300 ensemble) with the recipe's
   ``keep_freed_memory`` (glibc keeps freed memory for reuse).

It prints bytes per transition (per query) and the projection of one full run
of the paper (1e6 transitions, 700 queries, 100 episodes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECIPES = HERE.parent / "recipes"
PAGE = os.sysconf("SC_PAGE_SIZE")
MB = 2**20


def rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def peak_rss() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def config(*overrides):
    from benchmarks._common import recipe_config

    return recipe_config("method=annopref", "logger.backend=csv", *overrides)


def annopref_transition(cfg):
    """One transition as the recipe's annopref loop stores it (learned reward on the env)."""
    from recipes.envs import env_dims, make_env
    from recipes.reward_learning import make_reward_learning

    obs_dim, act_dim = env_dims(cfg.env)
    ensemble, _, _ = make_reward_learning(obs_dim, act_dim, cfg, cfg.seed)
    env = make_env(cfg.env, cfg.env.seed, ensemble)
    td = env.reset().set("action", env.action_spec.rand())
    transition, _ = env.step_and_maybe_reset(td)
    env.close()
    return transition


def measure_replay(n: int) -> dict:
    from recipes.checkpoint import REPLAY_KEYS, make_replay_buffer

    cfg = config(f"replay_buffer.size={n}")
    chunk = annopref_transition(cfg).select(*REPLAY_KEYS).expand(min(n, 10_000)).clone()
    per_transition = sum(v.element_size() * v[0].numel() for v in chunk.values(True, True))
    before = rss()
    buffer = make_replay_buffer(cfg)
    for _ in range(n // chunk.shape[0]):
        buffer.extend(chunk)
    return {
        "bytes": rss() - before,
        "count": len(buffer),
        "payload_per_item": per_transition,
        "keys": len(list(chunk.keys(True, True))),
    }


def measure_preferences(n: int) -> dict:
    import torch
    from tensordict import TensorDict

    from torchrl_annopref import PreferenceBuffer

    T, obs, act = 50, 24, 6
    segment = {
        "observation": torch.randn(n, T, obs),
        "action": torch.rand(n, T, act) * 2 - 1,
        "explanation": torch.rand(n, T) < 0.1,
        "env_reward": torch.rand(n, T),
    }
    queries = TensorDict(
        {
            "segment_0": dict(segment),
            "segment_1": {k: v.clone() for k, v in segment.items()},
            "preference": torch.randint(0, 2, (n,)).float(),
            "annotated": torch.ones(n, dtype=torch.bool),
        },
        batch_size=[n],
    )
    payload = sum(v.element_size() * v[0].numel() for v in queries.values(True, True))
    before = rss()
    buffer = PreferenceBuffer(n)
    for part in queries.split(70):
        buffer.extend(part)
    return {"bytes": rss() - before, "count": len(buffer), "payload_per_item": payload}


def measure_episodes(n: int, steps: int = 1000) -> dict:
    from torchrl_annopref import TrajectoryBuffer

    cfg = config()
    step = annopref_transition(cfg)
    episode = step.expand(steps).clone()
    episode["next", "done"][-1] = True
    payload = sum(step[k].element_size() * step[k].numel() for k in ["observation", "action", ("next", "env_reward")])
    batches = [episode[i : i + 1] for i in range(steps)]  # one step at a time (the recipe now extends whole episodes)
    before = rss()
    buffer = TrajectoryBuffer(n, 50, reward_key=("next", "env_reward"), seed=0)
    for _ in range(n):
        for b in batches:
            buffer.extend(b)
    return {"bytes": rss() - before, "count": n * steps, "payload_per_item": payload}


def measure_baseline() -> dict:
    import torch

    from recipes.envs import env_dims, make_env
    from recipes.reward_learning import make_reward_learning
    from recipes.sac_agent import SACAgent

    cfg = config()  # the paper's config: 1024x2 SAC nets, the 3 x 300 x 3 ensemble
    obs_dim, act_dim = env_dims(cfg.env)
    ensemble, loss, optim = make_reward_learning(obs_dim, act_dim, cfg, cfg.seed)
    env = make_env(cfg.env, cfg.env.seed, ensemble)
    eval_env = make_env(cfg.env, cfg.env.eval_seed)
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    td = env.reset()
    agent.act(td)
    params = sum(p.numel() for p in agent.loss.parameters()) + sum(p.numel() for p in ensemble.parameters())
    del eval_env
    return {"bytes": rss(), "count": 1, "payload_per_item": 4 * params, "torch_threads": torch.get_num_threads()}


def measure_reward_batch() -> dict:
    import torch
    from tensordict import TensorDict

    from recipes.reward_learning import keep_freed_memory
    from torchrl_annopref import AnnotatedPreferenceLoss, RewardModelEnsemble

    keep_freed_memory()
    torch.manual_seed(0)
    pairs, T = 32, 50
    ensemble = RewardModelEnsemble(24, 6, seed=0)  # the paper's 3 members x 3 x 300
    loss = AnnotatedPreferenceLoss(ensemble, smoothgrad_samples=16, generator=torch.Generator().manual_seed(1))

    def seg():
        return {
            "observation": torch.randn(pairs, T, 24),
            "action": torch.rand(pairs, T, 6) * 2 - 1,
            "explanation": torch.rand(pairs, T) < 0.1,
        }

    batch = TensorDict(
        {
            "segment_0": seg(),
            "segment_1": seg(),
            "preference": torch.randint(0, 2, (pairs,)).float(),
            "annotated": torch.ones(pairs, dtype=torch.bool),
        },
        batch_size=[pairs],
    )
    before, start = rss(), time.perf_counter()
    out = loss(batch)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    return {
        "bytes": peak_rss() - before,
        "count": 1,
        "payload_per_item": 0,
        "seconds": time.perf_counter() - start,
        "rss_after": rss() - before,
    }


def child(kind: str, n: int) -> None:
    import torch

    torch.set_num_threads(1)
    fn = {
        "replay": measure_replay,
        "preferences": measure_preferences,
        "episodes": measure_episodes,
        "baseline": lambda _: measure_baseline(),
        "reward_batch": lambda _: measure_reward_batch(),
    }[kind]
    print("RESULT " + json.dumps(fn(n)), flush=True)


def run_child(kind: str, n: int = 0) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, __file__, "--child", kind, "--n", str(n)], capture_output=True, text=True, env=env
    )
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if line is None:
        sys.exit(f"{kind} {n} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return json.loads(line[len("RESULT ") :])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000,1000000", help="replay buffer sizes (transitions)")
    parser.add_argument("--no-reward-batch", action="store_true", help="skip the annotated reward batch (~10-20 s)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.child, args.n)
    from benchmarks._common import machine_line

    start = time.perf_counter()
    print(machine_line(), f"{time.strftime('%Y-%m-%d %H:%M')}\n")
    print(f"{'buffer':34s} {'items':>9s} {'RSS growth':>12s} {'bytes/item':>11s} {'payload/item':>13s}")

    def row(name, res):
        per = res["bytes"] / res["count"]
        print(
            f"{name:34s} {res['count']:9d} {res['bytes'] / MB:9.1f} MiB {per:11.0f} {res['payload_per_item']:13d}",
            flush=True,
        )
        return per

    replay = [row("replay buffer (LazyTensorStorage)", run_child("replay", int(n))) for n in args.sizes.split(",")]
    prefs = [row("PreferenceBuffer (2 x 50 steps)", run_child("preferences", n)) for n in (70, 350, 700)]
    episodes = row("TrajectoryBuffer (1000-step eps.)", run_child("episodes", 100))
    base = run_child("baseline")
    print(
        f"\nbaseline recipe process (imports, 2 envs, 1024x2 SAC + optimisers, 3x300 ensemble): "
        f"{base['bytes'] / MB:.0f} MiB (parameters {base['payload_per_item'] / MB:.1f} MiB)"
    )
    batch = None
    if not args.no_reward_batch:
        batch = run_child("reward_batch")
        print(
            f"one annotated reward batch (32 pairs, K=16, 3x300), keep_freed_memory: peak +{batch['bytes'] / MB:.0f} MiB "
            f"over the process before it ({batch['seconds']:.1f} s; {batch['rss_after'] / MB:.0f} MiB still held after)"
        )
    full = {
        "replay buffer, 1e6 transitions": replay[-1] * 1e6,
        "PreferenceBuffer, 700 queries": prefs[-1] * 700,
        "TrajectoryBuffer, 100 x 1000 steps": episodes * 100_000,
        "baseline process": base["bytes"],
    }
    if batch:
        full["annotated reward batch (peak, held for reuse)"] = batch["bytes"]
    print("\nprojected RSS of one run at the paper's scale:")
    for name, value in full.items():
        print(f"  {name:48s} {value / MB:8.0f} MiB")
    total = sum(full.values())
    print(f"  {'total':48s} {total / MB:8.0f} MiB = {total / 2**30:.2f} GiB")
    print(f"\n({time.perf_counter() - start:.0f} s; load average {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    main()
