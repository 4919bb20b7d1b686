"""Key expressions: every key of a run lives under ``zenform/<run>/``.

Each robot subscribes only to its own keys, so it cannot hear anything the world did
not deliver to it; the world subscribes to the wildcards of all robots.

=================================  =========  =======================================
key                                publisher  payload (transport.codec)
=================================  =========  =======================================
``agent/<id>/broadcast``           agent      StateMsg: what it tells its neighbours
``agent/<id>/command``             agent      CommandMsg: its velocity command
``world/<id>/pose``                world      PoseMsg: its own sensed pose
``world/<id>/deliveries``          world      DeliveryMsg: neighbour messages that got through
``control``                        world      ControlMsg: start / stop
``setup/<id>``                     world      queryable: SetupMsg (law params, initial state)
``snapshot``                       world      queryable: SnapshotMsg (poses, stages, K̄, error)
``alive/world``                    world      liveliness token
``alive/agent/<id>``               agent      liveliness token
=================================  =========  =======================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from zenform.transport.errors import TransportError

PREFIX = "zenform"
_RUN_NAME = re.compile(r"[A-Za-z0-9_.\-]+")


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run.

    Attributes:
        run: the run's name; letters, digits, ``_ . -`` only (no Zenoh wildcards).
    """

    run: str

    def __post_init__(self) -> None:
        if not _RUN_NAME.fullmatch(self.run):
            raise TransportError(f"run name {self.run!r}: use letters, digits, '_', '.', '-' only")

    @property
    def root(self) -> str:
        """The prefix of every key of the run."""
        return f"{PREFIX}/{self.run}"

    def broadcast(self, robot: int) -> str:
        """Where robot `robot` publishes its broadcast state."""
        return f"{self.root}/agent/{robot}/broadcast"

    def command(self, robot: int) -> str:
        """Where robot `robot` publishes its velocity command."""
        return f"{self.root}/agent/{robot}/command"

    def pose(self, robot: int) -> str:
        """Where the world tells robot `robot` its own pose."""
        return f"{self.root}/world/{robot}/pose"

    def deliveries(self, robot: int) -> str:
        """Where the world hands robot `robot` the messages that reached it."""
        return f"{self.root}/world/{robot}/deliveries"

    def setup(self, robot: int) -> str:
        """The world's queryable of robot `robot`'s parameters and initial state."""
        return f"{self.root}/setup/{robot}"

    def agent_alive(self, robot: int) -> str:
        """Robot `robot`'s liveliness token."""
        return f"{self.root}/alive/agent/{robot}"

    @property
    def control(self) -> str:
        """The world's start/stop announcements."""
        return f"{self.root}/control"

    @property
    def snapshot(self) -> str:
        """The world's queryable of the current state of the run."""
        return f"{self.root}/snapshot"

    @property
    def world_alive(self) -> str:
        """The world's liveliness token."""
        return f"{self.root}/alive/world"

    @property
    def all_broadcasts(self) -> str:
        """Wildcard over every robot's broadcast key."""
        return f"{self.root}/agent/*/broadcast"

    @property
    def all_commands(self) -> str:
        """Wildcard over every robot's command key."""
        return f"{self.root}/agent/*/command"

    @property
    def all_deliveries(self) -> str:
        """Wildcard over every robot's deliveries key (what an observer may watch)."""
        return f"{self.root}/world/*/deliveries"

    @property
    def all_setups(self) -> str:
        """Wildcard over every robot's setup key."""
        return f"{self.root}/setup/*"

    @property
    def all_agents_alive(self) -> str:
        """Wildcard over every robot's liveliness token."""
        return f"{self.root}/alive/agent/*"


def robot_of(key: str) -> int | None:
    """The robot id in a key such as ``zenform/run/agent/3/broadcast``, or None.

    The id is the path segment after ``agent``, ``world``, ``setup`` or ``alive/agent``;
    a segment that is not a canonical non-negative decimal integer gives None.
    """
    parts = key.split("/")
    for i, part in enumerate(parts[:-1]):
        if part in ("agent", "world", "setup") and i >= 2:
            text = parts[i + 1]
            if text.isascii() and text.isdigit() and (text == "0" or not text.startswith("0")):
                return int(text)
            return None
    return None
