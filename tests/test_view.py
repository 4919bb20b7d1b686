"""The view server without a browser: frames, the log reader, bad input, a real server."""

import collections
import json
import socket
import subprocess

import aiohttp
import msgpack
import numpy as np
import pytest

from tests.viewhelp import ROOT, ZENFORM, Served, synthetic_log
from zenform.experiments.view.frames import DeltaEncoder, Frame, unpack
from zenform.experiments.view.live import rates
from zenform.experiments.view.replay import RunLog
from zenform.world.runlog import LOG_NAME


def test_frame_round_trip_and_deltas():
    x = np.array([0.0, 1.5, 3.25])
    variables = {"stage": np.array([1, 2, 2]), "N": np.array([0, 2, 3])}
    frame = Frame(t=1.0, k=10, x=x, y=-x, variables=variables, counters={"delivered": 7})
    encoder = DeltaEncoder()
    header, arrays = unpack(encoder.encode(frame))
    assert header["t"] == 1.0 and header["counters"] == {"delivered": 7}
    np.testing.assert_array_equal(arrays["x"], x.astype(np.float32))
    np.testing.assert_array_equal(arrays["N"], [0, 2, 3])
    # the same variables again: left out; positions always go
    header, arrays = unpack(encoder.encode(frame))
    assert set(arrays) == {"x", "y"}
    moved = Frame(t=1.1, k=11, x=x, y=x, variables={**variables, "N": np.array([1, 2, 3])})
    header, arrays = unpack(encoder.encode(moved))
    assert set(arrays) == {"x", "y", "N"}


def test_replay_frames_by_time_in_a_decimated_log(tmp_path):
    path = tmp_path / LOG_NAME
    synthetic_log(path, steps=30, every=3)
    log = RunLog(path)
    assert log.poll()
    assert log.state() == "complete"
    frame = log.frame(1.0, (), [])  # no record at 1.0: the one at 0.9
    assert frame.k == 9 and frame.t == pytest.approx(0.9)
    np.testing.assert_allclose(frame.x, np.arange(5) + 0.9)
    assert frame.counters["stage1"] == 5
    assert frame.counters["dropped"] == 4  # one lost per record, records at 0, 3, 6, 9
    np.testing.assert_array_equal(frame.lost_links, [1, 0])
    robot = log.robot(1.0, 1)  # 0 -> 1 got through, 1 -> 0 was lost
    assert robot["heard"] == [0] and robot["missed"] == [] and robot["N"] == 0
    robot = log.robot(1.0, 0)
    assert robot["heard"] == [] and robot["missed"] == [1]
    log.close()


def test_a_torn_log_reads_up_to_its_last_record_then_grows(tmp_path):
    whole = tmp_path / "whole.msgpack"
    synthetic_log(whole, steps=20)
    data = whole.read_bytes()
    path = tmp_path / LOG_NAME
    path.write_bytes(data[: len(data) // 2 + 3])  # cut inside a record
    log = RunLog(path)
    log.poll()
    first = len(log.poses.t)
    assert 0 < first < 20 and log.bytes_pending > 0 and log.state() == "growing"
    timeline = log.timeline(torn_tail=True)
    assert timeline["state"] == "torn" and timeline["t1"] == log.poses.t[-1]
    with open(path, "ab") as f:  # the writer goes on
        f.write(data[len(data) // 2 + 3 :])
    assert log.poll()
    assert len(log.poses.t) == 20 and log.state() == "complete"
    log.close()


def test_corrupt_bytes_stop_the_reader_with_a_reason(tmp_path):
    path = tmp_path / LOG_NAME
    synthetic_log(path, steps=5, end=False)
    with open(path, "ab") as f:
        f.write(msgpack.packb([1, 2, 3]))  # not a map
    log = RunLog(path)
    log.poll()
    assert log.state() == "corrupt" and "not a map" in log.corrupt
    assert len(log.poses.t) == 5
    log.close()


def zenform(*args):
    return subprocess.run([*ZENFORM, *args], capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_bad_targets_are_one_line_errors(tmp_path):
    missing = zenform("view", str(tmp_path / "nope"))
    assert missing.returncode == 2
    assert missing.stderr.strip() == f"zenform: {tmp_path / 'nope'}: no such run directory"
    no_log = zenform("view", str(tmp_path))
    assert no_log.returncode == 2 and f"no readable {LOG_NAME}" in no_log.stderr
    not_launched = zenform("view", "--live", str(tmp_path))
    assert not_launched.returncode == 2 and "not a launched run" in not_launched.stderr
    (tmp_path / "launch.json").write_text('{"run": "x", "endpoint": "tcp/127.0.0.1:9"}')
    (tmp_path / "summary.json").write_text("{}")
    over = zenform("view", "--live", str(tmp_path))
    assert over.returncode == 2 and "the run has ended" in over.stderr


def test_a_port_in_use_is_a_clear_error(tmp_path):
    synthetic_log(tmp_path / LOG_NAME)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = zenform("view", str(tmp_path), "--port", str(port))
    assert result.returncode == 2
    assert result.stderr.startswith(f"zenform: --port {port}: cannot listen on 127.0.0.1:{port}")


async def test_the_server_outlives_a_page_that_leaves_or_talks_nonsense(tmp_path):
    synthetic_log(tmp_path / LOG_NAME, steps=20)
    with Served(str(tmp_path)) as served:
        async with aiohttp.ClientSession() as http:
            page = await http.get(served.url)
            assert page.status == 200 and "<canvas" in await page.text()
            rude = await http.ws_connect(served.url + "ws")
            assert (await rude.receive_json())["type"] == "info"
            await rude.send_str("{not json")
            while (reply := await rude.receive_json())["type"] != "error":
                pass
            assert reply["message"].startswith("bad request")
            await rude.send_str(json.dumps({"type": "frame", "t": 0.5}))
            await rude.close()  # gone while its frame was on the way
            async with http.ws_connect(served.url + "ws") as ws:
                info = await ws.receive_json()
                assert info["n"] == 5 and info["source"] == "replay"
                await ws.send_str(json.dumps({"type": "frame", "t": 1.25}))
                while (message := await ws.receive()).type != aiohttp.WSMsgType.BINARY:
                    pass
                header, arrays = unpack(message.data)
                assert header["k"] == 12 and arrays["N"].tolist() == [1, 2, 3, 4, 5]
        assert served.process.poll() is None


def test_live_rates_are_over_a_full_second():
    history = collections.deque()
    assert rates(history, 0.0, (0, 0, 0)) == {}
    assert rates(history, 0.5, (50, 5, 0)) == {}  # half a second: not yet
    assert rates(history, 1.0, (100, 10, 1)) == {
        "delivered_per_s": 100.0, "dropped_per_s": 10.0, "rejected_per_s": 1.0,
    }  # fmt: skip
    # later samples are measured against the newest one a full second older
    assert rates(history, 1.6, (250, 10, 1))["delivered_per_s"] == pytest.approx(200 / 1.1)
    assert len(history) <= 3


async def test_a_log_being_written_grows_on_the_page(tmp_path):
    synthetic_log(tmp_path / "whole", steps=20)
    data = (tmp_path / "whole").read_bytes()
    path = tmp_path / LOG_NAME
    path.write_bytes(data[: len(data) // 3])
    with Served(str(tmp_path)) as served:
        async with aiohttp.ClientSession() as http, http.ws_connect(served.url + "ws") as ws:
            first = None
            while first is None:
                message = await ws.receive_json()
                first = message if message["type"] == "timeline" else None
            assert first["state"] == "growing" and first["steps"] < 20
            with open(path, "ab") as f:  # the writer goes on and finishes
                f.write(data[len(data) // 3 :])
            while (message := await ws.receive_json())["type"] != "timeline":
                pass
            assert message["steps"] == 20 and message["state"] == "complete"
            assert message["t1"] > first["t1"]
