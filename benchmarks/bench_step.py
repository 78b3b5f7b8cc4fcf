"""Where one step of the recipe goes, and how close its SAC update is to the machine's matmul limit.

    python benchmarks/bench_step.py --profile [--method annopref] [--frames 6000] [--init 1000] [overrides ...]
    python benchmarks/bench_step.py --flops [--rounds 5]

``--profile`` runs ``recipes/sac_annopref.py preset=quick`` (one torch thread, the preset's sizes,
``method=annopref`` unless told) with a clock around each part of the step and prints each part's
share of the CPU time (``time.process_time``) between the recipe's metrics rows at ``--init`` and the last one before
``--frames`` (the random seed steps, start-up and the end excluded; the window holds the
state-entropy pre-training and the feedback rounds that fall in it). Each part's time is
*exclusive*: a clock inside another (the learned reward inside the env step inside the
Collector) is taken out of the outer one. The parts:

- ``SAC update``: ``SACAgent.update`` (losses, backward, Adam, target update);
- ``replay sample``, ``replay extend``: the replay buffer's ``sample`` and ``extend``;
- ``state-entropy reward``: the k-NN reward of PEBBLE's pre-training (its steps only);
- ``env physics``: dm_control's own ``Environment.step`` / ``reset`` (MuJoCo and the task's Python);
- ``env wrapper + transforms``: TorchRL's ``DMControlEnv`` and ``TransformedEnv`` steps around the
  physics (numpy to tensors, ``CatTensors``, ``DoubleToFloat``, ``StepCounter``) and
  ``EnvBase.step_and_maybe_reset``'s own work;
- ``policy forward``: ``SACAgent.act`` (the exploration action);
- ``learned-reward transform``: ``RewardModelTransform._step`` (the ensemble on each transition);
- ``Collector machinery``: what is left of each of the ``Collector``'s iterations;
- ``feedback pool``: ``PreferenceFeedback.extend`` (the query pool's per-batch work);
- ``feedback rounds``: ``PreferenceFeedback.run_round`` (queries, labels, reward training, relabelling)
  and the checkpoint taken before each round;
- ``episode bookkeeping``: the loop's ``EpisodeReturns.add`` and ``EpisodeEnds``;
- ``logging``: ``MetricsLog`` rows and the loss read-back;
- ``loop body, rest``: the rest of the window (the batch's ``select``/``reshape``, the progress bar).

Each clock costs about a microsecond a call, a few calls a step. ``--flops`` counts the FLOPs of
one ``SACAgent.update`` (``torch.utils.flop_counter.FlopCounterMode``), records the shapes of its
matmuls, times each of them alone and a square matmul in the same process, and prints the update's
fraction of the FLOP floor at the quick preset's sizes (256x2, batch 256) and at the paper's (1024x2,
batch 512), for the eager and the compiled fused update.
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import statistics
import time

PARTS = (
    "SAC update",
    "replay sample",
    "state-entropy reward",
    "env physics",
    "env wrapper + transforms",
    "policy forward",
    "learned-reward transform",
    "Collector machinery",
    "replay extend",
    "feedback pool",
    "feedback rounds",
    "episode bookkeeping",
    "logging",
)


class ExclusiveClock:
    """CPU seconds per part (``time.process_time``: waits for a core shared with other jobs are not
    counted), each call's time less that of the clocked calls inside it."""

    def __init__(self):
        self.seconds = collections.defaultdict(float)
        self.calls = collections.defaultdict(int)
        self._inner = []  # per open call: seconds spent in clocked calls inside it

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()

    def _close(self, part: str, start: float) -> None:
        elapsed = time.process_time() - start
        self.seconds[part] += elapsed - self._inner.pop()
        self.calls[part] += 1
        if self._inner:
            self._inner[-1] += elapsed

    def wrap(self, owner, name: str, part: str) -> None:
        """Replaces ``owner.name`` (a class's method) by a clocked call of it."""
        fn = getattr(owner, name)

        def clocked(*args, **kwargs):
            self._inner.append(0.0)
            start = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self._close(part, start)

        setattr(owner, name, clocked)

    def wrap_iterator(self, owner, name: str, part: str) -> None:
        """Replaces ``owner.name`` (a method returning an iterator) by one whose every ``next`` is clocked."""
        fn = getattr(owner, name)
        clock = self

        def clocked(*args, **kwargs):
            iterator = iter(fn(*args, **kwargs))
            while True:
                clock._inner.append(0.0)
                start = time.process_time()
                try:
                    item = next(iterator)
                except StopIteration:
                    clock._inner.pop()
                    return
                clock._close(part, start)
                yield item

        setattr(owner, name, clocked)


def clock_recipe_parts() -> ExclusiveClock:
    """An :class:`ExclusiveClock` around each part of the recipe's step (the parts of the module docstring)."""
    from dm_control.rl import control
    from torchrl.collectors import Collector
    from torchrl.data import ReplayBuffer
    from torchrl.envs import DMControlEnv, EnvBase, TransformedEnv

    from recipes import sac_annopref
    from recipes.sac_agent import SACAgent
    from torchrl_annopref import PreferenceFeedback, RewardModelTransform, StateEntropyReward

    clock = ExclusiveClock()
    for owner, name, part in (
        (SACAgent, "update", "SAC update"),
        (ReplayBuffer, "sample", "replay sample"),
        (ReplayBuffer, "extend", "replay extend"),
        (StateEntropyReward, "forward", "state-entropy reward"),
        (control.Environment, "step", "env physics"),
        (control.Environment, "reset", "env physics"),
        (DMControlEnv, "_step", "env wrapper + transforms"),
        (TransformedEnv, "_step", "env wrapper + transforms"),
        (EnvBase, "step_and_maybe_reset", "env wrapper + transforms"),
        (SACAgent, "act", "policy forward"),
        (RewardModelTransform, "_step", "learned-reward transform"),
        (PreferenceFeedback, "extend", "feedback pool"),
        (PreferenceFeedback, "run_round", "feedback rounds"),
        (sac_annopref.Checkpointer, "save", "feedback rounds"),
        (sac_annopref.EpisodeReturns, "add", "episode bookkeeping"),
        (sac_annopref.EpisodeEnds, "__call__", "episode bookkeeping"),
    ):
        clock.wrap(owner, name, part)
    clock.wrap(sac_annopref, "loss_metrics", "logging")
    clock.wrap_iterator(Collector, "iterator", "Collector machinery")
    return clock


def clock_rows(clock: ExclusiveClock, init: int) -> list:
    """Makes the recipe's metrics rows the window's clock: from the first at step ``init`` on, each appends
    ``(step, CPU time, wall time, seconds per part, calls per part)`` to the list returned (the clock reset at the
    first, the row's own time counted as logging)."""
    from recipes import sac_annopref

    marks = []
    log_row = sac_annopref.MetricsLog.__call__

    def timed_row(self, step, metrics):
        start = time.process_time()
        if step >= init and not marks:
            clock.reset()
        log_row(self, step, metrics)
        if step >= init:
            clock.seconds["logging"] += time.process_time() - start
            marks.append((step, time.process_time(), time.perf_counter(), dict(clock.seconds), dict(clock.calls)))

    sac_annopref.MetricsLog.__call__ = timed_row
    return marks


def profile(args) -> None:
    import torch

    from benchmarks._common import machine_line, quick_config
    from recipes import sac_annopref

    clock = clock_recipe_parts()
    marks = clock_rows(clock, args.init)
    cfg = quick_config(args.frames, args.init, f"method={args.method}", *args.overrides)
    load = os.getloadavg()[0]
    sac_annopref.run(cfg)
    (step0, t0, w0, _, _), (step1, t1, w1, seconds, calls) = marks[0], [m for m in marks if m[0] < args.frames][-1]
    steps, cpu = step1 - step0, t1 - t0
    print(machine_line(), f"| torch threads in the run {torch.get_num_threads()}", time.strftime("%Y-%m-%d %H:%M"))
    print(
        f"method={args.method}, quick preset, steps {step0}-{step1} ({steps} steps, {cpu:.1f} s CPU, {w1 - w0:.1f} s "
        f"wall, {steps / (w1 - w0):.1f} env steps/s), load {load:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    print(f"overrides: {' '.join(args.overrides) or 'none'}\n")
    print_parts(seconds, calls, steps, cpu)


def print_parts(seconds: dict, calls: dict, steps: int, cpu: float) -> None:
    """The profile's table: each part's CPU ms and share per step, then what lies outside the SAC update."""
    print("| part | CPU ms per step | share of the step | calls per step |")
    print("|---|---|---|---|")
    rest = cpu - sum(seconds.values())
    for part in PARTS:
        if part in seconds:
            print(
                f"| {part} | {1e3 * seconds[part] / steps:.2f} | {100 * seconds[part] / cpu:.1f} % | "
                f"{calls.get(part, 0) / steps:.2f} |"
            )
    print(f"| loop body, rest | {1e3 * rest / steps:.2f} | {100 * rest / cpu:.1f} % | |")
    print(f"| **whole step** | **{1e3 * cpu / steps:.2f}** | 100 % | |")
    outside = cpu - seconds.get("SAC update", 0.0)
    print(f"\neverything outside the SAC update: {1e3 * outside / steps:.2f} ms per step, {100 * outside / cpu:.1f} %")


def time_calls(fns: dict, rounds: int, seconds: float = 0.3) -> dict[str, list[float]]:
    """CPU seconds per call of each function in each of ``rounds`` interleaved rounds of ~``seconds`` each."""
    times = {name: [] for name in fns}
    repeats = {}
    for name, fn in fns.items():
        start = time.process_time()
        fn()
        repeats[name] = max(1, int(seconds / max(time.process_time() - start, 1e-6)))
    names = list(fns)
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            start = time.process_time()
            for _ in range(repeats[name]):
                fns[name]()
            times[name].append((time.process_time() - start) / repeats[name])
    return times


def update_against_floor(label: str, sizes: list[str], rounds: int) -> None:
    """Prints the rows of one size: counted FLOPs, the updates' times and their fractions of the floors."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from benchmarks._common import quick_config, random_batch
    from benchmarks._op_breakdown import record_matmuls, replay_matmuls
    from recipes.envs import env_dims, make_base_env
    from recipes.sac_agent import SACAgent

    cfg = quick_config(2000, 1000, "method=sac", *sizes)
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_base_env(cfg.env)
    spec = env.action_spec
    env.close()
    batches = [random_batch(cfg.optim.batch_size, obs_dim, act_dim, seed) for seed in range(4)]
    agents = {}
    for name, overrides in (("fused eager", ["optim.compile=false"]), ("fused compiled", ["optim.compile=true"])):
        torch.manual_seed(0)
        agents[name] = SACAgent(obs_dim, act_dim, spec, quick_config(2000, 1000, "method=sac", *sizes, *overrides))
        for b in batches:  # warm-up (and compilation)
            agents[name].update(b)
    eager = agents["fused eager"]
    counter = FlopCounterMode(display=False)
    with counter:
        eager.update(batches[0])
    total = counter.get_total_flops()
    calls = record_matmuls(functools.partial(eager.update, batches[1]))
    n = int(cfg.network.num_cells[0])  # the square matmul of the hidden width
    a, b = torch.randn(n, n), torch.randn(n, n)
    fns = {"square": functools.partial(torch.mm, a, b), "matmuls alone": replay_matmuls(calls)}
    fns.update({name: functools.partial(agent.update, batches[2]) for name, agent in agents.items()})
    times = time_calls(fns, rounds)
    rate = statistics.median(2 * n**3 / t for t in times["square"])
    alone = statistics.median(times["matmuls alone"])
    print(
        f"| {label} | {total / 1e9:.3f} ({len(calls)} matmuls) | {rate / 1e9:.1f} | {1e3 * total / rate:.2f} | "
        f"{1e3 * alone:.2f} | | | |"
    )
    for name in agents:
        ms = statistics.median(times[name])
        floor = statistics.median(total / (2 * n**3) * t / u for t, u in zip(times["square"], times[name]))
        own = statistics.median(m / u for m, u in zip(times["matmuls alone"], times[name]))
        print(f"| | | | | | {name}: {1e3 * ms:.2f} | **{100 * floor:.0f} %** | {100 * own:.0f} % |")


def flops(args) -> None:
    """The fused update's counted FLOPs and time against its floors, at the quick preset's and the paper's sizes."""
    from benchmarks._common import machine_line

    print(machine_line(), time.strftime("%Y-%m-%d %H:%M"), f"| {args.rounds} interleaved rounds\n")
    print(
        "| sizes | GFLOP per update (counted) | square matmul GFLOP/s | floor at that rate (ms) | "
        "its matmuls alone (ms) | update (ms) | fraction of the floor | fraction of its matmuls alone |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for label, sizes in (
        ("quick preset: 256x2, batch 256", ["network.num_cells=[256,256]", "optim.batch_size=256"]),
        ("paper: 1024x2, batch 512", ["network.num_cells=[1024,1024]", "optim.batch_size=512"]),
    ):
        update_against_floor(label, sizes, args.rounds)
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")


def collector_step(args) -> None:
    """CPU ms per ``Collector`` step (env, exploration policy, learned reward) with the env on device ``cpu``
    (as the recipe made it before) and device-less (as it makes it now), interleaved, same nets."""
    import torch
    from torchrl.collectors import Collector

    from benchmarks._common import machine_line, quick_config
    from recipes.envs import env_dims, make_env
    from recipes.reward_learning import make_reward_learning
    from recipes.sac_agent import SACAgent

    cfg = quick_config(args.frames, args.init, "method=annopref")
    obs_dim, act_dim = env_dims(cfg.env)
    ensemble, _, _ = make_reward_learning(obs_dim, act_dim, cfg, cfg.seed, "cpu")
    iterators = {}
    for name in ("env on device cpu (before)", "device-less env (the recipe now)"):
        env = make_env(cfg.env, cfg.env.seed, ensemble)
        agent = SACAgent(obs_dim, act_dim, env.action_spec_unbatched, cfg)
        device = torch.device("cpu") if "before" in name else env.device  # a Collector on cpu moves the env there
        collector = Collector(
            env, agent.act, frames_per_batch=1, total_frames=-1, trust_policy=True, track_traj_ids=False, device=device
        )
        iterators[name] = iter(collector)
    steps = 200
    times = time_calls({name: functools.partial(_steps, it, steps) for name, it in iterators.items()}, args.rounds)
    print(machine_line(), time.strftime("%Y-%m-%d %H:%M"), f"| {args.rounds} interleaved rounds of {steps} steps")
    before, after = times.values()
    for name, t in times.items():
        print(
            f"  {name:34s} {1e3 * statistics.median(t) / steps:.3f} ms CPU per step (rounds: "
            + ", ".join(f"{1e3 * x / steps:.2f}" for x in t)
            + ")"
        )
    print(
        f"  before / after: x{statistics.median(b / a for b, a in zip(before, after)):.3f} "
        f"(rounds {min(b / a for b, a in zip(before, after)):.3f}-{max(b / a for b, a in zip(before, after)):.3f})"
    )


def _steps(iterator, count: int) -> None:
    for _ in range(count):
        next(iterator)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", action="store_true", help="the share of each part of a recipe step")
    parser.add_argument("--flops", action="store_true", help="the update against its FLOP floor")
    parser.add_argument("--collector", action="store_true", help="a Collector step, env on cpu vs device-less")
    parser.add_argument("--method", default="annopref", choices=("annopref", "pebble", "sac"))
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--init", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("overrides", nargs="*", help="recipe config overrides (key=value)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    if args.profile:
        profile(args)
    if args.flops:
        flops(args)
    if args.collector:
        collector_step(args)
    if not (args.profile or args.flops or args.collector):
        parser.error("give --profile, --flops or --collector")


if __name__ == "__main__":
    main()
