"""The neighbour table: what a robot has heard from its neighbours since its last step."""

from __future__ import annotations

from agents.state import NeighbourMsg
from agents.wire import neighbour
from transport.codec import StateMsg


class NeighbourTable:
    """The paper's information pattern: each neighbour's latest message of this period.

    Entries are kept from one step of the robot to the next only: a neighbour that was
    not heard since the last step is not a neighbour now (N_i(k) in the paper).
    """

    def __init__(self) -> None:
        self._latest: dict[int, StateMsg] = {}

    def put(self, msg: StateMsg) -> None:
        """Keep `msg` as its sender's latest message (a later one replaces it)."""
        self._latest[msg.id] = msg

    def take(self) -> list[NeighbourMsg]:
        """The neighbours heard since the last call, by id; the table is emptied."""
        latest, self._latest = self._latest, {}
        return [neighbour(latest[i]) for i in sorted(latest)]

    def __len__(self) -> int:
        return len(self._latest)
