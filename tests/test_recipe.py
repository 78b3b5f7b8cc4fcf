"""The recipe end to end: tiny runs of every method, resume after a crash, the printed config."""

from __future__ import annotations

import copy
import csv
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from recipes.checkpoint import StopRun, load_replay_buffer, make_replay_buffer
from recipes.envs import env_dims, make_env, max_episode_steps, random_policy_return
from recipes.reward_learning import make_reward_learning
from recipes.runs import method_label, read_config
from recipes.sac_agent import SACAgent
from recipes.sac_annopref import run
from torchrl_annopref import PreferenceBuffer, ResetCritic, RewardModelTransform
from torchrl_annopref.seeding import spawn_seeds

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def checkout_env() -> dict[str, str]:
    """The environment of a recipe's subprocess: this checkout's root first on ``PYTHONPATH``, so that its
    ``recipes`` and ``torchrl_annopref`` are imported, not those of another checkout's editable install."""
    path = os.pathsep.join(filter(None, [str(RECIPES.parent), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path}


# walker-walk with an action repeat of 20: episodes of 50 steps, so a few hundred steps hold several.
TINY = [
    "threads=1",  # one torch thread: a second one on a shared 2-core machine slows these tiny nets several times
    "env.frame_skip=20",
    "collector.total_frames=300",
    "collector.init_random_frames=50",
    "collector.unsup_frames=50",
    "network.num_cells=[32,32]",
    "optim.batch_size=32",
    "replay_buffer.size=1000",
    "reward.num_cells=16",
    "reward.depth=1",
    "reward.smoothgrad_samples=2",
    "reward.max_epochs=2",
    "feedback.every=100",
    "feedback.per_round=4",
    "feedback.max=12",
    "feedback.segment_length=10",
    "feedback.large_batch=2",
    "eval.every=150",
    "eval.episodes=1",
    "checkpoint.every=100",
    "logger.backend=csv",
    "logger.progress_bar=false",
    "logger.log_every=50",
]


def tiny_cfg(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose("config", overrides=[*TINY, f"run_dir={run_dir}", *overrides])


def pair_keys(buffer: PreferenceBuffer) -> list[bytes]:
    """One fingerprint per stored query (both segments' observations)."""
    data = buffer[:]
    obs = torch.cat([data["segment_0", "observation"], data["segment_1", "observation"]], 1)
    return [row.numpy().tobytes() for row in obs]


def test_envs_pass_check_env_specs(tmp_path):
    cfg = tiny_cfg(tmp_path)
    obs_dim, act_dim = env_dims(cfg.env)
    ensemble, _, _ = make_reward_learning(obs_dim, act_dim, cfg, seed=0)
    for env in (make_env(cfg.env, 0, ensemble), make_env(cfg.env, 1)):
        check_env_specs(env)
        env.close()
    gym_cfg = tiny_cfg(tmp_path, "env.backend=gym", "env.name=HalfCheetah-v5", "env.frame_skip=1")
    obs_dim, act_dim = env_dims(gym_cfg.env)
    ensemble, _, _ = make_reward_learning(obs_dim, act_dim, gym_cfg, seed=0)
    env = make_env(gym_cfg.env, 0, ensemble)
    check_env_specs(env)
    env.close()


def test_random_policy_return(tmp_path):
    """The run's random-policy reference: uniform actions from its own generator on an eval-seeded env."""
    cfg = tiny_cfg(tmp_path)
    torch.manual_seed(3)
    rng_before = torch.get_rng_state()
    measured = random_policy_return(cfg.env, num_episodes=2, max_steps=50, seed=0)
    assert torch.equal(torch.get_rng_state(), rng_before)  # the run's own random stream is untouched
    # Independently: step the env by hand with the same uniform draws.
    env = make_env(cfg.env, cfg.env.eval_seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    generator = torch.Generator().manual_seed(0)
    total = 0.0
    for _ in range(2):
        td = env.reset()
        for _ in range(50):
            td["action"] = low + (high - low) * torch.rand(low.shape, generator=generator, dtype=low.dtype)
            td = env.step(td)
            total += td["next", "reward"].item()
            if td["next", "done"].item():
                break
            td = td["next"]
    env.close()
    assert measured == pytest.approx(total / 2, rel=1e-6)
    assert measured != random_policy_return(cfg.env, num_episodes=2, max_steps=50, seed=1)


@pytest.mark.parametrize("method", ["annopref", "pebble", "sac"])
def test_tiny_run(tmp_path, method):
    summary = run(tiny_cfg(tmp_path, f"method={method}"))
    assert summary["step"] == 300
    assert torch.isfinite(torch.tensor(summary["eval/return"]))
    cfg = tiny_cfg(tmp_path)
    assert summary["random/return"] == random_policy_return(
        cfg.env,
        cfg.eval.episodes,
        max_episode_steps(cfg.env),
        seed=spawn_seeds(cfg.seed, "random_policy")["random_policy"],
    )
    header, *rows = (tmp_path / "metrics.csv").read_text().splitlines()
    assert "eval/return" in header and len(rows) >= 3
    # The stored config is what ran: method=pebble's group zeroed the coefficients and the oracle.
    stored = read_config(tmp_path / "config.yaml")
    ran = (
        stored["method"],
        stored["reward.annotation_coef"],
        stored["reward.structural_coef"],
        stored["feedback.oracle"],
    )
    assert ran == ((method, 0.25, 0.1, "auto") if method == "annopref" else (method, 0.0, 0.0, "none"))
    assert method_label(stored) == method
    if method == "sac":
        assert "labels" not in summary
        return
    buffer = PreferenceBuffer(12, path=tmp_path / "preferences")
    assert summary["labels"] == len(buffer) == 12
    assert buffer.num_annotated == (12 if method == "annopref" else 0)


def test_a_pool_whose_every_window_is_labelled_measures_the_correlations_alone_and_the_run_goes_on(tmp_path):
    # Segments as long as the episodes: each episode is one window, and every round's labels cover the pool.
    summary = run(tiny_cfg(tmp_path, "feedback.segment_length=50"))
    assert summary["step"] == 300 and summary["labels"] == 12
    rows = [r for r in csv.DictReader((tmp_path / "metrics.csv").open()) if r["reward_quality/pearson"]]
    assert len(rows) >= summary["rounds"]  # every round and evaluation measured the reward
    for row in rows:
        assert -1 <= float(row["reward_quality/pearson"]) <= 1 and -1 <= float(row["reward_quality/spearman"]) <= 1
        assert math.isnan(float(row["reward_quality/accuracy"])) and float(row["reward_quality/pairs"]) == 0


def test_with_reward_standardize_sac_sees_the_final_reward_standardised_by_the_buffers_statistics(tmp_path):
    run(tiny_cfg(tmp_path, "reward.standardize=true"))
    cfg = tiny_cfg(tmp_path)
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    stats = checkpoint["feedback"]["relabelling"]["standardization"]
    ensemble, _, _ = make_reward_learning(*env_dims(cfg.env), cfg, cfg.seed)
    ensemble.load_state_dict(checkpoint["feedback"]["trainer"]["reward_model"])
    stored = load_replay_buffer(cfg, tmp_path, checkpoint)[:]
    with torch.no_grad():
        raw = ensemble.member_rewards(stored["observation"], stored["action"]).mean(0).unsqueeze(-1)
    assert float(stats["reward_scale"]) != 1.0
    # Every transition, stored before the last reward update (relabelled) or after it (written by the env):
    torch.testing.assert_close(
        stored["next", "reward"], (raw - stats["reward_loc"]) / stats["reward_scale"], rtol=1e-4, atol=1e-5
    )


def test_the_reward_learning_parts_draw_from_independent_streams(tmp_path):
    from recipes.reward_learning import make_feedback

    cfg = tiny_cfg(tmp_path)
    ensemble, loss, optimizer = make_reward_learning(*env_dims(cfg.env), cfg, cfg.seed)
    feedback = make_feedback(
        cfg, tmp_path, loss, optimizer, None, RewardModelTransform(ensemble), 50, *env_dims(cfg.env)
    )
    generators = {
        "loss": loss.generator,
        "pool": feedback.query_pool.generator,
        "teacher": feedback.teacher.generator,
        "oracle": feedback.oracle.generator,
        "feedback": feedback.generator,
    }
    draws = {
        name: torch.rand(4, generator=torch.Generator().set_state(g.get_state())) for name, g in generators.items()
    }
    firsts = [tuple(d.tolist()) for d in draws.values()]
    assert len(set(firsts)) == len(firsts)  # no two parts draw the same numbers
    seeds = spawn_seeds(cfg.seed, "query_pool", "teacher", "explanations", "feedback")
    assert feedback.generator.initial_seed() == seeds["feedback"]
    # the same root seed gives the same streams
    again = make_feedback(
        tiny_cfg(tmp_path / "again"),
        tmp_path / "again",
        loss,
        optimizer,
        None,
        RewardModelTransform(ensemble),
        50,
        *env_dims(cfg.env),
    )
    assert torch.equal(again.teacher.generator.get_state(), feedback.teacher.generator.get_state())


def test_resume_after_crash_loses_and_repeats_no_label(tmp_path, monkeypatch):
    # Crash right after the second round's labels are written, before its reward update and checkpoint.
    from recipes import checkpoint as recipe_checkpoint

    with pytest.raises(StopRun):
        run(tiny_cfg(tmp_path, "stop_after.labels=8"))
    saved_state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["state"]
    saved_step = saved_state["step"]
    assert len(PreferenceBuffer(12, path=tmp_path / "preferences")) == 8
    save = recipe_checkpoint.save_replay_buffer
    saved_sizes = []
    monkeypatch.setattr(
        recipe_checkpoint, "save_replay_buffer", lambda rb, run_dir: saved_sizes.append(len(rb)) or save(rb, run_dir)
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = run(tiny_cfg(tmp_path, "resume=true"))
    # At the resumed step only the relabelled buffer is saved, not the just-loaded one again (an
    # uninterrupted run saves twice there), and TorchRL's warning about the loaded cursor stays hidden.
    assert saved_sizes.count(saved_step) == 1
    assert not [w for w in caught if "last_cursor" in str(w.message)]
    assert summary["start_step"] == saved_step > 0
    assert summary["random/return"] == saved_state["random_return"] is not None  # kept, not re-measured
    assert summary["step"] == 300
    buffer = PreferenceBuffer(12, path=tmp_path / "preferences")
    assert summary["labels"] == summary["queries"] == len(buffer) == 12  # as an uninterrupted run
    keys = pair_keys(buffer)
    assert len(set(keys)) == len(keys)  # no query asked twice
    # The saved replay buffer holds every step, labelled by the final reward model (relabelled, then saved).
    cfg = tiny_cfg(tmp_path)
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    replay_buffer = load_replay_buffer(cfg, tmp_path, checkpoint)
    assert len(replay_buffer) == 300
    assert [p.name for p in (tmp_path / "replay_buffer").iterdir()] == [checkpoint["replay_buffer"]]  # no stale saves
    ensemble, _, _ = make_reward_learning(*env_dims(cfg.env), cfg, seed=0)
    ensemble.load_state_dict(checkpoint["feedback"]["trainer"]["reward_model"])
    stored = replay_buffer.storage[:300].clone()
    relabelled = make_replay_buffer(cfg)
    relabelled.extend(stored)
    RewardModelTransform(ensemble).relabel_replay_buffer(relabelled)
    torch.testing.assert_close(relabelled.storage[:300]["next", "reward"], stored["next", "reward"])


def test_killed_while_saving_resumes_from_the_previous_checkpoint(tmp_path, monkeypatch):
    from recipes import checkpoint as recipe_checkpoint

    class Killed(Exception):
        pass

    save = recipe_checkpoint.save_replay_buffer
    saves = []

    def killed_at_the_second_save(replay_buffer, run_dir):
        saves.append(save(replay_buffer, run_dir))
        if len(saves) == 2:
            raise Killed  # the buffer is written, the checkpoint naming it is not
        return saves[-1]

    monkeypatch.setattr(recipe_checkpoint, "save_replay_buffer", killed_at_the_second_save)
    with pytest.raises(Killed):
        run(tiny_cfg(tmp_path))
    monkeypatch.undo()
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert checkpoint["replay_buffer"] == saves[0][0] and checkpoint["replay_digests"] == saves[0][1]
    summary = run(tiny_cfg(tmp_path, "resume=true"))
    assert summary["start_step"] == checkpoint["state"]["step"] > 0
    assert summary["step"] == 300
    final = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["replay_buffer"]
    assert [p.name for p in (tmp_path / "replay_buffer").iterdir()] == [final]  # the orphan save is gone


def test_a_sac_run_exports_its_trajectory_set(tmp_path):
    from recipes.reward_dataset import load_trajectories, save_trajectories

    run(tiny_cfg(tmp_path / "run", "method=sac"))
    transitions = save_trajectories(tmp_path / "run", tmp_path / "set.pt")
    assert len(transitions) == 300  # every step the run took, from the replay buffer its checkpoint names
    loaded, env = load_trajectories(tmp_path / "set.pt")
    assert env["name"] == tiny_cfg(tmp_path).env.name
    assert (loaded == transitions).all()
    assert transitions["next", "done"].sum() == 300 // max_episode_steps(tiny_cfg(tmp_path).env)


def test_cfg_job_prints_the_paper_config():
    from omegaconf import OmegaConf

    out = subprocess.run(
        [sys.executable, str(RECIPES / "sac_annopref.py"), "--cfg", "job"],
        env=checkout_env(),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    cfg = OmegaConf.create(out)  # compared by key: "lr: 0.0003" must not be satisfied by alpha_lr
    expected = {
        "optim.lr": 3e-4,
        "optim.batch_size": 512,
        "optim.tau": 0.005,
        "optim.gamma": 0.99,
        "replay_buffer.size": 1_000_000,
        "reward.num_members": 3,
        "reward.num_cells": 300,
        "reward.depth": 3,
        "reward.lr": 5e-4,
        "reward.batch_size": 32,
        "reward.betas": [0.9, 0.9],
        "reward.weight_decay": 0.05,
        "reward.annotation_coef": 0.25,
        "reward.structural_coef": 0.1,
        "reward.smoothgrad_samples": 16,
        "reward.smoothgrad_noise": 0.01,
        "feedback.every": 20000,
        "feedback.per_round": 70,
        "feedback.max": 700,
        "feedback.segment_length": 50,
        "feedback.selection": "disagreement",
        "collector.total_frames": 2_000_000,
        "eval.every": 10000,
        "eval.episodes": 5,
    }
    for key, value in expected.items():
        assert OmegaConf.select(cfg, key) == value, key


@pytest.mark.slow
@pytest.mark.parametrize("teacher", ["oracle", "noisy", "mistake", "skip", "equal", "myopic"])
def test_every_teacher_preset(tmp_path, teacher):
    summary = run(tiny_cfg(tmp_path, f"feedback.teacher={teacher}"))
    assert summary["queries"] == 12
    assert summary["labels"] <= 12  # skip drops pairs


@pytest.mark.slow
@pytest.mark.parametrize("oracle", ["random", "none"])
def test_explanation_controls(tmp_path, oracle):
    summary = run(tiny_cfg(tmp_path, f"feedback.oracle={oracle}"))
    buffer = PreferenceBuffer(12, path=tmp_path / "preferences")
    assert summary["labels"] == 12
    assert buffer.num_annotated == (12 if oracle == "random" else 0)


@pytest.mark.slow
def test_expert_then_ig_oracle(tmp_path):
    expert = tmp_path / "expert.pt"
    subprocess.run(
        [
            sys.executable,
            str(RECIPES / "train_expert.py"),
            *TINY,
            f"run_dir={tmp_path / 'expert'}",
            f"expert_out={expert}",
        ],
        env=checkout_env(),
        check=True,
        capture_output=True,
    )
    summary = run(tiny_cfg(tmp_path / "ig", f"feedback.expert_path={expert}"))
    assert summary["labels"] == 12
    assert PreferenceBuffer(12, path=tmp_path / "ig" / "preferences").num_annotated == 12


@pytest.mark.slow
def test_same_seeds_same_run(tmp_path):
    first = run(tiny_cfg(tmp_path / "a"))
    second = run(tiny_cfg(tmp_path / "b"))
    assert first["eval/return"] == second["eval/return"]
    assert pair_keys(PreferenceBuffer(12, path=tmp_path / "a" / "preferences")) == pair_keys(
        PreferenceBuffer(12, path=tmp_path / "b" / "preferences")
    )


@pytest.mark.parametrize("compile", [False, True, "reduce-overhead"])
def test_fast_update_is_the_sacloss_update(tmp_path, compile):
    """optim.fast_update (FusedSACLoss, fused Adam, lerp_ soft update) against SACLoss + SoftUpdate; compiled,
    and compiled with CUDA graphs (on a CPU: the compiled update without them)."""
    mode = ["optim.compile_mode=reduce-overhead"] if compile == "reduce-overhead" else []
    cfg = tiny_cfg(tmp_path, f"optim.compile={compile is not False}", *mode)
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_env(cfg.env, 0)
    data = env.rollout(120, break_when_any_done=False)
    agents = []
    for c in (cfg, tiny_cfg(tmp_path, "optim.fast_update=false")):
        torch.manual_seed(0)
        agents.append(SACAgent(obs_dim, act_dim, env.action_spec, c))
    fast, reference = agents
    # The same losses and gradients from the same random draws, on the first call (where a compiled
    # path compiles) and on a later one (its steady state).
    for batch in (data[:32], data[40:72]):
        grads = []
        for agent in agents:
            torch.manual_seed(1)
            out = agent.fused_loss(batch) if agent.fused_loss else agent.loss(batch)
            (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
            grads.append([p.grad.clone() for p in agent.loss.parameters()])
            agent.loss.zero_grad()
        for g, ref in zip(*grads):
            torch.testing.assert_close(g, ref, rtol=1e-4, atol=1e-6)
    # The same parameters after a few updates, seeded alike (a compiled backward redraws its noise, so
    # the compiled path is seeded at every update).
    for i in range(4):
        outs = []
        for agent in agents:
            torch.manual_seed(10 + i)
            outs.append(agent.update(data[i * 20 : i * 20 + 32]))
        for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
            torch.testing.assert_close(outs[0][key], outs[1][key], rtol=1e-4, atol=1e-5)
    for key, value in reference.loss.state_dict().items():
        torch.testing.assert_close(fast.loss.state_dict()[key], value, rtol=1e-4, atol=1e-5)
    # Acting: the ProbabilisticActor's own draw in RANDOM mode.
    td = data[:5].exclude("next", "action", "loc", "scale")
    torch.manual_seed(2)
    action = fast.act(td.clone())["action"]
    torch.manual_seed(2)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        assert torch.equal(action, fast.actor(td.clone())["action"])
    env.close()


@pytest.mark.parametrize("bounds", [(-1.0, 1.0), (-2.0, 0.5)])
def test_fast_exploration_action_is_the_tanh_normal_draw(tmp_path, bounds):
    """FusedSACLoss.sample_action draws what TanhNormal.rsample draws, with unit and other action bounds."""
    from torchrl.data import Bounded

    obs_dim, act_dim = 5, 3
    spec = Bounded(low=bounds[0], high=bounds[1], shape=(act_dim,))
    agent = SACAgent(obs_dim, act_dim, spec, tiny_cfg(tmp_path))
    assert agent.fused_loss is not None  # the fast path is the one under test
    # Large inputs push some pre-tanh values far out, where the safe tanh's clamp matters.
    td = TensorDict({"observation": 30 * torch.randn(64, obs_dim)}, [64])
    torch.manual_seed(3)
    action = agent.act(td.clone())["action"]
    torch.manual_seed(3)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        expected = agent.actor(td.clone())["action"]
    assert torch.equal(action, expected)
    assert action.min() >= bounds[0] and action.max() <= bounds[1]
    assert len(action.unique()) > 64  # a real draw, not the bounds
    limit = 1.0 - torch.finfo(action.dtype).resolution
    mid, half_range = (bounds[1] + bounds[0]) / 2, (bounds[1] - bounds[0]) / 2
    assert ((action - mid) / half_range).abs().max() >= limit - 1e-6  # some draws reached the clamp


def test_reset_critic_restarts_the_critic_and_its_adam_only(tmp_path):
    """PEBBLE's critic reset: initial Q weights and targets, a fresh Adam state for the critic, the actor's kept."""
    cfg = tiny_cfg(tmp_path)
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_env(cfg.env, 0)
    data = env.rollout(64, break_when_any_done=False)
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    reset_critic = ResetCritic(agent.loss, agent.optimizer)  # what the recipe registers after the first round
    initial = agent.loss.qvalue_network_params.data.clone()
    for i in range(3):
        agent.update(data[i * 10 : i * 10 + 32])
    assert not torch.equal(
        agent.loss.qvalue_network_params.data["module", "0", "weight"], initial["module", "0", "weight"]
    )
    reset_critic.reset()
    assert (agent.loss.qvalue_network_params.data == initial).all()
    assert (agent.loss.target_qvalue_network_params.data == initial).all()
    actor_group, critic_group, alpha_group = agent.optimizer.param_groups
    assert all(p not in agent.optimizer.state for p in critic_group["params"])
    agent.update(data[:32])
    assert {int(agent.optimizer.state[p]["step"]) for p in critic_group["params"]} == {1}
    assert {int(agent.optimizer.state[p]["step"]) for p in actor_group["params"] + alpha_group["params"]} == {4}
    # The agent's state round-trips; one saved with one Adam per part is refused by name.
    state = copy.deepcopy(agent.state_dict())  # as from disk: Adam's load_state_dict keeps the tensors it is given
    twin = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    twin.load_state_dict(state)
    torch.manual_seed(5)
    agent.update(data[32:64])
    torch.manual_seed(5)
    twin.update(data[32:64])  # the same Adam moments and step counts give the same next update
    torch.testing.assert_close(twin.loss.state_dict(), agent.loss.state_dict(), rtol=0, atol=0)
    with pytest.raises(ValueError, match="one Adam per part"):
        twin.load_state_dict({"loss": state["loss"], "optimizers": []})
    env.close()


def test_expert_networks_have_the_checkpoint_layout(tmp_path):
    from torchrl_annopref.teachers import build_expert_networks

    cfg = tiny_cfg(tmp_path)
    obs_dim, act_dim = env_dims(cfg.env)
    env = make_env(cfg.env, 0)
    agent = SACAgent(obs_dim, act_dim, env.action_spec, cfg)
    actor, critic = agent.expert_networks()
    ref_actor, ref_critic = build_expert_networks(obs_dim, act_dim, {"num_cells": list(cfg.network.num_cells)})
    assert actor.state_dict().keys() == ref_actor.state_dict().keys()
    assert critic.state_dict().keys() == ref_critic.state_dict().keys()
    # The first Q net's weights and the live actor's.
    td = env.rollout(8, break_when_any_done=False)
    loc = agent.actor(td.exclude("loc", "scale"))["loc"]
    torch.testing.assert_close(actor(td["observation"]).chunk(2, -1)[0], loc, rtol=0, atol=0)
    with agent.loss.qvalue_network_params[0].data.to_module(agent.loss.qvalue_network):
        expected_q = agent.loss.qvalue_network(td.clone())["state_action_value"]
    torch.testing.assert_close(critic(torch.cat([td["observation"], td["action"]], -1)), expected_q)
    env.close()


def test_sac_agent_uses_public_apis_only():
    """recipes/sac_agent.py imports no private module or name of torch, torchrl or tensordict, reads no
    private attribute but its own (``self._x``), and imports from torchrl/tensordict only names in ``__all__``."""
    import ast
    import importlib

    tree = ast.parse((RECIPES / "sac_agent.py").read_text())
    libraries = ("torch", "torchrl", "tensordict")
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                assert not any(part.startswith("_") for part in alias.name.split(".")), alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in libraries:
            assert not any(part.startswith("_") for part in node.module.split(".")), node.module
            module = importlib.import_module(node.module)
            for alias in node.names:
                assert not alias.name.startswith("_"), (node.module, alias.name)
                if node.module.split(".")[0] != "torch":
                    assert alias.name in getattr(module, "__all__", ()), f"{alias.name} is not in {node.module}.__all__"
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            owner = node.value
            assert isinstance(owner, ast.Name) and owner.id == "self", (
                f"line {node.lineno}: private attribute {node.attr!r} read on {ast.unparse(owner)}"
            )


def test_human_teacher_labels_arrive_through_the_queue(tmp_path):
    """teacher=human: queries go to the app's queue; a simulated person answers them there."""
    import threading

    from torchrl_annopref.human import QueryQueue

    stop = threading.Event()
    answered = []

    def person():
        queue = QueryQueue(tmp_path, env_name="walker-walk")
        while not stop.is_set():
            for qid in queue.pending_ids():
                marks = [t == 3 for t in range(10)]  # segment_length=10 in TINY
                queue.add_label(qid, "right" if len(answered) % 2 else "left", marks, marks, labeller="test")
                answered.append(qid)
            stop.wait(0.05)

    thread = threading.Thread(target=person, daemon=True)
    thread.start()
    try:
        summary = run(
            tiny_cfg(
                tmp_path, "feedback.teacher=human", "feedback.human.timeout=60", "feedback.human.poll_interval=0.05"
            )
        )
    finally:
        stop.set()
        thread.join()
    buffer = PreferenceBuffer(12, path=tmp_path / "preferences")
    assert summary["labels"] == len(buffer) == len(answered) == 12
    data = buffer[:]
    assert data["annotated"].all()
    assert data["segment_0", "explanation"].sum(-1).eq(1).all() and data["segment_0", "explanation"][:, 3].all()
    assert sorted(data["preference"].tolist()) == [0.0] * 6 + [1.0] * 6


def test_a_checkpoint_of_the_recipe_before_the_feedback_component_is_refused_by_name(tmp_path):
    run(tiny_cfg(tmp_path, "method=sac", "collector.total_frames=100"))
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    checkpoint["state"]["critic_reset"] = False  # what every checkpoint of the earlier loop held
    torch.save(checkpoint, tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="written before the recipe ran on PreferenceFeedback"):
        run(tiny_cfg(tmp_path, "method=sac", "resume=true"))


def test_a_run_dir_holding_a_run_is_refused_without_resume_and_a_batch_must_divide_an_episode(tmp_path):
    run(tiny_cfg(tmp_path, "collector.total_frames=100", "method=sac"))
    with pytest.raises(ValueError, match="holds a run .* resume=true"):
        run(tiny_cfg(tmp_path, "method=sac"))
    with pytest.raises(ValueError, match="frames_per_batch: 3 must divide the episode length \\(50 steps\\)"):
        run(tiny_cfg(tmp_path / "other", "collector.frames_per_batch=3"))


def test_the_fused_loss_refuses_what_it_does_not_compute(tmp_path):
    """FusedSACLoss refuses a SACLoss, an actor distribution or a Q network outside what it computes."""
    import re
    from copy import copy

    from torchrl.data import Bounded

    from recipes.sac_agent import FusedSACLoss

    agent = SACAgent(3, 2, Bounded(low=-1.0, high=1.0, shape=(2,)), tiny_cfg(tmp_path))
    delayed = copy(agent.loss)
    delayed.delay_actor = True
    with pytest.raises(ValueError, match="^" + re.escape("FusedSACLoss covers SACLoss v2 (no value network)")):
        FusedSACLoss(delayed, agent.networks, agent.target_updater)
    tanh_loc = agent.networks._replace(distribution_kwargs={**agent.networks.distribution_kwargs, "tanh_loc": True})
    with pytest.raises(ValueError, match="^FusedSACLoss expects the actor's TanhNormal without tanh_loc"):
        FusedSACLoss(agent.loss, tanh_loc, agent.target_updater)
    conv = agent.networks._replace(q_mlp=torch.nn.Sequential(torch.nn.Conv1d(1, 1, 1)))
    with pytest.raises(ValueError, match="^FusedSACLoss expects Q.observation, action. to be an MLP"):
        FusedSACLoss(agent.loss, conv, agent.target_updater)
    assert FusedSACLoss(agent.loss, agent.networks, agent.target_updater).num_q == 2  # the recipe's own is covered
