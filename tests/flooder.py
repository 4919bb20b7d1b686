"""Flood a robot's broadcast key with garbage as fast as the hub takes it, for a while.

Run as a process of its own (a real Zenoh client of the world):
    python tests/flooder.py ENDPOINT RUN CREDENTIALS USER ROBOT SECONDS
It logs in as USER and puts 64 random bytes on robot ROBOT's broadcast key, blocking
when the link is full (so that every put reaches the hub), for SECONDS. It prints one
JSON line: how many it put and over how many seconds. Used by tests/test_security.py.
"""

from __future__ import annotations

import asyncio
import json
import random
import sys
import time
from pathlib import Path

from zenform.transport.bridge import open_bridge
from zenform.transport.keys import Keys
from zenform.transport.security import read_credentials
from zenform.transport.session import Security, client

PAYLOAD_BYTES = 64
BURST = 256  # puts between two turns of the loop (the bridge's own work)
MATCH_TIMEOUT = 10.0  # s for the world's subscription to reach this session
POLL = 0.01  # s between looks at it


async def flood(endpoint: str, run: str, security: Security, robot: int, seconds: float) -> dict:
    rng = random.Random(7)
    garbage = [rng.randbytes(PAYLOAD_BYTES) for _ in range(BURST)]
    sent = 0
    async with open_bridge(client(endpoint, timeout=10, security=security)) as bridge:
        pub = bridge.publisher(Keys(run).broadcast(robot), drop=False)
        deadline = time.monotonic() + MATCH_TIMEOUT
        while not pub.matched:  # until then Zenoh would drop the puts here, not at the hub
            if time.monotonic() > deadline:
                raise SystemExit("the world's subscription never reached this session")
            await asyncio.sleep(POLL)
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            for payload in garbage:
                pub.put(payload)
            sent += BURST
            await asyncio.sleep(0)
        elapsed = time.monotonic() - start
    return {"sent": sent, "seconds": elapsed}


if __name__ == "__main__":
    endpoint, run, credentials, user = sys.argv[1:5]
    login = read_credentials(Path(credentials)).login(user)
    result = asyncio.run(
        flood(endpoint, run, Security(login=login), int(sys.argv[5]), float(sys.argv[6]))
    )
    print(json.dumps(result))
