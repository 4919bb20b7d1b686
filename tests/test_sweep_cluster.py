"""`zenform sweep --scheduler`: sweeps on a real Dask cluster of separate worker processes.

One ``distributed.LocalCluster`` (two worker processes of one thread, each under a
nanny that restarts it) serves the module; the scheduler-disappears test starts its own
cluster (of one worker) in a child process, to kill the whole of it. The runs are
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

from experiments.cli import main
from experiments.cluster import open_cluster
from experiments.sweep import (
    RESULTS_NAME,
    RunTask,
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

# The cluster of the scheduler-disappears test, in a child process (its own session).
CLUSTER_SCRIPT = """\
import importlib
import sys
from distributed import Client, LocalCluster

if __name__ == "__main__":
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.run(importlib.import_module, "experiments.simulate")  # warm, as after a sweep
        print(cluster.scheduler_address, flush=True)
        sys.stdin.read()  # until the test closes it (or kills this process group)
"""


@pytest.fixture(autouse=True)
def _deadline():
    with deadline():
        yield


@pytest.fixture(scope="module")
def cluster():
    with deadline():  # only the start: the module's tests have their own
        local = LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        )
        with Client(local) as client:  # the workers warm, as after a first sweep
            client.run(importlib.import_module, "experiments.simulate")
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
        [sys.executable, "-m", "experiments.cli", "sweep", str(path), "--out", str(out),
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
    run_sweep(read_sweep(path), local, workers=2, quiet=True)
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


def test_a_run_that_completes_twice_is_written_once(cluster, tmp_path):
    sweep = read_sweep(write_sweep(tmp_path, SWEEP))
    cells = expand_cells(sweep)
    tasks = [task_of(sweep, cell, 0) for cell in cells for _ in range(2)]  # twice: one key
    results = tmp_path / RESULTS_NAME
    tally = _Tally(name="x", total=len(cells), done=0, formed=0, errors=0, started=0.0)
    with open_cluster(cluster.scheduler_address) as runner:
        rows, failures = _run_tasks(tasks, results, runner, tally, progress=None)
    assert failures == []
    assert sorted((r["cell"], r["seed"]) for r in rows) == [(c.id, 0) for c in cells]
    assert len(results.read_text().splitlines()) == len(cells) == tally.done


def kill_a_worker_mid_run(client: Client) -> str:
    """SIGKILL the process of a worker that is executing a sweep's run; return the run's key."""

    def executing():  # (worker, key) of a run going on now
        stacks = client.call_stack()
        found = ((w, k) for w, keys in stacks.items() for k in keys if k.startswith("zenform/"))
        return next(found, None)

    worker, key = until(executing, "a run executing on a worker")
    os.kill(client.run(os.getpid, workers=[worker])[worker], signal.SIGKILL)
    until(lambda: worker not in client.scheduler_info()["workers"], "the worker's death seen")
    return key


def test_a_worker_killed_mid_run_has_its_run_done_elsewhere_once(cluster, client, tmp_path):
    path = write_sweep(tmp_path, SLOW_SWEEP)
    out = tmp_path / "out"
    process = sweep_process(path, out, cluster.scheduler_address)
    try:
        key = kill_a_worker_mid_run(client)
        _, stderr = process.communicate(timeout=WAIT)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr

    killed = run_of_key(key)
    ids = run_ids(out)
    assert len(ids) == len(set(ids)) == 4  # every run, each once
    assert killed in ids
    assert all(r["error"] is None for r in read_results(out / RESULTS_NAME))
    # The scheduler took the run back from the dead worker, sent it out again, got it once.
    story = [t for t in client.story(key) if t[0] == "scheduler"]  # (_, key, from, to, ...)
    taken_back = [t for t in story if t[2:4] == ("processing", "released")]
    assert taken_back and taken_back[0][5].startswith("handle-worker-cleanup"), story
    assert [t[3] for t in story].count("processing") >= 2, story
    assert [t[3] for t in story].count("memory") == 1, story
    # and it ended as a run done here would
    sweep = read_sweep(path)
    cell = next(c for c in expand_cells(sweep) if c.id == killed[0])
    here = execute_run(task_of(sweep, cell, killed[1]))
    row = next(r for r in read_results(out / RESULTS_NAME) if (r["cell"], r["seed"]) == killed)
    assert {**row, "wall": None} == {**here, "wall": None}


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
            killed = run_of_key(kill_a_worker_mid_run(client))
            _, stderr = process.communicate(timeout=WAIT)
        finally:
            process.kill()
    finally:
        cluster.scheduler.allowed_failures = allowed
    assert process.returncode == 1, stderr
    [line] = stderr.splitlines()
    # the dead worker may have held a second run, waiting to start: it is lost the same way
    stopped = re.fullmatch(
        r"zenform: ([12]) runs ended without a result \(cell .+, seed \d: its worker died "
        r"once \(KilledWorker\)\); ([23]) of 4 runs are in .+: run the sweep again to retry them",
        line,
    )
    assert stopped, line
    lost, done = int(stopped[1]), int(stopped[2])
    ids = run_ids(out)
    assert lost + done == 4 and len(ids) == len(set(ids)) == done and killed not in ids

    args = ["sweep", str(path), "--out", str(out), "--quiet"]
    assert main([*args, "--scheduler", cluster.scheduler_address]) == 0
    assert f"{done} of 4 runs already in" in capsys.readouterr().out
    ids = run_ids(out)
    assert len(ids) == len(set(ids)) == 4 and killed in ids[done:]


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
    assert captured.err.splitlines() == [
        f"zenform: --scheduler {address}: cannot reach the Dask scheduler "
        f"(Timed out trying to connect to {address} after 2 s)"
    ]
    assert not out.exists()

    for bad, message in [
        (["--scheduler", "127.0.0.1:8786"], "--scheduler: expected tcp://HOST:PORT"),
        (["--scheduler", "tcp://127.0.0.1"], "--scheduler: expected tcp://HOST:PORT"),
        (["--scheduler", address, "--workers", "2"], "--workers: the cluster's workers"),
    ]:
        assert main(["sweep", str(path), "--out", str(out), *bad]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"zenform: {message}"), err
    launch = write_sweep(tmp_path, 'mode = "launch"\n' + SWEEP, "launch.toml")
    assert main(["sweep", str(launch), "--out", str(out), "--scheduler", address]) == 2
    assert 'a cluster takes mode = "sim" sweeps only' in capsys.readouterr().err
    assert not out.exists()


def test_a_scheduler_that_disappears_stops_the_sweep_resumably(cluster, tmp_path):
    path = write_sweep(tmp_path, STEADY_SWEEP)
    out = tmp_path / "out"
    doomed = subprocess.Popen(
        [sys.executable, "-c", CLUSTER_SCRIPT], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        text=True, start_new_session=True,  # its workers are in its process group
    )  # fmt: skip
    sweeping = None
    try:
        address = doomed.stdout.readline().strip()
        assert address.startswith("tcp://"), address
        sweeping = sweep_process(path, out, address)
        until(lambda: (out / RESULTS_NAME).is_file() and jsonl_lines(out), "a first row")
        os.killpg(doomed.pid, signal.SIGKILL)  # scheduler and workers, at once
        _, stderr = sweeping.communicate(timeout=WAIT)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(doomed.pid, signal.SIGKILL)
        doomed.wait(timeout=WAIT)
        if sweeping is not None:
            sweeping.kill()
    assert sweeping.returncode == 1, stderr
    [line] = stderr.splitlines()
    assert line.startswith(f"zenform: lost the Dask scheduler {address}; the sweep stopped, ")
    assert "run the sweep again to do the rest" in line
    text = (out / RESULTS_NAME).read_text()
    assert text.endswith("\n")
    rows = [json.loads(line) for line in text.splitlines()]  # every line whole
    assert 1 <= len(rows) < 8 and all(r["error"] is None for r in rows)
    assert f" {len(rows)} of 8 runs are in " in line

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        args = ["sweep", str(path), "--out", str(out), "--quiet"]
        assert main([*args, "--scheduler", cluster.scheduler_address]) == 0
    assert f"{len(rows)} of 8 runs already in" in buffer.getvalue()
    ids = run_ids(out)
    assert len(ids) == 8 == len(set(ids))
