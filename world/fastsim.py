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
from typing import Any

import numpy as np

from agents import fastlaw
from agents.fastlaw import NS, law_step_at
from agents.jit import njit
from agents.law import LawParams
from agents.state import STAGE_RECTANGLE, Broadcast
from world.initial import InitialConditions
from world.interrupts import signals_held
from world.phases import StageOneView
from world.spatial import Neighbourhoods
from world.tracking import RunTracker

_TINY = float(np.finfo(float).tiny)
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
def neighbour_lists(pos: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The r-disk graph as CSR: senders[start[i]:start[i + 1]] are N_i, ascending.

    The same pairs as scipy's cKDTree.query_pairs(r): dx*dx + dy*dy <= r*r. Also returns
    the robots in order of their cells: visiting them in that order, each robot's
    neighbours were visited just before (what the caches of the processor like).
    """
    n = pos.shape[0]
    start = np.zeros(n + 1, dtype=np.int64)
    if n == 0:
        return start, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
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
    other = np.empty(room, dtype=np.int32)  # the pairs' second robots, by first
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
    # The lists in no order, then transposed: robot i, taken in ascending order, is
    # written into the list of each of its neighbours, so every list comes out ascending.
    unsorted = np.empty(start[n], dtype=np.int64)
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
    senders = np.empty(start[n], dtype=np.int64)
    fill[:] = start[:-1]
    for i in range(n):
        for a in range(start[i], start[i + 1]):
            j = unsorted[a]
            senders[fill[j]] = i
            fill[j] += 1
    return start, senders, order


@njit(cache=True)
def step_all(
    pos: np.ndarray, rows: np.ndarray, calm: np.ndarray, start: np.ndarray,
    senders: np.ndarray, order: np.ndarray, P: np.ndarray, new_rows: np.ndarray,
    new_calm: np.ndarray, vel: np.ndarray,
) -> None:  # fmt: skip
    """One step of the law for every robot (in `order`) on what its neighbours broadcast."""
    xs, ys = pos[:, 0].copy(), pos[:, 1].copy()
    ids = np.arange(pos.shape[0])
    for i in order:
        nb = senders[start[i] : start[i + 1]]
        vx, vy, c = law_step_at(
            i, rows[i], calm[i], xs[i], ys[i], nb, nb.shape[0], ids, xs, ys, rows, P, new_rows[i]
        )
        vel[i, 0], vel[i, 1], new_calm[i] = vx, vy, c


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
class CompiledLinks(Neighbourhoods):
    """Neighbourhoods whose connectivity is found by compiled code."""

    def connected(self) -> bool:
        """Whether the undirected graph is connected (Assumption 2.1)."""
        return bool(graph_connected(self.start, self.senders))


def links_of(start: np.ndarray, senders: np.ndarray) -> CompiledLinks:
    """The CSR lists as world.spatial.Neighbourhoods (receivers sorted, senders ascending)."""
    n = len(start) - 1
    receivers = np.repeat(np.arange(n, dtype=np.intp), np.diff(start))
    return CompiledLinks(n, receivers, senders.astype(np.intp, copy=False),
                         start.astype(np.intp, copy=False))  # fmt: skip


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

    Args:
        params: the law's parameters.
        r: communication radius, m.
        initial: the initial conditions.
    """

    def __init__(self, params: LawParams, r: float, initial: InitialConditions) -> None:
        self.params = params
        self.r = float(r)
        self.k = 0
        self.positions = np.ascontiguousarray(initial.positions, dtype=float).copy()
        n = initial.n
        self.rows = np.zeros((n, NS))
        for i in range(n):
            fastlaw.pack(
                Broadcast(K=int(initial.K[i]), psi=float(initial.headings[i]),
                          phi=float(initial.phi[i])),
                self.rows[i],
            )  # fmt: skip
        self.calm = np.zeros(n, dtype=np.int64)
        self._P = fastlaw.params_vector(params)
        self._new_rows = np.empty_like(self.rows)
        self._new_calm = np.empty_like(self.calm)
        self._vel = np.empty_like(self.positions)
        self.start = np.zeros(n + 1, dtype=np.int64)
        self.senders = np.zeros(0, dtype=np.int64)
        self.order = np.arange(n, dtype=np.int64)

    @property
    def t(self) -> float:
        """Simulated time of the current step, s."""
        return self.k * self.params.T

    def advance(self, tracker: RunTracker | None = None) -> None:
        """Run step k -> k + 1; `tracker` observes the swarm at step k before it moves."""
        with signals_held():
            self.start, self.senders, self.order = neighbour_lists(self.positions, self.r)
        if tracker is not None:
            k, t, rows = self.k, self.t, self.rows
            tracker.observe_swarm(
                k,
                t,
                self.positions,
                bool((rows[:, fastlaw.STAGE] == STAGE_RECTANGLE).any()),
                lambda: agents_record_rows(k, t, rows),
                links_of(self.start, self.senders),
                lambda: stage_one_view_rows(rows),
            )
        with signals_held():
            step_all(self.positions, self.rows, self.calm, self.start, self.senders, self.order,
                     self._P, self._new_rows, self._new_calm, self._vel)  # fmt: skip
            self.positions = integrate(self.positions, self._vel, self.params.T, self.params.vmax)
        self.rows, self._new_rows = self._new_rows, self.rows
        self.calm, self._new_calm = self._new_calm, self.calm
        self.k += 1

    def Ks(self) -> list[int]:
        """Every robot's K."""
        return self.rows[:, fastlaw.K].astype(np.int64).tolist()

    def stages(self) -> list[int]:
        """Every robot's stage."""
        return self.rows[:, fastlaw.STAGE].astype(np.int64).tolist()

    def shared(self) -> list[Broadcast]:
        """Every robot's variables as Broadcasts (for summaries, not every step)."""
        return fastlaw.unpack_all(self.rows)
