"""Env steps/s of the recipe against TorchRL's own SAC example, side by side.

    python benchmarks/bench_recipe.py [--frames 10000] [--init 1000] [--rounds 2] [--loops example,sac,annopref]

Loops (``--loops``, comma-separated):

- ``example``: TorchRL's SAC example (``sota-implementations/sac/sac.py`` and
  ``utils.py`` in TorchRL's repository; torchrl 0.14.1's wheel installs the two under
  ``site-packages/sota-implementations/sac`` but not the ``config.yaml`` they run with),
  re-created here with its structure: a ``Collector`` over
  ``ParallelEnv(1, serial_for_single=True)`` with the example's transforms
  (``InitTracker``, ``StepCounter``, ``DoubleToFloat``, ``RewardSum``), its
  actor and Q networks built as it builds them, ``SACLoss`` + ``SoftUpdate``,
  its three Adams grouped by ``group_optimizers``, a ``TensorDictReplayBuffer``
  on ``LazyTensorStorage`` with ``prefetch=3``, and its per-iteration loop
  (collect ``frames_per_batch`` frames, extend, ``frames_per_batch x UTD``
  updates each ``.clone()``-d into a losses TensorDict, the episode-reward and
  loss metrics). Left out: logging backends, video, the eval env (its
  evaluation every 25k frames never falls inside these runs) and ``timeit``'s
  printing. The env is the recipe's (DMC walker-walk, ``env.frame_skip`` of
  the quick preset), not the example's gym default.

  How it was checked against the real example: line by line against
  ``sota-implementations/sac/sac.py``, ``utils.py`` and ``config.yaml`` of TorchRL's commit 6e18e35
  (the 0.14.0 version bump, the release the recipe runs on; the three files are unchanged from there to
  the snapshot's head of 2026-08-22), and by timing both side by side (``example`` against
  ``example-real``, docs/benchmarks.md). Same: the transforms, ``ParallelEnv(serial_for_single=True)``,
  the networks and their lazy initialisation on a fake tensordict, ``SACLoss`` and ``SoftUpdate``
  settings, the three Adams under ``group_optimizers``, the replay buffer (``prefetch=3``), the loop
  (collect, ``update_policy_weights_``, extend, ``frames_per_batch x UTD`` cloned updates, the metrics).
  Different: the action repeat (the real ``env_maker`` passes none to ``DMControlEnv``, so its env step
  is one physics step, here four), ``alpha_init`` (the preset's 0.1 against its 1.0; no effect on speed),
  and what it wraps around the loop and leaves out here: ``timeit`` around each phase, the tqdm bar,
  ``torch.set_float32_matmul_precision("high")`` (no effect on CPU float32), the eval env it builds.
- ``example-real``: TorchRL's own ``sac.py`` run from ``--torchrl-sac DIR`` (that folder of a TorchRL
  checkout, for its ``config.yaml``) with one env, walker-walk through its ``dm_control`` branch (action
  repeat 1, as it makes the env), the quick preset's replay size and seed frames, no logger; timed
  over the same window (see ``measure_real_example`` in ``benchmarks/_sac_example.py``).
- ``example-compile``: the same with the example's ``compile.compile=True``
  (``compile_with_warmup`` of the update and a compiled collector policy).
- ``sac``, ``pebble``, ``annopref``: ``recipes/sac_annopref.py preset=quick`` with
  that ``method`` (state-entropy pre-training, feedback rounds, relabelling, the
  learned reward on every step), as the preset runs them: ``optim.fast_update``
  and ``optim.compile`` on.
- ``annopref-paperloss``: ``method=annopref`` with the paper's annotated loss
  (SmoothGrad saliency at the preset's K, α1 0.25, α2 0.1) instead of the
  preset's ``contribution`` loss.
- ``sac-4envs``, ``annopref-4envs``: the same on four copies of the task (``env.num_envs=4`` in a
  ``SerialEnv``, ``collector.frames_per_batch=4``: one update per collected transition, as before).
- ``annopref-fpb10``: ``collector.frames_per_batch=10``: ten env steps, then ten updates (UTD 1 kept,
  PEBBLE's step-update alternation not); ``annopref-2threads``: ``threads=2``; ``annopref-2workers``:
  two envs in a ``ParallelEnv`` (a process each), two steps then two updates.
- ``floor``: the work no loop of this algorithm can leave out, and nothing else: per env step, dm_control's
  ``Environment.step`` at the preset's action repeat (the physics and the task's Python, the calls the profile's
  ``env physics`` row clocks, with uniform random actions) and the 28 matmuls of one SAC update at the preset's
  sizes, replayed alone (same ops, shapes and strides as recorded from ``SACAgent.update``, on random data;
  ``benchmarks/_op_breakdown.py``). Its rate over another loop's is the most any implementation doing those
  matmuls on this core could gain over it: ``floor / example-real`` bounds ``annopref / example-real``.
- ``sac-eager``, ``annopref-eager``: the same with ``optim.compile=false``;
  ``sac-slow``, ``annopref-slow``: with ``optim.fast_update=false`` too (the
  update as SACLoss, SoftUpdate and for-loop Adam compute it, as before).

``--updates`` instead times ``SACAgent.update`` alone, in one process, for the
three update paths at the quick preset's sizes and at the paper's (1024x2 nets,
batch 512), interleaved, in CPU time.

All use the quick preset's sizes (256x2 nets, batch 256, UTD 1, replay
capacity 100k, one env) and seed frames ``--init``; ``--frames 10000`` holds all
five of the preset's feedback rounds (the preset's last 10k steps have none, so
this window overstates what the learned reward costs over a whole preset run).
Every loop runs in its own fresh process with 1 torch thread; the loops are
interleaved over ``--rounds`` rounds (order rotated each round) and the ratios
are medians of per-round ratios, so drifts in the load of the shared machine
cancel (with 2 rounds the median is their mean: more rounds, steadier ratios).

What is timed (start-up, the random seed frames and the end excluded):

- recipe: from the step ``--init`` (the first SAC update) to the last logged
  step before ``--frames`` (the final evaluation and checkpoint excluded), by
  the wall clock at the recipe's own metrics rows (every 250 steps, one quick
  episode). For ``pebble`` and ``annopref`` this window holds the state-entropy
  pre-training (``--init`` steps), every feedback round (every 1500 steps from
  the end of pre-training, as in the preset) and the learned reward on every step.
- example: every iteration after its first update burst, i.e. iterations
  2..N of ``frames_per_batch`` policy steps + as many updates each.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

# The paper's annotated loss (SmoothGrad saliency, alpha_1 0.25, alpha_2 0.1) at the quick preset's K = 4
# and standardised logits (the paper's raw logits do not learn at this scale, docs/recipe.md).
PAPER_LOSS = ["reward.explanation=saliency", "reward.annotation_coef=0.25", "reward.structural_coef=0.1"]
# Four copies of the task in one process (SerialEnv, so each loop keeps to its one core), a step of each per batch.
BATCHED = ["env.num_envs=4", "env.batched=serial", "collector.frames_per_batch=4"]
VARIANTS = {
    "": [],
    "eager": ["optim.compile=false"],
    "slow": ["optim.fast_update=false", "optim.compile=false"],
    "paperloss": PAPER_LOSS,
    "4envs": BATCHED,
    # Options measured against the default (docs/benchmarks.md, "One step of the recipe"):
    "fpb10": ["collector.frames_per_batch=10"],  # 10 steps, then 10 updates: UTD 1 kept, not PEBBLE's order
    "2threads": ["threads=2"],  # torch's intra-op threads on both cores
    "2workers": ["env.num_envs=2", "env.batched=parallel", "collector.frames_per_batch=2"],  # envs in processes
}
LOOPS = (
    "example",
    "example-real",
    "example-compile",
    "sac",
    "pebble",
    "annopref",
    "sac-eager",
    "annopref-eager",
    "sac-slow",
    "annopref-slow",
    "annopref-paperloss",
    "sac-4envs",
    "annopref-4envs",
    "annopref-fpb10",
    "annopref-2threads",
    "annopref-2workers",
    "floor",
)


def measure_recipe(method: str, frames: int, init: int, *overrides) -> dict:
    """Runs the recipe; times the window between its metrics rows at ``init`` and the last one before ``frames``."""
    from benchmarks._common import quick_config
    from recipes import sac_annopref

    cfg = quick_config(frames, init, f"method={method}", *overrides)
    marks = []
    log_row = sac_annopref.MetricsLog.__call__

    def timed_row(self, step, metrics):  # the recipe's own log call, with a clock reading beside it
        marks.append((step, time.perf_counter(), time.process_time()))
        log_row(self, step, metrics)

    sac_annopref.MetricsLog.__call__ = timed_row
    sac_annopref.run(cfg)
    first = next(m for m in marks if m[0] >= init)
    last = [m for m in marks if m[0] < frames][-1]
    return {"steps": last[0] - first[0], "wall": last[1] - first[1], "cpu": last[2] - first[2]}


def measure_floor(frames: int, init: int) -> dict:
    """Times ``frames - init`` steps of :data:`LOOPS`' ``floor``: the physics and the update's matmuls alone."""
    import numpy as np
    from dm_control import suite

    from benchmarks._common import quick_config, random_batch
    from benchmarks._op_breakdown import record_matmuls, replay_matmuls
    from recipes.envs import env_dims, make_base_env
    from recipes.sac_agent import SACAgent

    cfg = quick_config(frames, init, "method=sac", "optim.compile=false")
    obs_dim, act_dim = env_dims(cfg.env)
    spec_env = make_base_env(cfg.env)
    agent = SACAgent(obs_dim, act_dim, spec_env.action_spec, cfg)
    spec_env.close()
    matmuls = replay_matmuls(
        record_matmuls(lambda: agent.update(random_batch(cfg.optim.batch_size, obs_dim, act_dim, 0)))
    )
    domain, task = cfg.env.name.split("-", 1)
    env = suite.load(domain, task, task_kwargs={"random": 0})
    bounds = env.action_spec()
    actions = np.random.default_rng(0).uniform(bounds.minimum, bounds.maximum, (1000, act_dim))
    env.reset()

    def step(t: int) -> None:
        for _ in range(cfg.env.frame_skip):
            if env.step(actions[t % 1000]).last():
                env.reset()
        matmuls()

    for t in range(20):  # warm-up
        step(t)
    wall, cpu = time.perf_counter(), time.process_time()
    for t in range(frames - init):
        step(t)
    return {"steps": frames - init, "wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu}


def time_updates(rounds: int) -> None:
    """CPU ms per ``SACAgent.update`` for slow / fast / fast+compile, quick and paper sizes, interleaved."""
    import torch

    from benchmarks._common import machine_line, quick_config
    from recipes.envs import env_dims, make_env
    from recipes.sac_agent import SACAgent

    torch.set_num_threads(1)
    print(machine_line(), time.strftime("%Y-%m-%d %H:%M"))
    paths = {
        "slow": ["optim.fast_update=false", "optim.compile=false"],
        "fast": ["optim.compile=false"],
        "fast+compile": ["optim.compile=true"],
    }
    for label, sizes in (
        ("quick preset: 256x2, batch 256", ["preset=quick"]),
        ("paper: 1024x2, batch 512", ["preset=quick", "network.num_cells=[1024,1024]", "optim.batch_size=512"]),
    ):
        cfg = quick_config(2000, 1000, "method=sac", *sizes)
        obs_dim, act_dim = env_dims(cfg.env)
        env = make_env(cfg.env, cfg.env.seed)
        data = env.rollout(2000, break_when_any_done=False).exclude("loc", "scale")
        env_spec = env.action_spec
        env.close()
        batches = [data[torch.randint(0, 2000, (cfg.optim.batch_size,))] for _ in range(8)]
        agents = {}
        for name, overrides in paths.items():
            torch.manual_seed(0)
            agents[name] = SACAgent(
                obs_dim, act_dim, env_spec, quick_config(2000, 1000, "method=sac", *sizes, *overrides)
            )
            for b in batches[:3]:  # warm-up (and compilation)
                agents[name].update(b)
        n = 40 if cfg.optim.batch_size <= 256 else 6
        cpu = {name: [] for name in agents}
        names = list(agents)
        for r in range(rounds):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                c0 = time.process_time()
                for i in range(n):
                    agents[name].update(batches[i % len(batches)])
                cpu[name].append((time.process_time() - c0) / n * 1e3)
        print(f"\n{label} ({rounds} rounds of {n} updates, load {os.getloadavg()[0]:.2f}):")
        for name in names:
            ratio = statistics.median(a / b for a, b in zip(cpu["slow"], cpu[name]))
            print(f"  {name:14s} {statistics.median(cpu[name]):7.1f} ms CPU per update   slow / this: x{ratio:.2f}")


def child(args) -> None:
    import torch

    torch.set_num_threads(1)
    load_start = os.getloadavg()[0]
    if args.child == "example-real":
        from benchmarks._sac_example import measure_real_example

        result = measure_real_example(args.torchrl_sac, args.frames, args.init, args.example_frames_per_batch)
    elif args.child == "floor":
        result = measure_floor(args.frames, args.init)
    elif args.child.startswith("example"):
        from benchmarks._sac_example import measure_example

        result = measure_example(args.frames, args.init, args.example_frames_per_batch, args.child == "example-compile")
    else:
        method, _, variant = args.child.partition("-")
        result = measure_recipe(method, args.frames, args.init, *VARIANTS[variant])
    result.update(loop=args.child, load=[load_start, os.getloadavg()[0]], threads=torch.get_num_threads())
    print("RESULT " + json.dumps(result), flush=True)


# (a, b) of each ratio a / b printed, where both loops ran
RATIOS = (
    ("sac", "example"),
    ("annopref", "example-real"),
    ("floor", "example-real"),
    ("annopref", "floor"),
    ("example", "example-real"),
    ("annopref-fpb10", "annopref"),
    ("annopref-2threads", "annopref"),
    ("annopref-2workers", "annopref"),
    ("pebble", "example"),
    ("annopref", "example"),
    ("annopref-paperloss", "example"),
    ("annopref", "sac"),
    ("annopref", "pebble"),
    ("sac-eager", "example"),
    ("annopref-eager", "example"),
    ("sac", "sac-eager"),
    ("sac", "sac-slow"),
    ("annopref", "annopref-slow"),
    ("sac-slow", "example"),
    ("annopref-slow", "example"),
    ("example-compile", "example"),
    ("annopref", "example-compile"),
    ("sac-4envs", "example"),
    ("annopref-4envs", "example"),
    ("sac-4envs", "sac"),
    ("annopref-4envs", "annopref"),
)


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10000)
    parser.add_argument("--init", type=int, default=1000, help="random seed frames (and state-entropy frames)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--loops", default="example,sac,annopref")
    parser.add_argument("--example-frames-per-batch", type=int, default=1000, help="the example's default: 1000")
    parser.add_argument("--torchrl-sac", help="TorchRL's sota-implementations/sac folder, for the example-real loop")
    parser.add_argument("--updates", action="store_true", help="time SACAgent.update alone (see above)")
    parser.add_argument("--child", choices=LOOPS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not (args.child or args.updates):
        for loop in args.loops.split(","):
            if loop not in LOOPS:
                parser.error(f"unknown loop {loop!r}; choose from {LOOPS}")
    return args


def run_loop(loop: str, args, env: dict) -> dict:
    """One loop in a fresh process (this script's ``--child``); returns its result."""
    cmd = [
        sys.executable,
        __file__,
        "--child",
        loop,
        "--frames",
        str(args.frames),
        "--init",
        str(args.init),
        "--example-frames-per-batch",
        str(args.example_frames_per_batch),
        *(["--torchrl-sac", args.torchrl_sac] if args.torchrl_sac else []),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if line is None:
        sys.exit(f"{loop} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return json.loads(line[len("RESULT ") :])


def run_rounds(args, loops: list[str]) -> dict[str, list[dict]]:
    """The loops interleaved over ``args.rounds`` rounds (order rotated each round), a line per loop and round."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    results: dict[str, list[dict]] = {loop: [] for loop in loops}
    for r in range(args.rounds):
        order = loops[r % len(loops) :] + loops[: r % len(loops)]
        for loop in order:
            res = run_loop(loop, args, env)
            results[loop].append(res)
            print(
                f"round {r + 1} {loop:16s} {res['steps'] / res['wall']:6.1f} env steps/s   "
                f"{1e3 * res['cpu'] / res['steps']:6.1f} ms CPU/step   ({res['steps']} steps in {res['wall']:.0f} s, "
                f"load {res['load'][0]:.1f} -> {res['load'][1]:.1f})",
                flush=True,
            )
    return results


def report(results: dict[str, list[dict]], loops: list[str], rounds: int) -> None:
    """Medians over rounds per loop, then the ratios of :data:`RATIOS` between the loops that ran."""

    def fps(loop, r):
        return results[loop][r]["steps"] / results[loop][r]["wall"]

    def cpu_per_step(loop, r):  # the whole process's CPU time: both threads' for a two-thread loop
        return results[loop][r]["cpu"] / results[loop][r]["steps"]

    print("\nmedians over rounds:")
    for loop in loops:
        rates = [fps(loop, r) for r in range(rounds)]
        cpu = [1e3 * x["cpu"] / x["steps"] for x in results[loop]]
        print(
            f"  {loop:16s} {statistics.median(rates):6.1f} env steps/s (runs {min(rates):.1f}-{max(rates):.1f})   "
            f"{statistics.median(cpu):6.1f} ms CPU/step"
        )
    print("ratios (median of per-round ratios of env steps/s, every round shown; and of CPU time per step):")
    for a, b in RATIOS:
        if a not in loops or b not in loops:
            continue
        ratios = [fps(a, r) / fps(b, r) for r in range(rounds)]
        cpu_ratios = [cpu_per_step(b, r) / cpu_per_step(a, r) for r in range(rounds)]
        print(
            f"  {a} / {b}: x{statistics.median(ratios):.2f} (rounds {', '.join(f'{x:.2f}' for x in ratios)}); "
            f"by CPU time per step x{statistics.median(cpu_ratios):.2f} ({', '.join(f'{x:.2f}' for x in cpu_ratios)})"
        )


def main():
    args = parse_args()
    if args.child:
        return child(args)
    if args.updates:
        return time_updates(args.rounds)
    loops = args.loops.split(",")
    from benchmarks._common import machine_line

    print(machine_line().replace("torch threads", "torch threads here"), "; each loop: 1 thread, own process")
    print(
        f"walker-walk, action repeat 4, 256x2 nets, batch 256, UTD 1, {args.frames} frames, {args.init} seed frames, "
        f"{args.rounds} rounds, {time.strftime('%Y-%m-%d %H:%M')}\n",
        flush=True,
    )
    report(run_rounds(args, loops), loops, args.rounds)
    print(f"\nload average at the end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
