"""The recipe's replay buffer and checkpoints: what is stored, how a run is saved and resumed."""

from __future__ import annotations

import hashlib
import io
import shutil
import uuid
import warnings
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_annopref.data.durable import atomic_write, fsync_folder, fsync_tree

# What the SAC update, PEBBLE's relabelling and its state-entropy reward read from a transition; the
# rest the env writes (step counts, truncation, the flags at t) is not stored: less memory, less to copy.
REPLAY_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "env_reward"),
    ("next", "reward_std"),
)


def make_replay_buffer(cfg, device=None) -> ReplayBuffer:
    """A uniform replay buffer on a ``LazyTensorStorage`` on ``device`` (default: the CPU); it stores
    transitions' ``REPLAY_KEYS``, flat (``[num_envs, T]`` batches reshaped to ``[num_envs * T]``)."""
    storage = LazyTensorStorage(cfg.replay_buffer.size, device="cpu" if device is None else device)
    return ReplayBuffer(storage=storage, batch_size=cfg.optim.batch_size)


# A run's replay buffer is saved to a new folder under run_dir/replay_buffer each time, and the
# checkpoint names the folder and the SHA-256 of each of its files: replacing the checkpoint commits
# the pair, so a run killed while saving resumes from the previous checkpoint and its intact buffer,
# and a file changed on disk afterwards is refused on resume instead of trained on. Both are fsynced
# before the checkpoint is replaced, so a power cut cannot leave a checkpoint naming bytes that never
# reached the disk (tests/test_fault_injection.py kills the save at each of its file operations).
def save_replay_buffer(replay_buffer: ReplayBuffer, run_dir: Path) -> tuple[str, dict[str, str]]:
    """Writes ``replay_buffer`` to a new folder under ``run_dir/replay_buffer``; returns its name and
    ``{file: sha256}`` of what it wrote (paths relative to the folder)."""
    root = Path(run_dir) / "replay_buffer"
    root.mkdir(parents=True, exist_ok=True)
    folder = root / f"save-{uuid.uuid4().hex[:12]}"
    folder.mkdir()  # with the user's umask, unlike mkdtemp's private 0700
    with warnings.catch_warnings():
        # TorchRL's loads() does not restore the write cursor, and dumps() warns until the next add;
        # the cursor only matters to save hooks, which this buffer has none of.
        warnings.filterwarnings("ignore", message="last_cursor is None")
        replay_buffer.dumps(folder)
    fsync_tree(folder)
    fsync_folder(root)
    return folder.name, _digests(folder)


def _digests(folder: Path) -> dict[str, str]:
    digests = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        with open(path, "rb") as f:
            digests[path.relative_to(folder).as_posix()] = hashlib.file_digest(f, "sha256").hexdigest()
    return digests


def remove_replay_buffers_except(run_dir: Path, keep: str) -> None:
    """Deletes the saved replay buffers of ``run_dir`` other than ``keep`` (older ones, or a crash's)."""
    for folder in (Path(run_dir) / "replay_buffer").iterdir():
        if folder.name == keep:
            continue
        if folder.is_dir():
            shutil.rmtree(folder)
        else:
            folder.unlink()


def load_replay_buffer(cfg, run_dir: Path, checkpoint: dict, replay_buffer: ReplayBuffer | None = None) -> ReplayBuffer:
    """The replay buffer saved with ``checkpoint`` (a ``run_dir/checkpoint.pt`` of the recipe), loaded into
    ``replay_buffer`` (default: a new one from ``cfg``) after each of its files is checked against the
    SHA-256 the checkpoint holds (a checkpoint written before it held them loads unchecked)."""
    name = checkpoint.get("replay_buffer")
    if name is None:
        raise ValueError(
            f"the checkpoint of {run_dir} names no replay buffer: it was written before checkpoints "
            "named their replay folder, so the run can be neither resumed nor exported."
        )
    folder = Path(run_dir) / "replay_buffer" / name
    expected = checkpoint.get("replay_digests")
    if expected is not None:
        found = _digests(folder) if folder.is_dir() else {}
        damaged = [
            f"{file} ({'missing' if file not in found else 'changed since it was written'})"
            for file, digest in expected.items()
            if found.get(file) != digest
        ]
        if damaged:
            raise ValueError(
                f"the replay buffer {folder} does not match the SHA-256 its checkpoint holds: "
                f"{', '.join(damaged)}. Nothing was loaded or changed: restore the folder, or start "
                "the run again in a new run_dir."
            )
    replay_buffer = make_replay_buffer(cfg) if replay_buffer is None else replay_buffer
    replay_buffer.loads(folder)
    return replay_buffer


class StopRun(RuntimeError):
    """Raised by the ``stop_after`` test hooks to simulate a crash."""


class Checkpointer:
    """Saves a run to ``run_dir/checkpoint.pt`` and restores it.

    A checkpoint holds the loop's counters (``state``), the agent, the state-entropy
    statistics, the feedback component (counters, query pool, reward model, every
    generator), the global torch RNG (and CUDA's, where it is in use) and the name of its
    replay-buffer folder. It is loaded onto the CPU and copied into each part on its own
    device, so a run saved on a GPU resumes on a CPU and the other way round. The
    checkpoint file is replaced atomically after its replay folder is complete, so a
    run killed while saving resumes from the previous checkpoint and its intact buffer.
    A replay buffer unchanged since the last save (same step, same number of feedback
    rounds) is not written again.
    """

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "checkpoint.pt"
        self.saved_replay: str | None = None
        self.saved_digests: dict[str, str] | None = None  # of the files of saved_replay
        self._saved_at = None  # (step, feedback rounds) of the replay folder last written

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, state: dict, agent, entropy_reward, feedback, replay_buffer: ReplayBuffer) -> None:
        saved_at = (state["step"], feedback.rounds if feedback is not None else 0)
        if saved_at != self._saved_at:
            self.saved_replay, self.saved_digests = save_replay_buffer(replay_buffer, self.run_dir)
            self._saved_at = saved_at
        checkpoint = {
            "state": dict(state),
            "agent": agent.state_dict(),
            "entropy_reward": entropy_reward.state_dict(),
            "feedback": None if feedback is None else feedback.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "replay_buffer": self.saved_replay,
            "replay_digests": self.saved_digests,
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
        }
        data = io.BytesIO()
        torch.save(checkpoint, data)
        atomic_write(self.path, data.getbuffer())  # commits it with its replay folder
        remove_replay_buffers_except(self.run_dir, self.saved_replay)

    def load(self, cfg, agent, entropy_reward, feedback, replay_buffer: ReplayBuffer) -> dict:
        """Restores the parts and the replay buffer in place; returns the loop's counters."""
        # Onto the CPU first: a run saved on a GPU resumes anywhere, each part copies its state to its own device.
        checkpoint = torch.load(self.path, weights_only=False, map_location="cpu")
        if "critic_reset" in checkpoint["state"]:  # a counter of the loop before PreferenceFeedback held them
            raise ValueError(
                f"{self.path} was written before the recipe ran on PreferenceFeedback: resume it with "
                "that version, or start the run again in a new run_dir."
            )
        load_replay_buffer(cfg, self.run_dir, checkpoint, replay_buffer)  # first: it checks the folder's files
        agent.load_state_dict(checkpoint["agent"])
        entropy_reward.load_state_dict(checkpoint["entropy_reward"])
        if feedback is not None:
            feedback.load_state_dict(checkpoint["feedback"])
        torch.set_rng_state(checkpoint["torch_rng"])
        if checkpoint.get("cuda_rng") is not None and torch.cuda.device_count() == len(checkpoint["cuda_rng"]):
            torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
        self.saved_replay, self.saved_digests = checkpoint["replay_buffer"], checkpoint.get("replay_digests")
        self._saved_at = (checkpoint["state"]["step"], feedback.rounds if feedback else 0)
        return checkpoint["state"]
