"""The run log: LogWriter and read_log, and the log a real `sim` run streams."""

import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from zenform.experiments.analysis.runs import load_run, message_counts
from zenform.experiments.run.config import load_config
from zenform.experiments.run.simulate import initial_conditions, log_estimate, log_policy, run_sim
from zenform.world.runlog import DELIVERED, LOG_NAME, LogEstimate, LogPolicy, LogWriter, read_log

FIG2 = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "paper_fig2.toml"
FIG2_FIXED_K = FIG2.with_name("paper_fig2_fixedK.toml")  # its n can be overridden

RECORDS = [
    {"kind": "run", "schema": 1, "n": 3, "name": "K̄ test", "params": {"s1": 1.0, "r": 3.0}},
    {"kind": "pose", "k": 0, "t": 0.0, "x": [0.0, -1.5, 1e-300], "y": [2.5, math.pi, -0.0]},
    {"kind": "agents", "k": 0, "K": [1, 2, 3], "anchor": [None, True, False], "big": 2**63 - 1},
    {"kind": "blob", "data": b"\x00\x01\xff", "nested": {"a": [[1, 2], []], 7: "int key"}},
    {"kind": "end", "steps": 1, "final_time": 0.1, "reason": "duration " * 20},
]


def _write(path: Path, records: list[dict]) -> None:
    with LogWriter(path) as log:
        for record in records:
            log.write(record)


def _packed(record: dict) -> bytes:
    return msgpack.packb(record, use_bin_type=True)


def test_records_round_trip(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    _write(path, RECORDS)
    contents = read_log(path)
    assert contents.records == RECORDS
    assert contents.complete
    assert contents.bytes_read == contents.bytes_total == path.stat().st_size
    assert [r["kind"] for r in contents.of_kind("pose")] == ["pose"]
    assert list(contents.of_kind("nothing")) == []


def test_empty_log_is_complete(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    LogWriter(path).close()
    contents = read_log(path)
    assert contents.records == []
    assert contents.complete and contents.bytes_total == 0


def test_writer_appends_to_an_existing_log(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    _write(path, RECORDS[:2])
    _write(path, RECORDS[2:])
    assert read_log(path).records == RECORDS


def test_close_is_idempotent_and_flushes(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    log = LogWriter(path)
    log.write(RECORDS[0])
    log.close()
    log.close()
    assert read_log(path).records == RECORDS[:1]


def test_truncated_last_record_keeps_everything_before_it(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    _write(path, RECORDS)
    data = path.read_bytes()
    boundary = len(data) - len(_packed(RECORDS[-1]))
    assert data[boundary:] == _packed(RECORDS[-1])

    torn = tmp_path / "torn.msgpack"
    for cut in range(boundary + 1, len(data)):
        torn.write_bytes(data[:cut])
        contents = read_log(torn)
        assert contents.records == RECORDS[:-1], cut
        assert contents.bytes_read == boundary, cut
        assert contents.bytes_total == cut
        assert not contents.complete, cut

    torn.write_bytes(data[:boundary])  # cut exactly on the boundary: nothing is torn
    contents = read_log(torn)
    assert contents.records == RECORDS[:-1]
    assert contents.complete


def test_truncated_anywhere_keeps_every_whole_record(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    _write(path, RECORDS)
    data = path.read_bytes()
    ends = np.cumsum([len(_packed(r)) for r in RECORDS]).tolist()
    assert ends[-1] == len(data)

    torn = tmp_path / "torn.msgpack"
    for cut in range(len(data) + 1):
        torn.write_bytes(data[:cut])
        whole = sum(1 for end in ends if end <= cut)
        contents = read_log(torn)
        assert contents.records == RECORDS[:whole], cut
        assert contents.bytes_read == (ends[whole - 1] if whole else 0), cut
        assert contents.complete == (cut in ends or cut == 0), cut


@pytest.mark.parametrize(
    "garbage",
    [
        b"\xc1",  # the one byte msgpack never uses
        b"\xc1\x00\x01trailing",
        b"not msgpack at all",  # decodes as an int, not a record
        b"\xff\xfe\xfd",  # negative fixints
        b"\x93\x01\x02\x03",  # a whole array: valid msgpack, not a record
        b"\xdb\xff\xff\xff\xffabc",  # str32 claiming 4 GiB
        b"\x82\xa4kind",  # a map cut short
    ],
)
def test_garbage_after_valid_records_is_skipped(tmp_path: Path, garbage: bytes) -> None:
    path = tmp_path / LOG_NAME
    _write(path, RECORDS)
    good = path.stat().st_size
    with path.open("ab") as f:
        f.write(garbage)
    contents = read_log(path)
    assert contents.records == RECORDS
    assert contents.bytes_read == good
    assert contents.bytes_total == good + len(garbage)
    assert not contents.complete


def test_log_is_readable_while_it_is_written(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    log = LogWriter(path)
    try:
        for record in RECORDS[:2]:
            log.write(record)
        log.flush()
        first = read_log(path)
        assert first.records == RECORDS[:2]
        assert first.complete

        for record in RECORDS[2:]:
            log.write(record)
        log.flush()
        with path.open("rb") as second_handle:
            data = second_handle.read()
        assert len(data) == sum(len(_packed(r)) for r in RECORDS)
        assert read_log(path).records == RECORDS
    finally:
        log.close()
    assert read_log(path).records == RECORDS


def test_log_larger_than_100_mib_is_readable(tmp_path: Path) -> None:
    path = tmp_path / LOG_NAME
    blob = b"x" * (1 << 20)
    count = 101
    try:
        with LogWriter(path) as log:
            for i in range(count):
                log.write({"kind": "blob", "i": i, "data": blob})
        contents = read_log(path)
        assert len(contents.records) == count
        assert contents.complete
    finally:
        path.unlink(missing_ok=True)


# --------------------------------------------------------------------------- a real run


def test_log_of_a_real_sim_run(tmp_path: Path) -> None:
    config = load_config(FIG2, ["run.duration=5.0"])
    n, T, r = config.swarm.n, config.params.T, config.params.r
    summary = run_sim(config, tmp_path / "run")
    steps = summary["steps"]
    assert steps == round(5.0 / T)

    contents = read_log(tmp_path / "run" / LOG_NAME)
    assert contents.complete
    records = contents.records

    run = records[0]
    assert run["kind"] == "run"
    assert run["n"] == n and run["seed"] == config.seed and run["schema"] == 1
    assert run["params"] == summary["params"]
    assert sum(1 for rec in records if rec["kind"] == "run") == 1

    end = records[-1]
    assert end["kind"] == "end"
    assert end["steps"] == steps
    assert math.isclose(end["final_time"], summary["final_time"])
    assert end["reason"] == "duration"

    poses = {rec["k"]: rec for rec in contents.of_kind("pose")}
    agents = {rec["k"]: rec for rec in contents.of_kind("agents")}
    deliveries = {rec["k"]: rec for rec in contents.of_kind("deliveries")}
    assert set(range(steps)) <= set(poses)
    assert set(poses) <= set(range(steps + 1))  # plus, possibly, the final pose
    assert set(agents) == set(range(steps))
    assert set(deliveries) == set(range(steps))

    delivered = 0
    for k in range(steps):
        pose = poses[k]
        assert math.isclose(pose["t"], k * T)
        assert len(pose["x"]) == len(pose["y"]) == n
        agent = agents[k]
        for key in ("K", "psi", "phi", "xi", "N", "stage", "anchor", "calm"):
            assert len(agent[key]) == n, (k, key)
        if k == 0:
            assert agent["K"] == list(load_config(FIG2).swarm.K_init or ())  # K_i(0)

        # The deliveries of step k are exactly the r-disk graph of the pose of step k.
        d = deliveries[k]
        assert len(d["sender"]) == len(d["receiver"]) == len(d["outcome"])
        assert set(d["outcome"]) <= {DELIVERED}
        p = np.column_stack([pose["x"], pose["y"]])
        d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=-1)
        expected = {(i, j) for i in range(n) for j in range(n) if i != j and d2[i, j] <= r * r}
        assert set(zip(d["sender"], d["receiver"], strict=True)) == expected, k
        assert len(d["sender"]) == len(expected)
        delivered += len(expected)
    assert delivered == summary["messages"]["delivered"]
    assert summary["messages"]["sent"] == n * steps

    final_pose = list(contents.of_kind("pose"))[-1]
    final = [list(xy) for xy in zip(final_pose["x"], final_pose["y"], strict=True)]
    assert final == summary["final_positions"]

    metrics = list(contents.of_kind("metric"))
    assert metrics
    times = [m["t"] for m in metrics]
    assert times == sorted(times)
    assert math.isclose(times[-1], summary["final_time"])
    for m in metrics:
        assert isinstance(m["error"], float) and m["error"] >= 0.0
        assert isinstance(m["formed"], bool)
    assert metrics[-1]["error"] == summary["formation_error"]


# --------------------------------------------------------------------------- decimation


def test_policy_keeps_every_mth_record_of_each_stream(tmp_path: Path) -> None:
    policy = LogPolicy(state_every=3, decisions_every=2)
    path = tmp_path / LOG_NAME
    with LogWriter(path, policy) as log:
        for k in range(7):
            for kind in ("pose", "agents", "deliveries", "timing", "metric"):
                log.write({"kind": kind, "k": k})
        log.write({"kind": "pose", "k": 7}, always=True)  # a run's final pose
    kept = read_log(path).records
    ks = {kind: [r["k"] for r in kept if r["kind"] == kind] for kind in ("pose", "agents")}
    assert ks == {"pose": [0, 3, 6, 7], "agents": [0, 3, 6]}
    assert [r["k"] for r in kept if r["kind"] == "deliveries"] == [0, 2, 4, 6]
    assert [r["k"] for r in kept if r["kind"] == "timing"] == [0, 2, 4, 6]
    assert [r["k"] for r in kept if r["kind"] == "metric"] == list(range(7))


def test_within_keeps_everything_that_fits_and_splits_the_rest() -> None:
    estimate = LogEstimate(state_bytes=60e6, decision_bytes=100e6)
    assert LogPolicy.within(200e6, estimate).full
    # states fit in half the budget: decisions get what the states leave
    assert LogPolicy.within(130e6, estimate) == LogPolicy(1, math.ceil(100 / 70))
    both = LogPolicy.within(50e6, estimate)
    assert both == LogPolicy(math.ceil(60 / 25), math.ceil(100 / 25))
    assert estimate.decimated(both) <= 50e6
    with pytest.raises(ValueError):
        LogPolicy(state_every=0)


def test_small_runs_log_in_full_large_ones_decimated() -> None:
    fig2 = load_config(FIG2)  # n = 14, 600 s
    assert log_policy(fig2, initial_conditions(fig2)).full
    n30 = load_config(FIG2_FIXED_K, ["swarm.n=30", "swarm.area=[8.0,8.0]", 'run.mode="async"'])
    assert log_policy(n30, initial_conditions(n30)).full
    big = load_config(
        FIG2_FIXED_K,
        ["swarm.n=1000", "swarm.area=[50.0,50.0]", "run.duration=2000", 'run.mode="async"'],
    )
    ic = initial_conditions(big)
    policy = log_policy(big, ic)
    assert policy.state_every > 1 and policy.decisions_every > 1
    assert log_estimate(big, ic).decimated(policy) <= 200e6
    assert log_policy(load_config(FIG2_FIXED_K, ['run.log="full"', *big_sets(big)]), ic).full
    explicit = load_config(
        FIG2_FIXED_K, ["run.log_every=4", "run.decisions_every=9", *big_sets(big)]
    )
    assert log_policy(explicit, ic) == LogPolicy(4, 9)


def big_sets(config) -> list[str]:
    """The --set overrides of the 1000-robot config above."""
    return [
        f"swarm.n={config.swarm.n}",
        "swarm.area=[50.0,50.0]",
        f"run.duration={config.run.duration}",
        f'run.mode="{config.run.mode}"',
    ]


@pytest.mark.parametrize("mode", ["lockstep", "async"])
def test_a_decimated_run_logs_every_mth_period_and_reads_back(tmp_path: Path, mode: str) -> None:
    sets = ["run.duration=6.0", "run.log_every=4", "run.decisions_every=3", f'run.mode="{mode}"']
    config = load_config(FIG2, sets)
    summary = run_sim(config, tmp_path / "run")
    contents = read_log(tmp_path / "run" / LOG_NAME)
    head = contents.records[0]
    assert head["log"] == {"state_every": 4, "decisions_every": 3}
    steps = summary["steps"]
    observed = range(0, steps + 1 if mode == "async" else steps, 4)  # async: period `steps` too
    pose_ks = [r["k"] for r in contents.of_kind("pose")]
    assert pose_ks[:-1] == list(observed)  # then the final pose, always
    final = list(contents.of_kind("pose"))[-1]
    assert [list(p) for p in zip(final["x"], final["y"], strict=True)] == summary["final_positions"]
    assert [r["k"] for r in contents.of_kind("agents")] == list(observed)
    delivery_ks = [r["k"] for r in contents.of_kind("deliveries")]
    assert delivery_ks and all(k % 3 == 0 for k in delivery_ks)
    assert all(r["k"] % 3 == 0 for r in contents.of_kind("timing"))
    assert len(list(contents.of_kind("metric"))) == round(6.0 / config.run.metric_period)

    run = load_run(tmp_path / "run")
    assert run.sampling == LogPolicy(4, 3)
    assert np.array_equal(run.poses.k[:-1], np.asarray(observed))
    assert np.allclose(run.poses.t[:-1], run.poses.k[:-1] * config.params.T)
    if mode == "lockstep":  # fault-free: the scaled counts estimate the true total
        counts = message_counts(run)
        assert counts["delivered"].sum() == pytest.approx(summary["messages"]["delivered"], rel=0.2)


def test_a_full_log_has_no_sampling_entry(tmp_path: Path) -> None:
    run_sim(load_config(FIG2, ["run.duration=1.0"]), tmp_path / "run")
    head = read_log(tmp_path / "run" / LOG_NAME).records[0]
    assert "log" not in head  # byte-identical to the logs written before decimation
    assert load_run(tmp_path / "run").sampling.full
