"""Env steps/s of the recipe against TorchRL's own SAC example, side by side.

    python benchmarks/bench_recipe.py [--frames 10000] [--init 1000] [--rounds 2] [--loops example,sac,annopref]

Loops (``--loops``, comma-separated):

- ``example``: TorchRL's SAC example (``sota-implementations/sac/sac.py`` and
  ``utils.py`` in TorchRL's repository; it is not in the pip package),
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
  checkout; it is not in the wheel) with one env, walker-walk through its ``dm_control`` branch (action
  repeat 1, as it makes the env), the quick preset's replay size and seed frames, no logger; timed
  over the same window (see :func:`measure_real_example`).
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
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECIPES = HERE.parent / "recipes"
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
)
LOG_EVERY = 250  # one quick-preset episode (1000 physics steps / action repeat 4)


def quick_config(frames: int, init: int, *overrides):
    """The quick preset over ``frames`` steps, no evaluation or checkpoint inside them, a metrics row per episode."""
    from benchmarks._common import recipe_config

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


def measure_recipe(method: str, frames: int, init: int, *overrides) -> dict:
    """Runs the recipe; times the window between its metrics rows at ``init`` and the last one before ``frames``."""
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


def measure_example(frames: int, init: int, frames_per_batch: int, compile_update: bool) -> dict:
    """TorchRL's SAC example loop (see the module docstring), timed after its first update burst."""
    import numpy as np
    import torch
    from tensordict import TensorDict
    from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl._utils import compile_with_warmup
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs import (
        CatTensors,
        Compose,
        DMControlEnv,
        DoubleToFloat,
        EnvCreator,
        InitTracker,
        ParallelEnv,
        RewardSum,
        StepCounter,
        TransformedEnv,
    )
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers

    from recipes.envs import max_episode_steps

    cfg = quick_config(frames, init, "method=sac")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)

    # Env as the example makes it: DMC + CatTensors in a one-worker ParallelEnv (serial), then its transforms.
    def env_maker(env_cfg):
        domain, task = env_cfg.name.split("-", 1)
        base = DMControlEnv(domain, task, frame_skip=env_cfg.frame_skip)
        return TransformedEnv(base, CatTensors(in_keys=list(base.observation_spec.keys()), out_key="observation"))

    parallel = ParallelEnv(1, EnvCreator(functools.partial(env_maker, cfg.env)), serial_for_single=True)
    parallel.set_seed(cfg.env.seed)
    env = TransformedEnv(
        parallel, Compose(InitTracker(), StepCounter(max_episode_steps(cfg.env)), DoubleToFloat(), RewardSum())
    )

    # Agent as the example's make_sac_agent: lazy MLPs initialised on a fake tensordict.
    action_spec = env.action_spec_unbatched
    actor_net = nn.Sequential(
        MLP(num_cells=list(cfg.network.num_cells), out_features=2 * action_spec.shape[-1], activation_class=nn.ReLU),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )
    qvalue = ValueOperator(
        MLP(num_cells=list(cfg.network.num_cells), out_features=1, activation_class=nn.ReLU),
        in_keys=["action", "observation"],
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        fake = env.fake_tensordict()
        actor(fake)
        qvalue(fake)

    # Loss, target updater and optimisers as its make_loss_module / make_sac_optimizer.
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=cfg.optim.alpha_init,
    )
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    target_updater = SoftUpdate(loss, eps=1 - cfg.optim.tau)
    optimizer = group_optimizers(
        torch.optim.Adam(
            list(loss.actor_network_params.flatten_keys().values()), lr=cfg.optim.lr, weight_decay=0.0, eps=1e-8
        ),
        torch.optim.Adam(
            list(loss.qvalue_network_params.flatten_keys().values()), lr=cfg.optim.lr, weight_decay=0.0, eps=1e-8
        ),
        torch.optim.Adam([loss.log_alpha], lr=3.0e-4),
    )

    def update(sampled):
        loss_td = loss(sampled)
        (loss_td["loss_actor"] + loss_td["loss_qvalue"] + loss_td["loss_alpha"]).sum().backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        target_updater.step()
        return loss_td.detach()

    compile_mode = "reduce-overhead" if compile_update else None  # the example's choice without cudagraphs
    if compile_update:
        update = compile_with_warmup(update, mode=compile_mode, warmup=1)
    collector = Collector(
        env,
        actor,
        init_random_frames=init,
        frames_per_batch=frames_per_batch,
        total_frames=frames,
        device=torch.device("cpu"),
        compile_policy={"mode": compile_mode} if compile_mode else False,
        cudagraph_policy=False,
    )
    collector.set_seed(cfg.env.seed)
    replay = TensorDictReplayBuffer(
        pin_memory=False, prefetch=3, storage=LazyTensorStorage(cfg.replay_buffer.size), batch_size=cfg.optim.batch_size
    )
    num_updates = int(frames_per_batch * cfg.optim.utd_ratio)

    collected = 0
    start = None
    collector_iter = iter(collector)
    for _ in range(len(collector)):
        tensordict = next(collector_iter)
        collector.update_policy_weights_()
        replay.extend(tensordict.reshape(-1))
        collected += tensordict.numel()
        updated = collected >= init
        if updated:
            losses = TensorDict(batch_size=[num_updates])
            for i in range(num_updates):
                sampled = replay.sample()
                torch.compiler.cudagraph_mark_step_begin()
                loss_td = update(sampled).clone()
                losses[i] = loss_td.select("loss_actor", "loss_qvalue", "loss_alpha")
        # The example's per-iteration metrics (it hands them to its logger).
        done = tensordict["next", "done"]
        episode_end = done if done.any() else tensordict["next", "truncated"]
        metrics = {"train/reward": tensordict["next", "episode_reward"][episode_end]}
        if updated:
            losses = losses.mean()
            metrics.update(q_loss=losses.get("loss_qvalue"), alpha=loss_td["alpha"], entropy=loss_td["entropy"])
            if start is None:  # the window opens after the first update burst
                start, start_cpu, start_frames = time.perf_counter(), time.process_time(), collected
    end, end_cpu = time.perf_counter(), time.process_time()
    collector.shutdown()
    return {"steps": collected - start_frames, "wall": end - start, "cpu": end_cpu - start_cpu}


def measure_real_example(sac_dir: str | None, frames: int, init: int, frames_per_batch: int) -> dict:
    """TorchRL's own ``sota-implementations/sac/sac.py`` (from ``sac_dir``, a TorchRL checkout's folder),
    on walker-walk with one env and no logger, timed as :func:`measure_example` times its re-creation.

    Its own config except: dm_control's walker-walk (its ``env_maker`` passes no action repeat, so
    each env step is one physics step, where the recipe's and the re-creation's are four), one env
    (``env_per_collector=1``), the quick preset's replay size, seed frames ``init``, no logger and no
    evaluation inside the window. The window opens at its second ``Collector`` iteration (after the
    first update burst) and closes at ``collector.shutdown()``.
    """
    import runpy

    from torchrl.collectors import Collector

    if sac_dir is None:
        sys.exit("example-real needs --torchrl-sac DIR: TorchRL's sota-implementations/sac folder (not in its wheel)")
    marks, end = [], []  # a clock reading before each batch is asked for; one at the first shutdown
    iterator, shutdown = Collector.iterator, Collector.shutdown

    def timed_iterator(self):
        inner = iterator(self)
        while True:
            marks.append((time.perf_counter(), time.process_time()))
            try:
                yield next(inner)
            except StopIteration:
                marks.pop()
                return

    def timed_shutdown(self, *a, **k):
        if not end:
            end.append((time.perf_counter(), time.process_time()))
        return shutdown(self, *a, **k)

    Collector.iterator, Collector.shutdown = timed_iterator, timed_shutdown
    run_dir = tempfile.mkdtemp()
    sys.argv = [
        "sac.py",
        "env.library=dm_control",
        "env.name=walker",
        "env.task=walk",
        "collector.env_per_collector=1",
        f"collector.total_frames={frames}",
        f"collector.init_random_frames={init}",
        f"collector.frames_per_batch={frames_per_batch}",
        "collector.device=cpu",
        "network.device=cpu",
        "replay_buffer.size=100000",
        "logger.backend=",
        f"logger.eval_iter={10 * frames}",
        f"hydra.run.dir={run_dir}",
    ]
    sys.path.insert(0, str(Path(sac_dir).resolve()))
    runpy.run_path(str(Path(sac_dir) / "sac.py"), run_name="__main__")
    (start, start_cpu), (stop, stop_cpu) = marks[1], end[0]
    # the window: every batch but the first, with its updates
    return {"steps": (len(marks) - 1) * frames_per_batch, "wall": stop - start, "cpu": stop_cpu - start_cpu}


def time_updates(rounds: int) -> None:
    """CPU ms per ``SACAgent.update`` for slow / fast / fast+compile, quick and paper sizes, interleaved."""
    import torch

    from benchmarks._common import machine_line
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
        result = measure_real_example(args.torchrl_sac, args.frames, args.init, args.example_frames_per_batch)
    elif args.child.startswith("example"):
        result = measure_example(args.frames, args.init, args.example_frames_per_batch, args.child == "example-compile")
    else:
        method, _, variant = args.child.partition("-")
        result = measure_recipe(method, args.frames, args.init, *VARIANTS[variant])
    result.update(loop=args.child, load=[load_start, os.getloadavg()[0]], threads=torch.get_num_threads())
    print("RESULT " + json.dumps(result), flush=True)


def main():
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
    if args.child:
        return child(args)
    if args.updates:
        return time_updates(args.rounds)
    loops = args.loops.split(",")
    for loop in loops:
        if loop not in LOOPS:
            parser.error(f"unknown loop {loop!r}; choose from {LOOPS}")
    from benchmarks._common import machine_line

    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    print(machine_line().replace("torch threads", "torch threads here"), "; each loop: 1 thread, own process")
    print(
        f"walker-walk, action repeat 4, 256x2 nets, batch 256, UTD 1, {args.frames} frames, {args.init} seed frames, "
        f"{args.rounds} rounds, {time.strftime('%Y-%m-%d %H:%M')}\n",
        flush=True,
    )
    results: dict[str, list[dict]] = {loop: [] for loop in loops}
    for r in range(args.rounds):
        order = loops[r % len(loops) :] + loops[: r % len(loops)]
        for loop in order:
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
            res = json.loads(line[len("RESULT ") :])
            results[loop].append(res)
            print(
                f"round {r + 1} {loop:16s} {res['steps'] / res['wall']:6.1f} env steps/s   "
                f"{1e3 * res['cpu'] / res['steps']:6.1f} ms CPU/step   ({res['steps']} steps in {res['wall']:.0f} s, "
                f"load {res['load'][0]:.1f} -> {res['load'][1]:.1f})",
                flush=True,
            )

    def fps(loop, r):
        return results[loop][r]["steps"] / results[loop][r]["wall"]

    def cpu_per_step(loop, r):  # the whole process's CPU time: both threads' for a two-thread loop
        return results[loop][r]["cpu"] / results[loop][r]["steps"]

    print("\nmedians over rounds:")
    for loop in loops:
        rates = [fps(loop, r) for r in range(args.rounds)]
        cpu = [1e3 * x["cpu"] / x["steps"] for x in results[loop]]
        print(
            f"  {loop:16s} {statistics.median(rates):6.1f} env steps/s (runs {min(rates):.1f}-{max(rates):.1f})   "
            f"{statistics.median(cpu):6.1f} ms CPU/step"
        )
    print("ratios (median of per-round ratios of env steps/s, every round shown; and of CPU time per step):")
    pairs = [
        (a, b)
        for a, b in [
            ("sac", "example"),
            ("annopref", "example-real"),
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
        ]
        if a in loops and b in loops
    ]
    for a, b in pairs:
        ratios = [fps(a, r) / fps(b, r) for r in range(args.rounds)]
        cpu_ratios = [cpu_per_step(b, r) / cpu_per_step(a, r) for r in range(args.rounds)]
        print(
            f"  {a} / {b}: x{statistics.median(ratios):.2f} (rounds {', '.join(f'{x:.2f}' for x in ratios)}); "
            f"by CPU time per step x{statistics.median(cpu_ratios):.2f} ({', '.join(f'{x:.2f}' for x in cpu_ratios)})"
        )
    print(f"\nload average at the end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
