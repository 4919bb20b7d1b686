"""The neighbour table compiled: `agents.neighbours.NeighbourTable` for every robot at once.

`NeighbourTable` is the specification; the kernels here keep the same messages in the
same order and choose the same ones at a sample, with the same floating-point
operations (`carry` included), for the paper's memory and the robust one alike.

Layout. Broadcasts live once, in a pool of rows (`MSG_*` columns, then the sender's
shared row as `agents.fastlaw` lays it out), indexed by their serial number modulo the
pool's size. Each receiver has a short list of the senders it holds messages from,
sorted by id, each pointing at a slot: a ring of at most `keep` entries (send time and
serial, side by side), in send order, as the reference's deque. A message's content is read only
while it counts (sent after t - ttl T), so the pool needs room for the broadcasts of
one ttl only; every read checks the serial, and a pool too small is an error, never a
silent wrong answer. With dedup a sender's newest seq outlives its entry, as the
reference's `_newest_seq` outlives its deque: a sender that leaves the table goes to the
receiver's list of the departed (`dead`: sender and newest seq, sorted by sender), which
a put reads only for a sender it does not find among the entries. A robot hears every
robot it ever passed, and only a few of them now: the entries a tick walks along and a
sample reads are those few (at n = 1000, 7 of 43 a receiver after 200 s).

Expiry is lazy. The reference pops a sender's expired messages at every sample; here a
ring keeps them until it is full or its newest has expired too (then the slot goes,
as the reference's deque does). Both hold the same messages sent after the last
sample's t - ttl T, so they choose alike: the newest, which has not expired while the
sender counts, and the newest sent by t - T/2, taken only if it has not expired. The
entry keeps the newest two messages of its ring, so a sample reads no ring at all
unless the two newest were both sent within the last T/2.

Holding (`Memory.hold` > 0). Beside each entry, in step with it, a hold entry (`H_*`)
keeps what `NeighbourTable` keeps to hold a silent sender: where its newest message
said it was (copied when the message is put: the pool may have reused its row by the
time the message expires, the robot paused or the message late), the mark taken at the
sample where that message was new (within `reach` of the receiver or not), and until
when the sender is held once its messages all expired. An entry held outlives its
slot, as the reference's `_held` outlives its deque. Without hold the hold entries are
None: numba compiles the kernels for that apart, with the hold's code pruned away, and
the default run's code is what it was without holding.
"""

from __future__ import annotations

import math
import mmap

import numpy as np

from zenform.agents.fastlaw import NS, PSI, py_hypot, unpack
from zenform.agents.jit import njit, njit_borrowing
from zenform.agents.neighbours import (
    HOLD_AFTER,
    KEEP,
    MEANT_AGE,
    PAPER_WINDOW,
    WITNESS_SILENCE,
    Heard,
    Memory,
)
from zenform.agents.prefetch import prefetch
from zenform.agents.state import NeighbourMsg

# Columns of a pooled broadcast (cos and sin of its psi, which `carry` needs, computed
# once; its serial, -1 in a row never written); its shared row follows from MSG_SHARED.
# 24 floats: a row is three whole cache lines, the first all a neighbour's position needs.
MSG_X, MSG_Y, MSG_VX, MSG_VY, MSG_T, MSG_COS, MSG_SIN, MSG_SERIAL, MSG_SHARED = range(9)
NM = MSG_SHARED + NS
CACHE_LINE = 64  # bytes

# Columns of a receiver's entry per sender (floats, exact for ints): its id, its slot
# (-1: none), its newest seq (dedup; -1 without), its ring's head and length in one
# (head * RING_SHIFT + length), and copies of the ring's newest two messages, send time
# and serial (serial -1: the ring holds one). Most puts and every common choice then
# touch the entry only, one cache line, which stays in cache while the receiver works.
E_SENDER, E_SLOT, E_SEQ, E_RING, E_PREV_T, E_PREV_SERIAL, E_LAST_T, E_LAST_SERIAL = range(8)
NE = 8
# E_SLOT of a sender held past its messages (no slot, as -1; until when: its hold entry):
# a sample then reads the hold entries of the senders held only, not of every one heard
HELD = -2.0
RING_SHIFT = 1 << 20  # a ring holds fewer messages than this

# Columns of a receiver's hold entry per sender (hold > 0 only): where its newest message
# said it was, the send time of the newest when it was marked (NaN: not marked) or, while
# E_SLOT is HELD, until when it is held (it has no mark then), and the mark (1.0: it
# stood within reach). Two entries to a cache line: a sample reads one per neighbour.
H_X, H_Y, H_WHEN, H_NEAR = range(4)
NH = 4

# Columns of a departed sender (`dead`): its id and its newest seq (dedup only).
D_SENDER, D_SEQ = E_SENDER, 1  # the sender first, as in an entry (`_find`)
ND = 2

# Columns of a message waiting for its receiver's tick (`table_put_waiting`); with hold,
# also where the sender said it was (NW_HOLD columns).
W_SERIAL, W_SENDER, W_SEQ, W_T, W_X, W_Y = range(6)
NW, NW_HOLD = 4, 6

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


@njit(cache=True, inline="always")
def _ring(ent: np.ndarray, receiver: int, s: int) -> tuple[int, int]:
    """The head and the length of the entry's ring."""
    packed = int(ent[receiver, s, E_RING])
    return packed // RING_SHIFT, packed % RING_SHIFT


@njit(cache=True, inline="always")
def _set_ring(ent: np.ndarray, receiver: int, s: int, head: int, length: int) -> None:
    ent[receiver, s, E_RING] = head * RING_SHIFT + length


@njit(cache=True, inline="always")
def _find(ent: np.ndarray, receiver: int, count: int, sender: float) -> int:
    """The place of `sender` among ent[receiver, :count] (sorted): where it is or would go.

    Also among the departed (`dead`): a sender is the first column of both.
    """
    lo, hi = 0, count
    while lo < hi:
        mid = (lo + hi) >> 1
        if ent[receiver, mid, E_SENDER] < sender:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, inline="always")
def _wrap(at: int, keep: int) -> int:
    return at - keep if at >= keep else at


@njit(cache=True, inline="always")
def _refresh(ent: np.ndarray, slot_e: np.ndarray, receiver: int, s: int) -> None:
    """Re-read the entry's copies of its ring's newest two messages."""
    slot = int(ent[receiver, s, E_SLOT])
    head, length = _ring(ent, receiver, s)
    last = _wrap(head + length - 1, slot_e.shape[1])
    ent[receiver, s, E_LAST_T] = slot_e[slot, last, 0]
    ent[receiver, s, E_LAST_SERIAL] = slot_e[slot, last, 1]
    ent[receiver, s, E_PREV_SERIAL] = -1.0
    if length >= 2:
        prev = _wrap(head + length - 2, slot_e.shape[1])
        ent[receiver, s, E_PREV_T] = slot_e[slot, prev, 0]
        ent[receiver, s, E_PREV_SERIAL] = slot_e[slot, prev, 1]


@njit_borrowing(cache=True)
def table_put(
    ent_n: np.ndarray, ent: np.ndarray, slot_e: np.ndarray, free_slots: np.ndarray,
    counts: np.ndarray, dead_n: np.ndarray, dead: np.ndarray, hent: np.ndarray | None,
    dedup: bool, receiver: int, sender: int, seq: int, t: float, serial: int, x: float,
    y: float,
) -> bool:  # fmt: skip
    """NeighbourTable.put of message `serial` (sender, seq, sent at t from (x, y)) at `receiver`.

    The first seven arguments are `FastTables.arrays()`, one by one (taken out of a tuple
    they would cost reference counting at every call), then the hold entries (None
    without hold: then x and y are not read); the caller makes sure there is room for
    one more sender (`FastTables.needs_room`).

    Returns:
        Whether the message was kept.
    """
    return _put(
        ent_n, ent, slot_e, free_slots, counts, dead_n, dead, hent, dedup, receiver, sender,
        seq, t, serial, x, y,
    )  # fmt: skip


@njit_borrowing(cache=True)
def table_put_waiting(
    ent_n: np.ndarray, ent: np.ndarray, slot_e: np.ndarray, free_slots: np.ndarray,
    counts: np.ndarray, dead_n: np.ndarray, dead: np.ndarray, hent: np.ndarray | None,
    dedup: bool, receiver: int, waiting: np.ndarray, count: int,
) -> None:  # fmt: skip
    """`table_put` of the messages waiting[receiver, :count] (W_* columns).

    A robot's tick: one call for all it received since the last, sorted by sender
    first (`_sort_waiting`: each sender's messages stay in their order, which is all a
    put's outcome depends on), so that one walk along the receiver's sorted entries
    finds every sender's place. The lines the puts will touch are asked for first: the
    receiver's entries, then each message's ring end, found on the entries as they are
    before the puts (a put that moves them only makes a prefetch miss its line). The
    caller makes sure there is room for `count` more senders. With hold, `waiting` has
    the NW_HOLD columns. The rows of `waiting` are left sorted.
    """
    _sort_waiting(waiting, receiver, count)
    known = ent_n[receiver]
    for s in range(known):
        prefetch(ent, (receiver, s, 0))
    keep = slot_e.shape[1]
    s = 0
    for q in range(count):
        sender = waiting[receiver, q, W_SENDER]
        while s < known and ent[receiver, s, E_SENDER] < sender:
            s += 1
        if s < known and ent[receiver, s, E_SENDER] == sender:
            if hent is not None:  # a put that appends writes the sender's hold entry
                prefetch(hent, (receiver, s, 0))
            if ent[receiver, s, E_SLOT] >= 0:
                head, length = _ring(ent, receiver, s)
                prefetch(slot_e, (int(ent[receiver, s, E_SLOT]), _wrap(head + length, keep), 0))
    s = 0
    for q in range(count):
        sender = int(waiting[receiver, q, W_SENDER])
        known = ent_n[receiver]
        while s < known and ent[receiver, s, E_SENDER] < sender:
            s += 1
        x, y = 0.0, 0.0
        if hent is not None:
            x, y = waiting[receiver, q, W_X], waiting[receiver, q, W_Y]
        _put_at(
            ent_n, ent, slot_e, free_slots, counts, dead_n, dead, hent, dedup, receiver, s,
            sender, int(waiting[receiver, q, W_SEQ]), waiting[receiver, q, W_T],
            int(waiting[receiver, q, W_SERIAL]), x, y,
        )  # fmt: skip


@njit(cache=True, inline="always")
def _sort_waiting(waiting: np.ndarray, receiver: int, count: int) -> None:
    """waiting[receiver, :count] by sender, each sender's messages in their order.

    Puts of different senders touch different entries (only which free slot each takes
    depends on their order, and no value depends on that): sorted, the puts find their
    entries in one walk along the receiver's sorted entries instead of a search each.
    """
    width = waiting.shape[2]
    for q in range(1, count):
        sender = waiting[receiver, q, W_SENDER]
        at = q
        while at > 0 and waiting[receiver, at - 1, W_SENDER] > sender:
            at -= 1
        if at == q:
            continue
        for c in range(width):  # row q to `at`, the rows between one down
            v = waiting[receiver, q, c]
            for r in range(q, at, -1):
                waiting[receiver, r, c] = waiting[receiver, r - 1, c]
            waiting[receiver, at, c] = v


@njit(cache=True, inline="always")
def _put(
    ent_n: np.ndarray, ent: np.ndarray, slot_e: np.ndarray, free_slots: np.ndarray,
    counts: np.ndarray, dead_n: np.ndarray, dead: np.ndarray, hent: np.ndarray | None,
    dedup: bool, receiver: int, sender: int, seq: int, t: float, serial: int, x: float,
    y: float,
) -> bool:  # fmt: skip
    s = _find(ent, receiver, ent_n[receiver], sender)
    return _put_at(
        ent_n, ent, slot_e, free_slots, counts, dead_n, dead, hent, dedup, receiver, s,
        sender, seq, t, serial, x, y,
    )  # fmt: skip


@njit(cache=True, inline="always")
def _put_at(
    ent_n: np.ndarray, ent: np.ndarray, slot_e: np.ndarray, free_slots: np.ndarray,
    counts: np.ndarray, dead_n: np.ndarray, dead: np.ndarray, hent: np.ndarray | None,
    dedup: bool, receiver: int, s: int, sender: int, seq: int, t: float, serial: int,
    x: float, y: float,
) -> bool:  # fmt: skip
    """`_put` with the sender's place among the receiver's entries found (`_find`).

    A sender not among them that departed (dedup) comes back with its newest seq: its
    message is dropped as the reference drops it, or it takes a new entry, as one
    heard for the first time does (the departed entry's hold had run out: no mark, no
    hold, as a new one's).
    """
    keep = slot_e.shape[1]
    count = ent_n[receiver]
    if s < count and ent[receiver, s, E_SENDER] == sender:
        if dedup:
            if seq <= ent[receiver, s, E_SEQ]:  # dropped: it does not let a held sender go
                counts[1] += 1
                return False
            ent[receiver, s, E_SEQ] = seq
        # HELD: heard again, let go (a sender none of whose messages counts has departed)
        if ent[receiver, s, E_SLOT] < 0:
            if hent is not None and ent[receiver, s, E_SLOT] == HELD:
                hent[receiver, s, H_WHEN] = math.nan  # no mark: its column held `until`
            counts[0] -= 1
            ent[receiver, s, E_SLOT] = free_slots[counts[0]]
            ent[receiver, s, E_RING] = 0.0
    else:
        if dedup:
            d = _find(dead, receiver, dead_n[receiver], sender)
            if d < dead_n[receiver] and dead[receiver, d, D_SENDER] == sender:
                if seq <= dead[receiver, d, D_SEQ]:  # dropped, as by the entry it had
                    counts[1] += 1
                    return False
                _dead_remove(dead_n, dead, receiver, d)
        for q in range(count, s, -1):
            for c in range(NE):
                ent[receiver, q, c] = ent[receiver, q - 1, c]
        if hent is not None:
            for q in range(count, s, -1):
                for c in range(NH):
                    hent[receiver, q, c] = hent[receiver, q - 1, c]
            hent[receiver, s, H_WHEN], hent[receiver, s, H_NEAR] = math.nan, 0.0
        counts[0] -= 1
        ent[receiver, s, E_SENDER], ent[receiver, s, E_SLOT] = sender, free_slots[counts[0]]
        ent[receiver, s, E_SEQ] = seq if dedup else -1
        ent[receiver, s, E_RING] = 0.0
        ent_n[receiver] = count + 1
    slot = int(ent[receiver, s, E_SLOT])
    head, length = _ring(ent, receiver, s)
    if length == 0 or ent[receiver, s, E_LAST_T] <= t:
        if length == 0:
            ent[receiver, s, E_PREV_SERIAL] = -1.0
        else:  # the newest becomes the one before (a full ring drops its oldest)
            ent[receiver, s, E_PREV_T] = ent[receiver, s, E_LAST_T]
            ent[receiver, s, E_PREV_SERIAL] = ent[receiver, s, E_LAST_SERIAL]
            if length == keep:
                head = _wrap(head + 1, keep)
                length -= 1
        pos = _wrap(head + length, keep)
        slot_e[slot, pos, 0], slot_e[slot, pos, 1] = t, serial
        _set_ring(ent, receiver, s, head, length + 1)
        ent[receiver, s, E_LAST_T], ent[receiver, s, E_LAST_SERIAL] = t, serial
        if hent is not None:  # the newest: where a hold would hold it
            hent[receiver, s, H_X], hent[receiver, s, H_Y] = x, y
        return True
    # overtaken by a later message (delays reorder them): keep the ring in send order
    if length == keep:
        head = _wrap(head + 1, keep)
        length -= 1
    pos = length
    while pos > 0 and slot_e[slot, _wrap(head + pos - 1, keep), 0] > t:
        pos -= 1
    for q in range(length, pos, -1):
        dst, src = _wrap(head + q, keep), _wrap(head + q - 1, keep)
        slot_e[slot, dst, 0], slot_e[slot, dst, 1] = slot_e[slot, src, 0], slot_e[slot, src, 1]
    dst = _wrap(head + pos, keep)
    slot_e[slot, dst, 0], slot_e[slot, dst, 1] = t, serial
    _set_ring(ent, receiver, s, head, length + 1)
    _refresh(ent, slot_e, receiver, s)
    return True


@njit(cache=True, inline="always")
def _pooled(pool: np.ndarray, serial: float) -> int:
    row = int(serial) & (pool.shape[0] - 1)
    if pool[row, MSG_SERIAL] != serial:
        raise RuntimeError("fast neighbour table: a counted message left the pool")
    return row


@njit(cache=True, inline="always")
def _depart(
    dead_n: np.ndarray, dead: np.ndarray, receiver: int, sender: float, seq: float
) -> None:  # fmt: skip
    """A sender leaves the entries with its newest seq (it was not there: see `reserve`)."""
    count = dead_n[receiver]
    d = _find(dead, receiver, count, sender)
    for q in range(count, d, -1):
        dead[receiver, q, D_SENDER] = dead[receiver, q - 1, D_SENDER]
        dead[receiver, q, D_SEQ] = dead[receiver, q - 1, D_SEQ]
    dead[receiver, d, D_SENDER], dead[receiver, d, D_SEQ] = sender, seq
    dead_n[receiver] = count + 1


@njit(cache=True, inline="always")
def _dead_remove(dead_n: np.ndarray, dead: np.ndarray, receiver: int, d: int) -> None:
    """A departed sender is back: it leaves the list of the departed."""
    count = dead_n[receiver] - 1
    for q in range(d, count):
        dead[receiver, q, D_SENDER] = dead[receiver, q + 1, D_SENDER]
        dead[receiver, q, D_SEQ] = dead[receiver, q + 1, D_SEQ]
    dead_n[receiver] = count


@njit_borrowing(cache=True)
def _prefetch_senders(
    ent: np.ndarray, pool: np.ndarray, receiver: int, count: int, lo: float, hi: float,
    hent: np.ndarray | None,
) -> None:  # fmt: skip
    """Ask for the lines `table_at` will read, all at once.

    Each sender's entry and its newest pooled message (and, with hold, its hold entry);
    where that one is meant for the next sample, the one before it. Read one sender after another,
    each would be a wait on memory.
    """
    mask = pool.shape[0] - 1
    for s in range(count):
        prefetch(ent, (receiver, s, 0))
    for s in range(count):
        if ent[receiver, s, E_SLOT] < 0 or ent[receiver, s, E_LAST_T] <= lo:
            continue
        if hent is not None:  # where the sender's mark is (a neighbour's, read at the sample)
            prefetch(hent, (receiver, s, 0))
        row = int(ent[receiver, s, E_LAST_SERIAL]) & mask
        for c in range(0, NM, CACHE_LINE // 8):
            prefetch(pool, (row, c))
        if ent[receiver, s, E_LAST_T] > hi and ent[receiver, s, E_PREV_SERIAL] >= 0:
            row = int(ent[receiver, s, E_PREV_SERIAL]) & mask
            for c in range(0, NM, CACHE_LINE // 8):
                prefetch(pool, (row, c))


@njit_borrowing(cache=True)
def table_at(
    ent_n: np.ndarray,
    ent: np.ndarray,
    slot_e: np.ndarray,
    free_slots: np.ndarray,
    counts: np.ndarray,
    dead_n: np.ndarray,
    dead: np.ndarray,
    pool: np.ndarray,
    receiver: int,
    t: float,
    ttl: float,
    mode: int,
    T: float,
    v0: float,
    gain: float,
    lefts: np.ndarray,
    nb_id: np.ndarray,
    nb_x: np.ndarray,
    nb_y: np.ndarray,
    nb_sh: np.ndarray,
    hent: np.ndarray | None,
    hold: float,
    reach: float,
    rx: float,
    ry: float,
) -> int:
    """NeighbourTable.at(t, rx, ry) at `receiver`: the neighbours into nb_*, by id; how many.

    Expired messages are forgotten, and senders left with none leave the table (with
    dedup, for the departed: their newest seq stays). `lefts[m]` is (1 - gain) ** m
    (`carry`'s decay), as far as it is tabulated. The first seven arguments are
    `FastTables.arrays()`; the caller makes sure the departed have room for every entry.

    With hold entries (hold > 0), as the reference: a sender whose newest message expires is held
    (E_SLOT HELD, until `hent`'s H_WHEN) if it was marked within `reach`, or never
    marked, and its mark goes; a sender whose newest message is new since it was marked
    is marked anew, from the position handed to the law and the receiver's (rx, ry). A
    sender held, its slot gone, stays in the table until its hold runs out.
    """
    keep = slot_e.shape[1]
    lo = t - ttl * T
    hi = t - MEANT_AGE * T
    count = ent_n[receiver]
    _prefetch_senders(ent, pool, receiver, count, lo, hi, hent)
    kept = 0
    m = 0
    for s in range(count):
        live = ent[receiver, s, E_SLOT] >= 0
        if live and ent[receiver, s, E_LAST_T] <= lo:  # all it holds has expired
            free_slots[counts[0]] = int(ent[receiver, s, E_SLOT])
            counts[0] += 1
            ent[receiver, s, E_SLOT] = -1.0
            live = False
            if hent is not None:
                if _hold_expired(hent, receiver, s, ent[receiver, s, E_LAST_T], ttl + hold, T, t):
                    ent[receiver, s, E_SLOT] = HELD
            if ent[receiver, s, E_SLOT] != HELD:  # not held: the sender leaves
                if ent[receiver, s, E_SEQ] >= 0:
                    _depart(dead_n, dead, receiver, ent[receiver, s, E_SENDER],
                            ent[receiver, s, E_SEQ])  # fmt: skip
                continue
        elif hent is not None:
            if ent[receiver, s, E_SLOT] == HELD and not hent[receiver, s, H_WHEN] > t:
                if ent[receiver, s, E_SEQ] >= 0:  # its hold ran out: it leaves
                    _depart(dead_n, dead, receiver, ent[receiver, s, E_SENDER],
                            ent[receiver, s, E_SEQ])  # fmt: skip
                continue
        if kept != s:
            for c in range(NE):
                ent[receiver, kept, c] = ent[receiver, s, c]
            if hent is not None:
                for c in range(NH):
                    hent[receiver, kept, c] = hent[receiver, s, c]
        s = kept
        kept += 1
        if not live:
            continue
        a = _pooled(pool, ent[receiver, s, E_LAST_SERIAL])
        b = a
        if ent[receiver, s, E_LAST_T] > hi and ent[receiver, s, E_PREV_SERIAL] >= 0:
            # the newest is meant for the next sample: the newest sent by hi, if it counts
            if ent[receiver, s, E_PREV_T] <= hi:
                if ent[receiver, s, E_PREV_T] > lo:
                    b = _pooled(pool, ent[receiver, s, E_PREV_SERIAL])
            else:
                slot = int(ent[receiver, s, E_SLOT])
                head, length = _ring(ent, receiver, s)
                for q in range(length - 3, -1, -1):
                    pos = _wrap(head + q, keep)
                    if slot_e[slot, pos, 0] <= hi:
                        if slot_e[slot, pos, 0] > lo:
                            b = _pooled(pool, slot_e[slot, pos, 1])
                        break
        x, y = pool[a, MSG_X], pool[a, MSG_Y]
        if mode == PREDICTED:
            dx, dy = _carry_cached(
                pool[a, MSG_VX], pool[a, MSG_VY], pool[a, MSG_COS], pool[a, MSG_SIN],
                t - pool[a, MSG_T], T, v0, gain, lefts,
            )  # fmt: skip
            x, y = x + dx, y + dy
        elif mode == CARRIED:
            dt = t - pool[a, MSG_T]
            x, y = x + pool[a, MSG_VX] * dt, y + pool[a, MSG_VY] * dt
        nb_id[m] = int(ent[receiver, s, E_SENDER])
        nb_x[m], nb_y[m] = x, y
        for c in range(NS):
            nb_sh[m, c] = pool[b, MSG_SHARED + c]
        m += 1
        if hent is not None:
            if hent[receiver, s, H_WHEN] != ent[receiver, s, E_LAST_T]:
                # its newest is new since the last mark (NaN: never marked): mark it
                hent[receiver, s, H_WHEN] = ent[receiver, s, E_LAST_T]
                hent[receiver, s, H_NEAR] = 1.0 if _within(x - rx, y - ry, reach) else 0.0
    ent_n[receiver] = kept
    return m


@njit(cache=True, inline="always")
def _within(dx: float, dy: float, reach: float) -> bool:
    """math.hypot(dx, dy) <= reach, decided on the squares where they are clear of reach.

    Clear by far more than their rounding (1e-9 against 1e-16): only near reach, or
    where a square overflows, is the hypot computed (`py_hypot`, CPython's, bit for bit).
    """
    if reach > 0.0:
        d2, r2 = dx * dx + dy * dy, reach * reach
        if d2 < r2 * (1.0 - 1e-9):
            return True
        if d2 > r2 * (1.0 + 1e-9):
            return False
    return py_hypot(dx, dy) <= reach


@njit(cache=True, inline="always")
def _within_reach(hent: np.ndarray, receiver: int, s: int) -> bool:
    """NeighbourTable._within_reach: marked within reach, or never marked."""
    return math.isnan(hent[receiver, s, H_WHEN]) or hent[receiver, s, H_NEAR] != 0.0


@njit(cache=True, inline="always")
def _hold_expired(
    hent: np.ndarray, receiver: int, s: int, last_t: float, periods: float, T: float, t: float
) -> bool:  # fmt: skip
    """NeighbourTable._hold at t: the newest message (sent at last_t) expired; held after t?

    `periods` is ttl + hold. The mark goes either way; if held, H_WHEN is until when.
    """
    until = last_t + periods * T
    held = _within_reach(hent, receiver, s) and until > t
    hent[receiver, s, H_WHEN] = until if held else math.nan
    return held


@njit_borrowing(cache=True)
def table_held(
    ent_n: np.ndarray, ent: np.ndarray, hent: np.ndarray, receiver: int, t: float, T: float,
    held_id: np.ndarray, held_x: np.ndarray, held_y: np.ndarray, held_quiet: np.ndarray,
) -> int:  # fmt: skip
    """NeighbourTable.held(t) at `receiver` (after `table_at` at t): into held_*, by id; how many.

    A sender still counted but silent for HOLD_AFTER periods and within reach, and a
    sender held past its messages until after t, each at where its newest message said
    it was. Only with hold > 0. `held_quiet` is 1.0 for one in NeighbourTable.quiet(t)
    (silent for WITNESS_SILENCE periods, or held past its messages), else 0.0.
    """
    silent = t - HOLD_AFTER * T
    quiet = t - WITNESS_SILENCE * T
    g = 0
    for s in range(ent_n[receiver]):
        slot = ent[receiver, s, E_SLOT]
        if slot >= 0:
            if not (ent[receiver, s, E_LAST_T] <= silent and _within_reach(hent, receiver, s)):
                continue
        elif slot != HELD or not hent[receiver, s, H_WHEN] > t:
            continue
        held_id[g] = int(ent[receiver, s, E_SENDER])
        held_x[g], held_y[g] = hent[receiver, s, H_X], hent[receiver, s, H_Y]
        held_quiet[g] = 1.0 if slot < 0 or ent[receiver, s, E_LAST_T] <= quiet else 0.0
        g += 1
    return g


@njit(cache=True, inline="always")
def _carry_cached(
    vx: float,
    vy: float,
    cos_psi: float,
    sin_psi: float,
    dt: float,
    T: float,
    v0: float,
    gain: float,
    lefts: np.ndarray,
) -> tuple[float, float]:
    """agents.neighbours.carry, with cos/sin of psi and the decay's powers looked up.

    The same operations on the same values: cos and sin were taken of the same psi,
    and `lefts` holds what `(1.0 - gain) ** m` gives (C's pow, as Python's float **).
    """
    drift_x, drift_y = v0 * cos_psi, v0 * sin_psi
    ux, uy = vx - drift_x, vy - drift_y
    periods = (dt if dt > 0.0 else 0.0) / T  # Python's max(0.0, dt)
    m = math.floor(periods)
    if m == 0:
        left = 1.0
    elif m < lefts.shape[0]:
        left = lefts[m]
    else:
        left = (1.0 - gain) ** float(m)
    share = (1.0 - left) / gain + left * (periods - m)
    return drift_x * dt + ux * T * share, drift_y * dt + uy * T * share


@njit(cache=True)
def decay_powers(gain: float, count: int) -> np.ndarray:
    """(1 - gain) ** m for m < count, computed as `carry` computes it (C's pow)."""
    out = np.ones(count)
    for m in range(1, count):
        out[m] = (1.0 - gain) ** float(m)
    return out


@njit_borrowing(cache=True)
def table_clear(
    ent_n: np.ndarray, ent: np.ndarray, free_slots: np.ndarray, counts: np.ndarray,
    dead_n: np.ndarray, receiver: int,
) -> None:  # fmt: skip
    """Forget everything `receiver` holds, newest seqs included (its process died)."""
    for s in range(ent_n[receiver]):
        if ent[receiver, s, E_SLOT] >= 0:
            free_slots[counts[0]] = int(ent[receiver, s, E_SLOT])
            counts[0] += 1
    ent_n[receiver] = 0
    dead_n[receiver] = 0


class FastTables:
    """Every robot's neighbour table as arrays, and the pool of broadcasts they point into.

    The kernels take `arrays()`; this class owns the arrays and grows them.

    Args:
        n: number of robots (receivers, and senders).
        memory: how every robot keeps its neighbours' messages.
        pool_size: broadcasts the pool must hold (at least those of one ttl); rounded up
            to a power of two.
        senders: initial room per receiver for the senders it holds (64: a receiver's
            entries fill one page; the pages are zeroed only where written, `sparse_zeros`).
        reach: with `memory.hold`, only a sender marked within this distance of the
            receiver is held, m (`NeighbourTable`'s reach).
    """

    def __init__(
        self, n: int, memory: Memory, pool_size: int, senders: int = 64, reach: float = math.inf
    ) -> None:
        self.n = n
        self.memory = memory
        self.hold = memory.hold
        self.reach = reach
        self.keep = keep_of(memory)
        if self.keep >= RING_SHIFT:
            raise ValueError(f"fast neighbour table: a ttl of {memory.ttl} keeps too many messages")
        self.mode = position_mode(memory)
        self.ent_n = np.zeros(n, dtype=np.int64)
        self.ent = sparse_zeros((n, senders, NE))
        # the hold entries, beside the entries; None without hold (the kernels without it)
        self.hent = sparse_zeros((n, senders, NH)) if self.holding else None
        slots = max(16, n * senders // 2)
        self.slot_e = aligned_zeros((slots, self.keep, 2))
        self.dead_n = np.zeros(n, dtype=np.int64)  # departed senders' newest seqs (dedup)
        self.dead = sparse_zeros((n, senders, ND))
        self.free_slots = np.arange(slots, dtype=np.int64)[::-1].copy()
        self.counts = np.array([slots, 0], dtype=np.int64)  # free slots, dropped by dedup
        size = 1 << max(4, (pool_size - 1).bit_length())
        self.pool = aligned_zeros((size, NM))
        self.pool[:, MSG_SERIAL] = -1.0

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The tables' arrays, as the kernels take them (`tab`)."""
        return (
            self.ent_n, self.ent, self.slot_e, self.free_slots, self.counts, self.dead_n,
            self.dead,
        )  # fmt: skip

    @property
    def holding(self) -> bool:
        """Whether the tables hold silent senders (`Memory.hold` > 0)."""
        return self.hold > 0.0

    @property
    def waiting_columns(self) -> int:
        """The columns of a message waiting for `table_put_waiting` (NW, or NW_HOLD)."""
        return NW_HOLD if self.holding else NW

    @property
    def dropped(self) -> int:
        """Messages dropped by dedup so far."""
        return int(self.counts[1])

    def needs_room(self, receiver: int, more: int) -> bool:
        """Whether `more` new senders might not fit at `receiver` (or not all depart)."""
        senders = self.ent_n[receiver] + more
        return bool(
            senders > self.ent.shape[1]
            or self.counts[0] < more
            or self.dead_n[receiver] + senders > self.dead.shape[1]
        )

    def reserve(self, receiver: int, more: int) -> None:
        """Make room for `more` new senders at `receiver`, and for all of them to depart."""
        departed = int(self.dead_n[receiver] + self.ent_n[receiver]) + more
        if departed > self.dead.shape[1]:
            self.dead = widened(self.dead, max(2 * self.dead.shape[1], departed), self.dead_n)
        if self.ent_n[receiver] + more > self.ent.shape[1]:
            width = max(2 * self.ent.shape[1], int(self.ent_n[receiver]) + more)
            if self.hent is not None:
                self.hent = widened(self.hent, width, self.ent_n)
            self.ent = widened(self.ent, width, self.ent_n)
        free = int(self.counts[0])
        if free < more:
            old = self.slot_e.shape[0]
            size = max(2 * old, old + more)
            self.slot_e = _lengthen(self.slot_e, size)
            added = np.arange(size - 1, old - 1, -1, dtype=np.int64)
            self.free_slots = np.concatenate(
                [added, self.free_slots[:free], np.zeros(old - free, dtype=np.int64)]
            )
            self.counts[0] = free + len(added)

    # ------------------------------------------------------ one message at a time (tests)

    def pool_message(self, serial: int, msg: Heard, shared_row: np.ndarray) -> None:
        """Write broadcast `serial` into the pool."""
        row = serial & (self.pool.shape[0] - 1)
        psi = float(shared_row[PSI])
        self.pool[row, :MSG_SHARED] = (
            msg.x, msg.y, msg.vx, msg.vy, msg.t, _cos(psi), _sin(psi), serial
        )  # fmt: skip
        self.pool[row, MSG_SHARED:] = shared_row

    def put(self, receiver: int, msg: Heard, serial: int) -> bool:
        """NeighbourTable.put of pooled broadcast `serial` (= msg) at `receiver`."""
        self.reserve(receiver, 1)
        kept = table_put(
            *self.arrays(), self.hent, self.memory.dedup, receiver, msg.id, msg.seq, msg.t,
            serial, msg.x, msg.y,
        )  # fmt: skip
        return bool(kept)

    def at(
        self, receiver: int, t: float, T: float, v0: float, gain: float, x: float = 0.0,
        y: float = 0.0,
    ) -> list[NeighbourMsg]:  # fmt: skip
        """NeighbourTable.at(t, x, y) at `receiver`, as the reference's NeighbourMsg list."""
        width = self.ent.shape[1]
        nb_id = np.zeros(width, dtype=np.int64)
        nb_x, nb_y = np.zeros(width), np.zeros(width)
        nb_sh = np.zeros((width, NS))
        lefts = decay_powers(gain, int(self.memory.ttl) + 4)
        self.reserve(receiver, 0)
        m = table_at(
            *self.arrays(), self.pool, receiver, t, self.memory.ttl,
            self.mode, T, v0, gain, lefts, nb_id, nb_x, nb_y, nb_sh,
            self.hent, self.hold, self.reach, x, y,
        )  # fmt: skip
        return [
            NeighbourMsg(int(nb_id[c]), float(nb_x[c]), float(nb_y[c]), unpack(nb_sh[c]))
            for c in range(m)
        ]

    def held(self, receiver: int, t: float, T: float) -> list[tuple[int, float, float]]:
        """NeighbourTable.held(t) at `receiver` (after `at`): (id, x, y) of each, by id.

        The law uses only a held neighbour's id and position, all the table keeps of it.
        """
        return [(i, x, y) for i, x, y, _ in self._held(receiver, t, T)]

    def quiet(self, receiver: int, t: float, T: float) -> list[int]:
        """NeighbourTable.quiet(t) at `receiver` (after `at`): the quiet held senders' ids."""
        return [i for i, _, _, quiet in self._held(receiver, t, T) if quiet]

    def _held(self, receiver: int, t: float, T: float) -> list[tuple[int, float, float, bool]]:
        """`table_held` at `receiver`: (id, x, y, quiet) of each held sender, by id."""
        if self.hent is None:
            return []
        width = self.ent.shape[1]
        held_id = np.zeros(width, dtype=np.int64)
        held_x, held_y, held_quiet = np.zeros(width), np.zeros(width), np.zeros(width)
        g = table_held(
            self.ent_n, self.ent, self.hent, receiver, t, T, held_id, held_x, held_y, held_quiet
        )
        return [
            (int(held_id[c]), float(held_x[c]), float(held_y[c]), held_quiet[c] != 0.0)
            for c in range(g)
        ]

    def clear(self, receiver: int) -> None:
        """A fresh table at `receiver` (a restarted process)."""
        table_clear(self.ent_n, self.ent, self.free_slots, self.counts, self.dead_n, receiver)


@njit(cache=True)
def _cos(x: float) -> float:
    return math.cos(x)


@njit(cache=True)
def _sin(x: float) -> float:
    return math.sin(x)


def _lengthen(a: np.ndarray, size: int) -> np.ndarray:
    out = aligned_zeros((size, *a.shape[1:]))
    out[: a.shape[0]] = a
    return out


def sparse_zeros(shape: tuple[int, ...]) -> np.ndarray:
    """A float64 array of zeros in memory of its own, whose pages are zeroed when written.

    For rows as wide as the widest robot's (a table's entries, the departed, a batch),
    mostly never written. numpy asks for huge pages on a large array, and the kernel then
    zeroes 2 MB at the first write to any line of it: at n = 10,000 that zeroing was 12%
    of a run's CPU. An anonymous map asks for none; its pages start on a cache line too.
    """
    count = math.prod(shape)
    buffer = mmap.mmap(-1, max(count, 1) * 8)
    return np.frombuffer(buffer, count=count).reshape(shape)


def widened(rows: np.ndarray, width: int, counts: np.ndarray) -> np.ndarray:
    """`rows` (robot, place, column) `width` places wide, rows[i, :counts[i]] copied.

    Only the places in use are copied: the rest of a row is never read, and left unwritten
    its pages are never zeroed (`sparse_zeros`).
    """
    out = sparse_zeros((rows.shape[0], width, rows.shape[2]))
    _copy_used(rows, out, counts)
    return out


@njit(cache=True)
def _copy_used(rows: np.ndarray, out: np.ndarray, counts: np.ndarray) -> None:
    for i in range(rows.shape[0]):
        for s in range(counts[i]):
            for c in range(rows.shape[2]):
                out[i, s, c] = rows[i, s, c]


def aligned_zeros(shape: tuple[int, ...]) -> np.ndarray:
    """A float64 array of zeros whose data starts on a cache line.

    A table entry (NE floats) or a pooled row (NM) is then whole lines, never split
    across one more line than its size needs.
    """
    count = math.prod(shape)
    raw = np.zeros(count + CACHE_LINE // 8)
    start = (-raw.ctypes.data % CACHE_LINE) // 8
    return raw[start : start + count].reshape(shape)
