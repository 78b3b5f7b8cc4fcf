"""Scripted (synthetic) teachers with the irrationalities of the B-Pref benchmark.

A :class:`ScriptedTeacher` labels pairs of segments from their true rewards the
way B-Pref's teachers do (Lee et al., 2021, "B-Pref: Benchmarking
Preference-Based Reinforcement Learning"), with one deliberate difference: the
skip and equal thresholds are ``eps * margin`` after every update, where B-Pref
multiplies by ``eps`` a second time after its first feedback round. See
``docs/teachers.md``.
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_annopref._utils import check_int, check_number, make_generator
from torchrl_annopref.data.keys import PreferenceKeys, resolve_keys
from torchrl_annopref.objectives.functional import bradley_terry_probability

__all__ = ["PRESETS", "ScriptedTeacher", "myopic_returns"]

_ORACLE = {"beta": -1.0, "gamma": 1.0, "eps_mistake": 0.0, "eps_skip": 0.0, "eps_equal": 0.0}

#: B-Pref's six teachers. Each entry is a full set of :class:`ScriptedTeacher`
#: parameters; ``ScriptedTeacher.from_preset(name, **overrides)`` combines them.
PRESETS: dict[str, dict[str, float]] = {
    "oracle": dict(_ORACLE),
    "noisy": {**_ORACLE, "beta": 1.0},
    "mistake": {**_ORACLE, "eps_mistake": 0.1},
    "skip": {**_ORACLE, "eps_skip": 0.1},
    "equal": {**_ORACLE, "eps_equal": 0.1},
    "myopic": {**_ORACLE, "gamma": 0.9},
}


def myopic_returns(reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """Segment returns with step t of T weighted by ``gamma ** (T - 1 - t)``.

    Args:
        reward: per-step rewards ``[*B, T]``.
        gamma: myopia factor in (0, 1]; 1 gives the plain sum.

    Returns:
        ``[*B]``: the last step counts fully, earlier steps less (B-Pref's myopic teacher).
    """
    T = reward.shape[-1]
    exponents = torch.arange(T - 1, -1, -1, device=reward.device, dtype=reward.dtype)
    return (reward * gamma**exponents).sum(-1)


class ScriptedTeacher(TensorDictModuleBase):
    """B-Pref's scripted teacher: labels segment pairs from their true rewards.

    For every pair, with G_i the (undiscounted) true return of segment i, in order:

    1. **skip**: the pair is dropped if ``max(G0, G1) <= thres_skip``; like B-Pref,
       only while ``thres_skip > 0``.
    2. **myopic**: the returns used by steps 3–4 weight step t of T by
       ``gamma ** (T - 1 - t)`` (recent steps count most).
    3. **stochastic** (``beta > 0``): label ~ Bernoulli(sigmoid(beta (G1' - G0'))), the
       Bradley–Terry model the reward is learned with
       (:func:`~torchrl_annopref.objectives.bradley_terry_probability`);
       **deterministic** (``beta <= 0``): label = 1 if G1' > G0' else 0.
    4. **mistake**: the label is flipped with probability ``eps_mistake``.
    5. **equal**: label = 0.5 where ``|G0 - G1| < thres_equal`` (undiscounted
       returns); applied last, so it overrides steps 3–4.

    The label is P(segment_1 ≻ segment_0). Thresholds come from
    :meth:`update_thresholds`: ``thres_skip = eps_skip * margin`` and
    ``thres_equal = eps_equal * margin``.

    Reads ``("segment_0", "env_reward")`` and ``("segment_1", "env_reward")``, each
    ``[N, T]`` (a trailing singleton ``[N, T, 1]`` is accepted). Calling the
    teacher returns the kept queries ``[N_kept]`` (skipped ones removed) with
    ``"preference"`` ``[N_kept]`` float32 in {0., 0.5, 1.}; :meth:`label` also
    returns which queries were kept. The names are those of ``keys``.

    Keyword Args:
        beta (float): rationality; ``<= 0`` is deterministic. Default -1 (oracle).
        gamma (float): myopia factor in (0, 1]. Default 1.
        eps_mistake (float): probability in [0, 1] of flipping a label. Default 0.
        eps_skip (float): skip threshold as a fraction of the margin, >= 0. Default 0.
        eps_equal (float): equal threshold as a fraction of the margin, >= 0. Default 0.
        generator (torch.Generator, optional): CPU generator for the teacher's
            random draws. Takes precedence over ``seed``.
        seed (int, optional): seeds a private generator. With neither, the
            generator is seeded non-deterministically.
        keys (PreferenceKeys, optional): the names of the queries' entries: the segment
            roots, ``env_reward`` (read) and ``preference`` (written). Default ``PreferenceKeys()``.
        reward_key, preference_key (NestedKey, optional): shorthands that rename ``keys``'s
            ``env_reward`` and ``preference``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_annopref import ScriptedTeacher
        >>> teacher = ScriptedTeacher.from_preset("mistake", seed=0)
        >>> queries = TensorDict(
        ...     {"segment_0": {"env_reward": torch.zeros(4, 50)},
        ...      "segment_1": {"env_reward": torch.ones(4, 50)}}, batch_size=[4])
        >>> teacher(queries)["preference"].shape
        torch.Size([4])

        The state_dict carries the thresholds and the generator, so a resumed teacher
        draws what this one would:

        >>> resumed = ScriptedTeacher.from_preset("mistake", seed=1)
        >>> resumed.load_state_dict(teacher.state_dict())
        <All keys matched successfully>
        >>> torch.equal(resumed(queries.clone())["preference"], teacher(queries.clone())["preference"])
        True
    """

    def __init__(
        self,
        *,
        beta: float = -1.0,
        gamma: float = 1.0,
        eps_mistake: float = 0.0,
        eps_skip: float = 0.0,
        eps_equal: float = 0.0,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        keys: PreferenceKeys | None = None,
        reward_key: NestedKey | None = None,
        preference_key: NestedKey | None = None,
    ):
        super().__init__()
        self.beta = check_number("beta", beta)
        self.gamma = check_number("gamma", gamma, 0, 1, low_open=True)
        self.eps_mistake = check_number("eps_mistake", eps_mistake, 0, 1)
        self.eps_skip = check_number("eps_skip", eps_skip, 0)
        self.eps_equal = check_number("eps_equal", eps_equal, 0)
        self.generator = make_generator(generator, seed)
        self.keys = resolve_keys(keys, env_reward=reward_key, preference=preference_key)
        self.reward_key = self.keys.env_reward
        self.in_keys = self.keys.segment_entries("env_reward")
        self.out_keys = [self.keys.preference]
        self.margin: float | None = None
        self.thres_skip = 0.0
        self.thres_equal = 0.0

    @classmethod
    def from_preset(cls, name: str, **overrides) -> ScriptedTeacher:
        """A teacher from one of :data:`PRESETS`, with any parameter overridden.

        ``from_preset("mistake", gamma=0.9, seed=0)`` is a myopic teacher that
        also makes mistakes.
        """
        if name not in PRESETS:
            raise ValueError(f"unknown teacher preset {name!r}; choose one of {sorted(PRESETS)}.")
        return cls(**{**PRESETS[name], **overrides})

    @property
    def config(self) -> dict[str, float]:
        """The five B-Pref parameters."""
        return {
            "beta": self.beta,
            "gamma": self.gamma,
            "eps_mistake": self.eps_mistake,
            "eps_skip": self.eps_skip,
            "eps_equal": self.eps_equal,
        }

    def update_thresholds(self, mean_episode_return: float, segment_length: int, max_episode_steps: int) -> None:
        """Sets the skip and equal thresholds from recent training returns.

        ``margin = mean_episode_return * segment_length / max_episode_steps``
        (the expected true return of one segment), then
        ``thres_skip = eps_skip * margin`` and ``thres_equal = eps_equal * margin``,
        the same formula at every round.

        Args:
            mean_episode_return: mean true return of the last training episodes
                (B-Pref and the paper: the last 10).
            segment_length: T, steps per segment.
            max_episode_steps: the environment's episode length limit.
        """
        mean_episode_return = check_number("mean_episode_return", mean_episode_return)
        for name, value in (("segment_length", segment_length), ("max_episode_steps", max_episode_steps)):
            check_int(name, value)
        self.margin = mean_episode_return * segment_length / max_episode_steps
        self.thres_skip = self.eps_skip * self.margin
        self.thres_equal = self.eps_equal * self.margin

    def _rewards(self, queries: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        rewards = []
        for key in self.in_keys:
            if key not in queries.keys(include_nested=True):
                raise KeyError(
                    f"ScriptedTeacher needs the true per-step reward at {key!r} "
                    f"(shape [N, T]); the queries have {sorted(map(str, queries.keys(True, True)))}."
                )
            r = queries.get(key)
            if r.ndim == 3 and r.shape[-1] == 1:
                r = r.squeeze(-1)
            if r.ndim != 2 or r.shape[0] != queries.batch_size[0]:
                raise ValueError(
                    f"{key!r} must have shape [N, T] with N = {queries.batch_size[0]}, got {tuple(r.shape)}."
                )
            if not torch.isfinite(r).all():
                raise ValueError(f"{key!r} holds NaN or infinite rewards.")
            rewards.append(r)
        if rewards[0].shape != rewards[1].shape:
            raise ValueError(
                f"both segments must have the same length; got {tuple(rewards[0].shape)} and {tuple(rewards[1].shape)}."
            )
        return rewards[0], rewards[1]

    def _rand(self, n: int, device) -> torch.Tensor:
        return torch.rand(n, generator=self.generator).to(device)

    def label(self, queries: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        """Labels ``queries`` ``[N]``.

        Returns:
            the kept queries ``[N_kept]`` (a new TensorDict) with ``keys.preference``
            set, and the boolean mask ``[N]`` of kept queries.
        """
        if queries.batch_dims != 1:
            raise ValueError(f"queries must have one batch dimension [N], got batch_size {tuple(queries.batch_size)}.")
        if (self.eps_skip > 0 or self.eps_equal > 0) and self.margin is None:
            raise RuntimeError(
                "this teacher skips or answers 'equal' relative to a margin: call "
                "update_thresholds(mean_episode_return, segment_length, max_episode_steps) before labelling."
            )
        r0, r1 = self._rewards(queries)
        g0, g1 = r0.sum(-1), r1.sum(-1)
        keep = torch.ones_like(g0, dtype=torch.bool)
        if self.thres_skip > 0:
            keep = torch.maximum(g0, g1) > self.thres_skip
            r0, r1, g0, g1 = r0[keep], r1[keep], g0[keep], g1[keep]
        n = g0.shape[0]

        d0, d1 = myopic_returns(r0, self.gamma), myopic_returns(r1, self.gamma)
        if self.beta > 0:
            p1 = bradley_terry_probability(d0, d1, beta=self.beta)
            preference = (self._rand(n, p1.device) < p1).to(torch.float32)
        else:
            preference = (d1 > d0).to(torch.float32)
        if self.eps_mistake > 0:
            flip = self._rand(n, preference.device) < self.eps_mistake
            preference = torch.where(flip, 1.0 - preference, preference)
        # Decided on undiscounted returns and applied last (B-Pref's order).
        preference = torch.where((g0 - g1).abs() < self.thres_equal, 0.5, preference)

        labelled = queries[keep]
        labelled.set(self.out_keys[0], preference)
        return labelled, keep

    def forward(self, queries: TensorDictBase) -> TensorDictBase:
        """Labels ``queries`` and returns the kept ones (see :meth:`label`)."""
        return self.label(queries)[0]

    # nn.Module's state_dict() stores this under "_extra_state" and load_state_dict() hands it back, so
    # torch.save(teacher.state_dict()) resumes the teacher, also inside another module.
    def get_extra_state(self) -> dict:
        """What a resume needs: the parameters (to refuse another teacher's state), margin,
        thresholds and the generator's state."""
        return {
            "config": self.config,
            "margin": self.margin,
            "thres_skip": self.thres_skip,
            "thres_equal": self.thres_equal,
            "rng_state": self.generator.get_state(),
        }

    def set_extra_state(self, state: dict) -> None:
        """Restores :meth:`get_extra_state`; refuses a state saved by a teacher with other parameters."""
        if state["config"] != self.config:
            raise ValueError(f"the saved teacher had parameters {state['config']}, this one has {self.config}.")
        self.margin = state["margin"]
        self.thres_skip = float(state["thres_skip"])
        self.thres_equal = float(state["thres_equal"])
        self.generator.set_state(state["rng_state"])

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.config.items())
