"""The recipe's environments and their evaluation: the task with TorchRL's transforms, seeded envs, returns."""

from __future__ import annotations

import functools
import math

import torch
from tensordict import TensorDictBase
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_annopref import RewardModelEnsemble, RewardModelTransform
from torchrl_annopref.human import DMCPhysicsState

#: ``env.batched``: the TorchRL batched env that runs ``env.num_envs`` copies of the task.
BATCHED_ENVS = {"parallel": ParallelEnv, "serial": SerialEnv}


def make_base_env(env_cfg, device: torch.device | str = "cpu") -> TransformedEnv:
    """The task with TorchRL's standard transforms: one float32 ``"observation"``, a step counter.

    ``env_cfg.backend`` is ``dm_control`` (``env_cfg.name`` = ``domain-task``, e.g.
    ``walker-walk``; the observation dict is concatenated) or ``gym`` (a gymnasium id).
    The physics run on the CPU; ``device`` is where the env's tensors are put. A CPU env is made
    without a device (:func:`torchrl_device`).
    """
    device = torchrl_device(device)
    if env_cfg.backend == "dm_control":
        domain, task = env_cfg.name.split("-", 1)
        base = DMControlEnv(domain, task, frame_skip=env_cfg.frame_skip, device=device)
        obs_keys = [k for k in base.observation_spec.keys() if k != "pixels"]
        transforms = [CatTensors(in_keys=obs_keys, out_key="observation"), DoubleToFloat()]
    elif env_cfg.backend == "gym":
        base = GymEnv(env_cfg.name, frame_skip=env_cfg.frame_skip, device=device)
        transforms = [DoubleToFloat()]
    else:
        raise ValueError(f"env.backend must be 'dm_control' or 'gym', got {env_cfg.backend!r}.")
    return TransformedEnv(base, Compose(*transforms, StepCounter()))


def torchrl_device(device: torch.device | str | None) -> torch.device | None:
    """``device`` as the recipe hands it to TorchRL's envs and ``Collector``: ``None`` for the CPU.

    The tensors are on the CPU either way; a device-less TorchRL env skips the cast of every
    step's TensorDict to its device, ~0.5 ms of a walker step (docs/benchmarks.md, "One step of the recipe").
    """
    if device is None or torch.device(device).type == "cpu":
        return None
    return torch.device(device)


def make_env(
    env_cfg,
    seed: int,
    reward_model: RewardModelEnsemble | None = None,
    *,
    standardize_reward: bool = False,
    record_physics: bool = False,
    num_envs: int = 1,
    device: torch.device | str = "cpu",
    reward_in_workers: bool = False,
) -> TransformedEnv:
    """A seeded env on ``device``; with ``reward_model`` its ``("next", "reward")`` is the learned one.

    ``num_envs > 1`` runs that many copies of the task in ``env_cfg.batched``'s TorchRL
    batched env (``ParallelEnv``: a worker process each; ``SerialEnv``: one process), each
    seeded apart from ``seed``; its batch size is ``[num_envs]``. The
    :class:`~torchrl_annopref.RewardModelTransform` goes last (outermost, in this process,
    where the ensemble is trained), so the true reward is kept as ``("next", "env_reward")``;
    ``standardize_reward`` is its ``standardize`` (the replay buffer's statistics). With
    ``reward_in_workers`` (and ``num_envs > 1``) each copy ends with its own transform instead,
    over the ensemble its worker received (pickled under spawn, copied under fork): the env
    then holds no reward transform of this process, the training loop relabels through one of
    its own and brings the workers' copies up to date with
    :meth:`~torchrl_annopref.RewardModelTransform.sync_workers` after every reward update
    (``sac_annopref.py``: at the end of each round and after loading a checkpoint).
    ``record_physics`` adds dm_control's physics state as ``"physics"`` at every step, which
    the labelling app renders clips from.
    """
    if record_physics and env_cfg.backend != "dm_control":
        raise ValueError("feedback.teacher=human renders clips from dm_control: env.backend must be dm_control.")
    in_workers = reward_in_workers and num_envs > 1 and reward_model is not None
    if num_envs == 1:
        env = make_task_env(env_cfg, record_physics, device)
    else:  # the copies on the CPU, where their physics are; the batched env puts their tensors on device
        worker_reward = (reward_model, standardize_reward) if in_workers else (None, False)
        make_copy = functools.partial(make_task_env, env_cfg, record_physics, "cpu", *worker_reward)
        env = TransformedEnv(BATCHED_ENVS[env_cfg.batched](num_envs, make_copy, device=device))
    if reward_model is not None and not in_workers:
        env.append_transform(RewardModelTransform(reward_model, standardize=standardize_reward))
    env.set_seed(seed)
    return env


def make_task_env(
    env_cfg,
    record_physics: bool,
    device,
    reward_model: RewardModelEnsemble | None = None,
    standardize_reward: bool = False,
) -> TransformedEnv:
    """One copy of the task (:func:`make_base_env`), with dm_control's physics state when ``record_physics``,
    and the learned reward of ``reward_model`` last when given (the copy in a worker)."""
    env = make_base_env(env_cfg, device)
    if record_physics:
        env.append_transform(DMCPhysicsState())
    if reward_model is not None:
        env.append_transform(RewardModelTransform(reward_model, standardize=standardize_reward))
    return env


def env_dims(env_cfg) -> tuple[int, int]:
    """(observation size, action size) of the task."""
    env = make_base_env(env_cfg)
    dims = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    env.close()
    return dims


def max_episode_steps(env_cfg) -> int:
    """Steps per episode at the time limit (DMC: 1000 physics steps / frame_skip)."""
    if env_cfg.backend == "dm_control":
        return math.ceil(1000 / env_cfg.frame_skip)
    import gymnasium

    return math.ceil(gymnasium.spec(env_cfg.name).max_episode_steps / env_cfg.frame_skip)


class UniformRandomPolicy:
    """Uniform actions in the env's bounds from its own generator (the global RNG stays untouched)."""

    def __init__(self, action_spec, seed: int):
        self.low, self.high = action_spec.space.low, action_spec.space.high
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        u = torch.rand(self.low.shape, generator=self.generator, dtype=self.low.dtype)
        return td.set("action", self.low + (self.high - self.low) * u)


def random_policy_return(env_cfg, num_episodes: int, max_steps: int, seed: int) -> float:
    """The true return of a uniformly random policy, on its own env seeded like the eval env.

    The reference a run's ``eval/return`` is read against; its own env and generator
    leave the run's envs and the global torch RNG as they would be without it.
    """
    env = make_env(env_cfg, env_cfg.eval_seed)
    try:
        return evaluate(env, UniformRandomPolicy(env.action_spec, seed), num_episodes, max_steps)["eval/return"]
    finally:
        env.close()


@torch.no_grad()
def evaluate(
    env: EnvBase, actor, num_episodes: int, max_steps: int, ensemble=None, score_max: float | None = None
) -> dict[str, float]:
    """Mean true return of the deterministic policy over ``num_episodes`` (``eval/return``), its
    learned return with ``ensemble`` and, with ``score_max``, the normalised ``eval/score``."""
    returns, learned = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(num_episodes):
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
            if ensemble is not None:
                learned.append(ensemble.mean_reward(rollout["observation"], rollout["action"]).sum().item())
    out = {"eval/return": sum(returns) / len(returns)}
    if learned:
        out["eval/learned_return"] = sum(learned) / len(learned)
    if score_max:
        out["eval/score"] = out["eval/return"] / score_max
    return out
