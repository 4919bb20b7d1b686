"""Helpers of the view tests: a `zenform view` process and its address."""

import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ZENFORM = [sys.executable, "-m", "experiments.cli"]
URL = re.compile(r"http://127\.0\.0\.1:\d+/")


class Served:
    """A running `zenform view`; stopped (SIGTERM, then SIGKILL) on exit."""

    def __init__(self, *args: str, timeout: float = 30.0) -> None:
        self.process = subprocess.Popen(
            [*ZENFORM, "view", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        lines: queue.Queue[str | None] = queue.Queue()

        def read() -> None:
            for line in self.process.stdout:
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
                err = self.process.stderr.read()
                raise AssertionError(f"zenform view exited {self.process.wait()}: {err}")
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
