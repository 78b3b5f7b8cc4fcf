"""Stand-ins for testing and benchmarking the labelling app without an env or a display.

The way ``torchrl.testing`` holds TorchRL's mock envs: importable from tests, benchmarks and
scripts alike (no ``sys.path`` edits), none of it used by the app itself.

- :func:`random_pending_queries`: a batch of query pairs in :meth:`QueryQueue.publish
  <torchrl_annopref.human.QueryQueue.publish>`'s layout, random numbers instead of an env's.
- :class:`FakeRenderer`: a renderer that draws flat frames from a segment, for any layout.
- :data:`CHROMIUM` and :data:`CHROMIUM_ARGS`: the headless Chromium the browser tests and the
  docs' screenshot script drive (through Python ``playwright``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "FakeRenderer", "random_pending_queries"]

#: The Chromium binary: ``$ANNOPREF_CHROMIUM``, else Debian's (scripts/install_browser_test_deps.sh).
CHROMIUM = os.environ.get("ANNOPREF_CHROMIUM", "/usr/bin/chromium")

#: Flags for a headless Chromium in a container without a GPU, a sandbox or the network: nothing
#: that would call out (QUIC, sync, component updates) or wait for a first-run dialog.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def random_pending_queries(
    n: int, steps: int = 6, *, obs_dim: int = 4, act_dim: int = 2, seed: int = 0, physics: bool = True
) -> TensorDictBase:
    """``n`` query pairs of ``steps`` steps with standard-normal entries, seeded.

    Keys per segment ``i`` in ``{0, 1}``: ``("segment_i", "observation")`` ``[n, steps, obs_dim]``,
    ``("segment_i", "action")`` ``[n, steps, act_dim]``, ``("segment_i", "env_reward")``
    ``[n, steps]`` (float32) and, with ``physics``, ``("segment_i", "physics")`` ``[n, steps, 3]``
    (float64, the dtype of ``physics.get_state()``). The same ``seed`` gives the same numbers.

    Examples:
        >>> pending = random_pending_queries(3, steps=5, seed=1)
        >>> pending.batch_size, pending["segment_1", "physics"].shape
        (torch.Size([3]), torch.Size([3, 5, 3]))
        >>> bool((random_pending_queries(3, steps=5, seed=1) == pending).all())
        True
    """
    if n < 1 or steps < 1:
        raise ValueError(f"random_pending_queries needs n >= 1 and steps >= 1, got n={n}, steps={steps}")
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({}, batch_size=[n])
    for seg in ("segment_0", "segment_1"):
        td[seg, "observation"] = torch.randn(n, steps, obs_dim, generator=g)
        td[seg, "action"] = torch.randn(n, steps, act_dim, generator=g)
        td[seg, "env_reward"] = torch.randn(n, steps, generator=g)
        if physics:
            td[seg, "physics"] = torch.randn(n, steps, 3, generator=g, dtype=torch.float64)
    return td


class FakeRenderer:
    """A renderer (``renderer(render_info, segment) -> frames``) of 16×16 RGB frames, one per step.

    Frame ``t`` is filled with the grey ``(20 * t) % 256``, so a test can tell the steps apart;
    ``calls`` counts the segments rendered and ``delay`` (seconds) slows each frame, to make
    rendering the slow part. Needs only ``("observation",)`` ``[T, ...]`` in the segment.

    Examples:
        >>> renderer = FakeRenderer()
        >>> frames = list(renderer({}, random_pending_queries(1, steps=4)["segment_0"][0]))
        >>> len(frames), frames[3].shape, int(frames[3][0, 0, 0]), renderer.calls
        (4, (16, 16, 3), 60, 1)
    """

    def __init__(self, delay: float = 0.0):
        self.calls, self.delay = 0, delay

    def __call__(self, render_info: dict, segment: TensorDictBase) -> Iterator[np.ndarray]:
        self.calls += 1
        for t in range(segment["observation"].shape[0]):
            if self.delay:
                time.sleep(self.delay)
            yield np.full((16, 16, 3), (t * 20) % 256, dtype=np.uint8)
