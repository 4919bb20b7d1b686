"""The view in a real headless Chromium: a replayed run and a live launched one.

Chromium is Debian's package (`make test` installs it when missing); Playwright drives
it with that executable. The page says what it drew on `window.zenformView`.
"""

import io
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image
from playwright.sync_api import Page, sync_playwright

from tests.viewhelp import ROOT, URL, ZENFORM, Served, synthetic_log
from zenform.experiments.bench.view import CHROMIUM_ARGS  # one set of flags for Chromium here
from zenform.world.runlog import LOG_NAME

CHROMIUM = Path("/usr/bin/chromium")
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
BASE14 = ROOT / "experiments" / "configs" / "faults" / "base-n14.toml"
DEADLINE_MS = 30_000


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (make test does)")
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


def open_page(browser, url: str) -> Page:
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.errors = errors
    page.goto(url)
    return page


def view(page: Page, expression: str):
    return page.evaluate(f"(() => {{ const v = window.zenformView; return {expression}; }})()")


def wait_view(page: Page, condition: str, timeout_ms: int = DEADLINE_MS) -> None:
    page.wait_for_function(
        f"(() => {{ const v = window.zenformView; return v && ({condition}); }})()",
        timeout=timeout_ms,
    )


def canvas_pixels(page: Page) -> np.ndarray:
    return image.imread(io.BytesIO(page.locator("#swarm").screenshot()), format="png")


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the canvas's pixels that differ."""
    return float(np.mean(np.any(np.abs(a - b) > 1e-3, axis=-1)))


def counter(page: Page, name: str) -> str:
    """The text the page shows beside a counter's name."""
    row = page.locator("#counters tr", has_text=name).first
    return row.locator("td").nth(1).inner_text()


def test_replay_draws_the_run_and_follows_the_slider(browser, tmp_path):
    run = tmp_path / "fig2"
    sim = subprocess.run(
        [*ZENFORM, "sim", str(FIG2), "--out", str(run), "--quiet"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert sim.returncode == 0, sim.stderr
    summary = json.loads((run / "summary.json").read_text())
    with Served(str(run)) as served:
        page = open_page(browser, served.url)
        wait_view(page, "v.robotsDrawn === 14 && v.framesDrawn > 0 && v.state === 'complete'")
        assert view(page, "v.t") == 0.0
        assert counter(page, "stage 1 / 2") == "14 / 0"
        start = canvas_pixels(page)
        end_t = summary["final_time"]
        page.evaluate(
            f"(() => {{ const s = document.getElementById('slider'); s.value = {end_t};"
            " s.dispatchEvent(new Event('input')); })()"
        )
        wait_view(page, f"Math.abs(v.t - {end_t}) < 1e-9")
        page.wait_for_function(
            f"document.getElementById('clock').textContent.includes('{end_t:.1f}')"
        )
        end = canvas_pixels(page)
        assert changed(start, end) > 0.01
        # what the page shows at the end is what the run's summary says
        assert counter(page, "stage 1 / 2") == "0 / 14"
        assert counter(page, "K̄") == str(summary["K"])
        assert view(page, "v.counters.delivered") == summary["messages"]["delivered"]
        assert view(page, "v.counters.dropped") == summary["messages"]["dropped"] == 0
        assert counter(page, "error").endswith("formed")
        # robot 3, clicked, shows the ID and row the summary gives it
        page.mouse.click(*view(page, "v.robotAt(3)"))
        inspector = "#robot tr"
        page.wait_for_function(
            "document.querySelectorAll('#robot tr').length > 5", timeout=DEADLINE_MS
        )
        assert page.locator(inspector, has_text="N (ID)").locator("td").nth(1).inner_text() == (
            str(summary["ids"][3])
        )
        assert page.locator(inspector, has_text="ξ (row)").locator("td").nth(1).inner_text() == (
            str(summary["robot_rows"][3])
        )
        # play from the start: frames keep coming and time goes on
        page.evaluate(
            "(() => { const s = document.getElementById('slider'); s.value = 0;"
            " s.dispatchEvent(new Event('input')); })()"
        )
        wait_view(page, "v.t === 0")
        drawn = view(page, "v.framesDrawn")
        page.select_option("#speed", "10")
        page.click("#play")
        wait_view(page, f"v.framesDrawn > {drawn} + 20 && v.t > 1.0")
        assert page.errors == []


def test_a_torn_log_plays_up_to_its_last_record_and_says_so(browser, tmp_path):
    synthetic_log(tmp_path / "whole", steps=20)
    data = (tmp_path / "whole").read_bytes()
    (tmp_path / LOG_NAME).write_bytes(data[: len(data) - 5])  # the end record, cut
    (tmp_path / "summary.json").write_text("{}")  # the writer is done: the tail stays torn
    with Served(str(tmp_path)) as served:
        page = open_page(browser, served.url)
        wait_view(page, "v.robotsDrawn === 5 && v.state === 'torn'")
        assert page.locator("#banner").inner_text().startswith("torn log: showing what was")
        assert page.errors == []


def test_live_view_of_a_launched_run(browser, tmp_path):
    run = tmp_path / "live"
    launcher = subprocess.Popen(
        [*ZENFORM, "launch", str(BASE14), "--set", "run.duration=40", "--out", str(run),
         "--quiet", "--view"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        start_new_session=True,
    )  # fmt: skip
    try:
        beside = URL.search(launcher.stderr.readline())  # launch --view prints its address
        assert beside is not None
        deadline = time.monotonic() + 30
        while not (run / "launch.json").exists():
            assert launcher.poll() is None and time.monotonic() < deadline, "no launch.json"
            time.sleep(0.05)
        with Served("--live", str(run)) as served:
            page = open_page(browser, served.url)
            wait_view(page, "v.robotsDrawn === 14 && v.state === 'live' && v.t > 0.5")
            first = canvas_pixels(page)
            t0, delivered0 = view(page, "[v.t, v.counters.delivered]")
            wait_view(page, f"v.t > {t0} + 2 && v.counters.delivered > {delivered0}")
            assert changed(first, canvas_pixels(page)) > 0.002
            assert int(counter(page, "delivered").split()[0]) > delivered0
            # a robot clicked shows its broadcast variables and whom the world delivered to it
            page.mouse.click(*view(page, "v.robotAt(5)"))
            page.wait_for_function(
                "document.getElementById('robot-id').textContent === '5'", timeout=DEADLINE_MS
            )
            page.wait_for_function(
                "(() => { const r = [...document.querySelectorAll('#robot tr')]"
                ".find((tr) => tr.textContent.startsWith('last heard'));"
                " return r && /^\\d+(, \\d+)*$/.test(r.cells[1].textContent); })()",
                timeout=DEADLINE_MS,
            )
            other = open_page(browser, beside.group(0))  # the page `launch --view` serves
            wait_view(other, "v.robotsDrawn === 14 && v.counters.delivered > 0")
            other.close()
            os.killpg(launcher.pid, signal.SIGINT)  # the run ends while watched
            launcher.wait(30)
            wait_view(page, "v.state === 'ended'")
            assert "the run ended" in page.locator("#banner").inner_text()
            assert page.errors == []
            assert served.process.poll() is None  # still serving the last picture
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGINT)
            launcher.wait(30)
