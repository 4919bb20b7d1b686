"""Links of a start heard one way only: how many, after a robot's first H messages.

keep_connected holds a link only at an end that has heard the other, and a random start
has links longer than 2ρ (ρ = r/2 − μ, μ the link margin), already outside the disks
the rule keeps its ends in. This counts, for each seed of a config, the long links whose
sender's first H broadcasts to the other end were all lost, from the run's own channel
decisions (keyed by sender, receiver and sequence number, as the run draws them): the
links a robot that moves after H samples (`agent.start_hold`) may stretch without
knowing it. Each direction counts apart. docs/algorithm.md ("The first messages, lost").

    python -m zenform.experiments.analysis.first_messages experiments/configs/scale.toml \
        --seeds 35 --set 'run.mode="async"' --set faults.loss=0.2 --set swarm.n=1000
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from zenform.agents.controller import link_room
from zenform.experiments.run.config import load_config
from zenform.experiments.run.scenario import channel_of
from zenform.experiments.run.simulate import initial_conditions, law_params

HOLDS = (1, 2, 3, 4, 5, 6, 8, 10)  # broadcasts heard before moving


def unheard_runs(
    config_path: Path, overrides: Sequence[str], longest: int
) -> tuple[int, np.ndarray]:
    """A start's long links and, per direction, how many of its first broadcasts were lost.

    Returns:
        The number of links longer than 2ρ, and for each of their two directions the
        length (0 to `longest`) of the run of lost broadcasts from sequence number 0.
    """
    config = load_config(config_path, overrides)
    law = law_params(config)
    margin = min(config.agent.link_margin * law.vmax * law.T, link_room(law))
    reach = config.params.r - 2 * margin  # 2ρ
    positions = initial_conditions(config).positions
    channel = channel_of(config)
    pairs = np.array(sorted(cKDTree(positions).query_pairs(config.params.r)), dtype=int)
    if len(pairs) == 0:
        return 0, np.zeros(0, dtype=int)
    d = np.hypot(*(positions[pairs[:, 0]] - positions[pairs[:, 1]]).T)
    long = pairs[d > reach]
    runs = []
    for a, b in ((0, 1), (1, 0)):  # sender column, receiver column
        for sender in np.unique(long[:, a]).tolist():
            receivers = long[long[:, a] == sender, b]
            lost_so_far = np.ones(len(receivers), dtype=bool)
            run = np.zeros(len(receivers), dtype=int)
            for seq in range(longest):
                fate = channel.send(sender, receivers, seq, seq * law.T)
                lost_so_far &= np.isin(receivers, fate.lost)
                run += lost_so_far
            runs.append(run)
    return len(long), np.concatenate(runs) if runs else np.zeros(0, dtype=int)


def main(argv: Sequence[str] | None = None) -> int:
    """Print, for each H, the mean number of long links a start leaves unheard one way."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--seeds", type=int, default=35)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    longest = max(HOLDS)
    links, unheard, starts = 0, dict.fromkeys(HOLDS, 0), dict.fromkeys(HOLDS, 0)
    for seed in range(args.seeds):
        count, runs = unheard_runs(args.config, [*args.set, f"seed={seed}"], longest)
        links += count
        for h in HOLDS:
            unheard[h] += int(np.count_nonzero(runs >= h))
            starts[h] += bool(np.any(runs >= h))
    print(f"links longer than 2 rho: {links / args.seeds:.1f} a start ({args.seeds} starts)")
    print("| first broadcasts lost | directions unheard, a start (mean) | starts with any |")
    print("|---|---|---|")
    for h in HOLDS:
        print(f"| {h} | {unheard[h] / args.seeds:.3f} | {starts[h]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
