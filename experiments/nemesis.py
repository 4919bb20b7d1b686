"""The launcher's nemesis: it kills, restarts, pauses and resumes robot processes on time.

The schedule is the config's `[[faults.events]]` (partitions are the world's channel's,
not the launcher's). Times are simulated seconds: the launcher reads the world's start
announcement and acts when the run's clock passes each one. Every action is appended to
`nemesis.jsonl` in the run directory as it happens.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal

from experiments.fleet import Child
from world.nemesis import Outage

NEMESIS_NAME = "nemesis.jsonl"

Act = Literal["kill", "restart", "pause", "resume"]


@dataclass(frozen=True, order=True)
class Action:
    """One thing the nemesis does to one robot's process at simulated time t (s)."""

    t: float
    robot: int
    act: Act


def actions_of(outages: tuple[Outage, ...]) -> list[Action]:
    """The schedule's actions in time order."""
    actions = []
    for o in outages:
        down, up = ("kill", "restart") if o.kind == "kill" else ("pause", "resume")
        actions.append(Action(o.start, o.robot, down))
        if o.end is not None:
            actions.append(Action(o.end, o.robot, up))
    return sorted(actions)


class Nemesis:
    """Carries out the schedule on the launcher's agent processes.

    Args:
        outages: the schedule.
        agents: the robots' processes, by id; a restart replaces its entry.
        start_agent: starts robot i's process again.
        out: the run directory (its `nemesis.jsonl`).
    """

    def __init__(
        self,
        outages: tuple[Outage, ...],
        agents: list[Child],
        start_agent: Callable[[int], Child],
        out: Path,
    ) -> None:
        self.pending = actions_of(outages)
        self.agents = agents
        self.start_agent = start_agent
        self.done: list[dict[str, object]] = []
        self._paused: set[int] = set()
        self._log: IO[str] = open(out / NEMESIS_NAME, "a", encoding="utf-8")

    def next_at(self) -> float | None:
        """Simulated time of the next action, or None."""
        return self.pending[0].t if self.pending else None

    def act(self, t: float) -> None:
        """Do every action due at simulated time t (s)."""
        while self.pending and self.pending[0].t <= t:
            action = self.pending.pop(0)
            child = self.agents[action.robot]
            if action.act == "kill":
                child.expected_exit = True
                child.process.kill()
            elif action.act == "restart":
                child = self.agents[action.robot] = self.start_agent(action.robot)
            elif action.act == "pause":
                child.process.send_signal(signal.SIGSTOP)
                self._paused.add(action.robot)
            else:
                child.process.send_signal(signal.SIGCONT)
                self._paused.discard(action.robot)
            record = {"t": t, "at": action.t, "wall": time.time(), "robot": action.robot,
                      "action": action.act, "pid": child.process.pid}  # fmt: skip
            self.done.append(record)
            self._log.write(json.dumps(record) + "\n")
            self._log.flush()

    def close(self) -> None:
        """Resume any robot still paused (so that it can be stopped) and close the log."""
        for robot in sorted(self._paused):
            if self.agents[robot].process.poll() is None:
                self.agents[robot].process.send_signal(signal.SIGCONT)
        self._paused.clear()
        self._log.close()
