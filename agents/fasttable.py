"""The neighbour table compiled: `agents.neighbours.NeighbourTable` for every robot at once.

`NeighbourTable` is the specification; the kernels here keep the same messages in the
same order and choose the same ones at a sample, with the same floating-point
operations (`carry` included), for the paper's memory and the robust one alike.

Layout. Broadcasts live once, in a pool of rows (`MSG_*` columns, then the sender's
shared row as `agents.fastlaw` lays it out), indexed by their serial number modulo the
pool's size. Each receiver has a short list of the senders it holds messages from,
sorted by id, each pointing at a slot: a ring of at most `keep` entries (send time and
serial), in send order, as the reference's deque. A message's content is read only
while it counts (sent after t - ttl T), so the pool needs room for the broadcasts of
one ttl only; every read checks the serial, and a pool too small is an error, never a
silent wrong answer. Dedup's newest seq per (receiver, sender) is a dict that outlives
the slots, as the reference's `_newest_seq` does; a restarted robot's table starts
afresh through its epoch.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.typed import Dict

from agents.fastlaw import NS, PSI, unpack
from agents.neighbours import KEEP, MEANT_AGE, PAPER_WINDOW, Heard, Memory
from agents.state import NeighbourMsg

# Columns of a pooled broadcast; its shared row follows from MSG_SHARED.
MSG_X, MSG_Y, MSG_VX, MSG_VY, MSG_T, MSG_SHARED = range(6)
NM = MSG_SHARED + NS

# How a table carries a neighbour's position to the sample (Memory -> mode).
AS_SENT, PREDICTED, CARRIED = 0, 1, 2


def position_mode(memory: Memory) -> int:
    """How `NeighbourTable.at` places a neighbour under `memory`."""
    if not memory.extrapolate:
        return AS_SENT
    return PREDICTED if memory.ttl > PAPER_WINDOW else CARRIED


def keep_of(memory: Memory) -> int:
    """Messages kept per sender (the reference deque's maxlen)."""
    return KEEP + int(memory.ttl)


@njit(cache=True)
def carry(
    vx: float, vy: float, psi: float, dt: float, T: float, v0: float, gain: float
) -> tuple[float, float]:
    """agents.neighbours.carry, the same operations."""
    drift_x, drift_y = v0 * math.cos(psi), v0 * math.sin(psi)
    ux, uy = vx - drift_x, vy - drift_y
    periods = (dt if dt > 0.0 else 0.0) / T  # Python's max(0.0, dt)
    m = math.floor(periods)
    left = (1.0 - gain) ** float(m) if m != 0.0 else 1.0  # C pow, as Python's float **
    share = (1.0 - left) / gain + left * (periods - m)
    return drift_x * dt + ux * T * share, drift_y * dt + uy * T * share


@njit(cache=True)
def table_put(
    snd_n: np.ndarray,
    snd_id: np.ndarray,
    snd_slot: np.ndarray,
    slot_t: np.ndarray,
    slot_serial: np.ndarray,
    slot_head: np.ndarray,
    slot_len: np.ndarray,
    free_slots: np.ndarray,
    counts: np.ndarray,
    newest_seq: Dict,
    dedup_key: int,
    receiver: int,
    sender: int,
    seq: int,
    t: float,
    serial: int,
) -> bool:
    """NeighbourTable.put of message `serial` (sender, seq, sent at t) at `receiver`.

    `counts[0]` is the number of free slots (on top of `free_slots`), `counts[1]` the
    messages dropped by dedup; `dedup_key` is the receiver's key base in `newest_seq`
    (negative: no dedup). The caller makes sure there is room for one more sender.

    Returns:
        Whether the message was kept.
    """
    if dedup_key >= 0:
        key = dedup_key + sender
        newest = newest_seq.get(key, -1)
        if newest >= 0 and seq <= newest:
            counts[1] += 1
            return False
        newest_seq[key] = seq
    keep = slot_t.shape[1]
    count = snd_n[receiver]
    lo, hi = 0, count
    while lo < hi:  # the sender's place in the receiver's sorted list
        mid = (lo + hi) // 2
        if snd_id[receiver, mid] < sender:
            lo = mid + 1
        else:
            hi = mid
    if lo < count and snd_id[receiver, lo] == sender:
        slot = snd_slot[receiver, lo]
    else:
        counts[0] -= 1
        slot = free_slots[counts[0]]
        slot_head[slot] = 0
        slot_len[slot] = 0
        for q in range(count, lo, -1):
            snd_id[receiver, q] = snd_id[receiver, q - 1]
            snd_slot[receiver, q] = snd_slot[receiver, q - 1]
        snd_id[receiver, lo] = sender
        snd_slot[receiver, lo] = slot
        snd_n[receiver] = count + 1
    head, length = slot_head[slot], slot_len[slot]
    if length == 0 or slot_t[slot, (head + length - 1) % keep] <= t:
        if length == keep:  # a full deque drops its oldest
            head = (head + 1) % keep
            length -= 1
        at = (head + length) % keep
        slot_t[slot, at] = t
        slot_serial[slot, at] = serial
        slot_head[slot], slot_len[slot] = head, length + 1
        return True
    # overtaken by a later message (delays reorder them): keep the ring in send order
    if length == keep:
        head = (head + 1) % keep
        length -= 1
    at = length
    while at > 0 and slot_t[slot, (head + at - 1) % keep] > t:
        at -= 1
    for q in range(length, at, -1):
        dst, src = (head + q) % keep, (head + q - 1) % keep
        slot_t[slot, dst] = slot_t[slot, src]
        slot_serial[slot, dst] = slot_serial[slot, src]
    slot_t[slot, (head + at) % keep] = t
    slot_serial[slot, (head + at) % keep] = serial
    slot_head[slot], slot_len[slot] = head, length + 1
    return True


@njit(cache=True)
def _pooled(pool_serial: np.ndarray, serial: int) -> int:
    row = serial % pool_serial.shape[0]
    if pool_serial[row] != serial:
        raise RuntimeError("fast neighbour table: a counted message left the pool")
    return row


@njit(cache=True)
def table_at(
    snd_n: np.ndarray,
    snd_id: np.ndarray,
    snd_slot: np.ndarray,
    slot_t: np.ndarray,
    slot_serial: np.ndarray,
    slot_head: np.ndarray,
    slot_len: np.ndarray,
    free_slots: np.ndarray,
    counts: np.ndarray,
    pool: np.ndarray,
    pool_serial: np.ndarray,
    receiver: int,
    t: float,
    ttl: float,
    mode: int,
    T: float,
    v0: float,
    gain: float,
    nb_id: np.ndarray,
    nb_x: np.ndarray,
    nb_y: np.ndarray,
    nb_sh: np.ndarray,
) -> int:
    """NeighbourTable.at(t) at `receiver`: the neighbours into nb_*, by id; how many.

    Expired messages are forgotten, and senders left with none leave the table.
    """
    keep = slot_t.shape[1]
    lo = t - ttl * T
    hi = t - MEANT_AGE * T
    count = snd_n[receiver]
    m = 0
    for s in range(count):
        slot = snd_slot[receiver, s]
        head, length = slot_head[slot], slot_len[slot]
        while length > 0 and slot_t[slot, head] <= lo:  # kept in order of send time
            head = (head + 1) % keep
            length -= 1
        slot_head[slot], slot_len[slot] = head, length
        if length == 0:
            free_slots[counts[0]] = slot
            counts[0] += 1
            continue
        snd_id[receiver, m] = snd_id[receiver, s]
        snd_slot[receiver, m] = slot
        newest = pos = (head + length - 1) % keep
        meant = newest
        for q in range(length - 1, -1, -1):
            pos = (head + q) % keep
            if slot_t[slot, pos] <= hi:
                meant = pos
                break
        a = _pooled(pool_serial, slot_serial[slot, newest])
        b = _pooled(pool_serial, slot_serial[slot, meant])
        x, y = pool[a, MSG_X], pool[a, MSG_Y]
        if mode == PREDICTED:
            dx, dy = carry(
                pool[a, MSG_VX], pool[a, MSG_VY], pool[a, MSG_SHARED + PSI],
                t - pool[a, MSG_T], T, v0, gain,
            )  # fmt: skip
            x, y = x + dx, y + dy
        elif mode == CARRIED:
            x, y = x + pool[a, MSG_VX] * (t - pool[a, MSG_T]), y + pool[a, MSG_VY] * (
                t - pool[a, MSG_T]
            )
        nb_id[m] = snd_id[receiver, m]
        nb_x[m], nb_y[m] = x, y
        for c in range(NS):
            nb_sh[m, c] = pool[b, MSG_SHARED + c]
        m += 1
    snd_n[receiver] = m
    return m


@njit(cache=True)
def table_clear(
    snd_n: np.ndarray,
    snd_slot: np.ndarray,
    free_slots: np.ndarray,
    counts: np.ndarray,
    receiver: int,
) -> None:
    """Forget everything `receiver` holds (its process died)."""
    for s in range(snd_n[receiver]):
        free_slots[counts[0]] = snd_slot[receiver, s]
        counts[0] += 1
    snd_n[receiver] = 0


def new_seq_dict() -> Dict:
    """An empty dict of newest seqs ((epoch, receiver, sender) key -> seq)."""
    return Dict.empty(key_type=types.int64, value_type=types.int64)


class FastTables:
    """Every robot's neighbour table as arrays, and the pool of broadcasts they point into.

    The kernels take the arrays; this class owns them and grows them.

    Args:
        n: number of robots (receivers, and senders).
        memory: how every robot keeps its neighbours' messages.
        pool_size: broadcasts the pool holds (at least those of one ttl).
        senders: initial room per receiver for the senders it holds.
    """

    def __init__(self, n: int, memory: Memory, pool_size: int, senders: int = 16) -> None:
        self.n = n
        self.memory = memory
        self.keep = keep_of(memory)
        self.mode = position_mode(memory)
        self.snd_n = np.zeros(n, dtype=np.int64)
        self.snd_id = np.zeros((n, senders), dtype=np.int64)
        self.snd_slot = np.zeros((n, senders), dtype=np.int64)
        slots = max(16, n * senders // 2)
        self.slot_t = np.zeros((slots, self.keep))
        self.slot_serial = np.zeros((slots, self.keep), dtype=np.int64)
        self.slot_head = np.zeros(slots, dtype=np.int64)
        self.slot_len = np.zeros(slots, dtype=np.int64)
        self.free_slots = np.arange(slots, dtype=np.int64)[::-1].copy()
        self.counts = np.array([slots, 0], dtype=np.int64)  # free slots, dropped
        self.newest_seq = new_seq_dict()
        self.epoch = np.zeros(n, dtype=np.int64)
        self.pool = np.zeros((pool_size, NM))
        self.pool_serial = np.full(pool_size, -1, dtype=np.int64)

    def dedup_key(self, receiver: int) -> int:
        """The key base of `receiver`'s newest seqs (-1 without dedup)."""
        if not self.memory.dedup:
            return -1
        return (int(self.epoch[receiver]) * self.n + receiver) * self.n

    def reserve(self, receiver: int, more: int) -> None:
        """Make room for `more` new senders at `receiver`."""
        if self.snd_n[receiver] + more > self.snd_id.shape[1]:
            width = max(2 * self.snd_id.shape[1], int(self.snd_n[receiver]) + more)
            self.snd_id = _widen(self.snd_id, width)
            self.snd_slot = _widen(self.snd_slot, width)
        free = int(self.counts[0])
        if free < more:
            old = self.slot_t.shape[0]
            size = max(2 * old, old + more)
            self.slot_t = _lengthen(self.slot_t, size)
            self.slot_serial = _lengthen(self.slot_serial, size)
            self.slot_head = _lengthen(self.slot_head, size)
            self.slot_len = _lengthen(self.slot_len, size)
            added = np.arange(size - 1, old - 1, -1, dtype=np.int64)
            self.free_slots = np.concatenate(
                [added, self.free_slots[:free], np.zeros(old - free, dtype=np.int64)]
            )
            self.counts[0] = free + len(added)

    def clear(self, receiver: int) -> None:
        """A fresh table at `receiver` (a restarted process)."""
        table_clear(self.snd_n, self.snd_slot, self.free_slots, self.counts, receiver)
        self.epoch[receiver] += 1

    # ------------------------------------------------------ one message at a time (tests)

    def pool_message(self, serial: int, msg: Heard, shared_row: np.ndarray) -> None:
        """Write broadcast `serial` into the pool."""
        row = serial % len(self.pool_serial)
        self.pool[row, :MSG_SHARED] = msg.x, msg.y, msg.vx, msg.vy, msg.t
        self.pool[row, MSG_SHARED:] = shared_row
        self.pool_serial[row] = serial

    def put(self, receiver: int, msg: Heard, serial: int) -> bool:
        """NeighbourTable.put of pooled broadcast `serial` (= msg) at `receiver`."""
        self.reserve(receiver, 1)
        return bool(
            table_put(
                self.snd_n, self.snd_id, self.snd_slot, self.slot_t, self.slot_serial,
                self.slot_head, self.slot_len, self.free_slots, self.counts,
                self.newest_seq, self.dedup_key(receiver), receiver, msg.id, msg.seq, msg.t,
                serial,
            )
        )

    def at(self, receiver: int, t: float, T: float, v0: float, gain: float) -> list[NeighbourMsg]:
        """NeighbourTable.at(t) at `receiver`, as the reference's NeighbourMsg list."""
        width = self.snd_id.shape[1]
        nb_id = np.zeros(width, dtype=np.int64)
        nb_x, nb_y = np.zeros(width), np.zeros(width)
        nb_sh = np.zeros((width, NS))
        m = table_at(
            self.snd_n, self.snd_id, self.snd_slot, self.slot_t, self.slot_serial,
            self.slot_head, self.slot_len, self.free_slots, self.counts, self.pool,
            self.pool_serial, receiver, t, self.memory.ttl, self.mode, T, v0, gain,
            nb_id, nb_x, nb_y, nb_sh,
        )  # fmt: skip
        return [
            NeighbourMsg(int(nb_id[c]), float(nb_x[c]), float(nb_y[c]), unpack(nb_sh[c]))
            for c in range(m)
        ]


def _widen(a: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((a.shape[0], width), dtype=a.dtype)
    out[:, : a.shape[1]] = a
    return out


def _lengthen(a: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros((size, *a.shape[1:]), dtype=a.dtype)
    out[: a.shape[0]] = a
    return out
