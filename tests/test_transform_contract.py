"""RewardModelTransform held to TorchRL's transform contract, and the pickling it needs for ParallelEnv workers.

The eleven tests of TorchRL's ``TransformBase`` (test/transforms/_transforms_common.py in TorchRL's
repository): single, serial and parallel envs (the transform inside each worker, and a transformed
batched env) with ``check_env_specs``, the transform on data without an env and inside a
``Compose``, on a real env, before a model, in a replay buffer, and its inverse. Each also checks
the values written against an independent computation (the members run one by one as
``nn.Sequential``). The env factories live in ``contract_envs.py`` so that spawned workers can
import them; the ensemble is captured from the parent through ``functools.partial``.
"""

from __future__ import annotations

import functools
import pickle
import re

import cloudpickle
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from contract_envs import ACT_DIM, OBS_DIM, expected_rewards, make_base_env, make_ensemble, make_env
from torchrl_annopref import RewardModelTransform
from torchrl_annopref.reward.ensemble import ACTIVATIONS

pytest.importorskip("gymnasium")


def transitions(n: int = 6, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=torch.randn(n, OBS_DIM, generator=g),
        action=torch.randn(n, ACT_DIM, generator=g),
        next=TensorDict(reward=torch.randn(n, 1, generator=g), batch_size=[n]),
        batch_size=[n],
    )


def assert_learned(td: TensorDict, ensemble, true_reward: torch.Tensor | None = None) -> None:
    """``("next", "reward")`` / ``"reward_std"`` are the ensemble's mean / std on (s_t, a_t); env_reward the true one."""
    mean, std = expected_rewards(ensemble, td["observation"], td["action"])
    torch.testing.assert_close(td["next", "reward"], mean)
    torch.testing.assert_close(td["next", "reward_std"], std)
    if true_reward is not None:
        torch.testing.assert_close(td["next", "env_reward"], true_reward)


def rollout_checked(env, ensemble, steps: int = 5) -> TensorDict:
    """check_env_specs, then a rollout whose every learned reward is checked; returns the rollout."""
    check_env_specs(env, seed=0)
    rollout = env.rollout(steps)
    assert_learned(rollout, ensemble)
    assert env.reward_keys == ["reward"]
    return rollout


def close(env) -> None:
    if not env.is_closed:
        env.close()


class TestRewardModelTransformContract:
    """The eleven tests of TorchRL's TransformBase."""

    def test_single_trans_env_check(self):
        ensemble = make_ensemble()
        rollout_checked(make_env(ensemble), ensemble)

    def test_serial_trans_env_check(self):
        ensemble = make_ensemble()
        env = SerialEnv(2, functools.partial(make_env, ensemble))
        try:
            rollout_checked(env, ensemble)
        finally:
            close(env)

    @pytest.mark.parametrize("start_method", ["fork", "spawn"])
    def test_parallel_trans_env_check(self, start_method):
        # The transform inside each worker, its ensemble captured from the parent: spawned workers
        # get it pickled, forked ones inherit it. ~20 s spawned on a loaded 2-core machine.
        ensemble = make_ensemble()
        env = ParallelEnv(2, functools.partial(make_env, ensemble), mp_start_method=start_method)
        try:
            rollout_checked(env, ensemble)
        finally:
            close(env)

    def test_trans_serial_env_check(self):
        ensemble = make_ensemble()
        env = TransformedEnv(SerialEnv(2, make_base_env), RewardModelTransform(ensemble))
        try:
            rollout_checked(env, ensemble)
        finally:
            close(env)

    def test_trans_parallel_env_check(self):
        ensemble = make_ensemble()
        env = TransformedEnv(ParallelEnv(2, make_base_env, mp_start_method="fork"), RewardModelTransform(ensemble))
        try:
            rollout_checked(env, ensemble)
        finally:
            close(env)

    def test_transform_no_env(self):
        ensemble = make_ensemble()
        td = transitions()
        true_reward = td["next", "reward"].clone()
        out = RewardModelTransform(ensemble)(td)
        assert out is td
        assert_learned(td, ensemble, true_reward)

    def test_transform_compose(self):
        ensemble = make_ensemble()
        td = transitions()
        true_reward = td["next", "reward"].clone()
        Compose(RewardModelTransform(ensemble))(td)
        assert_learned(td, ensemble, true_reward)

    def test_transform_env(self):
        ensemble = make_ensemble()
        env = make_env(ensemble)
        base = make_base_env()
        # reset: zeros for the entries the transform declares
        env.set_seed(3)
        reset = env.reset()
        assert reset["env_reward"].shape == reset["reward_std"].shape == (1,)
        assert reset["env_reward"].eq(0).all() and reset["reward_std"].eq(0).all()
        # step: the learned reward of (s_t, a_t), the true reward of the same action in the base env
        base.set_seed(3)
        base_reset = base.reset()
        torch.testing.assert_close(reset["observation"], base_reset["observation"])
        action = torch.tensor([0.7])
        step = env.step(reset.set("action", action))
        base_step = base.step(base_reset.set("action", action))
        assert_learned(step.unsqueeze(0), ensemble, base_step["next", "reward"].unsqueeze(0))
        assert not torch.equal(step["next", "reward"], step["next", "env_reward"])

    def test_transform_model(self):
        ensemble = make_ensemble()
        td = transitions()
        true_reward = td["next", "reward"].clone()
        doubled = TensorDictModule(lambda r: 2 * r, in_keys=[("next", "reward")], out_keys=["doubled"])
        model = nn.Sequential(RewardModelTransform(ensemble), doubled)
        model(td)
        assert_learned(td, ensemble, true_reward)
        torch.testing.assert_close(td["doubled"], 2 * expected_rewards(ensemble, td["observation"], td["action"])[0])

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, rbclass):
        ensemble = make_ensemble()
        td = transitions(10)
        true_reward = td["next", "reward"].clone()
        rb = rbclass(storage=LazyTensorStorage(10))
        rb.append_transform(RewardModelTransform(ensemble))
        rb.extend(td)
        sample = rb.sample(4)
        assert_learned(sample, ensemble)
        # each sampled transition keeps its own true reward: find it by its observation
        rows = (sample["observation"][:, None] == td["observation"][None]).all(-1).float().argmax(-1)
        torch.testing.assert_close(sample["next", "env_reward"], true_reward[rows])
        # the storage itself is untouched
        torch.testing.assert_close(rb.storage[:]["next", "reward"], true_reward)

    def test_transform_inverse(self):
        # No inverse: the action reaches the base env unchanged, and inv() leaves a tensordict as it is.
        ensemble = make_ensemble()
        transform = RewardModelTransform(ensemble)
        assert transform.in_keys_inv == [] and transform.out_keys_inv == []
        td = transitions()
        torch.testing.assert_close(transform.inv(td.clone()), td)
        env = make_env(ensemble)
        action_spec = env.action_spec
        assert action_spec == make_base_env().action_spec
        rollout = env.rollout(3)
        assert action_spec.is_in(rollout["action"])


# -- pickling ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "dumps, loads",
    [(pickle.dumps, pickle.loads), (cloudpickle.dumps, cloudpickle.loads)],
    ids=["pickle", "cloudpickle"],
)
@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_ensemble_and_transform_round_trip_through_pickle(dumps, loads, activation):
    ensemble = make_ensemble(activation=activation, output_activation=activation)
    transform = RewardModelTransform(ensemble, standardize=True)
    transform.reward_loc.fill_(0.25)
    transform.reward_scale.fill_(2.0)
    td = transitions()
    copy = loads(dumps(transform))
    assert copy.reward_model is not ensemble and copy.reward_model.activation == activation
    torch.testing.assert_close(
        copy(td.clone())["next", "reward"], transform(td.clone())["next", "reward"], rtol=0, atol=0
    )
    x = torch.randn(5, OBS_DIM + ACT_DIM)
    r, g = ensemble.reward_and_input_gradient(x)
    r_copy, g_copy = loads(dumps(ensemble)).reward_and_input_gradient(x)
    assert torch.equal(r, r_copy) and torch.equal(g, g_copy)


def test_transformed_env_round_trips_through_pickle():
    ensemble = make_ensemble()
    env = make_env(ensemble)
    copy = pickle.loads(pickle.dumps(env))
    for e in (env, copy):
        e.set_seed(0)
    torch.manual_seed(0)
    a = env.rollout(4)
    torch.manual_seed(0)
    b = copy.rollout(4)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert_learned(b, copy.transform[-1].reward_model)


def test_pickled_eval_env_clone_still_refused():
    # The clone of the training env's transform would report learned returns on an eval env: an
    # unpickled clone raises at its first reset as the clone itself does.
    ensemble = make_ensemble()
    train_env = make_env(ensemble)
    clone = pickle.loads(pickle.dumps(train_env.transform.clone()))
    eval_env = TransformedEnv(GymEnv("Pendulum-v1"), clone)
    with pytest.raises(RuntimeError, match="cloned from the transforms of another env"):
        eval_env.reset()


def test_torchrl_internal_clone_survives_pickling():
    # TransformedEnv(train_env, ...) clones the transforms onto the same base env: pickled before its
    # first step, the env still steps.
    ensemble = make_ensemble()
    wrapped = TransformedEnv(make_env(ensemble), StepCounter(), auto_unwrap=True)
    copy = pickle.loads(pickle.dumps(wrapped))
    assert_learned(copy.rollout(3), copy.transform[1].reward_model)


@pytest.mark.parametrize("owner", ["ensemble", "transform"])
def test_unpicklable_attribute_named_with_the_fix(owner):
    ensemble = make_ensemble()
    transform = RewardModelTransform(ensemble)
    target = ensemble if owner == "ensemble" else transform
    target.scale_fn = lambda z: torch.ops.aten.tanh(z)  # cloudpickle cannot store it: it reaches torch.ops
    name = type(target).__name__
    for dumps in (pickle.dumps, cloudpickle.dumps):
        with pytest.raises(TypeError) as refused:
            dumps(transform)
        message = str(refused.value)
        # the error cloudpickle raised is quoted in the middle; the rest is the whole sentence
        head, _, rest = message.partition(", which cannot (")
        assert re.fullmatch(rf"{name} cannot be pickled: its attribute 'scale_fn' holds <function .*<lambda>.*>", head)
        assert rest.startswith(f"{type(refused.value.__cause__).__name__}: ")
        assert rest.endswith(
            "). A spawned ParallelEnv pickles its workers' envs, and their transforms with them. Hold a "
            "module-level function or a plain object there rather than a lambda, a local function or an object "
            "tied to this process, or delete the attribute before pickling."
        )


# -- the reward in the workers, kept current ----------------------------------------------------------
@pytest.mark.parametrize("start_method", ["fork", pytest.param("spawn", marks=pytest.mark.slow)])
def test_sync_workers_reaches_the_workers_copies(start_method):
    ensemble = make_ensemble()
    relabeller = RewardModelTransform(ensemble, standardize=True)
    env = ParallelEnv(2, functools.partial(make_env, ensemble, standardize=True), mp_start_method=start_method)
    try:
        env.set_seed(0)
        env.reset()
        ensemble.reset_parameters()  # a reward update in the parent
        relabeller.reward_loc.fill_(0.5)
        relabeller.reward_scale.fill_(4.0)
        stale = env.rollout(2)
        mean, _ = expected_rewards(ensemble, stale["observation"], stale["action"])
        assert not torch.allclose(stale["next", "reward"], (mean - 0.5) / 4.0)  # the workers' copies are stale
        assert relabeller.sync_workers(env) == 2
        fresh = env.rollout(2)
        mean, std = expected_rewards(ensemble, fresh["observation"], fresh["action"])
        torch.testing.assert_close(fresh["next", "reward"], (mean - 0.5) / 4.0)
        torch.testing.assert_close(fresh["next", "reward_std"], std / 4.0)
    finally:
        close(env)


def test_sync_workers_refuses_what_it_cannot_reach():
    ensemble = make_ensemble()
    relabeller = RewardModelTransform(ensemble)
    with pytest.raises(TypeError, match="takes a batched env .* got TransformedEnv"):
        relabeller.sync_workers(make_env(ensemble))
    env = SerialEnv(2, make_base_env)
    try:
        with pytest.raises(ValueError, match="worker0 of the SerialEnv holds no RewardModelTransform"):
            relabeller.sync_workers(env)
    finally:
        close(env)
    other = SerialEnv(2, functools.partial(make_env, make_ensemble(num_members=5)))  # another architecture
    try:
        with pytest.raises(ValueError, match="holds no RewardModelTransform over an ensemble like this one"):
            relabeller.sync_workers(other)
    finally:
        close(other)
