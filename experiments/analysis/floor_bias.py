"""The floor bias of the K consensus (4)-(5): K̄ against the mean of the initial K_i.

(4)-(5) average K over a robot and its neighbours and round down, so the consensus
lands at or below the mean of the initial values, by how much depending on the graph.
This draws `--draws` sets of initial K_i (each uniform in [lo, hi]) for the start of a
config, runs the synchronous law until K agrees (`--seconds` of simulated time) and
prints how K̄ sits against the mean: the table of docs/algorithm.md and a plot.

    python -m zenform.experiments.analysis.floor_bias --draws 1000 \
        --plot docs/figures/floor-bias.png
"""

from __future__ import annotations

import argparse
import collections
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim
from zenform.world import seeds

FIG2 = Path(__file__).resolve().parents[1] / "configs" / "paper_fig2.toml"
BIAS_STREAM = 0xB1A5  # the draws' own stream of the sweep seed


def draw(config_path: Path, draws: int, lo: int, hi: int, seconds: float, seed: int) -> np.ndarray:
    """(draws, 2): the mean of the initial K_i and the consensus K̄ (NaN: none) of each draw."""
    n = load_config(config_path).swarm.n
    rng = seeds.stream(seed, BIAS_STREAM)
    out = np.full((draws, 2), np.nan)
    for d in range(draws):
        K = rng.integers(lo, hi + 1, size=n)
        config = load_config(
            config_path,
            [f"swarm.K_init={K.tolist()}", f"run.duration={seconds}", "run.stop_when_formed=false"],
        )
        summary = run_sim(config, None)
        out[d] = K.mean(), np.nan if summary["K"] is None else summary["K"]
    return out


def table(results: np.ndarray) -> list[str]:
    """Lines: per consensus value, how many draws and the mean of their initial means."""
    lines = [
        "| K̄ | draws | initial mean K (min–max) | K̄ − floor(mean) (mean) |",
        "|---|---|---|---|",
    ]
    agreed = results[~np.isnan(results[:, 1])]
    for k, count in sorted(collections.Counter(agreed[:, 1].astype(int)).items()):
        means = agreed[agreed[:, 1] == k, 0]
        gap = float(np.mean(k - np.floor(means)))
        lines.append(
            f"| {k} | {count} | {means.mean():.2f} ({means.min():.2f}–{means.max():.2f}) | "
            f"{gap:+.2f} |"
        )
    gap = agreed[:, 1] - agreed[:, 0]
    lines.append("")
    lines.append(
        f"{len(agreed)} of {len(results)} draws agreed; K̄ − mean: mean {gap.mean():+.2f}, "
        f"median {np.median(gap):+.2f}, range {gap.min():+.2f} to {gap.max():+.2f}; "
        f"K̄ below floor(mean) in {int(np.sum(agreed[:, 1] < np.floor(agreed[:, 0])))}, "
        f"above it in {int(np.sum(agreed[:, 1] > np.floor(agreed[:, 0])))}"
    )
    return lines


def plot(results: np.ndarray, path: Path, title: str) -> None:
    """K̄ against the initial mean, with the line K̄ = mean and its floor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agreed = results[~np.isnan(results[:, 1])]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    jitter = seeds.stream(0, BIAS_STREAM, 1).uniform(-0.12, 0.12, len(agreed))
    ax.scatter(agreed[:, 0], agreed[:, 1] + jitter, s=8, alpha=0.5, label="one draw")
    x = np.linspace(agreed[:, 0].min(), agreed[:, 0].max(), 200)
    ax.plot(x, x, color="black", lw=1, label="K̄ = mean of K_i(0)")
    ax.plot(x, np.floor(x), color="tab:red", lw=1, label="floor of the mean")
    ax.set_xlabel("mean of the initial K_i")
    ax.set_ylabel("consensus K̄ (jittered)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the draws, print the table, write the plot."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=FIG2)
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--range", type=int, nargs=2, default=[2, 10], metavar=("LO", "HI"))
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args(argv)
    lo, hi = args.range
    results = draw(args.config, args.draws, lo, hi, args.seconds, args.seed)
    print(f"{args.config.name}: {args.draws} draws of K_i(0) uniform in [{lo}, {hi}]")
    print("\n".join(table(results)))
    if args.plot is not None:
        title = f"{args.config.stem}: K̄ of (4)-(5), {args.draws} draws of K_i(0) in [{lo}, {hi}]"
        plot(results, args.plot, title)
        print(f"plot: {args.plot}")
    return 0 if not math.isnan(float(np.nanmean(results[:, 1]))) else 1


if __name__ == "__main__":
    raise SystemExit(main())
