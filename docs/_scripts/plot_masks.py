"""Draws docs/img/explanation_masks.png: how the ground-truth oracle turns a pair into marks.

Run from the repository root:  python docs/_scripts/plot_masks.py
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from tensordict import TensorDict

from torchrl_annopref.teachers import GroundTruthOracle, MarkRestrictions, ScriptedTeacher

T = 50


def example_pair() -> TensorDict:
    """One pair of smooth, bumpy true-reward curves (a walker that speeds up and stumbles)."""
    t = torch.arange(T, dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    r0 = 0.45 + 0.15 * torch.sin(t / 5) - 0.35 * torch.exp(-((t - 32) ** 2) / 8) + 0.03 * torch.randn(T, generator=g)
    r1 = 0.55 + 0.1 * torch.sin(t / 7 + 1) + 0.3 * torch.exp(-((t - 12) ** 2) / 10) + 0.03 * torch.randn(T, generator=g)
    return TensorDict(
        {
            "segment_0": {"env_reward": r0[None], "observation": torch.zeros(1, T, 1)},
            "segment_1": {"env_reward": r1[None], "observation": torch.zeros(1, T, 1)},
        },
        batch_size=[1],
    )


def main(out: Path) -> None:
    pair = ScriptedTeacher.from_preset("oracle")(example_pair())
    r = torch.cat([pair["segment_0", "env_reward"], pair["segment_1", "env_reward"]])
    scores = GroundTruthOracle().step_scores(pair)[:, 0]  # [2, T]
    variants = [
        ("top 10% of steps (k = 5)", MarkRestrictions(fraction=0.1)),
        ("k = 5 in one contiguous span", MarkRestrictions(fraction=0.1, num_spans=1)),
        (
            "one span, then misses (0.2) and strays (0.03)",
            MarkRestrictions(fraction=0.1, num_spans=1, miss_prob=0.2, stray_prob=0.03),
        ),
    ]

    fig, axes = plt.subplots(
        2 + len(variants), 1, figsize=(8, 7.5), sharex=True, gridspec_kw={"height_ratios": [3, 3] + [1] * len(variants)}
    )
    colors = ("tab:red", "tab:blue")
    names = ("σ0 (other)", "σ1 (preferred)")
    for i in range(2):
        axes[0].plot(r[i], color=colors[i], label=f"{names[i]}, return {r[i].sum():.1f}")
    axes[0].axhline(r.mean(), color="grey", ls="--", lw=1, label="pair mean m")
    axes[0].set_ylabel("true reward $r_t$")
    axes[0].legend(fontsize=8, loc="lower left")
    axes[0].set_title(f"ground-truth oracle, label P(σ1 ≻ σ0) = {pair['preference'].item():.0f}", fontsize=10)
    width = 0.4
    for i in range(2):
        axes[1].bar(torch.arange(T) + (i - 0.5) * width, scores[i], width, color=colors[i], label=names[i])
    axes[1].axhline(0, color="black", lw=0.5)
    axes[1].set_ylabel("score")
    axes[1].legend(fontsize=8, loc="upper left", ncols=2)
    axes[1].set_ylim(top=1.4 * scores.max())  # room for the legend
    axes[1].set_title("step scores: preferred segment $r_t - m$, other $m - r_t$", fontsize=9, loc="left")
    for ax, (title, restrictions) in zip(axes[2:], variants):
        marks = restrictions(scores, torch.Generator().manual_seed(3))
        ax.imshow(
            marks.float(),
            aspect="auto",
            cmap="Greys",
            vmin=0,
            vmax=1,
            interpolation="nearest",
            extent=(-0.5, T - 0.5, 1.5, -0.5),
        )
        ax.set_yticks([0, 1], ["σ0", "σ1"], fontsize=8)
        ax.set_xticks(torch.arange(T + 1) - 0.5, minor=True)
        ax.grid(which="minor", axis="x", color="lightgrey", lw=0.3)
        ax.set_title(title, fontsize=9, loc="left")
    axes[-1].set_xlabel("step t")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("docs/img/explanation_masks.png"))
    main(parser.parse_args().out)
