"""Helpers of the view tests: a `zenform view` process and its address."""

import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from zenform.world.runlog import LogWriter

ROOT = Path(__file__).resolve().parent.parent
ZENFORM = [sys.executable, "-m", "zenform.experiments.cli"]
URL = re.compile(r"http://127\.0\.0\.1:\d+/")


class Served:
    """A running `zenform view`; stopped (SIGTERM, then SIGKILL) on exit."""

    def __init__(self, *args: str, timeout: float = 30.0) -> None:
        self.process = subprocess.Popen(
            [*ZENFORM, "view", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,  # drained with stdout: a chatty server never blocks
            text=True,
            cwd=ROOT,
        )
        lines: queue.Queue[str | None] = queue.Queue()
        self.output: list[str] = []

        def read() -> None:
            for line in self.process.stdout:
                self.output.append(line)
                lines.put(line)
            lines.put(None)

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self.close()
                raise AssertionError("zenform view printed no address in time")
            try:
                line = lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                said = "".join(self.output)
                raise AssertionError(f"zenform view exited {self.process.wait()}: {said}")
            if match := URL.search(line):
                self.url = match.group(0)
                return

    def close(self) -> int:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def __enter__(self) -> "Served":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def synthetic_log(path, n=5, steps=20, every=1, end=True):
    """A small log: robots on a line drifting in x, one record per `every` steps."""
    with LogWriter(path) as log:
        log.write(
            {
                "kind": "run",
                "schema": 1,
                "n": n,
                "mode": "sim",
                "seed": 1,
                "params": {"s1": 1.0, "s2": 1.0, "r": 3.0, "T": 0.1, "v0": 0.2, "vmax": 2.0},
            }
        )
        for k in range(0, steps, every):
            t = 0.1 * k
            log.write(
                {
                    "kind": "pose",
                    "k": k,
                    "t": t,
                    "x": [i + 0.1 * k for i in range(n)],
                    "y": [0.0] * n,
                }
            )
            log.write(
                {
                    "kind": "agents",
                    "k": k,
                    "t": t,
                    "K": [n] * n,
                    "psi": [0.0] * n,
                    "phi": [0.0] * n,
                    "xi": [1] * n,
                    "N": [i + 1 if k >= 10 else 0 for i in range(n)],
                    "stage": [1] * n,
                    "anchor": [False] * n,
                    "descending": [False] * n,
                    "calm": [True] * n,
                }
            )
            log.write(
                {
                    "kind": "deliveries",
                    "k": k,
                    "t": t,
                    "sender": [0, 1],
                    "receiver": [1, 0],
                    "outcome": [0, 1],
                }
            )
        if end:
            log.write(
                {"kind": "end", "steps": steps, "final_time": 0.1 * steps, "reason": "duration"}
            )
