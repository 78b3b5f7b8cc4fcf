"""The recipe's device and batched envs: ``device``, ``env.num_envs``, and a loop that reads the device only when it must."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from recipes.checkpoint import load_replay_buffer
from recipes.config_schema import ConfigError, resolve_device, validate_config
from recipes.envs import env_dims, make_env, torchrl_device
from recipes.reward_learning import make_reward_learning
from recipes.sac_annopref import EpisodeEnds, EpisodeReturns, run
from test_recipe import tiny_cfg
from torchrl_annopref import PreferenceBuffer

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_auto_is_cuda_where_there_is_one_else_the_cpu():
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    if torch.cuda.is_available():
        assert resolve_device("cuda") == torch.device("cuda", 0)  # with its index, as modules report theirs


def test_a_cpu_env_is_made_without_a_device_and_a_gpu_one_keeps_its_own(tmp_path):
    """A device-less TorchRL env skips the per-step cast to its device; its tensors are on the CPU all the same."""
    assert (
        torchrl_device("cpu") is None and torchrl_device(torch.device("cpu")) is None and torchrl_device(None) is None
    )
    assert torchrl_device("cuda:1") == torch.device("cuda", 1)  # naming a GPU needs none here
    cfg = tiny_cfg(tmp_path)
    ensemble, _, _ = make_reward_learning(*env_dims(cfg.env), cfg, seed=0)
    env = make_env(cfg.env, 0, ensemble, device="cpu")
    try:
        assert env.device is None
        td = env.rollout(3)
        assert {t.device for t in td.values(True, True)} == {torch.device("cpu")}
    finally:
        env.close()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["device=gpu"], "device: String should match pattern"),
        (["device=cuda:x"], "device: String should match pattern"),
        (["env.num_envs=0"], "env.num_envs: Input should be greater than 0"),
        (["env.batched=threads"], "env.batched: Input should be 'parallel' or 'serial'"),
        (["env.num_envs=2"], "collector.frames_per_batch: 1 must be a multiple of env.num_envs (2)"),
        (["optim.compile_mode=reduce-overhead"], "optim.compile_mode: reduce-overhead needs optim.compile=true"),
        (
            ["env.num_envs=2", "collector.frames_per_batch=6"],
            "collector.frames_per_batch: 6 / env.num_envs 2 steps per env must divide the episode length (50 steps)",
        ),
    ],
)
def test_bad_device_and_batched_env_settings_are_refused_by_key(tmp_path, overrides, message):
    with pytest.raises(ConfigError) as error:
        validate_config(tiny_cfg(tmp_path / "run", *overrides))
    assert message in str(error.value)
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_is_refused_where_there_is_none(tmp_path):
    with pytest.raises(ConfigError, match=r"device: 'cuda:0' is not available here \(0 CUDA device\(s\)\)"):
        validate_config(tiny_cfg(tmp_path, "device=cuda:0"))


@pytest.mark.parametrize("batched, record_physics", [("serial", True), ("parallel", False)])
def test_a_batched_env_with_the_learned_reward_passes_check_env_specs(tmp_path, batched, record_physics):
    cfg = tiny_cfg(tmp_path, "env.num_envs=2", f"env.batched={batched}", "collector.frames_per_batch=2")
    ensemble, _, _ = make_reward_learning(*env_dims(cfg.env), cfg, seed=0)
    env = make_env(cfg.env, 0, ensemble, num_envs=2, record_physics=record_physics)
    try:
        assert env.batch_size == torch.Size([2])
        check_env_specs(env)
        td = env.rollout(3)
        assert td.batch_size == torch.Size([2, 3])
        if record_physics:  # the labelling app's clips: each copy's physics state at every step
            assert td["next", "physics"].shape == (2, 3, 18)
            assert not torch.equal(td["physics"][0], td["physics"][1])
        # The learned reward of each step is the ensemble's mean; the true one is kept beside it.
        with torch.no_grad():
            mean = ensemble.member_rewards(td["observation"], td["action"]).mean(0)
        torch.testing.assert_close(td["next", "reward"].squeeze(-1), mean)
        assert not torch.equal(td[0]["observation"], td[1]["observation"])  # each copy seeded apart
    finally:
        env.close()


def test_a_run_on_two_envs_collects_labels_and_trains_on_every_step(tmp_path):
    # compiled: the update's shapes are traced, so an action spec of the batched env ([2, act]) would not pass
    summary = run(
        tiny_cfg(tmp_path, "env.num_envs=2", "env.batched=serial", "collector.frames_per_batch=2", "optim.compile=true")
    )
    assert summary["step"] == 300
    buffer = PreferenceBuffer(12, path=tmp_path / "preferences")
    assert summary["labels"] == len(buffer) == 12 and buffer.num_annotated == 12
    cfg = tiny_cfg(tmp_path)
    replay_buffer = load_replay_buffer(cfg, tmp_path, torch.load(tmp_path / "checkpoint.pt", weights_only=False))
    assert len(replay_buffer) == 300  # both envs' steps, flat
    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    returns = [float(r["train/return"]) for r in rows if r["train/return"]]
    assert returns and all(0 <= r <= 1000 for r in returns)  # dm_control's returns: [0, 1] per physics step
    assert [r["eval/return"] for r in rows if r["eval/return"]]


def test_episode_returns_are_the_means_of_the_episodes_finished_since_the_last_read():
    torch.manual_seed(0)
    true, learned = torch.rand(2, 7, 1), torch.randn(2, 7, 1)
    done = torch.zeros(2, 7, 1, dtype=torch.bool)
    done[0, 2] = done[0, 6] = done[1, 4] = True  # env 0 ends two episodes, env 1 one; env 1 runs on
    batch = TensorDict({"next": {"env_reward": true, "reward": learned, "done": done}}, [2, 7])
    episodes = EpisodeReturns(("next", "env_reward"))
    episodes.add(batch[:, :4])  # episodes cut across batches
    episodes.add(batch[:, 4:])
    expected = [
        (true[0, :3].sum(), learned[0, :3].sum()),
        (true[0, 3:].sum(), learned[0, 3:].sum()),
        (true[1, :5].sum(), learned[1, :5].sum()),
    ]
    out = episodes.read()
    assert out["train/return"] == pytest.approx(float(sum(t for t, _ in expected)) / 3, rel=1e-6)
    assert out["train/learned_return"] == pytest.approx(float(sum(r for _, r in expected)) / 3, rel=1e-6)
    assert episodes.read() == {}  # nothing finished since
    one_env = TensorDict(
        {"next": {"env_reward": true[1, 5:], "reward": learned[1, 5:], "done": torch.ones(2, 1, dtype=torch.bool)}}, [2]
    )
    episodes = EpisodeReturns(("next", "env_reward"))
    episodes.add(one_env)
    assert episodes.read()["train/return"] == pytest.approx(float(true[1, 5:].sum()) / 2, rel=1e-6)


def test_dm_control_episode_ends_come_from_the_step_count_and_are_checked(tmp_path):
    cfg = tiny_cfg(tmp_path, "env.num_envs=2", "collector.frames_per_batch=2")
    ends = EpisodeEnds(cfg.env, episode_steps=50)
    batch = TensorDict({"next": {"done": torch.zeros(2, 1, 1, dtype=torch.bool)}}, [2, 1])
    assert not ends(batch, 98)
    with pytest.raises(RuntimeError, match="an episode did not end at step 100"):
        ends(batch, 100)
    batch["next", "done"][:] = True
    assert ends(batch, 100)
    gym = EpisodeEnds(tiny_cfg(tmp_path, "env.backend=gym", "env.name=HalfCheetah-v5").env, episode_steps=1000)
    assert not gym(batch.apply(lambda x: x & False), 7)
    batch["next", "done"][0] = False
    assert gym(batch, 7)  # one env ending an episode is an episode end


@cuda
def test_a_cuda_run_finishes_and_resumes_on_the_cpu_and_on_the_gpu(tmp_path):
    summary = run(tiny_cfg(tmp_path, "device=cuda", "env.num_envs=2", "collector.frames_per_batch=2"))
    assert summary["step"] == 300 and summary["labels"] == 12
    resumed = tiny_cfg(
        tmp_path,
        "device=cpu",
        "resume=true",
        "collector.total_frames=400",
        "env.num_envs=2",
        "collector.frames_per_batch=2",
    )
    assert run(resumed)["step"] == 400  # a GPU run resumes on the CPU
    again = tiny_cfg(
        tmp_path,
        "device=cuda",
        "resume=true",
        "collector.total_frames=500",
        "env.num_envs=2",
        "collector.frames_per_batch=2",
    )
    assert run(again)["step"] == 500  # and a CPU checkpoint on the GPU: the pool, the reward model, the agent
