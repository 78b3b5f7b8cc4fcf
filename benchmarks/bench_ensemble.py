#!/usr/bin/env python
"""Vectorised reward ensemble vs a Python loop over its members (the B-Pref way).

Times, on the paper's reward model (3 members, 3 hidden layers of 300, LeakyReLU,
tanh output) with walker-walk sizes (obs 24, act 6):

1. one forward+backward of the plain preference loss (BCE of the return
   difference, Bradley–Terry) on 32 pairs x 2 segments x 50 steps:
   ``RewardModelEnsemble`` (vmap over stacked parameters) against the same
   three members as independent ``nn.Sequential`` MLPs
   (``ensemble.member_module(i)``, same weights) run in a Python loop;
2. one B-Pref reward epoch (700 queries, minibatches of 32, AdamW step):
   B-Pref's loop (each member its own shuffle, one forward per segment),
   the vectorised ensemble on raw tensors, and the library's own path
   (``PreferenceBuffer`` + ``AnnotatedPreferenceLoss`` with both coefficients 0
   + ``train_reward_model``, one epoch);
3. forward-only inference on one transition (acting / env-step relabelling),
   where per-call overhead rather than arithmetic dominates;
4. raw matmuls with output width 300 vs 304 (the ensemble pads hidden widths
   to a multiple of 16 at compute time; see ``reward/ensemble.py``), and the
   ensemble with that padding switched off (``ensemble._PAD_TO = 1``, a
   benchmark-only toggle of a private constant: same function, same weights).

Variants are always timed interleaved (A, B, C, A, B, C, ... with the order
rotated every round) and summarised by medians; ratios are medians of the
per-round ratios, so slow drifts in machine load cancel.

Usage::

    python benchmarks/bench_ensemble.py [--threads N] [--quick] [--rounds R]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

import torchrl_annopref.reward.ensemble as ensemble_module
from benchmarks._common import (
    interleaved,
    machine_line,
    max_relative_weight_grad_difference,
    ratio_line,
    summary,
)
from torchrl_annopref import (
    AnnotatedPreferenceLoss,
    PreferenceBuffer,
    RewardModelEnsemble,
    make_reward_optimizer,
    train_reward_model,
)

OBS_DIM, ACT_DIM = 24, 6  # DMC walker-walk


# -- timing helpers --------------------------------------------------------------
# -- the models -----------------------------------------------------------------
def make_data(n_pairs: int, T: int, generator: torch.Generator):
    obs = torch.randn(n_pairs, 2, T, OBS_DIM, generator=generator)
    act = torch.rand(n_pairs, 2, T, ACT_DIM, generator=generator) * 2 - 1
    pref = torch.randint(0, 2, (n_pairs,), generator=generator).float()
    return obs, act, pref


def vectorised_loss(ens: RewardModelEnsemble, obs, act, pref) -> torch.Tensor:
    returns = ens.member_rewards(obs, act).sum(-1)  # [E, N, 2]
    logits = returns[..., 1] - returns[..., 0]
    return F.binary_cross_entropy_with_logits(logits, pref.expand_as(logits))


def loop_loss(members, x, pref) -> torch.Tensor:
    """One forward per member over both segments ([N, 2, T, D] at once)."""
    loss = 0.0
    for member in members:
        returns = member(x).squeeze(-1).sum(-1)  # [N, 2]
        loss = loss + F.binary_cross_entropy_with_logits(returns[:, 1] - returns[:, 0], pref)
    return loss / len(members)


def bpref_loop_loss(members, x0s, x1s, prefs) -> torch.Tensor:
    """B-Pref's reward loss: per member its own minibatch, one forward per segment, losses summed."""
    loss = 0.0
    for member, x0, x1, pref in zip(members, x0s, x1s, prefs):
        r0 = member(x0).squeeze(-1).sum(-1)
        r1 = member(x1).squeeze(-1).sum(-1)
        loss = loss + F.binary_cross_entropy_with_logits(r1 - r0, pref)
    return loss


def check_same_model(ens, members, obs, act, pref) -> None:
    """The loop copies and the ensemble compute the same loss and gradients."""
    x = torch.cat([obs, act], -1)
    ens.zero_grad(set_to_none=True)
    lv = vectorised_loss(ens, obs, act, pref)
    lv.backward()
    for m in members:
        m.zero_grad(set_to_none=True)
    ll = loop_loss(members, x, pref)
    ll.backward()
    err = max_relative_weight_grad_difference(ens, members)
    print(f"check: loss vectorised {lv.item():.6f} vs loop {ll.item():.6f}; max rel. weight-grad diff {err:.1e}")
    assert abs(lv.item() - ll.item()) < 1e-4 * max(1.0, abs(ll.item())) and err < 1e-3


# -- sections ---------------------------------------------------------------------
def bench_iteration(ens, members, rounds, n_pairs, T, generator):
    print(f"\n[1] forward+backward of the preference loss, {n_pairs} pairs x 2 segments x {T} steps")
    obs, act, pref = make_data(n_pairs, T, generator)
    x = torch.cat([obs, act], -1)
    x0, x1 = x[:, 0].contiguous(), x[:, 1].contiguous()
    check_same_model(ens, members, obs, act, pref)

    def vec():
        ens.zero_grad(set_to_none=True)
        vectorised_loss(ens, obs, act, pref).backward()

    def vec_nopad():
        ensemble_module._PAD_TO = 1
        try:
            vec()
        finally:
            ensemble_module._PAD_TO = 16

    def loop():
        for m in members:
            m.zero_grad(set_to_none=True)
        loop_loss(members, x, pref).backward()

    def loop_bpref():
        for m in members:
            m.zero_grad(set_to_none=True)
        n = len(members)
        bpref_loop_loss(members, [x0] * n, [x1] * n, [pref] * n).backward()

    times = interleaved(
        {
            "vectorised": vec,
            "vectorised, no padding": vec_nopad,
            "loop (1 fwd/member)": loop,
            "loop B-Pref (1 fwd/segment)": loop_bpref,
        },
        rounds,
    )
    summary(times)
    ratio_line(times, "ratio loop / vectorised", "loop (1 fwd/member)", "vectorised")
    ratio_line(times, "ratio loop B-Pref / vectorised", "loop B-Pref (1 fwd/segment)", "vectorised")
    ratio_line(times, "ratio vectorised no padding / padded", "vectorised, no padding", "vectorised")
    with FlopCounterMode(display=False) as counter:
        vec()
    flops = counter.get_total_flops()
    print(
        f"  (FlopCounterMode: {flops / 1e9:.1f} GFLOP of matmuls per vectorised iteration, so it runs at "
        f"~{flops / statistics.median(times['vectorised']) / 1e9:.0f} GFLOP/s)"
    )


def bench_epoch(ens, members, rounds, n_queries, batch_size, T, generator):
    print(f"\n[2] one B-Pref reward epoch: {n_queries} queries, minibatch {batch_size}, AdamW step each")
    obs, act, pref = make_data(n_queries, T, generator)
    x = torch.cat([obs, act], -1)
    x0, x1 = x[:, 0].contiguous(), x[:, 1].contiguous()
    opt_vec = torch.optim.AdamW(ens.parameters(), lr=5e-4, betas=(0.9, 0.9), weight_decay=0.05)
    opt_loop = torch.optim.AdamW(
        [p for m in members for p in m.parameters()], lr=5e-4, betas=(0.9, 0.9), weight_decay=0.05
    )
    # The library's path: a separate ensemble with the same weights, so the
    # three variants do not share optimiser state or parameters.
    lib_ens = RewardModelEnsemble(OBS_DIM, ACT_DIM, seed=0)
    lib_ens.load_state_dict(ens.state_dict())
    lib_loss = AnnotatedPreferenceLoss(lib_ens, annotation_coef=0.0, structural_coef=0.0)
    lib_opt = make_reward_optimizer(lib_loss)
    queries = TensorDict(
        {"preference": pref, "annotated": torch.zeros(n_queries, dtype=torch.bool)}, batch_size=[n_queries]
    )
    for i, seg in enumerate(("segment_0", "segment_1")):
        queries[seg, "observation"] = obs[:, i]
        queries[seg, "action"] = act[:, i]
        queries[seg, "explanation"] = torch.zeros(n_queries, T, dtype=torch.bool)
    buffer = PreferenceBuffer(n_queries)
    buffer.extend(queries)

    def epoch_bpref_loop():
        n = len(members)
        perms = [torch.randperm(n_queries, generator=generator) for _ in range(n)]
        for start in range(0, n_queries, batch_size):
            idx = [p[start : start + batch_size] for p in perms]
            opt_loop.zero_grad(set_to_none=True)
            bpref_loop_loss(members, [x0[i] for i in idx], [x1[i] for i in idx], [pref[i] for i in idx]).backward()
            opt_loop.step()

    def epoch_vec():
        perm = torch.randperm(n_queries, generator=generator)
        for start in range(0, n_queries, batch_size):
            idx = perm[start : start + batch_size]
            opt_vec.zero_grad(set_to_none=True)
            vectorised_loss(ens, obs[idx], act[idx], pref[idx]).backward()
            opt_vec.step()

    def epoch_library():
        train_reward_model(lib_loss, buffer, lib_opt, batch_size=batch_size, max_epochs=1, generator=generator)

    times = interleaved(
        {
            "B-Pref loop": epoch_bpref_loop,
            "vectorised (tensors)": epoch_vec,
            "library (train_reward_model)": epoch_library,
        },
        rounds,
        warm={"B-Pref loop", "vectorised (tensors)", "library (train_reward_model)"},  # section [1] warmed them
    )
    summary(times, 1.0, "s")
    ratio_line(times, "ratio B-Pref loop / vectorised", "B-Pref loop", "vectorised (tensors)")
    ratio_line(times, "ratio B-Pref loop / library", "B-Pref loop", "library (train_reward_model)")
    ratio_line(times, "ratio library / vectorised (overhead)", "library (train_reward_model)", "vectorised (tensors)")


def bench_small_batch(ens, members, rounds, generator):
    print("\n[3] forward only, no grad, one transition (acting / per-step relabelling)")
    obs, act, _ = make_data(1, 1, generator)
    obs, act = obs[:, 0, 0], act[:, 0, 0]  # [1, obs_dim], [1, act_dim]

    def vec():
        with torch.no_grad():
            ens.member_rewards(obs, act)

    def loop():
        with torch.no_grad():
            x = torch.cat([obs, act], -1)
            torch.stack([m(x) for m in members])

    times = interleaved({"vectorised": vec, "loop": loop}, rounds, target_s=0.05)
    summary(times, 1e6, "us")
    ratio_line(times, "ratio vectorised / loop (slowdown)", "vectorised", "loop")


def _padding_calls(rows, g):
    """The timed calls of bench_padding for N = rows, each closing over its own inputs."""
    h = torch.randn(rows, 300, generator=g)
    h304 = torch.randn(rows, 304, generator=g)
    w300, w304 = torch.randn(300, 300, generator=g), torch.randn(300, 304, generator=g)
    w304sq = torch.randn(304, 304, generator=g)
    b300, b304 = torch.randn(300, generator=g), torch.randn(304, generator=g)
    hb, wb300 = torch.randn(3, rows, 300, generator=g), torch.randn(3, 300, 300, generator=g)
    hb304, wb304 = torch.randn(3, rows, 304, generator=g), torch.randn(3, 304, 304, generator=g)
    gb300, gb304 = torch.randn(3, rows, 300, generator=g), torch.randn(3, rows, 304, generator=g)
    return {
        "addmm [N,300]x[300,300]": lambda: torch.addmm(b300, h, w300),
        "addmm [N,300]x[300,304]": lambda: torch.addmm(b304, h, w304),
        "addmm [N,304]x[304,304]": lambda: torch.addmm(b304, h304, w304sq),
        "bmm [3,N,300]x[3,300,300]": lambda: torch.bmm(hb, wb300),
        "bmm [3,N,304]x[3,304,304]": lambda: torch.bmm(hb304, wb304),
        "3x mm [N,304]x[304,304]": lambda: [torch.mm(hb304[m], wb304[m]) for m in range(3)],
        "wgrad bmm [3,300,N]x[3,N,300]": lambda: torch.bmm(hb.transpose(1, 2), gb300),
        "wgrad bmm [3,304,N]x[3,N,304]": lambda: torch.bmm(hb304.transpose(1, 2), gb304),
    }


def bench_padding(rounds, rows_list, quick):
    print("\n[4] raw matmuls: output width 300 vs 304 (the ensemble pads hidden widths to a multiple of 16),")
    print("    and one bmm over the 3 members (what vmap runs) vs 3 separate mm (what the loop runs)")
    g = torch.Generator().manual_seed(0)
    for rows in rows_list:
        fns = _padding_calls(rows, g)
        print(f"  N = {rows}")
        times = interleaved(fns, rounds, target_s=0.05 if quick else 0.1)
        summary(times)
        for label, num, den in (
            ("ratio addmm 300-wide / 304-wide output", "addmm [N,300]x[300,300]", "addmm [N,300]x[300,304]"),
            ("ratio bmm 300 / bmm 304", "bmm [3,N,300]x[3,300,300]", "bmm [3,N,304]x[3,304,304]"),
            ("ratio wgrad 300 / wgrad 304", "wgrad bmm [3,300,N]x[3,N,300]", "wgrad bmm [3,304,N]x[3,N,304]"),
            ("ratio one bmm / 3 separate mm (same shapes)", "bmm [3,N,304]x[3,304,304]", "3x mm [N,304]x[304,304]"),
        ):
            ratio_line(times, label, num, den, 4)
        print("    (per useful FLOP the 304-wide calls do 1.3% / 2.7% more arithmetic than the 300-wide ones)")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="fewer rounds, a smaller epoch")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds per section")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    rounds = args.rounds or (3 if args.quick else 7)
    print(machine_line())
    print(f"mode: {'quick' if args.quick else 'default'}, {rounds} interleaved rounds per section")
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)

    ens = RewardModelEnsemble(OBS_DIM, ACT_DIM, num_members=3, num_cells=300, depth=3, seed=args.seed)
    members = [ens.member_module(i) for i in range(ens.num_members)]
    print(
        f"model: {ens.num_members} members, cells {ens.num_cells}, {ens.activation} / "
        f"{ens.output_activation}, input {OBS_DIM}+{ACT_DIM} (walker-walk)"
    )

    t0 = time.perf_counter()
    bench_iteration(ens, members, rounds, 32, 50, generator)
    bench_epoch(ens, members, 2 if args.quick else 3, 140 if args.quick else 700, 32, 50, generator)
    bench_small_batch(ens, members, rounds, generator)
    bench_padding(rounds, [3200] if args.quick else [3200, 51200], args.quick)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}; total wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
