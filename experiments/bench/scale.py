"""Async runs with N agent processes: does every robot keep its period T?

For each N (default 25, 50, 100) it launches a real async run (`experiments.run.launch`:
the world broker plus N agent processes on this machine, T = 0.1 s, real time) for
`--duration` simulated seconds, with the robots uniform at the density of the paper's
Fig. 2 (14 robots in 6 m x 6 m, r = 3 m), and prints:

* control-loop lateness p50 / p99 as a fraction of T: how late each step started
  against the robot's own schedule (from the log's `timing` records);
* broker CPU share: the world process's CPU time over the wall time of the run, as a
  fraction of one core (from /proc, sampled every 0.5 s);
* delivery latency p50 / p99: from a neighbour's sample to the moment the receiving
  agent decoded its broadcast (every agent keeps its samples, `agent-<id>.msgpack`),
  in ms. The world holds deliveries until the receiver's next tick (a quarter period
  before its sample), so this is mostly that hold: up to T by design;
* too late: the share of deliveries that arrived after the sample they were meant for
  (the first sample at least T/2 after they were sent): the figure that matters to the
  law;
* RSS per agent: the median and the largest VmRSS of the agent processes, MB, over
  the robots each holds (`--per-process K`: K robots a process, each its own agent);
* agents: the CPU all agent processes used together, in cores (after start-up).

Target: N = 100 with p99 lateness < 0.1 T. The machine's core count is printed: all N
agents, the broker and the launcher share it.

Run: `.venv/bin/python experiments/bench/scale.py [--sizes 25 50 100] [--duration S]
[--per-process K] [--keep DIR]`; `--keep` leaves the run directories in DIR for
`experiments/bench/lateness.py` (where the late steps are). The lateness, too-late
and delivery figures are `experiments.run.timing`'s, the same as `summary.json`'s.

With `--compare`, each size runs with no security (``--insecure``), with usrpwd and
access control (the default of every launch) and over mutual TLS (certificates from
`zenform certs`), in turn, `--repeats` times, and a table of each one's median and
range follows: the cost of authentication and TLS (`[--compare [--repeats R]]`).
A benchmark, not a test: it prints a table and exits 0 either way.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from zenform.experiments.run.certs import make_certificates
from zenform.experiments.run.config import Config, config_from_dict
from zenform.experiments.run.fleet import child_processes
from zenform.experiments.run.launch import launch
from zenform.experiments.run.timing import run_timing
from zenform.transport.session import LOOPBACK

DENSITY = 14 / 36.0  # robots per m², as in paper_fig2
SAMPLE = 0.5  # s between /proc samples
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass
class ProcSampler:
    """Samples the launcher's children from /proc while a run goes."""

    parent: int
    log: Path
    rss: dict[int, int] = field(default_factory=dict)  # pid -> largest VmRSS, kB
    world_cpu: tuple[float, float] | None = None  # (first, last) CPU seconds
    world_wall: tuple[float, float] | None = None
    agent_cpu: dict[int, tuple[float, float]] = field(default_factory=dict)  # first (t, cpu)
    agent_cpu_last: dict[int, tuple[float, float]] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)

    def _running(self) -> bool:
        # The world logs poses only once every robot is up: start-up imports are over.
        try:
            return self.log.stat().st_size > 4096
        except OSError:
            return False

    def run(self) -> None:
        """Sample until `stop` is set (runs in a thread)."""
        while not self.stop.wait(SAMPLE):
            for pid, cmd in child_processes(self.parent).items():
                if " agent " in cmd:
                    rss = _rss_kb(pid)
                    if rss:
                        self.rss[pid] = max(self.rss.get(pid, 0), rss)
                    cpu = _cpu_seconds(pid)
                    if cpu is not None and self._running():
                        self.agent_cpu.setdefault(pid, (time.monotonic(), cpu))
                        self.agent_cpu_last[pid] = (time.monotonic(), cpu)
                elif " world " in cmd:
                    cpu = _cpu_seconds(pid)
                    if cpu is None:
                        continue
                    now = time.monotonic()
                    if self.world_cpu is None:
                        self.world_cpu, self.world_wall = (cpu, cpu), (now, now)
                    else:
                        self.world_cpu = (self.world_cpu[0], cpu)
                        self.world_wall = (self.world_wall[0], now)  # type: ignore[index]


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _cpu_seconds(pid: int) -> float | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def config_for(
    n: int, duration: float, seed: int, phase: str, per_process: int = 1
) -> Config:
    """An async run of n robots at Fig. 2's density that runs its full duration."""
    side = math.sqrt(n / DENSITY)
    return config_from_dict(
        {
            "name": f"scale-{n}",
            "seed": seed,
            "swarm": {"n": n, "K0": [5, 5], "area": [side, side]},
            "params": {"s1": 1.0, "s2": 1.0, "r": 3.0, "T": 0.1, "v0": 0.2, "vmax": 2.0},
            "run": {
                "mode": "async",
                "duration": duration,
                "stop_when_formed": False,
                "start_timeout": 300.0,
                "agents_per_process": per_process,
            },
            "clocks": {"phase": phase},
        },
        f"<scale {n}>",
    )


def measure(
    n: int,
    duration: float,
    seed: int,
    phase: str,
    workdir: Path,
    per_process: int = 1,
    security: str = "usrpwd",
    tls: Path | None = None,
) -> dict[str, Any]:
    """Launch one run of n agents, `per_process` to a process, and return its figures.

    `security` is ``"none"`` (insecure), ``"usrpwd"`` (every launch's default) or
    ``"tls"`` (usrpwd over mutual TLS with the certificates in `tls`).
    """
    config = config_for(n, duration, seed, phase, per_process)
    out = workdir / f"n{n}-{phase}-{security}"
    sampler = ProcSampler(os.getpid(), out / "log.msgpack")
    thread = threading.Thread(target=sampler.run, daemon=True)
    thread.start()
    try:
        summary = launch(
            config,
            out,
            quiet=True,
            insecure=security == "none",
            tls=tls if security == "tls" else None,
        )
    finally:
        sampler.stop.set()
        thread.join()
    timing = run_timing(out, config.params.T, n)
    nan = float("nan")
    cpu_share = float("nan")
    if sampler.world_cpu and sampler.world_wall and sampler.world_wall[1] > sampler.world_wall[0]:
        cpu_share = (sampler.world_cpu[1] - sampler.world_cpu[0]) / (
            sampler.world_wall[1] - sampler.world_wall[0]
        )
    # per robot: a process's RSS over the K robots it holds (the last may hold fewer)
    rss = np.array(list(sampler.rss.values())) / 1024.0 / per_process
    # CPU the agents used in the run proper (their start-up imports are left out)
    spans = [
        (sampler.agent_cpu_last[p][1] - c0) / (sampler.agent_cpu_last[p][0] - t0)
        for p, (t0, c0) in sampler.agent_cpu.items()
        if sampler.agent_cpu_last[p][0] > t0
    ]
    agents_cpu = float(np.sum(spans)) if spans else float("nan")
    return {
        "n": n,
        "phase": phase,
        "per_process": per_process,
        "steps": float(timing.steps),
        "late_p50": nan if timing.lateness_p50 is None else timing.lateness_p50,
        "late_p99": nan if timing.lateness_p99 is None else timing.lateness_p99,
        "cpu": cpu_share,
        "lat_p50": nan if timing.delivery_p50 is None else timing.delivery_p50 * 1e3,
        "lat_p99": nan if timing.delivery_p99 is None else timing.delivery_p99 * 1e3,
        "rss_med": float(np.median(rss)) if len(rss) else float("nan"),
        "rss_max": float(rss.max()) if len(rss) else float("nan"),
        "wall": summary.get("wall_seconds", float("nan")),
        "agents_cpu": agents_cpu,
        "late": nan if timing.too_late is None else timing.too_late,
        "security": _security_of(summary),
    }


def _security_of(summary: dict[str, Any]) -> str:
    """What the run's summary says protected it: ``none``, ``usrpwd`` or ``tls``."""
    security = summary.get("security") or {}
    if security.get("insecure", True):
        return "none"
    return "tls" if security.get("tls") else "usrpwd"


def main(
    sizes: list[int],
    duration: float,
    seed: int,
    phases: list[str],
    per_process: int = 1,
    keep: Path | None = None,
) -> None:
    """Measure every size and print the table and the verdict on the target.

    With `keep`, the runs' directories are left there (for `lateness.py`), not deleted.
    """
    print(f"{os.cpu_count()} cores; T = 0.1 s; {duration:g} s of simulated time per run; "
          f"{per_process} robot(s) per agent process; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")  # fmt: skip
    header = (
        f"{'N':>5} {'phase':>8} {'steps':>7} {'late p50':>9} {'late p99':>9} {'broker':>7} "
        f"{'deliv p50':>10} {'deliv p99':>10} {'too late':>9} {'RSS/agent':>14} {'agents':>7}"
    )
    print(header)
    print(
        f"{'':>5} {'':>8} {'':>7} {'(xT)':>9} {'(xT)':>9} {'(cores)':>7} {'(ms)':>10} "
        f"{'(ms)':>10} {'':>9} {'(MB, med/max)':>14} {'(cores)':>7}"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for phase in phases:
                where = keep if keep is not None else Path(tmp)
                row = measure(n, duration, seed, phase, where, min(per_process, n))
                rows.append(row)
                _print_row(row)
    for row in (r for r in rows if r["n"] == 100):
        ok = row["late_p99"] < 0.1
        print(f"target N = 100, p99 lateness < 0.1 T, {row['phase']} phases: "
              f"{'met' if ok else 'NOT met'} ({row['late_p99']:.3f} T)")  # fmt: skip


SECURITIES = ("none", "usrpwd", "tls")
COMPARED = (  # (figure, heading, format)
    ("late_p99", "late p99 (xT)", ".3f"),
    ("late", "too late", ".2%"),
    ("lat_p50", "deliv p50 (ms)", ".1f"),
    ("lat_p99", "deliv p99 (ms)", ".1f"),
    ("cpu", "broker (cores)", ".2f"),
    ("agents_cpu", "agents (cores)", ".2f"),
)


def compare(sizes: list[int], duration: float, seed: int, phase: str, repeats: int) -> None:
    """Every size with no security, usrpwd + access control and mutual TLS, in turn."""
    print(f"{os.cpu_count()} cores; load average at start {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        certs = Path(tmp) / "certs"
        make_certificates(certs, max(sizes), [LOOPBACK])
        for n in sizes:
            rows: dict[str, list[dict[str, Any]]] = {k: [] for k in SECURITIES}
            for r in range(repeats):
                for security in SECURITIES:
                    row = measure(n, duration, seed, phase, Path(tmp) / f"r{r}", 1, security, certs)
                    rows[security].append(row)
                    print(f"N = {n} repeat {r + 1} {row['security']:6s}: " + ", ".join(
                        f"{k} {row[k]:{f}}" for k, _, f in COMPARED), flush=True)  # fmt: skip
            print(f"N = {n}, {phase} phases, median [range] of {repeats} runs each:")
            print(f"{'security':>8} " + " ".join(f"{h:>24}" for _, h, _ in COMPARED))
            for security, got in rows.items():
                cells = []
                for k, _, f in COMPARED:
                    v = [g[k] for g in got]
                    cells.append(f"{np.median(v):{f}} [{min(v):{f}}, {max(v):{f}}]")
                print(f"{security:>8} " + " ".join(f"{c:>24}" for c in cells), flush=True)
    print(f"load average at the end {os.getloadavg()}")


def _print_row(row: dict[str, Any]) -> None:
    print(
        f"{row['n']:>5} {row['phase']:>8} {int(row['steps']):>7} "
        f"{row['late_p50']:>9.3f} {row['late_p99']:>9.3f} "
        f"{row['cpu']:>7.2f} {row['lat_p50']:>10.2f} {row['lat_p99']:>10.2f} "
        f"{row['late']:>9.2%} "
        f"{row['rss_med']:>9.1f}/{row['rss_max']:<4.1f} {row['agents_cpu']:>7.2f}",
        flush=True,
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[25, 50, 100])
    parser.add_argument("--duration", type=float, default=30.0, help="simulated s per run")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument(
        "--phases", nargs="+", default=["aligned", "random"], choices=["aligned", "random"]
    )
    parser.add_argument(
        "--per-process", type=int, default=1, metavar="K",
        help="robots per agent process (run.agents_per_process; default 1)",
    )  # fmt: skip
    parser.add_argument("--keep", type=Path, metavar="DIR", help="leave the runs in DIR")
    parser.add_argument("--compare", action="store_true", help="none, usrpwd, tls in turn")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each (--compare)")
    args = parser.parse_args()
    if args.compare:
        compare(args.sizes, args.duration, args.seed, args.phases[0], args.repeats)
    else:
        main(args.sizes, args.duration, args.seed, args.phases, args.per_process, args.keep)
