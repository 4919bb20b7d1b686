"""Run directories for the analysis tests: a real sim run, turned into others.

`faulty_async_copy` rewrites a real `sim` run's log as an async run over a faulty channel
would write it (the record kinds `zenform launch` adds: timing, rejected, failsafe,
lost; deliveries with outcome codes 0, 1 and 2 (an extra copy), seq[] and delay[] with
None for a dropped message; summary.json's "rejected" as a dict), so that the loader,
the figures and the report are exercised on every kind without starting Zenoh.
`tear` cuts a log in the middle of a record, as a kill would.
"""

import json
import shutil
from pathlib import Path

import numpy as np

from world.runlog import LOG_NAME, LogWriter, read_log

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
    }
    (out / "summary.json").write_text(json.dumps(summary))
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
