"""Counter-based random draws: a uniform number named by a key and a few integers.

Fault and clock decisions must repeat in any mode and any order of events: the draw for
(sender, receiver, sequence number) is the same whether the simulator or the world
broker asks for it, first or last, once or twice. A stateful generator cannot promise
that; a hash of the names can. `uniform` mixes the run's key and the counters with the
splitmix64 finaliser (the mixing function of Java's SplittableRandom and numpy's
SeedSequence family) and keeps the top 53 bits: a counter-based generator in the sense
of Salmon et al. (Philox, Threefry), vectorised over numpy arrays.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))
_UNIT = 1.0 / (1 << 53)


_MASK = (1 << 64) - 1


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _mix_int(z: int) -> int:
    """`_mix` on a Python int: the same arithmetic modulo 2**64, without numpy's overhead."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def uniform(key: int, *counters: int | np.ndarray) -> np.ndarray:
    """Uniform numbers in [0, 1), one per element of the broadcast counters.

    Args:
        key: the stream's 64-bit key (from the run's seed: `world.seeds.draw_key`).
        counters: non-negative ints or int arrays naming the draw, e.g. (sender,
            receiver, seq, purpose); arrays broadcast against each other.

    Returns:
        An array of the counters' broadcast shape (a 0-d array for scalar counters).
    """
    z: int | np.ndarray = int(key) & _MASK
    with np.errstate(over="ignore"):
        for counter in counters:
            if isinstance(z, int) and isinstance(counter, int | np.integer):
                z = _mix_int((z + (int(counter) + 1) * 0x9E3779B97F4A7C15) & _MASK)
                continue
            c = np.asarray(counter).astype(np.uint64)
            z = _mix(np.uint64(z) + (c + np.uint64(1)) * _GOLDEN)
        return (np.asarray(z, dtype=np.uint64) >> _S11).astype(np.float64) * _UNIT
