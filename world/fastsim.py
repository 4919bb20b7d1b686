"""The fast engine of the synchronous simulator: world.sim.Simulator, compiled.

The same system, step for step and bit for bit: every robot broadcasts with its
position p_i(kT), the world delivers each broadcast to the robots within r, every robot
runs the law (`agents.fastlaw.law_step`, the compiled mirror of `agents.law.step`) on
what it received, and the world integrates (1). The swarm's variables live in one
(n, NS) array instead of a Broadcast per robot, and the neighbourhoods come from a
grid of cells r wide instead of a k-d tree, compared exactly as the k-d tree compares
them (squared distance against r squared).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from zenform.agents import fastlaw
from zenform.agents.fastlaw import NS, law_step_at
from zenform.agents.jit import njit
from zenform.agents.law import LawParams
from zenform.agents.state import STAGE_RECTANGLE, Broadcast
from zenform.world.initial import InitialConditions
from zenform.world.interrupts import signals_held
from zenform.world.phases import StageOneView
from zenform.world.spatial import Neighbourhoods
from zenform.world.tracking import RunTracker

_TINY = float(np.finfo(float).tiny)
ListsWork = tuple[np.ndarray, np.ndarray, np.ndarray]  # neighbour_lists' room, reused
RESORT_EVERY = 16  # steps between re-sortings of FastSimulator's slots
# cells a little wider than r: two robots r apart can then never round into cells two apart
CELL_MARGIN = 1.000001


@njit(cache=True)
def _cells(
    pos: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # fmt: skip
    """The robots sorted into a grid of cells about r wide (a counting sort, stable).

    Returns each robot's cell key (column * rows + row, a border of empty cells around,
    so that the keys of a column of three cells are consecutive), the robots in order of
    their keys, where each key's robots start in that order, and the number of rows.
    """
    n = pos.shape[0]
    x0, y0 = pos[:, 0].min(), pos[:, 1].min()
    # coarser cells when the swarm is spread so thin that r-cells would outnumber the
    # robots by far (same pairs, more candidates)
    width = r * CELL_MARGIN
    while ((pos[:, 0].max() - x0) / width + 3) * ((pos[:, 1].max() - y0) / width + 3) > 4 * n + 64:
        width *= 2.0
    cx = np.empty(n, dtype=np.int64)
    cy = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx[i] = math.floor((pos[i, 0] - x0) / width) + 1
        cy[i] = math.floor((pos[i, 1] - y0) / width) + 1
    rows = cy.max() + 2
    keys = cx * rows + cy
    cell_start = np.zeros((cx.max() + 2) * rows + 1, dtype=np.int64)
    for i in range(n):
        cell_start[keys[i] + 1] += 1
    for c in range(cell_start.shape[0] - 1):
        cell_start[c + 1] += cell_start[c]
    order = np.empty(n, dtype=np.int64)
    fill = cell_start[:-1].copy()
    for i in range(n):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return keys, order, cell_start, rows


@njit(cache=True)
def neighbour_lists(
    pos: np.ndarray, r: float, by: np.ndarray, work: ListsWork
) -> tuple[np.ndarray, np.ndarray, ListsWork]:  # fmt: skip
    """The r-disk graph as CSR: senders[start[i]:start[i + 1]] are N_i, in the order of `by`.

    The same pairs as scipy's cKDTree.query_pairs(r): dx*dx + dy*dy <= r*r. Each list
    holds its robots in the order they come in `by` (a permutation of the robots):
    `np.arange(n)` gives ascending lists.

    `work` is the room of the last call (`lists_work()` to start): (the pairs, the lists
    unsorted, the senders). It returns the same room, grown where it was too small; the
    senders returned are a view of it, valid until the next call with it. At n = 10,000
    fresh arrays of these sizes came from the kernel at every step, zeroed page by page,
    and that was half the cost of a call.
    """
    n = pos.shape[0]
    start = np.zeros(n + 1, dtype=np.int64)
    if n == 0:
        return start, work[2][:0], work
    keys, order, cell_start, rows = _cells(pos, r)
    sx = np.empty(n)  # the positions in cell order: the scan reads them in sequence
    sy = np.empty(n)
    for a in range(n):
        sx[a], sy[a] = pos[order[a], 0], pos[order[a], 1]
    # Each pair once, from the robot earlier in cell order: the rest of its own cell and
    # the cell above (consecutive keys), and the column of three cells to its right.
    room = 0
    for a in range(n):
        key = keys[order[a]]
        room += cell_start[key + 2] - a - 1
        room += cell_start[key + rows + 2] - cell_start[key + rows - 1]
    other = work[0]  # the pairs' second robots, by first
    if other.shape[0] < room:
        other = np.empty(room + room // 4, dtype=np.int32)
    until = np.empty(n, dtype=np.int64)  # a's pairs end at other[until[a]]
    r2 = r * r
    pairs = 0
    for a in range(n):
        key = keys[order[a]]
        xa, ya = sx[a], sy[a]
        for b in range(a + 1, cell_start[key + 2]):
            ex, ey = xa - sx[b], ya - sy[b]
            other[pairs] = b
            pairs += ex * ex + ey * ey <= r2  # written always, kept when near: no branch
        for b in range(cell_start[key + rows - 1], cell_start[key + rows + 2]):
            ex, ey = xa - sx[b], ya - sy[b]
            other[pairs] = b
            pairs += ex * ex + ey * ey <= r2
        until[a] = pairs
    degree = start[1:]
    p0 = 0
    for a in range(n):
        degree[order[a]] += until[a] - p0
        for p in range(p0, until[a]):
            degree[order[other[p]]] += 1
        p0 = until[a]
    for i in range(n):
        start[i + 1] += start[i]
    # The lists in no order, then transposed: robot i, taken in the order of `by`, is
    # written into the list of each of its neighbours, so every list comes out in it.
    unsorted, senders = work[1], work[2]
    if unsorted.shape[0] < start[n]:
        unsorted = np.empty(start[n] + start[n] // 4, dtype=np.int32)
        senders = np.empty(start[n] + start[n] // 4, dtype=np.int32)
    fill = start[:-1].copy()
    p0 = 0
    for a in range(n):
        i = order[a]
        for p in range(p0, until[a]):
            j = order[other[p]]
            unsorted[fill[i]] = j
            fill[i] += 1
            unsorted[fill[j]] = i
            fill[j] += 1
        p0 = until[a]
    fill[:] = start[:-1]
    for i in by:
        for a in range(start[i], start[i + 1]):
            j = unsorted[a]
            senders[fill[j]] = i
            fill[j] += 1
    return start, senders[: start[n]], (other, unsorted, senders)


@njit(cache=True)
def cell_order(pos: np.ndarray, r: float) -> np.ndarray:
    """The robots in order of their cells of `neighbour_lists` (column by column)."""
    return _cells(pos, r)[1]


def lists_work() -> ListsWork:
    """Empty room for `neighbour_lists`: it grows to the swarm's at the first call."""
    return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int32)


@njit(cache=True)
def step_all(
    pos: np.ndarray, rows: np.ndarray, calm: np.ndarray, start: np.ndarray,
    senders: np.ndarray, ids: np.ndarray, P: np.ndarray, new_rows: np.ndarray,
    new_calm: np.ndarray, vel: np.ndarray,
) -> None:  # fmt: skip
    """One step of the law for every robot on what its neighbours broadcast.

    Robot s of the arrays has id ids[s]; its neighbours' lists are in ascending id.
    """
    xs, ys = pos[:, 0].copy(), pos[:, 1].copy()
    for s in range(pos.shape[0]):
        nb = senders[start[s] : start[s + 1]]
        vx, vy, c = law_step_at(
            ids[s], rows[s], calm[s], xs[s], ys[s], nb, nb.shape[0], ids, xs, ys, rows, P,
            new_rows[s],
        )  # fmt: skip
        vel[s, 0], vel[s, 1], new_calm[s] = vx, vy, c


@njit(cache=True)
def lists_by_id(
    start: np.ndarray, senders: np.ndarray, ids: np.ndarray, slot: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """CSR lists of robots in slots (robot s has id ids[s], id i is in slot[i]) by id.

    The lists must already be in ascending id; they come out as `neighbour_lists` of the
    robots in id order would give them.
    """
    n = start.shape[0] - 1
    by_start = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        by_start[i + 1] = by_start[i] + start[slot[i] + 1] - start[slot[i]]
    by_senders = np.empty(by_start[n], dtype=np.int64)
    for i in range(n):
        a0 = start[slot[i]]
        for a in range(by_start[i], by_start[i + 1]):
            by_senders[a] = ids[senders[a0 + a - by_start[i]]]
    return by_start, by_senders


@njit(cache=True)
def integrate(pos: np.ndarray, vel: np.ndarray, dt: float, vmax: float) -> np.ndarray:
    """world.kinematics.integrate, bit for bit (C's hypot, as numpy's)."""
    out = np.empty_like(pos)
    for i in range(pos.shape[0]):
        vx, vy = vel[i, 0], vel[i, 1]
        speed = math.hypot(vx, vy)
        scale = vmax / max(speed, _TINY) if speed > vmax else 1.0
        out[i, 0] = pos[i, 0] + vx * scale * dt
        out[i, 1] = pos[i, 1] + vy * scale * dt
    return out


@njit(cache=True)
def graph_connected(start: np.ndarray, senders: np.ndarray) -> bool:
    """Whether the undirected graph of the CSR lists is connected (Assumption 2.1)."""
    n = start.shape[0] - 1
    if n <= 1:
        return True
    seen = np.zeros(n, dtype=np.bool_)
    stack = np.empty(n, dtype=np.int64)
    stack[0], top, count = 0, 1, 1
    seen[0] = True
    while top:
        top -= 1
        i = stack[top]
        for a in range(start[i], start[i + 1]):
            j = senders[a]
            if not seen[j]:
                seen[j] = True
                stack[top] = j
                top += 1
                count += 1
    return count == n


@dataclass(frozen=True)
class CompiledLinks:
    """The r-disk graph of one step, as the simulator keeps it: robots in slots.

    Robot s of the lists has id ids[s], and id i is in slot[i]. Connectivity is found on
    the slots; the lists by id (world.spatial.Neighbourhoods') are built when asked.
    """

    n: int
    slot_start: np.ndarray
    slot_senders: np.ndarray  # each list in ascending id
    ids: np.ndarray
    slot: np.ndarray

    @property
    def links(self) -> int:
        """Number of directed links (deliveries of one broadcast round)."""
        return int(self.slot_senders.size)

    def connected(self) -> bool:
        """Whether the undirected graph is connected (Assumption 2.1)."""
        return bool(graph_connected(self.slot_start, self.slot_senders))

    @cached_property
    def by_id(self) -> Neighbourhoods:
        """The same graph as world.spatial.Neighbourhoods: ids, receivers sorted."""
        start, senders = lists_by_id(self.slot_start, self.slot_senders, self.ids, self.slot)
        return Neighbourhoods(self.n, senders.astype(np.intp, copy=False),
                              start.astype(np.intp, copy=False))  # fmt: skip

    @property
    def senders(self) -> np.ndarray:
        """Sending robot of each link, by receiver id (Neighbourhoods.senders)."""
        return self.by_id.senders

    @property
    def receivers(self) -> np.ndarray:
        """Receiving robot of each link, sorted (Neighbourhoods.receivers)."""
        return self.by_id.receivers


def stage_one_view_rows(rows: np.ndarray) -> StageOneView:
    """world.tracking.stage_one_view from the rows of every robot."""
    return StageOneView(
        K=rows[:, fastlaw.K],
        psi=rows[:, fastlaw.PSI],
        phi=rows[:, fastlaw.PHI],
        calm=rows[:, fastlaw.CALM] != 0.0,
        N=rows[:, fastlaw.N],
    )


def agents_record_rows(k: int, t: float, rows: np.ndarray) -> dict[str, Any]:
    """world.runlog.agents_record from the rows of every robot: the same record."""
    ints = rows[:, [fastlaw.K, fastlaw.XI, fastlaw.N, fastlaw.STAGE]].astype(np.int64).T
    flags = rows[:, [fastlaw.ANCHOR, fastlaw.DESC, fastlaw.CALM]].T != 0.0
    return {
        "kind": "agents",
        "k": k,
        "t": t,
        "K": ints[0].tolist(),
        "psi": rows[:, fastlaw.PSI].tolist(),
        "phi": rows[:, fastlaw.PHI].tolist(),
        "xi": ints[1].tolist(),
        "N": ints[2].tolist(),
        "stage": ints[3].tolist(),
        "anchor": flags[0].tolist(),
        "descending": flags[1].tolist(),
        "calm": flags[2].tolist(),
    }


class FastSimulator:
    """Steps all robots synchronously: world.sim.Simulator's system on arrays.

    The robots are kept in slots in the order of their cells, re-sorted every
    `RESORT_EVERY` steps, so that a robot's neighbours lie near it in memory: at
    n = 10,000 the rows in id order overflow the processor's second-level cache, and each
    of some 20 neighbours read was a miss. Every list of neighbours is in ascending id,
    so the law takes each sum in the reference's order. `positions` and the rows read
    from outside are by id.

    Args:
        params: the law's parameters.
        r: communication radius, m.
        initial: the initial conditions.
    """

    def __init__(self, params: LawParams, r: float, initial: InitialConditions) -> None:
        self.params = params
        self.r = float(r)
        self.k = 0
        n = initial.n
        self._pos = np.ascontiguousarray(initial.positions, dtype=float).copy()
        self._rows = np.zeros((n, NS))
        for i in range(n):
            fastlaw.pack(
                Broadcast(K=int(initial.K[i]), psi=float(initial.headings[i]),
                          phi=float(initial.phi[i])),
                self._rows[i],
            )  # fmt: skip
        self._calm = np.zeros(n, dtype=np.int64)
        self._ids = np.arange(n, dtype=np.int64)  # the id of the robot in each slot
        self._slot = np.arange(n, dtype=np.int64)  # the slot of each id
        self._P = fastlaw.params_vector(params)
        self._new_rows = np.empty_like(self._rows)
        self._new_calm = np.empty_like(self._calm)
        self._vel = np.empty_like(self._pos)
        self._lists_work = lists_work()

    @property
    def t(self) -> float:
        """Simulated time of the current step, s."""
        return self.k * self.params.T

    @property
    def positions(self) -> np.ndarray:
        """Every robot's position, by id, m."""
        return self._pos[self._slot]

    @property
    def rows(self) -> np.ndarray:
        """Every robot's shared row (agents.fastlaw's columns), by id."""
        return self._rows[self._slot]

    def _resort(self) -> None:
        """Put the robots into slots in the order of their cells."""
        order = cell_order(self._pos, self.r)
        self._pos, self._rows, self._calm = self._pos[order], self._rows[order], self._calm[order]
        self._ids = self._ids[order]
        self._slot[self._ids] = np.arange(len(order))

    def advance(self, tracker: RunTracker | None = None) -> None:
        """Run step k -> k + 1; `tracker` observes the swarm at step k before it moves."""
        with signals_held():
            if self.k % RESORT_EVERY == 0:
                self._resort()
            start, senders, self._lists_work = neighbour_lists(
                self._pos, self.r, self._slot, self._lists_work
            )
        if tracker is not None:
            k, t = self.k, self.t
            tracker.observe_swarm(
                k,
                t,
                self.positions,
                bool((self._rows[:, fastlaw.STAGE] == STAGE_RECTANGLE).any()),
                lambda: agents_record_rows(k, t, self.rows),
                CompiledLinks(len(start) - 1, start, senders, self._ids, self._slot),
                lambda: stage_one_view_rows(self.rows),
            )
        with signals_held():
            step_all(self._pos, self._rows, self._calm, start, senders, self._ids, self._P,
                     self._new_rows, self._new_calm, self._vel)  # fmt: skip
            self._pos = integrate(self._pos, self._vel, self.params.T, self.params.vmax)
        self._rows, self._new_rows = self._new_rows, self._rows
        self._calm, self._new_calm = self._new_calm, self._calm
        self.k += 1

    def Ks(self) -> list[int]:
        """Every robot's K, by id."""
        return self._rows[self._slot, fastlaw.K].astype(np.int64).tolist()

    def stages(self) -> list[int]:
        """Every robot's stage, by id."""
        return self._rows[self._slot, fastlaw.STAGE].astype(np.int64).tolist()

    def shared(self) -> list[Broadcast]:
        """Every robot's variables as Broadcasts, by id (for summaries, not every step)."""
        return fastlaw.unpack_all(self.rows)
