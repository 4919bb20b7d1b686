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


def stream(seed: int, *key: int) -> np.random.Generator:
    """The generator of the stream `key` of run `seed`."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))
