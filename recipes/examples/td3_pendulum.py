"""The library's modules in another TorchRL setup: TD3 with a Collector on Pendulum.

    python recipes/examples/td3_pendulum.py

Nothing from the recipe is used: the reward ensemble goes into the env as a
transform, and a ``PreferenceFeedback`` takes every collected batch; every
2,000 frames a B-Pref teacher with ground-truth marks labels queries, the
ensemble is retrained with the annotated loss and the replay buffer relabelled.
About two minutes on a 2-core CPU with one thread (``OMP_NUM_THREADS=1``, 2026-12-16: 6k frames,
three rounds of 40 labels, the true return from about -1500 to about -120).
"""

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    GroundTruthOracle,
    PreferenceBuffer,
    PreferenceFeedback,
    RewardModelEnsemble,
    RewardModelTransform,
    ScriptedTeacher,
    TrajectoryBuffer,
)

torch.manual_seed(0)
env = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
ensemble = RewardModelEnsemble(obs_dim, act_dim, num_cells=64, depth=2, seed=0)
env.append_transform(RewardModelTransform(ensemble))  # ("next", "reward") is learned from here on
env.set_seed(0)

actor = TensorDictSequential(
    TensorDictModule(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[64, 64]), ["observation"], ["param"]),
    TanhModule(["param"], ["action"], spec=env.action_spec),
)
exploration = TensorDictSequential(actor, AdditiveGaussianModule(env.action_spec, sigma_init=0.3, sigma_end=0.3))
qvalue = ValueOperator(
    MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[64, 64]), ["observation", "action"]
)
loss = TD3Loss(actor, qvalue, action_spec=env.action_spec)
updater = SoftUpdate(loss, tau=0.005)
optim = torch.optim.Adam(loss.parameters(), lr=3e-4)

collector = Collector(env, exploration, frames_per_batch=200, total_frames=6_000, init_random_frames=1_000)
replay = ReplayBuffer(storage=LazyTensorStorage(20_000), batch_size=128)
feedback = PreferenceFeedback(
    TrajectoryBuffer(50, segment_length=25, reward_key=("next", "env_reward"), seed=0),
    AnnotatedPreferenceLoss(ensemble, explanation="contribution", structural_coef=0.0),
    PreferenceBuffer(200),
    ScriptedTeacher.from_preset("oracle", seed=0),
    oracle=GroundTruthOracle(seed=0),
    replay_buffer=replay,
    start_frames=1_000,
    every=2_000,
    max_queries=200,
    per_round=40,
    max_epochs=30,
    max_episode_steps=200,
    seed=0,
)

for batch in collector:
    replay.extend(batch)
    feedback.extend(batch)
    if feedback.round_due:
        metrics = feedback.run_round()
        print(
            f"frames {feedback.frames}: {metrics['feedback/labels']} labels, "
            f"reward accuracy {metrics['reward/preference_accuracy']:.2f}"
        )
    if feedback.frames > 1_000:
        for _ in range(batch.numel()):
            out = loss(replay.sample())
            (out["loss_actor"] + out["loss_qvalue"]).backward()
            optim.step()
            optim.zero_grad()
            updater.step()
    if batch["next", "done"].any():  # a batch is one 200-step episode
        print(f"frames {feedback.frames}: true return {batch['next', 'env_reward'].sum():.0f}")
collector.shutdown()
