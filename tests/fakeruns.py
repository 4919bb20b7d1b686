"""Run directories for the analysis tests: a real sim run, turned into others.

`faulty_async_copy` rewrites a real `sim` run's log as an async run over a faulty channel
would write it (the record kinds `zenform launch` adds: timing, rejected, failsafe,
lost; deliveries with outcome codes 0, 1 and 2 (an extra copy), seq[] and delay[] with
None for a dropped message; summary.json's "rejected" as a dict), so that the loader,
the figures and the report are exercised on every kind without starting Zenoh.
`tear` cuts a log in the middle of a record, as a kill would. `large_run` writes a
synthetic run of many robots (n = 1000, 2000 s) with the default, decimated log.
"""

import json
import math
import shutil
from pathlib import Path

import numpy as np

from zenform.agents.state import Broadcast
from zenform.experiments.run.rundir import write_summary
from zenform.experiments.run.simulate import lattice_degree
from zenform.world.runlog import (
    DELIVERED,
    LOG_NAME,
    LogEstimate,
    LogPolicy,
    LogWriter,
    agents_record,
    deliveries_record,
    pose_record,
    read_log,
)
from zenform.world.spatial import neighbourhoods

LOSS = 0.15  # share of deliveries dropped by "loss" (outcome 1)
DUPLICATE = 0.05  # share delivered twice (the extra copy: outcome 2)
MEAN_DELAY = 0.03  # s
SKEW = 0.05  # relative period deviation, at most
REJECT_EVERY = 50  # steps between `rejected` records


def faulty_async_copy(sim_run: Path, out: Path, seed: int = 1) -> Path:
    """Copy a sim run directory to `out` as an async faulty run would have written it."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(sim_run / "config.toml", out / "config.toml")
    records = read_log(sim_run / LOG_NAME).records
    n = records[0]["n"]
    T = records[0]["params"]["T"]
    skew = rng.uniform(-SKEW, SKEW, n)
    dropped = 0
    delivered = 0
    rejected = {"bad id": 0, "non-finite": 0}
    with LogWriter(out / LOG_NAME) as log:
        for record in records:
            kind = record["kind"]
            if kind == "run":
                record = {**record, "mode": "async"}
            elif kind == "deliveries":
                m = len(record["sender"])
                outcome = rng.choice([0, 1, 2], size=m, p=[1 - LOSS - DUPLICATE, LOSS, DUPLICATE])
                delay = rng.exponential(MEAN_DELAY, m)
                record = {
                    **record,
                    "outcome": outcome.tolist(),
                    "seq": [record["k"]] * m,
                    "delay": [
                        float(d) if o != 1 else None for d, o in zip(delay, outcome, strict=True)
                    ],
                }
                dropped += int(np.sum(outcome == 1))
                delivered += int(np.sum(outcome == 0))
            elif kind == "agents" and record["k"] > 0:
                for agent in range(n):
                    interval = T * (1 + skew[agent]) + rng.normal(0.0, 0.005)
                    log.write(
                        {
                            "kind": "timing",
                            "t": record["t"] + rng.uniform(0, T),
                            "agent": agent,
                            "k": record["k"],
                            "interval": interval,
                            "lateness": abs(rng.normal(0.0, 0.004)),
                        }
                    )
                if record["k"] % REJECT_EVERY == 0:
                    rejected["bad id"] += 2
                    rejected["non-finite"] += 1
                    log.write({"kind": "rejected", "t": record["t"], "reasons": dict(rejected)})
                if record["k"] == 100:
                    log.write(
                        {"kind": "failsafe", "t": record["t"], "agent": 3, "reason": "no pose"}
                    )
                    log.write({"kind": "lost", "t": record["t"], "agent": 5})
            log.write(record)
    summary = json.loads((sim_run / "summary.json").read_text())
    summary["mode"] = "async"
    summary["messages"] = {
        "sent": summary["messages"]["sent"],
        "delivered": delivered,
        "dropped": dropped,
        "rejected": rejected,
        "rejected_total": sum(rejected.values()),
    }
    write_summary(out, summary)
    return out


def tear(run_dir: Path, fraction: float = 0.6) -> tuple[int, int]:
    """Cut the run's log at about `fraction` of its bytes, in the middle of a record.

    Returns:
        (bytes kept, bytes the log had).
    """
    log = run_dir / LOG_NAME
    data = log.read_bytes()
    cut = int(len(data) * fraction)
    log.write_bytes(data[:cut])
    while read_log(log).complete:  # landed on a record boundary: one byte further
        cut += 1
        log.write_bytes(data[:cut])
    return cut, len(data)


def large_run(
    out: Path, n: int, duration: float, seed: int = 0, budget_bytes: float = 200e6
) -> Path:
    """A synthetic lockstep run of n robots for `duration` s, logged as the default does.

    Robots start uniform at 0.4 robots/m², agree on K̄ = round(sqrt(n)), enter stage two
    over the first quarter, move smoothly onto a lattice of that row length (formed by
    60 % of the run) and then travel at v0. Its log is written with the real LogWriter,
    record functions and the LogPolicy a real run of that size gets (`budget_bytes`:
    the default 200 MB), so that the loader, the figures and the report meet a log of
    the right size and shape.
    """
    rng = np.random.default_rng(seed)
    T, s, r, v0 = 0.1, 1.0, 3.0, 0.2
    steps = round(duration / T)
    K = max(1, round(math.sqrt(n)))
    side = math.sqrt(n / 0.4)
    start = rng.uniform(0.0, side, (n, 2))
    i = np.arange(n)
    sites = np.column_stack((i % K, i // K)).astype(float) * s
    sites += side / 2 - sites.mean(axis=0)
    arrive = rng.uniform(0.3, 0.6, n) * duration  # s: each robot on its site by then
    staged = rng.uniform(0.1, 0.25, n) * duration  # s: each robot enters stage two
    formed_at = float(arrive.max())
    psi = 0.5
    K0 = rng.integers(1, n + 1, n)
    heading0 = rng.uniform(0.0, math.pi, n)
    estimate = LogEstimate.of(n, steps, lattice_degree(n, s, s, r), timing=False)
    policy = LogPolicy.within(budget_bytes, estimate)
    params = {"s1": s, "s2": s, "r": r, "T": T, "v0": v0, "vmax": 2.0}

    def positions(t: float) -> np.ndarray:
        f = np.clip(t / arrive, 0.0, 1.0)
        f = f * f * (3.0 - 2.0 * f)  # smoothstep: at rest at both ends
        drift = v0 * max(0.0, t - formed_at) * np.array([math.cos(psi), math.sin(psi)])
        return start + (sites - start) * f[:, None] + drift

    def shared(t: float) -> list[Broadcast]:
        agree = min(1.0, t / (0.1 * duration))
        Ks = np.where(rng.random(n) < agree, K, K0)
        two = t >= staged
        return [
            Broadcast(
                K=int(Ks[j]),
                psi=float(psi + (heading0[j] - psi) * (1.0 - agree)),
                phi=float(psi + (heading0[j] - psi) * (1.0 - agree)),
                xi=int(j // K + 1) if two[j] else 1,
                N=int(j + 1) if t >= 0.08 * duration else 0,
                stage=2 if two[j] else 1,
                calm=bool(t >= arrive[j]),
            )
            for j in range(n)
        ]

    out.mkdir(parents=True, exist_ok=True)
    with LogWriter(out / LOG_NAME, policy) as log:
        head = {
            "kind": "run",
            "schema": 1,
            "n": n,
            "mode": "sim",
            "timing": "lockstep",
            "variant": "paper",
            "seed": seed,
            "name": f"synthetic-n{n}",
            "params": params,
        }
        log.write(head if policy.full else {**head, "log": policy.as_record()})  # fmt: skip
        for k in range(steps):
            t = k * T
            if policy.keeps_state(k) or policy.keeps_decisions(k):
                p = positions(t)
                if policy.keeps_state(k):
                    log.write(pose_record(k, t, p))
                    log.write(agents_record(k, t, shared(t)))
                if policy.keeps_decisions(k):
                    links = neighbourhoods(p, r)
                    outcome = [DELIVERED] * links.links
                    log.write(deliveries_record(k, t, links.senders, links.receivers, outcome))
            if k > 0 and k % 10 == 0:  # the metric: distance from the (moving) lattice
                off = positions(t) - sites
                error = float(np.hypot(*(off - off.mean(axis=0)).T).max())
                agreed = K if t > 0.1 * duration else None
                log.write({"kind": "metric", "t": t, "error": error, "K": agreed,
                           "formed": t >= formed_at})  # fmt: skip
        final = positions(steps * T)
        log.write(pose_record(steps, steps * T, final), always=True)
        log.write({"kind": "end", "steps": steps, "final_time": steps * T, "reason": "duration"})
    rows = [K] * (n // K) + ([n % K] if n % K else [])
    summary = {
        "name": f"synthetic-n{n}", "n": n, "mode": "sim", "timing": "lockstep",
        "variant": "paper", "seed": seed, "K": K, "formed": True, "formation_error": 0.0,
        "formed_tolerance": 0.05, "time_to_form": formed_at, "steps": steps,
        "final_time": steps * T, "stop_reason": "duration", "final_positions": final.tolist(),
        "rows": rows, "robot_rows": (i // K + 1).tolist(), "ids": (i + 1).tolist(),
        "stage_two_at": float(staged.min()), "psi": [psi] * n, "connected": True,
        "messages": {"sent": n * steps, "delivered": 0, "dropped": 0, "rejected": {},
                     "rejected_total": 0},
        "params": params,
    }  # fmt: skip
    write_summary(out, summary)
    return out
