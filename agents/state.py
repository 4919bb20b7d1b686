"""What a robot knows and what it tells its neighbours.

The names follow the paper: K (row length), psi (heading of the formation), phi (its
orientation), xi (row number), N (ID counted from the leftmost robot). Everything else is
this implementation's: the line-formed detector and the relays of the side lines W1, W2
(docs/algorithm.md says why each exists).
"""

from __future__ import annotations

from dataclasses import dataclass

STAGE_LINE = 1  # stage one: align on one line and count IDs
STAGE_RECTANGLE = 2  # stage two: fold the line into rows


@dataclass(frozen=True, slots=True)
class Relay:
    """What a robot knows of a side robot, z_1 (for W1) or z_K̄ (for W2).

    Offsets are relative to the robot that sends them, in its (l(phi - pi/2), l(phi))
    frame, so they stay true while the whole formation drifts at v0.

    Attributes:
        dq: along-row offset q_side - q_sender (m).
        dc: across-row offset c_side - c_sender (m).
        hops: hops from the side robot; 0 means the sender is the side robot.
    """

    dq: float
    dc: float
    hops: int


@dataclass(frozen=True, slots=True)
class Broadcast:
    """The coordination variables a robot shares with its neighbours every step.

    Attributes:
        K: K_i, the row length it currently agrees on (eqs. 4-5).
        psi: psi_i, heading of the formation (eq. 6), rad.
        phi: phi_i, orientation of the rows (eqs. 7-8), rad.
        xi: xi_i, the row it belongs to, 1 = first row.
        N: N_i, its ID counted from the leftmost robot; 0 = not counted yet.
        stage: 1 (line) or 2 (rectangle).
        calm: its own corrections were below the settle tolerance this step.
        anchor: it holds the upstream side line of its row (stage two, rows >= 2).
        descending: it changed row and is still on its way down to the new row's line;
            its row-mates leave it out of their line offset M until it lands.
        arrival: order of arrival in its row; the newest arrival is the anchor.
        w1: what it knows of z_1 (side line W1), or None.
        w2: what it knows of z_K̄ (side line W2), or None.
    """

    K: int
    psi: float
    phi: float
    xi: int = 1
    N: int = 0
    stage: int = STAGE_LINE
    calm: bool = False
    anchor: bool = False
    descending: bool = False
    arrival: int = 0
    w1: Relay | None = None
    w2: Relay | None = None


@dataclass(frozen=True, slots=True)
class AgentState:
    """A robot's whole state: its id, what it shares, and its private counter.

    Attributes:
        id: the robot's own id (breaks ties between two anchors that arrived together).
        shared: the variables it broadcasts.
        calm_steps: consecutive steps it and its line neighbours have been calm.
    """

    id: int
    shared: Broadcast
    calm_steps: int = 0

    @classmethod
    def initial(cls, id: int, K: int, heading: float, phi: float) -> AgentState:
        """The state at k = 0: K_i(0), psi_i(0) = Theta_i(0), phi_i(0), xi_i(0) = 1."""
        return cls(id, Broadcast(K=K, psi=heading, phi=phi))


@dataclass(frozen=True, slots=True)
class NeighbourMsg:
    """One neighbour as the robot sees it: where the neighbour was and what it said.

    Attributes:
        id: the neighbour's robot id (from the key it arrived on, never the payload).
        x: its position, m.
        y: its position, m.
        shared: its coordination variables.
    """

    id: int
    x: float
    y: float
    shared: Broadcast
