#!/usr/bin/env python
"""The paper's experiment on one GPU: the reward round, the recipe's env steps/s, and the ratio to the CPU.

Three measurements, in one run (under 10 minutes on one GPU at the defaults):

1. **The paper's reward round**: 700 annotated queries of 2 x 50 steps (walker-walk sizes), the
   3-member 3x300 ensemble, minibatches of 32, SmoothGrad K = 16 (``bench_reward_round.py``'s
   ``paper K=16``, and its PEBBLE and ``contribution`` epochs for reference): seconds per epoch on
   ``--device`` and on the CPU.
2. **The recipe at the paper's sizes** (SAC 1024x2, batch 512, the 3 x 300 x 3 reward ensemble with
   the paper's loss, 70 labels a round): ``--frames`` (10k) agent steps of walker-walk, feedback rounds every
   ``--every`` steps after the first 2000 (1000 random, 1000 state-entropy), for ``method=annopref``
   (with the annotated rounds) and ``method=sac`` (without them), each with the SAC update eager,
   compiled (``optim.compile``) and compiled with CUDA graphs (``optim.compile_mode=reduce-overhead``).
   Env steps/s is the run's own ``fps`` over its whole loop: collection, updates, rounds, evaluation.
3. **The same short run on the CPU** (``--cpu-frames`` steps, ``--ratio-method``, eager) and on
   ``--device``, for the ratio (the paper's update takes ~0.2 s on one CPU core: a short run).

    python benchmarks/bench_gpu.py                         # device=cuda
    python benchmarks/bench_gpu.py --frames 4000 --modes eager       # a quick look

Without CUDA it refuses to start unless ``--device cpu`` is given (then the "GPU" rows are CPU rows,
which is how the script is tested). The figures belong in docs/benchmarks.md with the card named.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import torch

from benchmarks._common import machine_line, recipe_config
from benchmarks.bench_reward_round import ACT, OBS, VARIANTS, labelled_queries
from recipes.sac_annopref import run
from torchrl_annopref import AnnotatedPreferenceLoss, PreferenceBuffer, RewardModelEnsemble, train_reward_model

#: ``--modes``: how the SAC update runs.
MODES = {
    "eager": ["optim.compile=false"],
    "compiled": ["optim.compile=true"],
    "cudagraphs": ["optim.compile=true", "optim.compile_mode=reduce-overhead"],
}
ROUND_VARIANTS = ("pebble", "paper K=16", "contribution")


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reward_epoch_seconds(device: torch.device, queries: int, epochs: int, warm_up: bool = True) -> dict[str, float]:
    """Median seconds per epoch of each of ``ROUND_VARIANTS`` on ``device`` (after one warm-up epoch)."""
    buffer = PreferenceBuffer(queries, device=device)
    buffer.extend(labelled_queries(queries, torch.Generator().manual_seed(0)))
    out = {}
    for name in ROUND_VARIANTS:
        ensemble = RewardModelEnsemble(OBS, ACT, seed=0).to(device)
        loss = AnnotatedPreferenceLoss(ensemble, generator=torch.Generator().manual_seed(0), **VARIANTS[name])
        times = []
        for _ in range(epochs + warm_up):
            synchronize(device)
            start = time.perf_counter()
            train_reward_model(loss, buffer, max_epochs=1, generator=torch.Generator().manual_seed(1))
            synchronize(device)
            times.append(time.perf_counter() - start)
        timed = times[int(warm_up) :]
        out[name] = sorted(timed)[len(timed) // 2]
    return out


def recipe_steps_per_second(
    device: torch.device, method: str, mode: str, frames: int, every: int, preset: str | None = None
) -> tuple[float, float]:
    """(env steps/s of the run's loop, wall seconds of the whole run) for one recipe run (the paper's sizes,
    or ``preset``'s)."""
    with tempfile.TemporaryDirectory() as run_dir:
        cfg = recipe_config(
            *([f"preset={preset}"] if preset else []),
            f"method={method}",
            f"device={device}",
            f"run_dir={run_dir}",
            *MODES[mode],
            f"collector.total_frames={frames}",
            "collector.init_random_frames=1000",
            "collector.unsup_frames=1000",
            f"feedback.every={every}",
            f"eval.every={frames}",
            "eval.episodes=1",
            f"checkpoint.every={frames}",
            "logger.backend=csv",
            "logger.progress_bar=false",
            f"logger.log_every={frames}",
        )
        start = time.perf_counter()
        run(cfg)
        wall = time.perf_counter() - start
        with open(Path(run_dir) / "metrics.csv") as f:
            fps = float(list(csv.DictReader(f))[-1]["fps"])
    return fps, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--frames", type=int, default=10_000, help="agent steps of each recipe run on --device")
    parser.add_argument("--every", type=int, default=5_000, help="steps between feedback rounds")
    parser.add_argument("--cpu-frames", type=int, default=1_500, help="agent steps of the short run on both devices")
    parser.add_argument(
        "--ratio-method",
        default="sac",
        choices=["annopref", "pebble", "sac"],
        help="the short run's method (annopref needs --cpu-frames > 2000 for its first round)",
    )
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    parser.add_argument("--methods", nargs="+", default=["annopref", "sac"], choices=["annopref", "pebble", "sac"])
    parser.add_argument("--queries", type=int, default=700)
    parser.add_argument("--epochs", type=int, default=3, help="timed reward epochs per variant on --device")
    parser.add_argument("--preset", choices=["quick"], help="the recipe runs at this preset's sizes (a quick check)")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("no CUDA device here: give --device cpu to run the script on the CPU")
    start = time.perf_counter()
    print(machine_line())
    if device.type == "cuda":
        print(f"device: {torch.cuda.get_device_name(device)}, torch CUDA {torch.version.cuda}")

    print(f"\n1. The paper's reward round ({args.queries} queries, 3 x 300 x 3, batch 32): s/epoch")
    on_device = reward_epoch_seconds(device, args.queries, args.epochs)
    # One epoch, no warm-up, on the CPU: a K = 16 epoch there takes minutes on one core.
    on_cpu = (
        reward_epoch_seconds(torch.device("cpu"), args.queries, 1, warm_up=False) if device.type != "cpu" else on_device
    )
    for name in ROUND_VARIANTS:
        print(
            f"  {name:<14} {device.type}: {on_device[name]:7.3f} s   cpu: {on_cpu[name]:7.3f} s   "
            f"cpu / {device.type}: {on_cpu[name] / on_device[name]:6.1f}x"
        )

    sizes = f"the {args.preset} preset's sizes" if args.preset else "the paper's sizes"
    print(f"\n2. The recipe at {sizes}, {args.frames} steps on {device}: env steps/s (wall s)")
    for method in args.methods:
        for mode in args.modes:
            fps, wall = recipe_steps_per_second(device, method, mode, args.frames, args.every, args.preset)
            hours = 2_000_000 / fps / 3600
            print(f"  {method:<9} {mode:<11} {fps:8.1f} steps/s ({wall:6.0f} s; 2M steps: {hours:5.1f} h)", flush=True)

    print(
        f"\n3. The short run ({args.cpu_frames} steps, method={args.ratio_method}, eager): {device.type} against the CPU"
    )
    fast, _ = recipe_steps_per_second(device, args.ratio_method, "eager", args.cpu_frames, args.every, args.preset)
    slow, _ = recipe_steps_per_second(
        torch.device("cpu"), args.ratio_method, "eager", args.cpu_frames, args.every, args.preset
    )
    print(f"  {device.type}: {fast:.1f} steps/s, cpu: {slow:.1f} steps/s, {device.type} / cpu: {fast / slow:.1f}x")
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
