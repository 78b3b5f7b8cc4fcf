"""The library's modules in another TorchRL setup: TD3 with a Collector on Pendulum.

    python recipes/examples/td3_pendulum.py

Nothing from the recipe is used: the reward ensemble goes into the env as a
transform, a collector feeds a TrajectoryBuffer, and every few batches a B-Pref
teacher with ground-truth marks labels queries, the ensemble is retrained with
the annotated loss and the replay buffer relabelled. About five minutes on a 2-core CPU
(measured while the machine was shared: 11k frames in 8 minutes).
"""

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_annopref import (
    AnnotatedPreferenceLoss, GroundTruthOracle, PreferenceBuffer, RewardModelEnsemble, RewardModelTransform,
    ScriptedTeacher, TrajectoryBuffer, make_reward_optimizer, sample_queries, train_reward_model,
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
qvalue = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[64, 64]), ["observation", "action"])
loss = TD3Loss(actor, qvalue, action_spec=env.action_spec)
updater = SoftUpdate(loss, tau=0.005)
optim = torch.optim.Adam(loss.parameters(), lr=3e-4)

collector = Collector(env, exploration, frames_per_batch=200, total_frames=6_000, init_random_frames=1_000)
replay = ReplayBuffer(storage=LazyTensorStorage(20_000), batch_size=128)
episodes = TrajectoryBuffer(50, segment_length=25, reward_key=("next", "env_reward"), seed=0)
labels = PreferenceBuffer(200)
teacher, marks = ScriptedTeacher.from_preset("oracle", seed=0), GroundTruthOracle(seed=0)
reward_loss = AnnotatedPreferenceLoss(ensemble, smoothgrad_samples=4)
reward_optim = make_reward_optimizer(reward_loss)

for i, batch in enumerate(collector):
    replay.extend(batch)
    episodes.extend(batch)
    if i % 10 == 4 and len(labels) < labels.capacity:  # a feedback round
        teacher.update_thresholds(episodes.mean_episode_return(), 25, 200)
        method = "uniform" if len(labels) == 0 else "disagreement"
        labels.extend(marks(teacher(sample_queries(episodes, ensemble, 40, method))))
        accuracy = train_reward_model(reward_loss, labels, reward_optim, max_epochs=30)[-1]["preference_accuracy"]
        env.transform[-1].relabel_replay_buffer(replay)
        print(f"frames {collector._frames}: {len(labels)} labels, reward accuracy {accuracy:.2f}")
    if collector._frames > 1_000:
        for _ in range(batch.numel()):
            out = loss(replay.sample())
            (out["loss_actor"] + out["loss_qvalue"]).backward()
            optim.step()
            optim.zero_grad()
            updater.step()
    if i % 5 == 4:  # a batch is one 200-step episode
        print(f"frames {collector._frames}: true return {batch['next', 'env_reward'].sum():.0f}")
collector.shutdown()
