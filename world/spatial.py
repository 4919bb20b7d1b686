"""Who is near whom: r-disk neighbour sets from a k-d tree, and connectivity.

The world answers "who is near", never the agents. Robots i != j are neighbours when
||p_i - p_j|| <= r (the closed disk D_{i,r} of the paper).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


class Links(Protocol):
    """What a broadcast round's bookkeeping reads of the r-disk graph (world.tracking)."""

    @property
    def n(self) -> int:
        """Number of robots."""
        ...

    @property
    def links(self) -> int:
        """Number of directed links."""
        ...

    @property
    def senders(self) -> np.ndarray:
        """(m,) sending robot of each link, ascending within a receiver."""
        ...

    @property
    def receivers(self) -> np.ndarray:
        """(m,) receiving robot of each link, sorted."""
        ...

    def connected(self) -> bool:
        """Whether the undirected graph is connected."""
        ...


@dataclass(frozen=True)
class Neighbourhoods:
    """The r-disk graph of one snapshot, as directed links grouped by receiver.

    Attributes:
        n: number of robots.
        senders: (m,) sending robot of each link, ascending within a receiver.
        start: (n + 1,) links of receiver i are start[i]:start[i + 1].
    """

    n: int
    senders: np.ndarray
    start: np.ndarray

    @cached_property
    def receivers(self) -> np.ndarray:
        """(m,) receiving robot of each directed link, sorted (built when first asked)."""
        return np.repeat(np.arange(self.n, dtype=np.intp), np.diff(self.start))

    def of(self, i: int) -> np.ndarray:
        """The neighbours N_i of robot i, ascending ids."""
        return self.senders[self.start[i] : self.start[i + 1]]

    @property
    def links(self) -> int:
        """Number of directed links (deliveries of one broadcast round)."""
        return int(self.senders.size)

    def connected(self) -> bool:
        """Whether the undirected graph is connected (Assumption 2.1)."""
        if self.n <= 1:
            return True
        graph = coo_matrix(
            (np.ones(self.senders.size, dtype=np.int8), (self.receivers, self.senders)),
            shape=(self.n, self.n),
        )
        count, _ = connected_components(graph, directed=False)
        return count == 1


def neighbourhoods(positions: np.ndarray, r: float) -> Neighbourhoods:
    """The r-disk graph of `positions` ((n, 2) array) from a k-d tree, not all pairs."""
    n = len(positions)
    pairs = cKDTree(positions).query_pairs(r, output_type="ndarray")
    receivers = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.intp)
    senders = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.intp)
    order = np.lexsort((senders, receivers))
    receivers, senders = receivers[order], senders[order]
    start = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(receivers, minlength=n), out=start[1:])
    return Neighbourhoods(n, senders, start)


def is_connected(positions: np.ndarray, r: float) -> bool:
    """Whether the r-disk graph of `positions` is connected."""
    return neighbourhoods(np.asarray(positions, dtype=float).reshape(-1, 2), r).connected()
