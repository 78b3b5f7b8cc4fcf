"""Publishes a few dm_control queries into a run directory, to try the app without a trainer.

``python -m torchrl_annopref.human.demo RUN_DIR [--env walker-walk] [--queries 5] [--steps 50]``
then ``python -m torchrl_annopref.human RUN_DIR``. Segments come from a random
policy with a smoothed (correlated) action noise, so the two clips differ visibly.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_annopref.human.queue import SEGMENTS, QueryQueue

__all__ = ["dmc_segments", "publish_demo"]


def dmc_segments(env_name: str, n: int, steps: int, seed: int = 0) -> TensorDict:
    """``[n]`` pending queries of ``steps`` steps each, with ``physics`` states recorded."""
    from dm_control import suite

    domain, _, task = env_name.replace("/", "-").partition("-")
    env = suite.load(domain, task, task_kwargs={"random": seed})
    rng = np.random.default_rng(seed)
    spec = env.action_spec()
    out = TensorDict({}, batch_size=[n])
    for seg in SEGMENTS:
        obs_all, act_all, rew_all, phys_all = [], [], [], []
        for _ in range(n):
            ts = env.reset()
            for _ in range(int(rng.integers(0, 60))):  # start somewhere in the episode
                ts = env.step(rng.uniform(spec.minimum, spec.maximum))
            a = rng.uniform(spec.minimum, spec.maximum)
            obs, act, rew, phys = [], [], [], []
            for _ in range(steps):
                phys.append(env.physics.get_state().copy())
                obs.append(np.concatenate([np.ravel(v) for v in ts.observation.values()]))
                a = np.clip(0.8 * a + 0.2 * rng.uniform(spec.minimum, spec.maximum) * 3, spec.minimum, spec.maximum)
                ts = env.step(a)
                act.append(a.copy())
                rew.append(ts.reward or 0.0)
            obs_all.append(obs)
            act_all.append(act)
            rew_all.append(rew)
            phys_all.append(phys)
        out[seg, "observation"] = torch.tensor(np.array(obs_all), dtype=torch.float32)
        out[seg, "action"] = torch.tensor(np.array(act_all), dtype=torch.float32)
        out[seg, "env_reward"] = torch.tensor(np.array(rew_all), dtype=torch.float32)
        out[seg, "physics"] = torch.tensor(np.array(phys_all), dtype=torch.float64)
    return out


def publish_demo(run_dir, env_name: str = "walker-walk", n: int = 5, steps: int = 50, seed: int = 0) -> list[str]:
    return QueryQueue(run_dir, env_name=env_name).publish(dmc_segments(env_name, n, steps, seed))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m torchrl_annopref.human.demo", description=__doc__)
    p.add_argument("run_dir")
    p.add_argument("--env", default="walker-walk")
    p.add_argument("--queries", type=int, default=5)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    import os

    os.environ.setdefault("MUJOCO_GL", "osmesa")  # dm_control imports a GL backend even without rendering
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    ids = publish_demo(a.run_dir, a.env, a.queries, a.steps, a.seed)
    print(f"published {len(ids)} queries of {a.steps} steps to {a.run_dir}/human/")


if __name__ == "__main__":
    main()
