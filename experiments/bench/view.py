"""The view's frame rate, measured in headless Chromium: replay at n = 14 and n = 1000, live at 14.

For each case a real `zenform view` serves a real run and Debian's chromium (driven by
Playwright) plays it; the page counts the frames it received and drew
(`window.zenformView`). Printed: frames drawn per second over `--seconds` of play, median
and range of `--runs` runs, and the mean frame size on the wire.

    python experiments/bench/view.py [--runs 3] [--seconds 3] [--n1000 DIR] [--screenshots DIR]

`--n1000 DIR` reuses a run of 1000 robots (else one is simulated: 5 s of a 50 m square,
about 20 s with today's engine); `--screenshots DIR` also saves view-replay.png (loss-10
in stage two), view-n1000.png and view-live.png (crash-restart launched for real, robot
3 down) there.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from playwright.sync_api import Browser, Page, ViewportSize, sync_playwright

ROOT = Path(__file__).resolve().parents[2]
ZENFORM = [sys.executable, "-m", "zenform.experiments.cli"]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
CRASH = ROOT / "experiments" / "configs" / "faults" / "crash-restart.toml"
LOSS10 = ROOT / "experiments" / "configs" / "faults" / "loss-10.toml"
N1000 = ["--set", "swarm.n=1000", "--set", "swarm.area=[50.0,50.0]", "--set", "run.duration=5"]
N1000 += ["--set", "swarm.K0=[30,30]"]
VIEWPORT: ViewportSize = {"width": 1400, "height": 860}
URL = re.compile(r"http://127\.0\.0\.1:\d+/")
TIMEOUT_MS = 120_000


def sim(config: Path, out: Path, *overrides: str) -> Path:
    """Run `zenform sim` into `out`."""
    subprocess.run([*ZENFORM, "sim", str(config), "--out", str(out), "--quiet", *overrides],
                   check=True, cwd=ROOT, stdout=subprocess.DEVNULL)  # fmt: skip
    return out


@contextmanager
def served(*args: str) -> Iterator[str]:
    """A `zenform view` process; yields its address."""
    process = subprocess.Popen([*ZENFORM, "view", *args], stdout=subprocess.PIPE, text=True,
                               cwd=ROOT)  # fmt: skip
    if process.stdout is None:
        raise RuntimeError("zenform view: no stdout pipe")
    try:
        for line in process.stdout:
            if match := URL.search(line):
                yield match.group(0)
                break
        else:
            raise RuntimeError(f"zenform view {' '.join(args)} exited {process.wait()}")
    finally:
        process.terminate()
        process.wait(10)


def wait(page: Page, condition: str) -> None:
    """Wait until a condition on `v = window.zenformView` holds."""
    page.wait_for_function(
        f"(() => {{ const v = window.zenformView; return v && ({condition}); }})()",
        timeout=TIMEOUT_MS,
    )


def counts(page: Page) -> tuple[int, float, int, int]:
    """Frames drawn, the page's clock (ms), frames and bytes received."""
    return tuple(page.evaluate(
        "[window.zenformView.framesDrawn, performance.now(), window.zenformView.framesReceived,"
        " window.zenformView.bytesReceived]"
    ))  # fmt: skip


def seek(page: Page, t: float) -> None:
    """Move the time slider to t, as a user would."""
    page.evaluate(f"(() => {{ const s = document.getElementById('slider'); s.value = {t};"
                  " s.dispatchEvent(new Event('input')); })()")  # fmt: skip


def view_t(page: Page) -> float:
    """The time of the frame the page shows, s."""
    return float(page.evaluate("window.zenformView.t"))


def measure(page: Page, seconds: float) -> tuple[float, float]:
    """Frames drawn per second over `seconds`, and the mean frame size in bytes."""
    f0, ms0, r0, b0 = counts(page)
    time.sleep(seconds)
    f1, ms1, r1, b1 = counts(page)
    return (f1 - f0) / ((ms1 - ms0) / 1000.0), (b1 - b0) / max(1, r1 - r0)


def replay_rate(browser: Browser, run: Path, n: int, speed: str, args: argparse.Namespace,
                shot: Path | None, shot_at: float) -> None:  # fmt: skip
    """Play a replay `args.runs` times and print its frame rate."""
    with served(str(run)) as url:
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(url)
        wait(page, f"v.robotsDrawn === {n}")
        page.select_option("#speed", speed)
        rates, sizes = [], []
        for _ in range(args.runs):
            seek(page, 0.0)
            wait(page, "v.t === 0")
            page.click("#play")
            time.sleep(0.5)  # past the first frames, which carry every variable
            rate, size = measure(page, args.seconds)
            page.click("#play")
            rates.append(rate)
            sizes.append(size)
        print(f"replay n = {n:4d} at {speed:>2}x: {statistics.median(rates):6.1f} frames/s drawn "
              f"(runs {', '.join(f'{r:.1f}' for r in rates)}), "
              f"{statistics.mean(sizes) / 1024:.1f} kB a frame")  # fmt: skip
        if shot is not None:
            screenshot(page, shot, shot_at, lattice=n <= 100)
        page.close()


def screenshot(page: Page, path: Path, t: float, lattice: bool = True) -> None:
    """Save the page at time t, with the fitted lattice if asked and robot 3 selected."""
    seek(page, t)
    wait(page, f"Math.abs(v.t - {t}) < 0.2")
    if lattice:
        page.click("#show-lattice")
        wait(page, "v.lattice")
    page.mouse.click(*page.evaluate("window.zenformView.robotAt(3)"))
    page.mouse.move(5, 5)  # no tooltip over the picture
    time.sleep(1.0)
    page.screenshot(path=str(path))
    print(f"screenshot: {path}")


def replay_shot(browser: Browser, run: Path, path: Path) -> None:
    """A replay of a lossy run in stage two: rows, IDs, lost deliveries."""
    summary = json.loads((run / "summary.json").read_text())
    with served(str(run)) as url:
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(url)
        wait(page, "v.robotsDrawn > 0")
        screenshot(page, path, summary["stage_two_at"] + 6.0)
        page.close()


def live_rate(browser: Browser, work: Path, args: argparse.Namespace, shot: Path | None) -> None:
    """Launch crash-restart (n = 14) for real, watch it live, print the frame rate."""
    run = work / "live"
    launcher = subprocess.Popen(
        [*ZENFORM, "launch", str(CRASH), "--set", "run.duration=60", "--out", str(run),
         "--quiet"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not (run / "launch.json").exists():
            if launcher.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the launch did not come up")
            time.sleep(0.1)
        with served("--live", str(run)) as url:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(url)
            wait(page, "v.robotsDrawn === 14 && v.state === 'live'")
            if shot is not None:  # robot 3 is down from 10 s to 15 s
                wait(page, "v.t >= 10.5 && v.counters.down >= 1")
                page.mouse.click(*page.evaluate("window.zenformView.robotAt(5)"))
                page.mouse.move(5, 5)
                wait(page, "v.framesDrawn > 0")
                page.screenshot(path=str(shot))
                print(f"screenshot: {shot} at t = {view_t(page):.1f} s")
            rates = [measure(page, args.seconds) for _ in range(args.runs)]
            fps = [r for r, _ in rates]
            print(f"live   n =   14:       {statistics.median(fps):6.1f} frames/s drawn "
                  f"(runs {', '.join(f'{r:.1f}' for r in fps)}; the server pushes at most 10/s), "
                  f"{statistics.mean(s for _, s in rates) / 1024:.1f} kB a frame")  # fmt: skip
            page.close()
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGINT)
            launcher.wait(30)


def main() -> None:
    """Measure and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--n1000", type=Path, help="an existing run directory of 1000 robots")
    parser.add_argument("--screenshots", type=Path, help="save the README's screenshots here")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as playwright:
        work = Path(tmp)
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        shots = args.screenshots
        fig2 = sim(FIG2, work / "fig2")
        replay_rate(browser, fig2, 14, "10", args, None, 0.0)
        if shots is not None:
            replay_shot(browser, sim(LOSS10, work / "loss10"), shots / "view-replay.png")
        big = args.n1000 or sim(FIG2.with_name("paper_fig2_fixedK.toml"), work / "n1000", *N1000)
        n = json.loads((big / "summary.json").read_text())["n"]
        replay_rate(browser, big, n, "1", args, shots / "view-n1000.png" if shots else None, 5.0)
        live_rate(browser, work, args, shots / "view-live.png" if shots else None)
        browser.close()


if __name__ == "__main__":
    main()
