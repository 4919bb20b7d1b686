"""The event simulator compiled: `world.eventsim.EventSimulator`, event for event, in numba.

`EventSimulator` is the specification; `FastEventSimulator` takes the same settings,
channel and log and returns the same `RunResult`: the same events in the same order
(a 4-ary heap on the reference's key: time, kind, push order), the same channel
decisions (world.fastchannel), neighbour tables (agents.fasttable) and law
(agents.fastlaw), and the same floating-point operations in the same order, so the
same positions and variables bit for bit. The whole event loop runs compiled; it
returns to Python at every period, where the tracker, the log and the progress run as
the reference runs them, on arrays instead of a Python object per robot. With
`agent.hold` the tables hold silent neighbours as the reference's do and the law
takes them (`agents.fastlaw.law_step_held_at`); without it none of that runs.

Who is in range of a broadcast is found on a grid of cells rebuilt every period: no
robot moves faster than vmax, so a cell of r + 2 vmax T holds every robot within r of
one in the next cell until the next period; the test itself is the reference's
`np.hypot(dx, dy) <= r` (C's hypot, as numpy calls it), decided on the squares when
they are clear of r by far more than rounding. Every structure grows on demand (the
kernel stops before an event that might not fit, Python grows it, the kernel goes on),
and none is n x n: memory grows with n times the neighbours.

At a thousand robots the tables, rings and pool no longer fit in a core's cache, and
what a robot's tick and sample read is scattered over them: the kernel asks for those
lines ahead (`agents.prefetch`) and its helpers count no references
(`agents.jit.njit_borrowing`), whose atomic operations would wait on every store in
flight. Neither changes a value: the runs stay bit for bit the reference's.
"""

from __future__ import annotations

import math

import numpy as np
from numba.typed import Dict

from zenform.agents.fastlaw import (
    NS,
    PSI,
    STAGE,
    law_step_at,
    law_step_held_at,
    pack,
    params_vector,
    py_hypot,
    unpack_all,
)
from zenform.agents.fasttable import (
    MSG_COS,
    MSG_SERIAL,
    MSG_SHARED,
    MSG_SIN,
    MSG_T,
    MSG_VX,
    MSG_VY,
    MSG_X,
    MSG_Y,
    W_SENDER,
    W_SEQ,
    W_SERIAL,
    W_T,
    W_X,
    W_Y,
    FastTables,
    aligned_zeros,
    decay_powers,
    sparse_zeros,
    table_at,
    table_clear,
    table_held,
    table_put_waiting,
    widened,
)
from zenform.agents.jit import njit, njit_borrowing
from zenform.agents.prefetch import prefetch
from zenform.agents.state import STAGE_RECTANGLE, AgentState
from zenform.world.asyncworld import TICK_LEAD, RunResult
from zenform.world.channel import FaultChannel, PerfectChannel
from zenform.world.eventsim import EventSettings, Progress
from zenform.world.fastchannel import FastChannel, pose_noise, send, uniform3
from zenform.world.fastsim import agents_record_rows, stage_one_view_rows
from zenform.world.interrupts import signals_held
from zenform.world.runlog import DELIVERED, DUPLICATE, LOST, LogWriter
from zenform.world.spatial import neighbourhoods
from zenform.world.tracking import RunTracker

# Event kinds, in the order they happen at equal times (world.eventsim's).
_OUTAGE, _PERIOD, _TICK, _ARRIVAL, _SAMPLE = range(5)
_KIND_SHIFT = 56  # heap key: kind << 56 | push order
_ORDER_MASK = (1 << _KIND_SHIFT) - 1

# What the kernel returns.
_AT_PERIOD, _AT_END, _NEEDS_ROOM = 0, 1, 2

# Columns of the robots' float state.
(R_HX, R_HY, R_HS, R_VX, R_VY, R_PT, R_PX, R_PY, R_PVX, R_PVY, R_SAMPLED,
 R_LT, R_LX, R_LY, R_LVX, R_LVY) = range(16)  # fmt: skip
NRF = 16
# Columns of the robots' int state.
I_ALIVE, I_PAUSED, I_POSE, I_SAMPLED, I_LAST, I_CALM, I_TAKEN = range(7)
NRI = 7
# Columns of the clocks: phase, rate, jitter, T.
C_PHASE, C_RATE, C_JITTER, C_T = range(4)

# Counters.
(N_ORDER, N_SERIAL, N_HEAP, N_REC_FREE, N_BATCH_MAX, N_SENT, N_DELIVERED, N_DROPPED,
 N_DECISIONS, N_RECORDS, N_PERIOD, N_LOGGING) = range(12)  # fmt: skip
NCTR = 12
# Scalars: the time of the last event, the period's time, the law's T, r, vmax, the
# pose weight, duration, v0 and gain of the tables' extrapolation, ttl, the cell size,
# the tables' hold (periods; 0: none), the reach of a held sender (m) and the start hold
# (samples).
(S_NOW, S_PERIOD_T, S_T, S_R, S_VMAX, S_WEIGHT, S_DURATION, S_V0, S_GAIN, S_TTL, S_CELL,
 S_HOLD, S_REACH, S_START_HOLD) = range(14)  # fmt: skip
NSC = 14

# Log records buffered between periods: timing and nemesis, in the order they happen.
LOG_TIMING, LOG_NEMESIS = 0, 1
_NO_DELAY = math.nan  # a lost message's delay (the log's None)

_OUTAGE_KINDS = ("kill", "pause")
_PHASES = ("down", "up")
_MOVE_MARGIN = 1e-6  # relative slack on vmax T in the grid's cell size

Arr = np.ndarray


# ---------------------------------------------------------------------------- the heap


@njit(cache=True, inline="always")
def _before(ta: float, ka: int, tb: float, kb: int) -> bool:
    return ta < tb or (ta == tb and ka < kb)


@njit_borrowing(cache=True)
def _push(
    heap_t: Arr, heap_k: Arr, heap_r: Arr, rec: Arr, rec_t: Arr, rec_free: Arr, ctr: Arr,
    t: float, kind: int, robot: int, k: int, a: int, b: int, mt: float,
) -> int:  # fmt: skip
    """Push an event (the reference's `_push`: the next push order breaks ties); its record."""
    ctr[N_ORDER] += 1
    key = (kind << _KIND_SHIFT) | ctr[N_ORDER]
    ctr[N_REC_FREE] -= 1
    r = rec_free[ctr[N_REC_FREE]]
    rec[r, 0], rec[r, 1], rec[r, 2], rec[r, 3] = robot, k, a, b
    rec_t[r] = mt
    pos = ctr[N_HEAP]
    ctr[N_HEAP] += 1
    while pos > 0:
        parent = (pos - 1) >> 2
        if _before(t, key, heap_t[parent], heap_k[parent]):
            heap_t[pos], heap_k[pos], heap_r[pos] = heap_t[parent], heap_k[parent], heap_r[parent]
            pos = parent
        else:
            break
    heap_t[pos], heap_k[pos], heap_r[pos] = t, key, r
    return r


@njit_borrowing(cache=True)
def _pop(heap_t: Arr, heap_k: Arr, heap_r: Arr, ctr: Arr) -> tuple[float, int, int]:
    """Remove the earliest event; its (time, key, record).

    Four children a node: half the depth of a binary heap, and a node's children side by
    side, in one or two cache lines (at n = 10,000 the heap is beyond L2). Keys are
    unique (push order), so any heap pops the same events in the same order.
    """
    t, key, r = heap_t[0], heap_k[0], heap_r[0]
    size = ctr[N_HEAP] - 1
    ctr[N_HEAP] = size
    if size > 0:
        lt, lk, lr = heap_t[size], heap_k[size], heap_r[size]
        pos = 0
        while True:
            first = 4 * pos + 1
            if first >= size:
                break
            best = first
            for child in range(first + 1, min(first + 4, size)):
                if _before(heap_t[child], heap_k[child], heap_t[best], heap_k[best]):
                    best = child
            if _before(heap_t[best], heap_k[best], lt, lk):
                heap_t[pos], heap_k[pos], heap_r[pos] = heap_t[best], heap_k[best], heap_r[best]
                pos = best
            else:
                break
        heap_t[pos], heap_k[pos], heap_r[pos] = lt, lk, lr
    return t, key, r


# ---------------------------------------------------------------------------- clocks


@njit_borrowing(cache=True)
def _clock_time(clocks: Arr, clock_keys: Arr, robot: int, k: int) -> float:
    """SampleClock.time(k) of `robot`, the same operations."""
    t = clocks[robot, C_PHASE] + k * clocks[robot, C_T] * (1.0 + clocks[robot, C_RATE])
    jitter = clocks[robot, C_JITTER]
    if jitter != 0.0:
        u = uniform3(clock_keys[robot], robot, k, 0)
        t += jitter * clocks[robot, C_T] * (2.0 * u - 1.0)
    return t if t > 0.0 else 0.0


# ---------------------------------------------------------------------------- the grid


@njit(cache=True)
def _build_grid(
    pos: Arr, n: int, cell: float, grid_f: Arr, cell_of: Arr, cell_start: Arr, cell_items: Arr
) -> None:
    """Bucket every robot by its cell (counting sort, ascending ids in each cell).

    grid_f holds x0, y0, the cell size and the columns and rows of cells; cell_start
    must have room for the cells plus one (the caller sizes it, see `_grid_shape`).
    """
    x0, y0 = pos[0, 0], pos[0, 1]
    x1, y1 = x0, y0
    for i in range(n):
        x0, x1 = min(x0, pos[i, 0]), max(x1, pos[i, 0])
        y0, y1 = min(y0, pos[i, 1]), max(y1, pos[i, 1])
    cols = int((x1 - x0) / cell) + 1
    rows = int((y1 - y0) / cell) + 1
    while cols * rows + 1 > cell_start.shape[0]:  # a scattered swarm: coarser cells
        cell *= 2.0
        cols = int((x1 - x0) / cell) + 1
        rows = int((y1 - y0) / cell) + 1
    grid_f[0], grid_f[1], grid_f[2], grid_f[3], grid_f[4] = x0, y0, cell, cols, rows
    cells = cols * rows
    for c in range(cells + 1):
        cell_start[c] = 0
    for i in range(n):
        cx = min(int((pos[i, 0] - x0) / cell), cols - 1)
        cy = min(int((pos[i, 1] - y0) / cell), rows - 1)
        c = cy * cols + cx
        cell_of[i] = c
        cell_start[c + 1] += 1
    for c in range(cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:cells].copy()
    for i in range(n):
        c = cell_of[i]
        cell_items[fill[c]] = i
        fill[c] += 1


@njit_borrowing(cache=True)
def _positions_at(rf: Arr, n: int, t: float, pos: Arr) -> None:
    """`ZeroOrderHold.advance_to(t)`: every robot's true position at t, into pos."""
    for i in range(n):
        dt = t - rf[i, R_HS]
        pos[i, 0] = rf[i, R_HX] + rf[i, R_VX] * dt
        pos[i, 1] = rf[i, R_HY] + rf[i, R_VY] * dt


@njit_borrowing(cache=True)
def _connected(
    pos: Arr, n: int, r: float, grid_f: Arr, cell_of: Arr, cell_start: Arr, cell_items: Arr,
    parent: Arr,
) -> bool:  # fmt: skip
    """Whether the r-disk graph is surely connected (links clearly within r only).

    False means "not sure": the caller asks the reference's test.
    """
    if n <= 1:
        return True
    for i in range(n):
        parent[i] = i
    r2 = r * r * (1.0 - 1e-9)
    cols, rows = int(grid_f[3]), int(grid_f[4])
    components = n
    for i in range(n):
        c = cell_of[i]
        cx, cy = c % cols, c // cols
        for gy in range(max(cy - 1, 0), min(cy + 2, rows)):
            for gx in range(max(cx - 1, 0), min(cx + 2, cols)):
                g = gy * cols + gx
                for q in range(cell_start[g], cell_start[g + 1]):
                    j = cell_items[q]
                    if j <= i:
                        continue
                    dx, dy = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1]
                    if dx * dx + dy * dy >= r2:
                        continue
                    a, b = i, j
                    while parent[a] != a:
                        parent[a] = parent[parent[a]]
                        a = parent[a]
                    while parent[b] != b:
                        parent[b] = parent[parent[b]]
                        b = parent[b]
                    if a != b:
                        parent[a] = b
                        components -= 1
    return components == 1


# ---------------------------------------------------------------------------- the loop


@njit_borrowing(cache=True)
def _hold(rf: Arr, i: int, t: float, vx: float, vy: float, vmax: float) -> None:
    """Robot i applies (vx, vy), clipped to vmax, from time t (s)."""
    dt = t - rf[i, R_HS]
    x, y = rf[i, R_HX] + rf[i, R_VX] * dt, rf[i, R_HY] + rf[i, R_VY] * dt
    rf[i, R_HX], rf[i, R_HY], rf[i, R_HS] = x, y, t
    speed = py_hypot(vx, vy)
    if speed > vmax:
        vx, vy = vx * vmax / speed, vy * vmax / speed
    rf[i, R_VX], rf[i, R_VY] = vx, vy


@njit(cache=True, inline="always")
def _batch_append(
    batch_n: Arr,
    batch: Arr,
    ctr: Arr,
    j: int,
    serial: int,
    sender: int,
    seq: int,
    mt: float,
) -> None:
    """A message reaches robot j: it waits in j's batch (in order) until j's tick."""
    q = batch_n[j]
    batch[j, q, W_SERIAL], batch[j, q, W_SENDER], batch[j, q, W_SEQ] = serial, sender, seq
    batch[j, q, W_T] = mt
    batch_n[j] = q + 1
    if q + 1 > ctr[N_BATCH_MAX]:
        ctr[N_BATCH_MAX] = q + 1


@njit(cache=True, inline="always")
def _batch_where(batch_n: Arr, batch: Arr, j: int, x: float, y: float) -> None:
    """With hold: where the sender of the message last appended to j's batch said it was."""
    q = batch_n[j] - 1
    batch[j, q, W_X], batch[j, q, W_Y] = x, y


@njit(cache=True)
def _run(
    sc: Arr, ctr: Arr, rf: Arr, ri: Arr, shared: Arr, initial: Arr, clocks: Arr,
    clock_keys: Arr, P: Arr,
    heap_t: Arr, heap_k: Arr, heap_r: Arr, rec: Arr, rec_t: Arr, rec_free: Arr, rec_xy: Arr,
    batch_n: Arr, batch: Arr,
    ent_n: Arr, ent: Arr, slot_e: Arr, free_slots: Arr, counts: Arr, dead_n: Arr, dead: Arr,
    hent: Arr | None,
    dedup: bool, mode: int, lefts: Arr, pool: Arr,
    key: np.uint64, fp: Arr, ip: Arr, cut_start: Arr, cut_end: Arr, cut_member: Arr,
    chains: Dict, noise_key: np.uint64, sigma: float,
    outages: Arr,
    grid_f: Arr, cell_of: Arr, cell_start: Arr, cell_items: Arr, pos: Arr,
    in_range: Arr, out_recv: Arr, out_delay: Arr, out_lost: Arr,
    nb_idx: Arr, nb_id: Arr, nb_x: Arr, nb_y: Arr, nb_sh: Arr, out_row: Arr,
    held_id: Arr, held_x: Arr, held_y: Arr, held_quiet: Arr,
    dec: Arr, dec_delay: Arr, logs: Arr, log_f: Arr,
) -> int:  # fmt: skip
    """Run events until the next period's (handled, its successor pushed), or the end.

    Returns `_AT_PERIOD` with the period's k and time in ctr/sc, `_AT_END` when the next
    event is past the duration, or `_NEEDS_ROOM` (before an event) when some structure
    might not fit the next event: the caller grows it and calls again. Every array is
    an argument of its own: arrays taken out of tuples cost reference counting (atomic
    operations) wherever they are used in the loop, a third of the time.

    With hold (hent, the tables' hold entries, not None; numba compiles the loop for
    each case apart) a delayed message's record keeps where its sender said it was
    (rec_xy) and so does the batch (its W_X, W_Y columns): the table copies it out when
    the message is put, the pool's row may be gone before it expires.
    """
    n = rf.shape[0]
    T, r, vmax, weight = sc[S_T], sc[S_R], sc[S_VMAX], sc[S_WEIGHT]
    ttl, v0, gain = sc[S_TTL], sc[S_V0], sc[S_GAIN]
    hold, reach, start_hold = sc[S_HOLD], sc[S_REACH], sc[S_START_HOLD]
    logging = ctr[N_LOGGING] != 0
    r2_in, r2_out = r * r * (1.0 - 1e-9), r * r * (1.0 + 1e-9)
    while True:
        # room for the worst next event: a sample reaching everyone, twice
        if (
            ctr[N_HEAP] + 2 * n + 4 > heap_t.shape[0]
            or ctr[N_REC_FREE] < 2 * n + 4
            or ctr[N_BATCH_MAX] + 2 > batch.shape[1]
            or (logging and ctr[N_DECISIONS] + 2 * n + 2 > dec.shape[0])
            or (logging and ctr[N_RECORDS] + 2 > logs.shape[0])
        ):
            return _NEEDS_ROOM
        t, hkey, h = heap_t[0], heap_k[0], heap_r[0]
        kind = hkey >> _KIND_SHIFT
        robot = rec[h, 0]
        if kind == _TICK and ri[robot, I_ALIVE] != 0:
            more = batch_n[robot]
            senders = ent_n[robot] + more
            if (
                senders > ent.shape[1]
                or counts[0] < more
                or dead_n[robot] + senders > dead.shape[1]
            ):
                return _NEEDS_ROOM
        elif kind == _SAMPLE and dead_n[robot] + ent_n[robot] > dead.shape[1]:
            return _NEEDS_ROOM
        if t > sc[S_DURATION]:
            return _AT_END
        _pop(heap_t, heap_k, heap_r, ctr)
        if ctr[N_HEAP] > 0:  # the next event's record, most likely, while this one runs
            prefetch(rec, (heap_r[0], 0))
        k, a, b, mt = rec[h, 1], rec[h, 2], rec[h, 3], rec_t[h]
        rec_free[ctr[N_REC_FREE]] = h
        ctr[N_REC_FREE] += 1
        sc[S_NOW] = t
        if kind == _PERIOD:
            ctr[N_PERIOD] = k
            sc[S_PERIOD_T] = t
            _positions_at(rf, n, t, pos)
            _build_grid(pos, n, sc[S_CELL], grid_f, cell_of, cell_start, cell_items)
            ctr[N_BATCH_MAX] = batch_n.max()
            _push(heap_t, heap_k, heap_r, rec, rec_t, rec_free, ctr, (k + 1) * T, _PERIOD,
                  -1, k + 1, 0, 0, 0.0)  # fmt: skip
            return _AT_PERIOD
        if kind == _TICK:
            i = robot
            nxt = _clock_time(clocks, clock_keys, i, k + 1) - TICK_LEAD * T
            _push(heap_t, heap_k, heap_r, rec, rec_t, rec_free, ctr, nxt if nxt > t else t,
                  _TICK, i, k + 1, 0, 0, 0.0)  # fmt: skip
            if ri[i, I_ALIVE] == 0:
                batch_n[i] = 0
                continue
            vx, vy = rf[i, R_VX], rf[i, R_VY]
            dt = t - rf[i, R_HS]
            x, y = rf[i, R_HX] + vx * dt, rf[i, R_HY] + vy * dt
            dx, dy = pose_noise(noise_key, sigma, i, k)
            rf[i, R_PT], rf[i, R_PX], rf[i, R_PY] = t, x + dx, y + dy
            rf[i, R_PVX], rf[i, R_PVY] = vx, vy
            ri[i, I_POSE] = 1
            table_put_waiting(ent_n, ent, slot_e, free_slots, counts, dead_n, dead, hent, dedup,
                              i, batch, batch_n[i])  # fmt: skip
            batch_n[i] = 0
        elif kind == _SAMPLE:
            i = robot
            for c in range(0, NS, 8):  # the law's own row, read after the table's
                prefetch(shared, (i, c))
            nxt = _clock_time(clocks, clock_keys, i, k + 1)
            _push(heap_t, heap_k, heap_r, rec, rec_t, rec_free, ctr, nxt if nxt > t else t,
                  _SAMPLE, i, k + 1, 0, 0, 0.0)  # fmt: skip
            if ri[i, I_ALIVE] == 0 or ri[i, I_PAUSED] != 0 or ri[i, I_POSE] == 0:
                continue
            pt = rf[i, R_PT]
            x = rf[i, R_PX] + rf[i, R_PVX] * (t - pt)
            y = rf[i, R_PY] + rf[i, R_PVY] * (t - pt)
            if weight < 1.0 and ri[i, I_LAST] != 0:  # Controller.sample's blending
                t0 = rf[i, R_LT]
                px = rf[i, R_LX] + rf[i, R_LVX] * (t - t0)
                py = rf[i, R_LY] + rf[i, R_LVY] * (t - t0)
                x, y = px + weight * (x - px), py + weight * (y - py)
            if ent_n[i] > nb_id.shape[0]:
                raise RuntimeError("fast event simulator: neighbour scratch smaller than a table")
            m = table_at(ent_n, ent, slot_e, free_slots, counts, dead_n, dead, pool, i, t, ttl,
                         mode, T, v0, gain, lefts, nb_id, nb_x, nb_y, nb_sh, hent, hold,
                         reach, x, y)  # fmt: skip
            if hent is not None:
                g = table_held(ent_n, ent, hent, i, t, T, held_id, held_x, held_y, held_quiet)
                vx, vy, calm = law_step_held_at(
                    i, shared[i], ri[i, I_CALM], x, y, nb_idx, m, nb_id, nb_x, nb_y, nb_sh,
                    held_id, held_x, held_y, held_quiet, g, P, out_row,
                )  # fmt: skip
            else:
                vx, vy, calm = law_step_at(i, shared[i], ri[i, I_CALM], x, y, nb_idx, m,
                                           nb_id, nb_x, nb_y, nb_sh, P, out_row)  # fmt: skip
            if ri[i, I_TAKEN] < start_hold:  # Controller.sample's start hold
                vx, vy = 0.0, 0.0
            ri[i, I_TAKEN] += 1
            for c in range(NS):
                shared[i, c] = out_row[c]
            ri[i, I_CALM] = calm
            rf[i, R_LT], rf[i, R_LX], rf[i, R_LY], rf[i, R_LVX], rf[i, R_LVY] = t, x, y, vx, vy
            ri[i, I_LAST] = 1
            _hold(rf, i, t, vx, vy, vmax)
            if logging and ri[i, I_SAMPLED] != 0:
                w = ctr[N_RECORDS]
                logs[w, 0], logs[w, 1], logs[w, 2], logs[w, 3] = LOG_TIMING, i, k, 0
                log_f[w, 0], log_f[w, 1] = t, t - rf[i, R_SAMPLED]
                ctr[N_RECORDS] = w + 1
            rf[i, R_SAMPLED] = t
            ri[i, I_SAMPLED] = 1
            # _relay: the broadcast into the pool, then to everyone in range now
            serial = ctr[N_SERIAL]
            ctr[N_SERIAL] = serial + 1
            row = serial & (pool.shape[0] - 1)
            pool[row, MSG_X], pool[row, MSG_Y], pool[row, MSG_VX], pool[row, MSG_VY] = x, y, vx, vy
            pool[row, MSG_T] = t
            pool[row, MSG_COS], pool[row, MSG_SIN] = math.cos(out_row[PSI]), math.sin(out_row[PSI])
            for c in range(NS):
                pool[row, MSG_SHARED + c] = out_row[c]
            pool[row, MSG_SERIAL] = serial
            ctr[N_SENT] += 1
            dt_i = t - rf[i, R_HS]
            xi, yi = rf[i, R_HX] + rf[i, R_VX] * dt_i, rf[i, R_HY] + rf[i, R_VY] * dt_i
            cols, rows = int(grid_f[3]), int(grid_f[4])
            cell = cell_of[i]
            cx, cy = cell % cols, cell // cols
            for gy in range(max(cy - 1, 0), min(cy + 2, rows)):  # ask for the candidates
                for gx in range(max(cx - 1, 0), min(cx + 2, cols)):
                    g = gy * cols + gx
                    for q in range(cell_start[g], cell_start[g + 1]):
                        prefetch(rf, (cell_items[q], 0))
            found = 0
            for gy in range(max(cy - 1, 0), min(cy + 2, rows)):
                for gx in range(max(cx - 1, 0), min(cx + 2, cols)):
                    g = gy * cols + gx
                    for q in range(cell_start[g], cell_start[g + 1]):
                        j = cell_items[q]
                        if j == i:
                            continue
                        dtj = t - rf[j, R_HS]
                        ddx = (rf[j, R_HX] + rf[j, R_VX] * dtj) - xi
                        ddy = (rf[j, R_HY] + rf[j, R_VY] * dtj) - yi
                        d2 = ddx * ddx + ddy * ddy
                        if not d2 < r2_in:  # near r (or not finite): the reference's test
                            if not (d2 <= r2_out and np.hypot(ddx, ddy) <= r):
                                continue
                        at = found  # ascending ids, as np.flatnonzero gives them
                        while at > 0 and in_range[at - 1] > j:
                            in_range[at] = in_range[at - 1]
                            at -= 1
                        in_range[at] = j
                        found += 1
                        prefetch(batch, (j, batch_n[j], 0))  # where j's copy will wait
            copies, first, lost = send(key, fp, ip, cut_start, cut_end, cut_member, chains,
                                       i, in_range, found, k, t, out_recv, out_delay,
                                       out_lost)  # fmt: skip
            ctr[N_DELIVERED] += first
            ctr[N_DROPPED] += lost
            for c in range(copies):
                j, delay = out_recv[c], out_delay[c]
                if delay <= 0.0:
                    _batch_append(batch_n, batch, ctr, j, serial, i, k, t)
                    if hent is not None:
                        _batch_where(batch_n, batch, j, x, y)
                else:
                    # an arrival's record: its receiver, the seq, the serial, the sender
                    arrival = _push(heap_t, heap_k, heap_r, rec, rec_t, rec_free, ctr,
                                    t + delay, _ARRIVAL, j, k, serial, i, t)  # fmt: skip
                    if hent is not None:
                        rec_xy[arrival, 0], rec_xy[arrival, 1] = x, y
            if logging:
                w = ctr[N_DECISIONS]
                for c in range(copies):
                    dec[w, 0], dec[w, 1], dec[w, 2] = i, out_recv[c], k
                    dec[w, 3] = DUPLICATE if c >= first else DELIVERED
                    dec_delay[w] = out_delay[c]
                    w += 1
                for c in range(lost):
                    dec[w, 0], dec[w, 1], dec[w, 2], dec[w, 3] = i, out_lost[c], k, LOST
                    dec_delay[w] = _NO_DELAY
                    w += 1
                ctr[N_DECISIONS] = w
        elif kind == _ARRIVAL:
            _batch_append(batch_n, batch, ctr, robot, a, b, k, mt)
            if hent is not None:  # its record is free again, but nothing has reused it yet
                _batch_where(batch_n, batch, robot, rec_xy[h, 0], rec_xy[h, 1])
        else:  # _OUTAGE: a = its index in `outages`, b = 0 down / 1 up
            i = robot
            down = b == 0
            if outages[a, 1] == 1:  # a pause: the world holds its last command meanwhile
                ri[i, I_PAUSED] = 1 if down else 0
            elif down:  # killed: the world stops it where it is
                ri[i, I_ALIVE], ri[i, I_POSE], ri[i, I_SAMPLED] = 0, 0, 0
                batch_n[i] = 0
                _hold(rf, i, t, 0.0, 0.0, vmax)
            else:  # restarted: a fresh process, its setup from the world again
                ri[i, I_ALIVE], ri[i, I_LAST], ri[i, I_CALM], ri[i, I_TAKEN] = 1, 0, 0, 0
                table_clear(ent_n, ent, free_slots, counts, dead_n, i)
                for c in range(NS):
                    shared[i, c] = initial[i, c]
            if logging:
                w = ctr[N_RECORDS]
                logs[w, 0], logs[w, 1], logs[w, 2], logs[w, 3] = LOG_NEMESIS, i, outages[a, 1], b
                log_f[w, 0], log_f[w, 1] = t, 0.0
                ctr[N_RECORDS] = w + 1


# ---------------------------------------------------------------------------- Python side


def _pool_size(settings: EventSettings, ttl: float) -> int:
    """Broadcasts sent within one ttl at most (every robot's clock at its fastest), padded.

    A robot's samples within a window W are at most (W + 2 jitter T) / (T (1 + e)) + 2.
    """
    window = ttl * settings.law.T
    total = 0
    for c in settings.clocks:
        total += int((window + 2.0 * c.jitter * c.T) / (c.T * (1.0 + c.rate))) + 2
    return total + len(settings.clocks) + 16


def _grown(a: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros((size, *a.shape[1:]), dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


def _grown_stack(stack: np.ndarray, free: int, old: int, size: int) -> np.ndarray:
    """A free-index stack of `old` entries (`free` free) grown to `size` entries."""
    out = np.zeros(size, dtype=np.int64)
    out[:free] = stack[:free]
    out[free : free + size - old] = np.arange(size - 1, old - 1, -1)
    return out


class FastEventSimulator:
    """`EventSimulator` compiled: the same run, the same result; `run()` it.

    Args:
        settings: what to run.
        channel: the delivery decisions (fault-free by default); a `FaultChannel`.
        log: the run log, or None.

    Raises:
        TypeError: the channel is not a `FaultChannel` (the kernel knows only its faults).
    """

    def __init__(
        self,
        settings: EventSettings,
        channel: FaultChannel | None = None,
        log: LogWriter | None = None,
    ) -> None:
        self.s = settings
        ic = settings.initial
        n = self.n = ic.n
        channel = channel if channel is not None else PerfectChannel(n)
        if not isinstance(channel, FaultChannel):
            raise TypeError(f"the fast engine needs a FaultChannel, got {type(channel).__name__}")
        self.channel = FastChannel(channel, n)
        self.log = log
        p = settings.law
        self.tracker = RunTracker(log, settings.stride, s1=p.s1, s2=p.s2, shift=p.shift)
        law, variant = settings.law, settings.variant
        self.t = 0.0
        self.rf = aligned_zeros((n, NRF))  # a row: two whole lines, the range test's in one
        self.rf[:, R_HX], self.rf[:, R_HY] = ic.positions[:, 0], ic.positions[:, 1]
        self.positions = ic.positions.astype(float).copy()
        self.ri = np.zeros((n, NRI), dtype=np.int64)
        self.ri[:, I_ALIVE] = 1
        self.initial = np.zeros((n, NS))
        for i in range(n):
            state = AgentState.initial(i, int(ic.K[i]), float(ic.headings[i]), float(ic.phi[i]))
            pack(state.shared, self.initial[i])
        self.shared = self.initial.copy()
        self.clocks = np.array([[c.phase, c.rate, c.jitter, c.T] for c in settings.clocks])
        self.clock_keys = np.array([c.key & ((1 << 64) - 1) for c in settings.clocks], np.uint64)
        controller_law = variant.law(law)
        self.P = params_vector(controller_law)
        memory = variant.memory
        reach = controller_law.r - 2 * controller_law.link_margin  # as the Controller's
        self.tables = FastTables(n, memory, _pool_size(settings, memory.ttl), reach=reach)
        self.lefts = decay_powers(controller_law.gain, int(memory.ttl) + 4)
        self.sc = np.zeros(NSC)
        self.sc[S_T], self.sc[S_R], self.sc[S_VMAX] = law.T, settings.r, law.vmax
        self.sc[S_WEIGHT] = variant.pose_weight if variant.name == "robust" else 1.0
        self.sc[S_DURATION] = settings.duration
        self.sc[S_V0], self.sc[S_GAIN], self.sc[S_TTL] = law.v0, controller_law.gain, memory.ttl
        self.sc[S_CELL] = settings.r + 2.0 * law.vmax * law.T * (1.0 + _MOVE_MARGIN) + 1e-9
        self.sc[S_HOLD], self.sc[S_REACH] = memory.hold, reach
        self.sc[S_START_HOLD] = variant.start_hold if variant.name == "robust" else 0
        self.ctr = np.zeros(NCTR, dtype=np.int64)
        self.ctr[N_LOGGING] = log is not None
        size = 8 * n + 64
        self.heap = (np.zeros(size), np.zeros(size, dtype=np.int64), np.zeros(size, np.int64))
        self.rec = np.zeros((size, 4), dtype=np.int64)
        self.rec_t = np.zeros(size)
        self.rec_free = np.arange(size - 1, -1, -1, dtype=np.int64)
        self.rec_xy = np.zeros((size if self.tables.holding else 1, 2))  # read with hold only
        self.ctr[N_REC_FREE] = size
        self.batch_n = np.zeros(n, dtype=np.int64)
        self.batch = sparse_zeros((n, 32, self.tables.waiting_columns))
        self.outages = np.array(
            [[o.robot, _OUTAGE_KINDS.index(o.kind)] for o in settings.outages], dtype=np.int64
        ).reshape(-1, 2)
        self.grid_f = np.zeros(5)
        self.cell_of = np.zeros(n, dtype=np.int64)
        self.cell_start = np.zeros(4 * n + 17, dtype=np.int64)
        self.cell_items = np.zeros(n, dtype=np.int64)
        self.parent = np.zeros(n, dtype=np.int64)
        self.pos = self.positions.copy()
        self.scratch = (
            np.zeros(n + 1, dtype=np.int64),
            np.zeros(2 * n + 2, dtype=np.int64),
            np.zeros(2 * n + 2),
            np.zeros(n + 1, dtype=np.int64),
        )
        self._neighbour_room(self.tables.ent.shape[1])
        self.out_row = np.zeros(NS)
        logged = 4 * n + 64 if log is not None else 1
        self.dec = np.zeros((logged, 4), dtype=np.int64)
        self.dec_delay = np.zeros(logged)
        self.logs = np.zeros((logged, 4), dtype=np.int64)
        self.log_f = np.zeros((logged, 2))
        _build_grid(
            self.pos, n, self.sc[S_CELL], self.grid_f, self.cell_of, self.cell_start,
            self.cell_items,
        )  # fmt: skip
        self._initial_events()

    def _neighbour_room(self, width: int) -> None:
        self.nb_idx = np.arange(width, dtype=np.int64)  # law_step_at's indices: all of them
        self.nb_id = np.zeros(width, dtype=np.int64)
        self.nb_x, self.nb_y = np.zeros(width), np.zeros(width)
        self.nb_sh = np.zeros((width, NS))
        held = width if self.tables.holding else 1  # the held senders: written with hold only
        self.held_id = np.zeros(held, dtype=np.int64)
        self.held_x, self.held_y = np.zeros(held), np.zeros(held)
        self.held_quiet = np.zeros(held)  # 1.0: quiet (agents.neighbours.WITNESS_SILENCE)

    def _push(
        self, t: float, kind: int, robot: int = -1, k: int = 0, a: int = 0, b: int = 0
    ) -> None:
        heap_t, heap_k, heap_r = self.heap
        _push(heap_t, heap_k, heap_r, self.rec, self.rec_t, self.rec_free, self.ctr, t, kind,
              robot, k, a, b, 0.0)  # fmt: skip

    def _initial_events(self) -> None:
        """The reference's first pushes, in its order (the order breaks ties)."""
        T = self.s.law.T
        for i, clock in enumerate(self.s.clocks):
            self._push(max(0.0, clock.time(0) - TICK_LEAD * T), _TICK, i, 0)
            self._push(clock.time(0), _SAMPLE, i, 0)
        for index, outage in enumerate(self.s.outages):
            self._push(outage.start, _OUTAGE, outage.robot, 0, index, 0)
            if outage.end is not None:
                self._push(outage.end, _OUTAGE, outage.robot, 0, index, 1)
        self._push(0.0, _PERIOD, -1, 0)

    # ------------------------------------------------------------------ the run

    def run(self, progress: Progress | None = None) -> RunResult[RunTracker]:
        """Run until the duration, or until formed (if asked), or Ctrl-C."""
        s, T = self.s, self.s.law.T
        metric_every = max(1, round(s.metric_period / T))
        reason = "duration"
        period = 0
        try:
            while True:
                status = self._kernel()
                if status == _NEEDS_ROOM:
                    self._grow()
                    continue
                self._write_logs()
                if status == _AT_END:
                    break
                k, t = int(self.ctr[N_PERIOD]), float(self.sc[S_PERIOD_T])
                period = k
                self._period(k, t)
                if k > 0 and (k % metric_every == 0):
                    fit = self.tracker.measure_K(k, t, self.positions, self._Ks())
                    if progress is not None:
                        progress(t, fit, unpack_all(self.shared), self.tracker.formed)
                    if self._finished(t):
                        reason = "formed"
                        break
        except KeyboardInterrupt:
            reason = "interrupted"
            self._write_logs()
        self._count()
        self.t = float(self.sc[S_NOW])
        rf = self.rf
        dt = self.t - rf[:, R_HS]
        # C-ordered, as the reference's: numpy's reductions (the fit's) may round otherwise
        held_from = np.ascontiguousarray(rf[:, R_HX : R_HY + 1])
        held = np.ascontiguousarray(rf[:, R_VX : R_VY + 1])
        self.positions = held_from + held * dt[:, None]
        if reason == "duration":
            self.t = min(self.t, s.duration)
        if self.tracker.measured_at != period or self.tracker.fit is None:
            self.tracker.measure_K(period, self.t, self.positions, self._Ks())
        shared = unpack_all(self.shared)
        return RunResult(period, self.t, self.positions, shared, self.tracker, reason)

    def _Ks(self) -> list[int]:
        from zenform.agents.fastlaw import K

        return self.shared[:, K].astype(np.int64).tolist()

    def _finished(self, t: float) -> bool:
        if not self.s.stop_when_formed:
            return False
        everyone = bool(np.all(self.shared[:, STAGE] == STAGE_RECTANGLE))
        return self.tracker.finished_stages(t, self.s.final_tolerance, everyone)

    def _count(self) -> None:
        self.tracker.sent = int(self.ctr[N_SENT])
        self.tracker.delivered = int(self.ctr[N_DELIVERED])
        self.tracker.dropped = int(self.ctr[N_DROPPED])

    def _kernel(self) -> int:
        t = self.tables
        c = self.channel
        args = (
            self.sc, self.ctr, self.rf, self.ri, self.shared, self.initial, self.clocks,
            self.clock_keys, self.P, *self.heap, self.rec, self.rec_t, self.rec_free,
            self.rec_xy, self.batch_n, self.batch,
            *t.arrays(), t.hent, t.memory.dedup, t.mode, self.lefts, t.pool,
            c.key, c.fp, c.ip, c.cut_start, c.cut_end, c.cut_member, c.chains, c.noise_key,
            c.sigma, self.outages,
            self.grid_f, self.cell_of, self.cell_start, self.cell_items, self.pos,
            *self.scratch, self.nb_idx, self.nb_id, self.nb_x, self.nb_y, self.nb_sh,
            self.out_row, self.held_id, self.held_x, self.held_y, self.held_quiet,
            self.dec, self.dec_delay, self.logs, self.log_f,
        )  # fmt: skip
        with signals_held():  # Ctrl-C lands between kernel calls, as a KeyboardInterrupt
            return int(_run(*args))

    def _grow(self) -> None:
        """Grow whatever the next event might not fit in."""
        n, ctr = self.n, self.ctr
        heap_t, heap_k, heap_r = self.heap
        size = heap_t.shape[0]
        if ctr[N_HEAP] + 2 * n + 4 > size or ctr[N_REC_FREE] < 2 * n + 4:
            new = 2 * size
            self.heap = (_grown(heap_t, new), _grown(heap_k, new), _grown(heap_r, new))
            self.rec, self.rec_t = _grown(self.rec, new), _grown(self.rec_t, new)
            if self.tables.holding:
                self.rec_xy = _grown(self.rec_xy, new)
            self.rec_free = _grown_stack(self.rec_free, int(ctr[N_REC_FREE]), size, new)
            ctr[N_REC_FREE] += new - size
        if ctr[N_BATCH_MAX] + 2 > self.batch.shape[1]:
            self.batch = widened(self.batch, 2 * self.batch.shape[1], self.batch_n)
        if self.log is not None:
            if ctr[N_DECISIONS] + 2 * n + 2 > self.dec.shape[0]:
                new = 2 * self.dec.shape[0]
                self.dec, self.dec_delay = _grown(self.dec, new), _grown(self.dec_delay, new)
            if ctr[N_RECORDS] + 2 > self.logs.shape[0]:
                new = 2 * self.logs.shape[0]
                self.logs, self.log_f = _grown(self.logs, new), _grown(self.log_f, new)
        robot = int(self.rec[heap_r[0], 0])
        kind = int(heap_k[0]) >> _KIND_SHIFT
        if kind == _TICK:
            self.tables.reserve(robot, int(self.batch_n[robot]))
        elif kind == _SAMPLE:
            self.tables.reserve(robot, 0)
        if self.tables.ent.shape[1] > self.nb_id.shape[0]:
            self._neighbour_room(self.tables.ent.shape[1])

    # ------------------------------------------------------------------ per period

    def _period(self, k: int, t: float) -> None:
        """Log one period: ground truth, latest variables, the period's decisions."""
        self.positions = self.pos
        tracker = self.tracker
        stage_two = tracker.stage_two_at is None and bool(
            np.any(self.shared[:, STAGE] == STAGE_RECTANGLE)
        )
        rows = self.shared
        tracker.observe_swarm(
            k, t, self.pos, stage_two, lambda: agents_record_rows(k, t, rows),
            view=lambda: stage_one_view_rows(rows),
        )  # fmt: skip
        if tracker.disconnected_at is None and not self._connected():
            tracker.disconnected_at = t
        if self.log is None:
            return
        if self.log.policy.keeps_decisions(k):
            self.log.write(self._deliveries(k, t))
        else:  # decimated away: not even built
            self.ctr[N_DECISIONS] = 0
        self.log.flush()

    def _connected(self) -> bool:
        surely = _connected(
            self.pos, self.n, self.s.r, self.grid_f, self.cell_of, self.cell_start,
            self.cell_items, self.parent,
        )  # fmt: skip
        return bool(surely) or neighbourhoods(self.pos, self.s.r).connected()

    def _deliveries(self, k: int, t: float) -> dict[str, object]:
        """world.channel.Decisions.record of the period's decisions, and start anew."""
        from zenform.world.runlog import deliveries_record

        w = int(self.ctr[N_DECISIONS])
        dec = self.dec[:w]
        record = deliveries_record(k, t, dec[:, 0], dec[:, 1], dec[:, 3].tolist())
        record["seq"] = dec[:, 2].tolist()
        record["delay"] = [None if d != d else d for d in self.dec_delay[:w].tolist()]
        self.ctr[N_DECISIONS] = 0
        return record

    def _write_logs(self) -> None:
        """The timing and nemesis records of the events since the last call, in order."""
        w = int(self.ctr[N_RECORDS])
        if self.log is None or w == 0:
            return
        for (what, agent, a, b), (t, interval) in zip(
            self.logs[:w].tolist(), self.log_f[:w].tolist(), strict=True
        ):
            if what == LOG_TIMING:
                self.log.write({"kind": "timing", "t": t, "agent": agent, "k": a,
                                "interval": interval, "lateness": 0.0, "received": t})  # fmt: skip
            else:
                self.log.write({"kind": "nemesis", "t": t, "agent": agent,
                                "event": _OUTAGE_KINDS[a], "phase": _PHASES[b]})  # fmt: skip
        self.ctr[N_RECORDS] = 0
