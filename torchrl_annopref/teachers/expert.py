"""The expert checkpoint format: the pre-trained SAC actor and critic an IG oracle explains."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torchrl.modules import MLP

__all__ = [
    "EXPERT_CHECKPOINT_KEYS",
    "build_expert_networks",
    "save_expert_checkpoint",
    "load_expert_checkpoint",
    "load_expert_critic",
    "load_expert_actor",
]


#: Keys of an expert checkpoint (a dict written with :func:`torch.save`).
EXPERT_CHECKPOINT_KEYS = ("actor", "critic", "config", "env_name", "observation_dim", "action_dim")
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU, "silu": nn.SiLU}
_DEFAULT_CELLS = [256, 256]


def build_expert_networks(observation_dim: int, action_dim: int, config: dict) -> tuple[nn.Module, nn.Module]:
    """The expert's actor and critic, as stored in an expert checkpoint.

    - actor: :class:`torchrl.modules.MLP` ``[*, obs_dim] -> [*, 2 * act_dim]``,
      the (loc, scale) parameters of SAC's tanh-normal policy, split in two
      halves as :class:`torchrl.modules.NormalParamExtractor` does.
    - critic: one Q network, :class:`torchrl.modules.MLP`
      ``[*, obs_dim + act_dim] -> [*, 1]`` on x = concat(observation, action).

    ``config["num_cells"]`` (hidden widths, default [256, 256]) and
    ``config["activation"]`` (one of relu, tanh, elu, leaky_relu, silu;
    default relu) shape both; other config entries are ignored here.
    """
    num_cells = list(config.get("num_cells", _DEFAULT_CELLS))
    activation = config.get("activation", "relu")
    if activation not in _ACTIVATIONS:
        raise ValueError(f"config['activation']={activation!r} is not one of {sorted(_ACTIVATIONS)}.")
    kwargs = dict(num_cells=num_cells, activation_class=_ACTIVATIONS[activation])
    actor = MLP(in_features=observation_dim, out_features=2 * action_dim, **kwargs)
    critic = MLP(in_features=observation_dim + action_dim, out_features=1, **kwargs)
    return actor, critic


def save_expert_checkpoint(
    path: str | Path,
    *,
    actor: nn.Module,
    critic: nn.Module,
    config: dict,
    env_name: str,
    observation_dim: int,
    action_dim: int,
) -> None:
    """Writes an expert checkpoint: networks built by :func:`build_expert_networks`.

    ``config`` must be a plain dict (ints, floats, strings, lists) so that the
    checkpoint loads with ``torch.load(weights_only=True)``.

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from torchrl_annopref.teachers import build_expert_networks, load_expert_critic, save_expert_checkpoint
        >>> actor, critic = build_expert_networks(3, 2, {"num_cells": [16]})
        >>> tmp = tempfile.TemporaryDirectory()
        >>> path = f"{tmp.name}/expert.pt"
        >>> save_expert_checkpoint(path, actor=actor, critic=critic, config={"num_cells": [16]},
        ...                        env_name="walker-walk", observation_dim=3, action_dim=2)
        >>> q = load_expert_critic(path, observation_dim=3, action_dim=2, env_name="walker-walk")
        >>> q(torch.zeros(4, 3 + 2)).shape
        torch.Size([4, 1])
        >>> tmp.cleanup()
    """
    torch.save(
        {
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            "config": dict(config),
            "env_name": str(env_name),
            "observation_dim": int(observation_dim),
            "action_dim": int(action_dim),
        },
        path,
    )


def load_expert_checkpoint(path: str | Path, *, observation_dim: int, action_dim: int, env_name: str) -> dict:
    """Loads an expert checkpoint and checks it was trained on this task.

    Raises:
        ValueError: a key of :data:`EXPERT_CHECKPOINT_KEYS` is missing, or the
            checkpoint's ``env_name``, ``observation_dim`` or ``action_dim``
            differs from the ones given.
    """
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, dict):
        raise ValueError(f"{path} is not an expert checkpoint (a dict with keys {EXPERT_CHECKPOINT_KEYS}).")
    missing = [k for k in EXPERT_CHECKPOINT_KEYS if k not in checkpoint]
    if missing:
        raise ValueError(f"{path} is not an expert checkpoint: it lacks {missing}.")
    for name, expected in (("env_name", env_name), ("observation_dim", observation_dim), ("action_dim", action_dim)):
        if checkpoint[name] != expected:
            raise ValueError(
                f"the expert in {path} was trained with {name}={checkpoint[name]!r}, "
                f"but this run has {name}={expected!r}."
            )
    return checkpoint


def _load_network(path, which: str, observation_dim: int, action_dim: int, env_name: str) -> nn.Module:
    checkpoint = load_expert_checkpoint(path, observation_dim=observation_dim, action_dim=action_dim, env_name=env_name)
    actor, critic = build_expert_networks(observation_dim, action_dim, checkpoint["config"])
    net = actor if which == "actor" else critic
    try:
        net.load_state_dict(checkpoint[which])
    except RuntimeError as err:
        raise ValueError(f"the {which} in {path} does not match its config {checkpoint['config']}: {err}") from err
    net.eval().requires_grad_(False)
    return net


def load_expert_critic(path: str | Path, *, observation_dim: int, action_dim: int, env_name: str) -> nn.Module:
    """The expert's critic Q, ``[M, obs_dim + act_dim] -> [M, 1]``, frozen, in eval mode."""
    return _load_network(path, "critic", observation_dim, action_dim, env_name)


class _ActorLoc(nn.Module):
    """The location half of the actor's output: the policy's action before tanh."""

    def __init__(self, net: nn.Module, action_dim: int):
        super().__init__()
        self.net = net
        self.action_dim = action_dim

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation)[..., : self.action_dim]


def load_expert_actor(path: str | Path, *, observation_dim: int, action_dim: int, env_name: str) -> nn.Module:
    """The expert's actor as ``[M, obs_dim] -> [M, act_dim]`` (the pre-tanh location), frozen."""
    return _ActorLoc(_load_network(path, "actor", observation_dim, action_dim, env_name), action_dim).eval()
