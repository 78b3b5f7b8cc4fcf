#!/usr/bin/env python
"""One reward-model training epoch at the paper's settings, for each loss, side by side.

The paper's round: 700 labelled queries of 2 x 50 steps (walker-walk sizes: obs 24, act 6), the
3-member 3x300 ensemble, minibatches of 32, one AdamW step each (``train_reward_model`` with
``max_epochs=1``), every query annotated. Variants, timed in interleaved rounds:

- ``pebble``: the Bradley-Terry loss only (both coefficients 0): the reference epoch;
- ``paper K=16``: the paper's loss with SmoothGrad K = 16 (its default);
- ``paper K=1`` and ``paper gradient``: the cheaper saliency the reward-learning benchmark found
  to give the same result (docs/results.md, ablations);
- ``contribution``: ``explanation="contribution"`` with α2 = 0, which needs no saliency at all.

Prints seconds per epoch, each variant's ratio to the PEBBLE epoch, and the achieved GFLOP/s of the
paper's K=16 epoch (FLOPs counted with ``FlopCounterMode`` on one minibatch) against a 4096x4096
float32 matmul timed in the same run. glibc is asked to keep freed memory, as the recipe does
(``keep_freed_memory``). For comparison, B-Pref's reference reward model (3 x 256 x 3, a Python loop over
members) takes ~1.3 s for a plain epoch of 700 queries x 50 steps on this machine (docs/benchmarks.md).

    python benchmarks/bench_reward_round.py [--threads 1] [--rounds 2] [--queries 700]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from benchmarks._common import interleaved, machine_line, paired_ratio, summary
from recipes.reward_learning import keep_freed_memory
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    PreferenceBuffer,
    PreferenceKeys,
    RewardModelEnsemble,
    train_reward_model,
)

OBS, ACT, T = 24, 6, 50
VARIANTS = {
    "pebble": {"annotation_coef": 0.0, "structural_coef": 0.0},
    "paper K=16": {},
    "paper K=1": {"smoothgrad_samples": 1},
    "paper gradient": {"saliency": "gradient"},
    "contribution": {"explanation": "contribution", "structural_coef": 0.0},
}


def labelled_queries(n: int, generator: torch.Generator) -> TensorDict:
    td = TensorDict(
        {
            "preference": (torch.rand(n, generator=generator) < 0.5).float(),
            "annotated": torch.ones(n, dtype=torch.bool),
        },
        batch_size=[n],
    )
    for seg in PreferenceKeys().segments:
        td[seg, "observation"] = torch.randn(n, T, OBS, generator=generator)
        td[seg, "action"] = torch.rand(n, T, ACT, generator=generator) * 2 - 1
        td[seg, "explanation"] = torch.rand(n, T, generator=generator) < 0.1
    return td


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--queries", type=int, default=700)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    kept = keep_freed_memory()
    generator = torch.Generator().manual_seed(0)
    buffer = PreferenceBuffer(args.queries)
    buffer.extend(labelled_queries(args.queries, generator))

    losses = {}
    for name, options in VARIANTS.items():
        ensemble = RewardModelEnsemble(OBS, ACT, seed=0)  # the paper's: 3 members, 3 x 300
        losses[name] = AnnotatedPreferenceLoss(ensemble, generator=torch.Generator().manual_seed(0), **options)

    def epoch(loss):
        return lambda: train_reward_model(loss, buffer, max_epochs=1, generator=torch.Generator().manual_seed(1))

    a = torch.randn(4096, 4096)
    fns = {name: epoch(loss) for name, loss in losses.items()}
    fns["matmul 4096^2"] = lambda: a @ a
    print(machine_line())
    print(f"glibc keeps freed memory: {kept}; {args.queries} queries, {-(-args.queries // 32)} minibatches of 32")
    start = time.perf_counter()
    times = interleaved(fns, args.rounds, target_s=0.0, warm=set(VARIANTS))
    summary(times, unit=1.0, suffix="s")

    batch = buffer[:32]
    with FlopCounterMode(display=False) as counter:
        out = losses["paper K=16"](batch)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    batches = -(-args.queries // 32)
    epoch_flops = counter.get_total_flops() * batches
    matmul_rate = 2 * 4096**3 / statistics.median(times["matmul 4096^2"])
    k16_rate = epoch_flops / statistics.median(times["paper K=16"])
    print(
        f"\npaper K=16 epoch: {epoch_flops / 1e9:.0f} GFLOP, {k16_rate / 1e9:.1f} GFLOP/s "
        f"= {k16_rate / matmul_rate:.0%} of the 4096^2 matmul's {matmul_rate / 1e9:.1f} GFLOP/s"
    )
    print("epoch time / PEBBLE epoch (median of per-round ratios):")
    for name in VARIANTS:
        print(f"  {name:<16} {statistics.median(times[name]):7.2f} s   {paired_ratio(times, name, 'pebble'):6.1f}x")
    print(f"(B-Pref's reference plain epoch, 3 x 256 x 3, this CPU: ~1.3 s; total {time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
