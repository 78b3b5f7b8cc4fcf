"""The recipe's SAC: TorchRL's networks, ``SACLoss`` and ``SoftUpdate``, and a fused update equal to them.

``sac_annopref.py``, ``train_expert.py`` and the benchmarks build their agent here, so every script
trains the very same SAC. Only public TorchRL and PyTorch APIs are used (tests/test_recipe.py checks
the source for private imports and attributes).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate


class SACNetworks(NamedTuple):
    """TorchRL's actor and Q network, and the plain modules and settings they are made of."""

    actor: ProbabilisticActor
    qvalue: ValueOperator
    policy_net: nn.Sequential  # actor_mlp + NormalParamExtractor: observation -> (loc, scale)
    actor_mlp: MLP
    q_mlp: MLP  # the Q network's layers: Q(cat(observation, action))
    distribution_class: type
    distribution_kwargs: dict


def make_sac_networks(obs_dim: int, act_dim: int, num_cells, action_spec, device=None) -> SACNetworks:
    """TorchRL's SAC actor (tanh-normal) and one Q network, ReLU MLPs, on ``device``
    (default: ``action_spec``'s).

    The MLPs have the layout of :func:`torchrl_annopref.teachers.build_expert_networks`,
    so an expert checkpoint is their state dicts.
    """
    device = action_spec.device if device is None else torch.device(device)
    if action_spec.device != device:
        action_spec = action_spec.to(device)
    actor_mlp = MLP(
        in_features=obs_dim,
        out_features=2 * act_dim,
        num_cells=list(num_cells),
        activation_class=nn.ReLU,
        device=device,
    )
    policy_net = nn.Sequential(actor_mlp, NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1))
    distribution_kwargs = {"low": action_spec.space.low, "high": action_spec.space.high}
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs=distribution_kwargs,
        default_interaction_type=ExplorationType.RANDOM,
        return_log_prob=False,
    )
    q_mlp = MLP(
        in_features=obs_dim + act_dim,
        out_features=1,
        num_cells=list(num_cells),
        activation_class=nn.ReLU,
        device=device,
    )
    qvalue = ValueOperator(q_mlp, in_keys=["observation", "action"])
    return SACNetworks(actor, qvalue, policy_net, actor_mlp, q_mlp, TanhNormal, dict(distribution_kwargs))


class ReLUKeepingOutput(torch.autograd.Function):
    """``relu`` whose backward reads its float output (as eager's does), written so a compiled graph keeps it.

    Under ``torch.compile``, AOTAutograd's min-cut partitioner saves a built-in ReLU's mask
    as a bool tensor where the backward needs no activations (the actor loss's pass through
    the detached Q nets), and Inductor's CPU code stores bool tensors slowly, which made the
    compiled update no faster than eager (docs/benchmarks.md, "The compiled update"). This
    backward multiplies by ``sign(output)``, a float in {0, 1}, so the cheapest tensor to
    save is the float output itself: the same gradient as ``threshold_backward`` for finite
    incoming gradients.
    """

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (output,) = ctx.saved_tensors
        return grad * output.sign()


def _check_supported(loss: SACLoss, networks: SACNetworks) -> None:
    """Refuses a SACLoss or networks outside what :class:`FusedSACLoss` computes, naming what it covers."""
    if (
        loss.value_network_params is not None
        or loss.loss_function != "l2"
        or loss.reduction != "mean"
        or loss.skip_done_states
        or loss.delay_actor
        or loss.fixed_alpha
        or loss.min_log_alpha is not None
        or loss.max_log_alpha is not None
    ):
        raise ValueError(
            "FusedSACLoss covers SACLoss v2 (no value network) with an l2 critic loss, mean "
            "reduction and a learned, unbounded temperature only (the recipe's SAC)."
        )
    kwargs = dict(networks.distribution_kwargs)
    if (
        networks.distribution_class is not TanhNormal
        or kwargs.get("tanh_loc", False)
        or not kwargs.get("safe_tanh", True)
    ):
        raise ValueError("FusedSACLoss expects the actor's TanhNormal without tanh_loc and with safe_tanh.")
    (obs_key,) = networks.actor.in_keys
    layer_types = (nn.Linear, nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.Identity)
    if sorted(networks.qvalue.in_keys) != sorted([obs_key, loss.tensor_keys.action]) or not all(
        isinstance(m, layer_types) for m in networks.q_mlp
    ):
        raise ValueError("FusedSACLoss expects Q(observation, action) to be an MLP of Linear layers and activations.")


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
    eager so they stay SACLoss's), with the Q nets' ReLUs as :class:`ReLUKeepingOutput`
    so the compiled backward saves float activations, not bool masks; ``cudagraphs=True``
    adds Inductor's CUDA graphs (``mode="reduce-overhead"``), which replay the update's
    kernels on a GPU in one launch and leave CPU tensors to the plain compiled code.
    """

    def __init__(
        self,
        loss: SACLoss,
        networks: SACNetworks,
        target_updater: SoftUpdate,
        compile: bool = False,
        cudagraphs: bool = False,
    ):
        _check_supported(loss, networks)
        self.loss = loss
        self.keys = loss.tensor_keys
        self.actor_net = networks.policy_net  # observation -> (loc, scale)
        (self.obs_key,) = networks.actor.in_keys
        self.dist_class, self.dist_kwargs = networks.distribution_class, dict(networks.distribution_kwargs)
        # TanhNormal's map from the normal draw to an action: the tanh clamped as SafeTanhTransform clamps it,
        # then the affine map onto the action bounds when they are not [-1, 1].
        low, high = (torch.as_tensor(self.dist_kwargs.get(k, v)) for k, v in (("low", -1.0), ("high", 1.0)))
        self._action_bounds = (
            None if bool((low == -1).all() and (high == 1).all()) else ((high + low) / 2, (high - low) / 2)
        )
        self.q_in_keys = list(networks.qvalue.in_keys)
        self.q_layers = list(networks.q_mlp)
        live, target = loss.qvalue_network_params, loss.target_qvalue_network_params

        def linear_params(params):  # SACLoss stacks each Q parameter as [num_q, ...] under the module's own keys
            return [
                (params["module", str(i), "weight"], params["module", str(i), "bias"])
                if isinstance(m, nn.Linear)
                else None
                for i, m in enumerate(self.q_layers)
            ]

        self.live, self.target = linear_params(live), linear_params(target)
        self.num_q = loss.num_qvalue_nets
        self.gamma = loss.value_estimator.gamma
        self.target_entropy = loss.target_entropy
        # SoftUpdate's step is p_target.lerp_(p_source, 1 - eps) on each Q parameter.
        self.soft_pairs = [
            (t, s) for t_pair, s_pair in zip(self.target, self.live) if s_pair for t, s in zip(t_pair, s_pair)
        ]
        self.soft_weight = 1 - target_updater.eps
        self._relu = ReLUKeepingOutput.apply if compile else torch.relu  # eager's own relu is faster eager
        self._losses = self._plain_losses
        self.cudagraphs = compile and cudagraphs
        if compile:
            # torch.compile takes a mode or options, not both: "reduce-overhead" is the triton.cudagraphs option.
            options = {"fallback_random": True, "triton.cudagraphs": self.cudagraphs}
            self._losses = torch.compile(self._plain_losses, options=options)

    def _policy(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.actor_net(observation)
        return self.dist_class(loc, scale, **self.dist_kwargs).rsample_and_log_prob()

    def _q(self, observation: torch.Tensor, action: torch.Tensor, params, detach: bool = False) -> torch.Tensor:
        """Both Q nets on (observation, action): ``[num_q, B, 1]``."""
        inputs = {self.obs_key: observation, self.keys.action: action}
        x = torch.cat([inputs[k] for k in self.q_in_keys], -1)
        h = x.expand(self.num_q, *x.shape)
        for layer, pair in zip(self.q_layers, params):
            if pair is None:
                h = self._relu(h) if isinstance(layer, nn.ReLU) else layer(h)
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
        return {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_qvalue,
            "loss_alpha": loss_alpha,
            "alpha": alpha,
            "entropy": -log_prob.detach().mean(),
        }

    def __call__(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        if self.cudagraphs:  # a new step: the graph's outputs of the last one may be overwritten
            torch.compiler.cudagraph_mark_step_begin()
        nxt = batch["next"]
        return self._losses(
            batch[self.obs_key],
            batch[self.keys.action],
            nxt[self.obs_key],
            nxt[self.keys.reward],
            nxt[self.keys.terminated],
        )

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
        # One lerp_ per parameter (six at two hidden layers): SoftUpdate.step walks TensorDicts to do the same,
        # which costs several times the arithmetic at these sizes (docs/benchmarks.md, "The compiled update").
        for target, source in self.soft_pairs:
            target.lerp_(source, self.soft_weight)


class SACAgent:
    """SAC (TorchRL's ``SACLoss``, two Q nets, learned temperature) with its optimisers.

    One :meth:`update` is one gradient step on a replay-buffer batch. PEBBLE's
    critic reset is the library's :class:`~torchrl_annopref.ResetCritic` on
    ``agent.loss`` and ``agent.optimizer``; the initial critic is a function of
    the seed, so a resumed run rebuilds the same one.

    ``cfg.optim.fast_update`` (default on) computes the update with
    :class:`FusedSACLoss` (SACLoss's maths without its TensorDict plumbing),
    fused Adam steps and a plain ``lerp_`` soft update of the targets: the same
    update to float rounding, ~1.35x faster on CPU eager and ~1.6x with ``cfg.optim.compile``
    (256x2, batch 256). Off, it is ``SACLoss.forward``,
    ``SoftUpdate.step`` and for-loop Adam, as TorchRL's SAC example runs them.
    """

    def __init__(self, obs_dim: int, act_dim: int, action_spec, cfg, device=None):
        self.networks = make_sac_networks(obs_dim, act_dim, cfg.network.num_cells, action_spec, device)
        self.actor = self.networks.actor
        self.loss = SACLoss(
            self.actor,
            self.networks.qvalue,
            num_qvalue_nets=2,
            loss_function="l2",
            alpha_init=cfg.optim.alpha_init,
            delay_actor=False,
            delay_qvalue=True,
        )
        self.loss.make_value_estimator(gamma=cfg.optim.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.optim.tau)
        self.cfg = cfg
        self.fused_loss = (
            FusedSACLoss(
                self.loss,
                self.networks,
                self.target_updater,
                compile=bool(cfg.optim.get("compile", False)),
                cudagraphs=cfg.optim.get("compile_mode", "default") == "reduce-overhead",
            )
            if cfg.optim.get("fast_update", False)
            else None
        )
        self._make_optimizer()

    def _make_optimizer(self) -> None:
        # One Adam with a param group per part, as TorchRL's group_optimizers makes: one step call per update
        # instead of three. fused=True: one kernel per group instead of a Python loop over tensors (same maths).
        lr = self.cfg.optim.lr
        self.optimizer = torch.optim.Adam(
            [
                {"params": list(self.loss.actor_network_params.values(True, True)), "lr": lr},
                {"params": list(self.loss.qvalue_network_params.values(True, True)), "lr": lr},
                {"params": [self.loss.log_alpha], "lr": self.cfg.optim.alpha_lr},
            ],
            fused=True if self.fused_loss is not None else None,
        )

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
        # cloned: a CUDA graph's outputs are overwritten by its next replay, and these are read at log time
        return TensorDict({k: v.detach().clone() for k, v in out.items()}, [])

    def act(self, td: TensorDictBase) -> TensorDictBase:
        """Writes the exploration policy's ``"action"`` into ``td``."""
        if self.fused_loss is not None:  # the same draw without the TensorDict module plumbing
            return td.set("action", self.fused_loss.sample_action(td[self.fused_loss.obs_key]))
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            return self.actor(td)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if "optimizer" not in state:
            raise ValueError(
                "this agent state has one Adam per part ('optimizers'): it was saved before the "
                "agent's optimisers became one Adam with a param group each; resume it with that version."
            )
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])

    def expert_networks(self) -> tuple[nn.Module, nn.Module]:
        """The actor MLP and the first Q MLP, as :func:`save_expert_checkpoint` stores them."""
        q_mlp = self.networks.q_mlp
        # SACLoss keeps the Q nets' parameters stacked, under the ValueOperator's keys ("module", layer, name).
        first = self.loss.qvalue_network_params.data[0]["module"].flatten_keys(".")
        critic = MLP(
            in_features=q_mlp[0].in_features,
            out_features=1,
            num_cells=list(self.cfg.network.num_cells),
            activation_class=nn.ReLU,
        )
        critic.load_state_dict({key: value.clone() for key, value in first.items()})
        return self.networks.actor_mlp, critic
