"""`zenform report`: the figures, the animation and report.md, on whole and torn runs."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fakeruns import faulty_async_copy, large_run, tear
from PIL import Image

from zenform.experiments.analysis.report import REPORT_NAME, SWEEP_FIGURE_NAME
from zenform.experiments.cli import main
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import run_sim

ROOT = Path(__file__).resolve().parents[1]
FIG2 = ROOT / "experiments" / "configs" / "paper_fig2.toml"
_SCRIPT = Path(sys.executable).with_name("zenform")
ZENFORM = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "zenform.experiments.cli"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TIMEOUT = 300  # s; a guard against a hung process, not a wait
MIN_FIGURES = 5


@pytest.fixture(scope="module")
def fig2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fig2") / "run"
    run_sim(load_config(FIG2), out)  # the whole Fig. 2 run: it forms at t = 39 s
    return out


@pytest.fixture(scope="module")
def reported(fig2: Path) -> tuple[Path, subprocess.CompletedProcess[str]]:
    done = subprocess.run(
        [*ZENFORM, "report", str(fig2)], capture_output=True, text=True, timeout=TIMEOUT
    )
    return fig2, done


def test_report_writes_the_figures_the_animation_and_report_md(
    reported: tuple[Path, subprocess.CompletedProcess[str]],
) -> None:
    run_dir, done = reported
    assert done.returncode == 0, done.stderr
    pngs = sorted(run_dir.glob("report_*.png"))
    assert len(pngs) >= MIN_FIGURES
    for png in pngs:
        assert png.read_bytes().startswith(PNG_MAGIC)
        assert str(png) in done.stdout  # a line per figure
    with Image.open(run_dir / "formation.gif") as gif:
        assert gif.format == "GIF" and 50 <= gif.n_frames <= 200
    report = (run_dir / REPORT_NAME).read_text()
    size = (run_dir / "log.msgpack").stat().st_size
    assert f"read {size:,} of {size:,} bytes" in report and "complete" in report
    assert "6, 6, 2" in report
    for png in pngs:
        assert f"({png.name})" in report
    assert "(formation.gif)" in report
    assert (run_dir / "trajectories.png").exists()  # the sim's own plot is left alone


def test_report_on_a_torn_run_says_how_much_it_read(
    fig2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torn = tmp_path / "torn"
    shutil.copytree(fig2, torn, ignore=shutil.ignore_patterns("report*", "formation.*"))
    (torn / "summary.json").unlink()
    kept, _ = tear(torn, 0.5)
    assert main(["report", str(torn), "--animation", "none"]) == 0
    out = capsys.readouterr().out
    report = (torn / REPORT_NAME).read_text()
    found = re.search(r"read ([\d,]+) of ([\d,]+) bytes", report)
    assert found is not None
    read, total = (int(g.replace(",", "")) for g in found.groups())
    assert read < total == kept
    assert "torn" in report and "torn" in out
    assert "summary.json" in report  # says it is absent
    assert len(list(torn.glob("report_*.png"))) >= MIN_FIGURES
    assert not list(torn.glob("formation.*"))


def test_report_on_a_faulty_async_run(fig2: Path, tmp_path: Path) -> None:
    run_dir = faulty_async_copy(fig2, tmp_path / "async")
    assert main(["report", str(run_dir), "--animation", "none"]) == 0
    report = (run_dir / REPORT_NAME).read_text()
    assert "(async)" in report and "bad id" in report and "failsafe" in report


def test_report_on_a_large_decimated_run(tmp_path: Path) -> None:
    # 150 robots: past every per-robot limit; a small budget, so that the log is decimated
    run_dir = large_run(tmp_path / "large", n=150, duration=150.0, budget_bytes=5e6)
    assert main(["report", str(run_dir), "--animation", "gif"]) == 0
    report = (run_dir / REPORT_NAME).read_text()
    assert "| robots | 150 |" in report
    assert "log sampling" in report
    pngs = sorted(run_dir.glob("report_*.png"))
    assert len(pngs) >= MIN_FIGURES
    for png in pngs:
        with Image.open(png) as image:
            assert image.size[0] > 0 and image.size[1] > 0
    assert (run_dir / "formation.gif").stat().st_size > 0


def test_report_on_a_sweep_directory(tmp_path: Path) -> None:
    cases = [
        {"case": i, "loss": loss, "formed": i % 3 != 0 or loss == 0, "time_to_form": 40.0 + i}
        for i, loss in enumerate([0.0, 0.0, 0.0, 0.3, 0.3, 0.3])
    ]
    (tmp_path / "results.jsonl").write_text("\n".join(json.dumps(c) for c in cases))
    assert main(["report", str(tmp_path)]) == 0
    assert (tmp_path / SWEEP_FIGURE_NAME).read_bytes().startswith(PNG_MAGIC)
    report = (tmp_path / REPORT_NAME).read_text()
    assert "6 cases" in report and "| 0.3 | 3 | 2 |" in report


@pytest.mark.parametrize("case", ["missing directory", "no log"])
def test_bad_input_exits_2_with_one_line(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "absent" if case == "missing directory" else tmp_path
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("zenform: ") and err.count("\n") == 1 and str(target) in err
