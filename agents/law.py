"""The rectangular-aggregation control law of Cheng & Savkin, one pure step per call.

`step` is the whole law: from a robot's state, its sensed position and what its
neighbours said, it returns the velocity command and the next state. No I/O, no clock,
no randomness: the simulator, the lockstep runtime and the async agents all call it the
same way. Equation numbers refer to the paper; docs/algorithm.md maps each to this file
and records every decision where the paper is silent.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace
from typing import Literal

from zenform.agents.state import (
    STAGE_LINE,
    STAGE_RECTANGLE,
    AgentState,
    Broadcast,
    NeighbourMsg,
    Relay,
)

Anchor = Literal["newest", "first"]
Gamma = Literal["along", "across"]
RowChange = Literal["downstream", "both"]
Agreement = Literal["average", "chain", "push"]
Fold = Literal["paper", "direct"]
ANCHORS: tuple[Anchor, ...] = ("newest", "first")
GAMMAS: tuple[Gamma, ...] = ("along", "across")
ROW_CHANGES: tuple[RowChange, ...] = ("downstream", "both")
AGREEMENTS: tuple[Agreement, ...] = ("average", "chain", "push")
FOLDS: tuple[Fold, ...] = ("paper", "direct")
# keep_connected keeps a robot this share of r/2 inside a link's disk, so that the
# rounding of the world's integration cannot carry a link past r
ROUNDING_ROOM = 1e-9
# agreement = "push": a line robot's correction per period is at most this share of the
# distance to its nearest neighbour (docs/algorithm.md, "A line that is pushed")
PUSH_STEP_SHARE = 0.5
# ... and may always correct at this share of vmax (a pair of robots almost at one spot,
# pushed the same way, would otherwise move as one at a crawl)
PUSH_FLOOR = 0.25


@dataclass(frozen=True, slots=True)
class LawParams:
    """Parameters every robot knows in advance.

    Attributes:
        n: number of robots (the rightmost robot starts stage two when it counts N = n).
        s1: spacing along a row, m.
        s2: spacing between rows, m.
        T: sampling period, s.
        v0: speed of the formation, m/s.
        vmax: speed limit of a robot, m/s.
        settle_steps: steps a robot must stay calm before it counts itself on the line.
        settle_tol: |Q - q| and |M - F| below this count as calm, m.
        phi_tol: neighbours' phi within this of one's own count as equal, rad.
        cross_tol: how far a target may pass a side line before the robot changes row, m.
        keep_count: a robot keeps the ID N it counted in stage one while its calm
            flickers (the robust variant); the paper's robot holds N only while settled.
        gain: kappa, the share of each correction (15)/(23) applied in one period; the
            paper's is 1 (deadbeat). Below 1 the robot moves part of the way each step,
            which damps the overshoot of stale or delayed neighbours.
        anchor: which arrival in a row of stage two holds its upstream side line:
            "newest" (the robot that dropped in last) or "first" (the text's "there are
            no other robots in S_i on W1": the one already there); docs/algorithm.md.
        gamma: gamma_i, the robot of the row above an anchor keeps s2 from: nearest
            "along" the row (|q_j - q_i|) or "across" it (|c_j - c_i|, the argmin of
            the paper's text).
        row_change: when a robot of row xi >= 2 moves down a row, (20)-(22): when its
            target passes the row's "downstream" side line only, or "both" side lines
            ((22) as printed).
        keep_connected: limit the step so that no kept link (the Gabriel graph of the
            neighbours) can stretch past r (the robust variant; docs/algorithm.md,
            "Keeping the swarm connected"). The paper's robot assumes connectivity.
        r: the communication radius, m (used by keep_connected only).
        link_margin: how far inside r/2 of a kept link's midpoint the robot stays, m:
            room for its neighbours' positions being stale (exact in lockstep, where it
            only costs mobility); and how far inside a link's circle a witness must lie
            to take the link out (`gabriel_links`).
        agreement: how a row agrees: "average" (the paper: phi and the spacing averaged
            over same-row neighbours, (7)-(8), (12)-(14)) or "chain" (phi by
            min-consensus; a line robot s1 past its left neighbour alpha, a row member
            of stage two s1 downstream of the robot behind it; docs/algorithm.md,
            "Faster agreement along a row") or "push" (phi by min-consensus; a line
            robot on its line across targets `push_target`, s1 past alpha or s1 before
            beta, and corrects at most half its nearest neighbour's distance a period,
            a quarter of vmax at least; docs/algorithm.md, "A line that is pushed, not
            diffused").
        relay_ahead: a relayer passes on the side robot's offset from where its own
            step takes it, less the formation's drift v0 l(psi) T, instead of from where
            it stood (the robust variant; docs/algorithm.md, "How a robot far from z_1
            or z_K̄ knows W1, W2"): a relay then stays true while the relayers move
            within the formation, not only while they all drift alike.
        fold: how stage two folds the line into rows: "paper" (the conveyor of
            (17)-(23)) or "direct" (a robot of ID N > K̄ goes straight to its slot of
            (2), row floor((N - 1)/K̄), column (N - 1) mod K̄, from z_1's relayed
            position; docs/algorithm.md, "A direct fold").
        rejoin: with the direct fold, a robot of stage one without an ID that hears
            robots of stage two (restarted, or left out of the count) takes K̄, psi and
            phi from them, goes to the nearest site of (2) whose ID no neighbour holds
            and where no neighbour stands (hearing no relay of z_1: site 1 only, where
            a robot of stage two puts it, `lattice_origin`), and takes that ID once
            inside its cell; the robots of stage two leave it out of (4)-(11)
            meanwhile, and row 1 holds its
            sites as the lower rows do (z_1 its place), so that a robot lost from it
            leaves a hole to fill rather than a row that closes up; a robot of stage one
            that would enter stage two with an ID N but does not stand where the line put
            N (s1 (N - 1) from z_1) rejoins instead, and so does one whose ID a robot
            of stage two holds (of two robots of stage two, the higher id); a robot of
            stage one with an ID and no alpha keeps its ID rather than take N = 1 while
            it holds a silent neighbour (`step`'s `held`), one without an ID does not
            take N = 1 while it holds one silent past its ttl on its left
            (`cut_off_left`), and the robots of stage two
            take the side lines' relays from latecomers too (docs/algorithm.md,
            "Holding a silent neighbour, and rejoining stage two").
        shift: how far every other row of the lattice is moved along the rows, in s1:
            0 for the paper's rectangle (2), 1/2 for the triangular and the diamond
            lattices of docs/patterns.md (the direct fold only: `site_offset`).
    """

    n: int
    s1: float
    s2: float
    T: float
    v0: float
    vmax: float
    settle_steps: int = 10
    settle_tol: float = 0.002
    phi_tol: float = 1e-4
    cross_tol: float = 0.1
    gain: float = 1.0
    keep_count: bool = False
    anchor: Anchor = "newest"
    gamma: Gamma = "along"
    row_change: RowChange = "downstream"
    keep_connected: bool = False
    r: float = 0.0
    link_margin: float = 0.0
    agreement: Agreement = "average"
    relay_ahead: bool = False
    fold: Fold = "paper"
    rejoin: bool = False
    shift: float = 0.0

    @property
    def landed_tol(self) -> float:
        """A robot that changed row has landed once within this of its row's line, m."""
        return 0.2 * self.s2


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one step of the law returns.

    Attributes:
        vx: velocity command V_i l(Theta_i), x component, m/s.
        vy: velocity command, y component, m/s.
        state: the robot's state for the next step; `state.shared` is what it broadcasts.
    """

    vx: float
    vy: float
    state: AgentState

    @property
    def broadcast(self) -> Broadcast:
        """The coordination variables to send to the neighbours."""
        return self.state.shared


@dataclass(frozen=True, slots=True)
class _Frame:
    """The robot's own frame: q along l(phi_i - pi/2), c across along l(phi_i)."""

    sin_phi: float
    cos_phi: float

    def q(self, x: float, y: float) -> float:
        """Projection on the line, q = l^T(phi_i - pi/2) p."""
        return self.sin_phi * x - self.cos_phi * y

    def c(self, x: float, y: float) -> float:
        """Projection across the line, c = l^T(phi_i) p."""
        return self.cos_phi * x + self.sin_phi * y


@dataclass(frozen=True, slots=True)
class _Seen:
    """A same-row neighbour projected into the robot's own frame (q along, c across)."""

    msg: NeighbourMsg
    q: float
    c: float


def line_target(q: float, q_alpha: float | None, q_beta: float | None, s1: float) -> float:
    """Target Q_i along the line from the nearest left/right same-row neighbours, (12)-(14).

    Args:
        q: the robot's own projection q_i^i.
        q_alpha: projection of the nearest same-row neighbour on the left, or None.
        q_beta: projection of the nearest same-row neighbour on the right, or None.
        s1: spacing along the row.

    Returns:
        Q_i; the robot's own q when it has no same-row neighbour at all.
    """
    if q_alpha is not None and q_beta is not None:
        return (q_alpha + q_beta) / 2  # (12)
    if q_alpha is not None:
        return (q_alpha + q + s1) / 2  # (13)
    if q_beta is not None:
        return (q_beta + q - s1) / 2  # (14)
    return q


def push_target(q: float, q_alpha: float | None, q_beta: float | None, s1: float) -> float:
    """Target Q_i along the line of the push agreement, from the nearest neighbours.

    Between alpha and beta: the larger of q_alpha + s1 and q_beta - s1, i.e. s1 past
    alpha where the robot is closer than s1 to it (the line is compressed there), else
    s1 before beta where beta is farther than s1 (stretched); a line spaced s1 is its only
    rest. A right end takes the larger of (13) and q_alpha + s1, a left end (14).

    Args:
        q: the robot's own projection q_i^i.
        q_alpha: projection of the nearest same-row neighbour on the left, or None.
        q_beta: projection of the nearest same-row neighbour on the right, or None.
        s1: spacing along the row.

    Returns:
        Q_i.
    """
    if q_alpha is not None and q_beta is not None:
        return max(q_alpha + s1, q_beta - s1)
    if q_alpha is not None:
        return max(line_target(q, q_alpha, None, s1), q_alpha + s1)
    return line_target(q, None, q_beta, s1)


def clip_speed(vx: float, vy: float, vmax: float) -> tuple[float, float]:
    """Scale (vx, vy) down so that its length is at most vmax."""
    speed = math.hypot(vx, vy)
    if speed <= vmax:
        return vx, vy
    return vx * vmax / speed, vy * vmax / speed


def step(
    state: AgentState,
    x: float,
    y: float,
    neighbours: Sequence[NeighbourMsg],
    p: LawParams,
    held: Sequence[NeighbourMsg] = (),
    quiet: Collection[int] = (),
) -> StepResult:
    """One sampling step of the law for one robot.

    Args:
        state: the robot's state at step k.
        x: its sensed position at step k, m.
        y: its sensed position at step k, m.
        neighbours: what each neighbour in N_i(kT) said at step k (position and variables).
        p: the law's parameters.
        held: neighbours gone silent that the robot still holds links to (keep_connected
            only; `agents.neighbours.NeighbourTable.held`), by id.
        quiet: the ids of the held neighbours silent for `WITNESS_SILENCE` periods or
            held past their messages (`agents.neighbours.NeighbourTable.quiet`):
            keep_connected takes none of them as the witness of a link to a robot not
            quiet (`gabriel_links`).

    Returns:
        The velocity command for [kT, (k+1)T) and the state at step k + 1.
    """
    me = state.shared
    # Sums and "first wins" choices follow this order: fix it, whatever order the
    # messages arrived in, so that every runtime computes the same floating-point result.
    neighbours = sorted(neighbours, key=_by_id)
    heard = neighbours  # keep_connected holds links to every robot heard
    rejoin = p.rejoin and p.fold == "direct"
    late = rejoin and me.stage == STAGE_LINE and me.N == 0
    late = late and any(m.shared.stage == STAGE_RECTANGLE for m in neighbours)
    if rejoin and me.stage == STAGE_RECTANGLE:
        neighbours = [m for m in neighbours if not _latecomer(m.shared)]
    # an ID that a robot of stage two holds too (two robots counted apart, in a
    # partition): a robot of stage one gives it up, of two in stage two the higher id;
    # it rejoins
    yields = rejoin and me.N > 0
    yields = yields and any(
        m.shared.stage == STAGE_RECTANGLE
        and m.shared.N == me.N
        and (me.stage == STAGE_LINE or m.id < state.id)
        for m in neighbours
    )
    sin_phi, cos_phi = math.sin(me.phi), math.cos(me.phi)
    frame = _Frame(sin_phi, cos_phi)
    q_i, F = frame.q(x, y), frame.c(x, y)  # q_i^i and F_i = c_ii

    # (4)-(5): K_i = floor of the neighbourhood average (integers: floor division is exact).
    everyone = 1 + len(neighbours)
    K_next = (me.K + sum(m.shared.K for m in neighbours)) // everyone
    # (6): psi averages over all neighbours.
    psi_next = (me.psi + sum(m.shared.psi for m in neighbours)) / everyone

    same = [
        _Seen(m, frame.q(m.x, m.y), frame.c(m.x, m.y)) for m in neighbours if m.shared.xi == me.xi
    ]
    # (7)-(8): phi averages over same-row neighbours; (9): so does the line offset M,
    # leaving out a row-mate still descending into the row (it would pull the row up).
    phi_next = (me.phi + sum(s.msg.shared.phi for s in same)) / (1 + len(same))
    on_line = [s.c for s in same if not s.msg.shared.descending]
    M = (F + sum(on_line)) / (1 + len(on_line))
    alpha, beta = _nearest_left_right(q_i, same)  # (11)
    Q = line_target(q_i, _q(alpha), _q(beta), p.s1)
    if p.agreement == "chain":
        # the extreme phi travels one hop a step (averaging it along a path is diffusion),
        # and a line robot takes its place s1 past its left neighbour
        phi_next = min([me.phi, *(s.msg.shared.phi for s in same)])
        if me.stage == STAGE_LINE and alpha is not None:
            Q = alpha.q + p.s1
    elif p.agreement == "push":
        # s1 past alpha or s1 before beta, whichever is farther along: a spacing error
        # travels one hop a step instead of diffusing; only once the robot stands on its
        # line across, so that the line is not pushed out while still a 2-D blob
        phi_next = min([me.phi, *(s.msg.shared.phi for s in same)])
        if me.stage == STAGE_LINE and abs(M - F) < p.settle_tol:
            Q = push_target(q_i, _q(alpha), _q(beta), p.s1)

    # the side lines' relays come from every robot heard, latecomers too: one may be the
    # only link between robots of stage two and the rest
    w1_pos, w1 = _side_relay(me.N == 1 and me.xi == 1, q_i, F, heard, frame, True, p.n)
    w2_pos, w2 = _side_relay(
        me.N == me.K and me.N > 0 and me.xi == 1, q_i, F, heard, frame, False, p.n
    )
    if late:
        # a latecomer takes the formation's K̄, psi and phi from the robots of stage two
        rect = [m for m in neighbours if m.shared.stage == STAGE_RECTANGLE]
        K_next = sum(m.shared.K for m in rect) // len(rect)
        psi_next = sum(m.shared.psi for m in rect) / len(rect)
        phi_next = min(m.shared.phi for m in rect)
    shared = replace(me, K=K_next, psi=psi_next, phi=phi_next, w1=w1, w2=w2)

    if yields:
        Q_hat, M_hat = q_i, F
        shared = replace(
            shared, N=0, stage=STAGE_LINE, xi=1, calm=False, anchor=False, descending=False,
            arrival=0,
        )  # fmt: skip
        calm_steps = 0
    elif late:
        Q_hat, M_hat, shared = _rejoin(
            state.id, me, shared, q_i, F, w1_pos, neighbours, frame, p
        )
        calm_steps = 0
    elif me.stage == STAGE_RECTANGLE and p.fold == "direct" and (me.xi >= 2 or rejoin):
        if me.xi == 1 and me.N == 1:
            Q_hat, M_hat = q_i, M  # z_1 holds its place: the sites are counted from it
        else:
            Q_hat, M_hat = slot_target(me.N, me.K, q_i, F, w1_pos, p)
        calm_steps = state.calm_steps
    elif me.stage == STAGE_RECTANGLE and me.xi >= 2:
        Q_hat, M_hat, shared = _lower_row(
            state.id, me, shared, frame, q_i, F, M, same, neighbours, w1_pos, w2_pos, p
        )
        calm_steps = state.calm_steps
    else:
        Q_hat, M_hat = Q, M
        calm = abs(Q - q_i) < p.settle_tol and abs(M - F) < p.settle_tol
        shared = replace(shared, calm=calm)
        calm_steps = state.calm_steps
        if me.stage == STAGE_LINE:
            calm_steps, shared = _count_and_start(
                state, shared, calm, alpha, beta, same, neighbours, p, rejoin and bool(held),
                rejoin and alpha is None and cut_off_left(heard, held, frame, q_i),
            )
            if rejoin and cut_off(heard, held) and shared.stage == STAGE_RECTANGLE and (
                w1_pos is not None
            ):
                # a robot that holds a neighbour silent past its ttl (cut off?) enters
                # stage two with the ID N it counted only where the line put N, s1 (N - 1)
                # from z_1; one that stands elsewhere counted apart (its line closed up)
                # and rejoins instead. Not asked of every robot: at n = 1000, fault-free,
                # it stopped stage two in 7 of 24 starts; nor of one whose held robots
                # are all still heard (a few messages lost): at n = 100, 20% loss, z_1's
                # relay 30-40 hops away was off by 0.5-1.6 m (docs/algorithm.md)
                column = q_i - (w1_pos[0] + (shared.N - 1) * p.s1)
                if not (abs(column) < p.s1 / 2 and abs(F - w1_pos[1]) < p.s2 / 2):
                    shared = replace(shared, N=0, stage=STAGE_LINE, xi=1)

    # (15) / (23), then (16) as a vector: v_i l(theta_i) = v̄ l(phi - pi/2) + v̂ l(phi).
    # gain = 1 is the paper's deadbeat step exactly (1.0 * x == x in floating point).
    v_bar = p.gain * (Q_hat - q_i) / p.T
    v_hat = p.gain * (M_hat - F) / p.T
    if p.agreement == "push" and me.stage == STAGE_LINE and neighbours:
        # a line robot's correction moves it at most PUSH_STEP_SHARE of its nearest
        # neighbour's distance a period (a neighbour's stale position then lags by less
        # than the gap, so the order along the line a robot sees stays the true one),
        # but never less than PUSH_FLOOR of vmax: a close pair would crawl otherwise
        gap = math.sqrt(min((m.x - x) * (m.x - x) + (m.y - y) * (m.y - y) for m in neighbours))
        cap = max(PUSH_STEP_SHARE * gap / p.T, PUSH_FLOOR * p.vmax)
        v_bar, v_hat = clip_speed(v_bar, v_hat, cap)
    vx = v_bar * sin_phi + v_hat * cos_phi + p.v0 * math.cos(me.psi)
    vy = -v_bar * cos_phi + v_hat * sin_phi + p.v0 * math.sin(me.psi)
    vx, vy = clip_speed(vx, vy, p.vmax)
    if p.keep_connected:
        radius = p.r / 2 * (1.0 - ROUNDING_ROOM) - p.link_margin
        vx, vy = connected_velocity(
            x, y, vx, vy, p.T, heard, held, radius, p.link_margin, p.r, quiet
        )
    if p.relay_ahead:
        dx, dy = (vx - p.v0 * math.cos(me.psi)) * p.T, (vy - p.v0 * math.sin(me.psi)) * p.T
        shared = replace(shared, w1=relay_from(shared.w1, frame, dx, dy),
                         w2=relay_from(shared.w2, frame, dx, dy))  # fmt: skip
    return StepResult(vx, vy, AgentState(state.id, shared, calm_steps))


def connected_velocity(
    x: float,
    y: float,
    vx: float,
    vy: float,
    T: float,
    heard: Sequence[NeighbourMsg],
    held: Sequence[NeighbourMsg],
    radius: float,
    margin: float,
    r: float,
    quiet: Collection[int] = (),
) -> tuple[float, float]:
    """The command (vx, vy) cut so that the step keeps every kept and held link.

    With no link binding the step (share 1) the command is returned as it is. Otherwise
    the step's end point slides onto the disk of the link that cuts it most (ties: the
    lowest id; `slide_onto`), and the shares of every kept and held link (`link_share`,
    `held_share`) then scale the new step: the final step ends in every disk, as
    before, and a robot at one link's limit moves along that disk instead of stopping.
    One pass: the slid step can still be cut by another link, to 0 at a corner of two.

    Args:
        x: the robot's position, m.
        y: the robot's position, m.
        vx: the command after the vmax clip, m/s.
        vy: the command after the vmax clip, m/s.
        T: the sampling period, s.
        heard: the neighbours heard (`link_share`'s).
        held: the neighbours held silent (`held_share`'s).
        radius: rho, the disks' radius, m.
        margin: how far inside its circle a witness must lie, m (`gabriel_links`).
        r: the communication range, m.
        quiet: the ids of the neighbours that witness only links to one another
            (`gabriel_links`).

    Returns:
        The command for the period, m/s.
    """
    dx, dy = vx * T, vy * T
    share, tight = _tightest_link(x, y, dx, dy, heard, radius, margin, quiet)
    if held:
        held_tight_share, held_tight = _tightest_held(x, y, dx, dy, held, radius, r)
        if held_tight_share < share or (
            held_tight_share == share and held_tight is not None and tight is not None
            and held_tight.id < tight.id
        ):  # fmt: skip
            share, tight = held_tight_share, held_tight
    if tight is None:
        return share * vx, share * vy
    dx, dy = slide_onto(x, y, dx, dy, tight.x, tight.y, radius)
    share = link_share(x, y, dx, dy, heard, radius, margin, quiet)
    if held:
        share = min(share, held_share(x, y, dx, dy, held, radius, r))
    return share * (dx / T), share * (dy / T)


def cut_off(heard: Sequence[NeighbourMsg], held: Sequence[NeighbourMsg]) -> bool:
    """Whether the robot holds a neighbour silent past its ttl: one held, not heard.

    A held neighbour (silent for `HOLD_AFTER` periods) whose messages are still within
    their ttl is among the robots heard too: under loss, a few of its messages were
    lost. One held and no longer heard has been silent for the whole ttl: cut off by a
    partition, crashed, or restarting.

    Args:
        heard: the neighbours whose messages are within their ttl.
        held: the neighbours held (`step`'s `held`).

    Returns:
        True if some held neighbour is not among those heard.
    """
    heard_ids = {m.id for m in heard}
    return any(g.id not in heard_ids for g in held)


def cut_off_left(
    heard: Sequence[NeighbourMsg], held: Sequence[NeighbourMsg], frame: _Frame, q_i: float
) -> bool:
    """Whether a held neighbour silent past its ttl was last heard left of the robot.

    Such a neighbour may be the robot's alpha, cut off or restarting: a robot without
    an alpha does not start the count (N = 1) while it holds one (`rejoin`).
    """
    heard_ids = {m.id for m in heard}
    return any(g.id not in heard_ids and frame.q(g.x, g.y) < q_i for g in held)


def slot_row(N: int, K: int) -> int:
    """The row (1 = the first) of ID N in a lattice of rows of K, (2): i = floor((N-1)/K) + 1."""
    return (N - 1) // K + 1


def slot_target(
    N: int, K: int, q: float, F: float, w1_pos: tuple[float, float] | None, p: LawParams
) -> tuple[float, float]:
    """Q̂, M̂ of the direct fold: the slot h_ij of (2) of ID N, with z_1 at h_11.

    Column j - 1 = (N - 1) mod K is (j - 1) s1 along l(phi - pi/2) from z_1 (IDs count
    up along q), row i - 1 = floor((N - 1)/K) is (i - 1) s2 along l(phi): (2) as
    printed, its partial last row at z_1's end. Without z_1's relayed position the
    robot holds its place (it drifts at v0).

    Args:
        N: the robot's ID.
        K: its K̄.
        q: its own projection q_i^i, m.
        F: its own offset F_i, m.
        w1_pos: z_1's position (q, c) in the robot's frame, relayed, or None.
        p: the law's parameters.

    Returns:
        The targets (Q̂, M̂) of (23).
    """
    if w1_pos is None:
        return q, F
    dq, dc = site_offset(N, K, p)
    return w1_pos[0] + dq, w1_pos[1] + dc


def site_offset(N: int, K: int, p: LawParams) -> tuple[float, float]:
    """Where site N lies from site 1 (z_1's), along and across the rows, m.

    Column (N - 1) mod K, row floor((N - 1)/K), as (2); every other row (the second,
    the fourth, …) moved `shift` s1 along (docs/patterns.md: 0 for the rectangle).
    """
    rows_before = (N - 1) // K
    return ((N - 1) % K + p.shift * (rows_before % 2)) * p.s1, rows_before * p.s2


def vacant_site(
    my_id: int,
    K: int,
    w1_pos: tuple[float, float],
    q: float,
    F: float,
    neighbours: Sequence[NeighbourMsg],
    frame: _Frame,
    p: LawParams,
    last: int | None = None,
) -> tuple[int, float, float] | None:
    """The nearest site of (2) whose ID no neighbour holds and where none stands.

    A neighbour stands at a site when it is inside the site's cell (within s1/2 along
    and s2/2 across); of two latecomers in one cell, the lower id takes it. A site out
    of range looks vacant until the robot comes close enough to see who stands there.

    Args:
        my_id: the robot's id.
        K: K̄.
        w1_pos: z_1's position (q, c) in the robot's frame.
        q: the robot's own projection q_i^i, m.
        F: its own offset F_i, m.
        neighbours: the robots it hears.
        frame: its frame.
        p: the law's parameters.
        last: the highest ID sought (sites 1 to `last`); None: all n.

    Returns:
        (N, Q̂, M̂) of that site, the lowest N of the nearest, or None if every ID is held.
    """
    taken = {m.shared.N for m in neighbours}
    stands = [
        (frame.q(m.x, m.y), frame.c(m.x, m.y))
        for m in neighbours
        if not (_latecomer(m.shared) and m.id > my_id)
    ]
    best: tuple[float, int, float, float] | None = None
    for N in range(1, (p.n if last is None else last) + 1):
        if N in taken:
            continue
        dq, dc = site_offset(N, K, p)
        sq, sc = w1_pos[0] + dq, w1_pos[1] + dc
        if any(abs(oq - sq) < p.s1 / 2 and abs(oc - sc) < p.s2 / 2 for oq, oc in stands):
            continue
        d2 = (sq - q) * (sq - q) + (sc - F) * (sc - F)
        if best is None or d2 < best[0]:
            best = (d2, N, sq, sc)
    return None if best is None else best[1:]


def lattice_origin(
    K: int, neighbours: Sequence[NeighbourMsg], frame: _Frame, p: LawParams
) -> tuple[float, float] | None:
    """Site 1 of (2), z_1's, in the robot's frame, as a robot of stage two puts it.

    A robot of stage two with ID N heads for its site, (N - 1) mod K̄ columns along and
    floor((N - 1)/K̄) rows across from z_1's: from where it stands, site 1 lies that far
    back. Of the robots of stage two heard, the lowest N (ties: the lowest id) gives it.

    Args:
        K: K̄.
        neighbours: the robots heard, by id.
        frame: the robot's frame (the formation's).
        p: the law's parameters.

    Returns:
        (q, c) of site 1, or None if no robot of stage two is heard.
    """
    low: NeighbourMsg | None = None
    for m in neighbours:
        if m.shared.stage == STAGE_RECTANGLE and (low is None or m.shared.N < low.shared.N):
            low = m
    if low is None:
        return None
    dq, dc = site_offset(low.shared.N, K, p)
    return frame.q(low.x, low.y) - dq, frame.c(low.x, low.y) - dc


def relay_from(relay: Relay | None, frame: _Frame, dx: float, dy: float) -> Relay | None:
    """A relay's offset from where the relayer will stand after its own step (dx, dy), m.

    The side robot is its own source (0 hops, offset 0 wherever it goes): left alone.
    """
    if relay is None or relay.hops == 0:
        return relay
    return Relay(relay.dq - frame.q(dx, dy), relay.dc - frame.c(dx, dy), relay.hops)


def gabriel_links(
    x: float,
    y: float,
    neighbours: Sequence[NeighbourMsg],
    margin: float = 0.0,
    quiet: Collection[int] = (),
) -> list[NeighbourMsg]:
    """The neighbours j whose link to the robot at (x, y) is a Gabriel edge.

    No other neighbour k lies strictly inside the circle on the link as diameter, i.e.
    no k sees i and j at an obtuse angle. A witness k is closer than |p_i - p_j| to both
    ends, so in range of both: both ends decide alike from what they know, and the
    expression is symmetric in i and j, so in lockstep they decide bit for bit alike.

    With a `margin` > 0 a witness must lie that far inside the circle (its distance to
    the link's midpoint below |p_i - p_j|/2 - margin). Positions known up to an error
    e_k (the witness) and e_j (the link's far end) cannot make a k outside the circle
    look inside when margin >= e_k + e_j: without it, robots flying side by side, each
    with the others' positions lagging behind, each saw another inside its circle to a
    robot behind them and all let that link go (n = 200, 20% loss, seed 14: robots 51,
    172 and 156 to 165 at 424.8 s; docs/algorithm.md, "Keeping the swarm connected").

    A neighbour whose id is in `quiet` (silent for a while: cut off, dead, or its
    messages lost) witnesses only a link to another quiet one: it may not hear j at all.
    Without it, in a partition a robot cut off (still counted within its ttl, at its
    predicted position) witnessed the links of robots on the other side to their own
    neighbours, and they let them go (partition-n14 seed 15: robot 11 flew from 6 and 7
    at 9.0-9.4 s on robot 0, silent since the cut at 8.0 s).
    """
    heard_lately = [k for k in neighbours if k.id not in quiet]
    links = []
    for j in neighbours:
        witnessed = False
        # a quiet witness stands in only for a link to a robot quiet too
        witnesses = neighbours if j.id in quiet else heard_lately
        if margin > 0.0:
            # symmetric in i and j as floats: both ends of a link compute the same
            half = 0.5 * math.sqrt((x - j.x) * (x - j.x) + (y - j.y) * (y - j.y)) - margin
            mx, my = (x + j.x) / 2, (y + j.y) / 2
            for k in witnesses:
                if half <= 0.0:
                    break
                if k is j:
                    continue
                if (k.x - mx) * (k.x - mx) + (k.y - my) * (k.y - my) < half * half:
                    witnessed = True
                    break
        else:
            for k in witnesses:
                if k is not j and (x - k.x) * (j.x - k.x) + (y - k.y) * (j.y - k.y) < 0.0:
                    witnessed = True
                    break
        if not witnessed:
            links.append(j)
    return links


def link_share(
    x: float,
    y: float,
    dx: float,
    dy: float,
    neighbours: Sequence[NeighbourMsg],
    radius: float,
    margin: float = 0.0,
    quiet: Collection[int] = (),
) -> float:
    """The largest share in [0, 1] of the step (dx, dy) that keeps every kept link.

    For each Gabriel link the robot must end the step in the disk of `radius` around the
    link's midpoint (or, if it already stands outside that disk, no farther from the
    midpoint than it is): the disk is convex and holds the robot's start, so the whole
    straight step stays in it, and the allowed shares of the step form an interval [0, s].
    `margin` is `gabriel_links`'s: how far inside its circle a witness must lie, and
    `quiet` its neighbours that witness only links to one another.
    """
    return _tightest_link(x, y, dx, dy, neighbours, radius, margin, quiet)[0]


def _tightest_link(
    x: float,
    y: float,
    dx: float,
    dy: float,
    neighbours: Sequence[NeighbourMsg],
    radius: float,
    margin: float,
    quiet: Collection[int] = (),
) -> tuple[float, NeighbourMsg | None]:
    """`link_share` and the kept link that allows it (ties: the lowest id), None at 1."""
    share, tight = 1.0, None
    a = dx * dx + dy * dy
    if a == 0.0:
        return share, tight
    for j in gabriel_links(x, y, neighbours, margin, quiet):
        bound = _disk_share(x, y, dx, dy, j.x, j.y, radius, a)
        if bound < share or (bound == share and tight is not None and j.id < tight.id):
            share, tight = bound, j
    return share, tight


def held_share(
    x: float,
    y: float,
    dx: float,
    dy: float,
    held: Sequence[NeighbourMsg],
    radius: float,
    r: float,
) -> float:
    """The largest share in [0, 1] of the step (dx, dy) that keeps every held link.

    A held neighbour (silent, at its last known position) within r is held as a kept
    link of `link_share` is, one-sided: unless another held robot lies strictly inside
    the circle on the link as diameter, the robot ends the step within `radius` of the
    link's midpoint, or no farther from it than it is. It keeps the robot within about
    2 `radius` of where the silent one was (a robot that died stands still). A heard
    robot is no witness: it may never have heard the silent one (a robot that died
    before it came into range), and it would let the link go and fly on.
    """
    return _tightest_held(x, y, dx, dy, held, radius, r)[0]


def _tightest_held(
    x: float,
    y: float,
    dx: float,
    dy: float,
    held: Sequence[NeighbourMsg],
    radius: float,
    r: float,
) -> tuple[float, NeighbourMsg | None]:
    """`held_share` and the held link that allows it (ties: the lowest id), None at 1."""
    share, tight = 1.0, None
    a = dx * dx + dy * dy
    if a == 0.0:
        return share, tight
    for g in held:
        if (g.x - x) * (g.x - x) + (g.y - y) * (g.y - y) > r * r:
            continue
        bound = _disk_share(x, y, dx, dy, g.x, g.y, radius, a)
        if not (bound < share or (bound == share and tight is not None and g.id < tight.id)):
            continue  # cannot lower the share: its witness test is not needed
        witnessed = False
        for k in held:
            if k.id != g.id and (x - k.x) * (g.x - k.x) + (y - k.y) * (g.y - k.y) < 0.0:
                witnessed = True
                break
        if not witnessed:
            share, tight = bound, g
    return share, tight


def slide_onto(
    x: float, y: float, dx: float, dy: float, jx: float, jy: float, radius: float
) -> tuple[float, float]:
    """The step (dx, dy) with its end point moved to the nearest point of the link's disk.

    The disk is `_disk_share`'s: B(m, rho) with m the midpoint of (x, y) and (jx, jy) and
    rho = max(radius, |p - m|), so it holds the start. An end point inside stays; one
    outside goes to m + rho (e - m)/|e - m|, the disk's nearest point. The projection onto
    a convex set is non-expansive and the start is its own projection, so the new step
    is no longer than the old one (never above vmax), and a robot at its link's limit
    slides along the circle instead of stopping.
    """
    mx, my = (x + jx) / 2, (y + jy) / 2
    wx, wy = x - mx, y - my
    rho2 = max(radius * radius, wx * wx + wy * wy)
    ex, ey = wx + dx, wy + dy
    e2 = ex * ex + ey * ey
    if e2 <= rho2:
        return dx, dy
    f = math.sqrt(rho2) / math.sqrt(e2)
    return ex * f - wx, ey * f - wy


def _disk_share(
    x: float, y: float, dx: float, dy: float, jx: float, jy: float, radius: float, a: float
) -> float:
    """The largest share of the step (dx, dy), a = |d|^2 > 0, that the link to (jx, jy) allows."""
    wx, wy = x - (x + jx) / 2, y - (y + jy) / 2  # from the midpoint to the robot
    w2 = wx * wx + wy * wy
    rho2 = max(radius * radius, w2)
    ex, ey = wx + dx, wy + dy
    if ex * ex + ey * ey <= rho2:
        return 1.0
    b = wx * dx + wy * dy
    # |w + s d|^2 = rho^2 at s = (-b + sqrt(b^2 - a (|w|^2 - rho^2))) / a
    root = (-b + math.sqrt(max(0.0, b * b - a * (w2 - rho2)))) / a
    return max(0.0, root)


def _latecomer(b: Broadcast) -> bool:
    """A robot of stage one without an ID: among robots of stage two, one still to rejoin."""
    return b.stage == STAGE_LINE and b.N == 0


def _rejoin(
    my_id: int,
    me: Broadcast,
    shared: Broadcast,
    q_i: float,
    F: float,
    w1_pos: tuple[float, float] | None,
    neighbours: Sequence[NeighbourMsg],
    frame: _Frame,
    p: LawParams,
) -> tuple[float, float, Broadcast]:
    """Q̂, M̂ of a latecomer (`rejoin`) and its ID once it stands in a vacant site's cell.

    It holds its place until it has taken the formation's K̄ and phi (its frame is then
    the formation's) and knows z_1's position: relayed, or, with no relay (z_1 silent),
    where a robot of stage two puts site 1 (`lattice_origin`).
    """
    shared = replace(shared, calm=False)
    agreed = shared.K == me.K and abs(shared.phi - me.phi) < p.phi_tol
    last = p.n
    if agreed and w1_pos is None:
        # z_1 is silent (dead, restarting, cut off) and its relay gone: site 1 is where
        # the lattice puts it, from a robot of stage two and its ID, and it is the only
        # site sought (a new z_1 is a source of the relay again, and the others' sites,
        # from lattice positions that may disagree, are sought from it)
        w1_pos, last = lattice_origin(me.K, neighbours, frame, p), 1
    site = None
    if agreed and w1_pos is not None:
        site = vacant_site(my_id, me.K, w1_pos, q_i, F, neighbours, frame, p, last)
    if site is None:
        return q_i, F, shared
    N, Q_hat, M_hat = site
    if abs(Q_hat - q_i) < p.s1 / 2 and abs(M_hat - F) < p.s2 / 2:
        shared = replace(shared, N=N, stage=STAGE_RECTANGLE, xi=slot_row(N, me.K))
    return Q_hat, M_hat, shared


def _by_id(m: NeighbourMsg) -> int:
    return m.id


def _q(seen: _Seen | None) -> float | None:
    return None if seen is None else seen.q


def _nearest(q_i: float, seen: Sequence[_Seen], direction: float) -> _Seen | None:
    """The nearest robot on the given side (+1: larger q, -1: smaller q), or None."""
    best = None
    for s in seen:
        gap = direction * (s.q - q_i)
        if gap > 0 and (best is None or gap < direction * (best.q - q_i)):
            best = s
    return best


def _nearest_left_right(q_i: float, seen: Sequence[_Seen]) -> tuple[_Seen | None, _Seen | None]:
    """Alpha (largest q below q_i) and beta (smallest q above q_i), (11)."""
    alpha = beta = None
    for s in seen:
        if s.q < q_i and (alpha is None or s.q > alpha.q):
            alpha = s
        elif s.q > q_i and (beta is None or s.q < beta.q):
            beta = s
    return alpha, beta


def _count_and_start(
    state: AgentState,
    shared: Broadcast,
    calm: bool,
    alpha: _Seen | None,
    beta: _Seen | None,
    same: Sequence[_Seen],
    neighbours: Sequence[NeighbourMsg],
    p: LawParams,
    holding: bool = False,
    left_silent: bool = False,
) -> tuple[int, Broadcast]:
    """Stage one's bookkeeping: detect the line locally, count N, start stage two.

    A robot is settled after `settle_steps` steps in which it and every line neighbour
    (same row, still in stage one) were calm and agreed on K and phi. A settled robot
    with no alpha takes N = 1; one whose alpha holds N takes N_alpha + 1. Stage two
    starts at the rightmost robot once it holds N = n, and spreads through neighbours.
    `holding` (rejoin, a silent neighbour held): a robot that holds an ID and hears no
    alpha keeps its ID rather than take N = 1. `left_silent` (rejoin, `cut_off_left`):
    one without an ID and no alpha does not take N = 1 either, while the neighbour it
    holds on its left may be its alpha.
    """
    me = state.shared
    line = [s.msg.shared for s in same if s.msg.shared.stage == STAGE_LINE]
    quiet = all(b.calm and b.K == me.K and abs(b.phi - me.phi) < p.phi_tol for b in line)
    calm_steps = state.calm_steps + 1 if calm and quiet else 0
    N = me.N if p.keep_count else 0
    if calm_steps >= p.settle_steps:
        if alpha is None and ((holding and me.N > 0) or left_silent):
            N = me.N  # its left neighbour may be silent (cut off, restarting), not gone
        elif alpha is None:
            N = 1
        elif alpha.msg.shared.N > 0:
            N = alpha.msg.shared.N + 1
    starts = N == p.n and beta is None
    # Once a neighbour is in stage two the count is complete, so the ID held at the last
    # step stands even if this step's neighbours (leaving row 1) broke the calm.
    joins = me.N > 0 and any(m.shared.stage == STAGE_RECTANGLE for m in neighbours)
    if joins:
        N = me.N
    if N > 0 and (starts or joins) and p.fold == "direct":
        # every robot takes its own row at once: row 1 then leaves the others out of S_i
        shared = replace(shared, N=N, stage=STAGE_RECTANGLE, xi=slot_row(N, me.K))
    elif N > 0 and (starts or joins):
        lower = N > me.K
        shared = replace(
            shared,
            N=N,
            stage=STAGE_RECTANGLE,
            xi=2 if lower else 1,
            anchor=lower and N == p.n,  # z_n leads row 2, (17)
            arrival=1 if lower and N == p.n else 0,
        )
    else:
        shared = replace(shared, N=N)
    return calm_steps, shared


def _side_relay(
    is_side: bool,
    q_i: float,
    F: float,
    neighbours: Sequence[NeighbourMsg],
    frame: _Frame,
    first: bool,
    n: int,
) -> tuple[tuple[float, float] | None, Relay | None]:
    """Where the side robot is, in the robot's own frame, and the relay to pass on.

    The side robot (z_1 for W1, z_K̄ for W2) is its own source. Any other robot takes
    the neighbour fewest hops from the source (ties to the lowest id) and adds that
    neighbour's offset to where it sees the neighbour; a relay longer than n hops has
    lost its source and is dropped.
    """
    if is_side:
        return (q_i, F), Relay(0.0, 0.0, 0)
    best: tuple[int, int, NeighbourMsg, Relay] | None = None
    for m in neighbours:
        relay = m.shared.w1 if first else m.shared.w2
        if relay is not None and (best is None or (relay.hops, m.id) < best[:2]):
            best = (relay.hops, m.id, m, relay)
    if best is None or best[0] + 1 > n:
        return None, None
    _, _, m, relay = best
    wq, wc = frame.q(m.x, m.y) + relay.dq, frame.c(m.x, m.y) + relay.dc
    return (wq, wc), Relay(wq - q_i, wc - F, relay.hops + 1)


def _lower_row(
    my_id: int,
    me: Broadcast,
    shared: Broadcast,
    frame: _Frame,
    q_i: float,
    F: float,
    M: float,
    same: Sequence[_Seen],
    neighbours: Sequence[NeighbourMsg],
    w1_pos: tuple[float, float] | None,
    w2_pos: tuple[float, float] | None,
    p: LawParams,
) -> tuple[float, float, Broadcast]:
    """Q̂, M̂ and the row change of a robot in row xi >= 2, (17)-(23).

    Rows work like a conveyor: robots flow left along even rows and right along odd
    ones. The anchor of a row holds its upstream side line (W2 for even rows, W1 for
    odd) s2 below the row above; the others keep spacing s1, and one whose target
    would pass the downstream side line moves down by s2 and joins the next row, where
    it becomes the anchor: the newest arrival (of two that arrived in the same step, the
    higher id), or with `anchor = "first"` the first (the lower id).
    """
    even = me.xi % 2 == 0
    down_dir = -1.0 if even else 1.0  # along q: even rows flow left, odd rows right
    upstream = w2_pos if even else w1_pos
    downstream = w1_pos if even else w2_pos
    anchors = [s for s in same if s.msg.shared.anchor]
    # the row's lead anchor; an anchor that sees one ranked before itself lets go
    if p.anchor == "first":
        lead = min(anchors, key=lambda s: (s.msg.shared.arrival, s.msg.id), default=None)
        outranked = lead is not None and (lead.msg.shared.arrival, lead.msg.id) < (
            me.arrival, my_id
        )
    else:
        lead = max(anchors, key=lambda s: (s.msg.shared.arrival, s.msg.id), default=None)
        outranked = lead is not None and (lead.msg.shared.arrival, lead.msg.id) > (
            me.arrival, my_id
        )

    if me.anchor and not outranked:
        ahead = _nearest(q_i, same, down_dir)
        if upstream is None:
            Q_hat = q_i  # its side line is not known (yet): hold, chase nobody
        elif ahead is not None and down_dir * (ahead.q - upstream[0]) < 0:
            Q_hat = (q_i + ahead.q) / 2  # (17): chase the next robot while it is upstream
        else:
            Q_hat = (q_i + upstream[0]) / 2  # placed at its side line, Q = q_eta
        across = p.gamma == "across"
        above = [
            (abs(frame.c(m.x, m.y) - F) if across else abs(frame.q(m.x, m.y) - q_i),
             frame.c(m.x, m.y))
            for m in neighbours
            if m.shared.xi == me.xi - 1
        ]  # fmt: skip
        if above:
            c_gamma = min(above)[1]  # gamma_i: the nearest robot of row xi - 1
            M_hat = (c_gamma + F - p.s2) / 2  # M̄_i
        elif me.xi == 2 and w2_pos is not None:
            M_hat = (w2_pos[1] + F - p.s2) / 2  # (17) with z_K̄'s relayed position
        else:
            M_hat = M
        landed = abs(M_hat - F) <= p.landed_tol / 2  # M̂ - F is half the way still to go
        return Q_hat, M_hat, replace(shared, descending=me.descending and not landed)

    # A member: the row's lead anchor counts as its upstream end, wherever it stands,
    # and no further downstream than the side line it is heading for (an arrival lands a
    # little downstream of it; taken at face value it would push a robot out too many).
    members = [s for s in same if s is not lead]
    ahead = _nearest(q_i, members, down_dir)
    behind = _nearest(q_i, members, -down_dir)
    q_behind = _q(behind)
    if behind is None and lead is not None:
        q_behind = lead.q
        if upstream is not None and down_dir * (lead.q - upstream[0]) > 0:
            q_behind = upstream[0]
    q_left, q_right = (_q(ahead), q_behind) if even else (q_behind, _q(ahead))
    Q = line_target(q_i, q_left, q_right, p.s1)
    passes_down = downstream is not None and down_dir * (Q - downstream[0]) > p.cross_tol
    passes_up = (  # (22) as printed: the upstream side line too
        p.row_change == "both"
        and upstream is not None
        and down_dir * (upstream[0] - Q) > p.cross_tol
    )
    if p.agreement == "chain" and q_behind is not None:
        # move s1 downstream of the robot behind; the row change stays (22)'s, on the
        # averaged target (a stale neighbour moves that target half as far)
        Q = q_behind + down_dir * p.s1
    if passes_down or passes_up:
        # (20)-(22): the target passes the downstream side: move down s2, join the next row.
        below = [m.shared.arrival for m in neighbours if m.shared.xi == me.xi + 1]
        shared = replace(
            shared, xi=me.xi + 1, anchor=True, descending=True, arrival=1 + max(below, default=0)
        )
        return q_i, F - p.s2, shared
    return Q, M, replace(shared, anchor=False, descending=False)
