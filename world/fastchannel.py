"""The channel compiled: `world.channel.FaultChannel`'s decisions, link by link, with numba.

`FaultChannel` is the specification. Its decisions are counter-based draws named by
(sender, seq, purpose, receiver), independent from link to link, so the fate of one
broadcast can be decided one receiver at a time and still be bit for bit the channel's:
the same splitmix64 arithmetic (numba's uint64 wraps modulo 2**64 as numpy's does),
scipy's own `ndtri`/`ndtr` (cephes, called through `scipy.special.cython_special`), and
for the pareto jitter numpy's own `power` (numpy may vectorise it with its own SIMD
routines, which differ from C's pow in the last bit now and then: the kernel hands it
back to numpy in object mode, once per broadcast).

The Gilbert-Elliott chains are kept per directed link, only for links that have carried
a message (a dict keyed by sender * n + receiver): the state of link (i, j) at seq s is
a function of its draws alone, so catching a link up lazily gives what `FaultChannel`
gets by moving every link of a sender at every seq.
"""

from __future__ import annotations

import llvmlite.binding as llvm
import numpy as np
from numba import objmode, types
from numba.extending import get_cython_function_address
from numba.typed import Dict

from zenform.agents.jit import njit
from zenform.world.channel import (
    _BURST_MOVE,
    _BURST_PASS,
    _DELAY,
    _DUPLICATE,
    _DUPLICATE_DELAY,
    _LOSS,
    _NOISE_X,
    _NOISE_Y,
    _PURPOSES,
    _REORDER,
    PARETO_SHAPE,
    Fate,
    FaultChannel,
)

_SPECIAL = "scipy.special.cython_special"


def _external(symbol: str, name: str) -> types.ExternalFunction:
    """A cython_special function as a C symbol the kernels call (and numba can cache).

    cython_special's functions take a trailing `skip_dispatch` int.
    """
    llvm.add_symbol(symbol, get_cython_function_address(_SPECIAL, name))
    return types.ExternalFunction(symbol, types.float64(types.float64, types.intc))


_ndtri = _external("zenform_ndtri", "ndtri")
# ndtr's real version is the second of its fused specialisations (the first: complex)
_ndtr = _external("zenform_ndtr", "__pyx_fuse_1ndtr")

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_ONE = np.uint64(1)
_UNIT = 1.0 / (1 << 53)
_NOISE_FLOOR = 1e-300  # FaultChannel.pose_noise clips its uniforms here before ndtri

# Delay distributions, as the kernel codes them.
UNIFORM, NORMAL, PARETO = 0, 1, 2
_DISTS = {"uniform": UNIFORM, "normal": NORMAL, "pareto": PARETO}

# Entries of the channel's float parameter vector.
F_LOSS, F_DELAY, F_JITTER, F_DUPLICATE, F_REORDER, F_POSE_NOISE = range(6)
F_BURST_P, F_BURST_R, F_BURST_H, F_BURST_K, F_NORMAL_FLOOR = range(6, 11)
NF = 11
# Entries of the channel's int parameter vector.
I_DIST, I_BURST, I_N = range(3)
NI = 3


@njit(cache=True, inline="always")
def _mix(z: np.uint64) -> np.uint64:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True)
def uniform3(key: np.uint64, a: int, b: int, c: int) -> float:
    """`agents.draws.uniform(key, a, b, c)` for non-negative ints, as a float."""
    z = _mix(key + np.uint64(a + 1) * _GOLDEN)
    z = _mix(z + np.uint64(b + 1) * _GOLDEN)
    z = _mix(z + np.uint64(c + 1) * _GOLDEN)
    return float(z >> _S11) * _UNIT


@njit(cache=True)
def ndtri(p: float) -> float:
    """scipy.special.ndtri, the same cephes routine."""
    return _ndtri(p, 0)


@njit(cache=True)
def ndtr(x: float) -> float:
    """scipy.special.ndtr (real argument), the same cephes routine."""
    return _ndtr(x, 0)


@njit(cache=True, inline="always")
def _draw(key: np.uint64, sender: int, receiver: int, seq: int, purpose: int) -> float:
    return uniform3(key, sender, seq * _PURPOSES + purpose, receiver)


@njit(cache=True)
def _numpy_power(base: np.ndarray, exponent: float) -> np.ndarray:
    """Numpy's own `base ** exponent` (its SIMD loop, not C's pow)."""
    out = np.empty_like(base)
    with objmode():
        out[:] = base**exponent
    return out


@njit(cache=True)
def _delays(
    key: np.uint64,
    fp: np.ndarray,
    dist: int,
    sender: int,
    receivers: np.ndarray,
    m: int,
    seq: int,
    purpose: int,
    out: np.ndarray,
) -> None:
    """FaultChannel._delays for receivers[:m], into out[:m]."""
    delay, jitter = fp[F_DELAY], fp[F_JITTER]
    if jitter <= 0.0 or m == 0:
        for c in range(m):
            out[c] = delay
        return
    if dist == PARETO:
        base = np.empty(m)
        for c in range(m):
            base[c] = 1.0 - _draw(key, sender, receivers[c], seq, purpose)
        powers = _numpy_power(base, -1.0 / PARETO_SHAPE)
        scale = jitter * (PARETO_SHAPE - 1.0)
        for c in range(m):
            d = delay - jitter + scale * (powers[c] - 1.0)
            out[c] = d if d > 0.0 else 0.0
        return
    floor = fp[F_NORMAL_FLOOR]
    for c in range(m):
        u = _draw(key, sender, receivers[c], seq, purpose)
        if dist == UNIFORM:
            d = delay + jitter * (2.0 * u - 1.0)
        else:
            d = delay + jitter * ndtri(floor + u * (1.0 - floor))
        out[c] = d if d > 0.0 else 0.0


@njit(cache=True)
def _burst_bad(
    key: np.uint64, fp: np.ndarray, chains: Dict, n: int, sender: int, receiver: int, seq: int
) -> bool:
    """Whether link (sender, receiver) is in its bad state at `seq` (its chain caught up)."""
    p, r = fp[F_BURST_P], fp[F_BURST_R]
    link = sender * n + receiver
    state = chains.get(link, -1)
    moved = state >> 1
    if state < 0 or seq < moved:  # first, or asked about the past: from the start
        bad = _draw(key, sender, receiver, 0, _BURST_MOVE) < p / (p + r)
        moved = 0
    else:
        bad = (state & 1) == 1
    for s in range(moved + 1, seq + 1):  # one move per seq: the state at s is keyed
        u = _draw(key, sender, receiver, s, _BURST_MOVE)
        bad = u >= r if bad else u < p
    if state < 0 or seq >= (state >> 1):
        chains[link] = seq * 2 + (1 if bad else 0)
    return bad


@njit(cache=True)
def send(
    key: np.uint64,
    fp: np.ndarray,
    ip: np.ndarray,
    cut_start: np.ndarray,
    cut_end: np.ndarray,
    cut_member: np.ndarray,
    chains: Dict,
    sender: int,
    receivers: np.ndarray,
    m: int,
    seq: int,
    t: float,
    out_receivers: np.ndarray,
    out_delays: np.ndarray,
    out_lost: np.ndarray,
) -> tuple[int, int, int]:
    """The fate of broadcast `seq` of `sender` (sent at t, s) to receivers[:m], ascending.

    Fills, as `FaultChannel.send`'s `Fate` lists them, out_receivers/out_delays with
    the copies delivered (the first ones, then the duplicates) and out_lost with the
    receivers that get nothing; each needs room for 2 m.

    Returns:
        (copies delivered, of which first copies, lost).
    """
    loss, dup, reorder = fp[F_LOSS], fp[F_DUPLICATE], fp[F_REORDER]
    dist, burst, n = ip[I_DIST], ip[I_BURST] != 0, ip[I_N]
    kept = 0
    lost = 0
    for c in range(m):
        j = receivers[c]
        gone = False
        if loss > 0.0:
            gone = _draw(key, sender, j, seq, _LOSS) < loss
        if burst:
            bad = _burst_bad(key, fp, chains, n, sender, j, seq)
            passes = fp[F_BURST_H] if bad else fp[F_BURST_K]
            if not _draw(key, sender, j, seq, _BURST_PASS) < passes:
                gone = True
        for q in range(cut_start.shape[0]):
            if cut_start[q] <= t < cut_end[q] and cut_member[q, j] != cut_member[q, sender]:
                gone = True
        if gone:
            out_lost[lost] = j
            lost += 1
        else:
            out_receivers[kept] = j
            kept += 1
    _delays(key, fp, dist, sender, out_receivers, kept, seq, _DELAY, out_delays)
    if reorder > 0.0:
        for c in range(kept):
            if _draw(key, sender, out_receivers[c], seq, _REORDER) < reorder:
                out_delays[c] = 0.0
    copies = kept
    if dup > 0.0:
        for c in range(kept):
            j = out_receivers[c]
            if _draw(key, sender, j, seq, _DUPLICATE) < dup:
                out_receivers[copies] = j
                copies += 1
        twice = copies - kept
        if twice > 0:
            _delays(
                key, fp, dist, sender, out_receivers[kept:], twice, seq, _DUPLICATE_DELAY,
                out_delays[kept:],
            )  # fmt: skip
    return copies, kept, lost


@njit(cache=True)
def pose_noise(noise_key: np.uint64, sigma: float, robot: int, k: int) -> tuple[float, float]:
    """FaultChannel.pose_noise: the error (m) of `robot`'s pose before its sample k."""
    if sigma <= 0.0:
        return 0.0, 0.0
    ux = uniform3(noise_key, robot, k, _NOISE_X)
    uy = uniform3(noise_key, robot, k, _NOISE_Y)
    zx = ndtri(ux if ux > _NOISE_FLOOR else _NOISE_FLOOR)
    zy = ndtri(uy if uy > _NOISE_FLOOR else _NOISE_FLOOR)
    return sigma * zx, sigma * zy


def new_chains() -> Dict:
    """An empty table of Gilbert-Elliott link states (link -> seq * 2 + bad)."""
    return Dict.empty(key_type=types.int64, value_type=types.int64)


class FastChannel:
    """A `FaultChannel`'s faults and keys as the arrays the compiled kernels read.

    Args:
        channel: the channel to mirror (its faults and keys).
        n: number of robots.
    """

    def __init__(self, channel: FaultChannel, n: int) -> None:
        f = channel.faults
        self.n = n
        self.key = np.uint64(channel.key & ((1 << 64) - 1))
        self.noise_key = np.uint64(channel.noise_key & ((1 << 64) - 1))
        fp = np.zeros(NF)
        fp[F_LOSS], fp[F_DELAY], fp[F_JITTER] = f.loss, f.delay, f.jitter
        fp[F_DUPLICATE], fp[F_REORDER], fp[F_POSE_NOISE] = f.duplicate, f.reorder, f.pose_noise
        if f.burst is not None:
            b = f.burst
            fp[F_BURST_P], fp[F_BURST_R], fp[F_BURST_H], fp[F_BURST_K] = b.p, b.r, b.h, b.k
        if f.jitter > 0.0 and f.delay_dist == "normal":
            fp[F_NORMAL_FLOOR] = float(ndtr(-f.delay / f.jitter))  # truncated at 0
        self.fp = fp
        self.ip = np.array([_DISTS[f.delay_dist], f.burst is not None, n], dtype=np.int64)
        cuts = f.partitions
        self.cut_start = np.array([c.start for c in cuts], dtype=np.float64)
        self.cut_end = np.array([c.end for c in cuts], dtype=np.float64)
        self.cut_member = np.zeros((len(cuts), n), dtype=np.bool_)
        for q, cut in enumerate(cuts):
            members = [i for i in cut.robots if 0 <= i < n]
            self.cut_member[q, members] = True
        self.chains = new_chains()
        self._receivers = np.zeros(2 * n + 2, dtype=np.int64)
        self._delays = np.zeros(2 * n + 2)
        self._lost = np.zeros(n + 1, dtype=np.int64)

    @property
    def sigma(self) -> float:
        """The pose noise's deviation, m."""
        return float(self.fp[F_POSE_NOISE])

    def send(self, sender: int, receivers: np.ndarray, seq: int, t: float) -> Fate:
        """The `Fate` FaultChannel.send gives (a Python view of the kernel, for tests)."""
        receivers = np.ascontiguousarray(receivers, dtype=np.int64)
        copies, first, lost = send(
            self.key, self.fp, self.ip, self.cut_start, self.cut_end, self.cut_member,
            self.chains, sender, receivers, len(receivers), seq, t,
            self._receivers, self._delays, self._lost,
        )  # fmt: skip
        duplicate = np.arange(copies) >= first
        return Fate(
            self._receivers[:copies].copy(),
            self._delays[:copies].copy(),
            duplicate,
            self._lost[:lost].copy(),
        )

    def pose_noise(self, robot: int, k: int) -> tuple[float, float]:
        """The error (m) FaultChannel.pose_noise gives."""
        dx, dy = pose_noise(self.noise_key, self.sigma, robot, k)
        return float(dx), float(dy)

