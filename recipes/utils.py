"""Builders for the annotated-PEBBLE recipe: environments, SAC, reward learning, feedback.

``sac_annopref.py`` reads top to bottom and calls these; ``train_expert.py`` and
``benchmarks/bench_recipe.py`` reuse the same builders so that every script
trains the very same SAC.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import uuid
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torch._inductor.custom_graph_pass import CustomPartitionerFn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate
from torchrl.objectives.sac import compute_rsample_log_prob

from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    IntegratedGradientsOracle,
    MarkRestrictions,
    PreferenceBuffer,
    RewardModelEnsemble,
    RewardModelTransform,
    ScriptedTeacher,
    TrajectoryBuffer,
    make_reward_optimizer,
    sample_queries,
    train_reward_model,
)
from torchrl_annopref.human import DMCPhysicsState, HumanTeacher
from torchrl_annopref.teachers import RandomMarks, load_expert_critic

METHODS = ("annopref", "pebble", "sac")


# -- environments ----------------------------------------------------------------
def keep_freed_memory() -> bool:
    """Asks glibc's malloc to keep freed memory for reuse instead of unmapping it.

    The annotated reward batch allocates ~190 MB intermediates; by default each is a
    fresh ``mmap`` the kernel zero-fills page by page, which cost 1.3-1.5x the batch's
    time on the project's CPU (docs/benchmarks.md). Peak RSS grows by a few GB.
    Returns False (and changes nothing) where the C library is not glibc.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4  # mallopt parameters from glibc's malloc.h
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**30))


def make_base_env(env_cfg) -> TransformedEnv:
    """The task with TorchRL's standard transforms: one float32 ``"observation"``, a step counter.

    ``env_cfg.backend`` is ``dm_control`` (``env_cfg.name`` = ``domain-task``, e.g.
    ``walker-walk``; the observation dict is concatenated) or ``gym`` (a gymnasium id).
    """
    if env_cfg.backend == "dm_control":
        domain, task = env_cfg.name.split("-", 1)
        base = DMControlEnv(domain, task, frame_skip=env_cfg.frame_skip)
        obs_keys = [k for k in base.observation_spec.keys() if k != "pixels"]
        transforms = [CatTensors(in_keys=obs_keys, out_key="observation"), DoubleToFloat()]
    elif env_cfg.backend == "gym":
        base = GymEnv(env_cfg.name, frame_skip=env_cfg.frame_skip)
        transforms = [DoubleToFloat()]
    else:
        raise ValueError(f"env.backend must be 'dm_control' or 'gym', got {env_cfg.backend!r}.")
    return TransformedEnv(base, Compose(*transforms, StepCounter()))


def make_env(
    env_cfg, seed: int, reward_model: RewardModelEnsemble | None = None, *, record_physics: bool = False
) -> TransformedEnv:
    """A seeded env; with ``reward_model`` its ``("next", "reward")`` is the learned one.

    The :class:`~torchrl_annopref.RewardModelTransform` goes last (outermost), so the
    true reward is kept as ``("next", "env_reward")``. ``record_physics`` adds dm_control's
    physics state as ``"physics"`` at every step, which the labelling app renders clips from.
    """
    env = make_base_env(env_cfg)
    if record_physics:
        if env_cfg.backend != "dm_control":
            raise ValueError("feedback.teacher=human renders clips from dm_control: env.backend must be dm_control.")
        env.append_transform(DMCPhysicsState())
    if reward_model is not None:
        env.append_transform(RewardModelTransform(reward_model))
    env.set_seed(seed)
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


# -- SAC ---------------------------------------------------------------------------
def make_sac_networks(obs_dim: int, act_dim: int, num_cells, action_spec) -> tuple[ProbabilisticActor, ValueOperator]:
    """TorchRL's SAC actor (tanh-normal) and one Q network, ReLU MLPs.

    The MLPs have the layout of :func:`torchrl_annopref.teachers.build_expert_networks`,
    so an expert checkpoint is their state dicts.
    """
    actor_mlp = MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=list(num_cells), activation_class=nn.ReLU)
    actor_module = TensorDictModule(
        nn.Sequential(actor_mlp, NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1)),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        actor_module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        default_interaction_type=ExplorationType.RANDOM,
        return_log_prob=False,
    )
    q_mlp = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(num_cells), activation_class=nn.ReLU)
    qvalue = ValueOperator(q_mlp, in_keys=["observation", "action"])
    return actor, qvalue


class EagerLikePartition(CustomPartitionerFn):
    """AOTAutograd's eager-like partitioner as an Inductor option (see :class:`FusedSACLoss`).

    At module level so Inductor can pickle it into its cache key: a local class made it skip the cache.
    """

    def __call__(self, gm, joint_inputs, **kwargs):
        from torch._functorch.partitioners import default_partition  # imported here: ~0.2 s, needed only to compile

        kwargs.pop("compiler", None)
        return default_partition(gm, joint_inputs, **kwargs)

    def uuid(self):
        return "default_partition"


class FusedSACLoss:
    """``SACLoss.forward`` for the recipe's networks, computed straight on the loss's own parameters.

    The same maths as TorchRL's ``SACLoss`` (v2: twin Q nets, learned temperature,
    TD(0) targets from the target Q nets, L2 critic loss, mean reduction) and the
    same random draws in the same order (the next-state action first, then the
    actor's), so a seeded update gives SACLoss's losses and gradients to float
    rounding (tests/test_recipe.py). What it drops is the per-call TensorDict and
    vmap plumbing, which on a CPU costs about as much as the matmuls at 256x2 and
    batch 256 (docs/benchmarks.md): the actor is called as a plain module, the
    distribution is TorchRL's own ``TanhNormal``, and both Q nets run as one
    batched matmul per layer on the stacked ``[2, ...]`` parameters SACLoss keeps.

    ``compile=True`` runs it under ``torch.compile`` (Inductor; random draws left to
    eager so they stay SACLoss's), with AOTAutograd's eager-like partitioner: the
    default min-cut one saves ReLU masks as bool tensors, whose vectorised stores
    Inductor's CPU code makes ~15x slower than eager's (docs/benchmarks.md).
    """

    def __init__(self, loss: SACLoss, actor, target_updater: SoftUpdate, compile: bool = False):
        if loss._version != 2 or loss.loss_function != "l2" or loss.reduction != "mean" or loss.skip_done_states \
                or loss.delay_actor or loss.min_log_alpha is not None or loss.max_log_alpha is not None:
            raise ValueError("FusedSACLoss covers SACLoss v2 with an l2 critic loss, mean reduction and an "
                             "unbounded temperature only (the recipe's SAC).")
        self.loss = loss
        self.keys = loss.tensor_keys
        self.actor_net = actor.module[0].module  # MLP + NormalParamExtractor: observation -> (loc, scale)
        self.obs_key = actor.module[0].in_keys[0]
        prob = actor.module[1]
        self.dist_class, self.dist_kwargs = prob.distribution_class, dict(prob.distribution_kwargs)
        if self.dist_class is not TanhNormal or self.dist_kwargs.get("tanh_loc", False) \
                or not self.dist_kwargs.get("safe_tanh", True):
            raise ValueError("FusedSACLoss expects the actor's TanhNormal without tanh_loc and with safe_tanh.")
        # TanhNormal's map from the normal draw to an action: the tanh clamped as SafeTanhTransform clamps it,
        # then the affine map onto the action bounds when they are not [-1, 1].
        low, high = (torch.as_tensor(self.dist_kwargs.get(k, v)) for k, v in (("low", -1.0), ("high", 1.0)))
        self._action_bounds = None if bool((low == -1).all() and (high == 1).all()) else ((high + low) / 2,
                                                                                          (high - low) / 2)
        self.q_in_keys = list(loss.qvalue_network.in_keys)
        self.q_layers = list(loss.qvalue_network.module)
        if sorted(self.q_in_keys) != sorted([self.obs_key, self.keys.action]) or not all(
                isinstance(m, (nn.Linear, nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.Identity)) for m in self.q_layers):
            raise ValueError("FusedSACLoss expects Q(observation, action) to be an MLP of Linear layers and activations.")
        live, target = loss.qvalue_network_params, loss.target_qvalue_network_params

        def linear_params(params):
            return [(params["module", str(i), "weight"], params["module", str(i), "bias"])
                    if isinstance(m, nn.Linear) else None for i, m in enumerate(self.q_layers)]

        self.live, self.target = linear_params(live), linear_params(target)
        self.num_q = loss.num_qvalue_nets
        self.gamma = loss.value_estimator.gamma
        self.target_entropy = loss.target_entropy
        # SoftUpdate's step is p_target.lerp_(p_source, 1 - eps); one foreach call does all of them.
        self.soft_sources = [w for pair in self.live if pair for w in pair]
        self.soft_targets = [w for pair in self.target if pair for w in pair]
        self.soft_weight = 1 - target_updater.eps
        self._losses = self._plain_losses
        if compile:
            self._losses = torch.compile(self._plain_losses, options={
                "custom_partitioner_fn": EagerLikePartition(), "fallback_random": True})

    def _policy(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.actor_net(observation)
        return compute_rsample_log_prob(self.dist_class(loc, scale, **self.dist_kwargs))

    def _q(self, observation: torch.Tensor, action: torch.Tensor, params, detach: bool = False) -> torch.Tensor:
        """Both Q nets on (observation, action): ``[num_q, B, 1]``."""
        inputs = {self.obs_key: observation, self.keys.action: action}
        x = torch.cat([inputs[k] for k in self.q_in_keys], -1)
        h = x.expand(self.num_q, *x.shape)
        for layer, pair in zip(self.q_layers, params):
            if pair is None:
                h = layer(h)
                continue
            w, b = (t.detach() for t in pair) if detach else pair
            # bmm then a bias add, not baddbmm: baddbmm first copies the broadcast bias into its output (a slow
            # strided copy on CPU), while the add fuses with the activation under torch.compile.
            h = torch.bmm(h, w.transpose(-1, -2)) + b.unsqueeze(-2)
        return h

    def _plain_losses(self, observation, action, next_observation, reward, terminated) -> dict[str, torch.Tensor]:
        log_alpha = self.loss.log_alpha
        alpha = log_alpha.detach().exp()
        with torch.no_grad():  # the TD(0) target from the target Q nets
            next_action, next_log_prob = self._policy(next_observation)
            next_q = self._q(next_observation, next_action, self.target)
            next_value = (next_q - alpha * next_log_prob.unsqueeze(-1)).min(0)[0]
            target = (reward + self.gamma * (~terminated).int() * next_value).squeeze(-1)
        q = self._q(observation, action, self.live).squeeze(-1)
        loss_qvalue = F.mse_loss(q, target.expand_as(q), reduction="none").sum(0).mean()
        new_action, log_prob = self._policy(observation)
        q_pi = self._q(observation, new_action, self.live, detach=True).min(0)[0].squeeze(-1)  # no gradient into Q
        loss_actor = (alpha * log_prob - q_pi).mean()
        loss_alpha = (-log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        return {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha, "alpha": alpha,
                "entropy": -log_prob.detach().mean()}

    def __call__(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        nxt = batch["next"]
        return self._losses(batch[self.obs_key], batch[self.keys.action], nxt[self.obs_key], nxt[self.keys.reward],
                            nxt[self.keys.terminated])

    @torch.no_grad()
    def sample_action(self, observation: torch.Tensor) -> torch.Tensor:
        """The exploration action: what the ProbabilisticActor draws in RANDOM mode (``TanhNormal.rsample``).

        Drawn without building the TanhNormal, which for one observation costs more than the actor's
        MLP: the same normal draw, tanh, clamp and affine map (tests/test_recipe.py checks the action).
        """
        loc, scale = self.actor_net(observation)
        limit = 1.0 - torch.finfo(loc.dtype).resolution  # SafeTanhTransform's, for the draw's dtype
        action = (loc + torch.randn_like(loc) * scale).tanh().clamp(-limit, limit)
        if self._action_bounds is None:
            return action
        mid, half_range = self._action_bounds
        return mid + half_range * action

    @torch.no_grad()
    def update_targets(self) -> None:
        torch._foreach_lerp_(self.soft_targets, self.soft_sources, self.soft_weight)


class SACAgent:
    """SAC (TorchRL's ``SACLoss``, two Q nets, learned temperature) with its optimisers.

    One :meth:`update` is one gradient step on a replay-buffer batch. The
    critic's initial parameters are kept so :meth:`reset_critic` can restart it
    (PEBBLE resets the critic after unsupervised pre-training); they are a
    function of the seed, so a resumed run rebuilds the same ones.

    ``cfg.optim.fast_update`` (default on) computes the update with
    :class:`FusedSACLoss` (SACLoss's maths without its TensorDict plumbing),
    fused Adam steps and one ``foreach`` soft update of the targets: the same
    update to float rounding, ~1.5x faster on CPU. Off, it is ``SACLoss.forward``,
    ``SoftUpdate.step`` and for-loop Adam, as TorchRL's SAC example runs them.
    """

    def __init__(self, obs_dim: int, act_dim: int, action_spec, cfg):
        self.actor, qvalue = make_sac_networks(obs_dim, act_dim, cfg.network.num_cells, action_spec)
        self.loss = SACLoss(
            self.actor,
            qvalue,
            num_qvalue_nets=2,
            loss_function="l2",
            alpha_init=cfg.optim.alpha_init,
            delay_actor=False,
            delay_qvalue=True,
        )
        self.loss.make_value_estimator(gamma=cfg.optim.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.optim.tau)
        self.cfg = cfg
        self.fused_loss = FusedSACLoss(self.loss, self.actor, self.target_updater,
                                       compile=bool(cfg.optim.get("compile", False))) \
            if cfg.optim.get("fast_update", False) else None
        self._critic_init = self.loss.qvalue_network_params.data.clone()
        self._make_optimizer()

    def _make_optimizer(self) -> None:
        # One Adam with a param group per part, as TorchRL's group_optimizers makes: one step call per update
        # instead of three. fused=True: one kernel per group instead of a Python loop over tensors (same maths).
        lr = self.cfg.optim.lr
        self.optimizer = torch.optim.Adam([
            {"params": list(self.loss.actor_network_params.values(True, True)), "lr": lr},
            {"params": list(self.loss.qvalue_network_params.values(True, True)), "lr": lr},
            {"params": [self.loss.log_alpha], "lr": self.cfg.optim.alpha_lr},
        ], fused=True if self.fused_loss is not None else None)

    def update(self, batch: TensorDictBase) -> TensorDict:
        out = self.loss(batch) if self.fused_loss is None else self.fused_loss(batch)
        # The actor loss reads detached Q params, so one backward trains each part on its own loss.
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.fused_loss is None:
            self.target_updater.step()
            return out.detach()
        self.fused_loss.update_targets()
        return TensorDict({k: v.detach() for k, v in out.items()}, [])

    def act(self, td: TensorDictBase) -> TensorDictBase:
        """Writes the exploration policy's ``"action"`` into ``td``."""
        if self.fused_loss is not None:  # the same draw without the TensorDict module plumbing
            return td.set("action", self.fused_loss.sample_action(td[self.fused_loss.obs_key]))
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            return self.actor(td)

    def reset_critic(self) -> None:
        """Both Q nets and their targets back to their initial weights; the critic's Adam state is cleared."""
        self.loss.qvalue_network_params.data.copy_(self._critic_init)
        self.loss.target_qvalue_network_params.data.copy_(self._critic_init)
        for param in self.optimizer.param_groups[1]["params"]:  # the critic's Adam state, as a fresh Adam's
            self.optimizer.state.pop(param, None)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if "optimizer" not in state:
            raise ValueError("this agent state has one Adam per part ('optimizers'): it was saved before the "
                             "agent's optimisers became one Adam with a param group each; resume it with that version.")
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])

    def expert_networks(self) -> tuple[nn.Module, nn.Module]:
        """The actor MLP and the first Q MLP, as :func:`save_expert_checkpoint` stores them."""
        actor_mlp = self.actor.module[0].module[0]
        qvalue = self.loss.qvalue_network
        with self.loss.qvalue_network_params[0].data.to_module(qvalue):
            critic_state = {k: v.clone() for k, v in qvalue.module.state_dict().items()}
        critic = MLP(
            in_features=qvalue.module[0].in_features,
            out_features=1,
            num_cells=list(self.cfg.network.num_cells),
            activation_class=nn.ReLU,
        )
        critic.load_state_dict(critic_state)
        return actor_mlp, critic


# What the SAC update, PEBBLE's relabelling and its state-entropy reward read from a transition; the
# rest the env writes (step counts, truncation, the flags at t) is not stored: less memory, less to copy.
REPLAY_KEYS = (
    "observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
    ("next", "terminated"), ("next", "env_reward"), ("next", "reward_std"),
)


def make_replay_buffer(cfg) -> ReplayBuffer:
    """A uniform replay buffer on a CPU ``LazyTensorStorage`` (store transitions' ``REPLAY_KEYS``)."""
    return ReplayBuffer(storage=LazyTensorStorage(cfg.replay_buffer.size), batch_size=cfg.optim.batch_size)


# A run's replay buffer is saved to a new folder under run_dir/replay_buffer each time, and the
# checkpoint names the folder: replacing the checkpoint commits the pair, so a run killed while
# saving resumes from the previous checkpoint and its intact buffer.
def save_replay_buffer(replay_buffer: ReplayBuffer, run_dir: Path) -> str:
    """Writes ``replay_buffer`` to a new folder under ``run_dir/replay_buffer``; returns its name."""
    root = Path(run_dir) / "replay_buffer"
    root.mkdir(parents=True, exist_ok=True)
    folder = root / f"save-{uuid.uuid4().hex[:12]}"
    folder.mkdir()  # with the user's umask, unlike mkdtemp's private 0700
    with warnings.catch_warnings():
        # TorchRL's loads() does not restore the write cursor, and dumps() warns until the next add;
        # the cursor only matters to save hooks, which this buffer has none of.
        warnings.filterwarnings("ignore", message="last_cursor is None")
        replay_buffer.dumps(folder)
    return folder.name


def remove_replay_buffers_except(run_dir: Path, keep: str) -> None:
    """Deletes the saved replay buffers of ``run_dir`` other than ``keep`` (older ones, or a crash's)."""
    for folder in (Path(run_dir) / "replay_buffer").iterdir():
        if folder.name == keep:
            continue
        if folder.is_dir():
            shutil.rmtree(folder)
        else:
            folder.unlink()


def load_replay_buffer(cfg, run_dir: Path, checkpoint: dict) -> ReplayBuffer:
    """The replay buffer saved with ``checkpoint`` (a ``run_dir/checkpoint.pt`` of the recipe)."""
    folder = checkpoint.get("replay_buffer")
    if folder is None:
        raise ValueError(f"the checkpoint of {run_dir} names no replay buffer: it was written before checkpoints "
                         "named their replay folder, so the run can be neither resumed nor exported.")
    replay_buffer = make_replay_buffer(cfg)
    replay_buffer.loads(Path(run_dir) / "replay_buffer" / folder)
    return replay_buffer


# -- PEBBLE's unsupervised pre-training ----------------------------------------------
class StateEntropyReward:
    """PEBBLE's intrinsic reward: the distance from s_t to its k-th nearest stored state.

    Normalised by the running std of all the distances computed so far (PEBBLE's
    ``s_ent_stats``), so its scale stays stable while the buffer grows.
    """

    def __init__(self, k: int = 5, chunk: int = 10_000):
        self.k = k
        self.chunk = chunk
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    @torch.no_grad()
    def __call__(self, observation: torch.Tensor, all_observations: torch.Tensor) -> torch.Tensor:
        """Intrinsic rewards ``[B, 1]`` of ``observation`` ``[B, D]`` against the buffer ``[M, D]``."""
        # The k+1-th smallest distance: the state itself is in the buffer at distance 0.
        nearest = torch.cat(
            [torch.cdist(observation, part).topk(self.k + 1, dim=1, largest=False).values
             for part in all_observations.split(self.chunk)],
            dim=1,
        )
        distance = nearest.topk(self.k + 1, dim=1, largest=False).values[:, -1]
        self._update(distance)
        std = math.sqrt(self.m2 / self.count) if self.count > 1 else 1.0
        return (distance / max(std, 1e-8)).unsqueeze(-1)

    def _update(self, x: torch.Tensor) -> None:
        # Chan et al.'s parallel update of the running mean and sum of squared deviations.
        n, mean, m2 = x.numel(), x.mean().item(), ((x - x.mean()) ** 2).sum().item()
        delta, total = mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.m2 += m2 + delta**2 * self.count * n / total
        self.count = total

    def state_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, state: dict) -> None:
        self.count, self.mean, self.m2 = state["count"], state["mean"], state["m2"]


# -- reward learning ---------------------------------------------------------------
def make_reward_learning(obs_dim: int, act_dim: int, cfg, seed: int):
    """The ensemble, its loss (the PEBBLE loss for ``method=pebble``) and its optimiser."""
    rcfg = cfg.reward
    ensemble = RewardModelEnsemble(
        obs_dim, act_dim, num_members=rcfg.num_members, num_cells=rcfg.num_cells, depth=rcfg.depth, seed=seed
    )
    annotated = cfg.method == "annopref"
    loss = AnnotatedPreferenceLoss(
        ensemble,
        annotation_coef=rcfg.annotation_coef if annotated else 0.0,
        structural_coef=rcfg.structural_coef if annotated else 0.0,
        smoothgrad_samples=rcfg.smoothgrad_samples,
        smoothgrad_noise=rcfg.smoothgrad_noise,
        label_smoothing=rcfg.label_smoothing,
        saliency=rcfg.saliency,
        logits=rcfg.logits,
        explanation=rcfg.explanation,
        structural_scope=rcfg.structural_scope,
        generator=torch.Generator().manual_seed(seed + 1),
    )
    optimizer = make_reward_optimizer(loss, lr=rcfg.lr, betas=tuple(rcfg.betas), weight_decay=rcfg.weight_decay)
    return ensemble, loss, optimizer


def make_explanation_oracle(cfg, obs_dim: int, act_dim: int, seed: int):
    """The simulated explainer of ``method=annopref``: a callable on labelled queries, or None.

    ``feedback.oracle``: ``auto`` (``ig`` when ``feedback.expert_path`` is set, else
    ``ground_truth``), ``ground_truth``, ``ig``, ``random`` (ground-truth counts at
    random steps: the random-marks control) or ``none``.
    """
    fcfg = cfg.feedback
    kind = fcfg.oracle
    if cfg.method != "annopref" or kind == "none":
        return None
    if kind == "auto":
        kind = "ig" if fcfg.expert_path else "ground_truth"
    restrictions = MarkRestrictions(
        fraction=fcfg.marks.fraction, max_marks=fcfg.marks.max_marks, num_spans=fcfg.marks.num_spans,
        miss_prob=fcfg.marks.miss_prob, stray_prob=fcfg.marks.stray_prob,
    )
    if kind == "ig":
        if not fcfg.expert_path:
            raise ValueError("feedback.oracle=ig needs feedback.expert_path (train one with recipes/train_expert.py).")
        critic = load_expert_critic(fcfg.expert_path, observation_dim=obs_dim, action_dim=act_dim, env_name=cfg.env.name)
        return IntegratedGradientsOracle(critic, restrictions, seed=seed)
    if kind in ("ground_truth", "random"):
        oracle = GroundTruthOracle(restrictions, seed=seed)
        if kind == "random":
            return nn.Sequential(oracle, RandomMarks(seed=seed + 1))
        return oracle
    raise ValueError(f"feedback.oracle must be auto, ground_truth, ig, random or none; got {kind!r}.")


def make_teacher(cfg, run_dir, preference_buffer: PreferenceBuffer):
    """A B-Pref :class:`~torchrl_annopref.ScriptedTeacher` by preset name, or, for
    ``feedback.teacher=human``, a :class:`~torchrl_annopref.human.HumanTeacher` serving
    ``run_dir`` to ``python -m torchrl_annopref.human RUN_DIR``; its labels go into
    ``preference_buffer`` in the same transaction that takes them off the queue."""
    fcfg = cfg.feedback
    if fcfg.teacher == "human":
        return HumanTeacher(
            run_dir, env_name=cfg.env.name, wait=fcfg.human.wait, timeout=fcfg.human.timeout,
            min_labels=fcfg.human.min_labels, poll_interval=fcfg.human.poll_interval, buffer=preference_buffer,
        )
    return ScriptedTeacher.from_preset(fcfg.teacher, seed=cfg.seed)


class FeedbackHook:
    """One PEBBLE feedback round, called by the collection loop at an episode end.

    Asks ``per_round`` queries (uniform in the first round, ``selection`` after),
    labels them with the B-Pref teacher (and the explanation oracle), stores
    them in the durable :class:`~torchrl_annopref.PreferenceBuffer`, retrains
    the reward model and relabels the whole replay buffer. With a
    :class:`~torchrl_annopref.human.HumanTeacher` the queries are published to
    the labelling app and the labels that have arrived (from this round or
    earlier ones) are stored by the teacher itself; a round without any label
    yet leaves the reward model as it is.

    Crash safety: the preference buffer is written before the reward model
    trains. If a run dies after that write and before its next checkpoint, the
    buffer holds more labels than the checkpoint counted; the resumed run's
    next round then uses those stored labels instead of asking again.
    """

    def __init__(self, cfg, episodes: TrajectoryBuffer, ensemble, loss, optimizer, preference_buffer: PreferenceBuffer,
                 teacher: ScriptedTeacher | HumanTeacher, oracle, reward_transform: RewardModelTransform, episode_steps: int, seed: int):
        self.cfg = cfg.feedback
        self.reward_cfg = cfg.reward
        self.episodes = episodes
        self.ensemble, self.loss, self.optimizer = ensemble, loss, optimizer
        self.preference_buffer = preference_buffer
        self.teacher, self.oracle = teacher, oracle
        self.human = isinstance(teacher, HumanTeacher)  # labels and thresholds live in the app's queue
        self.reward_transform = reward_transform
        self.episode_steps = episode_steps
        self.generator = torch.Generator().manual_seed(seed)  # minibatch order of reward training
        self.rounds = 0
        self.queries_asked = 0
        self.labels_counted = 0  # labels in the preference buffer at the last round
        self.stop_after_labels = None  # test hook: raise once this many labels are stored

    @property
    def done(self) -> bool:
        return self.queries_asked >= self.cfg.max

    def __call__(self, replay_buffer: ReplayBuffer) -> dict[str, float]:
        stored_unseen = len(self.preference_buffer) - self.labels_counted
        if stored_unseen > 0:
            # Labels written by a run that died before checkpointing this round: use them.
            asked = stored_unseen
        else:
            asked = min(self.cfg.per_round, self.cfg.max - self.queries_asked)
            if not self.human:
                self.teacher.update_thresholds(
                    self.episodes.mean_episode_return(last=10), self.cfg.segment_length, self.episode_steps
                )
            method = self.cfg.first_selection if self.rounds == 0 else self.cfg.selection
            queries = sample_queries(self.episodes, self.ensemble, asked, method, large_batch=self.cfg.large_batch)
            labelled = self.teacher(queries)
            if self.oracle is not None:
                labelled = self.oracle(labelled)
            if labelled.batch_size[0] and not self.human:
                self.preference_buffer.extend(labelled)
        self.queries_asked += asked
        self.labels_counted = len(self.preference_buffer)
        self.rounds += 1
        if self.stop_after_labels is not None and self.labels_counted >= self.stop_after_labels:
            raise StopRun(f"stop_after.labels={self.stop_after_labels} reached")
        metrics = {"feedback/labels": self.labels_counted, "feedback/queries": self.queries_asked,
                   "feedback/annotated": self.preference_buffer.num_annotated, "feedback/rounds": self.rounds}
        if not len(self.preference_buffer):
            return metrics  # a human teacher that has not answered yet
        history = train_reward_model(
            self.loss, self.preference_buffer, self.optimizer, batch_size=self.reward_cfg.batch_size,
            max_epochs=self.reward_cfg.max_epochs, target_accuracy=self.reward_cfg.target_accuracy,
            generator=self.generator,
        )
        self.reward_transform.relabel_replay_buffer(replay_buffer)
        metrics.update({f"reward/{k}": v for k, v in history[-1].items()})
        return metrics

    def state_dict(self) -> dict:
        return {
            "rounds": self.rounds, "queries_asked": self.queries_asked, "labels_counted": self.labels_counted,
            "generator": self.generator.get_state(), "teacher": None if self.human else self.teacher.state(),
            "episodes": self.episodes.state(), "ensemble": self.ensemble.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "loss_generator": self.loss.generator.get_state(),
            "oracle": _oracle_generators(self.oracle),
        }

    def load_state_dict(self, state: dict) -> None:
        self.rounds, self.queries_asked, self.labels_counted = state["rounds"], state["queries_asked"], state["labels_counted"]
        self.generator.set_state(state["generator"])
        if not self.human:
            self.teacher.load_state(state["teacher"])
        self.episodes.load_state(state["episodes"])
        self.ensemble.load_state_dict(state["ensemble"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.loss.generator.set_state(state["loss_generator"])
        for gen, gen_state in zip(_oracle_parts(self.oracle), state["oracle"]):
            gen.generator.set_state(gen_state)


def _oracle_parts(oracle) -> list:
    if oracle is None:
        return []
    return list(oracle) if isinstance(oracle, nn.Sequential) else [oracle]


def _oracle_generators(oracle) -> list:
    return [part.generator.get_state() for part in _oracle_parts(oracle)]


class StopRun(RuntimeError):
    """Raised by the ``stop_after`` test hooks to simulate a crash."""


# -- evaluation --------------------------------------------------------------------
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
def evaluate(env: EnvBase, actor, num_episodes: int, max_steps: int, ensemble=None) -> dict[str, float]:
    """Mean true return of the deterministic policy over ``num_episodes`` (and learned return)."""
    returns, learned = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(num_episodes):
            rollout = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
            if ensemble is not None:
                learned.append(ensemble.member_rewards(rollout["observation"], rollout["action"]).mean(0).sum().item())
    out = {"eval/return": sum(returns) / len(returns)}
    if learned:
        out["eval/learned_return"] = sum(learned) / len(learned)
    return out
