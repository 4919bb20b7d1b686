"""`zenform sweep --scheduler`: sweeps on a real Dask cluster of separate worker processes.

One ``distributed.LocalCluster`` (two worker processes of one thread, each under a
nanny that restarts it) serves the module; the scheduler-disappears test starts the
README's `dask scheduler` and `dask worker` (one worker) as processes. The runs are
4-robot simulator runs: a few simulated seconds when only the rows matter, under a
second of wall time each when a worker or the scheduler must die while runs are going.
The workers import the simulator before the tests start, as a cluster's workers have
after a first sweep.
"""

import contextlib
import importlib
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import dask
import pytest
from distributed import Client, LocalCluster
from test_sweep import BASE, SWEEP, deadline, jsonl_lines, write_sweep

from zenform.experiments.cli import main
from zenform.experiments.sweep.cluster import open_cluster
from zenform.experiments.sweep.grid import (
    RESULTS_NAME,
    RunTask,
    SweepProgress,
    _run_tasks,
    _Tally,
    build_config,
    execute_run,
    expand_cells,
    read_results,
    read_sweep,
    run_sweep,
)

ROOT = Path(__file__).resolve().parents[1]
STEP = 0.02  # s between looks at something another process changes
WAIT = 60.0  # s; a guard against a hung cluster, not a wait

# 2 cells of runs that never stop early: 0.6-0.9 s of wall time each on an idle core.
SLOW_SWEEP = """\
base = "base.toml"
seeds = 2

[set]
"run.stop_when_formed" = false

[grid]
"run.duration" = [150.0, 200.0]
"""
# 2 x 4 runs of 0.25-0.35 s, one after the other on the one worker of a cluster to kill.
STEADY_SWEEP = SLOW_SWEEP.replace("seeds = 2", "seeds = 4").replace("150.0, 200.0", "60.0, 80.0")

DASK = str(Path(sys.executable).with_name("dask"))  # the command `distributed` installs


@pytest.fixture(autouse=True)
def _deadline():
    with deadline():
        yield


@pytest.fixture(scope="module")
def cluster():
    # A worker is sent no more runs than it has threads (Dask's default sends one more,
    # to wait there), so that a worker killed loses only the run it is doing.
    saturation = {"distributed.scheduler.worker-saturation": 1.0}
    with deadline(), dask.config.set(saturation):  # only the start: the tests have their own
        local = LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        )
        with Client(local) as client:  # the workers warm, as after a first sweep
            client.run(importlib.import_module, "zenform.experiments.run.simulate")
    with local:
        yield local


@pytest.fixture
def client(cluster):
    with Client(cluster.scheduler_address, set_as_default=False) as watcher:
        yield watcher


def outcomes(out: Path) -> list[dict]:
    """The rows of a sweep directory in (cell, seed) order, without their wall time."""
    rows = [{k: v for k, v in r.items() if k != "wall"} for r in read_results(out / RESULTS_NAME)]
    return sorted(rows, key=lambda r: (r["cell"], r["seed"]))


def run_ids(out: Path) -> list[tuple[str, int]]:
    return [(r["cell"], r["seed"]) for r in read_results(out / RESULTS_NAME)]


def until(condition, what: str, seconds: float = WAIT):
    """Poll ``condition`` until it returns something true; return that."""
    end = time.monotonic() + seconds
    while not (found := condition()):
        assert time.monotonic() < end, f"not within {seconds} s: {what}"
        time.sleep(STEP)
    return found


def sweep_process(path: Path, out: Path, scheduler: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "zenform.experiments.cli", "sweep", str(path), "--out", str(out),
         "--scheduler", scheduler, "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def run_of_key(key: str) -> tuple[str, int]:
    """The (cell, seed) of a task key ``zenform/<cell>/seed-<seed>/<token>``."""
    _, cell, seed, _ = key.split("/")  # the cells here have no "/" in their ids
    return cell, int(seed.removeprefix("seed-"))


def test_a_cluster_sweep_gives_the_rows_of_a_local_sweep_and_resumes(cluster, tmp_path, capsys):
    path = write_sweep(tmp_path, SWEEP)
    local, remote = tmp_path / "local", tmp_path / "remote"
    run_sweep(read_sweep(path), local, workers=1, quiet=True)
    address = cluster.scheduler_address
    args = ["sweep", str(path), "--out", str(remote), "--scheduler", address, "--quiet"]

    assert main(args) == 0
    assert "| run.duration" in capsys.readouterr().out
    assert len(outcomes(local)) == 4
    assert outcomes(remote) == outcomes(local)

    lines = jsonl_lines(remote)  # two runs lost, the second one torn while written
    (remote / RESULTS_NAME).write_text("\n".join(lines[:2]) + "\n" + lines[2][:20])
    assert main(args) == 0
    assert "2 of 4 runs already in" in capsys.readouterr().out
    assert len(jsonl_lines(remote)) == 4
    assert outcomes(remote) == outcomes(local)


def task_of(sweep, cell, seed: int) -> RunTask:
    return RunTask(cell, seed, build_config(sweep, tomllib.loads(BASE), cell, seed), "sim", None)


def test_a_run_that_completes_twice_is_written_once_and_counted_once(cluster, tmp_path):
    sweep = read_sweep(write_sweep(tmp_path, SWEEP))
    cells = expand_cells(sweep)
    tasks = [task_of(sweep, cell, 0) for cell in cells for _ in range(2)]  # twice: one key
    results = tmp_path / RESULTS_NAME
    tally = _Tally(name="x", total=len(cells), done=0, formed=0, errors=0)
    drawn = io.StringIO()
    with open_cluster(cluster.scheduler_address) as runner:
        rows, failures = _run_tasks(
            tasks, results, runner, tally, SweepProgress(tally, stream=drawn, enabled=True)
        )
    assert failures == []
    assert sorted((r["cell"], r["seed"]) for r in rows) == [(c.id, 0) for c in cells]
    assert len(results.read_text().splitlines()) == len(cells) == tally.done
    last = drawn.getvalue().rstrip().rsplit("\r", 1)[-1]  # the progress bar, as it ends
    assert last.startswith("x: 100%|") and " 2/2 [" in last and last.endswith("formed 1/2]")


def cut_short(client: Client, keys: list[str]) -> list[tuple[str, int]]:
    """The runs (of these task keys) that the scheduler took from a worker that died."""
    story = client.story(*keys)  # (origin, key, from, to, recommendations, stimulus, time)
    return sorted(
        {
            run_of_key(t[1])
            for t in story
            if t[0] == "scheduler"
            and t[2] == "processing"
            and t[5].startswith("handle-worker-cleanup")
        }
    )


def kill_worker(client: Client, worker: str) -> None:
    """SIGKILL a worker's process; return once the scheduler has seen it die."""
    os.kill(client.run(os.getpid, workers=[worker])[worker], signal.SIGKILL)
    until(lambda: worker not in client.scheduler_info()["workers"], "the worker's death seen")


def kill_workers_mid_run(client: Client, sweep) -> list[tuple[str, int]]:
    """SIGKILL a worker doing one of the sweep's runs; return the runs it cut short.

    A run may end between the look at what a worker does and the kill: then another
    worker is killed, until one is killed mid-run.
    """
    runs = [(cell.id, seed) for cell in expand_cells(sweep) for seed in sweep.seeds]

    def executing():  # (worker, key) of a run going on now
        stacks = client.call_stack()
        found = ((w, k) for w, keys in stacks.items() for k in keys if k.startswith("zenform/"))
        return next(found, None)

    end = time.monotonic() + WAIT
    while True:
        worker, key = until(executing, "a run executing on a worker")
        token = key.rsplit("/", 1)[1]
        kill_worker(client, worker)
        cut = cut_short(client, [f"zenform/{cell}/seed-{seed}/{token}" for cell, seed in runs])
        if cut:
            return cut
        assert time.monotonic() < end, "no worker killed mid-run"


def test_a_worker_killed_mid_run_has_its_run_done_elsewhere_once(cluster, client, tmp_path):
    path = write_sweep(tmp_path, SLOW_SWEEP)
    sweep = read_sweep(path)
    out = tmp_path / "out"
    process = sweep_process(path, out, cluster.scheduler_address)
    try:
        cut = kill_workers_mid_run(client, sweep)
        _, stderr = process.communicate(timeout=WAIT)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr

    ids = run_ids(out)
    assert len(ids) == len(set(ids)) == 4  # every run, each once, the cut ones too
    assert all(r["error"] is None for r in read_results(out / RESULTS_NAME))
    rows = {(r["cell"], r["seed"]): r for r in read_results(out / RESULTS_NAME)}
    cells = {cell.id: cell for cell in expand_cells(sweep)}
    for cell, seed in cut:  # each ended as a run done here does
        here = execute_run(task_of(sweep, cells[cell], seed))
        assert {**rows[cell, seed], "wall": None} == {**here, "wall": None}


def test_a_run_whose_worker_dies_too_often_is_left_out_and_a_rerun_does_it(
    cluster, client, tmp_path, capsys
):
    path = write_sweep(tmp_path, SLOW_SWEEP)
    out = tmp_path / "out"
    allowed = cluster.scheduler.allowed_failures
    cluster.scheduler.allowed_failures = 0  # one death of its worker and the run fails
    try:
        process = sweep_process(path, out, cluster.scheduler_address)
        try:
            cut = kill_workers_mid_run(client, read_sweep(path))
            _, stderr = process.communicate(timeout=WAIT)
        finally:
            process.kill()
    finally:
        cluster.scheduler.allowed_failures = allowed
    assert process.returncode == 1, stderr
    [line] = stderr.splitlines()
    first = cut[0] if len(cut) == 1 else None
    stopped = re.fullmatch(
        r"zenform: (\d) runs ended without a result \(cell (.+), seed (\d): its worker died "
        r"once \(KilledWorker\)\); (\d) of 4 runs are in .+: run the sweep again to retry them",
        line,
    )
    assert stopped, line
    assert int(stopped[1]) == len(cut) and int(stopped[4]) == 4 - len(cut)
    assert first is None or (stopped[2], int(stopped[3])) == first
    ids = run_ids(out)
    assert len(ids) == len(set(ids)) == 4 - len(cut) and not set(cut) & set(ids)

    args = ["sweep", str(path), "--out", str(out), "--quiet"]
    assert main([*args, "--scheduler", cluster.scheduler_address]) == 0
    assert f"{4 - len(cut)} of 4 runs already in" in capsys.readouterr().out
    ids = run_ids(out)
    assert len(ids) == len(set(ids)) == 4 and set(ids[4 - len(cut) :]) == set(cut)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_bad_scheduler_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys):
    path = write_sweep(tmp_path, SWEEP)
    out = tmp_path / "out"
    address = f"tcp://127.0.0.1:{free_port()}"  # nobody listens there
    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        assert main(["sweep", str(path), "--out", str(out), "--scheduler", address]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    [line] = captured.err.splitlines()
    # Dask's words, or ours when a loaded machine lets our grace run out first
    assert line.startswith(f"zenform: --scheduler {address}: cannot reach the Dask scheduler (")
    assert line.endswith(" 2 s)")
    assert not out.exists()

    with socket.socket() as mute:  # it accepts connections (the kernel does) and never answers
        mute.bind(("127.0.0.1", 0))
        mute.listen()
        silent = f"tcp://127.0.0.1:{mute.getsockname()[1]}"
        with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
            assert main(["sweep", str(path), "--out", str(out), "--scheduler", silent]) == 2
    [line] = capsys.readouterr().err.splitlines()
    # Dask's client alone would wait for this one forever: ours is the message
    assert line == (
        f"zenform: --scheduler {silent}: cannot reach the Dask scheduler "
        "(no Dask handshake within 3 s)"
    )
    assert not out.exists()

    for bad, message in [
        (["--scheduler", "127.0.0.1:8786"], "--scheduler: expected tcp://HOST:PORT"),
        (["--scheduler", "tcp://127.0.0.1"], "--scheduler: expected tcp://HOST:PORT"),
        (["--scheduler", "tls://127.0.0.1:8786"], "--scheduler: expected tcp://HOST:PORT"),
        (
            ["--scheduler", "tcp://no-such-host.invalid:8786"],  # RFC 6761: never resolves
            "--scheduler tcp://no-such-host.invalid:8786: cannot resolve host",
        ),
        (["--scheduler", address, "--workers", "2"], "--workers: the cluster's workers"),
    ]:
        assert main(["sweep", str(path), "--out", str(out), *bad]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"zenform: {message}"), err
    launch = write_sweep(tmp_path, 'mode = "launch"\n' + SWEEP, "launch.toml")
    assert main(["sweep", str(launch), "--out", str(out), "--scheduler", address]) == 2
    assert 'a cluster takes mode = "sim" sweeps only' in capsys.readouterr().err
    assert not out.exists()


def test_a_scheduler_that_disappears_stops_the_sweep_resumably(cluster, tmp_path, capsys):
    """The README's recipe, `dask scheduler` and `dask worker`; then the scheduler dies."""
    path = write_sweep(tmp_path, STEADY_SWEEP)
    out = tmp_path / "out"
    address = f"tcp://127.0.0.1:{free_port()}"
    port = address.rsplit(":", 1)[1]
    commands = [
        [DASK, "scheduler", "--port", port, "--no-dashboard"],
        [DASK, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
         "--preload", "zenform.experiments.run.simulate"],  # warm, as after a first sweep
    ]  # fmt: skip
    # each in its own process group: a worker is a nanny and its child
    cluster_processes = [
        subprocess.Popen(
            command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
        )
        for command in commands
    ]
    scheduler = cluster_processes[0]
    sweeping = None
    try:
        sweeping = sweep_process(path, out, address)  # it waits for the scheduler to listen
        until(lambda: (out / RESULTS_NAME).is_file() and jsonl_lines(out), "a first row")
        os.kill(scheduler.pid, signal.SIGKILL)
        _, stderr = sweeping.communicate(timeout=WAIT)
    finally:
        for process in cluster_processes:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=WAIT)
        if sweeping is not None:
            sweeping.kill()
    assert sweeping.returncode == 1, stderr
    [line] = stderr.splitlines()
    assert line.startswith(f"zenform: lost the Dask scheduler {address}; the sweep stopped, ")
    assert line.endswith("run the sweep again to do the rest")
    text = (out / RESULTS_NAME).read_text()
    assert text.endswith("\n")
    rows = [json.loads(line) for line in text.splitlines()]  # every line whole
    assert 1 <= len(rows) < 8 and all(r["error"] is None for r in rows)
    assert f" {len(rows)} of 8 runs are in " in line
    capsys.readouterr()

    args = ["sweep", str(path), "--out", str(out), "--quiet"]
    assert main([*args, "--scheduler", cluster.scheduler_address]) == 0
    assert f"{len(rows)} of 8 runs already in" in capsys.readouterr().out
    ids = run_ids(out)
    assert len(ids) == 8 == len(set(ids))
