#!/usr/bin/env python
"""Cost of one annotated reward batch (AnnotatedPreferenceLoss, forward+backward).

On the paper's reward model (3 members, 3x300, LeakyReLU, tanh output) and
walker-walk sizes (obs 24, act 6), one batch of 32 pairs x 2 segments x 50
steps, every pair annotated, SmoothGrad with K=16 samples at noise 0.01:

- ours: ``AnnotatedPreferenceLoss`` (analytic input gradient through the
  vmapped ensemble, trained through with first-order backward), against the
  plain PEBBLE batch (both coefficients 0), against K=1 and
  ``saliency="gradient"``;
- a naive reference: the same loss with the saliency taken by autograd,
  ``torch.autograd.grad(..., create_graph=True)`` and double backward, through
  per-member ``nn.Sequential`` copies (``ensemble.member_module(i)``) in a
  Python loop (the K noisy copies batched, as one would with captum's
  NoiseTunnel); checked to give the same loss and gradients;
- FLOPs of the annotated batch counted with
  ``torch.utils.flop_counter.FlopCounterMode`` and the achieved rate compared
  with a 4096x4096 float32 matmul timed in the same rounds;
- a ``torch.profiler`` breakdown of one annotated batch: matmul vs
  elementwise vs memory traffic;
- a lead, not a library feature: the same batch as ``--chunks`` equal chunks
  of pairs with gradient accumulation (same gradient up to the noise draws),
  which keeps every intermediate small enough for the allocator to reuse;
- ``--allocator-compare P``: only the main variant, in alternating child
  processes with glibc's default malloc settings and with freed memory kept
  for reuse (``MALLOC_MMAP_MAX_=0``), page faults and system time counted.

All variants are timed interleaved (order rotated every round) and summarised
by medians; ratios are medians of per-round ratios.

Usage::

    python benchmarks/bench_annotated_loss.py [--threads N] [--quick] [--rounds R]
        [--pairs N] [--samples K] [--chunks C] [--pad-variant] [--compile] [--no-profile]
    python benchmarks/bench_annotated_loss.py --allocator-compare P [--threads N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
import torch.nn.functional as F
from tensordict import TensorDict

import torchrl_annopref.reward.ensemble as ensemble_module
from benchmarks._common import (
    interleaved,
    machine_line,
    max_relative_weight_grad_difference,
    ratio_line,
    summary,
)
from benchmarks._op_breakdown import count_flops, profile_breakdown
from torchrl_annopref import AnnotatedPreferenceLoss, RewardModelEnsemble

OBS_DIM, ACT_DIM, T = 24, 6, 50  # DMC walker-walk, the paper's segment length
ALPHA1, ALPHA2, NOISE, SMOOTHING = 0.25, 0.1, 0.01, 0.1  # the loss's defaults (the paper's)


# -- data and losses ---------------------------------------------------------------
def make_batch(n_pairs: int, seed: int, mark_fraction: float = 0.1) -> TensorDict:
    """A PreferenceBuffer-shaped batch: every pair annotated, ~10% of steps marked."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "preference": torch.randint(0, 2, (n_pairs,), generator=g).float(),
            "annotated": torch.ones(n_pairs, dtype=torch.bool),
        },
        batch_size=[n_pairs],
    )
    for seg in ("segment_0", "segment_1"):
        td[seg, "observation"] = torch.randn(n_pairs, T, OBS_DIM, generator=g)
        td[seg, "action"] = torch.rand(n_pairs, T, ACT_DIM, generator=g) * 2 - 1
        td[seg, "explanation"] = torch.rand(n_pairs, T, generator=g) < mark_fraction
    return td


def ours_total(loss_module: AnnotatedPreferenceLoss, batch: TensorDict) -> torch.Tensor:
    out = loss_module(batch)
    return out["loss_preference"] + out["loss_annotation"] + out["loss_structural"]


def _pair(batch, leaf):
    return torch.stack([batch["segment_0", leaf], batch["segment_1", leaf]], dim=1)


def naive_total(members, batch, *, saliency: str, samples: int, generator: torch.Generator | None) -> torch.Tensor:
    """The same L_total, saliency by autograd with create_graph=True on nn.Sequential copies.

    Noise is drawn exactly as ``smoothgrad_saliency`` draws it (same shape,
    same generator), so with equally seeded generators the two losses agree.
    """
    x = torch.cat([_pair(batch, "observation"), _pair(batch, "action")], dim=-1)  # [N, 2, T, D]
    pref = batch["preference"]
    index = batch["annotated"].nonzero().squeeze(-1)
    xa = x[index]
    target = _pair(batch, "explanation")[index].float() * (1 - SMOOTHING) + SMOOTHING / 2
    if saliency == "smoothgrad":
        scale = NOISE * xa.std(dim=-2, keepdim=True, correction=0)
        eps = torch.randn((samples, *xa.shape), generator=generator, dtype=xa.dtype)
        xin = xa + eps * scale
    else:
        xin = xa.unsqueeze(0)
    xin = xin.detach().requires_grad_(True)
    total = 0.0
    for member in members:
        returns = member(x).squeeze(-1).sum(-1)  # [N, 2]
        loss_pref = F.binary_cross_entropy_with_logits(returns[:, 1] - returns[:, 0], pref)
        (grad,) = torch.autograd.grad(member(xin).sum(), xin, create_graph=True)
        xi = grad.mean(0).abs().sum(-1)  # [Na, 2, T]
        loss_ann = ALPHA1 * F.binary_cross_entropy_with_logits(xi, target, reduction="none").sum(-1).mean()
        loss_struct = ALPHA2 * xi.sum(-1).mean()
        total = total + loss_pref + loss_ann + loss_struct
    return total / len(members)


def check_against_naive(ens, members, batch, samples: int) -> None:
    """Ours and the naive double-backward reference: same loss, same gradients."""
    ours = AnnotatedPreferenceLoss(ens, smoothgrad_samples=samples, generator=torch.Generator().manual_seed(123))
    ens.zero_grad(set_to_none=True)
    lo = ours_total(ours, batch)
    lo.backward()
    for m in members:
        m.zero_grad(set_to_none=True)
    ln = naive_total(
        members, batch, saliency="smoothgrad", samples=samples, generator=torch.Generator().manual_seed(123)
    )
    ln.backward()
    err = max_relative_weight_grad_difference(ens, members)
    print(
        f"check (K={samples}): L_total ours {lo.item():.6f} vs naive {ln.item():.6f}; "
        f"max rel. weight-grad diff {err:.1e}"
    )
    if not (abs(lo.item() - ln.item()) < 1e-4 * max(1.0, abs(ln.item())) and err < 1e-3):
        raise SystemExit("ours and the naive reference disagree: the comparison would be meaningless")


# -- the timed variants ----------------------------------------------------------
def variant_names(K: int, chunks: int) -> tuple[str, str, str]:
    """The names of the main variant, of its naive reference and of its chunked form, as :func:`make_steps` keys
    them."""
    return f"ours K={K}", f"naive K={K} (double backward)", f"ours K={K}, {chunks} chunks (grad. accum.)"


def make_steps(ens, members, batch, K, gen, chunks):
    """The timed variants, each a zero-arg forward+backward of one batch."""
    main_name, naive_name, chunk_name = variant_names(K, chunks)
    losses = {
        main_name: AnnotatedPreferenceLoss(ens, smoothgrad_samples=K, generator=gen),
        "plain (coefs 0)": AnnotatedPreferenceLoss(ens, annotation_coef=0.0, structural_coef=0.0),
        "ours K=1": AnnotatedPreferenceLoss(ens, smoothgrad_samples=1, generator=gen),
        "ours gradient": AnnotatedPreferenceLoss(ens, saliency="gradient"),
    }

    def ours_step(loss_module, n_chunks=1):
        def step():
            ens.zero_grad(set_to_none=True)
            if n_chunks == 1:
                ours_total(loss_module, batch).backward()
                return
            # Gradient accumulation over equal chunks of pairs: the same gradient
            # as the whole batch (every term is a mean over pairs), other noise draws.
            for part in batch.chunk(n_chunks):
                (ours_total(loss_module, part) * (part.shape[0] / batch.shape[0])).backward()

        return step

    def naive_step(saliency, samples):
        def step():
            for m in members:
                m.zero_grad(set_to_none=True)
            naive_total(members, batch, saliency=saliency, samples=samples, generator=gen).backward()

        return step

    steps = {name: ours_step(loss) for name, loss in losses.items()}
    if chunks > 1:
        steps[chunk_name] = ours_step(losses[main_name], chunks)
    steps[naive_name] = naive_step("smoothgrad", K)
    steps["naive gradient (double backward)"] = naive_step("gradient", 1)
    return steps, losses


def saliency_agreement(ens, batch, K: int, seed: int) -> None:
    """How far SmoothGrad (K samples, noise 0.01) is from the plain gradient and from K=1, per step."""
    from torchrl_annopref.saliency import gradient_saliency, smoothgrad_saliency

    obs, act = _pair(batch, "observation"), _pair(batch, "action")
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        xi_k = smoothgrad_saliency(ens, obs, act, samples=K, noise=NOISE, generator=g)
        xi_1 = smoothgrad_saliency(ens, obs, act, samples=1, noise=NOISE, generator=g)
        xi_g = gradient_saliency(ens, obs, act)

    def compare(a, b):
        rel = float((a - b).abs().sum() / b.abs().sum())
        corr = float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])
        return f"relative L1 difference {rel:.4f}, correlation {corr:.5f}"

    print(f"\n[saliency] untrained ensemble (seeded init), noise {NOISE}, per-step xi over the batch:")
    print(f"  SmoothGrad K={K} vs plain gradient: {compare(xi_k, xi_g)}")
    print(f"  SmoothGrad K=1 vs K={K}:           {compare(xi_1, xi_k)}")


# -- allocator comparison (opt-in, separate processes) ------------------------------
# glibc serves allocations above its mmap threshold (at most 32 MB) with fresh
# mmap()s, so every large intermediate of a batch is page-faulted in again and
# zeroed by the kernel. These settings keep freed memory in the heap for reuse
# instead (the process keeps its peak memory). Read at process start, hence the
# alternating child processes.
TUNED_MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}


def child_measure(n_pairs: int, K: int, seed: int, timed: int = 2) -> None:
    """Child process: warm-up + ``timed`` batches of ours, then one 4096^2 matmul; prints one JSON line."""
    import json
    import resource

    ens = RewardModelEnsemble(OBS_DIM, ACT_DIM, num_members=3, num_cells=300, depth=3, seed=seed)
    batch = make_batch(n_pairs, seed + 1)
    loss = AnnotatedPreferenceLoss(ens, smoothgrad_samples=K, generator=torch.Generator().manual_seed(seed + 2))

    def step():
        ens.zero_grad(set_to_none=True)
        ours_total(loss, batch).backward()

    step()  # warm-up: the first batch faults the memory in either way
    rows = []
    for _ in range(timed):
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        step()
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        rows.append(
            {
                "wall": wall,
                "user": r1.ru_utime - r0.ru_utime,
                "sys": r1.ru_stime - r0.ru_stime,
                "faults": r1.ru_minflt - r0.ru_minflt,
            }
        )
    a, b = torch.randn(4096, 4096), torch.randn(4096, 4096)
    torch.mm(a, b)
    t0 = time.perf_counter()
    torch.mm(a, b)
    mm = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"batches": rows, "matmul": mm, "maxrss_mb": peak_mb}))


def allocator_compare(n_procs: int, n_pairs: int, K: int, seed: int, threads: int | None, flops: float) -> None:
    import json
    import subprocess
    import sys

    print(f"\n[allocator] {n_procs} child processes per setting, alternating; each: warm-up + 2 batches of ours K={K}")
    print(f"  tuned = {' '.join(f'{k}={v}' for k, v in TUNED_MALLOC_ENV.items())}")
    results = {"default": [], "tuned": []}
    for i in range(n_procs):
        for label in ("default", "tuned") if i % 2 == 0 else ("tuned", "default"):
            env = {k: v for k, v in os.environ.items() if k not in TUNED_MALLOC_ENV}
            if label == "tuned":
                env.update(TUNED_MALLOC_ENV)
            cmd = [
                sys.executable,
                os.path.abspath(__file__),
                "--child",
                "--pairs",
                str(n_pairs),
                "--samples",
                str(K),
                "--seed",
                str(seed),
            ]
            if threads is not None:
                cmd += ["--threads", str(threads)]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            results[label].append(json.loads(done.stdout.strip().splitlines()[-1]))
    mm_flops = 2 * 4096**3
    for label, runs in results.items():
        batches = [b for r in runs for b in r["batches"]]
        wall = statistics.median(b["wall"] for b in batches)
        share = statistics.median((flops / b["wall"]) / (mm_flops / r["matmul"]) for r in runs for b in r["batches"])
        print(
            f"  {label:<8} wall median {wall:6.2f} s; user {statistics.median(b['user'] for b in batches):.2f} s, "
            f"sys {statistics.median(b['sys'] for b in batches):.2f} s, minor faults "
            f"{statistics.median(b['faults'] for b in batches):,.0f} per batch; {flops / wall / 1e9:.1f} GFLOP/s "
            f"= {100 * share:.0f}% of the matmul rate; peak RSS {max(r['maxrss_mb'] for r in runs):,.0f} MB"
        )
    per_pair = [
        statistics.median(b["wall"] for b in d["batches"]) / statistics.median(b["wall"] for b in t["batches"])
        for d, t in zip(results["default"], results["tuned"])
    ]
    print(f"  ratio default / tuned (median over process pairs): {statistics.median(per_pair):.2f}x")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="8 pairs, 2 rounds")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 3, quick 2)")
    parser.add_argument("--pairs", type=int, default=None, help="pairs per batch (default 32, quick 8)")
    parser.add_argument("--samples", type=int, default=16, help="SmoothGrad samples K of the main variant")
    parser.add_argument("--chunks", type=int, default=8, help="chunks of the chunked variant (1: no such variant)")
    parser.add_argument("--pad-variant", action="store_true", help="also time ours with the width padding off")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of our loss (slow to compile)")
    parser.add_argument("--no-profile", action="store_true")
    parser.add_argument(
        "--allocator-compare",
        type=int,
        default=0,
        metavar="P",
        help="only compare glibc malloc settings, P child processes per setting",
    )
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def batch_flops(ens, members, gen, n_pairs: int, K: int, seed: int) -> tuple[dict[str, float], float]:
    """Matmul FLOPs of one batch of each variant, printed; returns them and the main variant's without the width
    padding (its useful work)."""
    main_name, naive_name, _ = variant_names(K, 1)
    # FLOPs are exactly linear in the number of pairs (every matmul has
    # pairs x 2 x T (x K) rows and fixed weight shapes): count on 2 pairs, scale.
    small_pairs = 2
    small_fns, _ = make_steps(ens, members, make_batch(small_pairs, seed + 3), K, gen, 1)
    scale = n_pairs / small_pairs
    flops = {}
    counted = (
        main_name,
        "plain (coefs 0)",
        "ours K=1",
        "ours gradient",
        naive_name,
        "naive gradient (double backward)",
    )
    for name in counted:
        flops[name], by_op = count_flops(small_fns[name])
        flops[name] *= scale
        if name == main_name:
            main_by_op = {k: v * scale for k, v in by_op.items()}
    ensemble_module._PAD_TO = 1
    try:
        flops_useful = count_flops(small_fns[main_name])[0] * scale
    finally:
        ensemble_module._PAD_TO = 16
    print("\nFLOPs (FlopCounterMode, matmuls only) of one batch:")
    ops = ", ".join(f"{k} {v / 1e9:.1f}" for k, v in main_by_op.items())
    print(
        f"  {main_name}: {flops[main_name] / 1e9:.1f} GFLOP as executed ({ops}); "
        f"{flops_useful / 1e9:.1f} GFLOP without the width padding (useful work)"
    )
    for name, f in flops.items():
        if name != main_name:
            print(f"  {name}: {f / 1e9:.2f} GFLOP")
    return flops, flops_useful


def add_variants(fns, losses, ens, batch, K: int, *, pad_variant: bool, compile_loss: bool) -> None:
    """Adds the 4096x4096 matmul (the rate to compare with) and the opt-in variants to the timed ``fns``."""
    main_name = variant_names(K, 1)[0]
    a = torch.randn(4096, 4096)
    b = torch.randn(4096, 4096)
    fns["matmul 4096x4096 fp32"] = lambda: torch.mm(a, b)
    if pad_variant:

        def nopad():
            ensemble_module._PAD_TO = 1
            try:
                fns[main_name]()
            finally:
                ensemble_module._PAD_TO = 16

        fns[f"{main_name}, no width padding"] = nopad
    if compile_loss:
        compiled = torch.compile(ours_total)
        main_loss = losses[main_name]

        def compiled_step():
            ens.zero_grad(set_to_none=True)
            compiled(main_loss, batch).backward()

        t0 = time.perf_counter()
        compiled_step()
        print(f"torch.compile: first call (compilation) {time.perf_counter() - t0:.1f} s")
        fns[f"{main_name}, torch.compile"] = compiled_step


def print_ratios(times: dict, K: int, chunks: int, *, pad_variant: bool, compiled: bool) -> None:
    main_name, naive_name, chunk_name = variant_names(K, chunks)
    print("\nratios (median of per-round ratios):")
    ratio_line(times, f"{main_name} / plain batch", main_name, "plain (coefs 0)", fmt=".1f")
    ratio_line(times, f"naive K={K} / {main_name}", naive_name, main_name)
    ratio_line(times, "naive gradient / ours gradient", "naive gradient (double backward)", "ours gradient")
    ratio_line(times, f"{main_name} / ours K=1", main_name, "ours K=1", fmt=".1f")
    ratio_line(times, "ours K=1 / plain batch", "ours K=1", "plain (coefs 0)", fmt=".1f")
    ratio_line(times, "ours gradient / plain batch", "ours gradient", "plain (coefs 0)", fmt=".1f")
    if chunks > 1:
        ratio_line(times, f"{main_name} whole batch / {chunks} chunks", main_name, chunk_name)
    if pad_variant:
        ratio_line(times, f"{main_name} no padding / padded", f"{main_name}, no width padding", main_name)
    if compiled:
        ratio_line(times, f"{main_name} eager / torch.compile", main_name, f"{main_name}, torch.compile")


def print_rates(times: dict, flops: dict, flops_useful: float, K: int, chunks: int) -> None:
    """The achieved arithmetic rates, against the 4096x4096 matmul's in the same rounds."""
    main_name, naive_name, chunk_name = variant_names(K, chunks)
    flops_main = flops[main_name]
    mm_flops = 2 * 4096**3
    mm_times = times["matmul 4096x4096 fp32"]
    mm_rate = statistics.median(mm_flops / t for t in mm_times) / 1e9
    print(f"\nachieved arithmetic rate (4096^2 fp32 matmul in the same rounds: {mm_rate:.1f} GFLOP/s), goal >= 60%:")
    for name in [main_name] + ([chunk_name] if chunks > 1 else []):
        rate = statistics.median(flops_main / t for t in times[name]) / 1e9
        share = statistics.median((flops_main / t) / (mm_flops / tm) for t, tm in zip(times[name], mm_times))
        print(
            f"  {name}: {rate:.1f} GFLOP/s as executed = {100 * share:.0f}% of the matmul rate "
            f"({100 * share * flops_useful / flops_main:.0f}% counting only unpadded, useful FLOPs)"
        )
    naive_rate = statistics.median(flops[naive_name] / t for t in times[naive_name]) / 1e9
    print(f"  {naive_name}: {naive_rate:.1f} GFLOP/s on {flops[naive_name] / 1e9:.1f} GFLOP")


def main():
    args = parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.child:
        child_measure(args.pairs or 32, args.samples, args.seed)
        return
    rounds = args.rounds or (2 if args.quick else 3)
    n_pairs = args.pairs or (8 if args.quick else 32)
    K = args.samples
    chunks = min(args.chunks, n_pairs)
    print(machine_line())
    print(
        f"mode: {'quick' if args.quick else 'default'}; {n_pairs} pairs x 2 x {T} steps, all annotated, "
        f"SmoothGrad K={K} noise {NOISE}; {rounds} interleaved rounds"
    )
    torch.manual_seed(args.seed)
    t_start = time.perf_counter()

    ens = RewardModelEnsemble(OBS_DIM, ACT_DIM, num_members=3, num_cells=300, depth=3, seed=args.seed)
    members = [ens.member_module(i) for i in range(ens.num_members)]
    batch = make_batch(n_pairs, args.seed + 1)
    gen = torch.Generator().manual_seed(args.seed + 2)
    fns, losses = make_steps(ens, members, batch, K, gen, chunks)
    main_name, naive_name, chunk_name = variant_names(K, chunks)

    # Correctness first (it also warms up both heavy variants).
    if not args.allocator_compare:
        check_against_naive(ens, members, batch, K)
    flops, flops_useful = batch_flops(ens, members, gen, n_pairs, K, args.seed)
    if args.allocator_compare:
        allocator_compare(args.allocator_compare, n_pairs, K, args.seed, args.threads, flops[main_name])
        return
    add_variants(fns, losses, ens, batch, K, pad_variant=args.pad_variant, compile_loss=args.compile)

    print("\ntimes per batch (forward+backward):")
    # The chunked variant runs the same code as the main one, already warm.
    times = interleaved(fns, rounds, warm={main_name, naive_name, chunk_name})
    summary(times)
    print_ratios(times, K, chunks, pad_variant=args.pad_variant, compiled=args.compile)
    print_rates(times, flops, flops_useful, K, chunks)

    saliency_agreement(ens, batch, K, args.seed + 4)
    if not args.no_profile:
        profile_breakdown(fns[main_name], main_name)
        if chunks > 1:
            profile_breakdown(fns[chunk_name], chunk_name, top=0)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}; total wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
