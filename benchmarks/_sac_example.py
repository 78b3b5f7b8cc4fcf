"""TorchRL's SAC example as ``benchmarks/bench_recipe.py`` times it: re-created here (the ``example`` and
``example-compile`` loops) or run from a TorchRL checkout (``example-real``). What each keeps of the example, and
what it leaves out, is in that script's docstring."""

from __future__ import annotations

import functools
import runpy
import sys
import tempfile
import time
from pathlib import Path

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

from benchmarks._common import quick_config
from recipes.envs import max_episode_steps


def example_env(cfg):
    """Env as the example makes it: DMC + CatTensors in a one-worker ParallelEnv (serial), then its transforms."""

    def env_maker(env_cfg):
        domain, task = env_cfg.name.split("-", 1)
        base = DMControlEnv(domain, task, frame_skip=env_cfg.frame_skip)
        return TransformedEnv(base, CatTensors(in_keys=list(base.observation_spec.keys()), out_key="observation"))

    parallel = ParallelEnv(1, EnvCreator(functools.partial(env_maker, cfg.env)), serial_for_single=True)
    parallel.set_seed(cfg.env.seed)
    return TransformedEnv(
        parallel, Compose(InitTracker(), StepCounter(max_episode_steps(cfg.env)), DoubleToFloat(), RewardSum())
    )


def example_agent(env, cfg):
    """Actor and Q-network as the example's make_sac_agent: lazy MLPs initialised on a fake tensordict."""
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
    return actor, qvalue


def example_update(actor, qvalue, cfg, compile_mode: str | None):
    """One update as the example's: loss, target updater and optimisers as its make_loss_module /
    make_sac_optimizer, compiled with ``compile_mode`` unless it is None."""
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

    if compile_mode:
        update = compile_with_warmup(update, mode=compile_mode, warmup=1)
    return update


def measure_example(frames: int, init: int, frames_per_batch: int, compile_update: bool) -> dict:
    """TorchRL's SAC example loop (see bench_recipe's docstring), timed after its first update burst."""
    cfg = quick_config(frames, init, "method=sac")
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    env = example_env(cfg)
    actor, qvalue = example_agent(env, cfg)
    compile_mode = "reduce-overhead" if compile_update else None  # the example's choice without cudagraphs
    update = example_update(actor, qvalue, cfg, compile_mode)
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
    if sac_dir is None:
        sys.exit(
            "example-real needs --torchrl-sac DIR: the sota-implementations/sac folder of a TorchRL checkout "
            "(the wheel installs its .py files but not the config.yaml they run with)"
        )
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
