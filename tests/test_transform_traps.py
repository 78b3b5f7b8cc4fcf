"""RewardModelTransform on every replay storage, with prefetching, cloned into an eval env, beside RewardSum."""

import doctest

import pytest
import torch
from tensordict import TensorDict, is_tensor_collection, lazy_stack
from torchrl.data import (
    LazyMemmapStorage,
    LazyStackStorage,
    LazyTensorStorage,
    ListStorage,
    ReplayBuffer,
    Storage,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
    TensorStorage,
)

from torchrl_annopref import RewardModelEnsemble, RewardModelTransform
from torchrl_annopref.reward import transform as transform_module

OBS, ACT, ENVS, CAPACITY = 3, 1, 3, 24  # ndim=2 storages: 8 rows of ENVS transitions


def transitions(start, steps, *, ndim, from_env=True):
    """``ENVS * steps`` transitions numbered from ``start``; the true reward of transition ``tid`` is tid / 100.

    ``from_env``: as written by an env ending with the transform (``env_reward`` holds the
    true reward, ``reward`` a stale learned one); otherwise raw (``reward`` is the true reward).
    ndim=2 storages are extended with ``[ENVS, steps]`` (a collector's batch over envs).
    """
    tid = torch.arange(start, start + ENVS * steps)
    tid = tid.reshape(ENVS, steps) if ndim == 2 else tid
    true = (tid.float() / 100).unsqueeze(-1)
    if from_env:
        nxt = {"reward": torch.full_like(true, 7.0), "env_reward": true, "reward_std": torch.zeros_like(true)}
    else:
        nxt = {"reward": true}
    return TensorDict(
        tid=tid,
        observation=torch.randn(*tid.shape, OBS),
        action=torch.randn(*tid.shape, ACT),
        next=TensorDict(nxt, batch_size=tid.shape),
        batch_size=tid.shape,
    )


def stored(rb):
    """Every stored transition (all filled rows), read straight from the storage."""
    storage = rb.storage
    if isinstance(storage, TensorStorage):
        return storage.get(slice(None))
    items = storage.get(list(range(len(storage))))
    return items if is_tensor_collection(items) else lazy_stack(items)


def assert_relabelled(rb, ens):
    data = stored(rb)
    expected = ens.member_rewards(data["observation"], data["action"])
    torch.testing.assert_close(data["next", "reward"], expected.mean(0).unsqueeze(-1))
    torch.testing.assert_close(data["next", "reward_std"], expected.std(0, correction=0).unsqueeze(-1))
    torch.testing.assert_close(data["next", "env_reward"], (data["tid"].float() / 100).unsqueeze(-1))


STORAGES = {
    "lazy-tensor": (lambda: LazyTensorStorage(CAPACITY), 1),
    "lazy-tensor-ndim2": (lambda: LazyTensorStorage(CAPACITY, ndim=2), 2),
    "lazy-memmap": (lambda: LazyMemmapStorage(CAPACITY), 1),
    "lazy-memmap-ndim2": (lambda: LazyMemmapStorage(CAPACITY, ndim=2), 2),
    "list": (lambda: ListStorage(CAPACITY), 1),
    "lazy-stack": (lambda: LazyStackStorage(CAPACITY), 1),
}


def _prioritized(storage):
    try:
        return TensorDictPrioritizedReplayBuffer(alpha=0.7, beta=0.5, storage=storage)
    except RuntimeError as err:  # TorchRL's C++ segment trees did not load (built against another torch)
        pytest.skip(str(err))


BUFFERS = {
    "rb": lambda storage: ReplayBuffer(storage=storage),
    "td-rb": lambda storage: TensorDictReplayBuffer(storage=storage),
    "td-prioritized-rb": _prioritized,
}


@pytest.mark.parametrize("buffer", BUFFERS)
@pytest.mark.parametrize("storage", STORAGES)
def test_relabel_every_storage(storage, buffer):
    make_storage, ndim = STORAGES[storage]
    ens = RewardModelEnsemble(OBS, ACT, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    rb, twin = BUFFERS[buffer](make_storage()), BUFFERS[buffer](make_storage())
    for r in (rb, twin):
        r.extend(transitions(0, 5, ndim=ndim))  # 15 of 24: a partly filled buffer (5 of 8 rows for ndim=2)

    # batch_size=4 transitions: one row a chunk for ndim=2, several chunks otherwise
    assert transform.relabel_replay_buffer(rb, batch_size=4) == 15
    assert_relabelled(rb, ens)
    assert len(rb) == len(twin) and rb.write_count == twin.write_count

    # the cursor is untouched: later extends (wrapping the ring) land where they would without relabelling
    for r in (rb, twin):
        r.extend(transitions(100, 5, ndim=ndim))
    torch.testing.assert_close(stored(rb)["tid"], stored(twin)["tid"])
    assert len(rb) == len(twin) == CAPACITY

    with torch.no_grad():
        ens.biases[-1].add_(0.3)  # a reward update, then relabel again
    assert transform.relabel_replay_buffer(rb, batch_size=4) == CAPACITY
    assert_relabelled(rb, ens)
    assert len(rb.sample(6)) == 6


@pytest.mark.parametrize("storage", ["lazy-tensor", "lazy-tensor-ndim2", "list", "lazy-stack"])
def test_relabel_raw_transitions_moves_the_true_reward_once(storage):
    make_storage, ndim = STORAGES[storage]
    ens = RewardModelEnsemble(OBS, ACT, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    rb = ReplayBuffer(storage=make_storage())
    rb.extend(transitions(0, 4, ndim=ndim, from_env=False))
    transform.relabel_replay_buffer(rb, batch_size=5)
    assert_relabelled(rb, ens)
    with torch.no_grad():
        ens.biases[-1].add_(0.3)
    transform.relabel_replay_buffer(rb, batch_size=5)
    assert_relabelled(rb, ens)  # env_reward is still the true reward, not the first learned one


@pytest.mark.parametrize("storage", ["lazy-tensor", "lazy-tensor-ndim2"])
def test_relabel_adds_reward_std_and_keeps_the_stored_env_reward(storage):
    make_storage, ndim = STORAGES[storage]
    ens = RewardModelEnsemble(OBS, ACT, num_cells=8, seed=0)
    rb = ReplayBuffer(storage=make_storage())
    rb.extend(transitions(0, 4, ndim=ndim).exclude(("next", "reward_std")))
    RewardModelTransform(ens).relabel_replay_buffer(rb)
    assert_relabelled(rb, ens)


@pytest.mark.parametrize("storage", ["list", "lazy-stack"])
def test_list_storage_moves_the_true_reward_per_transition(storage):
    ens = RewardModelEnsemble(OBS, ACT, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    rb = ReplayBuffer(storage=STORAGES[storage][0]())
    added = transitions(0, 2, ndim=1, from_env=False)
    rb.extend(added)
    transform.relabel_replay_buffer(rb)
    rb.extend(transitions(100, 2, ndim=1, from_env=False))  # raw again, after a relabel
    rb.add(transitions(200, 1, ndim=1, from_env=True)[0])
    transform.relabel_replay_buffer(rb)
    assert_relabelled(rb, ens)
    assert "env_reward" not in added["next"].keys()  # the caller's TensorDicts are not written to


def test_memmap_storage_without_env_reward_is_refused_before_any_write():
    transform = RewardModelTransform(RewardModelEnsemble(OBS, ACT, num_cells=8))
    rb = ReplayBuffer(storage=LazyMemmapStorage(CAPACITY))
    data = transitions(0, 4, ndim=1, from_env=False)
    rb.extend(data)
    with pytest.raises(RuntimeError, match="LazyMemmapStorage cannot take the new entries"):
        transform.relabel_replay_buffer(rb)
    torch.testing.assert_close(stored(rb)["next", "reward"], data["next", "reward"])  # true reward intact


class _DictStorage(Storage):
    """A storage type relabel_replay_buffer does not know."""

    def __init__(self, max_size):
        super().__init__(max_size)
        self.data = {}

    def set(self, cursor, data, *, set_cursor=True):
        for i, row in zip(torch.as_tensor(cursor).reshape(-1).tolist(), data):
            self.data[i] = row

    def get(self, index):
        return torch.stack([self.data[i] for i in torch.as_tensor(index).reshape(-1).tolist()])

    def __len__(self):
        return len(self.data)

    def _empty(self):
        self.data.clear()


def test_unsupported_storages_are_refused_clearly():
    transform = RewardModelTransform(RewardModelEnsemble(OBS, ACT, num_cells=8))
    rb = TensorDictReplayBuffer(storage=_DictStorage(CAPACITY), collate_fn=lambda rows: rows)
    rb.extend(transitions(0, 2, ndim=1))
    with pytest.raises(TypeError, match="cannot relabel a _DictStorage: use a LazyTensorStorage"):
        transform.relabel_replay_buffer(rb)
    rb = ReplayBuffer(storage=LazyTensorStorage(CAPACITY))
    rb.extend(torch.arange(5))
    with pytest.raises(TypeError, match="needs TensorDict transitions; this LazyTensorStorage holds Tensor"):
        transform.relabel_replay_buffer(rb)
    rb = ReplayBuffer(storage=ListStorage(CAPACITY))
    rb.extend([torch.zeros(2), torch.ones(2)])
    with pytest.raises(TypeError, match=r"this ListStorage holds \['Tensor'\]"):
        transform.relabel_replay_buffer(rb)


@pytest.mark.parametrize("buffer", ["rb", "td-rb"])
def test_prefetched_batches_are_renewed_after_relabel(buffer):
    ens = RewardModelEnsemble(OBS, ACT, num_cells=8, seed=0)
    transform = RewardModelTransform(ens)
    make = ReplayBuffer if buffer == "rb" else TensorDictReplayBuffer
    rb = make(storage=LazyTensorStorage(64), batch_size=8, prefetch=3)
    rb.extend(transitions(0, 20, ndim=1))  # stored reward 7.0: stale
    rb.sample()  # queues 3 batches sampled ahead, carrying 7.0
    assert rb.stats()["prefetch_queue_size"] == 3
    transform.relabel_replay_buffer(rb)
    assert rb.stats()["prefetch_queue_size"] == 0
    for _ in range(5):
        batch = rb.sample()
        expected = ens.member_rewards(batch["observation"], batch["action"]).mean(0).unsqueeze(-1)
        torch.testing.assert_close(batch["next", "reward"], expected)


def test_prefetch_drop_helper_keeps_sampling_working():
    rb = ReplayBuffer(storage=LazyTensorStorage(64), batch_size=8, prefetch=2)
    rb.extend(transitions(0, 20, ndim=1))
    rb.sample()
    with transform_module._prefetch_dropped(rb):
        assert rb.stats()["prefetch_queue_size"] == 0
    assert len(rb.sample()) == 8
    assert rb.stats()["prefetch_queue_size"] == 2  # prefetching resumes
    with transform_module._prefetch_dropped(ReplayBuffer(storage=LazyTensorStorage(8))):  # no prefetch: a no-op
        pass


# --- envs --------------------------------------------------------------------------------------


def _pendulum():
    pytest.importorskip("gymnasium")
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    return TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())


def _learned(ens, td):
    return ens.member_rewards(td["observation"], td["action"]).mean(0).unsqueeze(-1)


def test_torchrl_internal_clones_keep_working():
    from torchrl.collectors import Collector
    from torchrl.envs import RewardSum, StepCounter, TransformedEnv
    from torchrl.envs.utils import check_env_specs

    ens = RewardModelEnsemble(OBS, ACT, num_cells=16, depth=1, seed=0)
    env = _pendulum().append_transform(RewardModelTransform(ens))
    check_env_specs(env, seed=0)
    rollout = env.rollout(4)
    torch.testing.assert_close(rollout["next", "reward"], _learned(ens, rollout))

    collector = Collector(env, None, frames_per_batch=4, total_frames=8)
    for batch in collector:
        torch.testing.assert_close(batch["next", "reward"], _learned(ens, batch))
    collector.shutdown()

    # TorchRL clones the transform to build the parent env of a later transform, and when a
    # TransformedEnv wraps the training env: those clones stay on the same base env.
    env = _pendulum().append_transform(RewardModelTransform(ens)).append_transform(StepCounter(10))
    wrapped = TransformedEnv(env, RewardSum(), auto_unwrap=True)
    check_env_specs(wrapped, seed=0)
    rollout = wrapped.rollout(4)
    torch.testing.assert_close(rollout["next", "reward"], _learned(ens, rollout))
    torch.testing.assert_close(rollout["next", "episode_reward"], rollout["next", "reward"].cumsum(0))


def test_clone_into_an_eval_env_raises():
    from torchrl.envs import GymEnv, TransformedEnv

    ens = RewardModelEnsemble(OBS, ACT, num_cells=16, depth=1, seed=0)
    train_env = _pendulum().append_transform(RewardModelTransform(ens))
    eval_env = TransformedEnv(GymEnv("Pendulum-v1"), train_env.transform.clone())  # TorchRL's SAC example
    with pytest.raises(RuntimeError, match=r"cloned from the transforms of another env.*transform\[:-1\]\.clone\(\)"):
        eval_env.rollout(3)

    # what the error suggests: the eval env keeps the true reward
    eval_env = TransformedEnv(GymEnv("Pendulum-v1"), train_env.transform[:-1].clone())
    rollout = eval_env.rollout(3)
    assert "env_reward" not in rollout["next"].keys()
    assert not torch.allclose(rollout["next", "reward"], _learned(ens, rollout))

    # a clone still relabels transitions outside an env (e.g. appended to a replay buffer)
    clone = train_env.transform[-1].clone()
    data = transitions(0, 2, ndim=1, from_env=False)
    torch.testing.assert_close(clone(data.clone())["next", "reward"], _learned(ens, data))


def test_reward_sum_before_sums_the_true_reward_after_the_learned_one():
    from torchrl.envs import RewardSum

    ens = RewardModelEnsemble(OBS, ACT, num_cells=16, depth=1, seed=0)
    before = _pendulum().append_transform(RewardSum()).append_transform(RewardModelTransform(ens))
    after = _pendulum().append_transform(RewardModelTransform(ens)).append_transform(RewardSum())
    for env, summed in ((before, "env_reward"), (after, "reward")):
        env.set_seed(0)
        rollout = env.rollout(6)
        torch.testing.assert_close(rollout["next", "episode_reward"], rollout["next", summed].cumsum(0))
        assert not torch.allclose(rollout["next", "env_reward"], rollout["next", "reward"])  # the two differ


def test_class_docstring_example_runs():
    _pendulum()
    finder = doctest.DocTestFinder(recurse=False)
    (test,) = finder.find(RewardModelTransform, "RewardModelTransform", globs={})
    result = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE).run(test)
    assert result.attempted > 0 and result.failed == 0
