"""An ensemble of reward MLPs run as one vectorised computation.

Members' parameters are stacked along a leading member dimension and each
member's function is mapped over them with :func:`torch.vmap`, so the ensemble
costs one batched matmul per layer rather than a Python loop over members.
Because every member is a plain MLP, the gradient of its reward with respect
to its input is written out layer by layer (:meth:`reward_and_input_gradient`):
that is what the saliency terms of the loss need, and autograd can train
through it with ordinary first-order backward passes instead of
``create_graph=True`` double-backward.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, overload

import cloudpickle
import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_annopref._utils import check_int

# Each activation with its backward: ``backward(g, z, y)`` = g · act'(z), where
# z is the pre-activation and y = act(z). The fused ATen backward kernels do it
# in one pass over memory and are themselves differentiable. For the piecewise-linear
# activations act'' = 0, so z (or y) is detached: autograd then skips building
# full-size zero gradients for it. ATen's silu_backward has no derivative itself,
# so SiLU's is written out. Every function is a module-level one, and the ensemble
# holds only the activations' names: the ensemble pickles by reference to them
# (with pickle, and with cloudpickle, which ParallelEnv uses to send envs to its workers).
_LEAKY_SLOPE = 0.01


def _leaky_relu(z: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.leaky_relu(z, _LEAKY_SLOPE)


def _leaky_relu_backward(g: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.leaky_relu_backward(g, z.detach(), _LEAKY_SLOPE, False)


def _relu_backward(g: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.threshold_backward(g, y.detach(), 0)


def _tanh_backward(g: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.tanh_backward(g, y)


def _sigmoid_backward(g: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.sigmoid_backward(g, y)


def _silu_backward(g: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    s = torch.sigmoid(z)
    return g * (s * (1 + z * (1 - s)))


def _identity(z: torch.Tensor) -> torch.Tensor:
    return z


def _identity_backward(g: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return g


def _leaky_relu_module() -> nn.Module:
    return nn.LeakyReLU(_LEAKY_SLOPE)


#: name -> (activation, its backward ``(g, z, y) -> g · act'(z)``, the :mod:`torch.nn` module class).
ACTIVATIONS = {
    "leaky_relu": (_leaky_relu, _leaky_relu_backward, _leaky_relu_module),
    "relu": (torch.relu, _relu_backward, nn.ReLU),
    "tanh": (torch.tanh, _tanh_backward, nn.Tanh),
    "sigmoid": (torch.sigmoid, _sigmoid_backward, nn.Sigmoid),
    "silu": (torch.nn.functional.silu, _silu_backward, nn.SiLU),
    "identity": (_identity, _identity_backward, nn.Identity),
}
# Matmuls whose output width is a multiple of the SIMD width run faster on CPU for
# large row counts (300 -> 304, docs/benchmarks.md). Hidden layers are
# padded at compute time with units whose in- and out-weights are constant zeros,
# so the function and every gradient are unchanged. Below _PAD_MIN_ROWS rows the
# cost of padding the weights outweighs the gain (one env step is one row).
_PAD_TO = 16
_PAD_MIN_ROWS = 1024


def _check_activation(name: str, what: str) -> None:
    if name not in ACTIVATIONS:
        raise ValueError(f"{what}={name!r} is not supported; choose one of {sorted(ACTIVATIONS)}.")


# What pickling a module's ``__dict__`` stores by other routes: its tensors and submodules (checked by
# their own pickling), and the env a TorchRL transform sits in (the env's own pickling).
_PICKLED_ELSEWHERE = frozenset({"_parameters", "_buffers", "_modules", "_container", "_parent"})


def checked_pickle_state(owner: nn.Module, state: dict) -> dict:
    """``state`` (``owner``'s ``__dict__`` being pickled), refused by name where an entry cannot be pickled.

    Pickle's own error names the object that failed ("Can't pickle <function <lambda>...>", "cannot
    pickle '_Ops' object") but not where it is held; this names the attribute and the fix. Each
    entry other than tensors, modules and the env is tried with cloudpickle (what ParallelEnv sends
    its workers' envs with; it stores what pickle stores and more), a small cost: they are names,
    numbers and functions held by reference.
    """
    for name, value in state.items():
        if name in _PICKLED_ELSEWHERE or isinstance(value, (torch.Tensor, nn.Module)):
            continue
        try:
            cloudpickle.dumps(value)
        except Exception as err:
            raise TypeError(
                f"{type(owner).__name__} cannot be pickled: its attribute {name!r} holds {value!r}, which "
                f"cannot ({type(err).__name__}: {err}). A spawned ParallelEnv pickles its workers' envs, and "
                "their transforms with them. Hold a module-level function or a plain object there rather "
                "than a lambda, a local function or an object tied to this process, or delete the "
                "attribute before pickling."
            ) from err
    return state


class RewardModelEnsemble(TensorDictModuleBase):
    """Ensemble of reward MLPs r_m(s, a), members vectorised with vmap.

    Reads ``"observation"`` ``[*B, obs_dim]`` and ``"action"`` ``[*B, act_dim]``
    and returns a new TensorDict of batch ``[E, *B]`` (member dimension first,
    as :class:`tensordict.nn.EnsembleModule`) holding ``"member_reward"``
    ``[E, *B, 1]``.

    Devices: the ensemble computes on its parameters' device (:attr:`device`, set with
    ``.to()``). Observations and actions on another device are moved there, and rewards,
    gradients and saliency maps come back on the ensemble's device (docs/device.md);
    :meth:`rewards_from_input` and :meth:`reward_and_input_gradient` take x on that device,
    as :meth:`concat_inputs` returns it.

    Args:
        observation_dim: size of the observation vector.
        action_dim: size of the action vector.

    Keyword Args:
        num_members (int): ensemble size E. Default 3 (the paper).
        num_cells (int or sequence of int): hidden widths. An int is repeated
            ``depth`` times. Default 300.
        depth (int): number of hidden layers when ``num_cells`` is an int. Default 3.
        activation (str): hidden activation, one of :data:`ACTIVATIONS`.
            Default ``"leaky_relu"`` (B-Pref's reward network).
        output_activation (str): squashing of the reward. Default ``"tanh"``.
        seed (int, optional): seeds the initialisation through a private
            generator, leaving the global RNG untouched. Same seed, same weights.
        observation_key, action_key, out_key: tensordict keys.

    Each member is initialised independently with the default of
    :class:`torch.nn.Linear` (uniform in ±1/sqrt(fan_in)); :meth:`reset_parameters` draws
    them anew (what ``loss.reset_parameters_recursive()`` calls).

    The ensemble pickles (a spawned :class:`~torchrl.envs.ParallelEnv` pickles the envs'
    transforms for its workers): it holds its activations' names and module-level functions.

    Examples:
        >>> ens = RewardModelEnsemble(4, 2, num_cells=16, seed=0)
        >>> out = ens(TensorDict(observation=torch.randn(5, 4), action=torch.randn(5, 2), batch_size=[5]))
        >>> out["member_reward"].shape
        torch.Size([3, 5, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        num_members: int = 3,
        num_cells: int | Sequence[int] = 300,
        depth: int = 3,
        activation: str = "leaky_relu",
        output_activation: str = "tanh",
        seed: int | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        out_key: NestedKey = "member_reward",
    ):
        super().__init__()
        for name, value in (
            ("observation_dim", observation_dim),
            ("action_dim", action_dim),
            ("num_members", num_members),
        ):
            check_int(name, value)
        if isinstance(num_cells, int):
            num_cells = [num_cells] * depth
        num_cells = list(num_cells)
        if any(not isinstance(c, int) or c < 1 for c in num_cells):
            raise ValueError(f"num_cells must be positive ints, got {num_cells!r}.")
        _check_activation(activation, "activation")
        _check_activation(output_activation, "output_activation")
        self._act, self._act_backward, _ = ACTIVATIONS[activation]
        self._out, self._out_backward, _ = ACTIVATIONS[output_activation]
        self.activation = activation
        self.output_activation = output_activation
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.num_members = num_members
        self.num_cells = num_cells
        self.in_keys = [observation_key, action_key]
        self.out_keys = [out_key]

        # The seed's generator draws the initialisation and every reset_parameters() after it.
        self._generator = None if seed is None else torch.Generator().manual_seed(seed)
        sizes = [observation_dim + action_dim, *num_cells, 1]
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(num_members, fan_in, fan_out)) for fan_in, fan_out in zip(sizes[:-1], sizes[1:])]
        )
        self.biases = nn.ParameterList([nn.Parameter(torch.empty(num_members, fan_out)) for fan_out in sizes[1:]])
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Draws every member's weights and biases anew, each member independently.

        Uniform in ±1/sqrt(fan_in) (the default of :class:`torch.nn.Linear`), drawn on the CPU
        from the generator of ``seed`` (the global RNG without one) and copied into the
        parameters in place, so an optimiser holding them keeps training them. With a seed the
        draws are reproducible: the k-th reset of two ensembles built with one seed gives the
        same weights.
        """
        for w, b in zip(self.weights, self.biases):
            bound = 1.0 / math.sqrt(w.shape[1])
            w.copy_(torch.empty(w.shape).uniform_(-bound, bound, generator=self._generator))
            b.copy_(torch.empty(b.shape).uniform_(-bound, bound, generator=self._generator))

    def reset_parameters_recursive(self, parameters: TensorDictBase | None = None) -> TensorDictBase | None:
        """:meth:`reset_parameters`, as TorchRL losses call it (``loss.reset_parameters_recursive()``).

        With ``parameters`` (a TensorDict of this module's parameters, as
        ``TensorDict.from_module(ensemble)`` gives) those are drawn anew in place and returned.
        """
        if parameters is None:
            self.reset_parameters()
            return None
        with parameters.to_module(self):
            self.reset_parameters()
        return parameters

    def __getstate__(self) -> dict:
        return checked_pickle_state(self, super().__getstate__())

    @property
    def device(self) -> torch.device:
        """The device the members compute on (that of their parameters)."""
        return self.weights[0].device

    @property
    def input_dim(self) -> int:
        """Size of x = concat(observation, action)."""
        return self.observation_dim + self.action_dim

    # -- per-member functions, mapped over the stacked parameters -------------
    def _padded_parameters(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        weights, biases = [], []
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            pad_in = 0 if i == 0 else -w.shape[1] % _PAD_TO
            pad_out = 0 if i == last else -w.shape[2] % _PAD_TO
            weights.append(torch.nn.functional.pad(w, (0, pad_out, 0, pad_in)))
            biases.append(torch.nn.functional.pad(b, (0, pad_out)))
        return weights, biases

    def _member_reward(self, weights, biases, x):
        # Serves one member's [D, H] weights under vmap and all members' stacked [E, D, H]
        # weights alike: x [N, D] broadcasts against either, the bias against the rows.
        h = x
        for w, b in zip(weights[:-1], biases[:-1]):
            h = self._act(h @ w + b.unsqueeze(-2))
        return self._out(h @ weights[-1] + biases[-1].unsqueeze(-2)).squeeze(-1)

    def _member_reward_and_grad(self, weights, biases, x):
        pre, post = [], []
        h = x
        for w, b in zip(weights[:-1], biases[:-1]):
            z = torch.addmm(b, h, w)
            h = self._act(z)
            pre.append(z)
            post.append(h)
        u = torch.addmm(biases[-1], h, weights[-1])
        r = self._out(u)
        # dr/dh_last = out'(u) · w_out: an outer product, cheaper as a broadcast multiply.
        g = self._out_backward(torch.ones_like(u), u, r) * weights[-1].squeeze(-1)
        for w, z, y in zip(reversed(weights[:-1]), reversed(pre), reversed(post)):
            g = self._act_backward(g, z, y) @ w.T
        return r.squeeze(-1), g

    def _map(self, fn, x: torch.Tensor):
        """Runs ``fn`` for every member on the shared input ``x`` ``[*B, D]``."""
        batch_shape = x.shape[:-1]
        if batch_shape.numel() >= _PAD_MIN_ROWS:
            weights, biases = self._padded_parameters()
        else:
            weights, biases = list(self.weights), list(self.biases)
        out = torch.vmap(fn, in_dims=(0, 0, None))(weights, biases, x.reshape(-1, x.shape[-1]))
        if isinstance(out, tuple):
            return tuple(o.reshape(self.num_members, *batch_shape, *o.shape[2:]) for o in out)
        return out.reshape(self.num_members, *batch_shape)

    def _check_input(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.input_dim:
            raise ValueError(
                f"expected inputs whose last dimension is observation_dim + action_dim = "
                f"{self.observation_dim} + {self.action_dim} = {self.input_dim}, got shape {tuple(x.shape)}."
            )

    # -- public API ----------------------------------------------------------
    def concat_inputs(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """x = concat(observation, action) ``[*B, obs_dim + act_dim]``, with shape checks.

        x is on the ensemble's :attr:`device` in its dtype, whatever the inputs' device:
        so every reward and gradient below is computed, and returned, where the members are.
        """
        if observation.shape[-1] != self.observation_dim or action.shape[-1] != self.action_dim:
            raise ValueError(
                f"expected observation [..., {self.observation_dim}] and action [..., {self.action_dim}], "
                f"got {tuple(observation.shape)} and {tuple(action.shape)}."
            )
        if observation.shape[:-1] != action.shape[:-1]:
            raise ValueError(
                f"observation {tuple(observation.shape)} and action {tuple(action.shape)} "
                "must share their batch dimensions."
            )
        # Envs may hand float64 actions to transforms (after DoubleToFloat's inverse).
        dtype, device = self.weights[0].dtype, self.weights[0].device
        return torch.cat([observation.to(device, dtype), action.to(device, dtype)], dim=-1)

    def rewards_from_input(self, x: torch.Tensor) -> torch.Tensor:
        """Member rewards ``[E, *B]`` for inputs x ``[*B, D]``."""
        self._check_input(x)
        if x.shape[:-1].numel() >= _PAD_MIN_ROWS:
            return self._map(self._member_reward, x)
        # Small batches (one env step is one row): every member at once on the stacked parameters,
        # the arithmetic vmap would run, without its per-call cost.
        r = self._member_reward(list(self.weights), list(self.biases), x.reshape(-1, x.shape[-1]))
        return r.reshape(self.num_members, *x.shape[:-1])

    def member_rewards(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Member rewards r_m(s, a) ``[E, *B]`` (no trailing singleton)."""
        return self.rewards_from_input(self.concat_inputs(observation, action))

    @overload
    def mean_reward(
        self, observation: torch.Tensor, action: torch.Tensor, *, with_std: Literal[False] = False
    ) -> torch.Tensor: ...

    @overload
    def mean_reward(
        self, observation: torch.Tensor, action: torch.Tensor, *, with_std: Literal[True]
    ) -> tuple[torch.Tensor, torch.Tensor]: ...

    def mean_reward(
        self, observation: torch.Tensor, action: torch.Tensor, *, with_std: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """The learned reward r̂(s, a) = (1/E) Σ_m r_m(s, a), ``[*B]``, on the ensemble's device.

        What SAC sees (:class:`~torchrl_annopref.RewardModelTransform`) and what a learned
        return sums. With ``with_std``, also the members' spread, their population standard
        deviation ``[*B]`` (``correction=0``). Gradients flow; wrap in ``torch.no_grad()`` to
        read it only.

        Examples:
            >>> ens = RewardModelEnsemble(4, 2, num_cells=16, seed=0)
            >>> obs, act = torch.randn(5, 4), torch.randn(5, 2)
            >>> mean, std = ens.mean_reward(obs, act, with_std=True)
            >>> mean.shape, std.shape
            (torch.Size([5]), torch.Size([5]))
            >>> torch.equal(ens.mean_reward(obs, act), ens.member_rewards(obs, act).mean(0))
            True
        """
        rewards = self.member_rewards(observation, action)  # [E, *B]
        if with_std:
            return rewards.mean(0), rewards.std(0, correction=0)
        return rewards.mean(0)

    def reward_and_input_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rewards ``[E, *B]`` and their input gradients ∇_x r_m(x) ``[E, *B, D]``.

        Computed analytically (a hand-written backward pass through the MLP);
        both outputs are differentiable functions of the parameters, so a loss
        on the gradient trains the members with a plain ``backward()``.
        """
        self._check_input(x)
        return self._map(self._member_reward_and_grad, x)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        act = tensordict.get(self.in_keys[1])
        reward = self.member_rewards(obs, act).unsqueeze(-1)
        return TensorDict(
            {self.out_keys[0]: reward},
            batch_size=[self.num_members, *tensordict.batch_size],
            device=reward.device,
        )

    def member_module(self, index: int) -> nn.Sequential:
        """Member ``index`` as an independent :class:`torch.nn.Sequential` (a copy)."""
        layers: list[nn.Module] = []
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            linear = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                linear.weight.copy_(w[index].T)
                linear.bias.copy_(b[index])
            layers.append(linear)
            last = i == len(self.weights) - 1
            layers.append(ACTIVATIONS[self.output_activation if last else self.activation][2]())
        return nn.Sequential(*layers)

    def extra_repr(self) -> str:
        return (
            f"members={self.num_members}, in={self.input_dim}, cells={self.num_cells}, "
            f"activation={self.activation}, output_activation={self.output_activation}"
        )
