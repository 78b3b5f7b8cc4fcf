"""Turns a recipe run's replay buffer into a fixed trajectory set for the reward-learning benchmark.

    python recipes/train_expert.py preset=quick collector.total_frames=10000 optim.fast_update=false optim.compile=false \
        env.name=cheetah-run expert_out=experts/cheetah-run.pt
    python recipes/reward_dataset.py runs/cheetah-run/sac/seed0 recipes/data/reward_benchmark/cheetah-run.pt

Every transition the run collected is kept, in order: its first episodes are the
random seed steps, its last ones the trained policy's, so the set's returns
span the stages of one SAC run. The file (``torch.save``) holds ``"transitions"``
(a dict of tensors, batch ``[N]``: ``observation``, ``action`` and, under
``"next"``, the true ``reward``, ``done`` and ``terminated``) and
``"env"``: the run's ``env`` config (name, frame_skip, ...), plus ``"source"``.
Read it back with :func:`load_trajectories`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from recipes.checkpoint import load_replay_buffer

# The recipe's replay buffer stores these (utils.REPLAY_KEYS); "done" marks every episode end, truncations included.
KEYS = ["observation", "action", ("next", "reward"), ("next", "done"), ("next", "terminated")]


def save_trajectories(run_dir: Path, out: Path) -> TensorDict:
    """Writes ``out`` from ``run_dir`` (a ``method=sac`` run of the recipe) and returns the transitions."""
    config_path = run_dir / "config.yaml"
    if not config_path.exists():
        raise FileNotFoundError(f"{config_path} is missing: is {run_dir} a run directory of recipes/sac_annopref.py?")
    cfg = OmegaConf.load(config_path)
    if cfg.method != "sac":
        # Under a learned reward the stored ("next", "reward") is the model's, not the task's.
        raise ValueError(f"{run_dir} is a method={cfg.method} run; the benchmark needs the true rewards of method=sac.")
    checkpoint_path = run_dir / "checkpoint.pt"
    if not checkpoint_path.exists():
        raise FileNotFoundError(f"{checkpoint_path} is missing: the run saved no replay buffer (no checkpoint yet).")
    replay_buffer = load_replay_buffer(cfg, run_dir, torch.load(checkpoint_path, weights_only=False))
    transitions = (
        replay_buffer.storage[: len(replay_buffer)].select(*KEYS).clone()
    )  # a copy: a view would save the whole storage
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "transitions": transitions.to_dict(),
            "env": OmegaConf.to_container(cfg.env, resolve=True),
            "source": {"seed": cfg.seed, "total_frames": cfg.collector.total_frames},
        },
        out,
    )
    return transitions


def load_trajectories(path: str | Path) -> tuple[TensorDict, dict]:
    """``(transitions [N], env config)`` from a file written by :func:`save_trajectories`."""
    data = torch.load(path, weights_only=True)
    transitions = TensorDict(data["transitions"], batch_size=[len(data["transitions"]["observation"])])
    return transitions, data["env"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    transitions = save_trajectories(args.run_dir, args.out)
    print(f"{args.out}: {transitions.batch_size[0]} transitions, {int(transitions['next', 'done'].sum())} episodes")


if __name__ == "__main__":
    main()
