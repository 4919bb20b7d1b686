"""The launcher's nemesis: it kills, restarts, pauses and resumes robot processes on time.

It acts on processes: with `run.agents_per_process` > 1 a robot's outage takes every
robot of its process, and each record names them (``robots``).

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

from zenform.experiments.run.fleet import Child
from zenform.world.nemesis import Outage

NEMESIS_NAME = "nemesis.jsonl"

Act = Literal["kill", "restart", "pause", "resume"]


@dataclass(frozen=True, order=True)
class Action:
    """One thing the nemesis does to one agent process at simulated time t (s).

    Attributes:
        t: when, s of simulated time.
        process: the process's index in the launcher's list.
        act: what it does.
        robot: the lowest id of the robots the schedule named for it.
    """

    t: float
    process: int
    act: Act
    robot: int


def actions_of(outages: tuple[Outage, ...], process_of: Callable[[int], int]) -> list[Action]:
    """The schedule's actions on processes in time order, one per process and moment.

    A process goes down and up as a whole: robots of one process struck by the same
    outage give one action (the config refuses different outages that overlap).
    """
    actions: dict[tuple[float, int, Act], int] = {}
    for o in outages:
        down: Act = "kill" if o.kind == "kill" else "pause"
        up: Act = "restart" if o.kind == "kill" else "resume"
        process = process_of(o.robot)
        for t, act in ((o.start, down), (o.end, up)):
            if t is not None:
                key = (t, process, act)
                actions[key] = min(actions.get(key, o.robot), o.robot)
    return sorted(Action(t, process, act, robot) for (t, process, act), robot in actions.items())


class Nemesis:
    """Carries out the schedule on the launcher's agent processes.

    Args:
        outages: the schedule.
        agents: the agent processes; a restart replaces its entry.
        groups: the robots each process holds (the same order).
        start_agent: starts process p again (with the same robots).
        out: the run directory (its `nemesis.jsonl`).
    """

    def __init__(
        self,
        outages: tuple[Outage, ...],
        agents: list[Child],
        groups: list[tuple[int, ...]],
        start_agent: Callable[[int], Child],
        out: Path,
    ) -> None:
        holder = {robot: p for p, robots in enumerate(groups) for robot in robots}
        self.pending = actions_of(outages, holder.__getitem__)
        self.agents = agents
        self.groups = groups
        self.start_agent = start_agent
        self.done: list[dict[str, object]] = []
        self._paused: set[int] = set()  # processes
        self._log: IO[str] = open(out / NEMESIS_NAME, "a", encoding="utf-8")

    def next_at(self) -> float | None:
        """Simulated time of the next action, or None."""
        return self.pending[0].t if self.pending else None

    def act(self, t: float) -> None:
        """Do every action due at simulated time t (s)."""
        while self.pending and self.pending[0].t <= t:
            action = self.pending.pop(0)
            p = action.process
            child = self.agents[p]
            if action.act == "kill":
                child.expected_exit = True
                child.process.kill()
            elif action.act == "restart":
                child = self.agents[p] = self.start_agent(p)
            elif action.act == "pause":
                child.process.send_signal(signal.SIGSTOP)
                self._paused.add(p)
            else:
                child.process.send_signal(signal.SIGCONT)
                self._paused.discard(p)
            # `robot` is the one the schedule named; `robots` all that went with it
            record = {"t": t, "at": action.t, "wall": time.time(), "robot": action.robot,
                      "robots": list(self.groups[p]), "action": action.act,
                      "pid": child.process.pid}  # fmt: skip
            self.done.append(record)
            self._log.write(json.dumps(record) + "\n")
            self._log.flush()

    def close(self) -> None:
        """Resume any process still paused (so that it can be stopped) and close the log."""
        for p in sorted(self._paused):
            if self.agents[p].process.poll() is None:
                self.agents[p].process.send_signal(signal.SIGCONT)
        self._paused.clear()
        self._log.close()
