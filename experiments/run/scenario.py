"""What a config asks beyond the law: the variant, the clocks, the faults, the nemesis.

`sim` and the launcher build them here alike, so that both run the same experiment.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Final

import numpy as np

from zenform.agents.clock import SampleClock
from zenform.agents.controller import Variant
from zenform.experiments.run.config import Config
from zenform.world import seeds
from zenform.world.channel import Burst, FaultChannel, Faults, Partition
from zenform.world.nemesis import Outage

ROBOT_OPTIONS: Final = tuple(f.name for f in fields(Variant) if f.name != "name")


def variant_of(config: Config) -> Variant:
    """The robot the config runs (agent.variant and its options, which [agent] names alike)."""
    a = config.agent
    return Variant(a.variant, **{name: getattr(a, name) for name in ROBOT_OPTIONS})


def clocks_of(config: Config) -> tuple[SampleClock, ...]:
    """Every robot's sampling clock: phase, period deviation e_i and jitter, from the seed."""
    n, T, c = config.swarm.n, config.params.T, config.clocks
    phases = np.zeros(n)
    if c.phase == "random":
        phases = seeds.stream(config.seed, seeds.CLOCK_PHASES).random(n) * T
    rates = np.zeros(n)
    if c.skew > 0.0:
        rates = seeds.stream(config.seed, seeds.CLOCK_RATES).uniform(-c.skew, c.skew, n)
    key = seeds.draw_key(config.seed, seeds.CLOCK_JITTER)
    return tuple(
        SampleClock(i, T, float(phases[i]), float(rates[i]), c.jitter, key) for i in range(n)
    )


def faults_of(config: Config) -> Faults:
    """The channel's faults, partitions of the nemesis schedule included."""
    f = config.faults
    burst = None if f.burst is None else Burst(f.burst.p, f.burst.r, f.burst.h, f.burst.k)
    partitions = tuple(
        Partition(frozenset(e.robots), e.at, e.at + (e.duration or 0.0))
        for e in f.events
        if e.kind == "partition"
    )
    return Faults(
        loss=f.loss,
        delay=f.delay,
        jitter=f.jitter,
        delay_dist=f.delay_dist,
        duplicate=f.duplicate,
        reorder=f.reorder,
        pose_noise=f.pose_noise,
        burst=burst,
        partitions=partitions,
    )


def channel_of(config: Config) -> FaultChannel:
    """The run's channel, its draws keyed by the seed."""
    return FaultChannel(
        faults_of(config),
        config.swarm.n,
        key=seeds.draw_key(config.seed, seeds.CHANNEL),
        noise_key=seeds.draw_key(config.seed, seeds.POSE_NOISE),
    )


def outages_of(config: Config) -> tuple[Outage, ...]:
    """Every robot killed or paused by the nemesis schedule, one entry per robot."""
    outages = []
    for e in config.faults.events:
        if e.kind == "kill":
            end = None if e.restart_after is None else e.at + e.restart_after
            outages += [Outage(i, "kill", e.at, end) for i in e.robots]
        elif e.kind == "pause":
            outages += [Outage(i, "pause", e.at, e.at + (e.duration or 0.0)) for i in e.robots]
    return tuple(outages)
