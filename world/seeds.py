"""One seed per run, split into independent named streams with numpy's SeedSequence.

A stream is named by a tuple of ints appended to the seed's spawn key, so a stream for
(sender, receiver, sequence number) can be made on demand, in any process, in any order,
and still draw the same numbers.
"""

from __future__ import annotations

import numpy as np

POSITIONS = 0  # initial positions (and their redraws)
HEADINGS = 1  # initial headings Theta_i(0) = psi_i(0)
ORIENTATIONS = 2  # initial phi_i(0)
ROW_LENGTHS = 3  # initial K_i(0)
SWEEP_CASES = 4  # random cases of a sweep
CLOCK_PHASES = 5  # each robot's sampling phase (clocks.phase = "random")
CLOCK_RATES = 6  # each robot's period deviation e_i (clocks.skew)
CLOCK_JITTER = 7  # key of the per-step jitter draws (clocks.jitter)
CHANNEL = 8  # key of the channel's per-(sender, receiver, seq) draws
POSE_NOISE = 9  # key of the sensing-noise draws


def stream(seed: int, *key: int) -> np.random.Generator:
    """The generator of the stream `key` of run `seed`."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


def draw_key(seed: int, *key: int) -> int:
    """The 64-bit key of the counter-based draws (agents.draws) of stream `key`."""
    state = np.random.SeedSequence(seed, spawn_key=key).generate_state(1, np.uint64)
    return int(state[0])
