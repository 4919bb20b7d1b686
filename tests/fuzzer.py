"""Publish bad payloads onto every key a run's world and agents subscribe to.

Run as a process of its own (a real Zenoh client of the world):
    python tests/fuzzer.py ENDPOINT RUN N [CREDENTIALS USER]
with CREDENTIALS a run's credentials file and USER the identity to log in as (e.g. an
authenticated robot). It prints how many payloads it published. Used by
tests/test_security.py.
"""

from __future__ import annotations

import asyncio
import math
import random
import sys
from pathlib import Path

import msgpack

from zenform.transport import codec
from zenform.transport.bridge import open_bridge
from zenform.transport.keys import Keys
from zenform.transport.security import read_credentials
from zenform.transport.session import Security, client

BIG = 10 * 1024 * 1024  # bytes
ROBOT_PACE = 0.035  # s between puts on robot keys: the hub lets 3 a period T/speed through


def payloads(robot: int, rng: random.Random) -> list[bytes]:
    """Bad payloads for robot `robot`'s keys: each fails decoding for a known reason."""
    pose = {"v": 1, "id": robot, "k": 1, "t": 0.1, "x": 0.0, "y": 0.0}
    good = msgpack.packb(pose)
    return [
        b"",  # malformed
        bytes(rng.getrandbits(8) for _ in range(64)),  # random bytes
        good[: len(good) // 2],  # truncated msgpack
        msgpack.packb({**pose, "x": "zero", "seq": [], "s": {}, "cmd": 3, "m": 5}),  # types
        msgpack.packb({**pose, "x": math.nan, "vx": math.nan, "seq": 1, "t": math.inf}),
        msgpack.packb({**pose, "id": (robot + 1) % 14}),  # another robot's id
        msgpack.packb({**pose, "v": 99}),  # unknown schema version
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb({**pose, "k": -5, "seq": -5, "cmd": "explode"}),  # out of range
    ]


async def fuzz(endpoint: str, run: str, n: int, security: Security) -> int:
    keys = Keys(run)
    rng = random.Random(5)
    sent = 0
    async with open_bridge(client(endpoint, timeout=10, security=security)) as bridge:
        targets = [keys.control]
        for robot in range(n):
            targets += [keys.broadcast(robot), keys.command(robot), keys.pose(robot),
                        keys.deliveries(robot)]  # fmt: skip
        targets += [keys.broadcast(99), keys.command(99)]  # a robot the run does not have
        publishers = {key: bridge.publisher(key, drop=False) for key in targets}
        # 10 MB payloads on some keys first: the hub's rate limit lets a robot's first through.
        for key in (keys.broadcast(0), keys.control, keys.command(1), keys.pose(2),
                    keys.deliveries(3)):  # fmt: skip
            publishers[key].put(b"\x00" * BIG)
            sent += 1
            await asyncio.sleep(ROBOT_PACE)  # let the session breathe between big payloads
        for key, pub in publishers.items():
            robot = int(key.split("/")[3]) if "/agent/" in key or "/world/" in key else 0
            for payload in payloads(robot, rng):
                pub.put(payload)
                sent += 1
                if "/agent/" in key:  # within a robot's rate: the hub drops a faster sender's
                    await asyncio.sleep(ROBOT_PACE)
        # A delivery batch whose inner payloads are bad.
        bad_inner = codec.encode_delivery(2, 0, 0.0, [(3, b"\xc1"), (4, b"")])
        publishers[keys.deliveries(2)].put(bad_inner)
        sent += 1
    return sent


if __name__ == "__main__":
    endpoint, run, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    login = None
    if len(sys.argv) == 6:
        login = read_credentials(Path(sys.argv[4])).login(sys.argv[5])
    print(asyncio.run(fuzz(endpoint, run, n, Security(login=login))))
