"""Devices (docs/device.md): CPU stores with a model elsewhere, ``device=`` arguments, no extra host reads.

On a CPU-only machine "another device" is the meta device where a move is all that is checked;
the tests marked ``cuda`` run a GPU model against CPU data and skip without CUDA.
"""

from __future__ import annotations

import copy
import functools
import math
from collections import Counter

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from conftest import make_queries
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    RewardModelTransform,
    ScriptedTeacher,
    StateEntropyReward,
    TrajectoryBuffer,
    train_reward_model,
)
from torchrl_annopref.device import checked_device, module_device, to_device
from torchrl_annopref.queries import disagreement_scores, member_preference_logits, select_indices, select_queries
from torchrl_annopref.saliency import integrated_gradients_saliency, segment_saliency, smoothgrad_saliency

CPU = torch.device("cpu")
META = torch.device("meta")
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of a device this machine lacks")


def _ensemble(seed=0):
    return RewardModelEnsemble(4, 2, num_cells=8, depth=1, seed=seed)


def _buffer(n=40, device=None, **kwargs):
    buffer = PreferenceBuffer(64, device=device)
    buffer.extend(make_queries(n, **kwargs))
    return buffer


def _transitions(steps=60, obs_dim=4, act_dim=2, episode=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    done = (torch.arange(steps) % episode == episode - 1).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.randn(steps, obs_dim, generator=g),
            "action": torch.rand(steps, act_dim, generator=g),
            "next": {"reward": torch.randn(steps, 1, generator=g), "done": done},
        },
        [steps],
    )


def _leaf_devices(td):
    return {value.device for value in td.values(True, True)}


# -- the helpers ------------------------------------------------------------------------------
def test_checked_device_normalises_and_names_the_argument():
    assert checked_device("cpu") == CPU
    assert checked_device(torch.device("cpu")) == CPU
    assert checked_device(None) is None
    with pytest.raises(
        TypeError, match=r"^storage_device must be a torch.device, a str or an int \(or None\), got 1.5.$"
    ):
        checked_device(1.5, "storage_device")
    with pytest.raises(TypeError, match="device must be .* got True"):
        checked_device(True)
    with pytest.raises(ValueError, match=r"^device='no-such-device' is not a device this machine can use: "):
        checked_device("no-such-device")


@no_cuda
def test_checked_device_refuses_cuda_on_a_cpu_only_machine():
    with pytest.raises(ValueError, match=r"^device='cuda' is not a device this machine can use: "):
        checked_device("cuda")
    with pytest.raises(ValueError, match=r"^device='cuda:0' is not a device"):
        PreferenceBuffer(8, device="cuda:0")
    with pytest.raises(ValueError, match=r"^device='cuda' is not a device"):
        TrajectoryBuffer(device="cuda")


def test_module_device_and_to_device():
    ensemble = _ensemble()
    assert module_device(ensemble) == CPU
    assert module_device(StateEntropyReward(lambda: torch.zeros(10, 2))) == CPU  # buffers only
    assert module_device(torch.nn.ReLU()) == CPU  # neither
    x = torch.randn(3)
    assert to_device(x, CPU) is x
    td = TensorDict({"a": x}, [3], device="cpu")
    assert to_device(td, CPU) is td
    moved = to_device(td, META)
    assert moved.device == META and moved["a"].device == META and td["a"].device == CPU


# -- PreferenceBuffer ---------------------------------------------------------------------------
def test_preference_buffer_device_is_validated_by_name():
    with pytest.raises(TypeError, match=r"^device must be a torch.device, a str or an int \(or None\), got 2.0.$"):
        PreferenceBuffer(8, device=2.0)
    with pytest.raises(TypeError, match="^device must be"):
        PreferenceBuffer.load("anywhere", device=[0])
    assert PreferenceBuffer(8).device is None
    assert PreferenceBuffer(8, device="cpu").device == CPU


def test_preference_buffer_cpu_device_gives_the_same_batches():
    plain, on_cpu = _buffer(), _buffer(device="cpu")
    a = plain.sample(16, generator=torch.Generator().manual_seed(3))
    b = on_cpu.sample(16, generator=torch.Generator().manual_seed(3))
    assert b.device == CPU
    assert (a == b).all()
    for x, y in zip(
        plain.iterate(12, generator=torch.Generator().manual_seed(1)),
        on_cpu.iterate(12, generator=torch.Generator().manual_seed(1)),
    ):
        assert y.device == CPU and (x == y).all()


def test_preference_buffer_batches_on_another_device_labels_stay_on_cpu(tmp_path):
    buffer = _buffer(device="meta")
    batch = buffer.sample(5, generator=torch.Generator().manual_seed(0))
    assert batch.device == META and _leaf_devices(batch) == {META}
    assert batch["segment_0", "observation"].shape == (5, 6, 4)
    minibatches = list(buffer.iterate(16, shuffle=False))
    assert [len(m) for m in minibatches] == [16, 16, 8]
    assert all(_leaf_devices(m) == {META} for m in minibatches)
    # the stored rows, indexing and the files are the CPU ones
    assert _leaf_devices(buffer[:]) == {CPU}
    assert (buffer[:] == _buffer()[:]).all()
    buffer.save(tmp_path / "meta")
    _buffer().save(tmp_path / "plain")
    assert (tmp_path / "meta" / "labels-00000001.pt").read_bytes() == (
        tmp_path / "plain" / "labels-00000001.pt"
    ).read_bytes()
    loaded = PreferenceBuffer.load(tmp_path / "plain", device="meta")
    assert loaded.device == META and _leaf_devices(loaded.sample(2)) == {META}
    assert PreferenceBuffer.load(tmp_path / "plain").device is None
    durable = PreferenceBuffer(64, path=tmp_path / "durable", device="meta")
    durable.extend(make_queries(3))
    assert _leaf_devices(PreferenceBuffer(64, path=tmp_path / "durable")[:]) == {CPU}


# -- train_reward_model -------------------------------------------------------------------------
def _train(buffer, seed=0, model=None, **kwargs):
    model = _ensemble() if model is None else model
    loss = AnnotatedPreferenceLoss(model, generator=torch.Generator().manual_seed(seed))
    options = dict(batch_size=8, max_epochs=3, target_accuracy=None, generator=torch.Generator().manual_seed(seed))
    history = train_reward_model(loss, buffer, **{**options, **kwargs})
    return history, [p.detach().clone() for p in model.parameters()]


def _ties_first():
    """Queries whose first minibatch (unshuffled, 8) is all ties: its accuracy is NaN."""
    queries = make_queries(30, seed=5)
    queries["preference"][:8] = 0.5
    queries["preference"][8:] = (torch.arange(22) % 2).float()
    buffer = PreferenceBuffer(64)
    buffer.extend(queries)
    return buffer


def test_training_metrics_are_the_per_minibatch_weighted_means():
    """An independent replay of the same minibatches, averaged with Python floats; one minibatch has no
    decisive label (NaN accuracy, left out of the accuracy's mean)."""
    buffer = _ties_first()
    assert (buffer[:8]["preference"] == 0.5).all()
    model = _ensemble()
    reference_model = copy.deepcopy(model)
    reference_loss = AnnotatedPreferenceLoss(reference_model, generator=torch.Generator().manual_seed(1))
    optimizer = torch.optim.AdamW(reference_loss.parameters(), lr=5e-4, betas=(0.9, 0.9), weight_decay=0.05)
    expected = []
    for epoch in range(2):
        sums, weights = {}, {}
        for batch in buffer.iterate(8, shuffle=False):
            out = reference_loss(batch)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            values = {k: float(v.detach()) for k, v in out.items()} | {"loss": float(total.detach())}
            for key, value in values.items():
                weight = float((batch["preference"] != 0.5).sum()) if key == "preference_accuracy" else len(batch)
                if not math.isnan(value) and weight:
                    sums[key] = sums.get(key, 0.0) + value * weight
                    weights[key] = weights.get(key, 0.0) + weight
        expected.append({k: sums[k] / weights[k] for k in sums} | {"epoch": epoch, "updates": 4 * (epoch + 1)})

    class InOrder:  # the buffer, iterated without shuffling as the reference is
        def iterate(self, batch_size, generator=None):
            return buffer.iterate(batch_size, shuffle=False)

        def __len__(self):
            return len(buffer)

    loss = AnnotatedPreferenceLoss(model, generator=torch.Generator().manual_seed(1))
    history = train_reward_model(loss, InOrder(), batch_size=8, max_epochs=2, target_accuracy=None)
    assert history == expected
    assert set(history[0]) >= {"preference_accuracy", "saliency_mean", "loss"}
    for p, q in zip(model.parameters(), reference_model.parameters()):
        assert torch.equal(p, q)


def test_training_with_a_cpu_device_buffer_is_the_cpu_path():
    (h1, p1), (h2, p2) = _train(_buffer(device="cpu")), _train(_buffer())
    assert h1 == h2
    assert all(torch.equal(a, b) for a, b in zip(p1, p2))


def test_training_hands_the_loss_the_buffers_batches_when_on_the_models_device():
    buffer = _buffer(device="cpu")
    yielded, seen = [], []
    iterate = buffer.iterate

    def recording_iterate(*args, **kwargs):
        for batch in iterate(*args, **kwargs):
            yielded.append(batch)
            yield batch

    buffer.iterate = recording_iterate
    loss = AnnotatedPreferenceLoss(_ensemble())
    forward = loss.forward
    loss.forward = lambda td: (seen.append(td), forward(td))[1]
    train_reward_model(loss, buffer, batch_size=16, max_epochs=2, target_accuracy=None)
    assert len(seen) == 6 and all(a is b for a, b in zip(seen, yielded))


def test_training_reads_the_device_once_an_epoch():
    """No host read per minibatch: outside the loss and the optimiser, one ``tolist`` an epoch."""
    buffer = _buffer()
    loss = AnnotatedPreferenceLoss(_ensemble())
    optimizer = torch.optim.AdamW(loss.parameters())
    inside = []

    def outside_only(fn):
        @functools.wraps(fn)
        def wrapped(*args, **kwargs):
            inside.append(True)
            try:
                return fn(*args, **kwargs)
            finally:
                inside.pop()

        return wrapped

    loss.forward = outside_only(loss.forward)
    optimizer.step = outside_only(optimizer.step)
    reads = Counter()
    originals = {name: getattr(torch.Tensor, name) for name in ("item", "tolist", "__float__", "__bool__", "__int__")}

    def counting(name):
        def read(self, *args, **kwargs):
            if not inside:
                reads[name] += 1
            return originals[name](self, *args, **kwargs)

        return read

    try:
        for name in originals:
            setattr(torch.Tensor, name, counting(name))
        history = train_reward_model(loss, buffer, optimizer, batch_size=8, max_epochs=3, target_accuracy=None)
    finally:
        for name, fn in originals.items():
            setattr(torch.Tensor, name, fn)
    assert len(history) == 3 and history[-1]["updates"] == 15
    assert reads == Counter({"tolist": 3})


def test_compiled_training_step_equals_eager():
    """The paper's loss (SmoothGrad saliency, annotation and structural terms) compiled: same losses
    and parameters as eager to float rounding, the same noise drawn from the loss's generator."""
    from torch._dynamo.utils import counters

    buffer = _buffer(24)
    eager_history, eager_params = _train(buffer, batch_size=8, max_epochs=2)
    counters.clear()
    compiled_history, compiled_params = _train(buffer, batch_size=8, max_epochs=2, compile=True)
    assert counters["stats"]["unique_graphs"] > 0  # Dynamo did capture graphs
    assert len(compiled_history) == 2 and compiled_history[-1]["updates"] == 6
    for eager, compiled in zip(eager_history, compiled_history):
        assert compiled.keys() == eager.keys()
        assert compiled == pytest.approx(eager, rel=1e-5, abs=1e-6)
    for a, b in zip(eager_params, compiled_params):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    with pytest.raises(TypeError, match=r"^compile must be a bool, got 'yes'.$"):
        train_reward_model(AnnotatedPreferenceLoss(_ensemble()), buffer, compile="yes")


@cuda
def test_training_a_cuda_model_on_a_cpu_buffer():
    model = _ensemble().cuda()
    h_gpu, p_gpu = _train(_buffer(), model=model)
    assert all(p.device.type == "cuda" for p in model.parameters())
    h_on_device, p_on_device = _train(_buffer(device="cuda"), model=_ensemble().cuda())
    for moved, there in zip(h_gpu, h_on_device):  # the same arithmetic on the same device
        assert moved == pytest.approx(there, rel=1e-6, abs=1e-7)
    for a, b in zip(p_gpu, p_on_device):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    h_cpu, p_cpu = _train(_buffer())
    assert h_gpu[-1].keys() == h_cpu[-1].keys()
    for key, value in h_cpu[-1].items():
        assert h_gpu[-1][key] == pytest.approx(value, rel=1e-3, abs=1e-4), key
    for a, b in zip(p_gpu, p_cpu):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-3, atol=1e-4)


@cuda
def test_preference_buffer_stores_cuda_queries_on_cpu():
    queries = make_queries(6)
    buffer = PreferenceBuffer(8)
    buffer.extend(queries.to("cuda"))
    assert _leaf_devices(buffer[:]) == {CPU}
    assert (buffer[:] == _buffer(6)[:]).all()
    assert _leaf_devices(buffer.sample(2)) == {CPU}
    on_gpu = PreferenceBuffer(8, device="cuda")
    assert on_gpu.device == torch.device("cuda", torch.cuda.current_device())
    on_gpu.extend(queries)
    assert _leaf_devices(on_gpu.sample(2)) == {on_gpu.device} and _leaf_devices(on_gpu[:]) == {CPU}


# -- the ensemble, its saliency and query scores --------------------------------------------------
@pytest.mark.parametrize("method", ["smoothgrad", "gradient", "integrated_gradients"])
def test_an_ensemble_elsewhere_computes_on_its_device(method):
    """CPU segments, generator and baseline with an ensemble on another device: results on the ensemble's."""
    model = _ensemble().to("meta")
    assert model.device == META
    obs, act = torch.randn(3, 7, 4), torch.randn(3, 7, 2)
    assert model.concat_inputs(obs, act).device == META
    assert model.member_rewards(obs, act).device == META
    options = {
        "smoothgrad": {"generator": torch.Generator().manual_seed(0)},
        "gradient": {},
        "integrated_gradients": {"baseline": torch.randn(6), "steps": 3},
    }[method]
    xi = segment_saliency(model, obs, act, method, **options)
    assert xi.device == META and xi.shape == (3, 3, 7)
    logits = member_preference_logits(make_queries(5), model)
    assert logits.device == META and logits.shape == (3, 5)


def test_smoothgrad_noise_is_drawn_from_the_generator_as_documented():
    model = _ensemble()
    obs, act = torch.randn(3, 7, 4), torch.randn(3, 7, 2)
    xi = smoothgrad_saliency(model, obs, act, samples=5, noise=0.1, generator=torch.Generator().manual_seed(4))
    x = torch.cat([obs, act], -1)
    eps = torch.randn((5, *x.shape), generator=torch.Generator().manual_seed(4))
    scale = 0.1 * x.std(-2, keepdim=True, correction=0)
    _, grad = model.reward_and_input_gradient(x + eps * scale)
    torch.testing.assert_close(xi, grad.mean(1).abs().sum(-1), rtol=0, atol=0)


@cuda
def test_smoothgrad_cpu_generator_same_noise_on_cuda():
    model = _ensemble()
    obs, act = torch.randn(3, 7, 4), torch.randn(3, 7, 2)
    on_cpu = smoothgrad_saliency(model, obs, act, generator=torch.Generator().manual_seed(2))
    on_gpu = smoothgrad_saliency(model.cuda(), obs, act, generator=torch.Generator().manual_seed(2))
    assert on_gpu.device.type == "cuda"
    torch.testing.assert_close(on_gpu.cpu(), on_cpu, rtol=1e-4, atol=1e-6)
    # a CUDA generator with a CPU model: drawn on the GPU, moved to the CPU
    cpu_model = _ensemble()
    xi = smoothgrad_saliency(cpu_model, obs, act, samples=4, generator=torch.Generator(device="cuda").manual_seed(3))
    eps = torch.randn((4, 3, 7, 6), generator=torch.Generator(device="cuda").manual_seed(3), device="cuda").cpu()
    x = torch.cat([obs, act], -1)
    scale = 0.01 * x.std(-2, keepdim=True, correction=0)
    _, grad = cpu_model.reward_and_input_gradient(x + eps * scale)
    assert xi.device == CPU
    torch.testing.assert_close(xi, grad.mean(1).abs().sum(-1))


@cuda
def test_integrated_gradients_with_a_cpu_baseline_and_a_cuda_model():
    model = _ensemble()
    obs, act, baseline = torch.randn(2, 5, 4), torch.randn(2, 5, 2), torch.randn(6)
    expected = integrated_gradients_saliency(model, obs, act, steps=8, baseline=baseline)
    got = integrated_gradients_saliency(model.cuda(), obs, act, steps=8, baseline=baseline)
    assert got.device.type == "cuda"
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-4, atol=1e-6)


# -- RewardModelTransform -----------------------------------------------------------------------
def _steps(n=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g),
            "action": torch.randn(n, 2, generator=g),
            "next": {"reward": torch.randn(n, 1, generator=g)},
        },
        [n],
    )


@cuda
def test_transform_cuda_ensemble_on_a_cpu_env():
    pytest.importorskip("gymnasium")
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    ensemble = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0)
    env = TransformedEnv(GymEnv("Pendulum-v1", device="cpu"), DoubleToFloat())
    env = env.append_transform(RewardModelTransform(ensemble, standardize=True))
    ensemble.cuda()  # moved on its own, after appending (appending moves a transform to the env's device)
    rollout = env.rollout(5)
    assert rollout["next", "reward"].device == CPU and rollout["next", "reward_std"].device == CPU
    expected = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0).member_rewards(
        rollout["observation"], rollout["action"]
    )
    torch.testing.assert_close(rollout["next", "reward"], expected.mean(0).unsqueeze(-1), rtol=1e-4, atol=1e-6)


@cuda
def test_transform_on_a_cuda_env():
    pytest.importorskip("gymnasium")
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    env = TransformedEnv(GymEnv("Pendulum-v1", device="cuda"), DoubleToFloat())
    ensemble = RewardModelEnsemble(3, 1, num_cells=8, depth=1, seed=0)
    env = env.append_transform(RewardModelTransform(ensemble))
    assert ensemble.device.type == "cuda"  # TorchRL moved the transform, and the ensemble, to the env
    assert env.full_observation_spec["reward_std"].device.type == "cuda"
    rollout = env.rollout(4)
    assert rollout["next", "reward"].device.type == "cuda"


@cuda
@pytest.mark.parametrize("standardize", [False, True])
def test_relabel_cpu_storage_with_a_cuda_ensemble(standardize):
    def relabelled(device):
        replay = ReplayBuffer(storage=LazyTensorStorage(100))
        replay.extend(_steps(30))
        transform = RewardModelTransform(_ensemble().to(device), standardize=standardize)
        assert transform.relabel_replay_buffer(replay, batch_size=7) == 30
        return replay, transform

    on_cpu, cpu_transform = relabelled("cpu")
    on_gpu, gpu_transform = relabelled("cuda")
    stored = on_gpu[:]
    assert on_gpu.storage.device == CPU and _leaf_devices(stored) == {CPU}
    torch.testing.assert_close(stored["next", "reward"], on_cpu[:]["next", "reward"], rtol=1e-4, atol=1e-6)
    assert torch.equal(stored["next", "env_reward"], _steps(30)["next", "reward"])
    assert gpu_transform.reward_loc.device == CPU  # the buffers stay with the transform
    torch.testing.assert_close(gpu_transform.reward_scale, cpu_transform.reward_scale, rtol=1e-4, atol=1e-6)


# -- StateEntropyReward ---------------------------------------------------------------------------
@cuda
@pytest.mark.parametrize("stats_device", ["cpu", "cuda"])
def test_state_entropy_cuda_states_cpu_replay_buffer(stats_device):
    replay = ReplayBuffer(storage=LazyTensorStorage(200))
    replay.extend(TensorDict({"observation": torch.randn(150, 3)}, [150]))
    batch = TensorDict({"observation": torch.randn(16, 3)}, [16])
    expected = StateEntropyReward(replay, chunk=40)(batch.clone())["next", "reward"]
    module = StateEntropyReward(replay, chunk=40).to(stats_device)
    got = module(batch.to("cuda"))["next", "reward"]
    assert got.device.type == "cuda" and module.count.device.type == stats_device
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-4, atol=1e-5)
    cpu_batch = module(batch.clone())["next", "reward"]  # and CPU states with that module
    assert cpu_batch.device == CPU


# -- TrajectoryBuffer, query selection ------------------------------------------------------------
def test_trajectory_buffer_device():
    with pytest.raises(TypeError, match=r"^device must be a torch.device"):
        TrajectoryBuffer(device=object())
    plain, on_cpu = TrajectoryBuffer(5, 4, seed=0), TrajectoryBuffer(5, 4, seed=0, device="cpu")
    transitions = _transitions()
    plain.extend(transitions)
    on_cpu.extend(transitions)
    transitions["observation"].zero_()  # stored as copies
    a, b = plain.sample(6), on_cpu.sample(6)
    assert on_cpu.device == CPU and _leaf_devices(b) == {CPU}
    assert (a == b).all() and b["segment_0", "observation"].abs().sum() > 0
    on_meta = TrajectoryBuffer(5, 4, seed=0, device="meta")
    on_meta.extend(_transitions())
    queries = on_meta.sample(3)
    assert _leaf_devices(queries) == {META} and queries["segment_1", "action"].shape == (3, 4, 2)
    restored = TrajectoryBuffer(5, 4, seed=0, device="meta")
    restored.load_state_dict(plain.state_dict())
    assert all(_leaf_devices(ep) == {META} for ep in restored.episodes())


@cuda
def test_selection_scores_cpu_candidates_with_a_cuda_ensemble():
    candidates = make_queries(30, seed=2)
    expected = disagreement_scores(candidates, _ensemble())
    scores = disagreement_scores(candidates, _ensemble().cuda())
    assert scores.device.type == "cuda"
    torch.testing.assert_close(scores.cpu(), expected, rtol=1e-4, atol=1e-6)
    chosen = select_queries(candidates, _ensemble().cuda(), 5)
    assert _leaf_devices(chosen) == {CPU}
    index = select_indices(candidates, _ensemble().cuda(), 5)
    assert index.device == CPU and (chosen == candidates[index]).all()


# -- PreferenceFeedback ---------------------------------------------------------------------------
@cuda
def test_feedback_rounds_with_a_cuda_ensemble_and_cpu_stores():
    ensemble = RewardModelEnsemble(3, 1, num_cells=16, depth=1, seed=0).cuda()
    replay = ReplayBuffer(storage=LazyTensorStorage(1000))
    replay.extend(_transitions(100, obs_dim=3, act_dim=1, seed=99))  # a CPU storage
    feedback = PreferenceFeedback(
        TrajectoryBuffer(20, segment_length=10, seed=0, device="cpu"),
        AnnotatedPreferenceLoss(ensemble, explanation="contribution"),
        PreferenceBuffer(40, device="cuda"),
        ScriptedTeacher.from_preset("oracle", seed=0),
        oracle=GroundTruthOracle(seed=0),
        replay_buffer=replay,
        every=100,
        max_queries=40,
        per_round=20,
        seed=0,
    )
    metrics = []
    for t in range(0, 300, 50):
        metrics.append(feedback(_transitions(50, obs_dim=3, act_dim=1, episode=25, seed=t).to("cuda")))
    assert [m["feedback/labels"] for m in metrics if m is not None] == [20, 40]
    assert ensemble.device.type == "cuda" and _leaf_devices(feedback.query_pool.sample(2)) == {CPU}
    assert _leaf_devices(feedback.preference_buffer[:]) == {CPU}
    relabelled = replay[:]
    assert _leaf_devices(relabelled) == {CPU} and "env_reward" in relabelled["next"].keys()
    expected = RewardModelTransform(ensemble).learned_reward(relabelled["observation"], relabelled["action"])[0]
    torch.testing.assert_close(relabelled["next", "reward"], expected)


@cuda
def test_the_ig_oracle_runs_its_expert_where_it_is_and_marks_queries_on_theirs():
    from torchrl_annopref import IntegratedGradientsOracle, MarkRestrictions

    torch.manual_seed(0)
    critic = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))  # obs 3 + act 2
    queries = make_queries(6, 4, 3, 2)
    marks = {}
    for where in ("cpu", "cuda"):
        oracle = IntegratedGradientsOracle(critic, MarkRestrictions(fraction=0.25), seed=0)
        out = oracle(queries.clone().to(where))
        assert out["segment_0", "explanation"].device.type == where
        marks[where] = out["segment_0", "explanation"].cpu()
    assert torch.equal(marks["cpu"], marks["cuda"])
